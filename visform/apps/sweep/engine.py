"""Running a sweep's runs on Dask distributed: one task per run, results
streamed into ``results.csv`` as they finish.

By default a ``LocalCluster`` on 127.0.0.1 with one single-threaded worker
process per core (``--workers N`` for another count); ``--scheduler
tcp://HOST:PORT`` uses an existing cluster instead (``dask scheduler`` /
``dask worker``, dask-jobqueue, dask-kubernetes), whose workers must have the
same visform installed. Runs already in the table (by key) are not run again;
a worker that dies has its task run again by the scheduler (up to
``distributed.scheduler.allowed-failures`` times, then the row says ``lost``).
"""

from __future__ import annotations

import importlib.util
import logging
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

from visform.apps.sweep.worker import RunTask, run_task
from visform.common.errors import InputError

if TYPE_CHECKING:
    from visform.apps.sweep.spec import Sweep

INSTALL = "pip install 'visform[sweep]'"
CONNECT_TIMEOUT_S = 10.0

# A local cluster's Dask settings, for a few long single-threaded CPU-bound
# tasks rather than Dask's defaults (which serve a live dashboard and
# memory-hungry dataframes). Everything a worker process does besides the run
# takes the GIL from the run's thread. Measured with the defaults (a 10 s
# paper-experiment run): the worker process spent 1.28x the CPU time of the
# same run alone, its run's thread 1.08x (bench: sweep.run_in_worker).
LOCAL_CONFIG = {
    # a thread sampling the running task's stack every 10 ms, for a dashboard not served here
    "distributed.worker.profile.enabled": False,
    # set by the nanny to hand freed memory back to the OS at once; it also fixes glibc's
    # mmap threshold at 128 kB, so every frame-sized array is mapped and unmapped afresh
    # (3.3x the page faults of the same run alone)
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    # each server's event-loop health tick (20 ms), resource monitor (500 ms) and memory
    # monitor (100 ms): the runs' memory is bounded (the peak RSS benchmark), checks a
    # second apart are enough
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
    # workers forked from multiprocessing's fork server (start_fork_server), not spawned
    "distributed.worker.multiprocessing-method": "forkserver",
}
# imported by each local worker as it starts (dask_setup): the run's modules load
# before the first task, not inside it
PRELOAD = "visform.apps.sweep.worker"
# distributed.nanny.pre-spawn-environ's thread pools: one thread unless the environment says
DASK_THREAD_POOLS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def distributed():
    """The `distributed` package, or a one-line error saying how to install it."""
    try:
        import distributed as dd
    except ImportError:
        raise InputError(f"visform sweep needs Dask distributed, which is not installed: {INSTALL}") from None
    return dd


def start_fork_server() -> None:
    """Start multiprocessing's fork server, importing Dask and the run's modules
    (worker.RUN_MODULES) in a process of its own while this one goes on. A
    local cluster's nannies fork their workers from it (LOCAL_CONFIG): each is
    up as soon as the scheduler asks for it, instead of a fresh Python
    importing all that then (1.8-2.2 s of the start-up); one that exits skips
    the interpreter's teardown. SIGINT is ignored in it and so in every worker
    (a disposition kept across exec and fork): a terminal's Ctrl-C, sent to
    the whole process group, reaches only this process, which stops the
    cluster itself. Called again: nothing (the server is running)."""
    import multiprocessing
    from multiprocessing import forkserver

    from visform.apps.sweep.worker import RUN_MODULES

    if importlib.util.find_spec("distributed") is None:
        distributed()                                   # the one-line error
    for name in DASK_THREAD_POOLS:       # as a nanny sets them for a worker it spawns (and in this
        os.environ.setdefault(name, "1")    # process), before the server loads numpy
    multiprocessing.get_context("forkserver").set_forkserver_preload(["distributed", *RUN_MODULES])
    main = threading.current_thread() is threading.main_thread()     # where signal.signal works
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        forkserver.ensure_running()
    finally:
        if main:
            signal.signal(signal.SIGINT, handler)


def default_workers() -> int:
    """One worker per core this process may use (cgroup and affinity limits included)."""
    from dask.system import CPU_COUNT

    return max(1, int(CPU_COUNT))


