"""Why the tracker did not find a robot: the first of its acquisition stages
that loses it.

Only for robots a frame did not report (`visform track --explain`), so the
tracker's own path is untouched: the frame is classified at full resolution
with the tracker's lookup table, and the robot's two colours go through the
stages of the tracker's full-frame search with its parameters and what it has
learned (visform.vision.tracker), in order:

- ``colour``: no pixel of the mark's colour class in the frame;
- ``size``: no blob of that colour of a mark's area (``edge`` when the
  nearest-sized one is cut by the frame's edge);
- ``shape``: none filled like a mark (a disc: round enough);
- ``pairing``: no front and back blobs at the marker's spacing (or, for
  bars, parallel and across the line joining them), or the blobs that fit
  are another robot's marks;
- ``area-ratio``: pairs at the right spacing, but their areas disagree with
  the model's front/back ratio;
- ``body`` (bars): the body between the bars is not darker than them;
  ``isolation`` (dots, halves): too much else coloured around the pair;
- ``hidden``, ``edge``: a pair passes, but the full-resolution measurement
  finds its marks too small against the areas learned for the robot (both
  marks; a disc, which cannot be rebuilt from its partner, alone), or cut by
  the frame's edge; ``measure``: it rejects the pair otherwise (spacing,
  turn);
- ``roi``: the robot passes every stage only where the region of interest
  excludes it;
- ``search``: it passes every stage here (the tracker's decimated search
  missed it, or another lost robot took its marks first).

A stage that concerns one mark names it (front or back).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from visform.common.types import Frame
from visform.vision import blobs as bl
from visform.vision.colours import classify
from visform.vision.tracker import Tracker, _eigen, _sample


STAGES = ("colour", "size", "shape", "pairing", "area-ratio", "body", "isolation", "hidden", "edge",
          "measure", "roi", "search")


@dataclass(frozen=True)
class Why:
    """The stage that lost a robot, the mark it concerns (front, back or
    None) and one line saying what was seen."""

    stage: str
    mark: str | None
    text: str

    @property
    def code(self) -> str:
        """``stage`` or ``stage:mark``, as poses.csv's ``lost`` column has it."""
        return self.stage if self.mark is None else f"{self.stage}:{self.mark}"


def explain(tracker: Tracker, frame: Frame, robots: Sequence[int]) -> list[Why]:
    """Why each of `robots` (indices into tracker.robots) is not found in
    `frame`, which the tracker has just been updated with."""
    if not len(robots):
        return []
    light = getattr(tracker, "light", None)      # the tracker's correction of uneven light, when it has one
    classes = classify(frame if light is None else light.correct(frame, 1), tracker.lut)
    inside = None if tracker.roi is None else classes * tracker.roi
    out = []
    for r in robots:
        why = _stages(tracker, frame, inside if inside is not None else classes, int(r))
        if inside is not None and why.stage != "search":
            free = _stages(tracker, frame, classes, int(r))
            if STAGES.index(free.stage) > STAGES.index(why.stage) or free.stage == "search":
                why = Why("roi", None, f"outside the region of interest ({why.text} inside it)")
        out.append(why)
    return out


def _gates(t: Tracker) -> tuple[float, float, float, float, float | None]:
    """The search's gates for blobs at full resolution, as Tracker._acquire sets
    them: smallest and largest mark area (px), spacing ratio and its tolerance,
    and the spacing (px) when only the model's is known."""
    p = t.params
    known = np.isfinite(t.geom).all(axis=1)
    if not known.any() and t.expected is None:
        return p.min_area_px, np.inf, t._ratio, p.ratio_tol_prior, None
    g = t.geom[known] if known.any() else t.expected[None]
    ratio = float(np.median(g[:, 0] / np.sqrt(g[:, 1:3].mean(axis=1))))
    amin, amax = max(p.min_area_px, p.area_lo * float(g[:, 1:3].min())), np.inf
    if not t.bars:
        amin = max(amin, p.size_lo * float(g[:, 1:3].min()))
        amax = p.size_hi * float(g[:, 1:3].max())
    return amin, amax, ratio, p.ratio_tol, None if known.any() else float(g[0, 0])


