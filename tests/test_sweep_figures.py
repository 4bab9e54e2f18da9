"""The sweep's figures and summary from a results table written here with
known metrics (no runs, no Dask): medians, success rates, censoring of runs
that never settle, binning of randomly sampled keys."""

from __future__ import annotations

import textwrap

import numpy as np

from visform.apps.sweep import figures, spec
from visform.apps.sweep.table import ResultsTable


def _sweep(tmp_path, text):
    path = tmp_path / "s.toml"
    path.write_text(textwrap.dedent(text))
    return spec.load(str(path))


def test_grid_medians_success_and_censoring(tmp_path):
    sw = _sweep(tmp_path, """
        base = "paper-sim1"
        seeds = 3
        [set]
        duration = 10.0
        [grid]
        "controller.a" = [40.0, 60.0]
        "controller.u_max" = [6.0, 12.0]
    """)
    table = ResultsTable(tmp_path / "results.csv", sw)
    for r in sw.runs:
        a, u = r.values
        # seed 2 at a = 60 never settles: censored at the run's 10 s
        settle = None if (a == 60.0 and r.seed == 2) else a / 10 + r.seed
        table.record(r.key, {"status": "ok", "error": "", "settle_time": settle, "duration": 10.0,
                             "error_norm_final": 1e-3 * (r.seed + 1), "error_norm_peak": u,
                             "max_abs_voltage": u})
    last = sw.runs[-1]
    table.record(last.key, {"status": "error", "error": "RuntimeError: boom"})
    table.write()
    runs = figures.Runs(sw, table)
    # point (60, 12): seeds 0, 1 settle at 6, 7; seed 2 is an error row -> success 2/3, median 6.5
    # point (60, 6): 6, 7, never (10) -> success 2/3, median 7
    assert np.allclose(runs.settle[runs.point == 2], [6.0, 7.0, 10.0])
    written = figures.write_all(sw, tmp_path)
    assert [p.name for p in written] == ["heatmap.png", "vs-controller.a.png", "vs-controller.u_max.png",
                                         "summary.md"]
    md = (tmp_path / "summary.md").read_text()
    assert "4 points x 3 seeds = 12 runs: 11 ok, 1 error" in md
    assert "| 40.0 | 6.0 | 3 | 100% | 5 | 0.002 | 6 | 6 |" in md
    assert "| 60.0 | 6.0 | 3 | 67% | 7 | 0.002 | 6 | 6 |" in md
    assert "| 60.0 | 12.0 | 3 | 67% | 6.5 | 0.0015 | 12 | 12 |" in md
    assert f"- `{last.key}`: RuntimeError: boom" in md


def test_random_keys_are_binned_and_choices_categorical(tmp_path):
    sw = _sweep(tmp_path, """
        base = "paper-sim1"
        [random]
        samples = 40
        seed = 3
        "controller.a" = { uniform = [20.0, 80.0] }
        "timing.control_dt" = { choice = [0.02, 0.04] }
        "formation.velocity" = { choice = [[0.0, 0.0], [0.01, 0.0]] }
    """)
    table = ResultsTable(tmp_path / "results.csv", sw)
    for r in sw.runs:
        table.record(r.key, {"status": "ok", "error": "", "settle_time": r.values[0] / 10,
                             "duration": 30.0, "error_norm_final": 0.01})
    table.write()
    runs = figures.Runs(sw, table)
    a, dt, vel = runs.axes
    assert len(a.labels) == figures.BINS and np.bincount(a.index).min() >= 4      # quantile bins
    assert dt.labels == ["0.02", "0.04"] and dt.numeric
    assert vel.labels in (["[0.0, 0.0]", "[0.01, 0.0]"], ["[0.01, 0.0]", "[0.0, 0.0]"]) and not vel.numeric
    assert np.all(np.diff(a.positions) > 0)
    written = figures.write_all(sw, tmp_path)
    assert [p.name for p in written][0] == "heatmap.png"
    assert all(p.stat().st_size > 5_000 for p in written if p.suffix == ".png")
