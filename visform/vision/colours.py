"""Marker colours and the one-pass colour classifier.

Every marker colour is a class. A pixel belongs to class k when, in normalised
chromaticity ``c / (R + G + B)`` (unchanged by brightness, so robust to lighting
ramps, vignetting and exposure changes), it is nearer to class k's centre than to
every other class and to the grey point, within `radius`, and its brightest
channel reaches `min_value` (dark body, shadows and grey floor are class 0).
Classes of nearly one chromaticity (a dark red and an orange) are told apart
by brightness: such a pixel takes the one whose brightest channel is nearest
its own, as a ratio.
A pale class (its centre within `radius` of grey: a disc of that radius would
hold grey itself and half the hues) is a cone instead: a pixel whose
chromaticity offset from grey points within `hue_deg` of the class's offset,
is at least `pale` times as long (and PALE_FLOOR) and at most its length plus
half the `radius`, belongs to it unless it is nearer another class or a background
colour -- so a pale yellow or light cyan mark, read paler still at the field's
edge, is told from white and grey by its direction, not by its saturation
alone, while white lines and grey poles (offsets below PALE_FLOOR) and
things more saturated than the mark (a brown pole beside pale yellow, 28 deg
from its hue) stay no class. The cone is wide (45 deg): a pale mark's rim,
mixed with a touching mark of another hue, keeps its own class, which keeps
its centroid in place.
The rule is evaluated once per quantised colour into a lookup table (5 bits per
channel: 32 KB, cache-resident; RoboCup's SSL-Vision uses the same scheme), so
classifying a pixel is one table read whatever the number of classes; the read
goes through the pixel's BGR565 code (one OpenCV conversion), which names the
same cell.

Light whose colour changes across the field (warmer on one side, whiter and
dimmer at an edge) shifts every chromaticity there; :func:`estimate_light`
measures that shift on the floor (a smooth, robust fit of the floor's colour
over the frame, relative to its mean) and :class:`LightField` divides it out of
the pixels before their lookup, so one table serves the whole field and the
table is never rebuilt.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.common.errors import InputError
from visform.common.tables import Table, check_rgb
from visform.common.types import BGRArray, Lut

RGB = tuple[int, int, int]

BITS = 5
CLUTTER = 255                  # lookup value of bright colours of no class (see ColourClasses.lut)
CLUTTER_CHROMA = 0.08          # ... farther than this from grey and the background in chromaticity
CLUTTER_VALUE = 60             # ... brightest channel at least this and twice min_value
TWIN_CHROMA = 0.5             # classes this fraction of `radius` apart in chromaticity ...
TWIN_RATIO = 1.4              # ... and this ratio apart in brightness are told apart by brightness
PALE_FLOOR = 0.03             # a pale reach never comes nearer grey than this (white lines, poles)
_SHIFT = 8 - BITS


@dataclass(frozen=True)
class MarkerColours:
    """One robot's marker: its id and the RGB colours of its front and back bars."""

    id: int
    front: RGB
    back: RGB


def robots_from_json(value: Any, where: str) -> tuple[MarkerColours, ...]:
    """Validate a ``robots`` list (``[{"id", "front", "back"}, ...]``) as found in a
    dataset's meta.json or a --markers file; `where` names it in messages."""
    if not isinstance(value, list) or not value:
        raise InputError(f"{where}: expected a non-empty list of robots")
    robots, ids, pairs = [], set(), set()
    for i, r in enumerate(value):
        name = f"{where}[{i}]"
        if not isinstance(r, dict):
            raise InputError(f"{name}: expected an object with id, front, back")
        for key in ("id", "front", "back"):
            if key not in r:
                raise InputError(f"{name}.{key}: missing")
        rid = r["id"]
        if isinstance(rid, bool) or not isinstance(rid, int):
            raise InputError(f"{name}.id: expected an integer, got {rid!r}")
        if rid in ids:
            raise InputError(f"{name}.id: duplicate robot id {rid}")
        front, back = check_rgb(r["front"], f"{name}.front"), check_rgb(r["back"], f"{name}.back")
        if front == back:
            raise InputError(f"{name}: front and back colours are equal, the heading would be ambiguous")
        if (front, back) in pairs:
            raise InputError(f"{name}: (front, back) colours {front}, {back} repeat another robot's")
        ids.add(rid)
        pairs.add((front, back))
        robots.append(MarkerColours(rid, front, back))
    return tuple(robots)


