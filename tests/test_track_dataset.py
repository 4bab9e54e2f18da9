"""`visform track` and `visform eval` on labelled-frames datasets written with
the project's dataset writer from frames of the independent generator (truth
in pixels), and exit-2 errors for malformed datasets."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from visform.apps.cli import main
from visform.io.dataset import Labels, write_dataset
from visform.vision import synthetic as sy

COLOURS = [((220, 40, 40), (235, 215, 40)), ((40, 90, 220), (235, 215, 40)), ((220, 40, 40), (40, 200, 60))]
IDS = [3, 5, 8]
FRAMES = 25
SIZE = (320, 240)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    rng = np.random.default_rng(7)
    uv, hd = sy.trajectories(rng, SIZE, 3, FRAMES, speed=1.5)
    frames = sy.render_sequence(uv, hd, COLOURS, sy.floor(SIZE))
    visible = np.ones((FRAMES, 3), bool)
    visible[10:15, 1] = False                  # robot 5 leaves: not drawn in frames 10-14
    for k in range(10, 15):
        frames[k] = sy.floor(SIZE)
        sy.draw_robots(frames[k], uv[k, [0, 2]], hd[k, [0, 2]], [COLOURS[0], COLOURS[2]])
    f, r = np.meshgrid(np.arange(FRAMES), np.array(IDS), indexing="ij")
    labels = Labels(frame=f.ravel(), robot=r.ravel(), u=uv[..., 0].ravel(), v=uv[..., 1].ravel(),
                    heading=hd.ravel(), visible=visible.ravel())
    meta = {"width": SIZE[0], "height": SIZE[1], "fps": 25.0,
            "robots": [{"id": i, "front": list(c[0]), "back": list(c[1])} for i, c in zip(IDS, COLOURS)]}
    path = tmp_path_factory.mktemp("ds") / "set"
    write_dataset(path, meta, frames, labels)
    return path, uv


def test_eval_json_metrics(dataset, capsys):
    path, _ = dataset
    assert main(["eval", str(path), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    for key in ("frames", "robots", "recall", "false_detections", "id_switches", "pos_err_px",
                "heading_err_deg", "fps"):
        assert key in m
    assert (m["frames"], m["robots"]) == (FRAMES, 3)
    assert m["recall"] == 1.0 and m["false_detections"] == 0 and m["id_switches"] == 0
    assert set(m["pos_err_px"]) == {"median", "p95", "max"}
    assert m["pos_err_px"]["median"] <= 0.15 and m["pos_err_px"]["p95"] <= 0.4     # tracker target, clean
    assert m["heading_err_deg"]["median"] <= 0.5 and m["heading_err_deg"]["p95"] <= 1.5
    assert m["fps"] > 0


def test_eval_text(dataset, capsys):
    path, _ = dataset
    assert main(["eval", str(path)]) == 0
    out = capsys.readouterr().out
    assert "recall 1.000" in out and "frames/s" in out


def test_track_dataset_needs_no_markers(dataset, tmp_path, capsys):
    path, uv = dataset
    out = tmp_path / "out"
    assert main(["track", str(path), "--out", str(out)]) == 0
    with (out / "poses.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == FRAMES * 3
    assert [int(r["robot"]) for r in rows[:3]] == IDS
    for r in rows:
        k, i = int(r["frame"]), IDS.index(int(r["robot"]))
        assert float(r["t"]) == pytest.approx(k / 25.0, abs=1e-6)
        gone = i == 1 and 10 <= k < 15
        assert r["detected"] == ("0" if gone else "1")
        if not gone:
            # clean frames: well under the tracker target p95 of 0.4 px
            assert np.hypot(float(r["u"]) - uv[k, i, 0], float(r["v"]) - uv[k, i, 1]) < 0.2


def test_malformed_datasets_exit_2(dataset, tmp_path, capsys):
    path, _ = dataset
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "meta.json").write_text("{oops")
    for argv in (["eval", str(bad), "--json"], ["track", str(bad), "--out", str(tmp_path / "o")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "meta.json" in err and err.count("\n") == 1
    meta = json.loads((path / "meta.json").read_text())
    meta["robots"][0]["back"] = meta["robots"][0]["front"]
    same = tmp_path / "same"
    same.mkdir()
    (same / "meta.json").write_text(json.dumps(meta))
    (same / "labels.csv").write_text((path / "labels.csv").read_text())
    (same / "frames").symlink_to(path / "frames")
    assert main(["eval", str(same)]) == 2
    err = capsys.readouterr().err
    assert "meta.json: robots[0]" in err and "ambiguous" in err
