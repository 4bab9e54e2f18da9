"""The static part of a synthetic frame: the floor (plain, procedural texture or
an image file) seen through the homography, with distractor objects painted on
it.  Built once per renderer; colours here are BGR floats 0-255."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.camera import homography as hg
from visform.camera.raster import (
    AA_GROWTH,
    bounding_rects,
    draw_patch,
    inset,
    rectangles,
    to_fixed,
)
from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry
from visform.common.types import Floor, Matrix3


OUTSIDE_GAIN = 0.45               # the floor beyond the arena walls is this much darker
TILE_M = 0.5                      # procedural floor: tile size, m
MAX_TEXELS = 4096                 # longest side of a floor texture
BODY_BGR = (40.0, 37.0, 35.0)     # dark robot body (RGB 35, 37, 40)


def bgr(rgb: tuple[int, int, int]) -> tuple[float, float, float]:
    return float(rgb[2]), float(rgb[1]), float(rgb[0])


def front_sign(H: Matrix3, size: tuple[int, int]) -> float:
    """Sign of the homogeneous w of world points in front of the camera: that of
    the floor point seen at the image centre."""
    centre = np.array([[(size[0] - 1) / 2, (size[1] - 1) / 2]])
    xy = hg.unproject(H, centre)[0]
    return float(np.sign(H[2, 0] * xy[0] + H[2, 1] * xy[1] + H[2, 2]))


def _pixel_grid(size: tuple[int, int]) -> NDArray[np.float64]:
    u, v = np.meshgrid(np.arange(size[0], dtype=float), np.arange(size[1], dtype=float))
    return np.stack([u, v], axis=-1)


def _sees_floor(H: Matrix3, size: tuple[int, int]) -> NDArray[np.bool_]:
    """(H, W) True where the pixel's ray meets the floor in front of the camera."""
    Hi = np.linalg.inv(H)
    uv = _pixel_grid(size)
    lam = Hi[2, 0] * uv[..., 0] + Hi[2, 1] * uv[..., 1] + Hi[2, 2]
    # H @ (Hi @ p) = p has w = 1, and H (x, y, 1) lam = Hi p: the world point's w is 1/lam
    return lam * front_sign(H, size) > 0


def _view_extent(H: Matrix3, size: tuple[int, int]) -> NDArray[np.float64]:
    """World box [xmin, xmax, ymin, ymax] around the visible floor (5 m at most
    from the point seen at the image centre)."""
    w, h = size
    t = np.linspace(0.0, 1.0, 17)
    border = np.concatenate([np.stack([t * (w - 1), 0 * t], 1), np.stack([t * (w - 1), 0 * t + h - 1], 1),
                             np.stack([0 * t, t * (h - 1)], 1), np.stack([0 * t + w - 1, t * (h - 1)], 1)])
    sees = _sees_floor(H, size)[border[:, 1].astype(int), border[:, 0].astype(int)]
    xy = hg.unproject(H, border[sees])
    c = hg.unproject(H, np.array([[(w - 1) / 2, (h - 1) / 2]]))[0]
    xy = np.clip(xy, c - 5.0, c + 5.0)
    return np.array([xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()])


def read_floor_image(path: str) -> NDArray[np.uint8]:
    """A floor picture, read (never executed) with cv2.imread; BGR."""
    if not Path(path).is_file():
        raise InputError(f"effects.floor: {path}: no such image file")
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"effects.floor: {path}: not a readable image")
    return img


