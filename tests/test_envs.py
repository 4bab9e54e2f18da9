"""visform.envs: the Gymnasium and PettingZoo environments over the closed loop.

The reference for every trajectory here is `visform run` itself
(visform.sim.loop.run) on the same scenario and seed: the env is the same
loop with the policy outside it, so the seed's controller driven through the
env must give the same numbers (tolerance 1e-9 in control-plane units; they
come out bit-identical). Durations are short to keep CI time small."""

from __future__ import annotations

import copy
import subprocess
import sys
import warnings
from dataclasses import replace

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="needs the [envs] extra")
pytest.importorskip("pettingzoo", reason="needs the [envs] extra")

import cv2  # noqa: E402
from gymnasium.error import ClosedEnvironmentError, ResetNeeded  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from pettingzoo.test import parallel_api_test  # noqa: E402

import visform.envs  # noqa: E402,F401  (registers the ids)
from visform.common.errors import InputError  # noqa: E402
from visform.common.tables import Table  # noqa: E402
from visform.envs import FormationEnv, FormationParallelEnv, SeedPolicy, record_episode  # noqa: E402
from visform.sim import scenario  # noqa: E402
from visform.sim.faults.spec import FaultsSpec  # noqa: E402
from visform.session.driver import RunHooks, run  # noqa: E402


def _loop_errors(s, out, **kw):
    """`visform run`'s error trajectory (T, 2n) as the loop computed it (each step's record)."""
    errors = []
    run(s, out, video=False, progress=False, figures=False,
        hooks=RunHooks(on_step=lambda record: errors.append(record.error)), **kw)
    return np.array(errors), None


def _drive(env, policy, seed):
    """One episode: the errors (T, 2n) the env measured before each action, and the voltages applied."""
    obs, info = env.reset(seed=seed)
    policy.reset()
    errors, volts, done = [], [], False
    while not done:
        errors.append(obs["error"])
        obs, r, term, trunc, info = env.step(policy(obs, info))
        volts.append(info["voltages"])
        done = term or trunc
    return np.array(errors), np.array(volts), info


# -- the Gymnasium and PettingZoo API checks --------------------------------------------------

@pytest.mark.parametrize("env_id, duration", [("visform/Formation-v0", 1.0),
                                              ("visform/FormationCamera-v0", 0.5)])
def test_check_env_passes_on_both_ids(env_id, duration):
    env = gym.make(env_id, duration=duration)
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # any warning of the checker fails the test, but:
        # observation positions, rates and errors are unbounded: Box(-inf, inf) says so
        warnings.filterwarnings("ignore", message=".*Box observation space (minimum|maximum).*infinity")
        check_env(env.unwrapped)
    env.close()


def test_parallel_api_test_passes():
    env = FormationParallelEnv("paper-sim1", duration=0.6)     # 30 steps: the episodes end inside
    parallel_api_test(env, num_cycles=40)       # raises on any breach of the ParallelEnv API
    assert env.possible_agents == ["robot_1", "robot_2", "robot_3"]
    env.close()


def test_parallel_api_test_passes_on_the_camera():
    env = FormationParallelEnv("paper-experiment", duration=0.3)
    parallel_api_test(env, num_cycles=12)
    assert env.possible_agents == ["robot_1", "robot_2", "robot_3"]
    env.close()


# -- the seed's controller through the env reproduces `visform run` ---------------------------

def test_seed_controller_reproduces_visform_run_world_plane(tmp_path):
    s = scenario.load("paper-sim1").with_overrides(duration=3.0, seed=7)
    ref_e, ref_u = _loop_errors(s, tmp_path / "run")
    env = gym.make("visform/Formation-v0", scenario=s, log_dir=tmp_path / "env")
    e, u, info = _drive(env, SeedPolicy(env), seed=7)
    assert e.shape == ref_e.shape == (150, 6)
    assert np.max(np.abs(e - ref_e)) <= 1e-9
    assert info["report"]["voltage_guard"] == {"nonfinite": 0, "clipped": 0}
    # with a log directory the env writes visform run's log.csv, byte for byte (voltages too)
    assert (tmp_path / "env" / "episode-0001" / "log.csv").read_bytes() == (tmp_path / "run" / "log.csv").read_bytes()
    env.close()


