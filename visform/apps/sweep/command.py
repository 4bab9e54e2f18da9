"""`visform sweep SWEEP [--workers N | --scheduler tcp://HOST:PORT] [--out DIR]
[--keep-runs]` and `visform sweep --list`."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

from visform.common.errors import InputError


def sweep_command(args) -> int:
    if args.list:
        from visform.apps.sweep import spec

        for name in spec.builtin_names():
            sw = spec.load(name)
            print(f"{name:<20} {len(sw.runs):>5} runs  {sw.description}")
        return 0
    if args.sweep is None:
        raise InputError("visform sweep: give a sweep file or a built-in name (visform sweep --list)")
    from visform.apps.sweep import engine

    # a local cluster's workers start (a process each: Python, Dask, the run's modules)
    # while this process reads the sweep file and validates every run
    cluster = engine.Cluster(args.workers, args.scheduler)
    closing = None
    try:
        from visform.session.driver import check_writable
        from visform.apps.sweep import spec

        sweep = spec.load(args.sweep)
        out = Path(args.out) if args.out else Path("sweeps") / sweep.name
        check_writable(out)
        outcome = engine.execute(sweep, out, cluster=cluster, keep_runs=args.keep_runs)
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
        from visform.apps.sweep import figures

        written = figures.write_all(sweep, out)
        print(f"results in {out}/results.csv; " + ", ".join(p.name for p in written))
        return 0
    finally:
        if closing is None:
            cluster.close()
        else:
            closing.join()