def procedural_texture(shape: tuple[int, int], texel_m: float, origin: tuple[float, float],
                       colour: tuple[float, float, float], rng: np.random.Generator) -> Floor:
    """A lab floor in world texels (row 0 at the top, +y): mottled at ~3 cm,
    grainy at texel scale, with faint seams every TILE_M metres.  `origin` is
    the world point of texel (0, 0)'s centre."""
    h, w = shape

    def smooth(sigma_texels: float, channels: int = 1) -> NDArray[np.float32]:
        n = rng.standard_normal((h, w, channels)).astype(np.float32)
        n = cv2.GaussianBlur(n, (0, 0), max(sigma_texels, 0.3)).reshape(h, w, channels)
        return n / max(float(n.std()), 1e-6)

    gain = 1.0 + 0.05 * smooth(0.03 / texel_m) + 0.03 * smooth(0.7)
    tint = 1.0 + 0.015 * smooth(0.05 / texel_m, 3)
    x = origin[0] + np.arange(w) * texel_m
    y = origin[1] - np.arange(h) * texel_m
    half = 0.002 / texel_m                                        # seam half width, texels

    def seam(c: NDArray) -> NDArray:
        d = np.abs((c / TILE_M + 0.5) % 1.0 - 0.5) * TILE_M / texel_m
        return np.clip(half + 0.5 - d, 0.0, 1.0)

    seams = np.maximum(seam(x)[None, :], seam(y)[:, None])[..., None]
    return (np.array(colour, np.float32) * gain * tint * (1.0 - 0.18 * seams)).astype(np.float32)


def floor_image(H: Matrix3, size: tuple[int, int], kind: str, colour_rgb: tuple[int, int, int],
                arena: NDArray | None, rng: np.random.Generator) -> Floor:
    """The floor as the camera sees it, before lighting.  kind: "plain",
    "texture" or an image path.  With an arena, the texture or image covers the
    arena rectangle (image top = arena's +y side) and the floor beyond it is
    OUTSIDE_GAIN darker; without one, an image fills the view."""
    w, h = size
    colour = bgr(colour_rgb)
    if arena is None and kind not in ("plain", "texture"):
        img = read_floor_image(kind)
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    if arena is None and kind == "plain":
        return np.full((h, w, 3), colour, np.float32)
    box = np.asarray(arena, float) if arena is not None else _view_extent(H, size)
    centre = hg.unproject(H, np.array([[(w - 1) / 2, (h - 1) / 2]]))
    ppm = 1.5 * float(np.sqrt(abs(np.linalg.det(hg.jacobian(H, centre)[0]))))
    ppm = min(ppm, MAX_TEXELS / max(box[1] - box[0], box[3] - box[2]))
    tw, th = max(int(np.ceil((box[1] - box[0]) * ppm)), 2), max(int(np.ceil((box[3] - box[2]) * ppm)), 2)
    sx, sy = (box[1] - box[0]) / tw, (box[3] - box[2]) / th
    origin = (box[0] + 0.5 * sx, box[3] - 0.5 * sy)
    if kind == "plain":
        tex = np.full((th, tw, 3), colour, np.float32)
    elif kind == "texture":
        tex = procedural_texture((th, tw), sx, origin, colour, rng)
    else:
        img = read_floor_image(kind)
        interp = cv2.INTER_AREA if img.shape[1] > tw else cv2.INTER_LINEAR
        tex = cv2.resize(img, (tw, th), interpolation=interp).astype(np.float32)
    A = np.array([[sx, 0.0, origin[0]], [0.0, -sy, origin[1]], [0.0, 0.0, 1.0]])   # texel -> world
    outside = tuple(c * OUTSIDE_GAIN for c in colour)
    floor = cv2.warpPerspective(tex, H @ A, (w, h), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=outside)
    floor[~_sees_floor(H, size)] = outside
    return floor


