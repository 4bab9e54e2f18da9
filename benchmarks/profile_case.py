"""Profile what the cases of `visform bench` whose name contains NAME time, to
see what limits a figure: ``python benchmarks/profile_case.py NAME [--full] [--top N]``.

The profiler runs only inside the measured calls (the suite's timing loops,
closed-loop runs, the environments' episodes and offline decode/track passes),
not during set-up, with the quick budget unless --full. It prints the
functions with the most time of their own, then the most cumulative time.
cProfile slows small Python calls: read shares, not absolute times.
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import importlib
import os
import pstats
import sys

from visform.apps.cli import THREAD_POOLS

# (module, attribute): the calls inside which the suite measures
MEASURED = (("visform.apps.bench.harness", "per_call_many"), ("visform.session.driver", "run"),
            ("visform.apps.bench.offline", "decode_seconds"), ("visform.apps.bench.offline", "visform_track_seconds"),
            ("visform.envs.bench", "_episode"))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("name", help="substring of the case names, as visform bench --only")
    p.add_argument("--full", action="store_true", help="the full budget instead of --quick's")
    p.add_argument("--top", type=int, default=15, help="rows of each listing (default 15)")
    args = p.parse_args()
    loaded_before = [m for m in ("numpy", "cv2") if m in sys.modules]
    for name in THREAD_POOLS:        # one thread per pool, as `visform bench` times
        os.environ[name] = "1"
    from visform.apps.bench import cases  # noqa: F401  (registers the cases)
    from visform.apps.bench.harness import (
        FULL,
        QUICK,
        limit_threads,
        load_plugins,
        run_suite,
        select,
    )

    load_plugins()
    limit_threads(THREAD_POOLS, loaded_before)
    names = select(args.name)
    prof = cProfile.Profile()
    depth = [0]

    def profiled(fn):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            depth[0] += 1
            if depth[0] == 1:
                prof.enable()
            try:
                return fn(*a, **k)
            finally:
                depth[0] -= 1
                if depth[0] == 0:
                    prof.disable()
        return wrapper
    for module, attr in MEASURED:
        try:
            mod = importlib.import_module(module)
        except ImportError:
            continue
        setattr(mod, attr, profiled(getattr(mod, attr)))
    res = run_suite(names, FULL if args.full else QUICK)
    print(f"cases: {', '.join(names)}; skipped: {res.skipped or 'none'}; errors: {res.errors or 'none'}")
    stats = pstats.Stats(prof)
    stats.sort_stats("tottime").print_stats(args.top)
    stats.sort_stats("cumulative").print_stats(args.top)


if __name__ == "__main__":
    main()
