"""The synthetic camera: world poses to BGR frames, and the labels that go with them.

Pipeline (physical order): scene (floor, distractors, robots, occluders) times
the lighting gain -> Gaussian blur -> rounding to 8 bits -> sensor noise ->
JPEG -> global brightness.  Everything static is done once: the lit floor,
its blurred 8-bit version and, with noise or JPEG on, a small bank of noisy
(compressed) floors.  Per frame the renderer recomputes only the
rectangles the moving objects touch (plus the blur margin, widened to whole
16-px JPEG blocks) over the static frame: in its own buffer (one per base
frame) it restores the rectangles the last frame drawn there changed, so a
frame costs the moving objects alone; into a caller's buffer, or under a
brightness change, it writes the whole static frame first.  Those
rectangles are computed from the complete scene, so the fast frame equals the
full-frame pipeline (`render_reference`) up to float rounding.

A camera with lens distortion (`CameraSpec.distortion`) adds one last
geometric stage: the scene is drawn on an ideal (pinhole) canvas that covers
everything the lens sees, lit and blurred there, then remapped into the raw
frame through precomputed fixed-point maps (cv2.remap, bilinear) before
rounding, noise and JPEG; the per-frame work stays confined to the moving
objects' rectangles, mapped through the lens. Without distortion the canvas
is the frame and nothing is remapped. Occluder boxes are in ideal pixels.
"""

from __future__ import annotations

from math import ceil
from typing import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.camera import effects as fx
from visform.camera import homography as hg
from visform.camera import lens as ln
from visform.camera.raster import (
    AA_GROWTH,
    Rect,
    Sprite,
    band_coverage,
    bounding_rects,
    box_coverage,
    draw_patch,
    mark_samples,
    painted_polygons,
    to_fixed,
)
from visform.camera.scene import (
    bgr,
    floor_image,
    front_sign,
    paint_ball,
    paint_distractors,
    paint_field,
    paint_opponents,
)
from visform.camera.spec import CameraSpec, EffectsSpec
from visform.common.specs import MarkerGeometry
from visform.common.types import Frame, Poses

RGB = tuple[int, int, int]

VISIBLE_FRACTION = 0.75          # spec: markers at least three quarters unoccluded
JPEG_BANK = 8                    # compressed noisy floors kept when JPEG and noise are on
NOISE_BANK = 8                   # noisy floors kept when noise is on without JPEG
_LINES = [cv2.LINE_8, cv2.LINE_AA, cv2.LINE_AA]   # body, then the two marks
_KEEP = (1.0 - np.arange(256, dtype=np.float32) / 255).reshape(1, 256)   # alpha -> 1 - coverage
CULL_MIN = 8                     # robots for culling by bounding squares (fewer: all are projected)
_SQUARE = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])   # a square's corners / half side
_PICKS = 256                     # frames' base picks drawn at a time
_BAR_SAMPLES = (8, 16)           # quadrature grid over each mark (along, across) for `visible`


def _grow(r: Rect, k: int, size: tuple[int, int]) -> Rect:
    return max(r[0] - k, 0), max(r[1] - k, 0), min(r[2] + k, size[0]), min(r[3] + k, size[1])