def _distractor(kind: int, at: NDArray, angle: float, m: MarkerGeometry, palette: list,
                rng: np.random.Generator) -> tuple[list[NDArray], list, bool]:
    """World polygons, BGR colours and convexity of one distractor: 0 a single
    bar (half of them on a dark body), 1 two bars too far apart, 2 a disc,
    3 a star-shaped blob, 4 an L."""
    f = np.array([np.cos(angle), np.sin(angle)])
    left = np.array([-f[1], f[0]])
    pick = lambda: palette[int(rng.integers(len(palette)))]          # noqa: E731
    bar = lambda c: rectangles(c, f, m.bar_width / 2, m.bar_length / 2)   # noqa: E731
    if kind == 0:
        if rng.random() < 0.5:
            body = rectangles(at, f, m.body_length / 2, m.body_width / 2)
            return [body, bar(at + f * m.bar_offset)], [BODY_BGR, pick()], True
        return [bar(at)], [pick()], True
    if kind == 1:
        gap = m.bar_offset * rng.uniform(2.2, 3.2)
        return [bar(at + f * gap), bar(at - f * gap)], [pick(), pick()], True
    k = np.arange(20 if kind == 2 else 9)
    a = angle + 2 * np.pi * k / len(k)
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    if kind == 2:
        return [at + ring * m.bar_length * rng.uniform(0.3, 0.7)], [pick()], True
    if kind == 3:
        r = m.bar_length * rng.uniform(0.6, 1.1) * rng.uniform(0.45, 1.0, len(k))
        return [at + ring * r[:, None]], [pick()], False
    L, W = m.bar_length, m.bar_width
    local = np.array([[0, 0], [L, 0], [L, W], [W, W], [W, L], [0, L]]) - L / 3
    return [at + local[:, :1] * f + local[:, 1:] * left], [pick()], False


def paint_distractors(floor: Floor, H: Matrix3, count: int, m: MarkerGeometry, palette: list,
                      arena: NDArray | None, rng: np.random.Generator) -> None:
    """Paint `count` marker-coloured non-robots on the floor, in view (and in the
    arena, when there is one), in place."""
    h, w = floor.shape[:2]
    size = (w, h)
    sees = _sees_floor(H, size)
    placed = 0
    for _ in range(50 * count):
        if placed == count:
            break
        uv = rng.uniform([20, 20], [w - 20, h - 20], size=(1, 2))
        if not sees[int(uv[0, 1]), int(uv[0, 0])]:
            continue
        at = hg.unproject(H, uv)[0]
        if arena is not None and not (arena[0] < at[0] < arena[1] and arena[2] < at[1] < arena[3]):
            continue
        polys, colours, convex = _distractor(int(rng.integers(5)), at, rng.uniform(-np.pi, np.pi),
                                             m, palette, rng)
        if paint(floor, H, polys, colours, convex):
            placed += 1


def paint(floor: Floor, H: Matrix3, polys: list[NDArray], colours: list, convex: bool = True) -> bool:
    """Paint world polygons (convex: quads and other convex shapes, inset for
    OpenCV's AA growth) in BGR `colours`, in order, onto the floor in place;
    False when none of them is in view."""
    h, w = floor.shape[:2]
    img = [hg.project(H, p) for p in polys]
    x0, y0, x1, y1 = np.clip(bounding_rects(np.concatenate(img)[None])[0], 0, [w, h, w, h])
    if x0 >= x1 or y0 >= y1:
        return False
    origin = np.array([x0, y0])
    fixed = [to_fixed(inset(p, AA_GROWTH) if convex else p, origin) for p in img]
    patch = draw_patch(fixed, colours, (y1 - y0, x1 - x0), convex).astype(np.float32)
    view = floor[y0:y1, x0:x1]
    view *= 1.0 - patch[..., 3:] / 255.0
    view += patch[..., :3]
    return True


# -- a robot-soccer field (VSS style) ---------------------------------------------------------

LINE_RGB = (235, 235, 230)        # field lines
RAIL_RGB = (70, 225, 95)          # the bright rails around the field
BALL_RGB = (255, 120, 20)         # an orange golf ball
OPPONENT_TEAM_RGB = (40, 80, 230)  # the other team's colour (blue)
LINE_M, RAIL_M, BALL_R = 0.006, 0.035, 0.0213   # line width, rail width, ball radius (m)
OPPONENT_BODY, OPPONENT_TAG = 0.075, 0.062      # square body and tag sides (m)


def _segment(a: NDArray, b: NDArray, width: float) -> NDArray:
    d = b - a
    f = d / np.hypot(*d)
    return rectangles((a + b) / 2, f, np.hypot(*d) / 2, width / 2)


def _disc(centre: NDArray, radius: float, sides: int = 40) -> NDArray:
    k = np.arange(sides) * (2 * np.pi / sides)
    return centre + radius * np.stack([np.cos(k), np.sin(k)], axis=1)


