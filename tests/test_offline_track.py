"""`visform track` on video files and cameras: poses.csv as the spec
fixes it with world columns after the spec's, the formation error and figures
from --formation, dropped frames, and the fault cases end to end."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from visform.apps.cli import main
from visform.session.track import POSES_HEADER, WORLD_COLUMNS
from visform.io import sources as src_mod
from visform.vision import synthetic as sy

RED, YELLOW, BLUE, GREEN = (220, 40, 40), (235, 215, 40), (40, 90, 220), (40, 200, 60)
COLOURS = [(RED, YELLOW), (BLUE, GREEN)]
IDS = (7, 9)
MARKERS = {"robots": [{"id": i, "front": list(f), "back": list(b)} for i, (f, b) in zip(IDS, COLOURS)]}
SIZE = (240, 180)
N = 30
FPS = 30.0
SPEED = np.array([[2.0, 0.5], [-1.0, 1.0]])      # px per frame of robots 7 and 9
HEADING = np.array([0.25, 2.4])


def truth(k: float) -> np.ndarray:
    """Robot centres (2, 2) px at frame time k (frames; may be fractional)."""
    return np.array([[50.0, 60.0], [180.0, 70.0]]) + SPEED * k


def frame_at(k: float) -> np.ndarray:
    f = sy.floor(SIZE)
    sy.draw_robots(f, truth(k), HEADING, COLOURS)
    return f


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    d = tmp_path_factory.mktemp("video")
    path = d / "run.mkv"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), FPS, SIZE)
    for k in range(N):
        w.write(frame_at(k))
    w.release()
    markers = d / "markers.json"
    markers.write_text(json.dumps(MARKERS))
    return path, markers


def rows_of(path):
    with path.open() as fh:
        return list(csv.reader(fh))


def track(argv, capsys):
    code = main(["track", *map(str, argv)])
    return code, capsys.readouterr()


def test_video_file_gives_the_spec_poses_csv(video, tmp_path, capsys):
    path, markers = video
    out = tmp_path / "o"
    code, cap = track([path, "--markers", markers, "--out", out], capsys)
    assert code == 0, cap.err
    rows = rows_of(out / "poses.csv")
    assert tuple(rows[0]) == POSES_HEADER                       # exactly the spec's columns
    body = rows[1:]
    assert len(body) == N * 2
    for j, r in enumerate(body):
        k, i = divmod(j, 2)
        assert (int(r[0]), int(r[2]), r[3]) == (k, IDS[i], "1")
        assert float(r[1]) == pytest.approx(k / FPS, abs=0.5e-3)  # Matroska's 1 ms ticks
        assert np.hypot(float(r[4]) - truth(k)[i, 0], float(r[5]) - truth(k)[i, 1]) < 0.2
    # the filter's rate converges to the true speed (px/s) on this constant motion
    last = body[-2:]
    for i, r in enumerate(last):
        np.testing.assert_allclose([float(r[10]), float(r[11])], SPEED[i] * FPS, rtol=0.03)
    assert not (out / "errors.csv").exists() and not (out / "trajectories.png").exists()


# World metres -> pixels: 400 px/m, image v along world -y, origin at (120, 90) px.
H = [[400.0, 0.0, 120.0], [0.0, -400.0, 90.0], [0.0, 0.0, 1.0]]


def calibration(tmp_path):
    p = tmp_path / "cal.toml"
    p.write_text("[camera]\nhomography = [%s]\n" % ", ".join(str(r) for r in H))
    return p


@pytest.mark.parametrize("fourcc,ext", [("FFV1", ".mkv"), ("mp4v", ".mp4")])
def test_read_ahead_gives_the_bytes_of_the_sequential_path(tmp_path, capsys, monkeypatch, fourcc, ext):
    """poses.csv of `visform track` (frames decoded ahead, into reused arrays;
    on OpenCV's default FFmpeg threads and on one) byte for byte as when the
    frames are decoded one by one in the loop."""
    path = tmp_path / f"run{ext}"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), FPS, SIZE)
    for k in range(N):
        w.write(frame_at(k))
    w.release()
    markers = tmp_path / "markers.json"
    markers.write_text(json.dumps(MARKERS))
    code, cap = track([path, "--markers", markers, "--out", tmp_path / "ahead"], capsys)
    assert code == 0, cap.err
    code, cap = track([path, "--markers", markers, "--out", tmp_path / "one", "--decode-threads", "1"], capsys)
    assert code == 0, cap.err

    def sequential(source, **_):
        yield from source
    monkeypatch.setattr("visform.session.track.read_ahead", sequential)
    code, cap = track([path, "--markers", markers, "--out", tmp_path / "seq"], capsys)
    assert code == 0, cap.err
    ahead, one, seq = (tmp_path / d / "poses.csv" for d in ("ahead", "one", "seq"))
    assert len(rows_of(seq)) == 1 + N * len(IDS)
    assert ahead.read_bytes() == seq.read_bytes()
    assert one.read_bytes() == seq.read_bytes()


def test_negative_decode_threads_exit_2(video, tmp_path, capsys):
    path, markers = video
    code, cap = track([path, "--markers", markers, "--out", tmp_path / "o", "--decode-threads", "-1"], capsys)
    assert code == 2
    assert cap.err.count("\n") == 1 and "--decode-threads" in cap.err and "-1" in cap.err


def test_calibration_adds_world_columns_after_the_spec_columns(video, tmp_path, capsys):
    path, markers = video
    out = tmp_path / "o"
    code, cap = track([path, "--markers", markers, "--calibration", calibration(tmp_path), "--out", out], capsys)
    assert code == 0, cap.err
    rows = rows_of(out / "poses.csv")
    assert tuple(rows[0]) == POSES_HEADER + WORLD_COLUMNS
    assert WORLD_COLUMNS[:3] == ("x", "y", "theta")
    for r in rows[1:]:
        u, v, hd, uf, vf, hf = (float(r[c]) for c in (4, 5, 6, 7, 8, 9))
        x, y, th, xf, yf, thf = (float(c) for c in r[13:19])
        # closed form of this H: x = (u - 120)/400, y = -(v - 90)/400, and the
        # mirror (v down, y up) turns image heading h into world heading -h
        assert (x, y) == pytest.approx(((u - 120) / 400, -(v - 90) / 400), abs=1e-6)
        assert (xf, yf) == pytest.approx(((uf - 120) / 400, -(vf - 90) / 400), abs=1e-6)
        assert np.cos(th + hd) == pytest.approx(1.0, abs=1e-6) and np.cos(thf + hf) == pytest.approx(1.0, abs=1e-6)


def formation_file(tmp_path, text):
    p = tmp_path / "formation.toml"
    p.write_text(text)
    return p


def eq2(xi):
    """Seed eq. (2) for n = 2, written out: [x2-x1, y2-y1, mean x, mean y]."""
    return np.array([xi[1, 0] - xi[0, 0], xi[1, 1] - xi[0, 1], (xi[0, 0] + xi[1, 0]) / 2,
                     (xi[0, 1] + xi[1, 1]) / 2])


def test_pixel_formation_gives_errors_csv_and_figures(video, tmp_path, capsys):
    path, markers = video
    # robots named in the file's order 9, 7: the file's first pair is robot 9's
    form = formation_file(tmp_path, 'desired = [[150, 100], [60, 70]]\nvelocity = [3.0, -1.5]\n'
                                    'units = "px"\nt0 = 0.2\nrobots = [9, 7]\n')
    out = tmp_path / "o"
    code, cap = track([path, "--markers", markers, "--formation", form, "--out", out], capsys)
    assert code == 0, cap.err
    poses = rows_of(out / "poses.csv")[1:]
    errs = rows_of(out / "errors.csv")
    assert errs[0] == ["frame", "t", "e1", "e2", "e3", "e4"]
    assert len(errs) == N + 1
    for k, e in enumerate(errs[1:]):
        t = float(e[1])
        r7, r9 = poses[2 * k], poses[2 * k + 1]
        xi = np.array([[float(r7[7]), float(r7[8])], [float(r9[7]), float(r9[8])]])    # filtered u_f, v_f
        xi_d = np.array([[60.0, 70.0], [150.0, 100.0]]) + np.array([3.0, -1.5]) * (t - 0.2)
        np.testing.assert_allclose([float(x) for x in e[2:]], eq2(xi_d) - eq2(xi), atol=2e-4)
    for name in ("errors.png", "trajectories.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_world_formation_is_judged_in_metres(video, tmp_path, capsys):
    path, markers = video
    form = formation_file(tmp_path, 'desired = [0.0, 0.0, 0.2, 0.05]\nunits = "m"\n')
    out = tmp_path / "o"
    code, cap = track([path, "--markers", markers, "--formation", form, "--out", out], capsys)
    assert code == 2 and "needs a homography" in cap.err and cap.err.count("\n") == 1
    code, cap = track([path, "--markers", markers, "--formation", form, "--out", out,
                       "--calibration", calibration(tmp_path)], capsys)
    assert code == 0, cap.err
    poses = rows_of(out / "poses.csv")[1:]
    errs = rows_of(out / "errors.csv")[1:]
    k = N - 1
    xi = np.array([[float(c) for c in poses[2 * k + i][16:18]] for i in range(2)])      # x_f, y_f
    np.testing.assert_allclose([float(x) for x in errs[k][2:]],
                               eq2(np.array([[0.0, 0.0], [0.2, 0.05]])) - eq2(xi), atol=2e-6)


def test_scenario_as_formation_supplies_the_markers(tmp_path, capsys):
    # paper-experiment's robots (ids 1-3, their colours) drawn at its desired
    # pixel formation: no --markers needed, and the error is about zero.
    from visform.sim import scenario

    s = scenario.load("paper-experiment")
    d = tmp_path / "frames"
    d.mkdir()
    for k in range(6):
        f = sy.floor(s.camera.size)
        sy.draw_robots(f, s.formation.at(k / FPS)[0], np.zeros(3), [(r.front, r.back) for r in s.robots])
        cv2.imwrite(str(d / f"{k:03d}.png"), f)
    out = tmp_path / "o"
    code, cap = track([d, "--formation", "paper-experiment", "--out", out], capsys)
    assert code == 0, cap.err
    errs = np.array([[float(x) for x in r[2:]] for r in rows_of(out / "errors.csv")[1:]])
    assert errs.shape == (6, 6)
    # the filter starts at the first measurement with zero rate, then lags the
    # moving formation (10, 8.1 px/s) by a fraction of a pixel; relative errors
    # stay at the measurement error
    assert np.all(np.abs(errs[:, :4]) < 0.3) and np.all(np.abs(errs[:, 4:]) < 0.6)


@pytest.mark.parametrize("text,field", [
    ('desired = [1, 2, 3]\nunits = "px"\n', "desired: expected x, y pairs"),
    ('desired = [1, 2, 3, 4]\nunits = "inch"\n', "units: 'inch' is not one of px, m"),
    ('desired = [1, 2, 3, 4]\n', "units: missing"),
    ('desired = [1, 2, 3, 4]\nunits = "px"\nspeed = [1, 1]\n', "speed: unknown key"),
    ('desired = [1, 2, 3, 4]\nunits = "px"\nrobots = [7, 8]\n', "no robot 9 in the formation"),
    ('desired = [1, 2, 3, 4, 5, 6]\nunits = "px"\n', "the formation has 3 robots, 2 are tracked"),
])
def test_bad_formation_files_exit_2(video, tmp_path, capsys, text, field):
    path, markers = video
    form = formation_file(tmp_path, text)
    code, cap = track([path, "--markers", markers, "--formation", form, "--out", tmp_path / "o"], capsys)
    assert code == 2 and str(form) in cap.err and field in cap.err, cap.err
    assert cap.err.count("\n") == 1 and "Traceback" not in cap.err


def test_truncated_video_keeps_the_poses_decoded_before_the_fault(video, tmp_path, capsys):
    path, markers = video
    cut = tmp_path / "cut.mkv"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "o"
    code, cap = track([cut, "--markers", markers, "--out", out], capsys)
    assert code == 2 and "truncated or corrupt" in cap.err and cap.err.count("\n") == 1
    body = rows_of(out / "poses.csv")[1:]
    decoded = sum(1 for _ in iter_until_fault(cut))
    assert 0 < decoded < N and len(body) == 2 * decoded          # every decoded frame is written
    assert int(body[-1][0]) == decoded - 1


def iter_until_fault(path):
    from visform.common.errors import InputError
    try:
        yield from src_mod.VideoFile.open(path)
    except InputError:
        return


@pytest.mark.parametrize("content,message", [(b"", "empty file"), (b"plain text\n" * 30, "not a video file")])
def test_empty_and_text_files_exit_2(video, tmp_path, capsys, content, message):
    _, markers = video
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(content)
    code, cap = track([bad, "--markers", markers, "--out", tmp_path / "o"], capsys)
    assert code == 2 and message in cap.err and cap.err.count("\n") == 1


class StoppingCamera:
    """A stand-in capture device: `frames` frames (driver times 1/30 s apart), then no more."""

    def __init__(self, frames):
        self.frames, self.k = frames, 0

    def isOpened(self):
        return True

    def read(self, image=None):
        """As cv2.VideoCapture.read: into `image` when given (of the frame's shape)."""
        if self.k >= len(self.frames):
            return False, None
        self.k += 1
        frame = self.frames[self.k - 1]
        if image is None:
            return True, frame.copy()
        image[...] = frame
        return True, image

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return 1000.0 * (self.k - 1) / FPS
        return FPS if prop == cv2.CAP_PROP_FPS else 0.0

    def release(self):
        pass


def test_camera_that_stops_ends_cleanly_with_what_was_tracked(video, tmp_path, capsys, monkeypatch):
    _, markers = video
    frames = [frame_at(k) for k in range(12)]
    monkeypatch.setattr(src_mod.cv2, "VideoCapture", lambda *a, **k: StoppingCamera(frames))
    out = tmp_path / "o"
    code, cap = track(["cam:0", "--markers", markers, "--out", out], capsys)
    assert code == 0
    assert "cam:0: the camera stopped delivering frames after 12 frames" in cap.err
    body = rows_of(out / "poses.csv")[1:]
    assert len(body) == 24 and all(r[3] == "1" for r in body)
    np.testing.assert_allclose([float(r[1]) for r in body[::2]], np.arange(12) / FPS, atol=1e-6)   # t: 6 decimals


class GappyFile(StoppingCamera):
    """A stand-in for a file decoder whose container times jump over dropped frames."""

    def __init__(self, times):
        super().__init__([frame_at(t * FPS) for t in times])
        self.times = times

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return 1000.0 * self.times[self.k - 1]
        return {cv2.CAP_PROP_FPS: FPS, cv2.CAP_PROP_FRAME_COUNT: len(self.times),
                cv2.CAP_PROP_FRAME_WIDTH: SIZE[0], cv2.CAP_PROP_FRAME_HEIGHT: SIZE[1]}.get(prop, 0.0)


def test_dropped_frames_are_coasted_over(video, tmp_path, capsys, monkeypatch):
    # 20 frames at 30 frames/s, then 3 frames missing (t jumps by 4 periods),
    # then 10 more: the robots keep moving at constant speed, so a filter that
    # predicts over the real gap sees no residual and keeps the true rate.
    _, markers = video
    times = list(np.arange(20) / FPS) + list((np.arange(10) + 23) / FPS)
    path = tmp_path / "gap.mkv"
    path.write_bytes(b"stand-in")
    monkeypatch.setattr(src_mod.cv2, "VideoCapture", lambda *a, **k: GappyFile(times))
    out = tmp_path / "o"
    code, cap = track([path, "--markers", markers, "--out", out], capsys)
    assert code == 0, cap.err
    body = rows_of(out / "poses.csv")[1:]
    np.testing.assert_allclose([float(r[1]) for r in body[::2]], times, atol=1e-6)
    after = body[2 * 20]                                  # robot 7, the first frame after the gap
    np.testing.assert_allclose([float(after[10]), float(after[11])], SPEED[0] * FPS, rtol=0.03)
    np.testing.assert_allclose([float(after[7]), float(after[8])], truth(23)[0], atol=0.1)


@pytest.mark.parametrize("assignment", ["optimal", "fixed"])
def test_scenario_formation_plan_switches_and_assigns(tmp_path, capsys, assignment):
    # A scenario whose [formation] is a plan: a small triangle, then from 0.1 s
    # a twice larger one turned by 60 deg. The robots sit still on the second
    # triangle's slots, each on its neighbour's slot: far from the first
    # triangle before the switch; after it, with optimal assignment, every
    # robot is assigned the slot it stands on (error about 0), with fixed
    # assignment it stays one slot off.
    from visform.sim import scenario

    text = scenario.builtin_path("paper-experiment").read_text().replace(
        "desired = [70.0, 109.0, 31.0, 31.0, 109.0, 31.0]\nvelocity = [10.0, 8.1]\n",
        f'shape = "polygon"\nsides = 3\nsize = 60.0\ncentre = [320.0, 240.0]\n'
        f'assignment = "{assignment}"\n[[formation.switch]]\nat = 0.1\nshape = "polygon"\nsides = 3\n'
        f'size = 120.0\nrotation = 60.0\n')
    path = tmp_path / "plan.toml"
    path.write_text(text)
    s = scenario.load(str(path))
    _, later, _ = s.formation.slots(1.0)
    stand = later[[1, 2, 0]]                  # robot i on slot i + 1
    d = tmp_path / "frames"
    d.mkdir()
    for k in range(8):
        f = sy.floor(s.camera.size)
        sy.draw_robots(f, stand, np.zeros(3), [(r.front, r.back) for r in s.robots])
        cv2.imwrite(str(d / f"{k:03d}.png"), f)
    out = tmp_path / "o"
    code, cap = track([d, "--formation", path, "--out", out], capsys)
    assert code == 0, cap.err
    rows = rows_of(out / "errors.csv")[1:]
    t = np.array([float(r[1]) for r in rows])
    errs = np.abs(np.array([[float(x) for x in r[2:]] for r in rows]))
    before, after = errs[t < 0.1 - 1e-9], errs[t >= 0.1 - 1e-9]
    assert len(before) == 3 and len(after) == 5
    assert np.all(before[:, :4].max(axis=1) > 30)        # the first triangle: far from it
    if assignment == "optimal":
        assert after.max() < 0.3                          # each robot on the slot assigned at the switch
    else:
        assert np.all(after[:, :4].max(axis=1) > 30)      # robot i still goes to slot i
