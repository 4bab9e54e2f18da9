"""`visform live ssl://...`: the closed loop driven by another program's
SSL-Vision packets. A sender in the test (127.0.0.1 only, bounded by the
live process's --duration) plays the vision; live runs with --dry-run."""

from __future__ import annotations

import csv
import json
import math
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from ssl_wire import f32, f64, sub, u32

from visform.io.ssl_vision import SslPublisher
from visform.sim import scenario

pytest.importorskip("google.protobuf")

SCENARIO = "paper-sim1"          # world plane, 50 Hz control


def free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def malformed(rng: np.random.Generator, valid: bytes, frame: int) -> tuple[str, bytes]:
    """One of four kinds of bad packet, each dropped by the receiver for one reason."""
    kind = ("truncated", "wrong_type", "huge", "nan")[frame % 4]
    if kind == "truncated":                          # cut inside the one top-level field
        return kind, valid[:int(rng.integers(1, len(valid)))]
    robot = f32(1, 1.0) + u32(2, 1) + f32(3, 10.0) + f32(4, 20.0) + f32(5, 0.0) + f32(6, 1.0) + f32(7, 1.0)
    head = f64(2, 1.0) + f64(3, 1.0) + u32(4, 0)
    if kind == "wrong_type":                         # frame_number as a fixed32 float, x as a varint
        bad = f32(1, 1.0) + u32(2, 1) + u32(3, 10) + f32(4, 20.0) + f32(6, 1.0) + f32(7, 1.0)
        body = [f32(1, float(frame)) + head + sub(6, robot), u32(1, frame) + head + sub(6, bad)][frame % 8 // 4]
        return kind, sub(1, body)
    if kind == "huge":                               # 1500 robots in one team: past any sane field
        return kind, sub(1, u32(1, 10 ** 6 + frame) + head + sub(6, robot) * 1500)
    nan = f32(1, 1.0) + u32(2, 2) + f32(3, float("nan")) + f32(4, 0.0) + f32(5, 0.0) + f32(6, 1.0) + f32(7, 1.0)
    return kind, sub(1, u32(1, 10 ** 6 + frame) + head + sub(6, robot) + sub(6, nan))


class Vision:
    """Sends the scenario's robots where they start, as SSL-Vision would see
    them (mm; yellow unless `teams`), every `dt` s, and `bad` malformed packets spread over
    `spread` s from when the file `started` appears (live's log: it listens);
    stops when `stop` is set (bounded: 120 s)."""

    def __init__(self, port: int, s, dt: float, bad: int = 0, started=None, spread: float = 2.0, teams=None):
        self.pub = SslPublisher(f"ssl://127.0.0.1:{port}", [r.id for r in s.robots], teams or ["yellow"] * s.n,
                                (1600, 1200))
        self.poses = np.array([r.pose for r in s.robots])
        self.dt, self.bad, self.started, self.spread = dt, bad, started, spread
        self.kinds: dict[str, int] = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        rng = np.random.default_rng(30)
        t0 = time.monotonic()
        frame = sent_bad = 0
        t_bad = None
        while not self.stop.is_set() and time.monotonic() - t0 < 120.0:
            frame += 1
            now = time.monotonic()
            self.pub.send(frame, self.pub.unix_time(now), np.ones(len(self.poses), bool),
                          np.zeros((len(self.poses), 2)), self.poses)
            if t_bad is None and self.bad and self.started.exists():
                t_bad = now
            due = 0 if t_bad is None else min(self.bad, int(self.bad * (now - t_bad) / self.spread))
            valid = self.pub.packet(frame, 1.0, np.ones(len(self.poses), bool), np.zeros((len(self.poses), 2)),
                                    self.poses)
            while sent_bad < due:
                kind, data = malformed(rng, valid, sent_bad)
                self.pub._send(data)
                self.kinds[kind] = self.kinds.get(kind, 0) + 1
                sent_bad += 1
            time.sleep(max(0.0, t0 + frame * self.dt - time.monotonic()))

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.pub.close()


def live(out, source: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "visform", "live", source, "--scenario", SCENARIO,
                           "--out", str(out), *args], capture_output=True, text=True, timeout=120)


