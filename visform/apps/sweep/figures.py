"""A sweep's figures and its Markdown summary, from ``results.csv``:

- ``vs-<key>.png`` for each swept key: settle time and final error norm
  against the key's values, medians with the quartiles across seeds shaded
  (one line per value of the other key when two are swept, else over
  everything else);
- ``heatmap.png`` over the first two keys: the success rate, the median
  settle time and the median final error norm of each point;
- ``summary.md``: the sweep, the run counts, the figures and a table of the
  points.

A run that never settles counts with the run's length as its settle time (a
censored value, so medians stay defined); success is the sweep file's
``[success]`` rule (default: the run settled). Keys sampled at random with more
than 12 distinct values are binned into 8 quantile bins.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from visform.apps.sweep.spec import Sweep  # noqa: E402
from visform.apps.sweep.table import ResultsTable  # noqa: E402

MAX_LEVELS = 12
BINS = 8
MAX_LINES = 8
MAX_TABLE_ROWS = 400


@dataclass(frozen=True)
class Axis:
    """A swept key's levels: `index` (runs,) the level of each run, `labels` its text."""

    name: str
    index: np.ndarray
    labels: list[str]
    positions: np.ndarray      # x of each level (numeric keys: the value or bin median)
    numeric: bool


def _axis(name: str, values: list) -> Axis:
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    if numeric:
        x = np.array(values, dtype=float)
        levels = np.unique(x)
        if len(levels) <= MAX_LEVELS:
            index = np.searchsorted(levels, x)
            return Axis(name, index, [f"{v:g}" for v in levels], levels, True)
        edges = np.quantile(x, np.linspace(0, 1, BINS + 1))
        index = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, BINS - 1)
        mids = np.array([np.median(x[index == b]) if np.any(index == b) else np.nan for b in range(BINS)])
        labels = [f"{edges[b]:.3g}-{edges[b + 1]:.3g}" for b in range(BINS)]
        return Axis(name, index, labels, mids, True)
    texts = [json.dumps(v) if not isinstance(v, str) else v for v in values]
    order = list(dict.fromkeys(texts))
    index = np.array([order.index(t) for t in texts])
    return Axis(name, index, order, np.arange(len(order), dtype=float), False)


class Runs:
    """The table's rows as arrays, one entry per run of the sweep in its order
    (runs not in the table yet: status ``missing``)."""

    def __init__(self, sweep: Sweep, table: ResultsTable):
        by_key = {}
        for row in table.rows():
            by_key[row["key"]] = row
        self.rows = [by_key.get(r.key, {"status": "missing"}) for r in sweep.runs]
        self.status = np.array([row["status"] for row in self.rows])
        self.ok = self.status == "ok"
        self.finished = self.status != "missing"
        self.axes = [_axis(p, [r.values[j] for r in sweep.runs]) for j, p in enumerate(sweep.parameters)]
        self.point = np.array([r.point for r in sweep.runs])
        duration = self.number("duration")
        settle = self.number("settle_time")
        self.settle = np.where(self.ok & np.isnan(settle), duration, settle)   # never: censored
        self.success = np.array([bool(ok) and sweep.success(v) for ok, v in
                                 zip(self.ok, self.number(sweep.success.metric))])

    def number(self, column: str) -> np.ndarray:
        out = np.full(len(self.rows), np.nan)
        for i, row in enumerate(self.rows):
            text = row.get(column, "")
            if text not in ("", "true", "false"):
                try:
                    out[i] = float(text)
                except ValueError:
                    pass
            elif text in ("true", "false"):
                out[i] = float(text == "true")
        return out


def _quartiles(values: np.ndarray) -> tuple[float, float, float]:
    v = values[np.isfinite(values)]
    if len(v) == 0:
        return (math.nan,) * 3
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return float(q1), float(med), float(q3)


