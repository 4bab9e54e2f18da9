"""Plumb-line distortion estimation: lens distortion from points clicked along
lines that are straight on the floor (field lines, table edges, tape), for rigs
without a chessboard.

CSV ``line,u,v``: a line id (any integer) and a raw pixel per row, at least 3
points per line. The model is OpenCV's standard one with radial k1, k2 (p1 =
p2 = k3 = 0) about a distortion centre held at the image centre (a few lines
cannot tell a shifted centre from tangential terms; say so in the file), over
K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]. Straightness fixes the distortion of
the pixels, not the focal length: k1 and k2 are given for the focal length f
(``--focal-px``, default the image's half diagonal); another f with k1 f^-2,
k2 f^-4 scaled alike undistorts the pixels identically.

The fit (scipy.optimize.least_squares, Huber loss at 1 px so one misclick
does not bend the rest) minimises every point's distance from the total-least-
squares line through its line's undistorted points, in ideal pixels; the
coordinates are normalised by f, so k1 and k2 are of order one. Reported per
line: the straightness residual (RMS and largest distance, px) before and after.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from visform.camera.lens import Lens, check_lens, intrinsics, undistort_points
from visform.common.errors import InputError
from visform.common.tables import load_csv_rows
from visform.common.types import Points

MIN_POINTS = 3                 # per line: two points are always collinear
BOUND = 2.0                    # |k1|, |k2| searched within this


@dataclass(frozen=True)
class PlumbLineFit:
    lens: Lens
    line_ids: tuple[int, ...]
    rms_before: tuple[float, ...]    # px, per line: distance from the line through the raw points
    max_before: tuple[float, ...]
    rms_after: tuple[float, ...]     # px, per line, after undistortion
    max_after: tuple[float, ...]


def read_lines_csv(path: str | Path) -> dict[int, Points]:
    """Points (N, 2) per line id from a CSV with header line,u,v."""
    path = Path(path)
    rows = [r for r in load_csv_rows(path) if any(c.strip() for c in r)]
    if not rows:
        raise InputError(f"{path}: empty file, expected a header line,u,v")
    header = [c.strip() for c in rows[0]]
    if header != ["line", "u", "v"]:
        raise InputError(f"{path}: header must be line,u,v, got {','.join(header)}")
    lines: dict[int, list[list[float]]] = {}
    for k, r in enumerate(rows[1:], start=2):
        if len(r) != 3:
            raise InputError(f"{path}: line {k}: expected 3 values, got {len(r)}")
        try:
            line, u, v = int(r[0]), float(r[1]), float(r[2])
        except ValueError:
            raise InputError(f"{path}: line {k}: not a number in {','.join(r)}") from None
        if not (np.isfinite(u) and np.isfinite(v)):
            raise InputError(f"{path}: line {k}: values must be finite")
        lines.setdefault(line, []).append([u, v])
    out = {i: np.array(p, float) for i, p in lines.items()}
    for i, p in out.items():
        if len(p) < MIN_POINTS:
            raise InputError(f"{path}: line {i}: {len(p)} point(s); a line needs at least {MIN_POINTS}")
    if sum(len(p) - 2 for p in out.values()) < 3:
        raise InputError(f"{path}: {len(out)} line(s), {sum(map(len, out.values()))} points: too few to fit "
                         "k1 and k2 (give more lines, away from the image centre)")
    return out


def _distances(p: Points) -> NDArray[np.float64]:
    """Signed distances of points (N, 2) from their total-least-squares line."""
    c = p - p.mean(axis=0)
    normal = np.linalg.svd(c, full_matrices=False)[2][-1]
    return c @ normal


def fit_plumbline(lines: dict[int, Points], size: tuple[int, int], focal_px: float | None = None,
                  where: str = "lines") -> PlumbLineFit:
    """k1, k2 that make every line straight (see the module docstring)."""
    w, h = size
    f = float(focal_px) if focal_px is not None else 0.5 * float(np.hypot(w, h))
    K = intrinsics(f, ((w - 1) / 2.0, (h - 1) / 2.0))
    ids = sorted(lines)
    pts = np.concatenate([lines[i] for i in ids])
    split = np.cumsum([len(lines[i]) for i in ids])[:-1]

    def residuals(k: NDArray) -> NDArray:
        D = np.array([k[0], k[1], 0.0, 0.0, 0.0])
        q = undistort_points(K, D, "standard", pts)
        if not np.all(np.isfinite(q)):
            return np.full(len(pts), 1e3)
        return np.concatenate([_distances(p) for p in np.split(q, split)])

    sol = least_squares(residuals, np.zeros(2), bounds=(-BOUND, BOUND), loss="huber", f_scale=1.0,
                        x_scale=np.array([0.1, 0.1]))
    D = (float(sol.x[0]), float(sol.x[1]), 0.0, 0.0, 0.0)
    check_lens(K, np.array(D), "standard", size, f"{where}: fitted k1 = {D[0]:.4g}, k2 = {D[1]:.4g}")
    after = np.split(np.abs(residuals(sol.x)), split)
    before = [np.abs(_distances(lines[i])) for i in ids]
    rms = lambda d: tuple(float(np.sqrt(np.mean(x ** 2))) for x in d)  # noqa: E731
    return PlumbLineFit(Lens(K, D, "standard"), tuple(ids), rms(before), tuple(float(x.max()) for x in before),
                        rms(after), tuple(float(x.max()) for x in after))


def plumbline_command_part(args) -> tuple[Lens, tuple[int, int], dict]:
    """`calibrate camera --lines CSV`: the fitted lens, the frame size it
    refers to and the extra [camera] keys; prints the per-line residuals."""
    if args.board:
        raise InputError("--lines: estimates the distortion without a board; drop --board")
    size = _frame_size(args)
    lines = read_lines_csv(args.lines)
    fit = fit_plumbline(lines, size, args.focal_px, str(args.lines))
    print("  line  points  straightness before: rms / max px   after: rms / max px")
    for i, rb, mb, ra, ma in zip(fit.line_ids, fit.rms_before, fit.max_before, fit.rms_after, fit.max_after):
        print(f"{i:6d}  {len(lines[i]):6d}  {rb:14.3f} / {mb:6.3f}  {ra:14.3f} / {ma:6.3f}")
    k1, k2 = fit.lens.coefficients[:2]
    f = fit.lens.K[0, 0]
    note = (f"plumb-line fit of k1, k2 over {len(lines)} lines; distortion centre held at the image centre, "
            f"p1 = p2 = k3 = 0; k1, k2 refer to focal_px = {f:.1f}"
            + ("" if args.focal_px else " (assumed: the image's half diagonal; the undistortion of the pixels "
               "does not depend on this choice)"))
    print(f"k1 = {k1:.5f}, k2 = {k2:.5f} (f = {f:.1f} px); worst line after: {max(fit.max_after):.3f} px")
    print(f"note: {note}")
    return fit.lens, size, {"line_rms_px": [round(x, 4) for x in fit.rms_after],
                            "fixed": ["distortion centre = image centre", "p1 = p2 = 0", "k3 = 0"],
                            "note": note}


def _frame_size(args) -> tuple[int, int]:
    """The frames' size (--image-size W H)."""
    if getattr(args, "image_size", None):
        w, h = args.image_size
        if w < 16 or h < 16:
            raise InputError(f"--image-size: {w} x {h}: too small")
        return int(w), int(h)
    raise InputError("--lines: needs --image-size W H (the size of the frames the points were clicked on)")
