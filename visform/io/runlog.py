"""The run log (`log.csv`, one row per control step) and its summary.

Columns, as the interface spec fixes them: `t`; for each robot i the world's
true pose `x{i},y{i},phi{i}`, the pose the controller used `mu{i},mv{i},mphi{i}`
(empty when not measured), the voltages `uR{i},uL{i}`; then `e1..e{2n}`.

Two formats, the same columns: ``log.csv`` (the default; numbers as ``%.9g``,
each row formatted by one ``%`` call and flushed as it is written, so an
interrupted run keeps every completed step) and ``log.npz`` (numpy's zip of
arrays, one float64 array per column, named as the CSV's header, NaN where
the CSV is empty; ``np.load(path)["x1"]``). Live runs (no truth: those
columns empty) add TIMING_COLUMNS at the end: the frame's capture time and
the send time of its commands on the monotonic clock (s), and the processing
latency between them (ms). The npz's rows go to disk a block at a time (at
most BLOCK_BYTES of numbers or FLUSH_S of wall time), each column straight
into its place in the zip, laid out for the rows the run plans
(:mod:`visform.io.npz_columns`): written once, finished at close. ``every =
k`` writes every k-th control step only.

Nothing grows with the run's length: the summary's figures (initial and final
error norm, settle time, largest voltage, frames coasted and stopped) are
kept as running values over every step, and the series the figures and the
fault report need are a bounded history (:class:`History`) that thins itself
by two when full.
"""

from __future__ import annotations

import math
import time
from math import isfinite
from pathlib import Path
from typing import Sequence

import numpy as np

from visform.io.npz_columns import NpzColumns

TIMING_COLUMNS = ("t_capture", "latency_ms", "t_send")   # live runs: monotonic s, ms, monotonic s

LOG_FORMATS = ("csv", "npz")
BLOCK_BYTES = 1 << 22     # numbers kept before a block is summarised and written (4 MB)
FLUSH_S = 0.5             # wall seconds after which a block is written anyway
HISTORY_BYTES = 1 << 24   # the bounded history's budget (16 MB)
HISTORY_ROWS = 4096       # ... and its row cap: full rate for runs up to 4096 steps


def log_header(n: int) -> list[str]:
    cols = ["t"]
    for i in range(1, n + 1):
        cols += [f"x{i}", f"y{i}", f"phi{i}", f"mu{i}", f"mv{i}", f"mphi{i}", f"uR{i}", f"uL{i}"]
    return cols + [f"e{k}" for k in range(1, 2 * n + 1)]


def _fmt(x: float) -> str:
    return f"{x:.9g}" if isfinite(x) else ""


class CsvSink:
    """log.csv: the header, then rows, each row one ``%`` format call
    (``%.9g`` is ``format(x, '.9g')``, digit for digit); a row with a
    non-finite number (its line holds "nan" or "inf": no finite ``%.9g`` has an
    "n") formats again cell by cell (empty fields). Lines end in CRLF, as
    Python's csv writer ends them. Every call writes and flushes."""

    def __init__(self, path: Path, columns: list[str]):
        self._fh = open(path, "wb")
        self._fh.write((",".join(columns) + "\r\n").encode())
        self._fh.flush()
        self._row = ",".join(["%.9g"] * len(columns)) + "\r\n"

    def write(self, block: np.ndarray) -> None:
        lines = []
        for r in block.tolist():
            line = self._row % tuple(r)
            lines.append(line if "n" not in line else ",".join(map(_fmt, r)) + "\r\n")
        self._fh.write("".join(lines).encode())
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