def chromaticity(rgb: NDArray) -> NDArray[np.float64]:
    """(..., 3) colours to (..., 3) normalised chromaticity (sum 1; grey for black)."""
    rgb = np.asarray(rgb, dtype=float)
    s = rgb.sum(axis=-1, keepdims=True)
    return np.where(s > 0, rgb / np.maximum(s, 1e-9), 1.0 / 3.0)


@dataclass(frozen=True)
class ColourClasses:
    """Colour classes: `rgb` (K, 3) class centres (nominal marker colours, or
    colours learned by calibration), a chromaticity `radius` and a `min_value`;
    `nominal` names the marker colour each class stands for (default: `rgb`);
    `background` colours (e.g. the floor under the rig's light, learned by
    calibration) compete as "no class", like the grey point. A pale class
    (within `radius` of grey) is a cone of hues instead (see the module
    docstring): offsets from grey within `hue_deg` of its own, at least `pale`
    times as long.

    In a calibration file (`visform calibrate colours` writes it)::

        [colours]
        classes = [[231, 52, 47], [240, 209, 60]]   # learned centres, RGB
        nominal = [[220, 40, 40], [235, 215, 40]]   # the marker colours they are
        background = [[170, 150, 120]]              # optional
        radius = 0.16
        min_value = 60
        hue_deg = 45.0                              # optional: a pale class's hue tolerance, degrees
        pale = 0.35                                 # optional: ... and its least saturation, a fraction

        [colours.fit]      # optional, informational (how the classes were fitted)
    """

    rgb: tuple[RGB, ...]
    radius: float = 0.16
    min_value: int = 60
    nominal: tuple[RGB, ...] | None = None
    background: tuple[RGB, ...] = ()
    hue_deg: float = 45.0
    pale: float = 0.35

    @classmethod
    def from_table(cls, t: Table) -> "ColourClasses":
        raw = t.raw("classes")
        if not isinstance(raw, list) or not raw:
            raise InputError(f"{t.where}.classes: expected a non-empty list of RGB triples")
        rgb = tuple(check_rgb(c, f"{t.where}.classes[{i}]") for i, c in enumerate(raw))
        nominal = None
        if t.has("nominal"):
            raw = t.raw("nominal")
            if not isinstance(raw, list) or len(raw) != len(rgb):
                raise InputError(f"{t.where}.nominal: expected {len(rgb)} RGB triples, one per class")
            nominal = tuple(check_rgb(c, f"{t.where}.nominal[{i}]") for i, c in enumerate(raw))
        raw = t.raw("background", [])
        if not isinstance(raw, list):
            raise InputError(f"{t.where}.background: expected a list of RGB triples")
        background = tuple(check_rgb(c, f"{t.where}.background[{i}]") for i, c in enumerate(raw))
        if t.has("fit"):
            t.table("fit")          # informational: not read
        spec = cls(rgb, t.float("radius", 0.16, positive=True, high=1.0),
                   t.int("min_value", 60, low=0, high=255), nominal, background,
                   t.float("hue_deg", 45.0, nonnegative=True, high=90.0),
                   t.float("pale", 0.35, positive=True, high=1.0))
        t.done()
        return spec

    def to_table(self) -> dict:
        """The ``[colours]`` table that :meth:`from_table` reads back."""
        table = {"classes": [list(c) for c in self.rgb]}
        if self.nominal is not None:
            table["nominal"] = [list(c) for c in self.nominal]
        if self.background:
            table["background"] = [list(c) for c in self.background]
        table["radius"] = float(self.radius)
        table["min_value"] = int(self.min_value)
        table["hue_deg"] = float(self.hue_deg)
        table["pale"] = float(self.pale)
        return table

    @classmethod
    def from_robots(cls, robots: Sequence[MarkerColours]) -> "ColourClasses":
        """The distinct marker colours of `robots`, in order of first use."""
        seen: list[RGB] = []
        for r in robots:
            for c in (tuple(r.front), tuple(r.back)):
                if c not in seen:
                    seen.append(c)
        return cls(tuple(seen))

    def index(self, rgb: Sequence[int]) -> int:
        """Class number (1-based, as the lookup table gives it) of an RGB colour."""
        key = tuple(int(c) for c in rgb)
        names = self.nominal if self.nominal is not None else self.rgb
        if key not in names:
            raise InputError(f"marker colour {key} has no colour class (classes stand for {list(names)})")
        return names.index(key) + 1

    def lut(self, clutter: bool = False) -> Lut:
        """The lookup table of class numbers over all quantised BGR colours;
        with `clutter`, bright colours of no class that lie away from grey and
        from the background (another team's tag, a ball) are CLUTTER."""
        return _lut(self, clutter)

    def _build_lut(self, clutter: bool = False) -> Lut:
        q = np.arange(1 << BITS, dtype=float) * (1 << _SHIFT) + ((1 << _SHIFT) - 1) / 2.0
        b, g, r = np.meshgrid(q, q, q, indexing="ij")
        cells = np.stack([r.ravel(), g.ravel(), b.ravel()], axis=1)       # RGB of each cell
        chroma = chromaticity(cells)
        centres = np.vstack([chromaticity(np.array(self.rgb)), np.full((1, 3), 1.0 / 3.0),
                             chromaticity(np.array(self.background, float).reshape(-1, 3))])
        d = np.linalg.norm(chroma[:, None, :] - centres[None, :, :], axis=2)   # (cells, K+1)
        nearest = d.argmin(axis=1)
        k = len(self.rgb)
        saturated = np.append(~self._pale_classes(), np.zeros(d.shape[1] - k, bool))   # by centre
        ok = saturated[nearest] & (d[np.arange(len(d)), nearest] <= self.radius)
        nearest = self._by_brightness(nearest, ok, cells)
        pale, hue = self._pale_cone(chroma, d)
        nearest = np.where(pale, hue, nearest)
        ok = (ok | pale) & (cells.max(axis=1) >= self.min_value)
        table = np.where(ok, nearest + 1, 0).astype(np.uint8)
        if clutter:
            bright = cells.max(axis=1) >= max(2 * self.min_value, CLUTTER_VALUE)   # not dark noise
            plain = d[:, len(self.rgb):].min(axis=1) <= CLUTTER_CHROMA      # near grey or the background
            table[~ok & bright & ~plain] = CLUTTER
        return table

    def _by_brightness(self, nearest: NDArray[np.intp], ok: NDArray[np.bool_], cells: NDArray) -> NDArray[np.intp]:
        """Classes of nearly one chromaticity (centres within TWIN_CHROMA x `radius`)
        whose brightest channels differ by TWIN_RATIO or more (a dark red and an
        orange, a dark and a light green) differ in brightness alone: a
        classified cell (`ok`) nearest one of them goes to the one whose
        brightest channel is nearest its own in log (a ratio: a dimmer or
        brighter part of the field moves both alike)."""
        k = len(self.rgb)
        rgb = np.array(self.rgb, float)
        c = chromaticity(rgb)
        level = np.log(np.maximum(rgb.max(axis=1), 1.0))
        twins = ((np.linalg.norm(c[:, None] - c[None], axis=2) < TWIN_CHROMA * self.radius)
                 & (np.abs(level[:, None] - level[None]) >= np.log(TWIN_RATIO)))
        if not twins.any():
            return nearest
        twins |= np.eye(k, dtype=bool)                                           # (K, K), each its own twin
        cells_of_twins = np.flatnonzero(ok & (np.count_nonzero(twins, axis=1) > 1)[np.minimum(nearest, k - 1)])
        gap = np.where(twins[nearest[cells_of_twins]],
                       np.abs(np.log(np.maximum(cells[cells_of_twins].max(axis=1), 1.0))[:, None] - level), np.inf)
        nearest = nearest.copy()
        nearest[cells_of_twins] = gap.argmin(axis=1)
        return nearest

    def _pale_classes(self) -> NDArray[np.bool_]:
        """(K,) which classes are pale: their centre within `radius` of grey."""
        own = chromaticity(np.array(self.rgb, float)) - 1.0 / 3.0
        return np.linalg.norm(own, axis=1) < self.radius

    def _pale_cone(self, chroma: NDArray, d: NDArray) -> tuple[NDArray[np.bool_], NDArray[np.intp]]:
        """Which cells (m,) of chromaticity `chroma` belong to a pale class, and
        that class (0-based) for each: the cell's offset from grey lies within
        hue_deg of the class's offset, is at least pale x (and PALE_FLOOR) and at
        most its length + radius long, and the cell is nearer that class than
        every other class and background (`d`: (m, K + 1 + backgrounds)
        distances to the class centres, grey and the backgrounds)."""
        k = len(self.rgb)
        offsets = chroma - 1.0 / 3.0
        own = chromaticity(np.array(self.rgb, float)) - 1.0 / 3.0                  # (K, 3)
        length = np.linalg.norm(own, axis=1)
        sat = np.linalg.norm(offsets, axis=1)
        cos = (offsets @ own.T) / np.maximum(sat[:, None] * length[None], 1e-12)      # (m, K)
        cos[:, ~self._pale_classes()] = -np.inf
        best = cos.argmax(axis=1)                                                  # the pale class of nearest hue
        rows = np.arange(len(chroma))
        others = d.copy()
        others[rows, best] = np.inf
        others[:, k] = np.inf                                                      # grey does not compete
        cone = ((cos[rows, best] >= np.cos(np.radians(self.hue_deg)))
                & (sat >= np.maximum(self.pale * length[best], PALE_FLOOR))
                & (sat <= length[best] + self.radius / 2)
                & (d[rows, best] < others.min(axis=1)))
        return cone, best

    def directions(self) -> NDArray[np.float64]:
        """(K + 1, 3) unit BGR directions, one per class number (row 0 unused): the
        class colour minus its grey part, so grey floor and dark body project to
        about zero and a bar/body mixed pixel projects in proportion to its
        coverage (the weights of the sub-pixel centroid)."""
        bgr = np.array(self.rgb, dtype=float)[:, ::-1]
        chroma = bgr - bgr.mean(axis=1, keepdims=True)
        d = np.where(np.linalg.norm(chroma, axis=1, keepdims=True) > 20.0, chroma, bgr)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        return np.vstack([np.zeros((1, 3)), d])


