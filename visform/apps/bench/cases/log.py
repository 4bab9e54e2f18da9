"""`log_share.n100` and `stage.log.n100`: the log's share of a 100-robot run
by format and rate, and one 100-robot row against the writers before it."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from visform.apps.bench.harness import QUICK, Budget, Figure, Target, case, per_call_many, times_ms
from visform.common.stage_clock import StageClock

LOG_N = 100
LOG_VARIANTS = (("csv", 1), ("npz", 1), ("csv", 5), ("npz", 2))   # (format, every k-th step)


@case("log_share.n100")
def _log_share(b: Budget) -> list[Figure]:
    """The log's share of a 30 s world-plane run at 100 robots, by format and rate."""
    from visform.apps.bench.scale import grid_scenario
    s = grid_scenario(LOG_N, 1.0 if b is QUICK else 30.0)
    figs = []
    for fmt, every in LOG_VARIANTS:
        label = f"log_share.n{LOG_N}.{fmt}" + ("" if every == 1 else f"_every{every}")
        with tempfile.TemporaryDirectory() as d:
            from visform.session import driver
            from visform.sim.loop import Probes
            driver.run(s.with_overrides(duration=min(1.0, s.timing.duration)), Path(d) / "w", video=False,
                     progress=False, figures=False, log_format=fmt, log_every=every)
            shares = []
            for k in range(max(3, b.loop_repeats)):
                clock = StageClock()
                c0 = time.process_time()
                driver.run(s, Path(d) / f"r{k}", video=False, progress=False, figures=False,
                           probes=Probes(clock=clock), log_format=fmt, log_every=every)
                shares.append(100 * sum(clock.times["log"]) / (time.process_time() - c0))
        # the target is met with --log-format npz; log.csv stays the default (text's floor is
        # CPython's %.9g formatting, about 0.15 ms a 100-robot row)
        figs.append(Figure(label, "%", tuple(shares), target=Target("<=", 10) if fmt == "npz" else None,
                           note=f"log.{fmt}, every {every} step(s), of the whole {s.timing.duration:g} s run's CPU time"
                                + ("" if fmt == "npz" else " (the default format; the target is log.npz's)")))
    return figs


@case("stage.log.n100")
def _log_rows_100(b: Budget) -> list[Figure]:
    """One 100-robot log row, block-formatted, against the row-by-row csv writer it
    replaced, and against formatting the row's numbers alone (the floor of text)."""
    import csv as csv_mod

    from visform.io.runlog import RunLog, log_header
    n = LOG_N
    rng = np.random.default_rng(0)
    truth, meas, u, e = rng.standard_normal((n, 3)), rng.standard_normal((n, 3)), rng.standard_normal((n, 2)), \
        rng.standard_normal(2 * n)
    values = tuple([0.5, *np.concatenate([truth, meas, u], axis=1).ravel().tolist(), *e.tolist()])
    row = ",".join(["%.9g"] * len(values)) + "\r\n"
    with tempfile.TemporaryDirectory() as d:
        log = RunLog(Path(d) / "log.csv", n)
        fh = open(Path(d) / "old.csv", "w", newline="")
        w = csv_mod.writer(fh)
        w.writerow(log_header(n))

        def row_by_row():
            per = np.concatenate([truth, meas, u], axis=1)
            w.writerow([f"{v:.9g}" for v in [0.5, *per.ravel().tolist(), *e.tolist()]])
            fh.flush()
        try:
            ours, base, floor = per_call_many([lambda: log.write(0.5, truth, meas, u, e), row_by_row,
                                               lambda: row % values], b)
        finally:
            log.close()
            fh.close()
    bname = "stage.log.n100.row_by_row"
    return [times_ms("stage.log.n100", ours, baseline=bname, note="block-formatted log.csv, per row (1001 numbers)"),
            times_ms(bname, base, note="csv.writer row by row, flushed (the writer before blocks)"),
            times_ms("stage.log.n100.format_only", floor,
                     note="the row's 1001 numbers through one %.9g format call, no file: the floor of text")]
