"""The scaling figure: CPU time per control step of the world-plane loop
against the number of robots, from a saved ``visform bench --json`` run with
the ``world_scale.nN`` cases, with the O(n) line through the largest n and
the stages' split.

    visform bench --only world_scale --json > run.json
    python -m visform.apps.bench.scaling run.json benchmarks/scaling.png
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from visform.apps.bench.report import load_saved

STAGES = ("physics", "control", "log", "sense")


def scaling_series(out: dict) -> dict[str, np.ndarray]:
    """n, the median CPU ms per step and each stage's mean ms per step, by n."""
    ns = sorted(int(m.group(1)) for k in out if (m := re.fullmatch(r"world_scale\.n(\d+)\.per_step\.runs", k)))
    if not ns:
        raise SystemExit("no world_scale.nN figures in this run (visform bench --only world_scale --json)")
    series = {"n": np.array(ns, float),
              "step": np.array([out[f"world_scale.n{n}.per_step.median_ms"] for n in ns])}
    for st in STAGES:
        series[st] = np.array([out.get(f"world_scale.n{n}.mean.{st}.median_ms", np.nan) for n in ns])
    return series


def scaling_figure(out: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    s = scaling_series(out)
    n, step = s["n"], s["step"]
    fig, ax = plt.subplots(figsize=(6.4, 4.6), dpi=110)
    ax.loglog(n, step, "o-", color="k", lw=1.6, label="whole step (CPU, median)")
    for st, c in zip(STAGES, ("tab:blue", "tab:orange", "tab:green", "tab:red")):
        if np.isfinite(s[st]).any():
            ax.loglog(n, s[st], ".--", color=c, lw=1.0, label=f"{st} (mean)")
    c = step[-1] / n[-1]
    line = np.geomspace(n[0], n[-1], 50)
    ax.loglog(line, c * line, ":", color="grey", lw=1.5, label=f"O(n): {1e3 * c:.2g} us x n")
    ax.set_xlabel("robots n")
    ax.set_ylabel("ms per control step (0.02 s, 10 physics steps)")
    ax.set_title("world-plane loop: cost per step against n")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        sys.stderr.write("usage: python -m visform.apps.bench.scaling RUN.json OUT.png\n")
        return 2
    scaling_figure(load_saved(args[0]), Path(args[1]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
