"""The robot tracker: colour classes -> mark blobs -> mark pairs -> pose.

Each robot carries a front and a back colour mark of one marker model
(`visform.common.specs.MarkerGeometry`): bars on a dark body (the default,
described step by step below), dots (discs, touching or apart) or halves (a
tag split in two). For dots and halves, the steps differ where the model
does: marks of different classes never merge (blobs are labelled per class)
and pixels of another class are left out of a mark's centroid, so touching
marks stay apart; there is no dark-body test, its place taken by an
isolation test (few other coloured pixels -- another class, or CLUTTER, a
bright colour of no class -- in a robot-sized square around the pair: another
design's multi-colour tag, a ball or a rail fails it; long thin parts of
them, a pole, a line or a cable touching the tag, do not count); acquisition checks
blob size against the expected marks (learned, or the model's sizes in px),
roundness for discs and the model's front/back area ratio; a partly hidden
disc is kept while it is mostly seen, not rebuilt. The reported heading is
the robot's forward direction: the back-to-front direction turned by the
model's heading offset. An optional region of interest bounds the search and the
detections. When the light's colour varies across the field, the search
measures it on the floor (`colours.estimate_light`, every light_every frames)
and every lookup, tracked or not, sees the pixels with it divided out. Per frame:

1. **Tracked robots** (found in the previous frame): one small patch per bar
   around its predicted position (constant velocity and turn rate), all
   patches classified with one lookup and labelled with one
   connected-components call; per patch the blob nearest the prediction with
   a plausible area is the bar. The pair must keep the robot's learned bar
   spacing, turn by no more than a gate since the last frame, and have a body
   darker than its bars between them. Cost grows with robots, not pixels.
2. **Lost robots** (never seen, hidden, out of frame, or failing a gate): a
   full-frame search on a decimated frame (stride from the learned bar width)
   proposes bar pairs -- blobs of the robot's two colours with a filled,
   bar-like shape, similar areas, a spacing matching the learned ratio of
   spacing to bar size, bars parallel and across the joining line, and a dark
   body between -- assigned uniquely (each blob serves one robot, cheapest
   first) and then measured with the patches of step 1 at full resolution.
3. **Sub-pixel pose**: each bar's centroid weighs the pixels of its blob
   (grown by one pixel) by their colour's projection on the class direction,
   i.e. by how much of the pixel the bar covers; the centre is the midpoint of
   the two centroids and the heading the angle of the back-to-front vector
   (halves: the mean of that and the direction across the halves' long axes).
   Those weights see only the decoded chroma, which 4:2:0 video (H.264,
   HEVC, MPEG-4) can carry displaced from luma by a constant siting offset
   (+0.5 px across for a left-sited H.264 camera); the tracker measures it
   from the marks with luma contrast and takes it off every centroid
   (`visform.vision.chroma`; `chroma_shift`, zero until significant).
4. **Partial markers**: a bar cut by the frame's edge is completed from its
   partner (the partner's weight image, shifted until its visible part has the
   measured centroid); a bar partly hidden by something in the scene (its area
   well under the learned one) is rebuilt from its partner's long axis and the
   learned spacing, and so is a touching mark (no dark body) grown well over
   its learned area while its partner is not: it has merged with a touching
   robot's mark of its colour; a robot whose two bars are both mostly hidden
   is not reported. Nothing is learned from partial markers.

Blobs that are not part of a valid pair are never reported, so distractors and
fully hidden robots give no detection; two robots claiming the same blob both
drop to the full-frame search, which assigns blobs uniquely.

Reversed twins -- two robots whose colours are each other's reversed (front A
back B, and front B back A) -- look alike up to 180 degrees in any one frame.
Tracking keeps them apart by heading continuity, but a first sighting is a
guess. Robots mostly drive forwards, so the guess is checked against motion:
a twin that has travelled backwards (along its assumed heading) by half its
bar spacing since it was acquired is taken to be the other twin, turned round
(both swap when both are seen). Until then a wrong guess is reported as it
is; avoid reversed twins in marker sets where that matters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.common.angles import wrap_angle as wrap
from visform.common.specs import MarkerGeometry
from visform.common.types import Bars, Frame, Mask, Points, Vector
from visform.vision import blobs as bl
from visform.vision.chroma import ChromaShift, LumaPatches
from visform.vision.colours import CLUTTER, ColourClasses, LightField, MarkerColours, classify, estimate_light


_FRONT_BACK = np.array([1.0, -1.0])[None, :, None]   # (1, 2, 1): +half for the front bar, -half the back
_RIM = np.ones((5, 5), np.uint8)                       # two pixels around a mark
_GRID = np.stack(np.meshgrid(np.linspace(-1, 1, 12), np.linspace(-1, 1, 12)), -1).reshape(-1, 2)  # box samples


def spacing_ratio(m: MarkerGeometry) -> float:
    """The model's mark spacing over the square root of its marks' mean area
    (scale-free: the same in metres and pixels)."""
    f, b = m.marks
    return m.mark_spacing / float(np.sqrt((f.area + b.area) / 2))


@dataclass(frozen=True)
class Detections:
    """One frame's measurements, in robot order; NaN where not detected."""

    detected: Mask      # (n,)
    uv: Points          # (n, 2) robot centre, px (midpoint of the bar centroids)
    heading: Vector     # (n,) image heading of the back-to-front vector, rad


