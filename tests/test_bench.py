"""The performance suite runs and reports honestly. Speed itself is
never asserted here: the suite measures it, these tests check the harness
and the 22-robot scenario it runs."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from visform.apps.bench import harness, report


def _visform(*args):
    return subprocess.run([sys.executable, "-m", "visform.apps.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_quick_json_runs_a_subset_with_stable_keys():
    p = _visform("bench", "--quick", "--json", "--only", "control_step")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)                       # one JSON object, nothing else on stdout
    assert out["format"] == "visform-bench/1" and out["mode"] == "quick"
    assert out["only"] == "control_step" and out["errors"] == {}
    for key in ("cpu", "cores", "python", "numpy", "opencv", "pymunk"):
        assert key in out["machine"]
    assert set(out["threads"]["env"].values()) == {"1"} and out["threads"]["cv2_num_threads"] == 1
    for n in (3, 30, 300, 3000):
        name = f"control_step.n{n}"
        for suffix in ("median_ms", "q1_ms", "q3_ms", "min_ms", "max_ms", "wall_median_ms", "unit",
                       "runs", "target", "met", "gap", "ratio", "baseline", "note"):
            assert f"{name}.{suffix}" in out
        assert out[f"{name}.q1_ms"] <= out[f"{name}.median_ms"] <= out[f"{name}.q3_ms"]
        assert out[f"{name}.runs"] >= 3
    # the control-step target is on n = 3000; its dense baseline is too slow for --quick
    assert out["control_step.n3000.target"].startswith("<= 0.5 ms")
    assert isinstance(out["control_step.n3000.met"], bool)
    assert "control_step.n3000.dense_solve" in out["skipped"]
    assert out["control_step.n300.baseline"] == "control_step.n300.dense_solve"
    assert out["control_step.n300.ratio"] > 0
    assert not any(k.startswith(("closed_loop", "tracker", "stage", "memory")) for k in out)


def test_the_command_holds_the_thread_pools_before_numpy_loads():
    """`visform` sets the BLAS/OpenMP pools to one thread (unless the user's
    environment sizes them) before anything imports numpy; a pool sized by
    the user is kept, and the bench then says its pools were set too late."""
    from visform.apps.cli import THREAD_POOLS

    clean = {k: v for k, v in os.environ.items() if k not in THREAD_POOLS}
    for env, held in ((clean, True), ({**clean, "OPENBLAS_NUM_THREADS": "2"}, False)):
        p = subprocess.run([sys.executable, "-m", "visform.apps.cli", "bench", "--quick", "--json", "--only",
                            "stage.log"], capture_output=True, text=True, timeout=120, env=env)
        assert p.returncode == 0, p.stderr
        assert json.loads(p.stdout)["threads"]["env_set_before_import"] is held


def test_only_matching_nothing_is_bad_input():
    p = _visform("bench", "--quick", "--only", "no-such-benchmark")
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "--only no-such-benchmark" in p.stderr


def test_figure_statistics_and_ratio():
    f = harness.Figure("a", "ms", (5.0, 1.0, 4.0, 2.0, 3.0))
    # numpy's linear-interpolation percentiles of 1..5: q1 = 2, median 3, q3 = 4
    assert f.median == 3.0 and f.quartiles == (2.0, 4.0)
    assert f.speedup(harness.Figure("b", "ms", (12.0,))) == 4.0          # 12 ms / 3 ms
    fast = harness.Figure("c", "fps", (100.0,), lower_is_better=False)
    assert fast.speedup(harness.Figure("d", "fps", (20.0,), lower_is_better=False)) == 5.0


def test_target_met_and_gap():
    at_least = harness.Target(">=", 30.0)
    assert at_least.met(30.0) and not at_least.met(15.0) and at_least.gap(15.0) == 2.0
    at_most = harness.Target("<=", 0.5)
    assert at_most.met(0.5) and not at_most.met(1.0) and at_most.gap(1.0) == 2.0
    assert at_most.text("ms") == "<= 0.5 ms"


def test_missing_module_is_skipped_and_a_broken_case_is_an_error(monkeypatch):
    def missing(b):
        import visform.no_such_module  # noqa: F401

    def broken(b):
        raise RuntimeError("boom")

    def slow(b):
        return [harness.Figure("t.slow", "ms", (2.0, 2.0, 2.0), target=harness.Target("<=", 1.0)),
                harness.Skipped("t.slow.baseline", "--quick: too slow")]
    for name, fn in (("t.missing", missing), ("t.broken", broken), ("t.slow", slow)):
        monkeypatch.setitem(harness.CASES, name, fn)
    res = harness.run_suite(["t.missing", "t.broken", "t.slow"], harness.QUICK)
    assert res.skipped["t.missing"].startswith("ModuleNotFoundError")
    assert res.skipped["t.slow.baseline"] == "--quick: too slow"
    assert res.errors == {"t.broken": "RuntimeError: boom"}
    assert [f.name for f in res.figures] == ["t.slow"]
    machine = {"cpu": "cpu", "cores": 2, "load_average": [0.0], "platform": "p", "python": "3",
               "numpy": "n", "opencv": "o", "pymunk": "m"}
    out = json.loads(json.dumps(report.to_json(res, "quick", machine, {"cv2_num_threads": 1},
                                              "now", 0.0, None)))
    assert out["t.slow.met"] is False and out["t.slow.gap"] == 2.0    # 2 ms against <= 1 ms
    text = report.text_table(out)
    assert "NO (2.00x short)" in text and "skipped  t.missing" in text and "ERROR    t.broken" in text
    assert "| `t.slow` | 2 |" in report.markdown_table(out)


def test_markdown_renders_a_saved_run_and_rejects_other_files(tmp_path):
    p = _visform("bench", "--quick", "--json", "--only", "control_step.n30")
    saved = tmp_path / "run.json"
    saved.write_text(p.stdout)
    md = _visform("bench", "--markdown", str(saved))
    assert md.returncode == 0 and "| `control_step.n30` |" in md.stdout
    other = tmp_path / "other.json"
    other.write_text("{}")
    bad = _visform("bench", "--markdown", str(other))
    assert bad.returncode == 2 and "format" in bad.stderr


def test_per_call_times_only_the_call(monkeypatch):
    # a fake clock: each call of fn takes 1 s, each set-up 100 s
    clock = [0.0]
    monkeypatch.setattr(harness.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(harness.time, "process_time", lambda: clock[0])

    def setup():
        clock[0] += 100.0

    def fn(state=None):
        clock[0] += 1.0
    b = harness.Budget(repeats=4, warmup_s=0.0, batch_s=3.0, figure_s=100.0, loop_duration=1.0,
                     loop_repeats=1, frames=2, dense_max_n=3, tracker_max_pixels=1)
    for t in (harness.per_call(fn, b), harness.per_call(fn, b, setup=setup)):
        assert t.cpu == pytest.approx([1.0] * 4) and t.wall == pytest.approx([1.0] * 4)


def test_per_call_many_takes_turns_and_keeps_figures_apart(monkeypatch):
    # fake clock: f takes 1 s, g takes 3 s; the log shows the repeats alternate
    clock, log = [0.0], []
    monkeypatch.setattr(harness.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(harness.time, "process_time", lambda: clock[0])

    def f():
        clock[0] += 1.0
        log.append("f")

    def g():
        clock[0] += 3.0
        log.append("g")
    b = harness.Budget(repeats=3, warmup_s=0.0, batch_s=0.5, figure_s=100.0, loop_duration=1.0,
                     loop_repeats=1, frames=2, dense_max_n=3, tracker_max_pixels=1)
    tf, tg = harness.per_call_many([f, g], b)
    assert tf.cpu == pytest.approx([1.0] * 3) and tg.cpu == pytest.approx([3.0] * 3)
    assert log[-4:] == ["f", "g", "f", "g"]


def test_formation_22_scenario_is_the_stated_ring_and_converges(tmp_path):
    from visform.session import driver as loop
    from visform.sim import scenario
    s = scenario.load("formation-22")
    # the file's comments: seed sim 1 gains (section IV), its robot 1's constants
    assert s.n == 22 and s.plane == "world"
    assert list(s.controller.kg) == [30.0] * 42 + [15.0] * 2 and s.controller.a == 50.0
    assert all(list(r.gains) == [1.0, 1.3, 2.7] for r in s.robots)
    assert {(r.motor.Kv, r.motor.Tv, r.motor.Kphi, r.motor.Tphi) for r in s.robots} == {
        (0.0119, 0.132, 0.17, 0.365)}
    # a ring of radius 0.75 m about the origin (4 decimals in the file), slots 0.214 m apart
    d = s.formation.desired
    assert abs(d.mean(axis=0)).max() < 1e-4
    assert abs(abs(d[:, 0] + 1j * d[:, 1]) - 0.75).max() < 1e-4
    gaps = abs(np.diff(d[:, 0] + 1j * d[:, 1], append=d[:1, 0] + 1j * d[:1, 1]))
    assert abs(gaps - 2 * 0.75 * np.sin(np.pi / 22)).max() < 2e-4
    # it forms: the error norm ends under 1 mm (as paper-sim1's test asks of sim 1)
    r = loop.run(s, tmp_path, video=False, progress=False)
    assert r.summary["error_norm_final"] < 1e-3 < r.summary["error_norm_initial"]


def test_only_takes_comma_separated_names():
    import visform.apps.bench.cases  # noqa: F401  (registers the cases)
    from visform.apps.bench.harness import CASES, select

    both = select("control_step.n30,stage.log")
    assert both == [n for n in CASES if "control_step.n30" in n or "stage.log" in n]
    assert "control_step.n300" in both and "stage.log.n100" in both and "stage.physics" not in both


# The cases registered when the suite was one module, apps/bench/cases.py (its
# names, listed from that version): splitting it into a package by topic keeps them.
CASE_NAMES = (
    "stage.render.clean", "stage.render.scenario_effects", "stage.render.all_effects",
    "stage.render.lens_all_effects", "tracker.undistort_1280x720_n10", "stage.classify", "stage.blobs",
    "stage.track.tracked", "stage.track.acquire", "stage.estimate", "stage.control", "stage.physics",
    "world_step", "stage.log", "tracker.640x480_n3", "tracker.1280x720_n10", "tracker.1920x1080_n30",
    "tracker.chroma.1280x720_n10", "tracker.model.1280x720_n10", "tracker.acquire.vss_720p",
    "control_step.n3", "control_step.n30", "control_step.n300", "control_step.n3000",
    "stage.render.n30_1080p", "closed_loop.paper_sim1", "closed_loop.paper_experiment.effects",
    "closed_loop.paper_experiment.no_effects", "closed_loop.formation_22", "closed_loop.formation_22.safety",
    "closed_loop.grid_to_ring_100.no_safety", "closed_loop.grid_to_ring_100.safety", "safety_filter.n100",
    "closed_loop.camera_n30_1080p", "world_scale.n3", "world_scale.n10", "world_scale.n30",
    "world_scale.n100", "world_scale.n300", "world_scale.n1000", "log_share.n100", "stage.log.n100",
    "startup", "sweep", "offline_tracking.mp4v", "offline_tracking.ffv1", "memory.closed_loop.paper_sim1",
    "memory.closed_loop.paper_experiment", "memory.long_run.paper_experiment", "live.latency", "live.soak",
    "live.ssl_latency",     # added since: SSL-Vision packets in, commands out
)
ADDED_SINCE = ("auth.command_path", "auth.view_reader",     # cases of modules added after the split
               "closed_loop.arena_2cam.one_camera", "closed_loop.arena_2cam.effects", "closed_loop.arena_4cam")
ADDED_SINCE += ("workbench.seek_1280x720",)                # the workbench's random access to video frames


def test_the_case_package_registers_the_same_cases():
    """Importing the cases package registers every case of the suite, no more
    and no fewer (plugins of higher layers, e.g. envs.*, load separately)."""
    import visform.apps.bench.cases  # noqa: F401  (registers the cases)
    from visform.apps.bench.harness import CASES

    own = {n for n in CASES if n.split(".")[0] != "envs"}
    assert own == set(CASE_NAMES) | set(ADDED_SINCE) and len(CASE_NAMES) == len(set(CASE_NAMES))