def _levels_plot(ax, runs: Runs, x: Axis, series: Axis | None, values: np.ndarray, label: str,
                 log: bool) -> None:
    groups = [(None, np.ones(len(values), bool))] if series is None else [
        (series.labels[k], series.index == k) for k in range(len(series.labels))]
    colours = plt.cm.viridis(np.linspace(0, 0.9, max(1, len(groups))))
    for (name, mask), colour in zip(groups, colours):
        q = np.array([_quartiles(values[mask & runs.ok & (x.index == k)]) for k in range(len(x.labels))])
        ax.plot(x.positions, q[:, 1], "o-", color=colour, ms=3.5,
                label=None if name is None else f"{series.name} = {name}")
        ax.fill_between(x.positions, q[:, 0], q[:, 2], color=colour, alpha=0.18, lw=0)
    ax.set_xlabel(x.name)
    ax.set_ylabel(label)
    if log and np.nanmin(values[runs.ok], initial=np.inf) > 0:
        ax.set_yscale("log")
    if not x.numeric:
        ax.set_xticks(x.positions, x.labels, rotation=30, ha="right", fontsize=7)
    elif len(x.labels) <= MAX_LEVELS and np.isfinite(x.positions).all():
        long = max(len(t) for t in x.labels) > 6
        ax.set_xticks(x.positions, x.labels, fontsize=7 if long else 8, rotation=30 if long else 0)
    ax.grid(alpha=0.3)


