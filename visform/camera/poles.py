"""Poles that push robots about: long thin grey or light rectangles held over
the field, each following one robot for a stretch of frames and touching its
marks -- with its tip ("tip") or lying along them over the body ("side") --
without covering them. They are occluders (drawn over the robots, under the
same light), one per frame, so the labels' visibility rule applies as it does
to any occluder. Made from the world's poses before rendering, by
`visform dataset make --poles N`."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from visform.camera import homography as hg
from visform.camera.raster import robot_polygons
from visform.camera.spec import Occluder
from visform.common.specs import MarkerGeometry

POLE_COLOURS = ((150, 150, 146), (188, 186, 180), (214, 211, 200))   # RGB: grey, light grey, pale wood
POLE_WIDTH_PX = (3.0, 6.0)
OVERHANG_PX = (20.0, 120.0)      # how far a pole reaches past the frame's edge (a hand holds it there)
EPISODE_FRAMES = (8, 20)
GAP_PX = (0.0, 1.2)              # between the pole's edge and the nearest mark
SPIN_DEG_S = 25.0                # the pole turns at most this fast
CLEARANCE_PX = 1.0               # from every other robot's marks (else the frame has no pole)
EDGE_STEP_PX = 0.25              # mark outlines sampled this densely


def mark_outlines(H: NDArray, markers: MarkerGeometry, poses: NDArray) -> NDArray[np.float64]:
    """Points (n, k, 2), ideal pixels, along the outlines of each robot's two
    marks at `poses` (n, 3), EDGE_STEP_PX apart or closer."""
    polys = robot_polygons(markers)[1:]
    scale = float(np.sqrt(abs(np.linalg.det(hg.jacobian(H, poses[:1, :2])[0])))) if len(poses) else 1.0
    pts = []
    for p in polys:
        e = np.roll(p, -1, axis=0) - p
        steps = max(int(np.ceil(np.linalg.norm(e, axis=1).max() * scale * 1.5 / EDGE_STEP_PX)), 1)
        f = np.arange(steps) / steps
        pts.append((p[:, None, :] + f[None, :, None] * e[:, None, :]).reshape(-1, 2))
    local = np.concatenate(pts)                                           # (k, 2), body frame
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    x = poses[:, None, 0] + c[:, None] * local[:, 0] - s[:, None] * local[:, 1]
    y = poses[:, None, 1] + s[:, None] * local[:, 0] + c[:, None] * local[:, 1]
    world = np.stack([x, y], axis=-1)
    return hg.project(H, world.reshape(-1, 2)).reshape(len(poses), -1, 2)


def _in_band(points: NDArray, centre: NDArray, angle: float, length: float, width: float,
             margin: float) -> bool:
    """Whether any point lies within `margin` px of the pole's rectangle."""
    d = points - centre
    c, s = np.cos(angle), np.sin(angle)
    along, across = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    return bool(np.any((np.abs(along) < length / 2 + margin) & (np.abs(across) < width / 2 + margin)))


def _to_edge(p: NDArray, u: NDArray, size: tuple[int, int]) -> float:
    """Distance from point p along unit vector u to the frame's border."""
    with np.errstate(divide="ignore"):
        t = np.concatenate([(np.array([-0.5, -0.5]) - p) / u, (np.array(size) - 0.5 - p) / u])
    ahead = t[t > 0]
    return float(ahead.min()) if len(ahead) else 0.0


def pushing_poles(H: NDArray, markers: MarkerGeometry, poses: NDArray, times: NDArray, count: int,
                  size: tuple[int, int], rng: np.random.Generator) -> tuple[Occluder, ...]:
    """`count` pole episodes over frames at `times` (F,) of true poses (F, n, 3)
    in frames of `size` (w, h): each picks a robot, a start frame, a kind (tip
    or side), a direction and a gap, and gives one Occluder per frame (on for
    that frame only) whose edge is GAP_PX from the robot's nearest mark and
    that reaches past the frame's edge. A frame where the pole would come
    within CLEARANCE_PX of another robot's marks has no pole."""
    F, n = poses.shape[:2]
    if count <= 0 or n == 0 or F == 0:
        return ()
    dt = float(np.median(np.diff(times))) if F > 1 else 1.0
    out = []
    for _ in range(count):
        i = int(rng.integers(n))
        frames = int(rng.integers(EPISODE_FRAMES[0], EPISODE_FRAMES[1] + 1))
        k0 = int(rng.integers(0, max(F - frames, 0) + 1))
        side = bool(rng.random() < 0.5)
        width = float(rng.uniform(*POLE_WIDTH_PX))
        overhang = float(rng.uniform(*OVERHANG_PX))
        gap = float(rng.uniform(*GAP_PX))
        a0, spin = rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(-SPIN_DEG_S, SPIN_DEG_S))
        offset = rng.uniform(-0.6, 0.6)          # tip: where across the marks it touches (of their half width)
        reach = rng.uniform(0.0, 1.0)            # side: how far past the robot's centre the tip lies
        colour = POLE_COLOURS[int(rng.integers(len(POLE_COLOURS)))]
        for k in range(k0, min(k0 + frames, F)):
            outlines = mark_outlines(H, markers, poses[k])                   # (n, q, 2)
            mine = outlines[i]
            centre = hg.project(H, poses[k, i:i + 1, :2])[0]
            a = a0 + spin * (times[k] - times[k0])
            u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
            along, across = (mine - centre) @ u, (mine - centre) @ v
            if side:      # lying along the marks on their +v side, the tip past the centre
                lateral = across.max() + width / 2 + gap
                tip = -reach * (along.max() - along.min()) / 2
            else:         # the tip against the marks, from the +u side
                lateral = offset * (across.max() - across.min()) / 2
                strip = np.abs(across - lateral) < width / 2 + 0.5
                tip = (along[strip].max() if strip.any() else along.max()) + gap
            start = centre + u * tip + v * lateral                           # the tip's middle
            length = _to_edge(start, u, size) + overhang
            pole_centre = start + u * length / 2
            others = np.delete(outlines, i, axis=0).reshape(-1, 2)
            if _in_band(others, pole_centre, a, length, width, CLEARANCE_PX) or \
                    _in_band(mine, pole_centre, a, length, width, 0.0):
                continue
            out.append(Occluder(size=(length, width), start=(float(pole_centre[0]), float(pole_centre[1])),
                                t_on=float(times[k] - dt / 4), t_off=float(times[k] + dt / 4),
                                colour=colour, angle=float(np.degrees(a))))
    return tuple(out)