class NpzSink:
    """log.npz: each block's columns, transposed a few at a time (into a small
    buffer kept for the run, so that they are written while in cache), go
    in place into the zip (:class:`NpzColumns`), laid out for the rows the
    run plans."""

    CHUNK_BYTES = 1 << 18     # transposed columns written at a time (fits in a core's cache)

    def __init__(self, path: Path, columns: list[str], rows: int, planned: int):
        """`rows`: the most rows a block has; `planned`: the rows the run will write."""
        self._zip = NpzColumns(path, columns, planned)
        self._chunk = max(1, self.CHUNK_BYTES // (8 * rows))
        self._t = np.empty(self._chunk * rows)

    def write(self, block: np.ndarray) -> None:
        m, k = block.shape
        for j in range(0, k, self._chunk):
            part = block[:, j:j + self._chunk]
            cols = self._t[:m * part.shape[1]].reshape(part.shape[1], m)
            np.copyto(cols, part.T)
            self._zip.write(cols, first=j)
        self._zip.advance(m)

    def close(self) -> None:
        self._zip.close()


class History:
    """The run's series for the figures and the fault report, bounded: rows
    are kept at full rate until `capacity`, then every other row is dropped
    and every second row kept from then on (and so on), so that the whole run
    stays covered at a rate that halves each time it fills. `capacity` None
    keeps every row (fault runs, whose recovery is timed on every step; they
    are as long as their scenario)."""

    NAMES = ("t", "truth", "measured", "errors", "coasting", "stale")

    def __init__(self, n: int, capacity: int | None):
        if capacity is not None and (capacity < 2 or capacity % 2):
            raise ValueError(f"History: capacity must be even and >= 2, got {capacity!r}")
        self.n, self.capacity = n, capacity
        rows = capacity if capacity is not None else 1024
        shapes = {"t": (), "truth": (n, 3), "measured": (n, 3), "errors": (2 * n,), "coasting": (n,),
                  "stale": (n,)}
        self._a = {k: np.empty((rows,) + shapes[k], bool if k in ("coasting", "stale") else float)
                   for k in self.NAMES}
        self.rows, self.stride = 0, 1

    def add(self, k0: int, **series: np.ndarray) -> None:
        """Steps k0, k0 + 1, ... (each series' first axis): those on the stride are kept."""
        m = len(series["t"])
        start = (-k0) % self.stride                # first row of the block on the stride
        while start < m:
            due = len(range(start, m, self.stride))
            room = len(self._a["t"]) - self.rows
            put = min(due, room)
            rows = slice(start, start + put * self.stride, self.stride)
            for name, arr in self._a.items():
                arr[self.rows:self.rows + put] = series[name][rows]
            self.rows += put
            if due <= room:
                return
            start += room * self.stride            # the first row that did not fit
            self._make_room()
            start += (-(k0 + start)) % self.stride

    def _make_room(self) -> None:
        if self.capacity is None:                  # keep all: grow
            for name, old in self._a.items():
                new = np.empty((2 * len(old),) + old.shape[1:], old.dtype)
                new[:len(old)] = old
                self._a[name] = new
            return
        half = (self.rows + 1) // 2
        for arr in self._a.values():
            arr[:half] = arr[:self.rows:2]
        self.rows, self.stride = half, 2 * self.stride

    def arrays(self) -> dict[str, np.ndarray]:
        """t (T,), truth (T, n, 3), measured (T, n, 3), errors (T, 2n), coasting,
        stale (T, n); T = every step while the run fits, else every `stride`-th."""
        return {k: a[:self.rows] for k, a in self._a.items()}


def history_capacity(n: int) -> int:
    """Rows of the bounded history for n robots: HISTORY_ROWS, fewer where
    HISTORY_BYTES would not hold them (at least 256; even, so that thinning
    keeps the stride)."""
    row = 8 * (1 + 8 * n) + 2 * n
    return 2 * int(max(128, min(HISTORY_ROWS, HISTORY_BYTES // row) // 2))


class RunLog:
    """Writes the log (`path` ending in .csv or .npz; None: no file) a block
    at a time, keeps the summary's running values and the bounded :class:`History`.

    ``write`` copies one control step into the block (a few array copies)
    and writes its CSV row; the block's rows are summarised, added to the
    history (and written to the npz) when the block is full, after FLUSH_S,
    and at the end. `every` writes every k-th step to the file (the summary and
    the history see all); `keep_all` keeps every step's history (fault reports)."""

    def __init__(self, path: Path | None, n: int, extra: Sequence[str] = (), every: int = 1,
                 keep_all: bool = False, planned_steps: int | None = None):
        """`extra`: columns after the spec's (live runs: TIMING_COLUMNS);
        `planned_steps`: the control steps the run plans (sizes log.npz; any
        other count works, at the cost of moving its columns)."""
        path = None if path is None else Path(path)
        fmt = None if path is None else path.suffix[1:]
        if path is not None and fmt not in LOG_FORMATS:
            raise ValueError(f"RunLog: {path}: the log is .csv or .npz")
        if not (isinstance(every, int) and every >= 1):
            raise ValueError(f"RunLog: every must be a whole number >= 1, got {every!r}")
        self.n, self.path, self.every = n, path, every
        self.extra = tuple(extra)
        columns = log_header(n) + list(self.extra)
        rows = max(1, BLOCK_BYTES // (8 * len(columns)))
        if path is None:
            self._sink: CsvSink | NpzSink | None = None
        elif fmt == "csv":
            self._sink = CsvSink(path, columns)
        else:
            planned = rows if planned_steps is None else -(-planned_steps // every)
            self._sink = NpzSink(path, columns, rows, planned)
        self._per_row = fmt == "csv"
        self._block = np.empty((rows, len(columns)))
        self._robot = self._block[:, 1:1 + 8 * n].reshape(rows, n, 8)
        self._coast = np.zeros((rows, n), bool)
        self._stale = np.zeros((rows, n), bool)
        self._rows = 0
        self._flushed = time.monotonic()
        self.history = History(n, None if keep_all else history_capacity(n))
        self.steps = 0                            # steps summarised (written to the block and flushed)
        self.norm_initial = self.norm_final = self.norm_peak = math.nan
        self.max_abs_voltage = 0.0
        self.coasting = np.zeros(n, np.int64)     # frames each robot's estimate coasted
        self.stopped = np.zeros(n, np.int64)      # frames each robot was stopped unseen
        self.path_length = 0.0                    # m the robots' centres travelled (true poses)
        self.t_last: float | None = None          # the last step's time and measured pose
        self.measured_last: np.ndarray | None = None
        self._xy_last: np.ndarray | None = None     # the last step's true centres
        self._settle: float | None = None
        self._above = True                        # the last step's norm was not below 1 % of the first
        self._closed = False

    def write(self, t: float, truth: np.ndarray, measured: np.ndarray, voltages: np.ndarray,
              error: np.ndarray, extra: Sequence[float] = (), coasting: np.ndarray | None = None,
              stale: np.ndarray | None = None) -> None:
        """truth, measured (n, 3); voltages (n, 2) [uR, uL]; error (2n,); `extra`
        the values of the extra columns; coasting, stale (n,) flags of the step
        (None: none). NaN is written as an empty field (CSV)."""
        i = self._rows
        b, r = self._block, self._robot[i]
        b[i, 0] = t
        r[:, 0:3] = truth
        r[:, 3:6] = measured
        r[:, 6:8] = voltages
        e0 = 1 + 8 * self.n
        b[i, e0:e0 + 2 * self.n] = error
        if self.extra:
            b[i, e0 + 2 * self.n:] = extra
        if coasting is not None:
            self._coast[i] = coasting
        if stale is not None:
            self._stale[i] = stale
        if self._per_row and (self.steps + i) % self.every == 0:
            self._sink.write(b[i:i + 1])
        self._rows = i + 1
        if self._rows == len(b) or time.monotonic() - self._flushed > FLUSH_S:
            self.flush()

    def flush(self) -> None:
        """Summarise the steps kept so far and write those on the log's rate."""
        m, n = self._rows, self.n
        if m:
            block, robot = self._block[:m], self._robot[:m]
            errors = block[:, 1 + 8 * n:1 + 10 * n]
            xy = robot[..., 0:2]
            if self._xy_last is not None:
                xy = np.concatenate([self._xy_last[None], xy])
            d = np.diff(xy, axis=0)
            dx, dy = d[..., 0], d[..., 1]
            # the steps' norms added one by one in step order (a sequential accumulate, not numpy's
            # pairwise sum): the same total however the wall clock cut the run into blocks
            norms = np.sqrt(dx * dx + dy * dy).ravel()
            self.path_length = float(np.add.accumulate(np.concatenate(([self.path_length], norms)))[-1])
            self._xy_last = robot[-1, :, 0:2].copy()
            self.t_last, self.measured_last = float(block[-1, 0]), robot[-1, :, 3:6].copy()
            self._summarise(block[:, 0], robot[..., 6:8], errors, self._coast[:m], self._stale[:m])
            self.history.add(self.steps, t=block[:, 0], truth=robot[..., 0:3], measured=robot[..., 3:6],
                             errors=errors, coasting=self._coast[:m], stale=self._stale[:m])
            if self._sink is not None and not self._per_row:
                first = (-self.steps) % self.every
                self._sink.write(block[first::self.every] if self.every > 1 else block)
            self.steps += m
            self._coast[:m] = False
            self._stale[:m] = False
            self._rows = 0
        self._flushed = time.monotonic()

    def _summarise(self, t, voltages, errors, coasting, stale) -> None:
        norms = np.linalg.norm(errors, axis=1)
        if self.steps == 0:
            self.norm_initial = float(norms[0])
        n0 = self.norm_initial
        if math.isfinite(n0) and n0 != 0:
            above = np.nonzero(~(norms < 0.01 * n0))[0]
            if len(above):
                last = int(above[-1])
                self._above = last + 1 == len(norms)
                self._settle = None if self._above else float(t[last + 1])
            elif self._above:
                self._above, self._settle = False, float(t[0])
        self.norm_final = float(norms[-1])
        self.norm_peak = float(np.fmax(self.norm_peak, np.max(norms, initial=-np.inf, where=np.isfinite(norms))))
        self.max_abs_voltage = max(self.max_abs_voltage, float(np.max(np.abs(voltages))))
        self.coasting += coasting.sum(axis=0)
        self.stopped += stale.sum(axis=0)

    @property
    def settle_time(self) -> float | None:
        """First time after which the error norm stays below 1 % of its initial
        value (interfaces spec), or None if it never does."""
        if not math.isfinite(self.norm_initial) or self.norm_initial == 0:
            return None
        return self._settle

    def close(self) -> None:
        if not self._closed:
            self.flush()
            if self._sink is not None:
                self._sink.close()
            self._closed = True

    def arrays(self) -> dict[str, np.ndarray]:
        """The bounded history's series (see :meth:`History.arrays`)."""
        return self.history.arrays()


def settle_time(t: np.ndarray, norms: np.ndarray, fraction: float = 0.01) -> float | None:
    """First time after which the error norm stays below `fraction` of its
    initial value (interfaces spec), or None if it never does (the batch
    definition, for series read back from a log)."""
    if len(norms) == 0 or not np.isfinite(norms[0]) or norms[0] == 0:
        return None
    above = np.nonzero(~(norms < fraction * norms[0]))[0]
    if len(above) == 0:
        return float(t[0])
    last = above[-1]
    return None if last + 1 >= len(t) else float(t[last + 1])
