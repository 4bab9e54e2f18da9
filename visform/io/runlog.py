"""The run log (`log.csv`, one row per control step) and its summary.

Columns, as the interface spec fixes them: `t`; for each robot i the world's
true pose `x{i},y{i},phi{i}`, the pose the controller used `mu{i},mv{i},mphi{i}`
(empty when not measured), the voltages `uR{i},uL{i}`; then `e1..e{2n}`.
Rows are flushed as written, so an interrupted run keeps every finished step.
Live runs (no truth: those columns empty) add TIMING_COLUMNS at the end: the
frame's capture time and the send time of its commands on the monotonic clock
(s), and the processing latency between them (ms).
"""

from __future__ import annotations

import csv
from math import isfinite
from pathlib import Path
from typing import Sequence

import numpy as np

TIMING_COLUMNS = ("t_capture", "latency_ms", "t_send")   # live runs: monotonic s, ms, monotonic s


def log_header(n: int) -> list[str]:
    cols = ["t"]
    for i in range(1, n + 1):
        cols += [f"x{i}", f"y{i}", f"phi{i}", f"mu{i}", f"mv{i}", f"mphi{i}", f"uR{i}", f"uL{i}"]
    return cols + [f"e{k}" for k in range(1, 2 * n + 1)]


def _fmt(x: float) -> str:
    return f"{x:.9g}" if isfinite(x) else ""


class RunLog:
    """Writes log.csv row by row and keeps the arrays needed for the summary
    and the figures."""

    def __init__(self, path: Path, n: int, extra: Sequence[str] = ()):
        """`extra`: columns after the spec's (live runs: TIMING_COLUMNS)."""
        self.n = n
        self.extra = tuple(extra)
        self._fh = open(path, "w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(log_header(n) + list(self.extra))
        self._fh.flush()
        self.t: list[float] = []
        self.truth: list[np.ndarray] = []
        self.measured: list[np.ndarray] = []
        self.voltages: list[np.ndarray] = []
        self.errors: list[np.ndarray] = []

    def write(self, t: float, truth: np.ndarray, measured: np.ndarray, voltages: np.ndarray,
              error: np.ndarray, extra: Sequence[float] = ()) -> None:
        """truth, measured (n, 3); voltages (n, 2) [uR, uL]; error (2n,); `extra`
        the values of the extra columns. NaN is written as an empty field."""
        per_robot = np.concatenate([truth, measured, voltages], axis=1)  # (n, 8)
        row = [_fmt(v) for v in [float(t), *per_robot.ravel().tolist(), *np.ravel(error).tolist(),
                                 *(float(x) for x in extra)]]
        self._csv.writerow(row)
        self._fh.flush()
        self.t.append(t)
        self.truth.append(truth.copy())
        self.measured.append(measured.copy())
        self.voltages.append(voltages.copy())
        self.errors.append(error.copy())

    def close(self) -> None:
        self._fh.close()

    def arrays(self) -> dict[str, np.ndarray]:
        """t (T,), truth (T, n, 3), measured (T, n, 3), voltages (T, n, 2), errors (T, 2n)."""
        n = self.n
        def stack(rows, shape):
            return np.array(rows) if rows else np.zeros((0,) + shape)
        return {"t": np.array(self.t), "truth": stack(self.truth, (n, 3)),
                "measured": stack(self.measured, (n, 3)),
                "voltages": stack(self.voltages, (n, 2)), "errors": stack(self.errors, (2 * n,))}


def settle_time(t: np.ndarray, norms: np.ndarray, fraction: float = 0.01) -> float | None:
    """First time after which the error norm stays below `fraction` of its
    initial value (interfaces spec), or None if it never does."""
    if len(norms) == 0 or not np.isfinite(norms[0]) or norms[0] == 0:
        return None
    above = np.nonzero(~(norms < fraction * norms[0]))[0]
    if len(above) == 0:
        return float(t[0])
    last = above[-1]
    return None if last + 1 >= len(t) else float(t[last + 1])
