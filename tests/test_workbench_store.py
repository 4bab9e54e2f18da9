"""The workbench's store: each mode's clicks are written as the file its
command reads, and those readers (calibrate colours' read_clicks, calibrate
camera's read_points_csv and read_lines_csv, track's read_roi_file, the
dataset reader and `visform eval`) take them; a reopened store has every
click again; a bad change is one InputError line and changes no file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from visform.apps.evaluate import evaluate
from visform.apps.workbench.frames import FrameStore
from visform.apps.workbench.store import FILES, MODES, Store
from visform.calibrate.camera import read_points_csv
from visform.calibrate.colours import read_clicks
from visform.calibrate.plumbline import read_lines_csv
from visform.common.errors import InputError
from visform.io.dataset import read_dataset
from visform.session.resolver import read_roi_file

ROOT = Path(__file__).resolve().parents[1]
NOISY = ROOT / "datasets" / "noisy"
HALF_SPACING = 9.0          # px: the labeller's two clicks this far either side of the centre


@pytest.fixture()
def bench(tmp_path):
    frames = FrameStore.open(str(NOISY), tmp_path / "out")
    return frames, Store.of(frames, tmp_path / "out")


def _snapshot(out: Path) -> dict:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def _marks(u, v, heading, half=HALF_SPACING):
    d = half * np.array([math.cos(heading), math.sin(heading)])
    return [float(u - d[0]), float(v - d[1])], [float(u + d[0]), float(v + d[1])]


def test_robot_clicks_are_the_clicks_csv_of_calibrate_colours(bench):
    frames, store = bench
    store.apply("robots", {"op": "add", "item": {"frame": 3, "robot": 2, "u": 100.25, "v": 200.5}})
    store.apply("robots", {"op": "add", "item": {"frame": 0, "robot": 1, "u": 10, "v": 20}})
    store.apply("robots", {"op": "add", "item": {"frame": 3, "robot": 2, "u": 101.0, "v": 201.0}})   # replaces
    state = store.apply("robots", {"op": "add", "item": {"frame": 29, "robot": 4, "u": 639.4, "v": 479.4}})
    assert state["robots"] == [{"frame": 3, "robot": 2, "u": 101.0, "v": 201.0},
                               {"frame": 0, "robot": 1, "u": 10.0, "v": 20.0},
                               {"frame": 29, "robot": 4, "u": 639.4, "v": 479.4}]
    got = read_clicks(store.path("robots"), [1, 2, 3, 4], frames.size)
    assert [(s.frame, s.robot, s.uv) for s in got] == [(3, 2, (101.0, 201.0)), (0, 1, (10.0, 20.0)),
                                                      (29, 4, (639.4, 479.4))]
    # robot 3's colours (worn by no other robot) were never clicked: said, one line per colour
    assert state["problems"]["robots"] == [f"colour {c}: no robot wearing it clicked yet (calibrate colours "
                                           "needs one)" for c in ([40, 200, 60], [40, 200, 220])]
    state = store.apply("robots", {"op": "delete", "index": 1})
    assert [it["robot"] for it in state["robots"]] == [2, 4]
    assert [s.robot for s in read_clicks(store.path("robots"), [1, 2, 3, 4], frames.size)] == [2, 4]


def test_floor_points_lines_and_roi_are_read_by_their_commands(bench, tmp_path):
    frames, store = bench
    world = [(0.0, 0.0), (0.3, 0.0), (0.3, 0.2), (0.0, 0.2), (0.15, 0.1)]
    for (x, y), (u, v) in zip(world, [(320, 240), (440, 238), (441, 160), (321, 161), (380.5, 200.25)]):
        state = store.apply("floor", {"op": "add", "item": {"frame": 2, "x": x, "y": y, "u": u, "v": v}})
    assert state["problems"]["floor"] == []
    w, i = read_points_csv(store.path("floor"))
    assert np.array_equal(w, np.array(world)) and np.allclose(i[-1], [380.5, 200.25], atol=0)
    store.apply("floor", {"op": "set", "index": 0, "item": {"x": 0.001, "y": -0.002, "u": 319.5, "v": 240.5}})
    w, i = read_points_csv(store.path("floor"))
    assert np.allclose(w[0], [0.001, -0.002], atol=1e-12) and np.allclose(i[0], [319.5, 240.5], atol=0)
    for line, pts in enumerate([[(10, 10), (100, 12), (200, 15), (300, 19)], [(20, 400), (22, 300), (25, 200)]]):
        for u, v in pts:
            state = store.apply("lines", {"op": "add", "item": {"frame": 1, "line": line, "u": u, "v": v}})
    lines = read_lines_csv(store.path("lines"))
    assert sorted(lines) == [0, 1] and lines[0].shape == (4, 2) and np.allclose(lines[1][2], [25, 200])
    assert state["problems"]["lines"] == []
    state = store.apply("lines", {"op": "add", "item": {"line": 2, "u": 5, "v": 5}})
    assert state["problems"]["lines"] == ["line 2: 1 point(s), a line needs at least 3"]
    assert state["lines"][-1]["frame"] is None
    for u, v in [(40, 20), (600, 20), (600, 460), (40, 460)]:
        state = store.apply("roi", {"op": "add", "item": {"u": u, "v": v}})
    assert np.allclose(read_roi_file(store.path("roi"), frames.size), [[40, 20], [600, 20], [600, 460], [40, 460]])
    assert state["problems"]["roi"] == []


def test_labels_are_a_dataset_that_visform_eval_scores(bench):
    """Labels clicked at the dataset's own truth (back and front marks either
    side of the labelled centre along the labelled heading) for 10 frames:
    `visform eval` of the written dataset scores as the tracker does on the
    truth (recall 1, median position error under 0.5 px, the issue's bound)."""
    frames, store = bench
    ds = read_dataset(NOISY)
    chosen = [21, 4, 5, 6, 7, 8, 9, 10, 11, 3]        # out of order: the dataset is kept in source order
    for f in chosen:
        rows = ds.labels.rows(f)
        for r, u, v, h, seen in zip(ds.labels.robot[rows], ds.labels.u[rows], ds.labels.v[rows],
                                    ds.labels.heading[rows], ds.labels.visible[rows]):
            back, front = _marks(u, v, h)
            item = {"frame": f, "robot": int(r), "visible": int(seen), "back": back, "front": front}
            state = store.apply("labels", {"op": "add", "item": item})
    assert state["problems"]["labels"] == []
    out = read_dataset(store.labels_dir)
    assert out.n_frames == 10 and [r.id for r in out.robots] == [1, 2, 3, 4]
    assert np.allclose(out.homography, ds.homography)                       # the source's own
    meta = json.loads((store.labels_dir / "meta.json").read_text())
    assert meta["source_frames"] == sorted(chosen)
    for k, f in enumerate(sorted(chosen)):
        assert np.array_equal(out.frame(k), ds.frame(f))                    # lossless copies, in source order
        mine, theirs = out.labels.rows(k), ds.labels.rows(f)
        assert np.allclose(out.labels.u[mine], ds.labels.u[theirs], atol=1e-4)      # 4 decimals written
        assert np.allclose(out.labels.heading[mine], ds.labels.heading[theirs], atol=1e-5)
    m = evaluate(store.labels_dir)
    assert m["frames"] == 10 and m["recall"] == 1.0 and m["false_detections"] == 0
    assert m["pos_err_px"]["median"] < 0.5


def test_label_forms_hidden_robots_and_renumbering(bench):
    frames, store = bench
    ds = read_dataset(NOISY)
    store.apply("labels", {"op": "add", "item": {"frame": 20, "robot": 1, "visible": 1, "back": [100, 100],
                                                  "front": [100, 90]}})
    state = store.apply("labels", {"op": "add", "item": {"frame": 5, "robot": 2, "visible": 1, "u": 50.5,
                                                          "v": 60.25, "heading": 4.0}})
    store.apply("labels", {"op": "add", "item": {"frame": 5, "robot": 3, "visible": 0}})
    second, first = state["labels"]                                     # by frame, then robot
    assert (first["u"], first["v"]) == (100.0, 95.0) and first["heading"] == pytest.approx(-math.pi / 2, abs=1e-6)
    assert second["heading"] == pytest.approx(4.0 - 2 * math.pi, abs=1e-6)      # wrapped
    out = read_dataset(store.labels_dir)
    assert out.n_frames == 2 and np.array_equal(out.frame(1), ds.frame(20))
    assert list(out.labels.visible) == [True, False, True] and math.isnan(out.labels.u[1])
    assert list(out.labels.frame) == [0, 0, 1]
    state = store.apply("labels", {"op": "delete", "index": 0})
    state = store.apply("labels", {"op": "delete", "index": 0})          # frame 5 has no label left
    out = read_dataset(store.labels_dir)
    assert out.n_frames == 1 and np.array_equal(out.frame(0), ds.frame(20))
    assert not (store.labels_dir / "frames" / "000001.png").exists()
    assert "robots 2, 3, 4 not labelled" in state["problems"]["labels"][0]
    store.apply("labels", {"op": "clear"})
    assert not store.labels_dir.exists()


def test_a_reopened_store_has_every_click_again(bench, tmp_path):
    frames, store = bench
    store.apply("robots", {"op": "add", "item": {"frame": 3, "robot": 2, "u": 100.123456, "v": 200.5}})
    store.apply("floor", {"op": "add", "item": {"frame": 4, "x": 0.123456789012, "y": -1.5, "u": 1, "v": 2}})
    store.apply("floor", {"op": "add", "item": {"x": 2, "y": 3, "u": 10, "v": 20}})
    store.apply("lines", {"op": "add", "item": {"frame": 7, "line": 1, "u": 5.5, "v": 6.5}})
    store.apply("roi", {"op": "add", "item": {"u": 7, "v": 8}})
    store.apply("labels", {"op": "add", "item": {"frame": 9, "robot": 4, "visible": 1, "back": [10.33333, 20],
                                                  "front": [30, 40.77777]}})
    store.apply("labels", {"op": "add", "item": {"frame": 9, "robot": 1, "visible": 0}})
    before = store.state()
    again = Store.of(frames, tmp_path / "out")
    assert again.state() == before
    # a hand-edited points.csv: its rows count, the frames they were clicked on are no longer known
    path = again.path("floor")
    path.write_text(path.read_text() + "0.5,0.5,30,40\n")
    floor = Store.of(frames, tmp_path / "out").state()["floor"]
    assert [p["frame"] for p in floor] == [None, None, None] and floor[2]["u"] == 30.0


BAD = [
    ("robots", {"op": "add", "item": {"frame": 3, "robot": 2, "u": 640.0, "v": 10}}, "off the 640x480 frame"),
    ("robots", {"op": "add", "item": {"frame": 30, "robot": 2, "u": 1, "v": 1}}, "has 30 frames"),
    ("robots", {"op": "add", "item": {"frame": 3, "robot": 7, "u": 1, "v": 1}}, "robot 7: unknown"),
    ("robots", {"op": "add", "item": {"frame": 3, "robot": 1, "u": float("nan"), "v": 1}}, "finite"),
    ("robots", {"op": "add", "item": {"frame": 3, "robot": 1, "u": "1", "v": 1}}, "expected a number"),
    ("robots", {"op": "add", "item": {"frame": 3, "robot": 1, "u": 1, "v": 1, "path": "x"}}, "unknown key"),
    ("robots", {"op": "add", "item": {"frame": 3, "u": 1, "v": 1}}, "robot: missing"),
    ("robots", {"op": "add", "item": [1, 2]}, "expected an object"),
    ("robots", {"op": "move", "item": {}}, "op"),
    ("robots", {"op": "delete", "index": 5}, "index 5"),
    ("robots", {"op": "delete"}, "index: missing"),
    ("robots", {"op": "clear", "index": 0}, "unknown key"),
    ("robots", "add", "expected an object"),
    ("floor", {"op": "add", "item": {"x": 1, "y": 2e6, "u": 1, "v": 1}}, "beyond"),
    ("floor", {"op": "add", "item": {"x": True, "y": 2, "u": 1, "v": 1}}, "expected a number"),
    ("lines", {"op": "add", "item": {"line": -1, "u": 1, "v": 1}}, "line numbers"),
    ("lines", {"op": "add", "item": {"line": 1.5, "u": 1, "v": 1}}, "expected an integer"),
    ("labels", {"op": "add", "item": {"frame": 1, "robot": 1, "visible": 1}}, "back and front"),
    ("labels", {"op": "add", "item": {"frame": 1, "robot": 1, "visible": 1, "back": [1, 1]}}, "both marks"),
    ("labels", {"op": "add", "item": {"frame": 1, "robot": 1, "visible": 1, "back": [1, 1], "front": [1.5, 1]}},
     "px apart"),
    ("labels", {"op": "add", "item": {"frame": 1, "robot": 1, "visible": 2}}, "visible"),
    ("labels", {"op": "add", "item": {"frame": 1, "robot": 1, "visible": 1, "back": [1, 1], "front": [9, 1],
                                      "u": 7}}, "disagrees"),
    ("mode", {"op": "clear"}, "mode"),
    ("../x", {"op": "clear"}, "mode"),
]


@pytest.mark.parametrize("mode,change,message", BAD, ids=[f"{i}-{b[0]}" for i, b in enumerate(BAD)])
def test_a_bad_change_is_one_line_and_changes_no_file(bench, tmp_path, mode, change, message):
    frames, store = bench
    store.apply("robots", {"op": "add", "item": {"frame": 3, "robot": 2, "u": 100, "v": 200}})
    store.apply("labels", {"op": "add", "item": {"frame": 1, "robot": 2, "visible": 0}})
    before, state = _snapshot(tmp_path / "out"), store.state()
    with pytest.raises(InputError, match=message) as e:
        store.apply(mode, change)
    assert "\n" not in str(e.value)
    assert _snapshot(tmp_path / "out") == before and store.state() == state


def test_a_set_may_not_repeat_a_robot_in_a_frame(bench):
    _, store = bench
    store.apply("robots", {"op": "add", "item": {"frame": 3, "robot": 2, "u": 100, "v": 200}})
    store.apply("robots", {"op": "add", "item": {"frame": 3, "robot": 1, "u": 10, "v": 20}})
    with pytest.raises(InputError, match="already clicked"):
        store.apply("robots", {"op": "set", "index": 1, "item": {"frame": 3, "robot": 2, "u": 1, "v": 2}})


def test_no_markers_no_robot_clicks(tmp_path):
    store = Store(tmp_path, (320, 240), 10, None)
    with pytest.raises(InputError, match="--markers FILE"):
        store.apply("robots", {"op": "add", "item": {"frame": 0, "robot": 1, "u": 1, "v": 1}})
    store.apply("floor", {"op": "add", "item": {"x": 0, "y": 0, "u": 1, "v": 1}})    # the other modes work
    assert set(store.state()) == set(MODES) | {"files", "problems"}
    assert store.state()["files"] == FILES


def test_a_live_store_follows_the_captured_count(tmp_path):
    count = {"n": None}
    store = Store(tmp_path, (320, 240), lambda: count["n"], [1])
    with pytest.raises(InputError, match="no frame captured yet"):
        store.apply("robots", {"op": "add", "item": {"frame": 0, "robot": 1, "u": 1, "v": 1}})
    count["n"] = 1
    store.apply("robots", {"op": "add", "item": {"frame": 0, "robot": 1, "u": 1, "v": 1}})


def test_a_broken_file_on_reopening_names_its_line(tmp_path):
    (tmp_path / "clicks.csv").write_text("frame,robot,u,v\n0,1,5,5\n0,1,x,5\n")
    with pytest.raises(InputError, match=r"clicks.csv: line 3: u: expected a number"):
        Store(tmp_path, (320, 240), 10, [1])
    (tmp_path / "clicks.csv").write_text("frame,robot,u,v\n0,1,5,5\n0,1,6,5\n")
    with pytest.raises(InputError, match=r"line 3: robot 1 clicked twice in frame 0"):
        Store(tmp_path, (320, 240), 10, [1])