def _stages(t: Tracker, frame: Frame, classes: NDArray[np.uint8], r: int) -> Why:
    """The first stage of the search that robot `r` fails on `classes` (the
    frame's class image), or ``search`` when it fails none."""
    p = t.params
    names = ("front", "back")
    cls = t.cls[r]
    h, w = classes.shape
    masks = np.zeros((2, h + 1, w), bool)
    masks[:, :-1] = classes[None] == cls[:, None, None]
    for k in range(2):
        if not masks[k].any():
            rgb = list(getattr(t.robots[r], names[k]))
            return Why("colour", names[k], f"no pixel of its {names[k]} colour {rgb} (class {cls[k]})")
    b = bl.blobs(masks, small=False)
    ev = _eigen(bl.second_moments(b))
    fill = b.area / np.maximum(12.0 * np.sqrt(ev[:, 0] * ev[:, 1]), 1e-9)
    box = b.box()
    edge = (box[:, 0] <= 0) | (box[:, 1] >= w - 1) | (box[:, 2] <= 0) | (box[:, 3] >= h - 1)
    amin, amax, ratio, ratio_tol, spacing = _gates(t)
    sized = (b.area >= amin) & (b.area <= amax)
    shaped = sized & ((b.area < 15) | edge | ((fill > 0.6) & (fill < 1.4)))
    if not t.bars and t._round:
        shaped &= (b.area < 15) | edge | (ev[:, 0] <= p.round_axis * ev[:, 1])
    for k in range(2):
        own = b.patch == k
        if not (sized & own).any():
            a = b.area[own]
            near = np.argmin(np.abs(np.log(a / np.sqrt(amin * min(amax, 1e9)))))
            if edge[own][near]:
                return Why("edge", names[k], f"its {names[k]} mark is cut by the frame's edge "
                                             f"({a[near]:.0f} px seen, {amin:.0f}-{amax:.0f} expected)")
            return Why("size", names[k], f"no {names[k]} blob of {amin:.0f}-{amax:.0f} px "
                                         f"(nearest in size {a[near]:.0f} px)")
        if not (shaped & own).any():
            return Why("shape", names[k], f"no {names[k]} blob of a mark's size is shaped like a mark")
    i, j = np.flatnonzero(shaped & (b.patch == 0)), np.flatnonzero(shaped & (b.patch == 1))
    ci, cj = b.centroid[i], b.centroid[j]
    d = ci[:, None] - cj[None]
    dist = np.hypot(d[..., 0], d[..., 1])
    ai, aj = b.area[i][:, None], b.area[j][None]
    cut = edge[i][:, None] | edge[j][None]
    ref = np.where(cut, np.maximum(ai, aj), (ai + aj) / 2)
    with np.errstate(divide="ignore"):
        off = np.abs(np.log(dist / (np.sqrt(ref) * ratio if spacing is None else spacing)))
        log_area = np.log(ai / aj) - (0.0 if t.bars else t._log_area)
    spaced = off <= np.log(ratio_tol)
    want = (np.sqrt(ref) * ratio) if spacing is None else np.full_like(dist, spacing)
    if not spaced.any():
        q = np.unravel_index(np.argmin(off), off.shape)
        return Why("pairing", None, f"no front and back blobs at the marker's spacing (nearest "
                                    f"{dist[q]:.1f} px apart, {want[q]:.1f} px expected)")
    tol = np.log(p.bar_area_ratio if t.bars else p.mark_area_tol)
    ok = spaced & ((np.abs(log_area) <= tol) | cut)
    if not ok.any():
        q = np.unravel_index(np.argmin(np.where(spaced, np.abs(log_area), np.inf)), off.shape)
        return Why("area-ratio", None, f"front/back areas {ai[q[0], 0]:.0f}/{aj[0, q[1]]:.0f} px disagree with "
                                       f"the model's ratio {np.exp(0.0 if t.bars else t._log_area):.2f}")
    elong = (ev[:, 0] > 3.0 * ev[:, 1]) & ~edge
    join = np.arctan2(-d[..., 1], -d[..., 0])
    both = elong[i][:, None] & elong[j][None]
    par = np.abs(np.sin(ev[i, 2][:, None] - ev[j, 2][None]))
    across = np.maximum(np.abs(np.cos(ev[i, 2][:, None] - join)), np.abs(np.cos(ev[j, 2][None] - join)))
    ok &= ~both | ((par < 0.4) & (across < 0.45))
    if not ok.any():
        return Why("pairing", None, "front and back blobs at the spacing are not parallel bars across the "
                                    "line joining them")
    qi, qj = np.nonzero(ok)
    fi, bj = ci[qi], cj[qj]
    if t.dark_body:
        px = _sample(frame, np.concatenate([(fi + bj) / 2, fi, bj])).max(axis=1)
        q = len(qi)
        good = px[:q] < p.body_dark * np.minimum(px[q:2 * q], px[2 * q:])
        stage, text = "body", "the body between its bars is not darker than them"
    else:
        good = t._isolated(frame, fi, bj, np.full(len(qi), cls[0]), np.full(len(qi), cls[1]))
        stage, text = "isolation", "too much else coloured around its marks (another tag, clutter)"
    if not good.any():
        return Why(stage, None, text)
    qi, qj = qi[good], qj[good]
    taken = _taken(t, r, ci[qi], cj[qj])
    if taken.all():
        return Why("pairing", None, "the blobs that fit are marks of a robot found in this frame")
    best = np.argmin(np.where(taken, np.inf, off[qi, qj] + np.abs(log_area[qi, qj])))
    fi, bj = i[qi[best]], j[qj[best]]
    return _measured(t, frame, r, b.centroid[[fi, bj]], b.area[[fi, bj]], 2 * np.sqrt(3 * ev[[fi, bj], 0].max()),
                     bool(edge[fi] or edge[bj]))


