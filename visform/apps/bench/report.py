"""The suite's report: one JSON object, a text table and a Markdown table."""

from __future__ import annotations

import numpy as np

from visform.apps.bench.harness import FORMAT, Results
from visform.common.errors import InputError

CONTENDED = 0.8   # a case that got less CPU than this share of its wall time was slowed by others


def _key_unit(unit: str) -> str:
    return {"%": "pct"}.get(unit, unit.lower())


def to_json(res: Results, mode: str, machine: dict, threads: dict, started: str, elapsed: float,
            only: str | None) -> dict:
    """One object: run information, then per figure NAME.median_UNIT, .q1_UNIT,
    .q3_UNIT, .min_UNIT, .max_UNIT (process CPU time), .wall_median_UNIT (the
    wall clock's median, or null), .unit, .runs, .target, .met, .gap (times too
    slow; below 1 the margin), .ratio (times faster than .baseline), .note."""
    out: dict = {"format": FORMAT, "mode": mode, "only": only,
                 "started": started, "elapsed_s": round(elapsed, 2),
                 "machine": machine, "threads": threads}
    by_name = {f.name: f for f in res.figures}
    for f in res.figures:
        u = _key_unit(f.unit)
        q1, q3 = f.quartiles
        base = by_name.get(f.baseline) if f.baseline else None
        out.update({f"{f.name}.median_{u}": f.median, f"{f.name}.q1_{u}": q1, f"{f.name}.q3_{u}": q3,
                    f"{f.name}.min_{u}": min(f.values), f"{f.name}.max_{u}": max(f.values),
                    f"{f.name}.wall_median_{u}": float(np.median(f.wall)) if f.wall else None,
                    f"{f.name}.unit": f.unit, f"{f.name}.runs": len(f.values),
                    f"{f.name}.target": f.target.text(f.unit) if f.target else None,
                    f"{f.name}.met": f.target.met(f.median) if f.target else None,
                    f"{f.name}.gap": f.target.gap(f.median) if f.target else None,
                    f"{f.name}.ratio": f.speedup(base) if base else None,
                    f"{f.name}.baseline": f.baseline if base else None,
                    f"{f.name}.note": f.note})
    out["skipped"] = res.skipped
    out["errors"] = res.errors
    out["case_seconds"] = res.seconds
    out["cpu_share"] = res.cpu_share
    return out


def _num(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 1000 else f"{x:,.0f}"


HEADER = ["figure", "median", "q1-q3", "wall", "unit", "target", "met", "vs baseline"]


def table_rows(out: dict) -> list[list[str]]:
    """The table's rows from a :func:`to_json` object, in the order measured."""
    rows = []
    for name in (k[:-len(".runs")] for k in out if k.endswith(".runs")):
        unit = out[f"{name}.unit"]
        med, q1, q3, wall = (out[f"{name}.{k}_{_key_unit(unit)}"]
                             for k in ("median", "q1", "q3", "wall_median"))
        met, ratio = out[f"{name}.met"], out[f"{name}.ratio"]
        rows.append([name, _num(med), f"{_num(q1)}-{_num(q3)}" if out[f"{name}.runs"] > 1 else "",
                     "" if wall is None else _num(wall), unit, out[f"{name}.target"] or "",
                     "" if met is None else "yes" if met else f"NO ({out[f'{name}.gap']:.2f}x short)",
                     "" if not ratio else f"{ratio:,.0f}x" if ratio >= 1000 else f"{ratio:.3g}x"])
    return rows


def machine_line(out: dict) -> str:
    m, t = out["machine"], out["threads"]
    return (f"{m['cpu']}, {m['cores']} cores (load {m['load_average']}), {m['platform']}; Python "
            f"{m['python']}, numpy {m['numpy']}, OpenCV {m['opencv']}, pymunk {m['pymunk']}; one "
            f"thread (OpenCV {t['cv2_num_threads']}, BLAS/OpenMP by environment); {out['mode']} run "
            f"of {out['started']}, {out['elapsed_s']:.0f} s")


def text_table(out: dict) -> str:
    rows = [HEADER] + table_rows(out)
    widths = [max(len(r[i]) for r in rows) for i in range(len(HEADER))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines += [f"skipped  {name}: {why}" for name, why in out["skipped"].items()]
    lines += [f"ERROR    {name}: {why}" for name, why in out["errors"].items()]
    return "\n".join(lines + ["", machine_line(out)] + _contention(out))


def _contention(out: dict) -> list[str]:
    slow = {k: v for k, v in out.get("cpu_share", {}).items() if v < CONTENDED}
    if not slow:
        return []
    return [f"warning: other processes took the CPU: these cases got less than {CONTENDED:.0%} of a "
            "core and read slow: " + ", ".join(f"{k} ({v:.0%})" for k, v in slow.items())]


def markdown_table(out: dict) -> str:
    """The table with each figure's note, as Markdown."""
    lines = ["| " + " | ".join(HEADER + ["note"]) + " |", "|" + "---|" * (len(HEADER) + 1)]
    lines += ["| `" + r[0] + "` | " + " | ".join(r[1:] + [out[f"{r[0]}.note"]]) + " |"
              for r in table_rows(out)]
    pad = " |" * (len(HEADER) - 1)
    lines += [f"| `{name}` | skipped: {why}{pad}" for name, why in out["skipped"].items()]
    lines += [f"| `{name}` | ERROR: {why}{pad}" for name, why in out["errors"].items()]
    return "\n".join(lines + ["", machine_line(out)] + _contention(out))


def load_saved(path: str) -> dict:
    from visform.common.tables import load_json
    out = load_json(path)
    if not isinstance(out, dict) or out.get("format") != FORMAT:
        raise InputError(f"{path}: format: expected {FORMAT!r} (the output of visform bench --json)")
    return out


