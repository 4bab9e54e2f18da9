"""Closed-loop world-plane runs: the seed's three simulations (section IV)."""

import csv
import json

import numpy as np
import pytest

from visform.apps.cli import main
from visform.sim import scenario
from visform.session.driver import run


def _group_settle(t, errors, cols, fraction=0.02):
    """Time after which the norm of error components `cols` stays below
    `fraction` of its initial value."""
    norm = np.linalg.norm(errors[:, cols], axis=1)
    above = np.nonzero(norm >= fraction * norm[0])[0]
    return t[above[-1] + 1]


@pytest.fixture(scope="module")
def sim_runs(tmp_path_factory):
    out = {}
    for name in ("paper-sim1", "paper-sim2", "paper-sim3"):
        d = tmp_path_factory.mktemp(name)
        res = run(scenario.load(name), d, video=False, progress=False)
        out[name] = (res, d)
    return out


def _log(d):
    data = np.genfromtxt(d / "log.csv", delimiter=",", names=True)
    n = 3
    errors = np.column_stack([data[f"e{k}"] for k in range(1, 2 * n + 1)])
    return data["t"], errors


def test_sim1_converges_below_1mm(sim_runs):
    # Issue 2: sim1 ends with a formation error norm below 1 mm at 30 s.
    res, d = sim_runs["paper-sim1"]
    assert res.summary["steps"] == 1500
    assert res.summary["error_norm_final"] < 1e-3
    # Seed Remark 2 / eq. (13): the initial error of the seed's set-up, by hand:
    # y(xi0) = [0.1,-0.1, 0.3,0.3, -0.2333,-0.1667], y(xi_d) = [0.4,0, -0.2,0.3, 0,0.1].
    e0 = np.array([0.3, 0.1, -0.5, 0.0, 0.7 / 3, 0.8 / 3])
    assert res.summary["error_norm_initial"] == pytest.approx(np.linalg.norm(e0), abs=1e-9)


def test_sim1_relative_settles_before_centroid_sim2_together(sim_runs):
    # Seed Figs. 4 and 6: with kg 30 (relative) / 15 (centroid) the relative
    # errors converge first; with all kg = 15 they converge together. Measured:
    # the time at which each group's error norm stays below 2 % of its start.
    t, e = _log(sim_runs["paper-sim1"][1])
    rel1, cen1 = _group_settle(t, e, slice(0, 4)), _group_settle(t, e, slice(4, 6))
    t, e = _log(sim_runs["paper-sim2"][1])
    rel2, cen2 = _group_settle(t, e, slice(0, 4)), _group_settle(t, e, slice(4, 6))
    assert rel1 < 0.75 * cen1
    # Equal gains: the linearised per-component rate kg/a is the same, so the
    # groups settle within 25 % of each other.
    assert 0.8 < rel2 / cen2 < 1.25


def test_sim3_tracks_the_moving_centroid(sim_runs):
    # Seed sim 3: the desired centroid moves at (0.05, 0.05) m/s; the law's
    # feed-forward yd' keeps the tracking error small once converged.
    res, d = sim_runs["paper-sim3"]
    t, e = _log(d)
    late = t > 20.0
    assert np.max(np.linalg.norm(e[late], axis=1)) < 5e-3
    assert res.summary["max_abs_voltage"] <= 12.0


def test_outputs_follow_the_spec(sim_runs):
    res, d = sim_runs["paper-sim1"]
    header = next(csv.reader(open(d / "log.csv")))
    expected = ["t"] + [f"{c}{i}" for i in (1, 2, 3)
                        for c in ("x", "y", "phi", "mu", "mv", "mphi", "uR", "uL")]
    assert header == expected + [f"e{k}" for k in range(1, 7)]
    summary = json.loads((d / "summary.json").read_text())
    for key in ("scenario", "plane", "units", "n", "duration", "steps", "error_norm_initial",
                "error_norm_final", "settle_time", "max_abs_voltage", "wall_time_s"):
        assert key in summary
    assert summary["plane"] == "world" and summary["units"] == "m"
    assert (d / "trajectories.png").stat().st_size > 10_000
    assert (d / "errors.png").stat().st_size > 10_000


def test_same_seed_same_log(tmp_path):
    s = scenario.load("paper-sim1").with_overrides(duration=3.0)
    run(s, tmp_path / "a", video=False, progress=False)
    run(s, tmp_path / "b", video=False, progress=False)
    assert (tmp_path / "a" / "log.csv").read_bytes() == (tmp_path / "b" / "log.csv").read_bytes()


def test_cli_run_bad_scenario_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(scenario.builtin_path("paper-sim1").read_text().replace("a = 50.0", "a = -1.0"))
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "controller.a" in err and "Traceback" not in err


def test_calibration_sets_the_controllers_belief_not_the_world(tmp_path):
    from visform.session.resolver import resolve

    cal = tmp_path / "rig.toml"
    cal.write_text("[robots.2]\nKv = 0.01\nTv = 0.2\nKphi = 0.2\nTphi = 0.3\n")
    s0 = scenario.load("paper-sim1")
    s = resolve(s0, calibration=cal).believed(s0)
    assert (s.robots[1].model.Kv, s.robots[1].model.Tv) == (0.01, 0.2)
    assert s.robots[1].motor.Kv == 0.0119           # the world's truth is unchanged
    assert s.robots[0].model == s.robots[0].motor   # robots without a table keep theirs