def _taken(t: Tracker, r: int, front: NDArray, back: NDArray) -> NDArray[np.bool_]:
    """Which candidate pairs (fronts, backs (q, 2)) use a blob within 3 px of a
    mark of the same class of another robot found in this frame."""
    other = np.flatnonzero(t.tracked & (np.arange(t.n) != r))
    if not len(other):
        return np.zeros(len(front), bool)
    half = t.geom[other, 0] / 2
    a = t.pose[other, 2]
    step = np.column_stack([np.cos(a), np.sin(a)]) * half[:, None]
    marks = np.stack([t.pose[other, :2] + step, t.pose[other, :2] - step], axis=1).reshape(-1, 2)
    mcls = t.cls[other].ravel()
    hit = np.zeros(len(front), bool)
    for pts, c in ((front, t.cls[r, 0]), (back, t.cls[r, 1])):
        same = marks[mcls == c]
        if len(same):
            dd = pts[:, None] - same[None]
            hit |= (np.hypot(dd[..., 0], dd[..., 1]) < 3.0).any(axis=1)
    return hit


def _measured(t: Tracker, frame: Frame, r: int, pair: NDArray, areas: NDArray, length: float, cut: bool) -> Why:
    """The full-resolution measurement of robot `r` at a candidate pair of
    marks (front, back centroids (2, 2), areas (2,), the longer mark's length
    px), as the search makes it: ``search`` when it passes, else why not."""
    front, back = pair
    af, ab = areas
    fb = front - back
    coarse = np.array([[np.hypot(*fb), af, ab, length + 1]])
    ok, _, _ = t._measure(frame, np.array([r]), np.stack([front, back])[None], 3.0, coarse, np.log(1.4),
                          np.array([np.arctan2(fb[1], fb[0])]), np.radians(30.0), t.geom[[r]])
    if ok[0]:
        mid = (front + back) / 2
        return Why("search", None, f"found at full resolution at ({mid[0]:.1f}, {mid[1]:.1f}): missed by the "
                                   "decimated search, or its marks went to another lost robot")
    learned = t.geom[r, 1:3]
    if np.isfinite(learned).all():
        frac = np.array([af, ab]) / learned
        small = frac < t.params.hidden_fraction
        if small.all() or (small.any() and not t._rebuild):
            k = int(np.argmin(frac))
            mark = None if small.all() else ("front", "back")[k]
            what = "both marks" if small.all() else f"its {mark} mark"
            return Why("hidden", mark, f"{what} under {t.params.hidden_fraction:.0%} of the learned area "
                                       f"({af:.0f} and {ab:.0f} px of {learned[0]:.0f} and {learned[1]:.0f}): "
                                       "partly hidden, or paler here than where it was learned")
    if cut:
        return Why("edge", None, "its marks are cut by the frame's edge")
    return Why("measure", None, "the full-resolution measurement rejects the pair (spacing or turn)")
