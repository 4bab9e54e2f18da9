"""Frame effects as small pure functions plus a pre-generated noise bank.

Cost notes (640x480, one core): drawing fresh Gaussian noise per frame takes
~11 ms, so noise comes from a bank generated once and read at a random offset
per frame (one saturating add); a full-frame JPEG round trip takes
~1.3 ms, so the renderer encodes only the 16-px-aligned blocks a moving object
touches (see render.py).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.camera.spec import Occluder
from visform.common.types import Frame, Gain


JPEG_BLOCK = 16                    # MCU size with 4:2:0 chroma subsampling
OCCLUDER_COLOURS = ((90, 80, 70), (60, 62, 66), (150, 140, 128))   # RGB: dark cloth, grey, card


def lighting(width: int, height: int, gradient: float, vignette: float,
             angle: float) -> Gain:
    """Illumination gain (H, W, 1): a linear ramp from 1 - gradient/2 to
    1 + gradient/2 across the frame along `angle` (image radians), times
    1 - vignette * (r / r_corner)^2."""
    u = np.arange(width, dtype=np.float64) - (width - 1) / 2
    v = np.arange(height, dtype=np.float64) - (height - 1) / 2
    c, s = np.cos(angle), np.sin(angle)
    span = abs(c) * (width - 1) + abs(s) * (height - 1)
    ramp = 1.0 + gradient * (c * u[None, :] + s * v[:, None]) / span
    r2 = (u[None, :] ** 2 + v[:, None] ** 2) / ((width - 1) ** 2 / 4 + (height - 1) ** 2 / 4)
    return (ramp * (1.0 - vignette * r2)).astype(np.float32)[..., None]


def _ramp(width: int, height: int, angle: float) -> NDArray[np.float64]:
    """(H, W) position along `angle` (image radians), -1/2 at one side of the frame, +1/2 at the other."""
    u = np.arange(width, dtype=np.float64) - (width - 1) / 2
    v = np.arange(height, dtype=np.float64) - (height - 1) / 2
    c, s = np.cos(angle), np.sin(angle)
    return (c * u[None, :] + s * v[:, None]) / (abs(c) * (width - 1) + abs(s) * (height - 1))


def tint_gains(width: int, height: int, tint: float, angle: float) -> NDArray[np.float32]:
    """Per-channel gains (H, W, 3) of a colour-temperature ramp along `angle`:
    red 1 + tint * s, blue 1 - tint * s, green 1, s from -1/2 to +1/2 across the
    frame (tint > 0: warm light at the ramp's bright end, cool at the other)."""
    s = _ramp(width, height, angle)
    return np.stack([1.0 - tint * s, np.ones_like(s), 1.0 + tint * s], axis=-1).astype(np.float32)


def veil_levels(width: int, height: int, veil: float) -> NDArray[np.float32]:
    """The additive white veil (H, W, 3) in grey levels: 255 * veil * e, e = the
    mean of (2u / width)^2 and (2v / height)^2 from the centre: nothing there, half
    of it at the middle of every edge, all of it at the corners (glare and
    ambient light that wash out the edges)."""
    u = (np.arange(width, dtype=np.float64) - (width - 1) / 2) / ((width - 1) / 2)
    v = (np.arange(height, dtype=np.float64) - (height - 1) / 2) / ((height - 1) / 2)
    r2 = (u[None, :] ** 2 + v[:, None] ** 2) / 2
    return np.repeat((255.0 * veil * r2).astype(np.float32)[..., None], 3, axis=2)


def brightness(t: float, amplitude: float, period: float, phase: float) -> float:
    """Global brightness factor at time t: 1 + amplitude * sin(2 pi t / period + phase)."""
    return 1.0 + amplitude * np.sin(2 * np.pi * t / period + phase)


class NoiseBank:
    """Rounded Gaussian noise, sigma grey levels, for frames of `shape`, stored as
    signed whole levels (int8 when every value fits, else int16) so that adding
    it is one saturating OpenCV operation.  `frame(offset)` views one frame's
    worth of it."""

    BLOCK = 1 << 18                           # normals drawn at a time (the same stream as one draw)

    def __init__(self, shape: tuple[int, int, int], sigma: float, rng: np.random.Generator):
        self.shape = shape
        self.size = int(np.prod(shape))
        self.offsets = self.size + 1          # offsets 0 .. size: a bank two frames long
        total = 2 * self.size
        self._bank = np.empty(total, np.int8)
        self.low = self.high = 0                  # the bank's lowest and highest levels
        for a in range(0, total, self.BLOCK):     # in blocks: no float temporaries of the bank's size
            n = rng.normal(0.0, sigma, min(self.BLOCK, total - a))
            np.clip(np.rint(n, out=n), -255, 255, out=n)      # whole numbers: exact in the integers below
            self.low, self.high = min(self.low, int(n.min())), max(self.high, int(n.max()))
            if self._bank.dtype == np.int8 and not -128 <= self.low <= self.high <= 127:
                self._bank = self._bank.astype(np.int16)      # the part drawn so far, widened
            self._bank[a:a + len(n)] = n

    def frame(self, offset: int) -> NDArray:
        """The signed noise (h, w, 3) of the frame at `offset`."""
        return self._bank[offset:offset + self.size].reshape(self.shape)


def add_noise(img: Frame, noise: NDArray, dst: Frame | None = None, in_range: bool = False) -> Frame:
    """img + signed noise, saturated to 0..255, into dst (may be img). `in_range`:
    the caller knows that no sum leaves 0..255; then int8 noise goes in by a plain
    uint8 add (two's complement: the same sums, none of them wrapping), about 3x
    faster than OpenCV's saturating add of mixed types."""
    if in_range and noise.dtype == np.int8:
        return np.add(img, noise.view(np.uint8), out=img if dst is None else dst)
    return cv2.add(img, noise, dst=dst, dtype=cv2.CV_8U)


def jpeg(img: Frame, quality: int) -> Frame:
    """JPEG round trip (baseline, 4:2:0, libjpeg via OpenCV)."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("cv2.imencode failed for JPEG")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def occluder_box(o: Occluder, t: float) -> tuple[float, float, float, float] | None:
    """The occluder's box (x0, y0, x1, y1) in pixels at time t, or None when it
    is not on.  `start` is its centre at t_on."""
    if not o.t_on <= t < o.t_off:
        return None
    cx = o.start[0] + o.velocity[0] * (t - o.t_on)
    cy = o.start[1] + o.velocity[1] * (t - o.t_on)
    return cx - o.size[0] / 2, cy - o.size[1] / 2, cx + o.size[0] / 2, cy + o.size[1] / 2


def occluder_centre(o: Occluder, t: float) -> tuple[float, float] | None:
    """The occluder's centre (pixels) at time t, or None when it is not on."""
    if not o.t_on <= t < o.t_off:
        return None
    return o.start[0] + o.velocity[0] * (t - o.t_on), o.start[1] + o.velocity[1] * (t - o.t_on)


def occluder_covers(o: Occluder, t: float, uv: NDArray) -> NDArray[np.bool_]:
    """(k,) True for the points uv (k, 2) strictly inside occluder `o` at time t
    (turned by its angle; an axis-aligned one is `occluder_box`'s open box)."""
    if not o.angle:
        box = occluder_box(o, t)
        if box is None:
            return np.zeros(len(uv), bool)
        x0, y0, x1, y1 = box
        return (uv[:, 0] > x0) & (uv[:, 0] < x1) & (uv[:, 1] > y0) & (uv[:, 1] < y1)
    c = occluder_centre(o, t)
    if c is None:
        return np.zeros(len(uv), bool)
    a = np.radians(o.angle)
    d = uv - np.asarray(c)
    along = d[:, 0] * np.cos(a) + d[:, 1] * np.sin(a)
    across = -d[:, 0] * np.sin(a) + d[:, 1] * np.cos(a)
    return (np.abs(along) < o.size[0] / 2) & (np.abs(across) < o.size[1] / 2)


def random_occluders(count: int, width: int, height: int, duration: float,
                     rng: np.random.Generator) -> tuple[Occluder, ...]:
    """`count` rectangles that each cross the whole frame once, from a random
    side to the opposite one, at times spread over [0, duration)."""
    out = []
    for k in range(count):
        w = rng.uniform(0.12, 0.3) * width
        h = rng.uniform(0.12, 0.35) * height
        crossing = rng.uniform(0.35, 0.7) * max(duration, 1e-3)    # s to cross the frame
        t_on = (k + rng.uniform(0.0, 1.0)) / count * 0.8 * duration
        side = rng.integers(4)
        if side < 2:   # horizontal crossing, entering from the left (0) or right (1)
            sign = 1.0 if side == 0 else -1.0
            x = -w / 2 if side == 0 else width + w / 2
            y = rng.uniform(0.15, 0.85) * height
            v = (sign * (width + w) / crossing, rng.uniform(-0.2, 0.2) * height / crossing)
        else:          # vertical crossing, from the top (2) or bottom (3)
            sign = 1.0 if side == 2 else -1.0
            x = rng.uniform(0.15, 0.85) * width
            y = -h / 2 if side == 2 else height + h / 2
            v = (rng.uniform(-0.2, 0.2) * width / crossing, sign * (height + h) / crossing)
        out.append(Occluder(size=(w, h), start=(x, y), velocity=v, t_on=t_on,
                            t_off=t_on + crossing,
                            colour=OCCLUDER_COLOURS[int(rng.integers(len(OCCLUDER_COLOURS)))]))
    return tuple(out)

