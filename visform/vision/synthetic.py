"""An independent frame generator for testing and benchmarking the tracker.

It draws robots straight in pixels (no homography, no renderer): a dark body
and two colour bars, anti-aliased by exact supersampling (each object is filled
at `ss` times the resolution and box-averaged back), over a floor, with optional
distractors, occluders, lighting ramp, noise, blur and JPEG compression. It also
draws robots carrying ArUco markers instead of bars, for the comparison with
OpenCV's detector. Truth follows the spec: the centre is midway between the bar
centres, the heading is the image angle of the back-to-front vector.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.common.types import Frame, Points, Polygon


@dataclass(frozen=True)
class RobotLook:
    """Marker layout in pixels: bars `bar_length` across the heading and
    `bar_width` along it, centres `spacing` apart, on a body `body_length`
    (along) by `body_width` (across)."""

    bar_length: float = 20.0
    bar_width: float = 6.4
    spacing: float = 16.0
    body_length: float = 30.0
    body_width: float = 26.0
    body_rgb: tuple[int, int, int] = (35, 35, 40)

    def scaled(self, k: float) -> "RobotLook":
        return RobotLook(self.bar_length * k, self.bar_width * k, self.spacing * k,
                         self.body_length * k, self.body_width * k, self.body_rgb)


def rectangle(centre: Sequence[float], along: float, across: float, angle: float) -> Polygon:
    """Corners of a rectangle `along` x `across` px centred at `centre`, its
    `along` side at image angle `angle`."""
    f = np.array([np.cos(angle), np.sin(angle)])
    n = np.array([-f[1], f[0]])
    return np.array([centre + sa * along / 2 * f + sb * across / 2 * n
                     for sa, sb in ((1, 1), (1, -1), (-1, -1), (-1, 1))])


def fill(frame: Frame, polygons: Sequence[tuple[Polygon, tuple[int, int, int]]], ss: int = 8) -> None:
    """Paint RGB-coloured polygons into `frame` in place, anti-aliased by `ss`x
    supersampling over their joint bounding box (pixel centres at integers)."""
    h, w = frame.shape[:2]
    pts = np.vstack([p for p, _ in polygons])
    x0, y0 = np.maximum(np.floor(pts.min(axis=0)).astype(int) - 1, 0)
    x1, y1 = np.minimum(np.ceil(pts.max(axis=0)).astype(int) + 2, [w, h])
    if x1 <= x0 or y1 <= y0:
        return
    big = cv2.resize(frame[y0:y1, x0:x1], None, fx=ss, fy=ss, interpolation=cv2.INTER_NEAREST)
    for poly, rgb in polygons:
        p = ((poly - [x0, y0] + 0.5) * ss - 0.5) * 16.0      # 4 fractional bits
        cv2.fillPoly(big, [np.round(p).astype(np.int32)], tuple(int(c) for c in rgb[::-1]),
                     lineType=cv2.LINE_8, shift=4)
    frame[y0:y1, x0:x1] = cv2.resize(big, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)


def bar_centres(uv: Points, heading: NDArray, look: RobotLook) -> tuple[Points, Points]:
    """Front and back bar centres (n, 2) of robots at `uv` with image `heading`."""
    f = np.stack([np.cos(heading), np.sin(heading)], axis=1) * look.spacing / 2
    return uv + f, uv - f


def floor(size: tuple[int, int], rgb=(150, 150, 145), texture: float = 0.0,
          rng: np.random.Generator | None = None) -> Frame:
    """A (height, width) floor of colour `rgb`, with smooth grey texture of
    amplitude `texture` grey levels when asked."""
    w, h = size
    img = np.empty((h, w, 3), np.float32)
    img[:] = np.array(rgb[::-1], np.float32)
    if texture > 0:
        rng = rng or np.random.default_rng(0)
        n = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 3)
        img += (texture * n / max(float(n.std()), 1e-6))[:, :, None]
    return np.clip(img, 0, 255).astype(np.uint8)


def draw_robots(frame: Frame, uv: Points, heading: NDArray, colours: Sequence[tuple],
                look: RobotLook = RobotLook(), ss: int = 8) -> None:
    """Draw robots (body and two bars, `colours` [(front_rgb, back_rgb), ...]) in place."""
    front, back = bar_centres(np.asarray(uv, float), np.asarray(heading, float), look)
    for c, a, fc, bc, (frgb, brgb) in zip(uv, heading, front, back, colours):
        fill(frame, [(rectangle(c, look.body_length, look.body_width, a), look.body_rgb),
                     (rectangle(fc, look.bar_width, look.bar_length, a), frgb),
                     (rectangle(bc, look.bar_width, look.bar_length, a), brgb)], ss)


def draw_aruco(frame: Frame, uv: Points, heading: NDArray, ids: Sequence[int], side: float,
               dictionary: int = cv2.aruco.DICT_4X4_50, ss: int = 4) -> None:
    """Draw ArUco markers `ids`, `side` px wide (plus a white quiet zone of one
    cell), centred at `uv`, the marker's up direction (centre to the midpoint
    of corners 0 and 1) along `heading`."""
    d = cv2.aruco.getPredefinedDictionary(dictionary)
    h, w = frame.shape[:2]
    for c, a, i in zip(np.asarray(uv, float), np.asarray(heading, float), ids):
        cells = d.markerSize + 2
        px = 20 * cells
        img = cv2.aruco.generateImageMarker(d, int(i), px, borderBits=1)
        img = cv2.copyMakeBorder(img, 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=255)
        full = side * (cells + 2) / cells
        up = np.array([np.cos(a), np.sin(a)])       # the marker's top direction in the image
        right = np.array([-up[1], up[0]])             # its +x: the same rotation applied to (1, 0)
        half = full / 2
        r = int(np.ceil(half * 1.5)) + 2
        x0, y0 = max(int(c[0]) - r, 0), max(int(c[1]) - r, 0)
        x1, y1 = min(int(c[0]) + r + 1, w), min(int(c[1]) + r + 1, h)
        if x1 <= x0 or y1 <= y0:
            continue
        s = img.shape[0]
        src = np.float32([[0, 0], [s, 0], [0, s]]) - 0.5
        dst_pts = [c - half * right + half * up, c + half * right + half * up, c - half * right - half * up]
        dst = (np.float32(dst_pts) - [x0, y0] + 0.5) * ss - 0.5
        m = cv2.getAffineTransform(src.astype(np.float32), dst.astype(np.float32))
        big_size = ((x1 - x0) * ss, (y1 - y0) * ss)
        mark = cv2.warpAffine(img, m, big_size, flags=cv2.INTER_LINEAR, borderValue=0)
        cover = cv2.warpAffine(np.full_like(img, 255), m, big_size, flags=cv2.INTER_LINEAR, borderValue=0)
        big = cv2.resize(frame[y0:y1, x0:x1], None, fx=ss, fy=ss, interpolation=cv2.INTER_NEAREST)
        k = (cover.astype(np.float32) / 255.0)[:, :, None]
        big = big * (1 - k) + mark[:, :, None].astype(np.float32) * k
        frame[y0:y1, x0:x1] = np.clip(cv2.resize(big, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA),
                                      0, 255).astype(np.uint8)


def draw_distractors(frame: Frame, rng: np.random.Generator, count: int, rgbs: Sequence[tuple],
                     look: RobotLook = RobotLook(), ss: int = 8) -> None:
    """Marker-coloured objects that are not robots: lone bars, discs, long
    strips and squares in the marker colours, at random places on the floor."""
    h, w = frame.shape[:2]
    for _ in range(count):
        c = rng.uniform([10, 10], [w - 10, h - 10])
        a = rng.uniform(-np.pi, np.pi)
        rgb = tuple(rgbs[rng.integers(len(rgbs))])
        kind = rng.integers(4)
        if kind == 0:       # a lone bar
            poly = rectangle(c, look.bar_width, look.bar_length, a)
        elif kind == 1:     # a disc
            t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
            poly = c + look.bar_length * 0.4 * np.stack([np.cos(t), np.sin(t)], axis=1)
        elif kind == 2:     # a long strip
            poly = rectangle(c, look.bar_width, look.bar_length * 3, a)
        else:               # a square
            poly = rectangle(c, look.bar_length * 0.8, look.bar_length * 0.8, a)
        fill(frame, [(poly, rgb)], ss)


def lighting(frame: Frame, gradient: float = 0.0, gain: float = 1.0,
             tint: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> Frame:
    """Multiply by `gain`, a left-to-right ramp from (1 - gradient) to (1 +
    gradient) and per-channel RGB factors `tint` (a light's colour cast)."""
    w = frame.shape[1]
    ramp = gain * (1.0 + gradient * np.linspace(-1, 1, w, dtype=np.float32))
    cast = np.array(tint[::-1], np.float32)
    return np.clip(frame * ramp[None, :, None] * cast, 0, 255).astype(np.uint8)


def degrade(frame: Frame, rng: np.random.Generator, noise: float = 0.0, blur: float = 0.0,
            jpeg: int = 0) -> Frame:
    """Gaussian blur (sigma px), Gaussian noise (sigma grey levels), JPEG (quality)."""
    out = frame
    if blur > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur)
    if noise > 0:
        out = np.clip(out + rng.normal(0, noise, out.shape), 0, 255).astype(np.uint8)
    if jpeg > 0:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg)])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


