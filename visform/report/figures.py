"""Figures in the style of the seed's Figs. 3-8 and 10-11: the formation's
evolution (initial postures as circles with arrows, desired formation as stars
or dotted polygons) and the formation error (relative errors solid, centroid
errors dash-dot)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import matplotlib
import numpy as np
from matplotlib.figure import Figure

ROBOT_COLOURS = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
# Fixed margins (figure fractions) that hold the labels of both planes' axes (px and m ticks)
# at the figures' sizes: what tight_layout found, without its extra layout pass (a third of the drawing).
TRAJECTORY_MARGINS = dict(left=0.13, right=0.97, bottom=0.09, top=0.94)
ERROR_MARGINS = dict(left=0.13, right=0.97, bottom=0.125, top=0.915)


def trajectories_figure(path: Path, t: np.ndarray, poses: np.ndarray,
                        desired_at: Callable[[float], np.ndarray], units: str,
                        title: str, image_plane: bool = False, moving: bool = False,
                        links: list[tuple[float, np.ndarray]] | None = None,
                        obstacles: list[np.ndarray] | None = None) -> None:
    """poses (T, n, 3) in the control plane (x, y, heading); desired_at(t) -> (n, 2)
    per robot. `links`: (t_k, slots (n, 2)) of each robot-to-slot assignment,
    drawn as dashed lines from where each robot was at t_k to its slot there.
    `obstacles`: outlines (k, 2) in the same units, drawn filled grey."""
    fig = Figure(figsize=(6.4, 5.6), dpi=110)      # no pyplot: no GUI backend, nothing to close
    ax = fig.add_subplot()
    n = poses.shape[1]
    span = np.nanmax(np.nanmax(poses[:, :, :2], axis=(0, 1)) - np.nanmin(poses[:, :, :2], axis=(0, 1)))
    arrow = 0.06 * (span if np.isfinite(span) and span > 0 else 1.0)
    for i in range(n):
        c = ROBOT_COLOURS[i % len(ROBOT_COLOURS)]
        ax.plot(poses[:, i, 0], poses[:, i, 1], "-", color=c, lw=1.2 if n <= 10 else 0.6,
                label=f"robot {i + 1}")
        first = np.nonzero(np.isfinite(poses[:, i, 0]))[0]
        if len(first):
            x0, y0, h0 = poses[first[0], i]
            ax.plot(x0, y0, "o", mfc="none", mec=c, ms=7)
            ax.annotate("", xy=(x0 + arrow * np.cos(h0), y0 + arrow * np.sin(h0)), xytext=(x0, y0),
                        arrowprops=dict(arrowstyle="->", color=c, lw=1.2))
    instants = np.linspace(t[0], t[-1], 5) if moving and len(t) else [t[-1] if len(t) else 0.0]
    if links:        # assigned slots: each phase where it was assigned (the links), and the end
        instants = [t[-1]]
    for k, ti in enumerate(instants):
        d = desired_at(float(ti))
        if not links:    # in robot order the outline of an assigned formation means nothing
            closed = np.vstack([d, d[:1]])
            ax.plot(closed[:, 0], closed[:, 1], ":", color="0.35", lw=1.0,
                    label="desired formation" if k == 0 else None)
        ax.plot(d[:, 0], d[:, 1], "*", color="k", ms=8, ls="none",
                label="desired positions" if k == 0 else None)
    for k, outline in enumerate(obstacles or []):
        ax.fill(outline[:, 0], outline[:, 1], color="0.6", alpha=0.8, label="obstacle" if k == 0 else None)
    for k, (tk, slots) in enumerate(links or []):
        at = poses[min(np.searchsorted(t, tk), len(t) - 1), :, :2]
        for i in range(n):
            c = ROBOT_COLOURS[i % len(ROBOT_COLOURS)]
            ax.plot([at[i, 0], slots[i, 0]], [at[i, 1], slots[i, 1]], "--", color=c, lw=0.7, alpha=0.7,
                    label="assignment" if k == 0 and i == 0 else None)
            ax.plot(slots[i, 0], slots[i, 1], "s", mfc="none", mec=c, ms=6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{'u' if image_plane else 'x'} [{units}]")
    ax.set_ylabel(f"{'v' if image_plane else 'y'} [{units}]")
    if image_plane:
        ax.invert_yaxis()
    ax.grid(True, alpha=0.3)
    ax.set_title(title)
    if n <= 10:
        ax.legend(fontsize=8, loc="best")
    fig.subplots_adjust(**TRAJECTORY_MARGINS)
    fig.savefig(path)


def errors_figure(path: Path, t: np.ndarray, errors: np.ndarray, units: str, title: str) -> None:
    """errors (T, 2n) in the order of seed eq. (2): relative components solid,
    the two centroid components dash-dot."""
    fig = Figure(figsize=(6.4, 4.2), dpi=110)
    ax = fig.add_subplot()
    m = errors.shape[1]
    n = m // 2
    for k in range(m - 2):
        pair, axis = divmod(k, 2)
        ax.plot(t, errors[:, k], "-", lw=1.2,
                label=f"{'xy'[axis]}{pair + 2}-{'xy'[axis]}{pair + 1}")
    for k, name in ((m - 2, "centroid x"), (m - 1, "centroid y")):
        ax.plot(t, errors[:, k], "-.", lw=1.4, label=name)
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"formation error [{units}]")
    ax.grid(True, alpha=0.3)
    ax.set_title(title)
    if n <= 6:
        ax.legend(fontsize=8, ncol=2, loc="best")
    fig.subplots_adjust(**ERROR_MARGINS)
    fig.savefig(path)
