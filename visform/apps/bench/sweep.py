"""The sweep benchmarks: what a sweep pays beyond its runs, and how its
engine scales.

``sweep.run_in_worker``: the same paper-experiment run inside a Dask worker
of a local cluster (as ``visform sweep`` makes it) and alone in a plain
process (a ``multiprocessing`` spawn child, no Dask), the two taking turns;
then two at once, in a two-worker cluster and in two plain processes side by
side. Each run's wall time is taken inside its process (``run_task`` from
start to end), after a warm-up run in every process.

``sweep.startup`` and friends: ``visform sweep`` as a user runs it (a
subprocess, one worker, a small sweep file of the same runs), the time each of
its rows appears in ``results.csv``; its start-up is the first row's time less
that run's time alone, its wind-down the command's end after the last row,
its overhead the whole command less all its runs' times alone. Beside it
``visform run`` of one of those runs, less the run.

``sweep.latency_noise``: the built-in latency-noise sweep (140 runs of 30 s)
as a user waits for it, with one worker and with two (full suite only).

``sweep.throughput``: runs per second of a steady sweep (after a warm-up run
per worker) with one and two workers; the scheduler's overhead per task (the
wall time per task of many no-op tasks on the two-worker cluster: what the
scheduler, the client and the comms cost each task, the serial part that
bounds a cluster); the occupancy (how many workers were busy on average while
the runs went through). Projection (Amdahl, with the overhead as the serial
part of each run): speed-up(N) = 1 / (1/N + overhead / run cost), whose
ceiling is run cost / overhead workers' worth.
"""

from __future__ import annotations

import csv
import io
import multiprocessing
import subprocess
import sys
import tempfile
import textwrap
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from visform.apps.bench.harness import Budget, Figure, Skip, Skipped, Target
from visform.apps.sweep.spec import run_key
from visform.apps.sweep.worker import RunTask, run_task
from visform.common.tables import load_toml
from visform.sim import scenario

NOOP_TASKS = 300
PROJECTED = (8, 64, 512)
IN_WORKER_MAX = 1.1          # a run inside a worker, times the same run alone
STARTUP_MAX_S = 3.0
SPEEDUP_MIN = 1.8            # two workers against one, on 2 cores
POLL_S = 0.01                # how often results.csv is looked at while a sweep command runs


def _need_distributed() -> None:
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise Skip("Dask distributed is not installed (pip install 'visform[sweep]')") from None


def _noop(i: int) -> int:
    return i


def _timed_run(task: RunTask) -> tuple[float, float, dict]:
    """run_task with its start and end on the machine's clock (one machine:
    the workers share it)."""
    t0 = time.time()
    result = run_task(task)
    t1 = time.time()
    if result["status"] != "ok":
        raise RuntimeError(f"a benchmark run failed: {result['error']}")
    return t0, t1, result


def _tasks(duration: float, count: int) -> list[RunTask]:
    data = load_toml(scenario.builtin_path("paper-experiment"))
    tasks = []
    for seed in range(count):
        run = {**data, "duration": duration, "seed": seed}
        tasks.append(RunTask(run_key(run), run, "paper-experiment.toml", "paper-experiment", None))
    return tasks


# -- a run inside a worker, against the same run alone ----------------------------------------

@contextmanager
def _plain(processes: int) -> Iterator[ProcessPoolExecutor]:
    """`processes` plain spawned processes (no Dask), each with the run's modules loaded."""
    from visform.apps.sweep.worker import dask_setup

    with ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn"),
                             initializer=dask_setup, initargs=(None,)) as pool:
        yield pool


def _side_by_side(client, pool: ProcessPoolExecutor, workers: list[str], warm: RunTask,
                  tasks: list[RunTask], repeats: int) -> tuple[list[float], list[float]]:
    """Wall seconds of each run, in the workers and in the plain processes
    (as many at once as there are workers), the two taking turns."""
    k = len(workers)
    for w in workers:                                  # a warm-up run in every process
        client.submit(_timed_run, warm, workers=[w], pure=False).result()
    list(pool.map(_timed_run, [warm] * (2 * k)))
    dask_s, plain_s = [], []
    for r in range(repeats):
        batch = [tasks[(r * k + i) % len(tasks)] for i in range(k)]
        for t0, t1, _ in pool.map(_timed_run, batch):
            plain_s.append(t1 - t0)
        futures = [client.submit(_timed_run, t, workers=[w], pure=False) for t, w in zip(batch, workers)]
        for t0, t1, _ in client.gather(futures):
            dask_s.append(t1 - t0)
    return dask_s, plain_s