@dataclass(frozen=True)
class TrackerParams:
    """Gates of the tracker (fractions, px and degrees)."""

    margin_px: float = 4.0            # prediction slack around each bar, plus the last motion
    spacing_tol: float = 0.3          # tracked: |log(spacing / learned)| at most log(1 + tol)
    area_lo: float = 0.3              # tracked bar area at least this fraction of the learned one
    area_hi: float = 2.5              # ... and at most this multiple
    turn_gate_deg: float = 30.0       # tracked: heading change over one frame, plus the last turn
    body_dark: float = 0.5            # body brightest channel below this fraction of the bars'
    min_area_px: float = 6.0          # smallest bar a first acquisition accepts
    ratio_tol_prior: float = 2.0      # acquisition before learning: spacing ratio within prior x/÷ this
    ratio_tol: float = 1.35           # acquisition after learning: within the learned ratio x/÷ this
    bar_area_ratio: float = 2.2       # acquisition: the two bars' areas within this factor
    whole_fraction: float = 0.85      # a bar with less of its learned area is partly hidden
    merged_fraction: float = 1.1      # marks without a dark body: one with more than this multiple of its learned
                                      # area (and 1.1 x its partner's fraction) has merged with something of its
                                      # colour (a touching robot's mark): rebuilt from its partner too
    hidden_fraction: float = 0.7      # both bars below this fraction of their learned area: not reported
    edge_fraction: float = 0.3        # a bar cut by the frame edge keeps this much of its partner's area
    learn_rate: float = 0.3           # EMA weight of a new measurement of spacing, area, extent
    # models other than bars (no dark body between the marks to check):
    size_lo: float = 0.35             # acquisition: a mark's area at least this fraction of the expected
    size_hi: float = 2.0              # ... and at most this multiple (expected: learned, else the model in px)
    mark_area_tol: float = 1.8        # front / back area within the model's ratio x/÷ this
    round_axis: float = 2.5           # a disc's larger second moment at most this multiple of the smaller
    clutter_fraction: float = 0.3     # other coloured pixels around a pair, at most this fraction of its area
    body_gap_px: float = 3.0          # bars: a body gap narrower than this (px) is not checked for darkness
    chroma_siting: bool = True        # measure the video's chroma siting offset and take it off the centroids
    thin_width: float = 0.6           # ... not counting long thin things (a pole, a line, a cable): at most this
    thin_length: float = 3.0          # fraction of the marks' narrower side wide and this many widths long
    heading_from_axes: bool = True    # halves: the heading from the two halves' long axes (see _turn_to_axes)
    light_every: int = 30             # frames between measurements of the light across the floor (0: never)