def paint_field(floor: Floor, H: Matrix3, arena: NDArray) -> None:
    """White lines on the field (the arena): border, centre line and circle,
    goal areas; bright rails along its walls, outside it."""
    x0, x1, y0, y1 = arena
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    inner = LINE_M / 2 + 0.004
    corners = np.array([[x0 + inner, y0 + inner], [x1 - inner, y0 + inner],
                        [x1 - inner, y1 - inner], [x0 + inner, y1 - inner]])
    segments = [(corners[k], corners[(k + 1) % 4]) for k in range(4)]
    segments.append((np.array([cx, y0 + inner]), np.array([cx, y1 - inner])))
    depth, half = 0.15, min(0.35, (y1 - y0) / 3)
    for edge, inward in ((x0 + inner, 1.0), (x1 - inner, -1.0)):
        a, b = np.array([edge, cy - half]), np.array([edge, cy + half])
        c, d = a + [inward * depth, 0.0], b + [inward * depth, 0.0]
        segments += [(a, c), (c, d), (d, b)]
    ring = _disc(np.array([cx, cy]), 0.2, 64)
    segments += [(ring[k], ring[(k + 1) % 64]) for k in range(64)]
    line = bgr(LINE_RGB)
    for a, b in segments:
        paint(floor, H, [_segment(a, b, LINE_M)], [line])
    r = RAIL_M
    rails = [rectangles(np.array([cx, y1 + r / 2]), np.array([1.0, 0.0]), (x1 - x0) / 2 + r, r / 2),
             rectangles(np.array([cx, y0 - r / 2]), np.array([1.0, 0.0]), (x1 - x0) / 2 + r, r / 2),
             rectangles(np.array([x0 - r / 2, cy]), np.array([0.0, 1.0]), (y1 - y0) / 2, r / 2),
             rectangles(np.array([x1 + r / 2, cy]), np.array([0.0, 1.0]), (y1 - y0) / 2, r / 2)]
    for q in rails:
        paint(floor, H, [q], [bgr(RAIL_RGB)])


def paint_ball(floor: Floor, H: Matrix3, at: NDArray) -> None:
    paint(floor, H, [_disc(at, BALL_R)], [bgr(BALL_RGB)])


def paint_opponents(floor: Floor, H: Matrix3, count: int, palette: list, arena: NDArray,
                    keep_clear: NDArray, rng: np.random.Generator) -> NDArray:
    """`count` opponents: square dark bodies with a square tag, one half the
    other team's colour, the other half two squares of `palette` colours (BGR;
    the robots' own colours, so a pair of them may look like one of ours);
    placed in the arena at least 0.15 m from each other and from the points
    `keep_clear` (m, 2). Returns their centres (count, 2)."""
    placed: list[NDArray] = []
    for _ in range(200 * max(count, 1)):
        if len(placed) == count:
            break
        at = rng.uniform(arena[[0, 2]] + 0.08, arena[[1, 3]] - 0.08)
        others = np.array(placed + list(keep_clear)).reshape(-1, 2)
        if len(others) and np.hypot(*(others - at).T).min() < 0.15:
            continue
        a = rng.uniform(-np.pi, np.pi)
        f = np.array([np.cos(a), np.sin(a)])
        left = np.array([-f[1], f[0]])
        t = OPPONENT_TAG
        c1, c2 = (palette[int(k)] for k in rng.choice(len(palette), 2, replace=False))
        polys = [rectangles(at, f, OPPONENT_BODY / 2, OPPONENT_BODY / 2),
                 rectangles(at - left * t / 4, f, t / 2, t / 4),                 # team half
                 rectangles(at + left * t / 4 + f * t / 4, f, t / 4, t / 4),
                 rectangles(at + left * t / 4 - f * t / 4, f, t / 4, t / 4)]
        paint(floor, H, polys, [BODY_BGR, bgr(OPPONENT_TEAM_RGB), c1, c2])
        placed.append(at)
    return np.array(placed).reshape(-1, 2)
