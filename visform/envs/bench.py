"""`visform bench` cases of the environments (loaded through the
``visform.bench`` entry point): control steps per second of an episode of
:class:`FormationEnv` driven by the seed's controller as a policy, beside
``visform.run`` on the same scenario (no video, no figures), in one
run, taking turns. All by CPU time, set-up included (building the parts, the
reset).

What each side does beyond the common loop (sensing, the seed's laws, the
voltage guard, physics, the log's running values and history): the loop,
as ``visform run``, writes log.csv (a formatted row a step) and summary.json;
the env, as made by default (no ``log_dir``), writes no file but builds each
step's observation and info (fresh copies). ``env_logged`` is the env with a
``log_dir``, writing each episode's log.csv as the loop does: like for like,
its gap to the loop is what the observation, the info and the policy call cost;
the target is on it (at least 0.95 of the loop's steps per second)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from visform.apps.bench.harness import Budget, Figure, Target, case
from visform.envs.formation import FormationEnv, SeedPolicy
from visform.session import driver
from visform.sim import scenario as scenarios

LIKE_FOR_LIKE_MIN = 0.95      # the logged env's steps per second over the loop's


def _episode(env: FormationEnv, policy: SeedPolicy, seed: int) -> int:
    obs, info = env.reset(seed=seed)
    policy.reset()
    steps, done = 0, False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        steps, done = steps + 1, terminated or truncated
    return steps


def _env_case(name: str, scenario_name: str):
    @case(name)
    def run(b: Budget) -> list[Figure]:
        s = scenarios.load(scenario_name)
        if b.loop_duration is not None:
            s = s.with_overrides(duration=min(b.loop_duration, s.timing.duration))
        loop_rate, env_rate, logged_rate = [], [], []
        with tempfile.TemporaryDirectory() as d:
            env = FormationEnv(s, tolerance=0.0)          # never terminates early: the whole duration
            logged = FormationEnv(s, tolerance=0.0, log_dir=Path(d) / "env")
            policies = {env: SeedPolicy(env), logged: SeedPolicy(logged)}
            driver.run(s.with_overrides(duration=0.5), Path(d) / "warmup", video=False, progress=False,
                     figures=False)
            for e in (env, logged):
                _episode(e, policies[e], s.seed)
            for k in range(b.loop_repeats):
                c0 = time.process_time()
                steps = driver.run(s, Path(d) / f"r{k}", video=False, progress=False, figures=False).summary["steps"]
                loop_rate.append(steps / (time.process_time() - c0))
                for e, rates in ((env, env_rate), (logged, logged_rate)):
                    c0 = time.process_time()
                    steps = _episode(e, policies[e], s.seed)
                    rates.append(steps / (time.process_time() - c0))
            env.close()
            logged.close()
        note = f"{s.timing.duration:g} s simulated, n={s.n}, {s.plane} plane, set-up included"
        base = f"{name}.loop"
        return [
            Figure(base, "steps/s", tuple(loop_rate), lower_is_better=False,
                   note="visform.run (log.csv, summary.json), " + note),
            Figure(f"{name}.env", "steps/s", tuple(env_rate), lower_is_better=False, baseline=base,
                   note="FormationEnv + SeedPolicy (no log_dir: no file), " + note),
            Figure(f"{name}.env_vs_loop", "x", tuple(e / lp for e, lp in zip(env_rate, loop_rate)),
                   lower_is_better=False,
                   note="env steps/s over loop steps/s, repeat by repeat (the env writes no file)"),
            Figure(f"{name}.env_logged", "steps/s", tuple(logged_rate), lower_is_better=False, baseline=base,
                   note="FormationEnv(log_dir=...) + SeedPolicy, each episode's log.csv written, " + note),
            Figure(f"{name}.env_logged_vs_loop", "x", tuple(e / lp for e, lp in zip(logged_rate, loop_rate)),
                   lower_is_better=False, target=Target(">=", LIKE_FOR_LIKE_MIN),
                   note="like for like (both write log.csv): the observation, info and policy call's cost"),
        ]


_env_case("envs.paper_sim1", "paper-sim1")
_env_case("envs.paper_experiment", "paper-experiment")