def trajectories(rng: np.random.Generator, size: tuple[int, int], n: int, frames: int,
                 speed: float = 2.0, turn: float = 0.05, border: float = 30.0,
                 gap: float = 42.0) -> tuple[NDArray, NDArray]:
    """Smooth random motions of `n` robots: centres (F, n, 2) and image headings
    (F, n). Robots start on a jittered grid, drive forward at `speed` px/frame
    with a turn rate wandering within +-`turn` rad/frame, bounce off a `border`
    px margin, and wait and turn rather than come closer than `gap` px to
    another robot (bodies never overlap)."""
    w, h = size
    cols = int(np.ceil(np.sqrt(n * w / h)))
    rows = int(np.ceil(n / cols))
    gx = (np.arange(cols) + 0.5) * (w - 2 * border) / cols + border
    gy = (np.arange(rows) + 0.5) * (h - 2 * border) / rows + border
    grid = np.array([(x, y) for y in gy for x in gx])[:n]
    cell = min((w - 2 * border) / cols, (h - 2 * border) / rows)
    p = grid + rng.uniform(-0.15, 0.15, (n, 2)) * cell
    a = rng.uniform(-np.pi, np.pi, n)
    rate = rng.uniform(-turn, turn, n)
    uv, hd = np.empty((frames, n, 2)), np.empty((frames, n))
    for k in range(frames):
        uv[k], hd[k] = p, np.pi - np.mod(np.pi - a, 2 * np.pi)
        rate = np.clip(rate + rng.normal(0, turn / 5, n), -turn, turn)
        a = a + rate
        q = p + speed * np.stack([np.cos(a), np.sin(a)], axis=1)
        d = np.hypot(*(q[:, None] - q[None]).transpose(2, 0, 1)) + np.eye(n) * 1e9
        blocked = (d < gap).any(axis=1) & (d < np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1))
                                           + np.eye(n) * 1e9).any(axis=1)
        p = np.where(blocked[:, None], p, q)
        a = a + np.where(blocked, 0.3, 0.0)
        out_u = (p[:, 0] < border) | (p[:, 0] > w - border)
        out_v = (p[:, 1] < border) | (p[:, 1] > h - border)
        a = np.where(out_u, np.pi - a, a)
        a = np.where(out_v, -a, a)
        p = np.clip(p, border, [w - border, h - border])
    return uv, hd


