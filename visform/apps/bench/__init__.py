"""`visform bench`: the performance suite (harness, cases, report).

Every figure is timed on one core: this entry point holds the BLAS/OpenMP
pools to one thread through the environment before the suite loads numpy and
OpenCV (in a process where they are already loaded, the report says so).
"""

from __future__ import annotations

import os
import sys


def bench_command(args) -> int:
    from visform.apps.cli import THREAD_POOLS

    # numpy and OpenCV size their pools when they load: loaded already with any other
    # setting (the user's, or none: a caller other than the CLI), the report says so
    loaded_before = [m for m in ("numpy", "cv2") if m in sys.modules and
                     any(os.environ.get(name) != "1" for name in THREAD_POOLS)]
    for name in THREAD_POOLS:
        os.environ[name] = "1"
    import json
    import time
    from datetime import datetime, timezone

    from visform.apps.bench import cases  # noqa: F401  (registers the cases)
    from visform.apps.bench.harness import (
        FULL,
        QUICK,
        limit_threads,
        load_plugins,
        machine_info,
        run_suite,
        select,
    )
    from visform.apps.bench.report import (
        load_saved,
        markdown_table,
        text_table,
        to_json,
    )

    if args.markdown:               # render a saved run, measure nothing
        print(markdown_table(load_saved(args.markdown)))
        return 0
    b = QUICK if args.quick else FULL
    load_plugins()
    names = select(args.only)
    threads = limit_threads(THREAD_POOLS, loaded_before)
    machine = machine_info()
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    show = sys.stderr.isatty()
    res = run_suite(names, b, (lambda n: sys.stderr.write(f"\rbench: {n:<48}")) if show else (lambda _: None))
    if show:
        sys.stderr.write("\r" + " " * 56 + "\r")
    out = to_json(res, "quick" if args.quick else "full", machine, threads, started,
                  time.perf_counter() - t0, args.only)
    if args.json:
        print(json.dumps(out, indent=1))
    elif args.markdown == "":
        print(markdown_table(out))
    else:
        print(text_table(out))
    return 1 if res.errors else 0
