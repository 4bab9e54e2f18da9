"""`visform sweep SWEEP [--workers N | --scheduler tcp://HOST:PORT] [--out DIR]
[--keep-runs]` and `visform sweep --list`."""

from __future__ import annotations

import sys
from pathlib import Path

from visform.apps.run import _check_writable
from visform.apps.sweep import spec
from visform.common.errors import InputError


def sweep_command(args) -> int:
    if args.list:
        for name in spec.builtin_names():
            sw = spec.load(name)
            print(f"{name:<20} {len(sw.runs):>5} runs  {sw.description}")
        return 0
    if args.sweep is None:
        raise InputError("visform sweep: give a sweep file or a built-in name (visform sweep --list)")
    sweep = spec.load(args.sweep)          # every run resolved and validated before anything runs
    out = Path(args.out) if args.out else Path("sweeps") / sweep.name
    _check_writable(out)
    from visform.apps.sweep import engine, figures

    outcome = engine.execute(sweep, out, workers=args.workers, scheduler=args.scheduler,
                             keep_runs=args.keep_runs)
    counts = ", ".join(f"{n} {status}" for status, n in sorted(outcome.statuses.items())) or "none"
    done = sum(outcome.statuses.values())
    print(f"{sweep.name}: {done} of {outcome.runs} runs in the table ({counts}); {outcome.ran} run now "
          f"on {outcome.cluster} in {outcome.wall_s:.1f} s, {outcome.reused} reused")
    if outcome.interrupted:
        print(f"results in {out}/results.csv")
        sys.stderr.write("visform: interrupted; results.csv holds every finished run, "
                         "rerun the same command to resume\n")
        return 130
    written = figures.write_all(sweep, out)
    print(f"results in {out}/results.csv; " + ", ".join(p.name for p in written))
    return 0