def vs_parameter_figure(path: Path, sweep: Sweep, runs: Runs, j: int) -> None:
    x = runs.axes[j]
    others = [a for k, a in enumerate(runs.axes) if k != j]
    series = others[0] if len(others) == 1 and len(others[0].labels) <= MAX_LINES else None
    units = f"({sweep.units})" if sweep.units else ""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    _levels_plot(axes[0], runs, x, series, runs.settle, "settle time, s (never: run length)", False)
    err = runs.number("error_norm_final")
    _levels_plot(axes[1], runs, x, series, err, f"final error norm {units}".strip(), True)
    if series is not None:
        axes[1].legend(fontsize=7, loc="best")
    spread = "over seeds" if series is not None or not others else "over seeds and the other keys"
    fig.suptitle(f"{sweep.name}: medians, quartiles shaded ({spread})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def heatmap_figure(path: Path, sweep: Sweep, runs: Runs) -> None:
    a, b = runs.axes[0], runs.axes[1]
    shape = (len(b.labels), len(a.labels))
    rate = np.full(shape, np.nan)
    settle = np.full(shape, np.nan)
    final = np.full(shape, np.nan)
    err = runs.number("error_norm_final")
    for i in range(shape[0]):
        for k in range(shape[1]):
            cell = (b.index == i) & (a.index == k) & runs.finished
            if cell.any():
                rate[i, k] = runs.success[cell].mean()
                settle[i, k] = _quartiles(runs.settle[cell & runs.ok])[1]
                final[i, k] = _quartiles(err[cell & runs.ok])[1]
    units = f" ({sweep.units})" if sweep.units else ""
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    log = np.isfinite(final).any() and 0 < np.nanmin(final) < np.nanmax(final)
    panels = ((rate, f"success rate ({sweep.success.text()})", "RdYlGn", "{:.0%}", (0, 1), None),
              (settle, "median settle time, s (never: run length)", "viridis_r", "{:.1f}", (None, None), None),
              (final, f"median final error norm{units}", "magma_r", "{:.2g}", (None, None),
               matplotlib.colors.LogNorm() if log else None))
    for ax, (grid, title, cmap, fmt, (lo, hi), norm) in zip(axes, panels):
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap=cmap,
                       **({"norm": norm} if norm is not None else {"vmin": lo, "vmax": hi}))
        for i in range(shape[0]):
            for k in range(shape[1]):
                if np.isfinite(grid[i, k]):
                    r, g, bl = np.ravel(im.to_rgba(grid[i, k]))[:3]
                    ink = "white" if 0.299 * r + 0.587 * g + 0.114 * bl < 0.5 else "black"
                    ax.text(k, i, fmt.format(grid[i, k]), ha="center", va="center", fontsize=7, color=ink)
        long = max(len(t) for t in a.labels) > 6
        ax.set_xticks(range(shape[1]), a.labels, fontsize=7, rotation=30 if long else 0,
                      ha="right" if long else "center")
        ax.set_yticks(range(shape[0]), b.labels, fontsize=7)
        ax.set_xlabel(a.name)
        ax.set_ylabel(b.name)
        ax.set_title(title, fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.85)
    per = (f"{len(sweep.seeds)} seed(s) per cell" if sweep.mode == "grid"
           else f"{sweep.points} random points x {len(sweep.seeds)} seed(s), binned")
    fig.suptitle(f"{sweep.name}: {per}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(x: float, digits: int = 3) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}g}"


def summary_markdown(sweep: Sweep, runs: Runs, figures: list[Path]) -> str:
    counts = {s: int((runs.status == s).sum()) for s in dict.fromkeys(runs.status)}
    lines = [f"# Sweep {sweep.name}", ""]
    if sweep.description:
        lines += [sweep.description, ""]
    lines += [f"- base scenario: `{sweep.base}`; {sweep.mode} over "
              + ", ".join(f"`{p}`" for p in sweep.parameters),
              f"- {sweep.points} points x {len(sweep.seeds)} seeds = {len(sweep.runs)} runs: "
              + ", ".join(f"{n} {'not run yet' if s == 'missing' else s}" for s, n in counts.items()),
              f"- success: {sweep.success.text()}; a run that never settles counts with its "
              "length as settle time", ""]
    lines += [f"![{p.stem}]({p.name})" for p in figures] + [""]
    err = runs.number("error_norm_final")
    peak = runs.number("error_norm_peak")
    volt = runs.number("max_abs_voltage")
    head = [*sweep.parameters, "runs", "success", "settle time (median, s)", "final error (median)",
            "peak error (median)", "max voltage (median, V)"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    points = list(dict.fromkeys(runs.point.tolist()))
    for p in points[:MAX_TABLE_ROWS]:
        first = int(np.argmax(runs.point == p))
        m = (runs.point == p) & runs.finished
        if not m.any():
            continue
        values = [runs.axes[j].labels[runs.axes[j].index[first]] if sweep.mode == "random"
                  and len(runs.axes[j].labels) == BINS else _value_text(sweep.runs[first].values[j])
                  for j in range(len(sweep.parameters))]
        ok = m & runs.ok
        lines.append("| " + " | ".join(values + [
            str(int(m.sum())), f"{runs.success[m].mean():.0%}", _fmt(_quartiles(runs.settle[ok])[1]),
            _fmt(_quartiles(err[ok])[1]), _fmt(_quartiles(peak[ok])[1]), _fmt(_quartiles(volt[ok])[1])])
            + " |")
    if len(points) > MAX_TABLE_ROWS:
        lines.append(f"\n({len(points) - MAX_TABLE_ROWS} more points in results.csv)")
    failed = [(r.get("key", ""), r.get("error", "")) for r in runs.rows if r["status"] in ("error", "lost")]
    if failed:
        lines += ["", "## Runs that failed", ""]
        lines += [f"- `{k}`: {e}" for k, e in failed[:50]]
    return "\n".join(lines) + "\n"


def _value_text(v) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def write_all(sweep: Sweep, out: Path) -> list[Path]:
    """The figures and summary.md of the table in `out`; the paths written."""
    runs = Runs(sweep, ResultsTable(out / "results.csv", sweep))
    figures = []
    for j, p in enumerate(sweep.parameters):
        path = out / f"vs-{p.replace('[', '').replace(']', '')}.png"
        vs_parameter_figure(path, sweep, runs, j)
        figures.append(path)
    if len(sweep.parameters) >= 2:
        heatmap_figure(out / "heatmap.png", sweep, runs)
        figures.insert(0, out / "heatmap.png")
    summary = out / "summary.md"
    summary.write_text(summary_markdown(sweep, runs, figures), encoding="utf-8")
    return [*figures, summary]