@functools.lru_cache(maxsize=32)
def _lut(classes: ColourClasses, clutter: bool) -> Lut:
    table = classes._build_lut(clutter)
    table.flags.writeable = False
    return table


# A lookup table's cell of a pixel is b5 << 10 | g5 << 5 | r5 (each channel's top 5 bits).
# OpenCV's BGR565 code of the pixel (one SIMD pass: blue's top 5 bits lowest, then green's
# top 6, red's top 5) names the same cell: g5 is the top 5 of its 6 green bits
_CODE = np.arange(1 << 16)
_CELL_OF_565 = (((_CODE & 31) << 10) | (((_CODE >> 6) & 31) << 5) | (_CODE >> 11)).astype(np.intp)
_BY_565: dict[int, tuple[Lut, Lut]] = {}


def _lut565(lut: Lut) -> Lut:
    """`lut` indexed by BGR565 codes (64 KB); kept for read-only tables (those of
    :meth:`ColourClasses.lut`), made anew for a writable one."""
    if lut.flags.writeable:
        return lut.take(_CELL_OF_565)
    hit = _BY_565.get(id(lut))
    if hit is None or hit[0] is not lut:
        if len(_BY_565) >= 64:
            _BY_565.clear()
        hit = _BY_565[id(lut)] = (lut, lut.take(_CELL_OF_565))
    return hit[1]