def _align(r: Rect, size: tuple[int, int]) -> Rect:
    b = fx.JPEG_BLOCK
    return (r[0] // b * b, r[1] // b * b,
            min(-(-r[2] // b) * b, size[0]), min(-(-r[3] // b) * b, size[1]))


def _view(img: NDArray, r: Rect, origin: tuple[int, int] = (0, 0)) -> NDArray:
    return img[r[1] - origin[1]:r[3] - origin[1], r[0] - origin[0]:r[2] - origin[0]]


class Renderer:
    """Renders robots (body, front and back colour marks of the marker model) on a floor seen by
    `camera`, with `effects`.  `colours[i]` is robot i's (front, back) RGB
    pair, in the order of the poses given to `render` (which may give fewer:
    the first robots).  `arena` [xmin, xmax, ymin, ymax] (m), when given,
    bounds the floor texture and darkens what lies beyond.  `board` (a
    :class:`visform.camera.board.BoardSpec`), when given, is a calibration
    chessboard lying on the floor at its world pose, under the same light and
    effects.  All randomness comes from `seed`: the same seed and the same
    sequence of calls give the same frames.  Sensor noise is read from a bank
    two frames long at a random offset: the background comes from NOISE_BANK
    noisy floors (with JPEG on, JPEG_BANK precompressed ones) made once and
    picked at random per frame, so its noise repeats among 8 patterns, and the
    moving objects' rectangles get the same offset's noise afresh."""

    def __init__(self, camera: CameraSpec, markers: MarkerGeometry,
                 colours: Sequence[tuple[RGB, RGB]], effects: EffectsSpec, seed: int,
                 arena: Sequence[float] | None = None, board=None):
        self.camera, self.markers, self.effects = camera, markers, effects
        self.H = camera.homography()             # world -> ideal pixels
        self.size = camera.size
        self.lens = camera.lens()
        self._radius = int(ceil(3 * effects.blur_sigma)) if effects.blur_sigma > 0 else 0
        self._kernel = cv2.getGaussianKernel(2 * self._radius + 1, effects.blur_sigma, cv2.CV_32F)
        if self.lens is None:                    # the canvas is the frame
            self._origin, self._csize, self._Hc = (0, 0), self.size, self.H
        else:                                    # an ideal canvas, remapped into the raw frame
            self._origin, self._csize = ln.ideal_canvas(self.lens, self.size, self._radius)
            shift = np.array([[1.0, 0.0, -self._origin[0]], [0.0, 1.0, -self._origin[1]], [0.0, 0.0, 1.0]])
            self._Hc = shift @ self.H
            raw_to_canvas = ln.raw_to_ideal_map(*self._lens_args(), self.size, self._origin)
            self._map1, self._map2 = cv2.convertMaps(raw_to_canvas, None, cv2.CV_16SC2)
            self._canvas_to_raw = ln.ideal_to_raw_map(*self._lens_args(), self._csize, self._origin)
            # the scene is composited here, so that the maps index it without an offset
            self._scratch = np.zeros((self._csize[1], self._csize[0], 3), np.float32)
            self._scratch_u8 = np.zeros((self._csize[1], self._csize[0], 3), np.uint8)
        self.arena = None if arena is None else np.asarray(arena, dtype=float)
        w, h = self.size
        streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6)]
        floor_rng, distractor_rng, light_rng, noise_rng, self._rng, phase_rng = streams
        self.occluders = effects.occluders
        self._turned = [o for o in effects.occluders if o.angle]      # poles: tested turned
        self._colours = [(bgr(f), bgr(b)) for f, b in colours]
        self._sign = front_sign(self._Hc, self._csize)
        cw, ch = self._csize
        self._clip = np.array([cw, ch, cw, ch])
        # robot corners at the origin, heading 0, as complex numbers: exact, and the move
        # inwards by OpenCV's fills' growth a metre a pixel (the inset is linear in the
        # scale: taken at 1 mm a pixel; each robot's scale is its centre's, sqrt |det J|
        # = sqrt |det H / w^3|)
        polys, self._painted = painted_polygons(markers, 0.0)
        local = np.concatenate(polys)
        inward = (np.concatenate(painted_polygons(markers, 1e-3)[0]) - local) / 1e-3
        self._local = local[:, 0] + 1j * local[:, 1]                     # (k,) complex
        self._inward = inward[:, 0] + 1j * inward[:, 1]
        self._det_h = abs(float(np.linalg.det(self._Hc)))
        self._reach, self._inward_reach = float(np.abs(self._local).max()), float(np.abs(self._inward).max())
        ends = np.cumsum([len(p) for p in polys]).tolist()
        self._parts = [slice(a, b) for a, b in zip([0] + ends[:-1], ends)]    # in painting order, body first
        self._body = bgr(markers.body_colour)
        self._Hxy, self._Hw = self._Hc[:, :2].T.copy(), self._Hc[:, 2].copy()

        floor = floor_image(self._Hc, self._csize, effects.floor, effects.floor_colour,
                            self.arena, floor_rng)
        if board is not None:
            from visform.camera.board import board_layer

            grey, alpha = board_layer(board, self._Hc, self._csize)
            floor *= 1.0 - alpha
            floor += grey[..., None] * alpha
        if effects.distractors:
            palette = sorted({c for pair in self._colours for c in pair})
            paint_distractors(floor, self._Hc, effects.distractors, markers, palette,
                              self.arena, distractor_rng)
        if effects.field != "none" or effects.opponents:
            self._paint_field(floor, effects, np.random.default_rng([seed, 3]))
        self._gain = self._veil = None
        if effects.gradient or effects.vignette or effects.tint:
            angle = light_rng.uniform(-np.pi, np.pi)
            gain = fx.lighting(cw, ch, effects.gradient, effects.vignette, angle)
            self._gain = np.repeat(gain, 3, axis=2)           # (H, W, 3): no broadcasting per frame
            if effects.tint:
                self._gain *= fx.tint_gains(cw, ch, effects.tint, angle)
            floor *= self._gain
        if effects.veil:
            self._veil = fx.veil_levels(cw, ch, effects.veil)
            floor += self._veil
        self._floor = floor                                   # lit, sharp, float32 (canvas)
        self._floor_u8 = self._develop(self._scene([], (0, 0, cw, ch)), (0, 0, cw, ch), (0, 0, w, h))
        self._phase = float(phase_rng.uniform(0, 2 * np.pi))        # of the brightness wave
        self._noise = fx.NoiseBank((h, w, 3), effects.noise_sigma, noise_rng) \
            if effects.noise_sigma > 0 else None
        self._levels = self._level_range()
        self._room = self._noise_room()
        self._bases: list[tuple[int, Frame]] = []
        if effects.jpeg_quality or self._noise is not None:
            count = (JPEG_BANK if effects.jpeg_quality else NOISE_BANK) if self._noise is not None else 1
            for offset in noise_rng.integers(0, self._noise.offsets if self._noise else 1, count):
                base = self._add_noise(self._floor_u8.copy(), self._noise_at(int(offset)))
                if effects.jpeg_quality:
                    base = fx.jpeg(base, effects.jpeg_quality)
                self._bases.append((int(offset), base))
        self._out = np.empty((h, w, 3), np.uint8)      # frames under a brightness change
        self._held: dict[int, tuple[Frame, list[Rect]]] = {}     # base -> its frame, rectangles drawn
        self._picks: list[int] = []                    # the next frames' bases, last first

    def _paint_field(self, floor: NDArray[np.float32], effects: EffectsSpec, rng: np.random.Generator) -> None:
        """The field's lines and rails, the ball and the opponents (static, in the arena)."""
        if self.arena is None:
            raise ValueError("Renderer: a field or opponents need an arena")
        if effects.field == "vss":
            paint_field(floor, self._Hc, self.arena)
        clear = np.empty((0, 2))
        if effects.field == "vss":
            ball = rng.uniform(self.arena[[0, 2]] + 0.1, self.arena[[1, 3]] - 0.1)
            paint_ball(floor, self._Hc, ball)
            clear = ball[None]
        if effects.opponents:
            palette = sorted({c for pair in self._colours for c in pair})
            paint_opponents(floor, self._Hc, effects.opponents, palette, self.arena, clear, rng)

    # -- per-frame pieces ---------------------------------------------------

    def _lens_args(self) -> tuple:
        return self.lens.K, self.lens.D, self.lens.model

    def _scene(self, sprites: list[Sprite], rs: Rect) -> NDArray[np.float32]:
        """The lit scene over canvas rectangle `rs` (with a lens: a view of the
        scratch canvas, overwritten by the next call), of `sprites` in order
        (those that miss `rs` may be left out)."""
        if self.lens is None:
            scene = _view(self._floor, rs).copy()
        else:
            scene = _view(self._scratch, rs)
            np.copyto(scene, _view(self._floor, rs))
        for s in sprites:
            s.composite(scene, rs)
        return scene

    def _develop(self, scene: NDArray[np.float32], rs: Rect, re: Rect, dst: Frame | None = None) -> Frame:
        """The 8-bit pixels of frame rectangle `re` from the `_scene` over `rs`:
        blurred, rounded, and cropped or, with a lens, remapped through it
        (without a lens: into `dst` when given)."""
        self._blur(scene)
        if self.lens is None:
            return cv2.convertScaleAbs(_view(scene, re, rs[:2]), dst=dst)
        cv2.convertScaleAbs(scene, dst=_view(self._scratch_u8, rs))
        return cv2.remap(self._scratch_u8, _view(self._map1, re), _view(self._map2, re), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    def _sources(self, encs: list[Rect]) -> list[Rect]:
        """The canvas rectangles whose scene (blur margin included) makes the
        pixels of frame rectangles `encs`: through the lens, the bilinear
        taps (m, m + 1) of the raw-to-canvas map over each rectangle's edges
        (a one-to-one map takes the inside inside), plus 1 px for the edges'
        bow between samples."""
        if self.lens is None:
            return [_grow(re, self._radius, self.size) for re in encs]
        lo, hi = _edge_bounds(self._map1, encs)
        k = self._radius + 1
        return [_grow((a[0], a[1], b[0] + 2, b[1] + 2), k, self._csize)
                for a, b in zip(lo.tolist(), hi.tolist())]

    def _pastes(self, rects: list[Rect]) -> list[Rect]:
        """The frame rectangles that the content of canvas rectangles `rects`
        reaches through the blur and (with a lens) the bilinear remap."""
        if self.lens is None:
            return [_grow(r, self._radius, self.size) for r in rects]
        grown = [_grow(r, self._radius + 1, self._csize) for r in rects]
        lo, hi = _edge_bounds(self._canvas_to_raw, grown)
        return [_grow((a[0], a[1], b[0] + 2, b[1] + 2), 1, self.size)
                for a, b in zip(np.floor(lo).astype(int).tolist(), np.floor(hi).astype(int).tolist())]

    def _blur(self, img: NDArray[np.float32]) -> None:
        """Gaussian blur of `img` in place (GaussianBlur's own separable filter,
        its kernel made once)."""
        if self._radius:
            cv2.sepFilter2D(img, -1, self._kernel, self._kernel, dst=img)

    def _level_range(self) -> tuple[float, float] | None:
        """The lowest and highest level of the scene (the lit floor and every colour
        drawn over it): the blur averages them and rounding keeps whole levels, so
        every developed pixel lies in between, give or take the sprites' rounding
        (`_noise_room`). None under a lighting gain (the colours are lit as well)."""
        if self._gain is not None or self._veil is not None:
            return None
        levels = [c for pair in self._colours for colour in pair for c in colour] + list(self._body)
        levels += [c for o in self.occluders for c in bgr(o.colour)]
        return min(float(self._floor.min()), *levels), max(float(self._floor.max()), *levels)

    def _noise_room(self) -> int:
        """The most sprites a rectangle may have for its noise to saturate no
        pixel (-1: none): the scene's levels, widened by 2 levels a sprite for the
        rounding of its premultiplied colour and 2 for the blur (0 measured over
        600 random crowded frames), plus the noise's own range, inside 0..255."""
        if self._levels is None or self._noise is None:
            return -1
        room = min(self._levels[0] + self._noise.low, 255 - self._levels[1] - self._noise.high)
        return int(np.floor((room - 2) / 2))

    def _noise_at(self, offset: int | None) -> NDArray | None:
        """The noise bank's signed frame at `offset`; None without noise."""
        return None if self._noise is None or offset is None else self._noise.frame(offset)

    @staticmethod
    def _add_noise(img: Frame, noise: NDArray | None, r: Rect | None = None, in_range: bool = False) -> Frame:
        """img plus the frame rectangle `r` (default: all) of `noise` (None: none);
        `in_range`: no sum can saturate (`fx.add_noise`)."""
        if noise is None:
            return img
        if r is not None:
            noise = _view(noise, r)
        return fx.add_noise(img, noise, dst=img, in_range=in_range)

    def _pick(self) -> tuple[int, int | None, Frame]:
        """This frame's base: its index (-1: the clean floor), its noise offset
        (None without noise) and its pixels."""
        if self._bases:
            if not self._picks:     # drawn in batches: the same numbers as one draw a frame
                self._picks = self._rng.integers(len(self._bases), size=_PICKS).tolist()[::-1]
            k = self._picks.pop()
            offset, base = self._bases[k]
            return k, offset if self._noise is not None else None, base
        return -1, None, self._floor_u8

    def _robot_shapes(self, poses: Poses) -> list[tuple[int, Rect, NDArray[np.int32]]]:
        """(robot index, clipped pixel rectangle, fixed-point corners (k, 2) of
        body, front and back mark in that rectangle) of each robot in view."""
        n = len(poses)
        if n > len(self._colours):
            raise ValueError(f"Renderer: {n} poses for {len(self._colours)} robots' colours")
        # world corners as complex numbers: centre + (local corner + inset) * exp(i phi)
        w = np.abs(poses[:, :2] @ self._Hc[2, :2] + self._Hc[2, 2])
        metres_per_px = np.sqrt(w * w * w / self._det_h)[:, None]
        near = self._near_view(poses, metres_per_px[:, 0]) if n >= CULL_MIN else range(n)
        if len(near) < n:               # only robots that may reach the canvas (several cameras: a share)
            poses, metres_per_px, n = poses[near], metres_per_px[near], len(near)
        z = poses[:, :2].copy().view(np.complex128) + (self._local + metres_per_px * self._inward) \
            * np.exp(1j * poses[:, 2])[:, None]
        P = z.view(np.float64).reshape(n, len(self._local), 2) @ self._Hxy + self._Hw     # (n, k, 3)
        uv = P[..., :2] / P[..., 2:]
        ahead = (np.minimum.reduce(P[..., 2], axis=1) > 0) if self._sign > 0 else \
            (np.maximum.reduce(P[..., 2], axis=1) < 0)
        rects = bounding_rects(uv)
        np.minimum(np.maximum(rects, 0, out=rects), self._clip, out=rects)
        polys = to_fixed(uv, rects[:, None, :2])
        return [(i, tuple(r), p) for i, r, p, a in zip(near, rects.tolist(), polys, ahead.tolist())
                if a and r[0] < r[2] and r[1] < r[3]]

    def _near_view(self, poses: Poses, metres_per_px: NDArray) -> list[int]:
        """Indices of the robots whose bounding square (axis-aligned, of the
        painted polygons' farthest corner, insets included) may reach the canvas:
        a homography maps the square to a convex quadrilateral holding the robot,
        so a robot whose square's corners (all in front of the camera) bound a
        box off the canvas draws nothing. Four points a robot, not every corner."""
        reach = self._reach + self._inward_reach * metres_per_px
        corners = poses[:, None, :2] + reach[:, None, None] * _SQUARE         # (n, 4, 2)
        P = corners @ self._Hxy + self._Hw
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = P[..., :2] / P[..., 2:]
        u, v = uv[..., 0], uv[..., 1]
        cw, ch = self._csize
        meets = (u.max(axis=1) > -2) & (u.min(axis=1) < cw + 1) & (v.max(axis=1) > -2) & (v.min(axis=1) < ch + 1)
        return np.flatnonzero(meets | ~((P[..., 2] * self._sign) > 0).all(axis=1)).tolist()

    def _robot_sprites(self, poses: Poses) -> list[Sprite]:
        sprites = []
        front, back = self._painted
        colours = [self._body] * 3
        for i, r, p in self._robot_shapes(poses):
            colours[front], colours[back] = self._colours[i]
            patch = draw_patch([p[s] for s in self._parts], colours, (r[3] - r[1], r[2] - r[0]),
                               line_types=_LINES)
            sprites.append(self._sprite(r, patch))
        return sprites

    def _occluder_boxes(self, t: float) -> list[tuple[float, float, float, float]]:
        """The axis-aligned occluders' boxes at time t (ideal pixels)."""
        return [b for b in (fx.occluder_box(o, t) for o in self.occluders if not o.angle) if b is not None]

    def _occluder_sprites(self, t: float) -> list[Sprite]:
        sprites = []
        for o in self.occluders:
            box = fx.occluder_box(o, t) if not o.angle else _turned_box(o, t)
            if box is None:
                continue
            if self.lens is not None:       # ideal pixels -> canvas pixels
                ox, oy = self._origin
                box = (box[0] - ox, box[1] - oy, box[2] - ox, box[3] - oy)
            r = _grow((int(np.floor(box[0] + 0.5)), int(np.floor(box[1] + 0.5)),
                       int(np.floor(box[2] + 0.5)) + 1, int(np.floor(box[3] + 0.5)) + 1), 0, self._csize)
            if r[0] >= r[2] or r[1] >= r[3]:
                continue
            cov = np.repeat(self._coverage(o, box, r)[..., None], 3, axis=2)
            keep = 1.0 - cov
            sprites.append(Sprite(r, keep, self._lit(r, cov * np.array(bgr(o.colour), np.float32), keep)))
        return sprites

    @staticmethod
    def _coverage(o, box: tuple[float, float, float, float], r: Rect) -> NDArray[np.float32]:
        """Occluder `o`'s coverage of canvas rectangle `r`; `box` its bounds there."""
        if not o.angle:
            return box_coverage(*box, r)
        centre = ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
        return band_coverage(centre, np.radians(o.angle), o.size[0], o.size[1], r)

    def _sprite(self, r: Rect, patch: NDArray[np.uint8]) -> Sprite:
        """A sprite from a premultiplied BGRA patch: 1 - alpha / 255 by a lookup
        table on the alpha channel, repeated over B, G, R; the colour stays in
        whole levels (uint8) unless the light scales it."""
        keep = cv2.cvtColor(cv2.LUT(cv2.extractChannel(patch, 3), _KEEP), cv2.COLOR_GRAY2BGR)
        return Sprite(r, keep, self._lit(r, cv2.cvtColor(patch, cv2.COLOR_BGRA2BGR), keep))

    def _lit(self, r: Rect, colour: NDArray, keep: NDArray) -> NDArray:
        """Premultiplied `colour` (whole levels, uint8, or float32) of coverage
        1 - `keep` under the light of canvas rectangle `r`: the gain, plus the
        veil over the part it covers."""
        if self._gain is not None:
            colour = colour * _view(self._gain, r)
        if self._veil is not None:
            colour = colour + (1.0 - keep) * _view(self._veil, r)
        return colour

    def _finish(self, sprites: list[Sprite], rs: Rect, re: Rect, noise: NDArray | None,
                dst: Frame | None = None) -> Frame:
        """The final pixels of frame rectangle `re` (before brightness): the
        scene over canvas rectangle `rs` (`_source(re)`), lit, blurred,
        (remapped through the lens), rounded, noisy, compressed (without a
        lens or JPEG: into `dst` when given)."""
        patch = self._develop(self._scene(sprites, rs), rs, re, dst)
        self._add_noise(patch, noise, re, len(sprites) <= self._room)
        if self.effects.jpeg_quality:
            patch = fx.jpeg(patch, self.effects.jpeg_quality)
        return patch

    def _gain_at(self, t: float) -> float:
        e = self.effects
        if not e.brightness_amplitude:
            return 1.0
        return float(fx.brightness(t, e.brightness_amplitude, e.brightness_period, self._phase))

    # -- public ---------------------------------------------------------------

    def render(self, poses: Poses, t: float, out: Frame | None = None) -> Frame:
        """The frame (H, W, 3) uint8 BGR for world poses (n, 3) at time t (s).
        Without `out` it is written into an internal buffer that a later call
        overwrites: copy it to keep it."""
        k, offset, base = self._pick()
        gain = self._gain_at(t)
        sprites = self._robot_sprites(np.asarray(poses, float)) + self._occluder_sprites(t)
        jpeg = bool(self.effects.jpeg_quality)
        rects = []
        for paste in self._pastes([s.rect for s in sprites]):
            if paste[0] >= paste[2] or paste[1] >= paste[3]:    # beyond the frame (lens margin)
                continue
            if jpeg:   # whole blocks, plus the 2-px reach of chroma upsampling
                paste = _grow(_align(paste, self.size), 2, self.size)
                enc = _align(_grow(paste, 2, self.size), self.size)
            else:
                enc = paste
            rects.append((paste, enc))
        dirty: list[Rect] | None = None
        if out is None and gain != 1.0:
            out = self._out
        if out is not None and gain != 1.0:
            cv2.convertScaleAbs(base, dst=out, alpha=gain)
        elif out is not None:
            np.copyto(out, base)
        else:   # one buffer per base: restore only what the last frame drawn on it changed
            if k not in self._held:
                self._held[k] = (base.copy(), [])
            out, dirty = self._held[k]
            _restore(out, base, dirty, [paste for paste, _ in rects])
            dirty.clear()
        sources = self._sources([enc for _, enc in rects])
        noise = self._noise_at(offset)
        drawn = [s.rect for s in sprites]
        direct = self.lens is None and not jpeg      # rounded straight into the frame
        for (paste, enc), rs in zip(rects, sources):
            # only the sprites that reach this rectangle (a plain test: n x n of them)
            x0, y0, x1, y1 = rs
            here = [s for s, (a, b, c, d) in zip(sprites, drawn) if a < x1 and x0 < c and b < y1 and y0 < d]
            area = slice(paste[1], paste[3]), slice(paste[0], paste[2])
            # direct: straight into the frame (paste == enc, the developed rectangle)
            patch = self._finish(here, rs, enc, noise, out[area] if direct else None)
            if gain != 1.0:
                cv2.convertScaleAbs(_view(patch, paste, enc[:2]), dst=out[area], alpha=gain)
            elif not direct:
                out[area] = _view(patch, paste, enc[:2])
            if dirty is not None:
                dirty.append(paste)
        return out

    def render_reference(self, poses: Poses, t: float) -> Frame:
        """The same frame through the plain full-frame pipeline (slow; for
        checking `render`).  Draws the same random numbers as `render`."""
        _, offset, _ = self._pick()
        sprites = self._robot_sprites(np.asarray(poses, float)) + self._occluder_sprites(t)
        whole = (0, 0, *self.size)
        return cv2.convertScaleAbs(self._finish(sprites, (0, 0, *self._csize), whole, self._noise_at(offset)),
                                   alpha=self._gain_at(t))

    def labels(self, poses: Poses, t: float = 0.0) -> tuple[NDArray, NDArray, NDArray]:
        """Truth for poses (n, 3) at time t: image centre uv (n, 2) (projection of
        the robot's centre), heading (n,) (of the projected forward direction)
        (of the marks' back-to-front direction) and visible (n,) bool: at least
        three quarters of the marks' image area
        inside the frame and outside the occluders, and the centre in the frame.
        With a lens, uv and heading are the raw (distorted) image's: the lens
        maps the centre, and the heading through its local Jacobian."""
        poses = np.asarray(poses, float)
        n = len(poses)
        uv, w = hg.project_w(self.H, poses[:, :2])
        heading = hg.project_heading(self.H, poses[:, :2], poses[:, 2])
        axis = poses[:, 2]
        if self.markers.heading_offset:     # labels follow the marks: back-to-front direction
            axis = axis - np.radians(self.markers.heading_offset)
            heading = hg.project_heading(self.H, poses[:, :2], axis)
        local = mark_samples(self.markers, _BAR_SAMPLES)                 # (2, q, 2)
        f = np.stack([np.cos(axis), np.sin(axis)], axis=-1)[:, None, None, :]
        left = np.concatenate([-f[..., 1:], f[..., :1]], axis=-1)
        pts = poses[:, None, None, :2] + f * local[None, :, :, :1] + left * local[None, :, :, 1:]
        flat = pts.reshape(-1, 2)
        puv, pw = hg.project_w(self.H, flat)
        weight = np.abs(np.linalg.det(hg.jacobian(self.H, flat)))
        ahead, centre_ahead = pw * self._sign > 0, w * self._sign > 0
        in_ideal = self._in_canvas(puv)
        for x0, y0, x1, y1 in self._occluder_boxes(t):
            ahead &= ~((puv[:, 0] > x0) & (puv[:, 0] < x1) & (puv[:, 1] > y0) & (puv[:, 1] < y1))
        for o in self._turned:
            ahead &= ~fx.occluder_covers(o, t, puv)
        if self.lens is not None:
            with np.errstate(all="ignore"):
                raw = self.lens.distort_poses(np.column_stack([uv, heading]))
                uv, heading = raw[:, :2], raw[:, 2]
                centre_ahead &= self._in_canvas(hg.project(self.H, poses[:, :2]))
                weight = weight * np.abs(ln.jacobian_det(*self._lens_args(), puv))
                puv = self.lens.distort(puv)
        seen = ahead & in_ideal & _in_frame(puv, self.size)
        weight = weight.reshape(n, -1)
        fraction = np.sum(weight * seen.reshape(n, -1), axis=1) / np.sum(weight, axis=1)
        centre_in = centre_ahead & _in_frame(uv, self.size)
        return uv, heading, centre_in & (fraction >= VISIBLE_FRACTION)

    def _in_canvas(self, ideal: NDArray) -> NDArray[np.bool_]:
        """Ideal points whose raw image can be in the frame (all, without a lens)."""
        if self.lens is None:
            return np.ones(len(ideal), bool)
        c = ideal - np.array(self._origin, float)
        return (c[:, 0] >= 0) & (c[:, 0] <= self._csize[0] - 1) & (c[:, 1] >= 0) & (c[:, 1] <= self._csize[1] - 1)


_SPLIT_AREA = 2048      # px: a smaller rectangle is restored whole (one copy, its pixels likely cached)


def _restore(out: Frame, base: Frame, before: list[Rect], now: list[Rect]) -> None:
    """`base` over the rectangles `before` in `out`, less the part of each (of at
    least _SPLIT_AREA px) that the rectangle at its place in `now` covers: this
    frame writes all of those anew (in the usual frame each is the same robot's,
    a few pixels on), so the cold base is read over thin strips only."""
    for j, r in enumerate(before):
        split = j < len(now) and (r[2] - r[0]) * (r[3] - r[1]) >= _SPLIT_AREA
        for x0, y0, x1, y1 in _minus(r, now[j]) if split else (r,):
            out[y0:y1, x0:x1] = base[y0:y1, x0:x1]


def _minus(a: Rect, b: Rect) -> list[Rect]:
    """Rectangle `a` less rectangle `b`: up to four rectangles (`a` when they do not meet)."""
    ax0, ay0, ax1, ay1 = a
    bx0, by0, bx1, by1 = b
    if bx0 >= ax1 or ax0 >= bx1 or by0 >= ay1 or ay0 >= by1:
        return [a]
    rows = max(ay0, by0), min(ay1, by1)
    parts = [(ax0, ay0, ax1, by0)] if by0 > ay0 else []
    if by1 < ay1:
        parts.append((ax0, by1, ax1, ay1))
    if bx0 > ax0:
        parts.append((ax0, rows[0], bx0, rows[1]))
    if bx1 < ax1:
        parts.append((bx1, rows[0], ax1, rows[1]))
    return parts


_EDGE = np.linspace(0.0, 1.0, 9)     # samples along each rectangle edge for `_edge_bounds`


def _edge_bounds(m: NDArray, rects: list[Rect]) -> tuple[NDArray, NDArray]:
    """Lowest and highest values (k, 2) of the map m (h, w, 2) over samples of
    the edges of each of k rectangles (x0, y0, x1, y1 exclusive)."""
    if not rects:
        return np.zeros((0, 2)), np.zeros((0, 2))
    r = np.array(rects)
    x0, y0, x1, y1 = r[:, :1], r[:, 1:2], r[:, 2:3] - 1, r[:, 3:] - 1
    xs = np.rint(x0 + _EDGE * (x1 - x0)).astype(np.intp)
    ys = np.rint(y0 + _EDGE * (y1 - y0)).astype(np.intp)
    ones = np.ones_like(xs)
    X = np.concatenate([xs, xs, x0 * ones, x1 * ones], axis=1)
    Y = np.concatenate([y0 * ones, y1 * ones, ys, ys], axis=1)
    v = m[Y, X]
    return v.min(axis=1), v.max(axis=1)


def _turned_box(o, t: float) -> tuple[float, float, float, float] | None:
    """The bounding box (ideal pixels) of a turned occluder at time t, or None when it is not on."""
    c = fx.occluder_centre(o, t)
    if c is None:
        return None
    a = np.radians(o.angle)
    hx = abs(np.cos(a)) * o.size[0] / 2 + abs(np.sin(a)) * o.size[1] / 2
    hy = abs(np.sin(a)) * o.size[0] / 2 + abs(np.cos(a)) * o.size[1] / 2
    return c[0] - hx, c[1] - hy, c[0] + hx, c[1] + hy


def _in_frame(uv: NDArray, size: tuple[int, int]) -> NDArray[np.bool_]:
    W, H = size
    return (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
