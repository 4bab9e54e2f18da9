"""``results.csv``: one row per run, in the sweep's order (points, then seeds),
rewritten whole (atomically) each time runs finish (those that finished
while it was last written, together), so the file on disk always holds every
finished run and never half a row. Each row's text is made once: a rewrite
joins them (a new column, e.g. a fault's first metric, makes them again).

Columns: the swept key paths (a list value as JSON), ``seed``, ``key`` (the
hash of the resolved scenario), ``status`` (``ok``; ``error``: the run raised,
``error`` says what; ``lost``: its task never came back, e.g. its workers kept
dying), ``error``, then the metrics (``visform.apps.sweep.metrics``). Numbers
are written in Python's shortest round-trip form, so equal metrics are equal
text. Rerunning a sweep into the same folder reuses every ``ok`` and ``error``
row by key and runs the rest; a table with rows of runs the sweep does not
have (another sweep's) is refused rather than overwritten.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any

from visform.apps.sweep import metrics as metrics_mod
from visform.apps.sweep.spec import Run, Sweep
from visform.common.errors import InputError
from visform.common.tables import load_csv_rows

FIXED = ("seed", "key", "status", "error")
DONE = ("ok", "error")      # statuses a rerun keeps


def cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, (int, str)):
        return str(value)
    return json.dumps(value, separators=(",", ":"), default=str)


class ResultsTable:
    """The rows of one sweep, keyed by run key, with what an earlier run of the
    same sweep left in `path`."""

    def __init__(self, path: Path, sweep: Sweep):
        self.path = path
        self.sweep = sweep
        self.results: dict[str, dict[str, str]] = {}     # key -> {column: text}
        self._names: set[str] = set()                    # every column of `results`
        self._lines: dict[str, str] = {}                 # key -> its row's CSV text, for _columns
        self._columns: list[str] = []
        if path.exists():
            self._load()

    def _load(self) -> None:
        rows = load_csv_rows(self.path)
        if not rows or not set(FIXED) <= set(rows[0]):
            raise InputError(f"{self.path}: not a sweep results table (no {', '.join(FIXED)} columns); "
                             "choose another --out")
        header = rows[0]
        wanted = {r.key for r in self.sweep.runs}
        foreign = 0
        for i, row in enumerate(rows[1:], start=2):
            if len(row) != len(header):
                raise InputError(f"{self.path}: line {i}: {len(row)} fields, the header has {len(header)}")
            rec = dict(zip(header, row))
            foreign += rec["key"] not in wanted
            if rec["key"] in wanted and rec["status"] in DONE:
                self._keep(rec["key"], {k: v for k, v in rec.items()
                                        if k not in self.sweep.parameters and k != "seed"})
        if foreign:      # another sweep's, or runs whose scenario has changed since: never dropped
            raise InputError(f"{self.path}: {foreign} of its rows are runs this sweep does not have "
                             "(another sweep's table?); choose another --out or move the file")

    def done(self, key: str) -> bool:
        return key in self.results

    def record(self, key: str, result: dict[str, Any]) -> None:
        self._keep(key, {"key": key, **{k: cell(v) for k, v in result.items()}})

    def _keep(self, key: str, rec: dict[str, str]) -> None:
        self.results[key] = rec
        self._names.update(rec)
        self._lines.pop(key, None)

    def columns(self) -> list[str]:
        return [*self.sweep.parameters, *FIXED, *metrics_mod.ordered(self._names - set(FIXED))]

    def rows(self) -> list[dict[str, str]]:
        """The finished runs, in the sweep's order."""
        out = []
        for run in self.sweep.runs:
            rec = self.results.get(run.key)
            if rec is not None:
                out.append({**_swept(self.sweep, run), "seed": str(run.seed), **rec})
        return out

    def write(self) -> None:
        cols = self.columns()
        if cols != self._columns:
            self._columns, self._lines = cols, {}
        buf = io.StringIO()
        w = csv.DictWriter(buf, cols, restval="", lineterminator="\n")
        w.writeheader()
        text = [buf.getvalue()]
        for run in self.sweep.runs:
            line = self._lines.get(run.key)
            if line is None:
                rec = self.results.get(run.key)
                if rec is None:
                    continue
                buf.seek(0)
                buf.truncate()
                w.writerow({**_swept(self.sweep, run), "seed": str(run.seed), **rec})
                line = self._lines[run.key] = buf.getvalue()
            text.append(line)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("".join(text), encoding="utf-8")
        os.replace(tmp, self.path)


def _swept(sweep: Sweep, run: Run) -> dict[str, str]:
    return {p: cell(v) for p, v in zip(sweep.parameters, run.values)}