def classify(pixels: BGRArray, lut: Lut) -> NDArray[np.uint8]:
    """Class number of every pixel of (..., 3) BGR uint8 `pixels`, looked up by
    its BGR565 code (``cv2.cvtColor``): two passes over the pixels. Short rows
    (patches) of contiguous pixels go to OpenCV as one long row: its cost per
    row would outweigh the pixels'."""
    if pixels.ndim >= 3 and pixels.shape[-2] < 256 and pixels.flags.c_contiguous:
        image = pixels.reshape(1, -1, 3)
    else:
        image = pixels.reshape(-1, pixels.shape[-2] if pixels.ndim >= 3 else 1, 3)
    code = cv2.cvtColor(image, cv2.COLOR_BGR2BGR565).view(np.uint16)
    # every code names a cell of the 2^16 table: "wrap" changes nothing, but reads faster than "raise"
    return _lut565(lut).take(code, mode="wrap").reshape(pixels.shape[:-1])


LIGHT_BLOCKS = (32, 18)    # the frame averaged into this many blocks (across, down) to measure the floor
LIGHT_SAMPLES = 5          # ... each the mean of n x n pixels spread evenly over it
LIGHT_DARK = 20.0          # blocks whose brightest channel is below this say nothing of the light's colour
LIGHT_LEVELS = 0.7         # the floor's blocks: log brightness within this of the median block's
LIGHT_EVEN = 0.02          # a correction below this (|log gain|) everywhere: the light is even, none applied
LIGHT_MAX = 0.3            # corrections are clipped to this |log gain| per channel
_TERMS = 6                 # the fit: 1, x, y, x^2, xy, y^2 over the frame