def test_reference_actions_with_the_seed_law_reproduce_visform_run(tmp_path):
    s = scenario.load("paper-sim3").with_overrides(duration=2.0)
    ref_e, _ = _loop_errors(s, tmp_path / "run")
    env = FormationEnv(s, action="reference")
    e, _, _ = _drive(env, SeedPolicy(env), seed=s.seed)
    assert np.max(np.abs(e - ref_e)) <= 1e-9


def test_world_faults_are_the_loops_push_included(tmp_path):
    s = scenario.load("paper-sim1").with_overrides(duration=2.0)
    table = Table({"push": [{"robot": 1, "t": 0.5, "impulse": [0.1, 0.0], "frame": "robot"}]}, "sim1: faults")
    pushed = replace(s, faults=FaultsSpec.from_table(table, "world", [r.id for r in s.robots], s.controller.u_max))
    ref_e, _ = _loop_errors(pushed, tmp_path / "run")
    free_e, _ = _loop_errors(s, tmp_path / "free")
    env = FormationEnv(pushed)
    e, _, info = _drive(env, SeedPolicy(env), seed=s.seed)
    assert np.max(np.abs(e - ref_e)) <= 1e-9
    assert np.max(np.abs(e - free_e)) > 1e-3                 # the push moved the formation (m)
    assert [f["kind"] for f in info["report"]["faults"]] == ["push"]


