"""`visform track FILE FILE --calibration FILE`: two synchronised recordings
of one floor (one per camera), matched by their frames' times and fused into
floor poses; a file that ends early is reported and its robots coast; bad
input of several sources is one line, exit 2."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from floor_helpers import calibrated, live_scenario, two_camera_scenario

from visform.apps import cli
from visform.camera.render import Renderer
from visform.report.overlay import open_writer
from visform.sim import scenario

FPS = 30.0


def truth(k: int) -> np.ndarray:
    """Robot 1 crosses the seam along y = -0.4 at 0.6 m/s; robot 2 stays in
    camera 1's view only, robot 3 in camera 2's only."""
    t = k / FPS
    return np.array([[-0.9 + 0.6 * t, -0.4, 0.0], [-1.3, 0.35, 1.0], [1.3, 0.35, -2.0]])


def record(s, tmp_path, frames=(60, 40)) -> list[str]:
    """Each camera's FFV1 recording of the same world, camera 2's cut short."""
    colours = [(r.front, r.back) for r in s.robots]
    paths = []
    for cam, count in zip(s.cameras, frames):
        renderer = Renderer(cam, s.markers, colours, s.effects, s.seed, arena=s.arena)
        path = tmp_path / f"cam{cam.id}.mkv"
        writer = open_writer(path, FPS, cam.size, "FFV1")
        for k in range(count):
            writer.write(renderer.render(truth(k), k / FPS))
        writer.release()
        paths.append(str(path))
    return paths


def columns(path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


@pytest.mark.slow
def test_two_recordings_are_matched_by_time_and_fused_on_the_floor(tmp_path, capsys):
    s = two_camera_scenario()
    cal = calibrated(s, tmp_path)
    files = record(s, tmp_path)
    capsys.readouterr()
    out = tmp_path / "track"
    markers = str(_markers(s, tmp_path))
    assert cli.main(["track", *files, "--calibration", cal, "--markers", markers, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "tracked 60 steps of 2 cameras, 3 robots" in printed
    assert "camera 1 (" in printed and "60 frames" in printed
    assert "camera 2 (" in printed and "40 frames" in printed and "ended at t = 1.300 s, its robots coasted" in printed

    head, rows = columns(out / "poses.csv")
    assert head[:13] == ["frame", "t", "robot", "detected", "u", "v", "heading", "u_f", "v_f", "heading_f",
                         "du", "dv", "dheading"]
    assert head[13:] == ["x", "y", "theta", "x_f", "y_f", "theta_f", "cameras"]
    col = {k: i for i, k in enumerate(head)}
    for r in rows:
        step, robot = int(r[col["frame"]]), int(r[col["robot"]])
        assert all(r[col[c]] == "" for c in head[4:13])          # no one image plane
        if step < 40:                                             # every robot seen while both files run
            assert r[col["detected"]] == "1"
            xy = np.array([float(r[col["x"]]), float(r[col["y"]])])
            assert np.linalg.norm(xy - truth(step)[robot - 1, :2]) <= 0.003, (step, robot, xy)
            by = r[col["cameras"]]
            assert by == {1: "1", 2: "1", 3: "2"}[robot] or (robot == 1 and by in ("1+2", "2"))
        elif robot == 3:                                          # camera 2 ended: robot 3 unseen, coasting
            assert r[col["detected"]] == "0" and r[col["cameras"]] == "" and r[col["x"]] == ""
        elif robot == 2:
            assert r[col["cameras"]] == "1"
    overlap = [r for r in rows if int(r[col["robot"]]) == 1 and r[col["cameras"]] == "1+2"]
    assert len(overlap) >= 20                                     # robot 1 across the overlap, seen by both

    head, dets = columns(out / "detections.csv")
    assert head == ["frame", "t", "camera", "source_frame", "robot", "u", "v", "heading", "x", "y", "theta", "weight"]
    both: dict[int, dict[int, np.ndarray]] = {}
    for r in dets:
        if r[4] == "1":
            both.setdefault(int(r[0]), {})[int(r[2])] = np.array([float(r[8]), float(r[9])])
    gaps = [np.linalg.norm(d[1] - d[2]) for d in both.values() if len(d) == 2]
    assert len(gaps) >= 20 and max(gaps) <= 0.003                 # the two cameras agree within 3 mm


@pytest.mark.parametrize("case, message", [
    ("three", "3 sources but the calibration has 2 cameras"),
    ("one-camera", "2 sources but the calibration has one [camera]"),
    ("no-calibration", "2 sources need a calibration file with a [[cameras]] list"),
    ("explain", "--explain: tracks one source"),
    ("lens-only", "camera 2 has no calibrated homography (source 2 is camera 2)"),
    ("size", "camera 2 was calibrated on 640x480 frames, source 2 gives 1280x720"),
])
def test_bad_several_source_input_is_one_line_exit_2(tmp_path, capsys, case, message):
    s = two_camera_scenario()
    cal = calibrated(s, tmp_path)
    files = record(s, tmp_path, frames=(3, 3))
    markers = ["--markers", str(_markers(s, tmp_path))]
    argv = ["track", *files, "--calibration", cal, "--out", str(tmp_path / "o"), *markers]
    if case == "three":
        argv = ["track", *files, files[0], "--calibration", cal, "--out", str(tmp_path / "o"), *markers]
    elif case == "one-camera":
        one = tmp_path / "one.toml"
        assert cli.main(["calibrate", "camera", "--points", str(tmp_path / "cam1.csv"), "--out", str(one)]) == 0
        argv[argv.index(cal)] = str(one)
    elif case == "no-calibration":
        argv = ["track", *files, "--out", str(tmp_path / "o"), *markers]
    elif case == "explain":
        argv.append("--explain")
    elif case in ("lens-only", "size"):         # camera 2's entry: a lens and no homography, or other frames
        from visform.calibrate.file import read_calibration, write_cameras

        H = read_calibration(cal).camera_of(2).homography.tolist()
        entry = ({"id": 2, "camera_matrix": [[900.0, 0.0, 639.5], [0.0, 900.0, 359.5], [0.0, 0.0, 1.0]],
                  "distortion": [-0.1, 0.0, 0.0, 0.0, 0.0], "image_size": [1280, 720]} if case == "lens-only"
                 else {"id": 2, "homography": H, "image_size": [640, 480]})
        write_cameras(cal, [entry])
    capsys.readouterr()
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


def _markers(s, tmp_path):
    path = tmp_path / "markers.json"
    path.write_text(json.dumps({"robots": [{"id": r.id, "front": list(r.front), "back": list(r.back)}
                                           for r in s.robots]}))
    return path


def published(s, tmp_path, scheme: str, frames: int, datagrams: int) -> list[bytes]:
    """`visform track` of the two cameras' recordings (`frames` each; their
    calibration from clicked marks) with --publish SCHEME://127.0.0.1:PORT:
    the first `datagrams` datagrams it sent (5 s each at most)."""
    import socket

    cal = calibrated(s, tmp_path)
    files = record(s, tmp_path, frames=(frames, frames))
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(5.0)
    try:
        port = listener.getsockname()[1]
        assert cli.main(["track", *files, "--calibration", cal, "--markers", str(_markers(s, tmp_path)),
                         "--publish", f"{scheme}://127.0.0.1:{port}", "--out", str(tmp_path / "t")]) == 0
        return [listener.recv(65536) for _ in range(datagrams)]
    finally:
        listener.close()


@pytest.mark.slow
def test_a_recorded_run_of_two_cameras_tracks_back_to_its_truth(tmp_path, capsys):
    """`visform run --record cam.mkv` of a two-camera scenario records both
    cameras (cam.mkv, cam.cam2.mkv); tracking the two files finds every robot
    where the run's world had it (its log's true poses), within 3 mm."""
    path = live_scenario(tmp_path)
    rec = tmp_path / "cam.mkv"
    assert cli.main(["run", path, "--duration", "2", "--no-video", "--record", str(rec),
                     "--out", str(tmp_path / "run")]) == 0
    files = [str(rec), str(tmp_path / "cam.cam2.mkv")]
    markers = _markers(scenario.load(path), tmp_path)
    capsys.readouterr()
    out = tmp_path / "track"
    assert cli.main(["track", *files, "--calibration", str(tmp_path / "cal.toml"), "--markers", str(markers),
                     "--out", str(out)]) == 0
    assert "tracked 30 steps of 2 cameras" in capsys.readouterr().out
    head, log = columns(tmp_path / "run" / "log.csv")
    lc = {k: i for i, k in enumerate(head)}
    head, rows = columns(out / "poses.csv")
    col = {k: i for i, k in enumerate(head)}
    worst = 0.0
    for r in rows:
        step, robot = int(r[col["frame"]]), int(r[col["robot"]])
        assert r[col["detected"]] == "1", (step, robot)
        true = np.array([float(log[step][lc[f"x{robot}"]]), float(log[step][lc[f"y{robot}"]])])
        worst = max(worst, float(np.linalg.norm(np.array([float(r[col["x"]]), float(r[col["y"]])]) - true)))
    assert worst <= 0.003, worst



def test_the_floor_poses_are_published_a_json_line_a_step(tmp_path, capsys):
    """--publish udp://127.0.0.1:PORT with two files: one JSON line per step,
    the pixel keys null (no one image), the floor poses those of poses.csv."""
    lines = [json.loads(d) for d in published(two_camera_scenario(), tmp_path, "udp", frames=8, datagrams=8)]
    head, rows = columns(tmp_path / "t" / "poses.csv")
    col = {k: i for i, k in enumerate(head)}
    assert [m["frame"] for m in lines] == list(range(8))
    for m in lines:
        for r in m["robots"]:
            row = next(x for x in rows if int(x[col["frame"]]) == m["frame"] and int(x[col["robot"]]) == r["id"])
            assert r["detected"] and r["u"] is None and r["u_f"] is None
            assert r["x"] == pytest.approx(float(row[col["x"]]), abs=1e-6)
            assert r["y_f"] == pytest.approx(float(row[col["y_f"]]), abs=1e-6)


def test_the_floor_poses_go_out_as_ssl_vision_packets(tmp_path):
    """--publish ssl://127.0.0.1:PORT with two files: the geometry packet's
    field spans both views; each detection packet holds every robot at its
    fused floor position (mm)."""
    from visform.io.ssl_vision import messages

    packets = []
    for data in published(two_camera_scenario(), tmp_path, "ssl", frames=4, datagrams=5):   # geometry, 4 detections
        p = messages().SSL_WrapperPacket()
        p.ParseFromString(data)
        packets.append(p)
    geometry = [p for p in packets if p.HasField("geometry")]
    detections = [p.detection for p in packets if p.HasField("detection")]
    assert len(geometry) == 1 and len(detections) == 4
    assert geometry[0].geometry.field.field_length > 4000          # both views: about 4.6 m along x
    for k, d in enumerate(detections):
        got = {r.robot_id: (r.x, r.y) for r in d.robots_yellow}
        assert sorted(got) == [1, 2, 3]
        for rid, (x, y) in got.items():
            assert np.hypot(x - 1000 * truth(k)[rid - 1, 0], y - 1000 * truth(k)[rid - 1, 1]) < 3.0   # mm