def run_in_worker(b: Budget) -> tuple[list[Figure], dict[str, float]]:
    """The figures, and each task's median time alone (by run key)."""
    from visform.apps.sweep import engine

    quick = b.loop_duration is not None
    duration, repeats = (3.0, 4) if quick else (10.0, 8)     # every one of the 4 tasks at least once
    tasks, warm = _tasks(duration, 4), _tasks(1.0, 1)[0]
    figs: list[Figure] = []
    alone_by_key: dict[str, list[float]] = {}
    what = f"paper-experiment, {duration:g} s simulated; wall clock inside the run's process"
    for k, label in ((1, ""), (2, ".pair")):
        with engine.connect(k, None) as (client, _), _plain(k) as pool:
            workers = sorted(client.scheduler_info(n_workers=-1)["workers"])
            dask_s, plain_s = _side_by_side(client, pool, workers, warm, tasks, repeats)
        for i, s in enumerate(plain_s if k == 1 else []):
            alone_by_key.setdefault(tasks[i % len(tasks)].key, []).append(s)
        ratios = tuple(d / p for d, p in zip(dask_s, plain_s))
        where = ("in the one worker of a local cluster" if k == 1 else
                 "in each of the two workers of a local cluster, both running")
        plain = "alone in a plain process" if k == 1 else "in two plain processes side by side"
        base = f"sweep.run_alone{label}"
        figs += [Figure(base, "s", tuple(plain_s), note=f"{what}: {plain}"),
                 Figure(f"sweep.run_in_worker{label}", "s", tuple(dask_s), baseline=base,
                        note=f"{what}: {where}"),
                 Figure(f"sweep.run_in_worker{label}.ratio", "x", ratios,
                        target=Target("<=", IN_WORKER_MAX),
                        note=f"the run {where} / the same run {plain}, turn by turn")]
    return figs, {key: float(np.median(v)) for key, v in alone_by_key.items()}


# -- the command as a user runs it ------------------------------------------------------------

def _command(args: list[str], results: Path | None = None) -> tuple[float, dict[str, float]]:
    """Wall seconds of `python -m visform ARGS`, and when each row of
    `results` first appeared (seconds after the launch, by run key)."""
    seen: dict[str, float] = {}
    size = -1
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "visform", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    while True:
        done = proc.poll() is not None
        now = time.perf_counter() - t0
        if results is not None and results.exists() and results.stat().st_size != size:
            text = results.read_text()
            size = len(text.encode())
            for row in csv.DictReader(io.StringIO(text)):
                seen.setdefault(row["key"], now)
        if done:
            break
        time.sleep(POLL_S)
    wall = time.perf_counter() - t0
    err = proc.stderr.read() if proc.stderr else ""
    if proc.returncode != 0:
        raise RuntimeError(f"visform {' '.join(args)} exited {proc.returncode}: {err.strip()[-400:]}")
    return wall, seen


def _small_sweep(folder: Path, duration: float, seeds: int) -> Path:
    path = folder / "small.toml"
    noise = load_toml(scenario.builtin_path("paper-experiment"))["effects"]["noise_sigma"]
    path.write_text(textwrap.dedent(f"""\
        name = "small"
        base = "paper-experiment"
        seeds = {seeds}
        [set]
        duration = {duration!r}
        [grid]
        "effects.noise_sigma" = [{noise!r}]
        """))
    return path