def test_600_malformed_packets_are_dropped_and_counted_while_live_runs(tmp_path):
    s = scenario.load(SCENARIO)
    port = free_udp_port()
    vision = Vision(port, s, s.timing.control_dt, bad=600, started=tmp_path / "log.csv", spread=2.0)
    try:
        p = live(tmp_path, f"ssl://127.0.0.1:{port}", "--dry-run", "--duration", "5")
    finally:
        vision.close()
    assert p.returncode == 0, p.stderr
    sm = json.loads((tmp_path / "summary.json").read_text())
    dropped = sm["ssl"]["dropped"]
    assert vision.kinds == {"truncated": 150, "wrong_type": 150, "huge": 150, "nan": 150}
    # each malformed packet dropped once, for its own reason; nothing valid dropped
    assert dropped == {"undecodable": 300, "no_detection": 0, "stale": 0, "too_many": 150, "not_finite": 150,
                       "jump": 0, "no_orientation": 0}, dropped
    assert sm["steps"] == 250 and not sm["interrupted"] and sm["live"]["ended"] is None
    assert sm["live"]["packets_received"] >= 200         # the valid ones went on being taken (50 Hz, 5 s)
    assert sm["live"]["protocol"] == 1 and sm["live"]["session"] is None    # as every live run says: unkeyed
    assert sm["coasting_frames"] and max(sm["stopped_frames"]) == 0


def test_no_packet_for_half_a_second_stops_every_robot(tmp_path):
    s = scenario.load(SCENARIO)
    port = free_udp_port()
    vision = Vision(port, s, s.timing.control_dt)

    def silence() -> None:        # the vision goes silent 1 s into the run (bounded wait for its start)
        end = time.monotonic() + 60.0
        while not (tmp_path / "log.csv").exists() and time.monotonic() < end:
            time.sleep(0.02)
        time.sleep(1.0)
        vision.stop.set()

    threading.Thread(target=silence, daemon=True).start()
    try:
        p = live(tmp_path, f"ssl://127.0.0.1:{port}", "--dry-run", "--duration", "10")
    finally:
        vision.close()
    assert p.returncode == 2 and "no packet for 0.5 s; every robot stopped" in p.stderr, p.stderr
    stops = [line for line in p.stdout.splitlines() if " STOP " in line]
    assert len(stops) == 3 and all(":+0.000,+0.000" in line for line in stops)
    sm = json.loads((tmp_path / "summary.json").read_text())
    assert sm["steps"] < 200 and "no packet" in sm["live"]["ended"]


