"""The sweep benchmark: runs per second of a Dask LocalCluster with one and
with two worker processes (by the wall clock: the point is parallelism), the
scheduler's overhead per task, and the speed-up a cluster of N workers can
expect from them.

The same runs (paper-experiment, short, different noise seeds) go to each
cluster after a warm-up run per worker (imports, first-call caches), so the
figure is the steady state of a long sweep. The overhead is the wall time per
task of many no-op tasks on the two-worker cluster: what the scheduler, the
client and the comms cost each task, the serial part that bounds a cluster.
The occupancy (how many workers were busy on average while the runs went
through) shows whether the engine keeps its workers fed even where other load
on the machine makes the speed-up itself meaningless.
Projection (Amdahl, with the overhead as the serial part of each run):
speed-up(N) = 1 / (1/N + overhead / run cost), whose ceiling is run cost /
overhead workers' worth.
"""

from __future__ import annotations

import time

from visform.apps.bench.harness import Budget, Figure, Skip, Target
from visform.apps.sweep.spec import run_key
from visform.apps.sweep.worker import RunTask, run_task
from visform.common.tables import load_toml
from visform.sim import scenario

NOOP_TASKS = 300
PROJECTED = (8, 64, 512)


def _noop(i: int) -> int:
    return i


def _timed_run(task: RunTask) -> tuple[float, float, dict]:
    """run_task with its start and end on the machine's clock (one machine:
    the workers share it)."""
    t0 = time.time()
    result = run_task(task)
    return t0, time.time(), result


def _tasks(duration: float, count: int) -> list[RunTask]:
    data = load_toml(scenario.builtin_path("paper-experiment"))
    tasks = []
    for seed in range(count):
        run = {**data, "duration": duration, "seed": seed}
        tasks.append(RunTask(run_key(run), run, "paper-experiment.toml", "paper-experiment", None))
    return tasks


def _measure(workers: int, warm: list[RunTask], tasks: list[RunTask],
             noop: int) -> tuple[float, float, float]:
    """(wall seconds for `tasks`, workers busy on average meanwhile, wall
    seconds per no-op task) on a fresh LocalCluster."""
    from visform.apps.sweep import engine

    with engine.connect(workers, None) as (client, _):
        client.gather([client.submit(run_task, t, pure=False) for t in warm[:workers]])
        t0 = time.perf_counter()
        timed = client.gather([client.submit(_timed_run, t, pure=False) for t in tasks])
        wall = time.perf_counter() - t0
        results = [r for _, _, r in timed]
        if any(r["status"] != "ok" for r in results):
            raise RuntimeError(f"a benchmark run failed: {[r['error'] for r in results if r['error']]}")
        busy = sum(t1 - t0 for t0, t1, _ in timed)
        busy /= max(t1 for _, t1, _ in timed) - min(t0 for t0, _, _ in timed)
        per_task = 0.0
        if noop:
            t0 = time.perf_counter()
            client.gather([client.submit(_noop, i, pure=False) for i in range(noop)])
            per_task = (time.perf_counter() - t0) / noop
    return wall, busy, per_task


def throughput(b: Budget) -> list[Figure]:
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise Skip("Dask distributed is not installed (pip install 'visform[sweep]')") from None
    quick = b.loop_duration is not None
    duration, count = (2.0, 6) if quick else (6.0, 16)
    warm = _tasks(1.0, 2)
    tasks = _tasks(duration, count)
    noop = NOOP_TASKS // (10 if quick else 1)
    # one worker, two, (full: two, one): load that drifts over the measurement hits both alike
    order = (1, 2) if quick else (1, 2, 2, 1)
    walls: dict[int, list[float]] = {1: [], 2: []}
    overheads, busy = [], []
    for workers in order:
        wall, occupied, per_task = _measure(workers, warm, tasks, noop if workers == 2 else 0)
        walls[workers].append(wall)
        if workers == 2:
            overheads.append(per_task)
            busy.append(occupied)
    one, two = min(walls[1]), min(walls[2])
    overhead = min(overheads)
    cost = one / count                      # wall seconds per run on one worker
    note = (f"{count} runs of paper-experiment, {duration:g} s simulated each; wall clock, best of "
            f"{len(walls[1])}")
    figs = [
        Figure("sweep.throughput.workers1", "runs/s", tuple(count / w for w in walls[1]),
               lower_is_better=False, note=note),
        Figure("sweep.throughput.workers2", "runs/s", tuple(count / w for w in walls[2]),
               lower_is_better=False, note=note, baseline="sweep.throughput.workers1"),
        Figure("sweep.speedup.workers2", "x", (one / two,), lower_is_better=False,
               target=Target(">=", 1.8),
               note="2 workers vs 1 on a 2-core machine; other load on the machine lowers it"),
        Figure("sweep.occupancy.workers2", "workers", tuple(busy), lower_is_better=False,
               note="workers busy on average while the two-worker cluster runs them (at most 2; "
                    "other load slows each run but does not lower this)"),
        Figure("sweep.run_cost", "s", (cost,), note="wall time per run on one worker"),
        Figure("sweep.scheduler_overhead", "ms", (1e3 * overhead,),
               note=f"wall time per no-op task, {noop} tasks on 2 workers (best of {len(overheads)})"),
    ]
    for n in PROJECTED:
        figs.append(Figure(f"sweep.projected_speedup.workers{n}", "x",
                           (1.0 / (1.0 / n + overhead / cost),), lower_is_better=False,
                           note=f"1 / (1/{n} + overhead / run cost); ceiling {cost / overhead:,.0f}x"))
    return figs
