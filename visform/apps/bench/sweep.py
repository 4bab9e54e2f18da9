"""The sweep benchmark: runs per second of a Dask LocalCluster with one and
with two worker processes (by the wall clock: the point is parallelism), the
scheduler's overhead per task, and the speed-up a cluster of N workers can
expect from them.

The same runs (paper-experiment, short, different noise seeds) go to each
cluster after a warm-up run per worker (imports, first-call caches), so the
figure is the steady state of a long sweep. The overhead is the wall time per
task of many no-op tasks on the two-worker cluster: what the scheduler, the
client and the comms cost each task, the serial part that bounds a cluster.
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


def _tasks(duration: float, count: int) -> list[RunTask]:
    data = load_toml(scenario.builtin_path("paper-experiment"))
    tasks = []
    for seed in range(count):
        run = {**data, "duration": duration, "seed": seed}
        tasks.append(RunTask(run_key(run), run, "paper-experiment.toml", "paper-experiment", None))
    return tasks


def _measure(workers: int, warm: list[RunTask], tasks: list[RunTask], noop: int) -> tuple[float, float]:
    """(wall seconds for `tasks`, wall seconds per no-op task) on a fresh LocalCluster."""
    from visform.apps.sweep import engine

    with engine.connect(workers, None) as (client, _):
        client.gather([client.submit(run_task, t, pure=False) for t in warm[:workers]])
        t0 = time.perf_counter()
        results = client.gather([client.submit(run_task, t, pure=False) for t in tasks])
        wall = time.perf_counter() - t0
        if any(r["status"] != "ok" for r in results):
            raise RuntimeError(f"a benchmark run failed: {[r['error'] for r in results if r['error']]}")
        per_task = 0.0
        if noop:
            t0 = time.perf_counter()
            client.gather([client.submit(_noop, i, pure=False) for i in range(noop)])
            per_task = (time.perf_counter() - t0) / noop
    return wall, per_task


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
    overheads = []
    for workers in order:
        wall, per_task = _measure(workers, warm, tasks, noop if workers == 2 else 0)
        walls[workers].append(wall)
        if workers == 2:
            overheads.append(per_task)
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
        Figure("sweep.run_cost", "s", (cost,), note="wall time per run on one worker"),
        Figure("sweep.scheduler_overhead", "ms", (1e3 * overhead,),
               note=f"wall time per no-op task, {noop} tasks on 2 workers (best of {len(overheads)})"),
    ]
    for n in PROJECTED:
        figs.append(Figure(f"sweep.projected_speedup.workers{n}", "x",
                           (1.0 / (1.0 / n + overhead / cost),), lower_is_better=False,
                           note=f"1 / (1/{n} + overhead / run cost); ceiling {cost / overhead:,.0f}x"))
    return figs
