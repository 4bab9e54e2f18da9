"""Video overlays: the camera stream with detections, filtered estimates and
the desired formation drawn over it, written with OpenCV's video I/O."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from visform.common.errors import InputError

_SHIFT = 4          # fractional bits for sub-pixel drawing
_SCALE = 1 << _SHIFT


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(p[0] * _SCALE)), int(round(p[1] * _SCALE))


def draw_overlay(frame: np.ndarray, ids: Sequence[int], detected: np.ndarray, uv: np.ndarray,
                 heading: np.ndarray, desired: np.ndarray | None = None, label: str = "",
                 distort: Callable[[np.ndarray], np.ndarray] | None = None,
                 slot_of: np.ndarray | None = None) -> np.ndarray:
    """A copy of `frame` with each detected robot (circle, heading arrow, its
    id), the desired formation as a dotted polygon through its slots (n, 2) in
    slot order, a cross on each robot's slot with the robot's id, and a text
    line. `slot_of` (n,): each robot's slot (None: robot i has slot i). The one
    overlay of `visform run` and `visform track`. `uv`, `heading` are raw frame
    positions; `desired` is in ideal pixels, drawn through `distort` (a lens's
    ideal -> raw map) when given, so that its edges bend as the lens bends them."""
    img = frame.copy()
    if desired is not None:
        pts = np.vstack([desired, desired[:1]])
        dashes = []
        for a, b in zip(pts[:-1], pts[1:]):
            seg = np.linspace(0.0, 1.0, max(2, int(np.hypot(*(b - a)) / 6)))
            dashes += [(a + s0 * (b - a), a + s1 * (b - a)) for s0, s1 in zip(seg[0::2], seg[1::2])]
        if distort is not None and len(dashes):
            ends = distort(np.array(dashes).reshape(-1, 2)).reshape(-1, 2, 2)
            dashes, desired = list(ends), distort(np.asarray(desired, float))
        for a, b in dashes:
            cv2.line(img, _pt(a), _pt(b), (255, 255, 255), 1, cv2.LINE_AA, _SHIFT)
        goals = desired if slot_of is None else np.asarray(desired)[np.asarray(slot_of)]
        for robot, d in zip(ids, goals):
            x, y = int(round(d[0])), int(round(d[1]))
            cv2.drawMarker(img, (x, y), (255, 255, 255), cv2.MARKER_TILTED_CROSS, 8, 1, cv2.LINE_AA)
            cv2.putText(img, str(robot), (x + 5, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (255, 255, 255), 1, cv2.LINE_AA)
    colour = (255, 255, 0)   # cyan: not one of the usual marker colours
    for i in np.nonzero(detected)[0]:
        c = uv[i]
        tip = c + 24.0 * np.array([np.cos(heading[i]), np.sin(heading[i])])
        cv2.circle(img, _pt(c), 17 * _SCALE, colour, 1, cv2.LINE_AA, _SHIFT)
        cv2.line(img, _pt(c), _pt(tip), colour, 1, cv2.LINE_AA, _SHIFT)
        cv2.putText(img, str(ids[i]), (int(c[0]) + 15, int(c[1]) - 15), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, colour, 1, cv2.LINE_AA)
    if label:
        cv2.putText(img, label, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return img


def open_writer(path: Path, fps: float, size: tuple[int, int], fourcc: str = "mp4v") -> cv2.VideoWriter:
    """An OpenCV VideoWriter, or an InputError when the file cannot be opened."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), size)
    if not writer.isOpened():
        raise InputError(f"{path}: cannot open a {fourcc} video writer there")
    return writer