class Tracker:
    """Tracks robots by their two colour bars; see the module docstring."""

    def __init__(self, robots: Sequence[MarkerColours], frame_size: tuple[int, int],
                 colour_classes: ColourClasses | None = None, params: TrackerParams = TrackerParams(),
                 marker: MarkerGeometry | None = None, px_per_unit: float | None = None,
                 roi: NDArray | None = None, mirrored: bool = False):
        """`marker`: the marker model (default: bars); `px_per_unit`: image
        pixels per unit of the model's sizes (1 for a model in px), when known,
        so that acquisition knows the marks' sizes before it has seen any;
        `roi`: a polygon (k, 2) px outside which nothing is searched or
        reported; `mirrored`: the image is a mirror view of the floor seen from
        above (a homography with a positive Jacobian determinant), which turns
        the model's heading offset the other way in image angles."""
        if not robots:
            raise ValueError("need at least one robot")
        pairs = [(tuple(r.front), tuple(r.back)) for r in robots]
        if len(set(pairs)) < len(pairs) or any(f == b for f, b in pairs):
            raise ValueError("each robot needs its own (front, back) colour pair, front != back")
        self.robots = tuple(robots)
        self.size = (int(frame_size[0]), int(frame_size[1]))
        self.classes = colour_classes or ColourClasses.from_robots(self.robots)
        self.params = params
        self.marker = marker = marker or MarkerGeometry()
        self.bars = marker.model == "bars"
        gap = 2 * marker.bar_offset - marker.bar_width          # the body seen between the bars
        # bars closer than body_gap_px: blur and half-resolution colour fill the gap, so the pair
        # is judged as touching marks are (isolation), not by a dark body between them
        self.dark_body = self.bars and (px_per_unit is None or gap * float(px_per_unit) >= params.body_gap_px)
        self.lut = self.classes.lut(clutter=not self.dark_body)
        self._ratio = spacing_ratio(marker)
        f, b = marker.marks
        self._log_area = float(np.log(f.area / b.area))
        self._round = f.disc
        self._rebuild = not f.disc and f.across > f.along      # a partly hidden mark rebuilt from its partner
        self._axes = marker.model == "halves" and params.heading_from_axes   # heading from the halves' long axes
        self._footprint = max(marker.footprint) / marker.mark_spacing   # the marks' longer extent / spacing
        narrow = min(2 * m.radius if m.disc else min(m.along, m.across) for m in marker.marks)
        self._thin = params.thin_width * narrow / marker.mark_spacing    # a thin thing's widest / spacing
        # image angles grow clockwise on the screen (v points down): forward is
        # back-to-front minus the model's counterclockwise offset, unless mirrored
        self.image_offset = float(np.radians(marker.heading_offset)) * (1.0 if mirrored else -1.0)
        self.expected = None                                   # px: spacing, front, back area, extent
        if px_per_unit is not None:
            k = float(px_per_unit)
            self.expected = np.array([marker.mark_spacing * k, f.area * k * k, b.area * k * k,
                                      max(f.extent, b.extent) * k])
        self.roi = None
        self._roi_small: dict[int, NDArray[np.uint8]] = {}
        if roi is not None:
            mask = np.zeros((self.size[1], self.size[0]), np.uint8)
            cv2.fillPoly(mask, [np.round(np.asarray(roi, float)).astype(np.int32).reshape(-1, 1, 2)], 1)
            self.roi = mask
        self.dirs = self.classes.directions().astype(np.float32)
        # class numbers in the lookup's own dtype: compared with classified pixels without a wider copy
        self.cls = np.array([[self.classes.index(r.front), self.classes.index(r.back)] for r in self.robots],
                            np.uint8)
        n = self.n = len(self.robots)
        self._bar_dirs = self.dirs[self.cls]                 # (n, 2, 3) each bar's class direction
        # bar slots (2 robot + bar) of one class on different robots: they may claim one blob
        flat = self.cls.ravel()
        slot = np.arange(2 * n)
        self._same = np.stack(np.nonzero((flat[:, None] == flat[None]) & (slot[:, None] // 2 < slot[None] // 2)))
        self.tracked = np.zeros(n, bool)
        self.pose = np.full((n, 3), np.nan)      # last u, v, heading
        self.rate = np.zeros((n, 3))             # change per frame, while tracked
        self.geom = np.full((n, 4), np.nan)      # learned spacing, front area, back area, bar extent (px)
        twin = (flat[0::2][:, None] == flat[1::2][None]) & (flat[1::2][:, None] == flat[0::2][None])
        self._twins = [(int(i), int(k)) for i, k in zip(*np.nonzero(np.triu(twin)))]
        self.travel = np.zeros(n)                # px driven along the heading since acquisition
        self._nan_bars, self._nan_meas = np.full((n, 2, 2), np.nan), np.full((n, 4), np.nan)
        self._log_tol, self._turn_gate = np.log1p(params.spacing_tol), np.radians(params.turn_gate_deg)
        self._short = max(params.whole_fraction, params.hidden_fraction)   # bar area fractions worth a look
        self._buffers: dict[tuple[int, int], bl.PatchBuffers] = {}           # by patch count and size
        self.chroma = ChromaShift(measuring=params.chroma_siting)   # the video's chroma siting offset
        self._touching = marker.touching
        self.light: LightField | None = None     # the light's colour across the floor, when uneven
        self._frames, self._light_at = 0, -params.light_every                # frame count, last measured

    @property
    def chroma_shift(self) -> NDArray[np.float64]:
        """The chroma siting offset (u, v) px taken off every mark centroid
        (zero until measured significantly; see `visform.vision.chroma`)."""
        return self.chroma.shift

    # -- per frame --------------------------------------------------------------------------
    def update(self, frame: Frame, search: Mask | None = None) -> Detections:
        """Measure every robot in one BGR uint8 frame. `search` (n,): the robots
        worth a full-frame search when not tracked (default: all); several
        cameras over one floor leave out those expected in another view."""
        if frame.shape != (self.size[1], self.size[0], 3) or frame.dtype != np.uint8:
            raise ValueError(f"expected a {self.size[0]}x{self.size[1]} BGR uint8 frame, "
                             f"got shape {frame.shape} {frame.dtype}")
        p = self.params
        if p.chroma_siting:
            self.chroma.next_frame()
        self._frames += 1
        # robots seen last frame, with a learned marker geometry (a marker first seen
        # partly hidden or cut by the edge has none yet: it is searched for again)
        ready = self.tracked & np.isfinite(self.geom).all(axis=1)
        everyone = np.count_nonzero(ready) == self.n     # the usual frame: all tracked, rows need no scatter
        if not everyone:
            idx = np.flatnonzero(ready)
            found = np.zeros(self.n, bool)
            bars = self._nan_bars.copy()
            meas = self._nan_meas.copy()
        if everyone or len(idx):
            rows = slice(None) if everyone else idx               # a view of every row, or a copy of some
            rate, g = self.rate[rows], self.geom[rows]
            pred = self.pose[rows] + rate
            half = np.empty((len(pred), 1, 2))
            np.cos(pred[:, 2], out=half[:, 0, 0])
            np.sin(pred[:, 2], out=half[:, 0, 1])
            half_spacing = g[:, 0] / 2
            half *= half_spacing[:, None, None]
            targets = pred[:, None, :2] + half * _FRONT_BACK          # front = centre + half, back = - half
            turn = np.abs(rate[:, 2])
            margin = p.margin_px + float((np.hypot(rate[:, 0], rate[:, 1]) + half_spacing * turn).max())
            ok, b, mm = self._measure(frame, rows, targets, margin, g, self._log_tol,
                                      pred[:, 2], self._turn_gate + 2 * turn, chroma=True)
            if self.roi is not None:
                ok &= self._in_roi((b[:, 0] + b[:, 1]) / 2)
                b[~ok] = np.nan
            if everyone:
                found, bars, meas = ok, b, mm
            else:
                found[idx], bars[idx], meas[idx] = ok, b, mm
            if self._same.shape[1]:
                self._drop_clashes(bars, found)

        if np.count_nonzero(found) < self.n:
            lost = np.flatnonzero(~found if search is None else ~found & search)
            if len(lost):
                self._acquire(frame, lost, found, bars, meas)

        uv = (bars[:, 0] + bars[:, 1]) / 2
        d = bars[:, 0] - bars[:, 1]
        heading = np.arctan2(d[:, 1], d[:, 0])
        self._learn(found, uv, heading, meas, everyone)
        if self._twins:
            self._untwin()
            found = self.tracked.copy()
            uv = np.where(found[:, None], self.pose[:, :2], np.nan)
            heading = np.where(found, self.pose[:, 2], np.nan)
        if self.image_offset:       # the robot's forward direction from the marks' back-to-front one
            heading = wrap(heading + self.image_offset)
        return Detections(found, uv, heading)

    def forget(self, robots: Mask) -> None:
        """Drop the tracks of `robots` (n,): found to be someone else by a
        wider view (another camera's fused track); the next frame searches
        for them again (its learned marker geometry is kept)."""
        self.tracked &= ~np.asarray(robots, bool)

    def _in_roi(self, uv: Points) -> Mask:
        """Which points (m, 2) lie in the region of interest (NaN: none)."""
        h, w = self.roi.shape
        q = np.rint(np.nan_to_num(uv, nan=-1.0)).astype(np.intp)
        inside = (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
        out = np.zeros(len(uv), bool)
        out[inside] = self.roi[q[inside, 1], q[inside, 0]] > 0
        return out

    # -- stages -----------------------------------------------------------------------------
    def _measure(self, frame: Frame, robots: NDArray[np.intp] | slice, targets: Bars, margin: float,
                 geom: NDArray, log_tol: float, heading: Vector, turn_gate: float | Vector,
                 learned: NDArray | None = None, chroma: bool = False) -> tuple[Mask, Bars, NDArray]:
        """Measure `robots` with full-resolution bar patches around `targets`
        (m, 2, 2), given their expected geometry (m, 4) (spacing, bar areas,
        extent), heading and gates: ok (m,), bars (m, 2, 2), geometry (m, 4).
        `learned`: their learned geometry, NaN where there is none, when it is
        not `geom` (tracking: `geom` is, all of it known); `chroma`: measure
        the chroma siting offset on these marks, if this frame samples it
        (the tracked path; acquisition keeps its cost)."""
        p = self.params
        m = len(targets)
        side = min(math.ceil(float(geom[:, 3].max()) + 2 * margin) // 2 * 2 + 1, min(self.size) - 1)
        buf = self._patch_buffers(2 * m, side)
        flat = targets.reshape(-1, 2)
        origins = bl.patch_origins(flat, side, self.size)
        pixels = bl.gather(frame, origins, side)
        cls = self.cls[robots].ravel()
        classes = classify(pixels if self.light is None else self.light.correct_patches(pixels, flat), self.lut)
        np.equal(classes, cls[:, None, None], out=buf.patch_masks)
        found = bl.label(buf.mosaic, side)
        a = geom[:, 1:3].ravel()
        chosen = bl.nearest(found, flat - origins, margin + 1.0, p.area_lo * a - 2.0, p.area_hi * a + 4.0)
        have = chosen >= 0
        seen = np.count_nonzero(have)
        if not seen:
            return np.zeros(m, bool), np.full((m, 2, 2), np.nan), np.full((m, 4), np.nan)
        every = seen == 2 * m                   # the usual frame: a blob in every patch
        c = chosen if every else np.where(have, chosen, 0)
        dirs = self._bar_dirs[robots].reshape(-1, 3)
        ok = np.ones(m, bool) if every else have.reshape(m, 2).all(axis=1)
        if self.dark_body:
            hard = found.centroid[c] + origins
            # the body between the bars: darker than both, and the background level of the weights
            px = _sample(frame, np.concatenate([hard, (hard[0::2] + hard[1::2]) / 2]))
            body = px[2 * m:]
            levels = np.einsum("bc,bc->b", np.repeat(body, 2, axis=0), dirs)
            soft, weights = bl.soft_centroids(found, chosen, pixels, buf, dirs, levels)
            bright = px.max(axis=1)
            ok &= bright[2 * m:] < p.body_dark * bright[:2 * m].reshape(m, 2).min(axis=1)
        else:       # no body to check; grey and dark surroundings weigh ~0; a touching mark's pixels none
            soft, weights = bl.soft_centroids(found, chosen, pixels, buf, dirs, np.zeros(2 * m),
                                              (classes == 0) | buf.patch_masks)
        soft += origins
        area, extent = found.area[c], found.extent(c)
        if not every:
            area[~have] = extent[~have] = np.nan
        area = area.reshape(m, 2)
        edge = bool(np.count_nonzero(origins == 0) or np.count_nonzero(origins == np.subtract(self.size, side)))
        if edge:        # a patch at the frame's edge: bars cut by it
            box = found.box(c) + np.repeat(origins, 2, axis=1)
            cut = (have & ((box[:, 0] <= 0) | (box[:, 2] <= 0) | (box[:, 1] >= self.size[0] - 1)
                           | (box[:, 3] >= self.size[1] - 1))).reshape(m, 2)
            ok &= ~cut.all(axis=1)
            one = np.flatnonzero(cut.any(axis=1) & ok)
            if len(one):    # a bar cut by the frame's edge: complete it from its partner
                b = cut[one].argmax(axis=1)
                pc, pp = 2 * one + b, 2 * one + 1 - b
                soft[pc] = _complete(soft[pc], soft[pp], weights[pp], origins[pp], side, self.size)
                ok[one] &= area[one, b] >= p.edge_fraction * area[one, 1 - b]
        # bars partly hidden (by an occluder, another robot, a hand): against the learned
        # areas, both much smaller -> not reported; one smaller -> rebuilt from its
        # partner's axis and the learned spacing
        if learned is None:
            learned, frac = geom, area / geom[:, 1:3]
        else:
            frac = area / np.where(np.isfinite(learned[:, 1:3]), learned[:, 1:3], area)
        partial = None                          # (m,) robots whose marker is partly seen, if any
        # touching marks (no dark body around them) can merge with a touching robot's mark of their class
        merged = ((frac > p.merged_fraction) & (frac > 1.1 * frac[:, ::-1])
                  if self._rebuild and not self.dark_body else None)
        if np.count_nonzero(frac < self._short) or (merged is not None and merged.any()):
            # some bar smaller than whole, or grown into a touching blob of its colour (the usual frame: none)
            damaged = (frac < p.whole_fraction) & (frac < 0.9 * frac[:, ::-1])
            if merged is not None:
                damaged |= merged
            if edge:
                damaged &= ~cut
            ok &= ~(frac < p.hidden_fraction).all(axis=1)
            partial = damaged.any(axis=1)
            one = np.flatnonzero(partial & ~damaged.all(axis=1) & ok & np.isfinite(learned[:, 0])) \
                if partial.any() else ()
            if len(one) and not self._rebuild:      # a disc has no axis to rebuild it from: kept if mostly seen
                ok[one] &= frac[one].min(axis=1) >= p.hidden_fraction
            elif len(one):
                b = damaged[one].argmax(axis=1)
                pc, pp = 2 * one + b, 2 * one + 1 - b
                across = _axis(weights[pp], side) + np.pi / 2
                normal = np.column_stack([np.cos(across), np.sin(across)])
                sign = np.where(np.einsum("kc,kc->k", soft[pc] - soft[pp], normal) < 0, -1.0, 1.0)
                soft[pc] = soft[pp] + (sign * learned[one, 0])[:, None] * normal
        if edge:
            partial = cut.any(axis=1) if partial is None else partial | cut.any(axis=1)
        bars = soft.reshape(m, 2, 2)
        fb = bars[:, 0] - bars[:, 1]
        spacing = np.hypot(fb[:, 0], fb[:, 1])
        ok &= ((np.abs(np.log(spacing / geom[:, 0])) <= log_tol)
               & (np.abs(wrap(np.arctan2(fb[:, 1], fb[:, 0]) - heading)) <= turn_gate))
        if chroma and self.chroma.sampling:
            whole = ok if partial is None else ok & ~partial
            self._chroma_samples(buf, pixels, soft - origins, np.flatnonzero(np.repeat(whole, 2)),
                                 fb / spacing[:, None], self.rate[robots, :2])
        if self._axes:          # after the chroma samples, which compare the marks' own centroids
            self._turn_to_axes(soft, weights, side, ok if partial is None else ok & ~partial)
        if self.chroma.engaged:
            bars -= self.chroma.shift
        if np.count_nonzero(ok) < m:
            bars[~ok] = np.nan
        geometry = np.concatenate([spacing[:, None], area, extent.reshape(m, 2).max(axis=1)[:, None]], axis=1)
        if partial is not None:
            geometry[partial] = np.nan       # nothing to learn from a partly seen marker
        return ok, bars, geometry

    def _turn_to_axes(self, soft: Points, weights: NDArray, side: int, whole: Mask) -> None:
        """Halves: the pairs `whole` (m,) take as back-to-front direction the
        mean of their centroids' one and the one across their two halves' long
        axes (the axes' mean by doubled angles, turned a quarter), about the same
        midpoint and spacing (`soft` (2m, 2) changed in place). A half's axis
        keeps its direction when 4:2:0 video displaces or blurs its colour, while
        the centroids' difference, over a spacing of about ten pixels, turns by
        0.6 deg with every tenth of a pixel that one half moves against the other;
        the two err from different causes, and their mean did better than either
        on the shipped halves sets.
        A pair whose axes disagree with each other by more than 20 deg, or with
        its centroids by more than 10 deg, keeps its centroids."""
        k = np.flatnonzero(whole)
        if not len(k):
            return
        pair = np.stack([2 * k, 2 * k + 1], axis=1)
        axis = _axis(weights[pair.ravel()], side).reshape(-1, 2)
        c, s = np.cos(2 * axis), np.sin(2 * axis)
        agree = np.abs(wrap(2 * (axis[:, 0] - axis[:, 1]))) <= np.radians(20.0)
        fb = soft[pair[:, 0]] - soft[pair[:, 1]]
        along = 0.5 * np.arctan2(s.sum(axis=1), c.sum(axis=1)) + np.pi / 2
        direction = np.column_stack([np.cos(along), np.sin(along)])
        dot = np.einsum("kc,kc->k", direction, fb)
        direction *= np.where(dot < 0, -1.0, 1.0)[:, None]
        half = np.hypot(fb[:, 0], fb[:, 1]) / 2
        agree &= np.abs(dot) >= 2 * half * np.cos(np.radians(10.0))
        if not agree.any():
            return
        direction += fb / (2 * half[:, None])                    # the mean of the two directions
        direction /= np.hypot(direction[:, 0], direction[:, 1])[:, None]
        mid = (soft[pair[:, 0]] + soft[pair[:, 1]]) / 2
        new_front, new_back = mid + direction * half[:, None], mid - direction * half[:, None]
        soft[pair[agree, 0]] = new_front[agree]
        soft[pair[agree, 1]] = new_back[agree]

    def _chroma_samples(self, buf: bl.PatchBuffers, pixels: NDArray[np.uint8], soft: Points,
                        marks: NDArray[np.intp], axis: Points, motion: Points) -> None:
        """Measure the chroma siting offset on `marks` (indices of the 2m
        patches `pixels` in `buf`: whole marks of valid pairs), their chroma centroids
        `soft` (2m, 2) in patch coordinates; `axis` (m, 2) the pairs'
        back-to-front unit vectors, `motion` (m, 2) px per frame."""
        if len(marks):
            marks = marks[self.chroma.pick(len(marks))]
            r = marks // 2
            across = np.column_stack([-axis[r, 1], axis[r, 0]]) if self._touching else None
            self.chroma.observe(soft[marks], LumaPatches(buf, pixels, marks), across, motion[r])

    def _patch_buffers(self, count: int, side: int) -> bl.PatchBuffers:
        """The buffers of `count` patches of `side` px (a few sizes kept)."""
        buf = self._buffers.get((count, side))
        if buf is None:
            if len(self._buffers) >= 8:
                self._buffers.clear()
            buf = self._buffers[count, side] = bl.PatchBuffers(count, side)
        return buf

    def _drop_clashes(self, bars: Bars, found: Mask) -> None:
        """Robots with a bar within 2 px of another robot's bar of the same class
        are not found (`found` and `bars` changed in place)."""
        d = bars.reshape(-1, 2)[self._same]             # (2, k, 2): the two bars of each pair
        hit = np.hypot(*(d[0] - d[1]).T) < 2.0
        if np.count_nonzero(hit):                       # (the usual frame: no clash)
            i, j = self._same
            clash = np.zeros(self.n, bool)
            clash[i[hit] // 2] = True
            clash[j[hit] // 2] = True
            clash &= found
            found &= ~clash
            bars[clash] = np.nan

    def _acquire(self, frame: Frame, lost: NDArray[np.intp], found: Mask, bars: Bars,
                 meas: NDArray) -> None:
        """Full-frame search for the `lost` robots; fills their rows in place.
        The frame is decimated by a third of the learned bar width; before
        anything is learned, by 2 and, if that finds nothing, not at all."""
        p = self.params
        if p.light_every and self._frames - self._light_at >= p.light_every:
            self.light, self._light_at = estimate_light(frame), self._frames
        known = np.isfinite(self.geom).all(axis=1)
        if known.any() or self.expected is not None:
            g = self.geom[known] if known.any() else self.expected[None]
            ratio = float(np.median(g[:, 0] / np.sqrt(g[:, 1:3].mean(axis=1))))
            spacing = None if known.any() else float(g[0, 0])   # the model's: blur shrinks areas, not spacings
            amin = max(p.min_area_px, p.area_lo * float(g[:, 1:3].min()))
            amax = np.inf
            if not self.bars:
                amin = max(amin, p.size_lo * float(g[:, 1:3].min()))
                amax = p.size_hi * float(g[:, 1:3].max())
            s = int(np.clip(np.min(g[:, 1:3].mean(axis=1) / g[:, 3]) // 3, 1, 4))   # bar width / 3
            self._search(frame, lost, found, bars, meas, s, ratio, p.ratio_tol, amin, amax, spacing)
            return
        for s in (2, 1):
            self._search(frame, lost, found, bars, meas, s, self._ratio, p.ratio_tol_prior,
                         p.min_area_px, np.inf)
            if found[lost].any():
                return

    def _search(self, frame: Frame, lost: NDArray[np.intp], found: Mask, bars: Bars, meas: NDArray,
                s: int, ratio: float, ratio_tol: float, amin: float, amax: float,
                spacing: float | None = None) -> None:
        """One full-frame search at decimation `s` (see :meth:`_acquire`): pairs
        spaced `ratio` x sqrt(mark area) apart, or `spacing` px when given."""
        p = self.params
        h, w = frame.shape[0] // s, frame.shape[1] // s       # frame[::s, ::s], without a strided read
        small = frame if s == 1 else cv2.resize(frame[:h * s, :w * s], (w, h), interpolation=cv2.INTER_NEAREST)
        small = classify(small if self.light is None else self.light.correct(small, s), self.lut)
        if self.roi is not None:
            small *= self._roi_at(s)
        classes = np.unique(self.cls[lost])
        masks = np.zeros((len(classes), small.shape[0] + 1, small.shape[1]), bool)
        masks[:, :-1] = small[None] == classes[:, None, None]
        b = bl.blobs(masks, small=np.count_nonzero(masks) < 65535)   # one patch per colour class
        if len(b.area) < 2:
            return
        ev = _eigen(bl.second_moments(b) * (s * s))
        bcls = classes[b.patch]
        centre = b.centroid * s
        barea = b.area * (s * s)
        fill = barea / np.maximum(12.0 * np.sqrt(ev[:, 0] * ev[:, 1]), 1e-9)
        hs, ws = small.shape
        box = b.box()
        edge = (box[:, 0] <= 0) | (box[:, 1] >= ws - 1) | (box[:, 2] <= 0) | (box[:, 3] >= hs - 1)
        keep = (barea >= amin) & ((b.area < 15) | edge | ((fill > 0.6) & (fill < 1.4)))
        if not self.bars:
            keep &= barea <= amax
            if self._round:
                keep &= (b.area < 15) | edge | (ev[:, 0] <= p.round_axis * ev[:, 1])
        own = np.flatnonzero(found)              # blobs that robots found in this frame own
        if len(own):
            pts = bars[own].reshape(-1, 2)
            rad = np.maximum(3.0, np.repeat(meas[own, 3], 2) / 2)
            d = centre[:, None, :] - pts[None]
            near = (np.hypot(d[..., 0], d[..., 1]) < rad) & (bcls[:, None] == self.cls[own].ravel())
            keep &= ~near.any(axis=1)
        k = np.flatnonzero(keep)
        if len(k) < 2:
            return
        centre, barea, bcls, ev = centre[k], barea[k], bcls[k], ev[k]
        cost = _pair_cost(centre, barea, ev, edge[k], ratio, ratio_tol,
                          p.bar_area_ratio if self.bars else p.mark_area_tol,
                          None if self.bars else self._log_area, spacing)
        # robot r may take blob a as its front and blob b as its back
        allowed = ((bcls[None, :, None] == self.cls[lost, 0][:, None, None])
                   & (bcls[None, None, :] == self.cls[lost, 1][:, None, None]))
        cost = np.where(allowed, cost[None], np.inf)
        r, i, j = np.nonzero(np.isfinite(cost))
        if len(r) == 0:
            return
        if self.dark_body:   # a dark body between the bars
            px = _sample(frame, np.concatenate([(centre[i] + centre[j]) / 2, centre[i], centre[j]])).max(axis=1)
            q = len(r)
            cost[r, i, j] = np.where(px[:q] < p.body_dark * np.minimum(px[q:2 * q], px[2 * q:]),
                                     cost[r, i, j], np.inf)
        else:           # nothing else coloured around the pair (another design's tag, a ball, a rail)
            cost[r, i, j] = np.where(self._isolated(frame, centre[i], centre[j], bcls[i], bcls[j]),
                                     cost[r, i, j], np.inf)
        picks = []
        while np.isfinite(cost).any():          # cheapest pair first, each blob used once
            r0, i0, j0 = np.unravel_index(np.argmin(cost), cost.shape)
            picks.append((r0, i0, j0))
            cost[r0] = np.inf
            cost[:, [i0, j0], :] = np.inf
            cost[:, :, [i0, j0]] = np.inf
        if not picks:
            return
        r, i, j = (np.array(x) for x in zip(*picks))
        robots = lost[r]
        targets = np.stack([centre[i], centre[j]], axis=1)
        fb = targets[:, 0] - targets[:, 1]
        major = 2 * np.sqrt(3 * np.maximum(ev[i, 0], ev[j, 0]))      # bar length, px
        coarse = np.column_stack([np.hypot(fb[:, 0], fb[:, 1]), barea[i], barea[j], major + s])
        ok, b2, mm = self._measure(frame, robots, targets, s + 2.0, coarse, np.log(1.4),
                                   np.arctan2(fb[:, 1], fb[:, 0]), np.radians(20.0 + 10.0 * s),
                                   self.geom[robots])
        found[robots], bars[robots], meas[robots] = ok, b2, mm

    def _roi_at(self, s: int) -> NDArray[np.uint8]:
        """The region of interest decimated as the frame is at stride `s`."""
        if s not in self._roi_small:
            h, w = self.roi.shape[0] // s, self.roi.shape[1] // s
            self._roi_small[s] = self.roi if s == 1 else cv2.resize(
                self.roi[:h * s, :w * s], (w, h), interpolation=cv2.INTER_NEAREST)
        return self._roi_small[s]

    def _isolated(self, frame: Frame, ci: Points, cj: Points, ki: NDArray, kj: NDArray) -> Mask:
        """Candidate pairs of marks at ci, cj (q, 2) px, of classes ki, kj (q,),
        with little else coloured around them, at full resolution: in a square
        along the pair 20 % wider than the marks' longer extent (about a
        robot's top: another design's third patch lies in it), sampled on a
        grid, the pixels of other classes or CLUTTER, except within two pixels
        of a class pixel (a mark's blurred rim, mixed with the body, is
        CLUTTER too) and except long thin things (a pole, a line, a cable, an
        arm's edge touching the tag: connected parts of those pixels at most
        thin_width of the marks' narrower side wide and thin_length widths
        long, by their second moments), cover at most clutter_fraction of the
        pair's own. Another robot's tag is compact, and counts."""
        d = ci - cj
        spacing = np.hypot(d[:, 0], d[:, 1])
        half = spacing * (self._footprint * 0.6) + 1.0
        side = int(min(np.ceil(np.max(half) * 2 * np.sqrt(2)) // 2 * 2 + 3, min(self.size) - 1))
        mid = (ci + cj) / 2
        origins = bl.patch_origins(mid, side, self.size)
        pixels = bl.gather(frame, origins, side)
        if self.light is not None:
            pixels = self.light.correct_patches(pixels, mid)
        cls = bl.spaced(classify(pixels, self.lut))   # (q, side + 1, side)
        marks = ((cls != 0) & (cls != CLUTTER)).view(np.uint8)
        rim = cv2.dilate(marks.reshape(-1, side), _RIM).reshape(cls.shape)
        along = (d / spacing[:, None])[:, None, :]
        across = np.concatenate([-along[..., 1:], along[..., :1]], axis=-1)
        pts = (mid - origins)[:, None, :] + (along * _GRID[:, :1] + across * _GRID[:, 1:]) * half[:, None, None]
        q = np.minimum(np.maximum(np.rint(pts).astype(np.intp), 0), side - 1)
        row = np.arange(len(ci))[:, None]
        c = cls[row, q[..., 1], q[..., 0]]
        own = ((c == ki[:, None]) | (c == kj[:, None])).sum(axis=1)
        clutter = (c != 0) & (c != ki[:, None]) & (c != kj[:, None]) & ((c != CLUTTER)
                                                                        | (rim[row, q[..., 1], q[..., 0]] == 0))
        ok = clutter.sum(axis=1) <= self.params.clutter_fraction * own
        busy = np.flatnonzero(~ok)
        if len(busy):       # leave out the long thin parts of the other pixels, and count again
            b = cls[busy]
            other = ((b != 0) & (b != ki[busy, None, None]) & (b != kj[busy, None, None])
                     & ((b != CLUTTER) | (rim[busy] == 0)))
            parts = bl.label(other.view(np.uint8).reshape(-1, side), side)
            thin = np.zeros(len(parts.area) + 1, bool)      # by label (0: no part)
            if len(parts.area):
                ev = _eigen(bl.second_moments(parts))
                width = np.sqrt(12.0 * ev[:, 1])            # a strip's width and length from its moments
                thin[1:] = ((width <= self._thin * spacing[busy][parts.patch])
                            & (np.sqrt(12.0 * ev[:, 0]) >= self.params.thin_length * np.maximum(width, 1.0)))
            r = np.arange(len(busy))[:, None]
            labels = parts.labels.reshape(len(busy), side + 1, side)[r, q[busy, :, 1], q[busy, :, 0]]
            ok[busy] = (clutter[busy] & ~thin[labels]).sum(axis=1) <= self.params.clutter_fraction * own[busy]
        return ok

    def _learn(self, found: Mask, uv: Points, heading: Vector, meas: NDArray, known: bool) -> None:
        """Motion and the learned marker geometry from this frame (`known`: every
        robot was tracked, with a learned geometry)."""
        a = self.params.learn_rate
        pose = np.concatenate([uv, heading[:, None]], axis=1)
        step = pose - self.pose
        step[:, 2] = wrap(step[:, 2])
        travel = self.travel + step[:, 0] * np.cos(self.pose[:, 2]) + step[:, 1] * np.sin(self.pose[:, 2])
        cont = found & self.tracked
        self.tracked = found.copy()
        if np.count_nonzero(cont) == self.n:        # the usual frame: every robot seen in both frames
            self.rate, self.travel, self.pose = step, travel, pose
            # ... with its geometry learned before and measured whole
            if known and np.count_nonzero(np.isfinite(meas)) == meas.size:
                self.geom = (1 - a) * self.geom + a * meas
                return
        else:
            self.rate = np.where(cont[:, None], step, 0.0)
            self.travel = np.where(cont, travel, 0.0)
            self.pose = np.where(found[:, None], pose, self.pose)
        old = self.geom
        new = np.where(np.isfinite(old), (1 - a) * old + a * meas, meas)
        self.geom = np.where(found[:, None] & np.isfinite(meas), new, old)

    def _untwin(self) -> None:
        """Relabel reversed twins that drove backwards (see the module docstring)."""
        back = self.tracked & (self.travel < -0.5 * self.geom[:, 0])
        for i, k in self._twins:
            if not (back[i] and (back[k] or not self.tracked[k])) and not (back[k] and not self.tracked[i]):
                continue
            for a in (self.pose, self.rate, self.geom, self.tracked, self.travel):
                a[[i, k]] = a[[k, i]]
            for r in (i, k):
                self.pose[r, 2] = wrap(self.pose[r, 2] + np.pi)
                self.geom[r, 1:3] = self.geom[r, 2:0:-1].copy()
                self.travel[r] = -self.travel[r]


def _complete(seen: Points, partner: Points, weights: NDArray, origins: NDArray[np.intp], side: int,
              size: tuple[int, int], iterations: int = 8) -> Points:
    """Centres (k, 2) of bars cut by the frame's edge. Each bar is its partner's
    weight image (k, (side + 1) side) shifted by t, seen through the frame: t
    is solved so that the visible part's centroid is the measured one, `seen`
    (fixed-point iteration; each pixel counts by the part of it inside the frame)."""
    g = bl.moment_grid(side + 1, side)
    u = g[None, :, 1] + origins[:, :1]
    v = g[None, :, 2] + origins[:, 1:]
    w, h = size
    t = seen - partner
    for _ in range(iterations):
        uu, vv = u + t[:, :1], v + t[:, 1:]
        inside = (np.clip(uu + 1.0, 0, 1) * np.clip(w - uu, 0, 1)
                  * np.clip(vv + 1.0, 0, 1) * np.clip(h - vv, 0, 1)) * weights
        total = inside.sum(axis=1)
        centroid = np.stack([(inside * uu).sum(axis=1), (inside * vv).sum(axis=1)], axis=1) / total[:, None]
        t = t + (seen - centroid)
    return partner + t


def _axis(weights: NDArray, side: int) -> Vector:
    """Image angle (k,) of the long axis of each bar given by its pixel weights
    (k, (side + 1) side), from the weighted second moments."""
    g = bl.moment_grid(side + 1, side).astype(float)
    w = weights.astype(float)
    total = w.sum(axis=1)
    u = (w @ g[:, 1]) / total
    v = (w @ g[:, 2]) / total
    uu = (w @ (g[:, 1] ** 2)) / total - u * u
    vv = (w @ (g[:, 2] ** 2)) / total - v * v
    uv = (w @ (g[:, 1] * g[:, 2])) / total - u * v
    return 0.5 * np.arctan2(2 * uv, uu - vv)


def _sample(frame: Frame, pts: Points) -> NDArray[np.float64]:
    """BGR (m, 3) of the pixels nearest `pts` (m, 2), points inside the frame
    (blob centroids and their midpoints)."""
    q = np.rint(pts).astype(np.intp)
    return frame[q[:, 1], q[:, 0]].astype(float)


def _eigen(cov: NDArray) -> NDArray:
    """(m, 3): larger and smaller eigenvalue of each (uu, vv, uv) moment, and the
    major axis angle."""
    uu, vv, uv = cov.T
    mean, diff = (uu + vv) / 2, np.hypot((uu - vv) / 2, uv)
    return np.stack([mean + diff, np.maximum(mean - diff, 0.0), 0.5 * np.arctan2(2 * uv, uu - vv)], axis=1)


def _pair_cost(centre: Points, area: Vector, ev: NDArray, edge: Mask, ratio: float, ratio_tol: float,
               area_ratio: float, log_area_model: float | None = None, spacing: float | None = None) -> NDArray:
    """(m, m) cost of blob a as a front bar and blob b as the back bar of one
    robot (inf where implausible): spacing against `ratio` x sqrt(bar area)
    (or against `spacing` px), similar areas (with `log_area_model`: log(front
    / back) near it), and, for
    elongated bars, parallel bars across the joining line. A blob touching the
    frame's `edge` may be a cut bar: its pairs are judged by the other bar's
    area and skip the shape tests."""
    d = centre[None, :, :] - centre[:, None, :]
    dist = np.hypot(d[..., 0], d[..., 1])
    join = np.arctan2(d[..., 1], d[..., 0])
    cut = edge[:, None] | edge[None, :]
    ref_area = np.where(cut, np.maximum(area[:, None], area[None, :]), (area[:, None] + area[None, :]) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_ratio = np.abs(np.log(dist / np.sqrt(ref_area) / ratio) if spacing is None else np.log(dist / spacing))
        log_area = np.log(area[:, None] / area[None, :])
        log_area = np.where(cut, 0.0, np.abs(log_area if log_area_model is None else log_area - log_area_model))
    elong = (ev[:, 0] > 3.0 * ev[:, 1]) & ~edge        # axis ratio above sqrt(3)
    axis = ev[:, 2]
    both = elong[:, None] & elong[None, :]
    par = np.abs(np.sin(axis[:, None] - axis[None, :]))
    across = np.maximum(np.abs(np.cos(axis[:, None] - join)), np.abs(np.cos(axis[None, :] - join)))
    ok = ((log_ratio <= np.log(ratio_tol)) & (log_area <= np.log(area_ratio))
          & (~both | ((par < 0.4) & (across < 0.45))) & (dist > 0))
    return np.where(ok, log_ratio + log_area + np.where(both, par + across, 0.0), np.inf)
