"""`visform calibrate colours`: the tracker's colour classes for the light a rig
actually has, learned from frames and where the robots are in them.

Where the robots are: a labelled-frames dataset's labels (centre and heading,
visible robots only), or rough clicks, a CSV ``frame,robot,u,v`` (frame index
in SOURCE, robot id, pixel) over frames from a folder or a video. The markers'
nominal colours come from the dataset or from ``--markers FILE`` (the JSON of
`visform track`); they name the classes and tell the front bar from the back.

Per sighting (`find_bars`): in a window around the position, pixels whose
chromaticity lies away from the window border's (the floor's) and that are
not dark are bar candidates; of their connected components, the pair that best
fits a robot -- midpoint near the position, similar areas, a darker body
between, heading (when known) and nominal colours after white-balancing by the
floor -- is its front and back bar. For marker models whose marks may touch
(dots, halves), the candidates are first split by the nearer nominal colour,
so two touching marks are two components, and no darker body is asked for.
The window grows (WINDOWS) until the pair lies inside it. Each bar's core (the component eroded by one pixel, so blurred
edges do not count), the body between the bars and the floor around the robot
are sampled.

Fit (`fit_colours`): each class centre is the median chromaticity of its bar
cores; the floor's median colour becomes a "no class" competitor; `min_value`
lies above the dark body and below the bars. The chromaticity radius: of the
radii at which the bar and floor samples are classified as well as any radius
allows, 1.5x the smallest, but not below the tracker's default (a wider radius
keeps the bars' blurred edge pixels, which weigh in the sub-pixel centroids)
nor above the largest. The report is the
confusion of the samples through the learned lookup table (and, for
comparison, through the nominal one): per class the rate of its core pixels
given another class or none, and the worst-confused pair.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.calibrate.file import write_table
from visform.calibrate.marks import find_marks, hue_cost
from visform.common.angles import wrap_angle as wrap
from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry
from visform.common.tables import Table, load_csv_rows
from visform.common.types import Frame, Pixels
from visform.vision.colours import ColourClasses, MarkerColours, chromaticity, classify
from visform.vision.tracker_setup import px_per_unit

RGB = tuple[int, int, int]

WINDOWS = (24, 48, 96, 192)      # half-sides of the search windows tried, px
CHROMA_MIN = 0.07                # bar candidate: chromaticity this far from the floor's
VALUE_MIN = 0.4                  # ... and brightest channel above this fraction of the floor's
COLOUR_GATE = 0.3                # white-balanced chromaticity within this of the nominal colour
TURN_GATE = np.radians(35.0)     # known heading: back-to-front direction within this
AREA_RATIO = 4.0                 # the two bars' areas within this factor
BODY_DARK = 0.6                  # body brightest channel below this fraction of the dimmer bar's
MIN_AREA = 3                     # px, smallest bar component
BACKGROUND_PER_SIGHTING = 1500   # floor pixels kept per sighting, at most
MAX_FRAMES = 60                  # dataset labels: frames used at most (evenly spaced)
RADII = np.round(np.arange(0.03, 0.401, 0.01), 3)   # chromaticity radii searched
RADIUS_MARGIN = 1.5
PLATEAU = 1e-3                   # radii within this of the best objective count as best
MIN_VALUE_FRACTION = 60 / 220    # min_value against the bars' brightness, as nominal 60 is of a 220 bar
LABEL_REACH = 2.0                # px: a label's centre is this near the marks' midpoint
FEW_PIXELS = 0.5                 # warn when a class's marks have under this fraction of the model's area
MATCH_PX = 3.0                   # a detection this near a sighting's found centre finds it (the eval rule)


@dataclass(frozen=True)
class Sighting:
    """Where robot `robot` (id) is in frame `frame`: `uv` px, `heading` image
    radians (NaN when unknown, e.g. a click); `where` names it in messages."""

    frame: int
    robot: int
    uv: tuple[float, float]
    heading: float = float("nan")
    where: str = ""
    reach: float | None = None       # px the marks' midpoint may lie from `uv` (None: a click's, by the model)
    required: bool = True            # a click must be found; a label (a pole over the tag) may be skipped


@dataclass(frozen=True)
class BarSample:
    """The pixels sampled around one sighting (BGR) and its bar centroids (px)."""

    sighting: Sighting
    front: Pixels
    back: Pixels
    body: Pixels
    background: Pixels
    centres: NDArray[np.float64]     # (2, 2) front, back
    areas: tuple[int, int] = (0, 0)  # px of the front and back marks found (before their cores are taken)


@dataclass(frozen=True)
class ColourFit:
    """Learned classes and how well they separate the samples. Confusion rows
    are the true class (0: floor, k: class k), columns the class given, as
    fractions of the row's pixels."""

    classes: ColourClasses
    nominal: ColourClasses
    pixels: NDArray[np.int64]            # (K + 1,) samples per row
    confusion: NDArray[np.float64]       # (K + 1, K + 1) learned classes
    confusion_nominal: NDArray[np.float64]
    bars: int
    frames: int
    mark_pixels: NDArray[np.float64] | None = None   # (K,) per class, px of one mark found, per sighting
    expected: NDArray[np.float64] | None = None      # (K,) ... the marker model's area in px (NaN: unknown)
    found: tuple[int, int, int] | None = None       # clicked robots the nominal, the learned classes find; of
    skipped: int = 0                                 # labelled robots whose marks were not found
    narrower: tuple[float, ...] = ()                 # smaller radii to try when these classes fail the check
    widest: float | None = None                      # the radius the samples chose, when a narrower one is used

    @property
    def misclassified(self) -> NDArray[np.float64]:
        """(K + 1,) per row, the fraction of pixels given another class (row 0:
        floor pixels given any class)."""
        return 1.0 - np.diag(self.confusion)

    @property
    def misclassified_nominal(self) -> NDArray[np.float64]:
        return 1.0 - np.diag(self.confusion_nominal)

    def worst(self) -> tuple[int, int, float]:
        """The worst-confused pair (true row, given column, fraction)."""
        off = self.confusion * (1.0 - np.eye(len(self.confusion)))
        i, j = np.unravel_index(np.argmax(off), off.shape)
        return int(i), int(j), float(off[i, j])


