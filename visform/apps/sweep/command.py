"""`visform sweep SWEEP [--workers N | --scheduler tcp://HOST:PORT] [--out DIR]
[--keep-runs]` and `visform sweep --list`."""

from __future__ import annotations

import gc
import importlib
import sys
import threading
from pathlib import Path

from visform.common.errors import InputError, check_writable


def sweep_command(args) -> int:
    from visform.apps.sweep import spec

    if args.list:
        for name in spec.builtin_names():
            sw = spec.load(name)
            print(f"{name:<20} {len(sw.runs):>5} runs  {sw.description}")
        return 0
    if args.sweep is None:
        raise InputError("visform sweep: give a sweep file or a built-in name (visform sweep --list)")
    # the sweep file read, every run validated and --out checked before anything starts:
    # bad input costs no worker
    sweep = spec.load(args.sweep)
    out = Path(args.out) if args.out else Path("sweeps") / sweep.name
    check_writable(out)
    from visform.apps.sweep import engine

    if args.scheduler is None:
        # a local cluster's workers boot (the fork server's imports) while this process
        # imports Dask and starts the scheduler
        engine.start_fork_server()
    cluster = engine.Cluster(args.workers, args.scheduler)
    # the figures' modules (matplotlib, 0.8 s) load beside the runs once the first rows are
    # in, not after the last (nor beside the first run, whose row the start-up waits for)
    loading = threading.Thread(target=importlib.import_module, args=("visform.apps.sweep.figures",),
                               name="visform-sweep-figures", daemon=True)
    closing = None
    try:
        outcome = engine.execute(sweep, out, cluster=cluster, keep_runs=args.keep_runs,
                                 first_rows=loading.start)
        # the workers stop while the figures are drawn
        closing = threading.Thread(target=cluster.close, name="visform-sweep-close")
        closing.start()
        counts = ", ".join(f"{n} {status}" for status, n in sorted(outcome.statuses.items())) or "none"
        done = sum(outcome.statuses.values())
        print(f"{sweep.name}: {done} of {outcome.runs} runs in the table ({counts}); {outcome.ran} run now "
              f"on {outcome.cluster} in {outcome.wall_s:.1f} s, {outcome.reused} reused")
        if outcome.interrupted:
            print(f"results in {out}/results.csv")
            sys.stderr.write("visform: interrupted; results.csv holds every finished run, "
                             "rerun the same command to resume\n")
            return 130
        from visform.apps.sweep import figures      # (or waits for the loading thread's import)

        written = figures.write_all(sweep, out)
        print(f"results in {out}/results.csv; " + ", ".join(p.name for p in written))
        return 0
    finally:
        if closing is None:
            cluster.close()
        else:
            closing.join()
        if loading.ident is not None:
            loading.join()
        # every file is written and closed: the interpreter's last collections would only walk
        # Dask's and matplotlib's objects (0.3-0.6 s at exit)
        gc.freeze()
