"""`visform live` end to end against `visform rig`, in two processes, all on
127.0.0.1: convergence as in `visform run`, a lossy link, SIGKILL of the
controller (the rig's watchdog stops the robots), an unreachable camera, and
a recorded file replayed with --dry-run. Every process is bounded."""

from __future__ import annotations

import gzip
import io
import json
import pathlib
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from rig_helpers import Rig, live, rows

from visform.camera.homography import unproject
from visform.common.errors import InputError
from visform.io.runlog import TIMING_COLUMNS, settle_time
from visform.sim import scenario

pytestmark = pytest.mark.slow

REFERENCE = pathlib.Path(__file__).parent / "data" / "reference-logs" / "paper-experiment.csv.gz"


def truth_vs_desired(s, rig: Rig, summary: dict, since: float) -> float:
    """Largest distance (m) over the rig's truth rows after live's t = `since`
    between each robot and its desired pixel position mapped back to the floor
    through the rig's true camera."""
    truth, H = rig.truth(), s.camera.homography()
    t_live = truth["wall"] - summary["live"]["t0_monotonic"]
    keep = (t_live >= since) & (t_live <= summary["duration"])
    worst = 0.0
    for t, k in zip(t_live[keep], np.flatnonzero(keep)):
        goal = unproject(H, s.formation.at(t)[0])
        pos = np.array([[truth[f"x{i}"][k], truth[f"y{i}"][k]] for i in range(1, s.n + 1)])
        worst = max(worst, float(np.max(np.linalg.norm(pos - goal, axis=1))))
    return worst


def test_rig_and_live_converge_as_run_does(tmp_path):
    s = scenario.load("paper-experiment")
    rig = Rig(tmp_path / "rig", "--link", "udp://127.0.0.1:0", duration=90)
    try:
        proc = live(tmp_path / "live", rig.camera, "--link", rig.link, "--duration", "27")
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        rig.stop()
    finally:
        rig.kill()
    summary = json.loads((tmp_path / "live" / "summary.json").read_text())
    log = rows(tmp_path / "live" / "log.csv")
    assert np.all(np.isnan(log["x1"])) and list(log)[-3:] == list(TIMING_COLUMNS)   # no truth; timing
    norms = np.linalg.norm(np.column_stack([log[f"e{k}"] for k in range(1, 7)]), axis=1)
    assert np.nanmax(norms[log["t"] > 25.0]) <= 2.0                         # converged within 2 px
    with gzip.open(REFERENCE, "rt") as fh:                                 # `visform run`'s own log
        ref = rows(io.StringIO(fh.read()))
    ref_norms = np.linalg.norm(np.column_stack([ref[f"e{k}"] for k in range(1, 7)]), axis=1)
    ref_settle = settle_time(ref["t"], ref_norms)
    assert summary["settle_time"] is not None and summary["settle_time"] <= 1.3 * ref_settle, \
        (summary["settle_time"], ref_settle)
    assert truth_vs_desired(s, rig, summary, since=25.0) <= 0.01           # the rig's truth: within 1 cm
    lat = summary["live"]["latency_ms"]
    assert lat is not None and summary["live"]["frames_received"] > 0.8 * summary["steps"]


class LossyProxy:
    """Forwards UDP datagrams from 127.0.0.1:port to `target`, dropping each
    with probability `loss` (seeded); stops with `close()`."""

    def __init__(self, target: tuple[str, int], loss: float, seed: int = 20):
        self.rng = np.random.default_rng(seed)
        self.target, self.loss = target, loss
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.forwarded = self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            if self.rng.random() < self.loss:
                self.dropped += 1
            else:
                out.sendto(data, self.target)
                self.forwarded += 1
        out.close()

    def close(self):
        self._stop.set()
        self._thread.join()
        self.sock.close()


def near_start(tmp_path) -> pathlib.Path:
    """paper-experiment with the robots starting 40-45 px from their goals
    (so a short run converges), as a scenario file both processes read."""
    text = scenario.builtin_path("paper-experiment").read_text()
    # goals at t = 0: (70, 109), (31, 31), (109, 31) px = (-0.625, 0.3275), (-0.7225, 0.5225),
    # (-0.5275, 0.5225) m through the 400 px/m camera centred on the origin
    for old, new in [("pose = [-0.52375, 0.02375, 1.5707963]", "pose = [-0.55, 0.25, 1.0]"),
                     ("pose = [-0.64875, -0.12625, 0.0]", "pose = [-0.65, 0.45, 0.3]"),
                     ("pose = [-0.37375, -0.10125, 3.1415926]", "pose = [-0.45, 0.44, 2.0]")]:
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "near.toml"
    path.write_text(text.replace('name = "paper-experiment"', 'name = "near-start"'))
    return path


def test_lossy_link_converges_and_sigkill_of_live_stops_every_robot(tmp_path):
    path = near_start(tmp_path)
    s = scenario.load(str(path))
    rig = Rig(tmp_path / "rig", "--link", "udp://127.0.0.1:0", duration=90, scenario=str(path))
    host, port = rig.link[len("udp://"):].rsplit(":", 1)
    proxy = LossyProxy((host, int(port)), loss=0.2)
    try:
        proc = live(tmp_path / "live", rig.camera, "--scenario", str(path),
                    "--link", f"udp://127.0.0.1:{proxy.port}", "--duration", "60")
        log = tmp_path / "live" / "log.csv"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:      # until 12 s of control
            time.sleep(0.2)
            if log.exists() and len(log.read_text().splitlines()) > 12 * 30:
                break
        assert proc.poll() is None, proc.communicate()[1]
        proc.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        proc.wait(timeout=10)
        report = rig.wait_for(lambda st: len({t["robot"] for t in st["watchdog_trips"]}) == 3, timeout=5)
        rig.stop()
    finally:
        proxy.close()
        rig.kill()
    assert 0.15 < proxy.dropped / (proxy.dropped + proxy.forwarded) < 0.25
    r = rows(log)
    t, norms = r["t"], np.linalg.norm(np.column_stack([r[f"e{k}"] for k in range(1, 7)]), axis=1)
    assert norms[0] > 20 and np.nanmax(norms[(t > t[-1] - 1.0)]) <= 2.0     # converged through the loss
    trips = [tr["wall"] - killed for tr in report["watchdog_trips"]]
    assert len(trips) == s.n and all(-0.1 < d <= 0.3 for d in trips), trips