# -- where the robots are -------------------------------------------------------------------

def read_clicks(path: str | Path, robot_ids: Iterable[int], size: tuple[int, int]) -> list[Sighting]:
    """Sightings from a CSV ``frame,robot,u,v``; InputError naming the line for
    a bad header or value, an unknown robot, a click off the frame or a repeat."""
    path = Path(path)
    rows = load_csv_rows(path)
    numbered = [(k, r) for k, r in enumerate(rows, start=1) if any(c.strip() for c in r)]
    if not numbered:
        raise InputError(f"{path}: empty file, expected a header frame,robot,u,v")
    header = [c.strip() for c in numbered[0][1]]
    if header != ["frame", "robot", "u", "v"]:
        raise InputError(f"{path}: header must be frame,robot,u,v, got {','.join(header)}")
    ids, (w, h) = set(robot_ids), size
    out, seen = [], set()
    for line, r in numbered[1:]:
        where = f"{path}: line {line}"
        if len(r) != 4:
            raise InputError(f"{where}: expected 4 values, got {len(r)}")
        try:
            frame, robot = int(r[0]), int(r[1])
        except ValueError:
            raise InputError(f"{where}: frame and robot must be integers, got {r[0]!r}, {r[1]!r}") from None
        try:
            u, v = float(r[2]), float(r[3])
        except ValueError:
            raise InputError(f"{where}: u, v must be numbers, got {r[2]!r}, {r[3]!r}") from None
        if frame < 0:
            raise InputError(f"{where}: frame {frame}: must be >= 0")
        if robot not in ids:
            raise InputError(f"{where}: robot {robot}: unknown (the markers name robots "
                             f"{', '.join(map(str, sorted(ids)))})")
        if not (np.isfinite(u) and np.isfinite(v) and -0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
            raise InputError(f"{where} (frame {frame}, robot {robot}): ({u:g}, {v:g}) is off the {w}x{h} frame")
        if (frame, robot) in seen:
            raise InputError(f"{where}: robot {robot} clicked twice in frame {frame}")
        seen.add((frame, robot))
        out.append(Sighting(frame, robot, (u, v), where=f"{where} (frame {frame}, robot {robot})"))
    if not out:
        raise InputError(f"{path}: no clicks after the header")
    return out


def sightings_from_labels(labels, where: str, max_frames: int = MAX_FRAMES) -> list[Sighting]:
    """The visible robots of a dataset's labels, on at most `max_frames` frames
    spread evenly over the set."""
    vis = np.asarray(labels.visible, bool)
    frames = np.unique(np.asarray(labels.frame)[vis])
    if len(frames) > max_frames:
        frames = frames[np.unique(np.linspace(0, len(frames) - 1, max_frames).round().astype(int))]
    keep = vis & np.isin(labels.frame, frames)
    return [Sighting(int(f), int(r), (float(u), float(v)), float(a), f"{where}: frame {int(f)}, robot {int(r)}",
                     LABEL_REACH, required=False)
            for f, r, u, v, a in zip(labels.frame[keep], labels.robot[keep], labels.u[keep],
                                     labels.v[keep], labels.heading[keep])]


# -- sampling one robot's bars -------------------------------------------------------------

def _crop(frame: Frame, centre: tuple[float, float], half: int) -> tuple[Frame, int, int, tuple[bool, ...]]:
    """Window of half-side `half` around `centre`, its origin, and which of its
    sides (left, right, top, bottom) are the frame's own edges."""
    h, w = frame.shape[:2]
    cu, cv = int(round(centre[0])), int(round(centre[1]))
    x0, x1, y0, y1 = max(cu - half, 0), min(cu + half + 1, w), max(cv - half, 0), min(cv + half + 1, h)
    return frame[y0:y1, x0:x1], x0, y0, (x0 == 0, x1 == w, y0 == 0, y1 == h)


def _ring(win: Frame) -> Pixels:
    """The outer two-pixel frame of a window."""
    m = np.ones(win.shape[:2], bool)
    m[2:-2, 2:-2] = False
    return win[m]


def find_bars(frame: Frame, s: Sighting, front: RGB, back: RGB, bars: bool = True) -> BarSample:
    """Sample the marks, body and floor of the robot sighted at `s` whose
    nominal colours are `front` and `back`; InputError when no pair is found.
    `bars`: the bars model (a darker body between the marks); otherwise the
    marks may touch (candidate pixels are split by the nearer nominal colour
    before they are grouped) and no body is sampled."""
    nominal = chromaticity(np.array([front[::-1], back[::-1]], float))      # BGR order, like the frame
    for k, half in enumerate(WINDOWS):
        win, x0, y0, edge = _crop(frame, s.uv, half)
        found = _pair(win, np.array(s.uv) - (x0, y0), s.heading, nominal, edge, last=k == len(WINDOWS) - 1,
                      bars=bars)
        if found is not None:
            break
    else:
        what = "bar" if bars else "mark"
        raise InputError(f"{s.where}: no {list(front)} front and {list(back)} back {what} pair found near "
                         f"({s.uv[0]:.1f}, {s.uv[1]:.1f})")
    labels, i, j, cand, centres = found
    kernel = np.ones((3, 3), np.uint8)
    cores = []
    for c in (i, j):
        comp = (labels == c).astype(np.uint8)
        core = cv2.erode(comp, kernel).astype(bool)
        cores.append(win[core if core.any() else comp.astype(bool)])
    mid = centres.mean(axis=0)
    spacing = float(np.hypot(*(centres[0] - centres[1])))
    vv, uu = np.mgrid[0:win.shape[0], 0:win.shape[1]]
    near_mid = np.hypot(uu - mid[0], vv - mid[1]) <= max(1.0, 0.15 * spacing)
    body = win[near_mid & ~cand] if bars else win.reshape(-1, 3)[:0]
    # the floor around the robot: a window three bar spacings out, robot and bar candidates removed
    big, bx, by, _ = _crop(frame, (mid[0] + x0, mid[1] + y0), max(half, int(np.ceil(3 * spacing))))
    fv, fu = np.mgrid[0:big.shape[0], 0:big.shape[1]]
    far = np.hypot(fu + bx - x0 - mid[0], fv + by - y0 - mid[1]) > 1.5 * spacing
    floor = big[far & ~_candidates(big, _floor_colour(big))]
    step = max(1, int(np.ceil(len(floor) / BACKGROUND_PER_SIGHTING)))
    areas = (int(np.count_nonzero(labels == i)), int(np.count_nonzero(labels == j)))
    return BarSample(s, cores[0], cores[1], body, floor[::step], centres + (x0, y0), areas)


def _floor_colour(win: Frame) -> NDArray[np.float64]:
    return np.median(_ring(win).astype(float), axis=0)


def _candidates(win: Frame, floor: NDArray) -> NDArray[np.bool_]:
    """Bar candidates of a window: chromaticity away from the floor's, not dark."""
    px = win.astype(float)
    d = np.linalg.norm(chromaticity(px) - chromaticity(floor), axis=2)
    return (d > CHROMA_MIN) & (px.max(axis=2) > VALUE_MIN * floor.max())


def _balanced(px: NDArray, floor: NDArray) -> NDArray:
    """Chromaticity of BGR colours after white-balancing by the floor (von Kries)."""
    return chromaticity(px * (floor.mean() / np.maximum(floor, 1.0)))


def _components(masks: Sequence[NDArray]) -> tuple[int, NDArray, NDArray, NDArray]:
    """Connected components of several masks as one labelling (0: none): count,
    labels, stats, centroids, as cv2.connectedComponentsWithStats gives them."""
    count, labels, stats, cents = cv2.connectedComponentsWithStats(masks[0].astype(np.uint8), connectivity=8)
    for m in masks[1:]:
        c, lab, st, ce = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
        labels = np.where(lab > 0, lab + count - 1, labels)
        stats, cents, count = np.vstack([stats, st[1:]]), np.vstack([cents, ce[1:]]), count + c - 1
    return count, labels, stats, cents


def _pair(win: Frame, click: NDArray, heading: float, nominal: NDArray, edge: tuple[bool, ...],
          last: bool, bars: bool = True):
    """The (labels, front component, back component, candidate mask, centroids
    (2, 2)) of the best mark pair in a window, or None (then a larger window is
    tried; a pair touching the window's inner sides counts only in the last)."""
    floor = _floor_colour(win)
    cand = _candidates(win, floor)
    if bars:
        count, labels, stats, cents = cv2.connectedComponentsWithStats(cand.astype(np.uint8), connectivity=8)
    else:       # touching marks: split the candidates by the nearer nominal colour first
        d = np.linalg.norm(_balanced(win.astype(float), floor)[..., None, :] - nominal, axis=-1)
        nearer_front = d[..., 0] <= d[..., 1]
        count, labels, stats, cents = _components([cand & nearer_front, cand & ~nearer_front])
    area = stats[:, cv2.CC_STAT_AREA].astype(float)
    ok = np.flatnonzero(area >= MIN_AREA)
    ok = ok[ok > 0]
    if len(ok) < 2:
        return None
    flat = labels.ravel()
    px = win.reshape(-1, 3).astype(float)
    sums = np.stack([np.bincount(flat, px[:, c], count) for c in range(3)], axis=1)
    mean = sums[ok] / area[ok, None]
    balanced = _balanced(mean, floor)
    d_front = np.linalg.norm(balanced - nominal[0], axis=1)
    d_back = np.linalg.norm(balanced - nominal[1], axis=1)
    c, a = cents[ok], area[ok]
    fb = c[:, None, :] - c[None, :, :]                       # [i, j]: front i minus back j
    dist = np.hypot(fb[..., 0], fb[..., 1])
    mid = (c[:, None, :] + c[None, :, :]) / 2
    off = np.hypot(mid[..., 0] - click[0], mid[..., 1] - click[1])
    log_area = np.abs(np.log(a[:, None] / a[None, :]))
    mid_px, bright = (win[np.clip(np.rint(p[..., 1]).astype(int), 0, win.shape[0] - 1),
                          np.clip(np.rint(p[..., 0]).astype(int), 0, win.shape[1] - 1)].max(axis=-1)
                      for p in (mid, c))      # brightest channel at the midpoint and at the bars' centres
    good = ((d_front[:, None] <= COLOUR_GATE) & (d_back[None, :] <= COLOUR_GATE) & (dist >= 3.0)
            & (off <= dist + 2.0) & (log_area <= np.log(AREA_RATIO)))
    if bars:
        good &= mid_px < BODY_DARK * np.minimum(bright[:, None], bright[None, :])
    if np.isfinite(heading):
        good &= np.abs(wrap(np.arctan2(fb[..., 1], fb[..., 0]) - heading)) <= TURN_GATE
    np.fill_diagonal(good, False)
    if not good.any():
        return None
    cost = np.where(good, d_front[:, None] + d_back[None, :] + off / np.maximum(dist, 1.0) + 0.5 * log_area,
                    np.inf)
    i, j = np.unravel_index(np.argmin(cost), cost.shape)
    if not last:
        h, w = labels.shape
        for k in (ok[i], ok[j]):
            x, y, bw, bh = (stats[k, q] for q in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP,
                                                  cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
            if ((x == 0 and not edge[0]) or (x + bw == w and not edge[1])
                    or (y == 0 and not edge[2]) or (y + bh == h and not edge[3])):
                return None
    return labels, ok[i], ok[j], cand, np.array([c[i], c[j]])


# -- sampling one robot's marks by the marker model ------------------------------------------

def sample_marks(frame: Frame, s: Sighting, front: RGB, back: RGB, model: MarkerGeometry,
                 others: Sequence[tuple[float, float]] = ()) -> BarSample:
    """Sample the marks, body (bars) and surroundings of the robot sighted at
    `s`, found by the marker model `model` in px (visform.calibrate.marks);
    which mark is the front is told by the nominal hues `front`, `back` when
    the model's marks look alike. `others`: the other sightings' positions in
    this frame, kept out of the floor's samples. InputError naming the
    sighting when nothing near it stands out as a robot's marks."""
    found = find_marks(frame, s.uv, model, s.reach)
    if found is None:
        reach = max(6.0, model.mark_spacing) if s.reach is None else s.reach
        raise InputError(f"{s.where}: no robot at ({s.uv[0]:.1f}, {s.uv[1]:.1f}): nothing within {reach:.0f} px "
                         f"stands out as a {model.model} marker ({model.mark_spacing:.1f} px between its marks)")
    h, w = frame.shape[:2]
    x0, y0 = found.origin
    fh, fw = found.front.shape
    inside = np.s_[max(y0, 0):min(y0 + fh, h), max(x0, 0):min(x0 + fw, w)]
    local = np.s_[max(y0, 0) - y0:min(y0 + fh, h) - y0, max(x0, 0) - x0:min(x0 + fw, w) - x0]
    win = frame[inside]
    masks = [found.front[local], found.back[local]]
    f, b = model.marks
    if f.disc == b.disc and f.extent == b.extent and f.area == b.area:     # alike: the hues tell them apart
        swapped = hue_cost(win[masks[1]], front) + hue_cost(win[masks[0]], back)
        if swapped < hue_cost(win[masks[0]], front) + hue_cost(win[masks[1]], back):
            masks = masks[::-1]
    kernel = np.ones((3, 3), np.uint8)
    cores, centres = [], []
    for m in masks:
        core = cv2.erode(m.astype(np.uint8), kernel).astype(bool)
        cores.append(win[core if core.any() else m])
        vv, uu = np.nonzero(m)
        centres.append((uu.mean() + max(x0, 0), vv.mean() + max(y0, 0)) if len(uu) else found.centre)
    centres = np.array(centres, float)
    mid, spacing = np.asarray(found.centre), model.mark_spacing
    body = win.reshape(-1, 3)[:0]
    vv, uu = np.mgrid[inside[0], inside[1]]
    if model.model == "bars":       # the body between the bars
        marks = cv2.dilate((masks[0] | masks[1]).astype(np.uint8), kernel).astype(bool)
        body = win[(np.hypot(uu - mid[0], vv - mid[1]) <= max(1.0, 0.3 * spacing)) & ~marks]
    # the floor around the robot, other sightings' robots left out, and what surrounds the marks
    clear = 0.5 * float(np.hypot(*model.footprint)) + 3.0
    big, bx, by, _ = _crop(frame, found.centre, int(np.ceil(clear + 3 * spacing)))
    fv, fu = np.mgrid[0:big.shape[0], 0:big.shape[1]]
    far = np.hypot(fu + bx - mid[0], fv + by - mid[1]) > clear
    for o in others:
        far &= np.hypot(fu + bx - o[0], fv + by - o[1]) > clear + 3.0
    floor = big[far]
    step = max(1, int(np.ceil(len(floor) / BACKGROUND_PER_SIGHTING)))
    background = np.concatenate([floor[::step], win[found.surround[local]]])
    return BarSample(s, cores[0], cores[1], body, background, centres,
                     (int(np.count_nonzero(masks[0])), int(np.count_nonzero(masks[1]))))


# -- fitting the classes -------------------------------------------------------------------

def _confusion(classes: ColourClasses, groups: Sequence[Pixels]) -> NDArray[np.float64]:
    """(K + 1, K + 1) fractions of each group's pixels (row 0 the floor) given each class."""
    lut = classes.lut()
    k = len(classes.rgb) + 1
    rows = [np.bincount(classify(g.reshape(-1, 1, 3), lut).ravel(), minlength=k)[:k] / max(len(g), 1)
            for g in groups]
    return np.array(rows, float)


def _scaled(chroma: NDArray) -> RGB:
    """An RGB triple of chromaticity `chroma` (RGB), brightest channel 255."""
    c = np.asarray(chroma, float)
    return tuple(int(x) for x in np.clip(np.rint(c * 255.0 / c.max()), 0, 255))


def fit_colours(samples: Sequence[BarSample], robots: Sequence[MarkerColours],
                model: MarkerGeometry | None = None, radius: float | None = None) -> ColourFit:
    """Colour classes from the bar samples of `robots` (classes in the order of
    :meth:`ColourClasses.from_robots`); `model` in px, when known, gives each
    class's expected mark area; `radius` replaces the chromaticity radius the
    samples choose (one of a fit's `narrower` radii)."""
    nominal = ColourClasses.from_robots(robots)
    colours = {r.id: r for r in robots}
    pools: dict[RGB, list[Pixels]] = {c: [] for c in nominal.rgb}
    for s in samples:
        r = colours[s.sighting.robot]
        pools[tuple(r.front)].append(s.front)
        pools[tuple(r.back)].append(s.back)
    for c, pool in pools.items():
        if not pool:
            users = ", ".join(f"robot {r.id} {'front' if tuple(r.front) == c else 'back'}"
                              for r in robots if c in (tuple(r.front), tuple(r.back)))
            raise InputError(f"colour {list(c)} ({users}): no bar of this colour was sampled; "
                             "give frames or clicks where such a robot is seen")
    bars = [np.concatenate(pools[c]) for c in nominal.rgb]               # BGR
    floor = np.concatenate([s.background for s in samples])
    body = np.concatenate([s.body for s in samples])
    learned = tuple(_scaled(np.median(chromaticity(b[:, ::-1].astype(float)), axis=0)) for b in bars)
    background = (_scaled(np.median(floor[:, ::-1].astype(float), axis=0)),) if len(floor) else ()
    bar_max = np.concatenate(bars).max(axis=1).astype(float)
    body_max = float(np.percentile(body.max(axis=1), 99)) if len(body) else 0.0
    min_value = int(np.clip(round(max(body_max + 10.0, MIN_VALUE_FRACTION * float(np.median(bar_max)))),
                            10, 0.8 * float(np.percentile(bar_max, 1))))
    groups = [floor] + bars

    def classes(radius: float) -> ColourClasses:
        return ColourClasses(learned, float(radius), min_value, nominal.rgb, background)

    conf = [_confusion(classes(r), groups) for r in RADII]
    objective = np.array([np.mean(1.0 - np.diag(c)[1:]) + (1.0 - c[0, 0]) for c in conf])
    best = np.flatnonzero(objective <= objective.min() + PLATEAU)
    chosen = round(float(min(max(nominal.radius, RADIUS_MARGIN * RADII[best[0]]), RADII[best[-1]])), 3)
    fit = classes(chosen if radius is None else radius)
    narrower = tuple(sorted({round(float(r), 3) for r in (nominal.radius, RADII[best[0]]) if r < fit.radius},
                            reverse=True))
    areas: dict[RGB, list[int]] = {c: [] for c in nominal.rgb}
    expected: dict[RGB, list[float]] = {c: [] for c in nominal.rgb}
    marks = model.marks if model is not None else (None, None)
    for s in samples:
        r = colours[s.sighting.robot]
        for c, a, m in zip((tuple(r.front), tuple(r.back)), s.areas, marks):
            areas[c].append(a)
            expected[c].append(m.area if m is not None else np.nan)
    return ColourFit(fit, nominal, np.array([len(g) for g in groups]), _confusion(fit, groups),
                     _confusion(nominal, groups), len(samples),
                     len({s.sighting.frame for s in samples}),
                     np.array([np.mean(areas[c]) for c in nominal.rgb]),
                     np.array([np.mean(expected[c]) for c in nominal.rgb]), narrower=narrower)


def calibrate_colours(frames: Mapping[int, Frame], sightings: Sequence[Sighting],
                      robots: Sequence[MarkerColours], model: MarkerGeometry | None = None,
                      homography: NDArray | None = None, check: bool = True) -> ColourFit:
    """Sample every sighting in its frame, fit the classes and (`check`) make
    sure they find every clicked robot the nominal ones find (InputError naming
    the class that fails, and why, when they find fewer). `model`: the marker
    model (default bars); with its sizes in px (units px, or m and a
    `homography`) the marks are found by the model's size and shape
    (`sample_marks`), otherwise by the nominal colours (`find_bars`)."""
    if not sightings:
        raise InputError("no robots to sample: no visible robot in the labels or clicks")
    colours = {r.id: r for r in robots}
    size = next(iter(frames.values())).shape[1::-1]
    k = px_per_unit(model.units, homography, size) if model is not None else None
    px = model.scaled(k, "px") if k is not None else None
    samples, skipped = [], 0
    for s in sightings:
        r = colours[s.robot]
        try:
            if px is None:
                samples.append(find_bars(frames[s.frame], s, tuple(r.front), tuple(r.back),
                                         model is None or model.model == "bars"))
            else:
                others = [o.uv for o in sightings if o.frame == s.frame and o is not s]
                samples.append(sample_marks(frames[s.frame], s, tuple(r.front), tuple(r.back), px, others))
        except InputError:
            if s.required:
                raise
            skipped += 1
    if not samples:
        raise InputError(f"{sightings[0].where.split(':')[0]}: no labelled robot's marks found "
                         f"({skipped} tried)")
    fit = replace(fit_colours(samples, robots, px), skipped=skipped)
    if not check:
        return fit
    try:
        return check_classes(frames, samples, robots, fit, model, homography)
    except InputError as failed:    # the classes reach too far: a narrower radius, if one passes
        for radius in fit.narrower:
            try:
                narrow = replace(fit_colours(samples, robots, px, radius), skipped=skipped, widest=fit.classes.radius)
                return check_classes(frames, samples, robots, narrow, model, homography)
            except InputError:
                continue
        raise failed


def check_classes(frames: Mapping[int, Frame], samples: Sequence[BarSample], robots: Sequence[MarkerColours],
                  fit: ColourFit, model: MarkerGeometry | None, homography: NDArray | None) -> ColourFit:
    """Track each sampled frame afresh (an acquisition) with the nominal and
    with the learned classes: a sampled robot is found when it is reported
    within MATCH_PX of its marks, misplaced when reported farther. `fit` with
    the counts found, or InputError naming the learned class that fails (and
    why: the stage that lost the robot, visform.vision.explain, or where it
    was reported) when the learned classes find fewer or misplace more."""
    from visform.vision.tracker_setup import make_tracker
    from visform.vision.explain import explain

    ids = [r.id for r in robots]
    seen: dict[str, list[tuple[BarSample, float, object, int]]] = {}
    for classes, name in ((fit.nominal, "nominal"), (fit.classes, "learned")):
        seen[name] = []
        for f in sorted({s.sighting.frame for s in samples}):
            tracker = make_tracker(robots, frames[f].shape[1::-1], model, homography, classes)
            det = tracker.update(frames[f])
            for s in (s for s in samples if s.sighting.frame == f):
                i = ids.index(s.sighting.robot)
                off = float(np.hypot(*(det.uv[i] - s.centres.mean(axis=0)))) if det.detected[i] else np.inf
                seen[name].append((s, off, tracker, i))
    count = {k: (sum(o <= MATCH_PX for _, o, _, _ in v), sum(MATCH_PX < o < np.inf for _, o, _, _ in v))
             for k, v in seen.items()}
    (nominal, misplaced), (learned, wrong) = count["nominal"], count["learned"]
    if learned < nominal or wrong > misplaced:
        for (s, o_nom, _, _), (_, off, tracker, i) in zip(seen["nominal"], seen["learned"]):
            if off > MATCH_PX and (o_nom <= MATCH_PX or np.isfinite(off) > np.isfinite(o_nom)):
                break
        r = robots[i]
        if np.isfinite(off):
            mark, why = None, f"reported {off:.1f} px from its marks"
        else:
            lost = explain(tracker, frames[s.sighting.frame], [i])[0]
            mark, why = lost.mark, f"lost: {lost.text}"
        names = " and ".join(f"class {fit.nominal.index(getattr(r, m))} {list(getattr(r, m))} (robot {r.id} {m})"
                             for m in ([mark] if mark else ["front", "back"]))
        raise InputError(f"{names}: the learned classes find {learned} of the {len(samples)} sampled robots "
                         f"({wrong} misplaced), the nominal ones {nominal} ({misplaced}); {s.sighting.where} is "
                         f"{why}; nothing written")
    return replace(fit, found=(nominal, learned, len(samples)))


def classes_from_calibration(calibration) -> ColourClasses | None:
    """The tracker's classes from a :class:`visform.calibrate.file.Calibration`'s
    ``[colours]``, or None when it has none."""
    if calibration is None or calibration.colours is None:
        return None
    return ColourClasses.from_table(Table(calibration.colours, f"{calibration.path}: colours"))


# -- command line --------------------------------------------------------------------------

def _frames(source, wanted: set[int], where: str) -> dict[int, Frame]:
    """The frames of `source` with the indices in `wanted`."""
    dataset = getattr(source, "dataset", None)
    if dataset is not None:
        missing = sorted(i for i in wanted if i >= dataset.n_frames)
        if missing:
            raise InputError(f"{where}: frame {missing[0]}: the source has {dataset.n_frames} frames (0-"
                             f"{dataset.n_frames - 1})")
        return {i: dataset.frame(i) for i in sorted(wanted)}
    out, last, count = {}, max(wanted), 0
    for k, _, frame in source:
        count = k + 1
        if k in wanted:
            out[k] = frame.copy()
        if k >= last:
            break
    missing = sorted(wanted - set(out))
    if missing:
        raise InputError(f"{where}: frame {missing[0]}: the source has {count} frames")
    return out


def _rgb(c) -> str:
    return "[" + ", ".join(f"{int(x):3d}" for x in c) + "]"


def report(fit: ColourFit) -> str:
    """The table printed by the command: per class its colours, sampled pixels,
    misclassification rates and pixels per mark against the model's area."""
    rate = lambda x: f"{100 * x:7.2f} %"  # noqa: E731
    lines = [f"{'class':<6}{'nominal RGB':>16}{'learned RGB':>17}{'pixels':>9}"
             f"{'misclassified':>15}{'(nominal classes)':>19}{'px/mark':>9}{'(model)':>9}"]
    names = ["floor"] + [_rgb(c) for c in fit.nominal.rgb]
    bg = _rgb(fit.classes.background[0]) if fit.classes.background else "-"
    for k in range(len(names)):
        nom, learned = ("-", bg) if k == 0 else (names[k], _rgb(fit.classes.rgb[k - 1]))
        per_mark = ""
        if k and fit.mark_pixels is not None:
            e = fit.expected[k - 1]
            per_mark = f"{fit.mark_pixels[k - 1]:9.0f}{'-' if not np.isfinite(e) else f'{e:.0f}':>9}"
        lines.append(f"{k:<6d}{nom:>16}{learned:>17}{fit.pixels[k]:9d}"
                     f"{rate(fit.misclassified[k]):>15}{rate(fit.misclassified_nominal[k]):>19}{per_mark}")
    i, j, x = fit.worst()
    if x > 0:
        given = "no class" if j == 0 else f"class {j} {names[j]}"
        lines.append(f"worst-confused pair: {'floor' if i == 0 else f'class {i} {names[i]}'} pixels given "
                     f"{given}: {100 * x:.2f} %")
    else:
        lines.append("worst-confused pair: none (every sampled pixel given its own class)")
    if fit.widest is not None:
        lines.append(f"radius narrowed from {fit.widest:g}: classes that wide found fewer robots, or misplaced "
                     "more, than the nominal ones")
    lines.append(f"radius {fit.classes.radius:g} (nominal {fit.nominal.radius:g}), min_value "
                 f"{fit.classes.min_value} (nominal {fit.nominal.min_value}); {fit.bars} bar pairs in "
                 f"{fit.frames} frames")
    if fit.skipped:
        lines.append(f"{fit.skipped} labelled robots skipped: nothing near their labels stood out as their marks")
    if fit.found is not None:
        nominal, learned, n = fit.found
        lines.append(f"tracked afresh on the sampled frames: the learned classes find {learned} of the {n} "
                     f"robots, the nominal ones {nominal}")
    return "\n".join(lines)


def few_pixels(fit: ColourFit) -> list[str]:
    """Warnings for classes whose marks were found with under FEW_PIXELS of
    the model's area (per sighting): too few to learn a colour from."""
    if fit.mark_pixels is None:
        return []
    return [f"class {k + 1} {list(c)}: {a:.0f} px per mark found, under half the marker model's {e:.0f} px "
            "(clicks far off, another marker model, or marks blurred into their surround)"
            for k, (c, a, e) in enumerate(zip(fit.nominal.rgb, fit.mark_pixels, fit.expected))
            if np.isfinite(e) and a < FEW_PIXELS * e]


def colours_table(fit: ColourFit, source: str) -> dict:
    """``[colours]`` with its informational ``[colours.fit]``."""
    table = fit.classes.to_table()
    i, j, x = fit.worst()
    table["fit"] = {
        "source": source, "frames": fit.frames, "bars": fit.bars,
        "pixels": [int(p) for p in fit.pixels],
        "misclassified": [round(float(m), 6) for m in fit.misclassified],
        "misclassified_nominal": [round(float(m), 6) for m in fit.misclassified_nominal],
        "worst": [i, j, round(x, 6)] if x > 0 else [],      # true row, given column, fraction
    }
    if fit.mark_pixels is not None:
        table["fit"]["pixels_per_mark"] = [round(float(a), 1) for a in fit.mark_pixels]
    if fit.found is not None:
        table["fit"]["found"] = {"nominal": fit.found[0], "learned": fit.found[1], "of": fit.found[2]}
    return table


def _homography(out: str | Path, source) -> NDArray | None:
    """The floor-to-image homography that sizes a marker model given in m: the
    source's own (a dataset's), else the [camera] the calibration file being
    written already has."""
    H = getattr(source, "homography", None)
    if H is None and Path(out).exists():
        from visform.calibrate.file import read_calibration

        camera = read_calibration(out).camera
        H = None if camera is None else camera.homography
    return H


def calibrate_colours_command(args: argparse.Namespace) -> int:
    """`visform calibrate colours SOURCE [--clicks CSV] [--markers FILE] --out FILE`."""
    from visform.io.markers import read_markers
    from visform.io.sources import open_source

    source = open_source(args.source)
    dataset = getattr(source, "dataset", None)
    robots, model = source.robots, dataset.marker if dataset is not None else None
    if getattr(args, "markers", None):
        markers = read_markers(args.markers)
        robots, model = markers.robots, markers.model or model
    if robots is None:
        raise InputError(f"{args.source}: --markers FILE is needed (these frames carry no marker colours)")
    if args.clicks:
        sightings = read_clicks(args.clicks, [r.id for r in robots], source.size)
        where = str(args.clicks)
    elif getattr(source, "dataset", None) is not None:
        sightings = sightings_from_labels(source.dataset.labels, str(args.source))
        if not sightings:
            raise InputError(f"{args.source}: labels.csv: no visible robot to sample")
        where = f"{args.source}: labels.csv"
    else:
        raise InputError(f"{args.source}: --clicks CSV is needed (frame,robot,u,v: where the robots are)")
    frames = _frames(source, {s.frame for s in sightings}, where)
    fit = calibrate_colours(frames, sightings, robots, model, _homography(args.out, source))
    print(report(fit))
    for line in few_pixels(fit):
        sys.stderr.write(f"visform: warning: {line}\n")
    write_table(args.out, "colours", colours_table(fit, str(args.source)))
    if model is not None:       # `visform track --calibration` then knows the model too
        write_table(args.out, "markers", model.to_table())
    print(f"wrote [colours]{'' if model is None else ' and [markers]'} to {args.out}")
    return 0