@dataclass(frozen=True, eq=False)
class LightField:
    """The light's colour across a frame relative to its mean, as a smooth
    per-channel gain: `coef` (6, 3) quadratic-surface coefficients of the log
    BGR gain that takes a pixel's colour to the one it would have under the
    frame's mean light (the three channels' logs sum to 0: brightness is left
    alone, only the chromaticity is corrected) over a `size` (w, h) frame."""

    coef: NDArray[np.float64]
    size: tuple[int, int]

    def log_gain(self, uv: NDArray) -> NDArray[np.float64]:
        """(m, 3) log BGR gains at pixel positions `uv` (m, 2)."""
        return np.clip(_terms(np.asarray(uv, float), self.size) @ self.coef, -LIGHT_MAX, LIGHT_MAX)

    def correct_patches(self, patches: BGRArray, centres: NDArray) -> BGRArray:
        """`patches` (b, h, w, 3) corrected by the gain at their `centres` (b, 2)
        (a patch is small: the light is even over it); patches where the
        correction is below the estimate's own precision (LIGHT_EVEN / 2) are
        left as they are."""
        grid = _light_grid(self)                        # (rows, cols, 3): B, G, R gains
        cell = np.rint(np.asarray(centres) / _GRID_PX).astype(np.intp)
        at = grid[np.clip(cell[:, 1], 0, grid.shape[0] - 1), np.clip(cell[:, 0], 0, grid.shape[1] - 1)]
        need = np.abs(at - 1.0).max(axis=1) >= LIGHT_EVEN / 2
        if not need.any():
            return patches
        some = not need.all()
        part = patches[need] if some else patches
        out = part.astype(np.float32)
        out *= at[need, None, None, :]
        out = np.clip(out, 0.0, 255.0, out=out).astype(np.uint8)
        if not some:
            return out
        full = patches.copy()
        full[need] = out
        return full

    def correct(self, image: BGRArray, stride: int) -> BGRArray:
        """A whole frame, or one decimated by `stride` (its pixel (i, j) is the
        frame's (i s, j s)), corrected pixel by pixel (one OpenCV multiply by a
        fixed-point gain image kept per size)."""
        return cv2.multiply(image, _gain_image(self, image.shape[1], image.shape[0], stride), scale=1.0 / 128)


_GRID_PX = 16                  # the spacing of the light's table for patches


@functools.lru_cache(maxsize=8)
def _light_grid(light: LightField) -> NDArray[np.float32]:
    """The gains on a grid _GRID_PX apart over the frame (rows, cols, 3): what
    a patch reads at its centre's nearest grid point."""
    w, h = light.size
    u, v = np.meshgrid(np.arange(0, w + _GRID_PX, _GRID_PX, dtype=float),
                       np.arange(0, h + _GRID_PX, _GRID_PX, dtype=float))
    uv = np.column_stack([u.ravel(), v.ravel()])
    return np.exp(light.log_gain(uv)).reshape(u.shape + (3,)).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _gain_image(light: LightField, w: int, h: int, stride: int) -> BGRArray:
    """The fixed-point gains (x 128) of a (h, w) image decimated by `stride`:
    the smooth surface evaluated on a grid 16 px apart and resized up."""
    cw, ch = -(-w // 16) + 1, -(-h // 16) + 1
    u, v = np.meshgrid(np.linspace(0, (w - 1) * stride, cw), np.linspace(0, (h - 1) * stride, ch))
    g = np.exp(light.log_gain(np.column_stack([u.ravel(), v.ravel()]))).reshape(ch, cw, 3)
    coarse = np.clip(np.rint(g * 128), 0, 255).astype(np.uint8)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)