def test_an_image_plane_scenario_is_refused_for_ssl(tmp_path):
    p = subprocess.run([sys.executable, "-m", "visform", "live", "ssl://127.0.0.1:9", "--scenario",
                        "paper-experiment", "--dry-run", "--out", str(tmp_path)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and "must be world-plane" in p.stderr and p.stderr.count("\n") == 1, p.stderr


def calibration_of(s, path):
    """A calibration file whose [camera] homography is the scenario's camera (a perfect calibration)."""
    H = s.camera.homography()
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in H)
    path.write_text(f"[camera]\nhomography = [{rows}]\n")
    return path


@pytest.mark.slow
def test_live_publishes_ssl_packets_of_its_camera(tmp_path):
    """`visform live REC --calibration --publish ssl://...`: a packet per frame the loop took
    (after the start-up check's), frame numbers rising, the three robots yellow, each within
    10 mm of the recording run's truth at that frame (a 400 px/m camera: 4 px), t_capture
    before t_sent."""
    from test_ssl_vision import Listener

    from visform.io.ssl_vision import messages

    s = scenario.load("paper-experiment")
    subprocess.run([sys.executable, "-m", "visform", "run", "--duration", "2", "--no-video",
                    "--record", str(tmp_path / "cam.mkv"), "--out", str(tmp_path / "run")], check=True,
                   capture_output=True, timeout=300)
    cal = calibration_of(s, tmp_path / "cal.toml")
    rx = Listener()
    try:
        p = subprocess.run([sys.executable, "-m", "visform", "live", str(tmp_path / "cam.mkv"), "--dry-run",
                            "--no-video", "--calibration", str(cal), "--out", str(tmp_path / "live"),
                            "--publish", f"ssl://127.0.0.1:{rx.port}"], capture_output=True, text=True, timeout=120)
    finally:
        data = rx.close()
    assert p.returncode == 0, p.stderr
    pb = messages()
    frames = []
    for x in data:
        pkt = pb.SSL_WrapperPacket()
        pkt.ParseFromString(x)
        if pkt.HasField("detection"):
            frames.append(pkt.detection)
    assert len(frames) >= 15 and all(b.frame_number > a.frame_number for a, b in zip(frames, frames[1:]))
    assert all(sorted(r.robot_id for r in f.robots_yellow) == [1, 2, 3] and not f.robots_blue for f in frames)
    assert all(f.t_capture <= f.t_sent for f in frames)
    with (tmp_path / "run" / "log.csv").open() as fh:
        truth = list(csv.DictReader(fh))                     # a row per control step = per camera frame
    worst = max(math.hypot(r.x - 1000 * float(truth[f.frame_number][f"x{r.robot_id}"]),
                           r.y - 1000 * float(truth[f.frame_number][f"y{r.robot_id}"]))
                for f in frames for r in f.robots_yellow)
    assert worst <= 10.0, worst


# paper-experiment's robots and triangle on the floor (its image-plane goals at t = 0 through
# its camera, m), held still; the world-plane robot-law gains of the seed's simulations
FLOOR = """
name = "experiment-floor"
description = "paper-experiment's robots and triangle on the floor, for vision from SSL packets"
plane = "world"
duration = 30.0
seed = 1
arena = [-0.8, 0.8, -0.6, 0.6]

[timing]
physics_dt = 0.002
control_dt = 0.0333333333333333

[controller]
kg = [30, 30, 30, 30, 15, 15]
a = 50.0
u_max = 12.0

[formation]
desired = [-0.62375, 0.32625, -0.72125, 0.52125, -0.52625, 0.52125]
velocity = [0.0, 0.0]
""" + "".join(f"""
[[robots]]
id = {i}
pose = {pose}
gains = [1.0, 1.3, 2.7]
motor = {{ Kv = {kv}, Tv = {tv}, Kphi = {kphi}, Tphi = {tphi} }}
front = {front}
back = [235, 215, 40]
""" for i, pose, (kv, tv, kphi, tphi), front in [
    (1, [-0.52375, 0.02375, 1.5707963], (0.0119, 0.132, 0.17, 0.365), [220, 40, 40]),
    (2, [-0.64875, -0.12625, 0.0], (0.0119, 0.132, 0.17, 0.365), [40, 90, 230]),
    (3, [-0.37375, -0.10125, 3.1415926], (0.0128, 0.14, 0.22, 0.4), [40, 200, 60])])


@pytest.mark.slow
def test_rig_track_and_live_over_ssl_converge_as_run_does(tmp_path):
    """`visform rig paper-experiment` as the world; `visform track` of its camera stream
    publishing SSL packets (a calibration holding the rig's camera homography, a markers
    file with its robots' colours); `visform live ssl://...` of the same robots on the floor
    driving the rig. Against `visform run` of that floor scenario (ideal sensing): settle
    time within 1.3x; error norm within 5 mm after 25 s (2 px of the rig's 400 px/m
    camera); the rig's true positions within 1 cm of the goals. Real time in three processes:
    skipped when the rig's world itself ran below 0.8 of real time (the machine too loaded
    for the premise), with the ratio measured."""
    from rig_helpers import Rig

    floor = tmp_path / "floor.toml"
    floor.write_text(FLOOR)
    sw, s = scenario.load(str(floor)), scenario.load("paper-experiment")
    subprocess.run([sys.executable, "-m", "visform", "run", str(floor), "--no-video", "--out", str(tmp_path / "ref")],
                   check=True, capture_output=True, timeout=300)
    ref = json.loads((tmp_path / "ref" / "summary.json").read_text())
    cal = calibration_of(s, tmp_path / "cal.toml")
    markers = tmp_path / "markers.json"
    markers.write_text(json.dumps({"robots": [{"id": r.id, "front": list(r.front), "back": list(r.back)}
                                              for r in s.robots]}))
    port = free_udp_port()
    rig = Rig(tmp_path / "rig", "--link", "udp://127.0.0.1:0", duration=120)
    track = None
    try:
        track = subprocess.Popen([sys.executable, "-m", "visform", "track", rig.camera, "--calibration", str(cal),
                                  "--markers", str(markers), "--out", str(tmp_path / "track"),
                                  "--publish", f"ssl://127.0.0.1:{port}"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        poses = tmp_path / "track" / "poses.csv"
        end = time.monotonic() + 60.0
        while not poses.exists() and time.monotonic() < end and track.poll() is None:
            time.sleep(0.1)
        time.sleep(5.0)                      # track's first frames queue while it starts: let it catch up
        p = subprocess.run([sys.executable, "-m", "visform", "live", f"ssl://127.0.0.1:{port}", "--scenario",
                            str(floor), "--link", rig.link, "--duration", "27", "--out", str(tmp_path / "live")],
                           capture_output=True, text=True, timeout=180)
        assert p.returncode == 0, p.stderr
        track.send_signal(signal.SIGINT)
        track.communicate(timeout=30)
        rig.stop()
    finally:
        if track is not None and track.poll() is None:
            track.kill()
            track.communicate()
        rig.kill()
    truth = rig.truth()
    late = truth["wall"] > truth["wall"][0] + 5.0
    pace = np.diff(truth["t"][late][[0, -1]])[0] / np.diff(truth["wall"][late][[0, -1]])[0]
    if pace < 0.8:
        pytest.skip(f"the rig's world ran at {pace:.2f} of real time (machine too loaded for a real-time test)")
    sm = json.loads((tmp_path / "live" / "summary.json").read_text())
    with (tmp_path / "live" / "log.csv").open() as fh:
        log = list(csv.DictReader(fh))
    t = np.array([float(r["t"]) for r in log])
    norms = np.array([math.sqrt(sum(float(r[f"e{k}"]) ** 2 for k in range(1, 7))) for r in log])
    assert sm["settle_time"] is not None and sm["settle_time"] <= 1.3 * ref["settle_time"], \
        (sm["settle_time"], ref["settle_time"])
    assert np.max(norms[t > 25.0]) <= 0.005
    t_live = truth["wall"] - sm["live"]["t0_monotonic"]
    keep = (t_live >= 25.0) & (t_live <= sm["duration"])
    goal = sw.formation.at(0.0)[0]
    pos = np.stack([np.column_stack([truth[f"x{i}"][keep], truth[f"y{i}"][keep]]) for i in (1, 2, 3)], axis=1)
    assert np.max(np.linalg.norm(pos - goal, axis=2)) <= 0.01
    assert sum(sm["ssl"]["dropped"].values()) == 0 and sm["ssl"]["packets"] > 0.5 * sm["steps"]


def test_teams_and_a_lens_calibration_for_the_packets_robots(tmp_path):
    """The calibration's [teams] puts robot 2 in the blue team, where the sender has it; its
    lens (calibrated on another camera's 1280x720 frames) is no concern of a run on packets."""
    import pathlib

    s = scenario.load(SCENARIO)
    lens = pathlib.Path(scenario.__file__).parent.parent / "scenarios" / "lens" / "wide-lens.calibration.toml"
    cal = tmp_path / "rig.toml"
    cal.write_text(lens.read_text() + '\n[teams]\n2 = "blue"\n')
    port = free_udp_port()
    vision = Vision(port, s, s.timing.control_dt, teams=["blue" if r.id == 2 else "yellow" for r in s.robots])
    try:
        p = live(tmp_path / "out", f"ssl://127.0.0.1:{port}", "--dry-run", "--calibration", str(cal),
                 "--duration", "1")
    finally:
        vision.close()
    assert p.returncode == 0, p.stderr
    sm = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert sm["steps"] == 50 and max(sm["stopped_frames"]) == 0