class Cluster:
    """A Dask client and what it runs on. A local cluster of its own starts in
    a thread of its own, its workers forked from the fork server
    (start_fork_server, called first if it was not), `wait` waits for them
    (and raises what stopped one from starting); it holds LOCAL_CONFIG until
    `close`, which closes it."""

    def __init__(self, workers: int | None, scheduler: str | None):
        self.client = self._local = self._settings = self._failed = None
        self._starting: threading.Thread | None = None
        if scheduler is not None:
            dd = distributed()
            try:
                self.client = dd.Client(scheduler, timeout=CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
            n = len(self.client.scheduler_info(n_workers=-1)["workers"])
            self.description = f"{n} worker(s) at {scheduler}"
            return
        start_fork_server()         # before this process imports Dask
        dd = distributed()
        import dask

        n = workers or default_workers()
        self.description = f"{n} local worker(s)"
        # read by each nanny as the cluster makes it, on its event loop: held until close
        self._settings = dask.config.set(LOCAL_CONFIG)
        self._starting = threading.Thread(target=self._start, args=(dd, n), name="visform-sweep-cluster",
                                          daemon=True)
        self._starting.start()

    def _start(self, dd, n: int) -> None:
        try:
            # SIGINT blocked in this thread, so in the cluster's event-loop thread: it is handled
            # in the main thread (the workers ignore it: start_fork_server)
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
            # no dashboard; the scheduler's own HTTP server on a free loopback port
            self._local = dd.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                          host="127.0.0.1", dashboard_address=None,
                                          silence_logs=logging.CRITICAL, preload=[PRELOAD],
                                          scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
            self.client = dd.Client(self._local)
        except BaseException as exc:      # raised by wait()
            self._failed = exc

    def wait(self) -> None:
        """Until every local worker has started (an external cluster: at once)."""
        if self._starting is not None:
            self._starting.join()
            self._starting = None
        if self._failed is not None:
            raise self._failed

    def close(self) -> None:
        if self._starting is not None:
            self._starting.join()
            self._starting = None
        if self.client is not None:
            self.client.close()
            self.client = None
        if self._local is not None:
            self._local.close()
            self._local = None
        if self._settings is not None:
            self._settings.__exit__(None, None, None)
            self._settings = None


@contextmanager
def connect(workers: int | None, scheduler: str | None) -> Iterator[tuple[object, str]]:
    """A Dask client (its workers started) and a description of its cluster; a
    LocalCluster of its own is closed on the way out."""
    cluster = Cluster(workers, scheduler)
    try:
        cluster.wait()
        yield cluster.client, cluster.description
    finally:
        cluster.close()


@dataclass
class Outcome:
    runs: int               # rows of the sweep
    reused: int             # taken from an earlier results.csv
    ran: int                # finished in this call
    statuses: dict[str, int]
    interrupted: bool
    wall_s: float
    cluster: str


def execute(sweep: Sweep, out: Path, *, workers: int | None = None, scheduler: str | None = None,
            cluster: Cluster | None = None, keep_runs: bool = False,
            progress: bool | None = None, first_rows: Callable[[], None] | None = None) -> Outcome:
    """Run every run of `sweep` not yet in ``out/results.csv`` on `cluster`
    (left open), else on a cluster of `workers` or at `scheduler` made and
    closed here; `first_rows` is called once the first runs that finish are in
    the table. Ctrl-C (or SIGTERM) cancels what is still running; the table
    keeps what finished."""
    from tqdm import tqdm

    from visform.apps.sweep.table import ResultsTable

    out.mkdir(parents=True, exist_ok=True)
    table = ResultsTable(out / "results.csv", sweep)
    reused = sum(table.done(r.key) for r in sweep.runs)
    todo: dict[str, RunTask] = {}
    for r in sweep.runs:
        if not table.done(r.key) and r.key not in todo:
            keep = str((out / "runs" / r.key).resolve()) if keep_runs else None
            todo[r.key] = RunTask(r.key, r.data, sweep.base_file, sweep.base_source, keep)
    t0 = time.perf_counter()
    table.write()
    interrupted, ran, where = False, 0, "no runs left"
    if todo:
        dd = distributed()
        with _using(cluster, workers, scheduler) as (client, where):
            show = sys.stderr.isatty() if progress is None else progress
            bar = tqdm(total=len(todo), desc=sweep.name, unit="run", disable=not show)
            # run_task never raises (a failing run is an error row); a task whose worker
            # dies is rescheduled by the scheduler itself (allowed-failures)
            futures = {client.submit(run_task, task, key=f"visform-run-{key}", pure=False): key
                       for key, task in todo.items()}
            try:
                # the runs that finished while the table was last written, together
                for batch in dd.as_completed(futures).batches():
                    for fut in batch:
                        try:
                            result = fut.result()
                        except Exception as exc:   # the task never came back (e.g. KilledWorker)
                            result = {"status": "lost", "error": f"{type(exc).__name__}: {exc}"}
                        table.record(futures[fut], result)
                    table.write()
                    if ran == 0 and first_rows is not None:
                        first_rows()
                    ran += len(batch)
                    bar.update(len(batch))
            except KeyboardInterrupt:
                interrupted = True
                client.cancel(list(futures))
            finally:
                bar.close()
    rows = table.rows()
    statuses: dict[str, int] = {}
    for row in rows:
        statuses[row["status"]] = statuses.get(row["status"], 0) + 1
    return Outcome(len(sweep.runs), reused, ran, statuses, interrupted,
                   time.perf_counter() - t0, where)


@contextmanager
def _using(cluster: Cluster | None, workers: int | None, scheduler: str | None) -> Iterator[tuple[object, str]]:
    if cluster is None:
        with connect(workers, scheduler) as got:
            yield got
        return
    cluster.wait()
    yield cluster.client, cluster.description