def _terms(uv: NDArray, size: tuple[int, int]) -> NDArray[np.float64]:
    x = uv[:, 0] / max(size[0] - 1, 1) - 0.5
    y = uv[:, 1] / max(size[1] - 1, 1) - 0.5
    return np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])


def _fit(terms: NDArray, values: NDArray, use: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Least-squares coefficients of `values` (m, 3) on `terms` (m, 6) over the
    rows `use` (normal equations: 6 unknowns, well conditioned on [-0.5, 0.5])."""
    t = terms[use]
    return np.linalg.solve(t.T @ t, t.T @ values[use])


def estimate_light(frame: BGRArray) -> LightField | None:
    """The light's colour across `frame` (BGR), measured on the floor: the frame
    averaged into LIGHT_BLOCKS blocks (LIGHT_SAMPLES^2 pixels evenly spread
    over each, not a pass over the whole frame), each block's colour as log
    chromaticity (log BGR minus their mean), those of the commonest surface
    kept (bright enough, within a factor 2 of the median block's brightness and
    LIGHT_MAX of its log chromaticity: not a rail or the floor around the
    field), a quadratic surface fitted to them per channel by least squares,
    twice dropping blocks more than 3 robust deviations off (robots, lines,
    balls, clutter). The correction divides the surface out relative to its
    mean over the frame. None when the light is even (90 % of the floor blocks
    within LIGHT_EVEN of its median colour, or no correction reaching it), when
    under a third of the blocks are floor, or when the surface explains the
    floor poorly (a patterned floor, not the light: the inliers' spread exceeds
    a third of the surface's range)."""
    h, w = frame.shape[:2]
    bw, bh = LIGHT_BLOCKS
    n = LIGHT_SAMPLES
    if w < bw * n or h < bh * n:
        return None                                                      # a frame too small to tell
    grid = cv2.resize(frame, (bw * n, bh * n), interpolation=cv2.INTER_NEAREST)   # n x n pixels a block
    blocks = cv2.resize(grid.astype(np.float32), (bw, bh), interpolation=cv2.INTER_AREA).reshape(-1, 3)
    blocks = blocks.astype(float)
    v, u = np.divmod(np.arange(bw * bh), bw)
    uv = np.column_stack([(u + 0.5) * w / bw - 0.5, (v + 0.5) * h / bh - 0.5])
    terms = _terms(uv, (w, h))
    use = blocks.max(axis=1) >= LIGHT_DARK
    if np.count_nonzero(use) < len(use) / 3:
        return None
    logs = np.log(np.maximum(blocks, 1.0))
    level = logs.mean(axis=1)
    coef = _chroma(logs, level, use, terms)
    return None if coef is None else LightField(coef, (w, h))


def _chroma(logs: NDArray, level: NDArray, use: NDArray[np.bool_], terms: NDArray) -> NDArray[np.float64] | None:
    """The chroma gain's surface coefficients (6, 3), or None when the light's
    colour is even (see :func:`estimate_light`)."""
    use = use & (np.abs(level - np.median(level[use])) <= LIGHT_LEVELS)   # the floor: the commonest surface
    if np.count_nonzero(use) < len(use) / 3:
        return None
    chroma = logs - level[:, None]
    off = np.abs(chroma - np.median(chroma[use], axis=0)).max(axis=1)
    use &= off <= LIGHT_MAX                                              # ... and colour
    kept = np.count_nonzero(use)
    if kept < len(use) / 3 or np.count_nonzero(use & (off >= LIGHT_EVEN)) < kept / 10:
        return None                                                      # (the usual frame: even light)
    for _ in range(2):
        coef = _fit(terms, chroma, use)
        resid = np.abs(chroma - terms @ coef).max(axis=1)
        keep = use & (resid <= 3.0 * (1.4826 * float(np.median(resid[use])) + 1e-3))
        if np.count_nonzero(keep) < _TERMS * 3:
            return None
        use = keep
    coef = _fit(terms, chroma, use)
    full = terms @ coef
    mean = full.mean(axis=0)
    coef = -coef
    coef[0] += mean                                     # the gain is 1 at the frame's mean light
    correction = full - mean
    size = float(np.abs(correction).max())
    spread = 1.4826 * float(np.median(np.abs(chroma - full).max(axis=1)[use]))
    span = float((correction.max(axis=0) - correction.min(axis=0)).max())
    if size < LIGHT_EVEN or spread > span / 3:
        return None
    return coef
