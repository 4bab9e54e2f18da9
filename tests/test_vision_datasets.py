"""The tracker on the shipped labelled-frames datasets (`datasets/`, made by the
renderer): the tracker's accuracy targets, through `visform eval`'s scoring."""

from __future__ import annotations

from pathlib import Path

import pytest

from visform.apps.evaluate import label_arrays, score, track_all
from visform.io.sources import open_dataset
from visform.vision.tracker import Tracker

DATASETS = Path(__file__).resolve().parent.parent / "datasets"
# tracker targets: clean frames median 0.15 px, p95 0.4 px, heading median 0.5 deg, p95 1.5 deg;
# noisy, compressed or cluttered frames median 0.3 px, p95 1.0 px, heading p95 3 deg
CLEAN = (0.15, 0.4, 0.5, 1.5)
NOISY = (0.3, 1.0, None, 3.0)
BOUNDS = {"clean": CLEAN, "shared-front": CLEAN, "occlusion": CLEAN, "hd": CLEAN,
          "noisy": NOISY, "distractors": NOISY}
# Reversed twins (front A back B and front B back A) are one guess apart in any
# single frame; forward motion settles them (tracker docstring) within this many frames.
TWIN_SETTLE_FRAMES = 8


def twins(robots) -> bool:
    pairs = {(r.front, r.back) for r in robots}
    return any((r.back, r.front) in pairs for r in robots)


@pytest.mark.parametrize("name", sorted(BOUNDS))
def test_shipped_dataset_meets_targets(name):
    ds, source, robots = open_dataset(DATASETS / name)
    uv, hd, vis = label_arrays(ds.labels, ds.n_frames, [r.id for r in robots])
    d, u, h, _ = track_all(Tracker(robots, source.size), (f for _, _, f in source))
    m = score(d, u, h, uv, hd, vis)
    pos_median, pos_p95, head_median, head_p95 = BOUNDS[name]
    assert m["pos_err_px"]["median"] <= pos_median, m
    assert m["pos_err_px"]["p95"] <= pos_p95, m
    assert m["heading_err_deg"]["p95"] <= head_p95, m
    if head_median is not None:
        assert m["heading_err_deg"]["median"] <= head_median, m
    if twins(robots):
        k = TWIN_SETTLE_FRAMES
        m = score(d[k:], u[k:], h[k:], uv[k:], hd[k:], vis[k:])
    assert m["recall"] >= 0.995, m
    assert m["false_detections"] == 0, m
    assert m["id_switches"] == 0, m


# The marker-model sets (dots touching, two-half tags, small dots apart, with a
# soccer field's clutter): the bar for new marker sets --
# recall 99.5 %, no false detections or id switches, position p95 1 px,
# heading p95 3 deg (headings: the robot's forward direction less the model's
# offset against the labels' back-to-front direction, as `visform eval` does).
@pytest.mark.parametrize("name", ["vss-dots", "vss-halves", "dots-apart"])
def test_marker_model_dataset_meets_targets(name):
    from visform.apps.evaluate import evaluate

    m = evaluate(DATASETS / name)
    assert m["recall"] >= 0.995, m
    assert m["false_detections"] == 0, m
    assert m["id_switches"] == 0, m
    assert m["pos_err_px"]["p95"] <= 1.0, m
    assert m["heading_err_deg"]["p95"] <= 3.0, m