def render_sequence(uv: NDArray, heading: NDArray, colours: Sequence[tuple], background: Frame,
                    look: RobotLook = RobotLook(), rng: np.random.Generator | None = None,
                    noise: float = 0.0, blur: float = 0.0, jpeg: int = 0, gradient: float = 0.0,
                    gain: float = 1.0, tint: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> list[Frame]:
    """Frames of robots at `uv` (F, n, 2), `heading` (F, n) over `background`, then
    lighting (ramp, gain, tint) and degradations (blur, noise, JPEG)."""
    rng = rng or np.random.default_rng(0)
    out = []
    for k in range(len(uv)):
        f = background.copy()
        draw_robots(f, uv[k], heading[k], colours, look)
        if gradient or gain != 1.0 or tint != (1.0, 1.0, 1.0):
            f = lighting(f, gradient, gain, tint)
        out.append(degrade(f, rng, noise, blur, jpeg))
    return out


def colour_pairs(rng: np.random.Generator, palette: Sequence[tuple], n: int) -> list[tuple]:
    """`n` distinct (front, back) colour pairs from `palette`, none the reverse of
    another (reversed pairs look alike up to 180 degrees)."""
    k = len(palette)
    options = [(a, b) for a in range(k) for b in range(a + 1, k)]
    if n > len(options):
        raise ValueError(f"a palette of {k} colours gives at most {len(options)} pairs")
    pick = rng.choice(len(options), n, replace=False)
    flip = rng.random(n) < 0.5
    return [(palette[options[i][f]], palette[options[i][1 - f]]) for i, f in zip(pick, flip.astype(int))]