def command_overhead(b: Budget, alone: dict[str, float]) -> list[Figure]:
    """`visform sweep` of runs whose times alone are `alone` (by key), against
    `visform run` of one of them."""
    from visform.apps.sweep import spec

    quick = b.loop_duration is not None
    duration, seeds, repeats = (3.0, 4, 1) if quick else (10.0, 4, 3)
    startup, winddown, overhead, single = [], [], [], []
    with tempfile.TemporaryDirectory(prefix="visform-bench-sweep-") as d:
        path = _small_sweep(Path(d), duration, seeds)
        runs = spec.load(str(path)).runs
        missing = [r.key for r in runs if r.key not in alone]
        if missing:
            raise RuntimeError(f"the small sweep's runs differ from the timed ones ({len(missing)} not timed)")
        first = runs[0]
        for i in range(repeats):           # the sweep and the single run take turns
            out = Path(d) / f"sweep{i}"
            wall, seen = _command(["sweep", str(path), "--workers", "1", "--out", str(out)],
                                  out / "results.csv")
            if sorted(seen) != sorted(r.key for r in runs):
                raise RuntimeError(f"the sweep wrote {len(seen)} of its {len(runs)} rows")
            key0 = min(seen, key=seen.get)
            startup.append(seen[key0] - alone[key0])
            winddown.append(wall - max(seen.values()))
            overhead.append(wall - sum(alone[r.key] for r in runs))
            wall1, _ = _command(["run", "paper-experiment", "--duration", repr(duration), "--seed",
                                 str(first.seed), "--no-video", "--out", str(Path(d) / f"run{i}")])
            single.append(wall1 - alone[first.key])
    what = f"`visform sweep` of {len(runs)} paper-experiment runs of {duration:g} s, --workers 1 (a subprocess)"
    return [
        Figure("sweep.startup", "s", tuple(startup), target=Target("<=", STARTUP_MAX_S),
               note=f"{what}: from the launch to its first row in results.csv, less that run's time alone "
                    "(sweep.run_alone)"),
        Figure("sweep.winddown", "s", tuple(winddown),
               note=f"{what}: from its last row to its exit (cluster closed, figures, summary.md)"),
        Figure("sweep.overhead", "s", tuple(overhead), baseline="sweep.overhead.visform_run",
               note=f"{what}: its wall time less its runs' times alone"),
        Figure("sweep.overhead.visform_run", "s", tuple(single),
               note="`visform run` of the sweep's first run (--no-video, its figures drawn): its wall time "
                    "less the run's time alone"),
    ]


def latency_noise(b: Budget) -> list[Figure | Skipped]:
    """`visform sweep latency-noise` with one worker and with two, as a user waits for it."""
    if b.loop_duration is not None:
        return [Skipped("sweep.latency_noise", "--quick: run in the full suite only (about 5 minutes)")]
    walls: dict[int, float] = {}
    with tempfile.TemporaryDirectory(prefix="visform-bench-sweep-") as d:
        for workers in (1, 2):
            walls[workers], _ = _command(["sweep", "latency-noise", "--workers", str(workers),
                                          "--out", str(Path(d) / f"w{workers}")])
    note = "`visform sweep latency-noise` (140 runs of 30 s), the command's wall time"
    return [
        Figure("sweep.latency_noise.workers1", "s", (walls[1],), note=f"{note}, --workers 1"),
        Figure("sweep.latency_noise.workers2", "s", (walls[2],), baseline="sweep.latency_noise.workers1",
               note=f"{note}, --workers 2"),
        Figure("sweep.latency_noise.speedup", "x", (walls[1] / walls[2],), lower_is_better=False,
               target=Target(">=", SPEEDUP_MIN),
               note="the wall time a user waits with one worker / with two, on a 2-core machine; "
                    "other load on the machine lowers it"),
    ]


# -- throughput of a steady sweep -------------------------------------------------------------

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
        busy = sum(t1 - t0 for t0, t1, _ in timed)
        busy /= max(t1 for _, t1, _ in timed) - min(t0 for t0, _, _ in timed)
        per_task = 0.0
        if noop:
            t0 = time.perf_counter()
            client.gather([client.submit(_noop, i, pure=False) for i in range(noop)])
            per_task = (time.perf_counter() - t0) / noop
    return wall, busy, per_task


def throughput(b: Budget) -> list[Figure]:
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
               note="steady state (warm workers, start-up excluded), 2 workers vs 1 on a 2-core machine; "
                    "other load on the machine lowers it"),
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


def all_figures(b: Budget) -> list[Figure | Skipped]:
    """Every sweep figure: the run in a worker, the command's overhead, the
    steady throughput, then latency-noise (the longest)."""
    _need_distributed()
    figs, alone = run_in_worker(b)
    return [*figs, *command_overhead(b, alone), *throughput(b), *latency_noise(b)]
