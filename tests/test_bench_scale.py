"""The scaling cases' scenarios, the scaling figure from a saved run, and the
loop's binary log and log rate end to end (speeds are never asserted)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from visform.apps.bench import scaling
from visform.apps.bench.scale import camera_grid_scenario, grid_scenario
from visform.apps.cli import main
from visform.io.runlog import log_header
from visform.sim import scenario
from visform.session.driver import run


@pytest.mark.parametrize("n", [2, 3, 100, 1000])
def test_grid_scenarios_are_valid_and_sized(n):
    s = grid_scenario(n, duration=2.0)
    assert s.n == n and s.plane == "world" and s.timing.duration == 2.0
    start = np.array([r.pose[:2] for r in s.robots])
    # the desired grid is the start grid 15 % larger about its centroid
    np.testing.assert_allclose(s.formation.desired, 1.15 * (start - start.mean(axis=0)), atol=1e-12)


def test_camera_grid_of_30_at_1080p():
    s = camera_grid_scenario(30, (1920, 1080), 1.0)
    assert s.n == 30 and s.camera.size == (1920, 1080)
    assert len({(r.front, r.back) for r in s.robots}) == 30
    d = s.formation.desired
    assert (d[:, 0] > 0).all() and (d[:, 0] < 1920).all() and (d[:, 1] > 0).all() and (d[:, 1] < 1080).all()


def test_scaling_series_and_figure_from_a_saved_run(tmp_path):
    out = {"format": "visform-bench/1"}
    for n, ms in ((3, 0.3), (100, 1.0), (1000, 5.0)):
        out[f"world_scale.n{n}.per_step.runs"] = 5
        out[f"world_scale.n{n}.per_step.median_ms"] = ms
        out[f"world_scale.n{n}.mean.physics.median_ms"] = ms / 2
    s = scaling.scaling_series(out)
    assert s["n"].tolist() == [3, 100, 1000] and s["step"].tolist() == [0.3, 1.0, 5.0]
    assert s["physics"].tolist() == [0.15, 0.5, 2.5] and np.isnan(s["log"]).all()
    (tmp_path / "run.json").write_text(json.dumps(out))
    assert scaling.main([str(tmp_path / "run.json"), str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_npz_log_every_k_holds_the_csv_rows(tmp_path):
    """visform run --log-format npz --log-every 3: every third row of the CSV log,
    the same summary."""
    s = scenario.load("paper-sim1").with_overrides(duration=1.0)
    a = run(s, tmp_path / "csv", video=False, progress=False, figures=False).summary
    b = run(s, tmp_path / "npz", video=False, progress=False, figures=False, log_format="npz", log_every=3).summary
    for k in ("steps", "error_norm_initial", "error_norm_final", "settle_time", "max_abs_voltage"):
        assert a[k] == b[k]
    with open(tmp_path / "csv" / "log.csv", newline="") as fh:
        rows = list(csv.reader(fh))[1:]
    z = np.load(tmp_path / "npz" / "log.npz")
    assert list(z.files) == log_header(s.n)
    want = np.array([[float(x) for x in r] for r in rows[::3]])
    got = np.column_stack([z[c] for c in z.files])
    np.testing.assert_allclose(got, want, rtol=5e-9, atol=1e-300)    # the CSV keeps 9 digits


def test_cli_rejects_a_bad_log_rate(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "paper-sim1", "--log-every", "0"])
    assert exc.value.code == 2