def _exit_of_live(tmp_path, url) -> tuple[int, str, float]:
    start = time.monotonic()
    proc = live(tmp_path, url, "--dry-run")
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err, time.monotonic() - start


def test_unreachable_camera_is_exit_2_within_5_s(tmp_path):
    """A camera that accepts the connection and says nothing: exit 2 with one
    line within 5 s of trying (the baseline: the same command on a port that
    refuses at once, i.e. the interpreter's start and imports, on this machine now)."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    url = f"http://127.0.0.1:{listener.getsockname()[1]}/stream.mjpg"
    try:
        code, err, took = _exit_of_live(tmp_path / "a", url)
    finally:
        listener.close()
    code0, err0, baseline = _exit_of_live(tmp_path / "b", url)          # now refused
    for c, e in ((code, err), (code0, err0)):
        assert c == 2 and e.count("\n") == 1 and "cannot open the stream" in e and "Traceback" not in e
    assert took - baseline < 5.0, (took, baseline)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> pathlib.Path:
    """2 s of paper-experiment's camera, recorded losslessly by `visform run`."""
    d = tmp_path_factory.mktemp("rec")
    subprocess.run([sys.executable, "-m", "visform", "run", "--duration", "2", "--no-video",
                    "--record", str(d / "cam.mkv"), "--out", str(d / "run")], check=True, capture_output=True)
    return d / "cam.mkv"


def test_recorded_file_replays_in_real_time_with_dry_run(tmp_path, recording):
    rec = recording
    start = time.monotonic()
    proc = live(tmp_path / "live", str(rec), "--dry-run", "--duration", "30")   # the file ends first
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    commands = [line for line in out.splitlines() if line.startswith("seq=")]
    assert len(commands) >= 40 and commands[-1].endswith(" 1:+0.000,+0.000 2:+0.000,+0.000 3:+0.000,+0.000")
    assert " STOP " in commands[-1]
    summary = json.loads((tmp_path / "live" / "summary.json").read_text())
    assert summary["live"]["ended"].endswith("the source ended")          # the file ran out first
    assert 1.5 <= time.monotonic() - start                                 # 2 s of video, in real time
    assert 50 <= summary["steps"] < 30 * 30


def test_sigterm_stops_the_robots_three_times_and_keeps_the_outputs(tmp_path, recording):
    proc = live(tmp_path / "live", str(recording), "--dry-run", "--duration", "30")
    log = tmp_path / "live" / "log.csv"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (log.exists() and len(log.read_text().splitlines()) > 10):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "interrupted" in err
    commands = [line for line in out.splitlines() if line.startswith("seq=")]
    assert [(" STOP " in c) for c in commands[-4:]] == [False, True, True, True]
    summary = json.loads((tmp_path / "live" / "summary.json").read_text())
    assert summary["interrupted"] and summary["steps"] == len(log.read_text().splitlines()) - 1


def test_a_silent_camera_stops_every_robot_and_ends_the_run(tmp_path):
    """Frames for 1.5 s, then none (the server stays up): the run ends 0.5 s
    later with one line, exit 2, the robots stopped."""
    from visform.io.stream_server import StreamServer
    from visform.sim.camera_sensing import simulated_camera
    from visform.world import World

    s = scenario.load("paper-experiment")
    camera, _ = simulated_camera(s, World.from_scenario(s))
    frame = camera.capture(0.0).copy()
    server = StreamServer(0)
    first = threading.Event()
    stop = threading.Event()

    def publish():
        while not stop.is_set():
            server.publish_frame(frame)
            if server.clients and not first.is_set():
                first.set()
                end = time.monotonic() + 1.5
            if first.is_set() and time.monotonic() > end:
                return
            time.sleep(1 / 30)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        proc = live(tmp_path, f"{server.url}/stream.mjpg", "--dry-run", "--duration", "30")
        out, err = proc.communicate(timeout=60)
    finally:
        stop.set()
        thread.join()
        server.close()
    assert proc.returncode == 2, err
    assert "no frame for 0.5 s" in err and "every robot stopped" in err and "Traceback" not in err
    assert out.splitlines()[-1].endswith("STOP 1:+0.000,+0.000 2:+0.000,+0.000 3:+0.000,+0.000")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert 0.5 <= summary["duration"] < 10


def test_a_formation_file_replaces_the_scenarios_formation(tmp_path):
    from visform.apps.live import with_formation

    path = tmp_path / "f.toml"
    path.write_text('desired = [100, 100, 150, 100, 125, 140]\nvelocity = [2.0, 0.0]\nunits = "px"\nt0 = 1.0\n')
    s = with_formation(scenario.load("paper-experiment"), str(path))
    xi, xi_dot = s.formation.at(1.0)
    np.testing.assert_allclose(xi, [[100, 100], [150, 100], [125, 140]])
    np.testing.assert_allclose(xi_dot, [[2.0, 0.0]] * 3)
    path.write_text('desired = [0.1, 0.1, 0.2, 0.1, 0.15, 0.2]\nunits = "m"\n')
    with pytest.raises(InputError, match="in px"):
        with_formation(scenario.load("paper-experiment"), str(path))