def test_the_report_is_the_same_without_a_log_directory(tmp_path):
    # Without log_dir the episode's log writes no file; what the report reads
    # from it (fault recovery from its history, coasting and stopped frames,
    # path length, final slot error) is that of an episode logged to log.csv.
    s = scenario.load("paper-sim1").with_overrides(duration=1.5)
    table = Table({"push": [{"robot": 2, "t": 0.4, "impulse": [0.05, 0.0], "frame": "robot"}]}, "sim1: faults")
    pushed = replace(s, faults=FaultsSpec.from_table(table, "world", [r.id for r in s.robots], s.controller.u_max))
    reports = []
    for log_dir in (tmp_path / "logged", None):
        env = FormationEnv(pushed, log_dir=log_dir)
        reports.append(_drive(env, SeedPolicy(env), seed=s.seed)[2]["report"])
        env.close()
    assert reports[0]["faults"][0]["kind"] == "push" and reports[0]["path_length_m"] > 0
    del reports[0]["wall_time_s"], reports[1]["wall_time_s"]      # the summary's one clock reading
    assert reports[1] == reports[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["logged"]


def test_camera_env_is_visform_runs_camera_loop(tmp_path):
    # The camera env's measurements come from the tracker and filters on the
    # rendered frames: the same numbers as visform run's camera loop, same seed.
    s = scenario.load("paper-experiment").with_overrides(duration=1.0, seed=3)
    ref_e, _ = _loop_errors(s, tmp_path / "run")
    env = gym.make("visform/FormationCamera-v0", duration=1.0)
    e, _, _ = _drive(env, SeedPolicy(env), seed=3)
    assert e.shape == ref_e.shape == (30, 6)
    assert np.max(np.abs(e - ref_e)) <= 1e-9


@pytest.mark.slow
def test_seed_controller_converges_in_the_camera_env():
    # README (paper-experiment): the error norm falls from 257 px below 1 % of
    # it from 21.5 s. Through the env, terminating once it has held below
    # 2.6 px for 1 s, within the scenario's 30 s.
    env = gym.make("visform/FormationCamera-v0", tolerance=2.6, hold=1.0)
    policy = SeedPolicy(env)
    obs, info = env.reset(seed=0)
    assert info["error_norm"] == pytest.approx(257, abs=2)
    done = False
    while not done:
        obs, r, term, trunc, info = env.step(policy(obs, info))
        done = term or trunc
    assert term and not trunc
    assert info["error_norm"] < 2.6 and 21.0 < info["t"] < 26.0
    env.close()


def _arrays(tree):
    """Every numpy array in an observation or info (nested dicts and tuples)."""
    if isinstance(tree, np.ndarray):
        yield tree
    elif isinstance(tree, dict):
        for v in tree.values():
            yield from _arrays(v)
    elif isinstance(tree, tuple):
        for v in tree:
            yield from _arrays(v)


def _spoil(arr):
    """Overwrite an array in place with values it cannot have held."""
    if arr.dtype == bool:
        np.logical_not(arr, out=arr)
    elif arr.dtype.kind == "f":
        arr[...] = np.nan
    else:
        arr[...] = 1 - arr if arr.dtype.kind == "i" else 255 - arr


@pytest.mark.parametrize("name, action", [("paper-sim1", "voltages"), ("paper-experiment", "voltages"),
                                          ("paper-experiment", "reference")])
def test_what_a_step_returns_is_the_callers_own(name, action, tmp_path):
    # A step's observation and info stay as returned while later steps run
    # (the measurement's arrays include the camera filters' and the Jacobian
    # estimator's own state; the caller here passes its actions in one reused
    # buffer), and a caller writing into them, or into the action it passed,
    # does not reach the env: with every returned array overwritten before the
    # next step and every action after its step, the episode's log.csv is the
    # untouched one's byte for byte, and so is its report. (Reference actions
    # go through the robot laws on the env's measurement: rates and Jacobians.)
    s = scenario.load(name).with_overrides(duration=0.4)

    def episode(out, spoil):
        env = FormationEnv(s, action=action, log_dir=out, observe_frame=s.plane == "image")
        policy = SeedPolicy(env)
        obs, info = env.reset(seed=s.seed)
        kept, buffer, done = [], np.empty((s.n, 2)), False
        while not done:
            snapshot = copy.deepcopy((obs, info))
            buffer[...] = policy(*snapshot)     # the policy reads its own copy (its controller keeps state)
            kept.append(((obs, info), copy.deepcopy(snapshot)))
            if spoil:
                for arr in _arrays((obs, info)):
                    _spoil(arr)
            obs, _, term, trunc, info = env.step(buffer)
            done = term or trunc
            if spoil:
                _spoil(buffer)
        env.close()
        return kept, info["report"], (out / "episode-0001" / "log.csv").read_bytes()

    kept, report, log = episode(tmp_path / "untouched", spoil=False)
    assert len(kept) == (20 if s.plane == "world" else 12)
    for returned, snapshot in kept:                 # unchanged by all the steps after it
        for a, b in zip(_arrays(returned), _arrays(snapshot), strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    _, spoiled_report, spoiled_log = episode(tmp_path / "spoiled", spoil=True)
    assert spoiled_log == log
    assert {**spoiled_report, "wall_time_s": None} == {**report, "wall_time_s": None}   # but for the clock


# -- random policies, seeding, closing ----------------------------------------------------------

@pytest.mark.parametrize("env_id, action", [("visform/Formation-v0", "voltages"),
                                            ("visform/Formation-v0", "reference"),
                                            ("visform/FormationCamera-v0", "voltages")])
def test_random_policy_is_finite_and_within_limits(env_id, action):
    env = gym.make(env_id, duration=1.0, action=action, reward={"voltage": 0.5, "intervention": 0.1})
    env.action_space.seed(11)
    obs, info = env.reset(seed=11)
    u_max = env.unwrapped.scenario.controller.u_max
    steps = 0
    while True:
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
        assert np.isfinite(r) and r <= 0
        for k, v in obs.items():
            assert np.all(np.isfinite(v)), k
        assert np.all(np.abs(info["voltages"]) <= u_max)
        if term or trunc:
            break
    assert trunc and steps == env.unwrapped.steps
    env.close()


def test_out_of_range_and_nan_actions_are_guarded_and_penalised():
    env = FormationEnv("paper-sim1", duration=0.2, reward={"error": 0.0, "intervention": 1.0})
    env.reset(seed=0)
    a = np.full((3, 2), 100.0)
    a[0, 0] = np.nan
    _, r, _, _, info = env.step(a)
    assert np.array_equal(info["voltages"], np.array([[0.0, 12.0], [12.0, 12.0], [12.0, 12.0]]))
    assert info["interventions"] == 6 and r == -6.0           # 1 non-finite + 5 clipped, weight 1
    _, r, _, _, info = env.step(np.zeros((3, 2)))
    assert info["interventions"] == 0 and r == 0.0
    with pytest.raises(ValueError, match=r"action of shape \(6,\), expected \(3, 2\)"):
        env.step(np.zeros(6))


def test_reference_filter_interventions_are_counted():
    def halve(xi_r_dot, m):
        return 0.5 * xi_r_dot
    env = FormationEnv("paper-sim1", duration=0.2, action="reference", reference_filter=halve,
                       reward={"error": 0.0, "intervention": 2.0})
    obs, info = env.reset(seed=0)
    _, r, _, _, info = env.step(np.full((3, 2), 0.05))
    assert info["interventions"] == 3 and r == -6.0


def test_seeded_reset_reproduces_the_camera_run_exactly():
    env = gym.make("visform/FormationCamera-v0", duration=0.4, observe_frame=True)

    def episode(seed):
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        frames, poses = [obs["frame"]], [obs["pose"]]
        done = False
        while not done:
            obs, _, term, trunc, _ = env.step(env.action_space.sample())
            frames.append(obs["frame"])
            poses.append(obs["pose"])
            done = term or trunc
        return np.array(frames), np.array(poses)
    f1, p1 = episode(5)
    f2, p2 = episode(5)
    f3, _ = episode(6)
    assert np.array_equal(f1, f2) and np.array_equal(p1, p2)
    assert not np.array_equal(f1, f3)                       # the sensor noise follows the seed
    env.close()


def test_reset_and_step_after_close_raise_a_clear_error():
    env = gym.make("visform/Formation-v0", duration=0.2)
    env.reset(seed=0)
    env.close()
    env.close()                                               # closing twice is allowed
    with pytest.raises(ClosedEnvironmentError, match="closed; make a new one"):
        env.reset()
    with pytest.raises(ClosedEnvironmentError):
        env.unwrapped.step(np.zeros((3, 2)))


def test_step_after_the_end_needs_a_reset():
    env = FormationEnv("paper-sim1", duration=0.04)            # two steps
    env.reset(seed=0)
    assert env.step(np.zeros((3, 2)))[3] is False
    assert env.step(np.zeros((3, 2)))[3] is True
    with pytest.raises(ResetNeeded):
        env.step(np.zeros((3, 2)))


def test_termination_after_holding_within_tolerance():
    # tolerance above the initial error norm (0.690 m, README): within it from
    # the start, so the episode terminates after `hold` = 0.1 s, i.e. 5 steps of 20 ms.
    env = FormationEnv("paper-sim1", tolerance=1.0, hold=0.1)
    env.reset(seed=0)
    ends = [env.step(np.zeros((3, 2)))[2] for _ in range(5)]
    assert ends == [False, False, False, False, True]


def test_bad_arguments_are_one_line_input_errors():
    with pytest.raises(InputError, match="paper-experiment: plane is 'image'.*visform/FormationCamera-v0"):
        gym.make("visform/Formation-v0", scenario="paper-experiment")
    with pytest.raises(InputError, match="action: 'torque'"):
        FormationEnv("paper-sim1", action="torque")
    with pytest.raises(InputError, match="step-test"):
        FormationEnv("step-test")


def test_missing_extra_names_the_pip_command():
    code = "import sys; sys.modules['pettingzoo'] = None; import visform.envs"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 1
    assert p.stderr.strip().splitlines()[-1] == (
        "ImportError: visform.envs needs Gymnasium and PettingZoo (pettingzoo is missing): "
        "pip install 'visform[envs]'")


# -- render, recording, the parallel env's observations ----------------------------------------

def test_world_render_and_recorded_episode(tmp_path):
    env = gym.make("visform/Formation-v0", duration=0.5, render_mode="rgb_array")
    stats = record_episode(env, SeedPolicy(env), tmp_path / "episode.mp4", seed=0)
    assert stats["steps"] == 25 and not stats["terminated"] and np.isfinite(stats["return"])
    cap = cv2.VideoCapture(str(tmp_path / "episode.mp4"))
    count, first = 0, None
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        first = frame if first is None else first
        count += 1
    assert count == 26                                          # the reset's frame, then one per step
    frame = env.render()
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
    # the robots (dark bodies) and the overlay (white, cyan) are drawn on the floor
    assert (frame.max(axis=2) < 60).sum() > 500 and (frame.min(axis=2) > 240).sum() > 50
    env.close()


def test_parallel_observations_are_each_robots_view():
    env = FormationParallelEnv("paper-sim1", duration=0.2)
    obs, infos = env.reset(seed=0)
    assert env.agents == ["robot_1", "robot_2", "robot_3"] and set(infos) == set(env.agents)
    whole, _ = env.env._observation(env.env._last)
    pose, desired = whole["pose"], whole["desired"]
    o2 = obs["robot_2"]
    assert o2.shape == (16,)
    assert np.array_equal(o2[:3], pose[1]) and o2[5] == 1.0
    assert np.allclose(o2[6:8], pose[1, :2] - desired[1], atol=1e-15)
    assert np.allclose(o2[10:12], pose[0, :2] - pose[1, :2], atol=1e-15)     # robot 1 relative to 2
    assert np.allclose(o2[13:15], pose[2, :2] - pose[1, :2], atol=1e-15)     # robot 3 relative to 2
    obs, rew, term, trunc, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert len(set(rew.values())) == 1                           # the team's reward
    env.close()


def test_bench_case_is_loaded_through_its_entry_point():
    # Speed is measured, never asserted: the case runs, beside the loop, with stable keys.
    p = subprocess.run([sys.executable, "-m", "visform.apps.cli", "bench", "--quick", "--json",
                        "--only", "envs.paper_sim1"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    import json
    out = json.loads(p.stdout)
    assert out["errors"] == {} and out["skipped"] == {}
    assert out["envs.paper_sim1.env.baseline"] == "envs.paper_sim1.loop"
    assert out["envs.paper_sim1.env_vs_loop.target"] is None
    assert out["envs.paper_sim1.env.median_steps/s"] > 0 and out["envs.paper_sim1.loop.median_steps/s"] > 0
    # like for like beside it: the env writing log.csv as the loop does (the target's figure)
    assert out["envs.paper_sim1.env_logged.baseline"] == "envs.paper_sim1.loop"
    assert out["envs.paper_sim1.env_logged_vs_loop.target"].startswith(">= 0.95")
    assert out["envs.paper_sim1.env_logged_vs_loop.median_x"] > 0


@pytest.mark.slow
def test_readme_envs_example_runs_as_printed(tmp_path):
    import pathlib
    import re
    text = (pathlib.Path(__file__).parents[1] / "README.md").read_text()
    section = text[text.index("## Learning environments"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    printed = re.search(r"# (\d+\.\d+ s: \|e\| = [\d.]+ px)", code).group(1)
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines()[0] == printed                  # the README's number is this run's
    cap = cv2.VideoCapture(str(tmp_path / "random.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 301


def test_the_scenarios_safety_filter_acts_on_reference_actions(tmp_path):
    # swap-4 ([safety] enabled): the seed's law through the env's reference
    # actions goes through the scenario's barrier filter, as in visform run:
    # the same errors, and the filter's changes are counted as interventions.
    s = scenario.load("swap-4").with_overrides(duration=2.0)
    ref_e, _ = _loop_errors(s, tmp_path / "run")
    env = FormationEnv(s, action="reference", reward={"intervention": 0.0})
    policy = SeedPolicy(env)
    obs, info = env.reset(seed=s.seed)
    errors, counted, done = [], 0, False
    while not done:
        errors.append(obs["error"])
        obs, r, term, trunc, info = env.step(policy(obs, info))
        counted += info["interventions"]
        done = term or trunc
    assert np.max(np.abs(np.array(errors) - ref_e)) <= 1e-9
    assert counted > 0
