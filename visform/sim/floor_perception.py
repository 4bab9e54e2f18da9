"""Floor perception: the frames of several cameras over one floor in, one
world-plane estimate per robot out.

Per camera: its own tracker (raw pixels), its calibrated lens (undistortion to
ideal pixels) and its calibrated floor homography (ideal pixels -> metres).
The cameras' floor measurements of a robot are then fused into one:

- **weights by place in the view.** Each camera's weight is the inverse
  variance of its floor position for a fixed pixel noise, ``|det d(raw)/d(floor)|``
  (raw pixels per square metre: lower where the lens compresses its edges or
  perspective stretches the floor), times a ramp that falls smoothly
  (smoothstep) to zero towards the frame's border: zero where the robot's
  marks reach within a few pixels of it, one from :data:`BORDER_RAMP` of the
  frame's smaller side further in. A camera thus hands a robot over with its
  weight already near zero: the fused pose moves by that weight times the
  cameras' disagreement (a few micrometres for a 3 mm disagreement), not by
  the disagreement.
- **latency.** Each camera's measurement is advanced by its known latency
  along the track's rates, so cameras of different latencies agree.
- **headings** fuse as the weighted circular mean.

The fused poses feed one alpha-beta filter in metres (the scenario's gain
rules); a robot seen by no camera coasts on it, and after ``max_coast`` its
track is stale (held, rates zeroed), as with one camera.

Each camera searches its whole frame only for the robots that may be in its
view: those predicted inside it, and those no camera tracks. A robot known to
be elsewhere costs a camera nothing.

The part of a floor that no calibrated view covers: :mod:`visform.camera.coverage`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from visform.camera.coverage import front_sign
from visform.camera.lens import jacobian_det
from visform.common.errors import InputError
from visform.common.rig import CameraRig, Rig
from visform.common.stage_clock import NO_CLOCK, StageClock
from visform.common.types import Frame, Mask, Poses
from visform.estimation.alphabeta import FilteredPoses
from visform.estimation.spec import EstimationSpec
from visform.vision.tracker import Detections, Tracker
from visform.vision.tracker_setup import make_tracker

BORDER_RAMP = 0.1    # of the frame's smaller side: the band over which a camera's weight rises from 0 to 1
BORDER_PAD = 3.0     # px beyond the marks' reach where the weight is still 0
FLOOR_WEIGHT = 1e-3  # of a camera's weight kept at its border (a robot seen there alone is still measured)
GATE_M = 0.05        # m: a detection this far from its robot's predicted track (plus GATE_SPEED m/s of
GATE_SPEED = 0.3     # the time since it was last seen) is someone else's, and so is one turned by GATE_TURN
GATE_TURN = np.pi / 2
HANDOVER_WEIGHT = 0.25   # a robot's main camera changes when it keeps less than this share of the weight


@dataclass(frozen=True)
class FloorEstimate:
    """One step's floor perception of n robots through k cameras.

    ``detections[c]``: camera c's raw detections (its raw frame's pixels, for
    overlays); ``camera_poses`` (k, n, 3): each camera's floor pose of each
    robot (m, rad; NaN where it saw none), brought to the estimate's time by
    its known latency; ``seen`` (n, k): which cameras saw each robot;
    ``weights`` (n, k): the fusion weights (each seen row sums to 1);
    ``measured`` (n, 3): the fused floor poses (NaN: seen by none);
    ``filtered``: the alpha-beta filter's poses and rates in metres."""

    detections: tuple[Detections, ...]
    camera_poses: np.ndarray
    seen: np.ndarray
    weights: np.ndarray
    measured: Poses
    filtered: FilteredPoses

    @property
    def world(self) -> np.ndarray:
        """(n, 6): measured x, y, theta then filtered x_f, y_f, theta_f, as a
        one-camera :class:`visform.sim.perception.Estimate`'s ``world``."""
        return np.column_stack([self.measured, self.filtered.pose])


@dataclass(frozen=True)
class FloorCamera:
    """One camera as the fusion reads it: its tracker and its calibration."""

    tracker: Tracker
    rig: CameraRig

    @property
    def lens(self):
        return self.rig.lens


class FloorPerception:
    """The fused floor perception of `cameras` (each a :class:`FloorCamera`,
    every one with a calibrated homography in the one floor frame) for frames
    arriving every `dt` s; `estimation`: the filter's gain rules and
    ``max_coast``; `clock` times the trackers ("track"), the fusion ("fuse")
    and the filter ("filter")."""

    def __init__(self, cameras: Sequence[FloorCamera], dt: float,
                 estimation: EstimationSpec = EstimationSpec(), clock: StageClock | None = None):
        if not cameras:
            raise ValueError("FloorPerception: no cameras")
        n = {c.tracker.n for c in cameras}
        if len(n) != 1:
            raise ValueError("FloorPerception: the cameras' trackers follow different robots")
        self.n = n.pop()
        self.cameras = tuple(cameras)
        self.k = len(self.cameras)
        for c in self.cameras:
            if c.rig.homography is None:
                raise InputError(f"camera {c.rig.id}: no calibrated homography (several cameras over one floor "
                                 "need a calibration file with one per camera, in one floor frame)", "calibration")
        self.dt = float(dt)
        self.clock = clock or NO_CLOCK
        self.filter = estimation.pose_filter(self.n, self.dt)
        self.max_coast = estimation.max_coast
        self.max_gap = int(math.ceil(estimation.max_coast / dt)) + 1
        H = np.stack([np.asarray(c.rig.homography, float) for c in self.cameras])     # (k, 3, 3) floor -> ideal
        self.H = H
        self.H_inv = np.linalg.inv(H)
        self.lag = np.array([c.rig.latency_frames / c.rig.fps for c in self.cameras])   # s
        self.size = np.array([c.rig.size for c in self.cameras], float)                  # (k, 2) W, H
        self.ramp = BORDER_RAMP * self.size.min(axis=1)                                   # (k,) px
        self._per_ramp = 1.0 / self.ramp[:, None]
        self._far_edge = self.size[:, None, :] - 0.5                                     # (k, 1, 2)
        self.front = np.array([front_sign(h, s) for h, s in zip(H, self.size)])         # w's sign ahead
        self._lenses = [c for c, cam in enumerate(self.cameras) if cam.lens is not None]
        self._lagged = bool(self.lag.any())
        self._nan = np.full((self.n, 3), np.nan)
        self._missed = Detections(np.zeros(self.n, bool), np.full((self.n, 2), np.nan), np.full(self.n, np.nan))
        self.frames = np.zeros(self.k, int)            # frames delivered, per camera
        self.missing = np.zeros(self.k, int)           # steps without a frame, per camera
        self.detections = np.zeros(self.k, int)        # robot detections, per camera
        self.rejected = np.zeros(self.k, int)          # detections far from the robot's fused track, per camera
        self.handovers = np.zeros(self.n, int)         # changes of each robot's main camera
        self._main = np.full(self.n, -1)

    @classmethod
    def of_rig(cls, rig: Rig, dt: float, estimation: EstimationSpec = EstimationSpec(),
               clock: StageClock | None = None) -> "FloorPerception":
        """The floor perception of every camera of `rig`, in its order (each
        tracker takes the marks' size and the view's handedness from its
        camera's calibrated homography)."""
        cams = [FloorCamera(make_tracker(rig.colours, c.size, rig.marker, c.homography, rig.colour_classes,
                                         c.roi), c) for c in rig.cameras]
        return cls(cams, dt, estimation, clock)

    # -- per step ---------------------------------------------------------------------------
    def update(self, frames: Sequence[Frame | None], missing: int = 0) -> FloorEstimate:
        """The estimate after one frame of each camera, in the cameras' order
        (None: that camera's frame did not come; its robots are measured by the
        others, or coast); `missing` whole steps were lost before (the filter
        coasts over them first)."""
        if len(frames) != self.k:
            raise ValueError(f"FloorPerception.update: {len(frames)} frames for {self.k} cameras")
        for _ in range(min(missing, self.max_gap)):
            self.filter.update(self._nan, self._missed.detected)
        search = self._search_masks()
        dets = []
        for c, (cam, frame) in enumerate(zip(self.cameras, frames)):
            if frame is None:
                self.missing[c] += 1
                dets.append(self._missed)
                continue
            self.frames[c] += 1
            d = self.clock.timed("track", cam.tracker.update, frame, search[c])
            self.detections[c] += int(np.count_nonzero(d.detected))
            dets.append(d)
        poses, seen, weights, fused, rejected = self.clock.timed("fuse", self._fuse, dets)
        for c, cam in enumerate(self.cameras):
            if rejected[c].any():
                cam.tracker.forget(rejected[c])
                self.rejected[c] += int(np.count_nonzero(rejected[c]))
        f = self.clock.timed("filter", self.filter.update, fused, seen.any(axis=1))
        self._count_handovers(weights, seen.any(axis=1))
        return FloorEstimate(tuple(dets), poses, seen, weights, fused, f)

    def _search_masks(self) -> np.ndarray:
        """(k, n): the robots each camera searches its frame for when it does
        not track them: those predicted in its view, and those no track holds."""
        f = self.filter
        live = f.started & (f.age + self.dt <= self.max_coast)
        out = np.ones((self.k, self.n), bool)
        if not live.any():
            return out
        xy = f.gh.predict()[live, :2]
        raw, ahead = self._to_raw(xy)
        inside = ahead & (raw[..., 0] >= 0) & (raw[..., 1] >= 0) \
            & (raw[..., 0] <= self.size[:, None, 0] - 1) & (raw[..., 1] <= self.size[:, None, 1] - 1)
        out[:, live] = inside
        return out

    def _to_raw(self, xy: np.ndarray) -> tuple[np.ndarray, Mask]:
        """Floor points (m, 2) in every camera's raw pixels (k, m, 2), and
        whether each lies in front of the camera (k, m)."""
        H = self.H[:, None]                                                # (k, 1, 3, 3)
        q = xy[:, :1] * H[..., 0] + xy[:, 1:] * H[..., 1] + H[..., 2]       # (k, m, 3)
        w = q[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = q[..., :2] / w[..., None]
        for c, cam in enumerate(self.cameras):
            if cam.lens is not None:
                ok = np.isfinite(uv[c]).all(axis=1)
                if ok.any():
                    uv[c, ok] = cam.lens.distort(uv[c, ok])
        return uv, w * self.front[:, None] > 0

    def _fuse(self, dets: Sequence[Detections]) -> tuple[np.ndarray, np.ndarray, np.ndarray, Poses, np.ndarray]:
        """Each camera's floor poses (k, n, 3), which saw whom (n, k), the
        normalised weights (n, k), the fused poses (n, 3) and the detections
        rejected (k, n): away from the robot's live track by more than
        GATE_M (plus GATE_SPEED times its age) or GATE_TURN in heading (a
        camera's first sighting of a reversed twin taken for the other)."""
        seen = np.stack([d.detected for d in dets])                        # (k, n)
        uv = np.stack([d.uv for d in dets])                                # (k, n, 2) raw px
        heading = np.stack([d.heading for d in dets])
        ideal_uv, ideal_heading, lens_det = uv, heading, 1.0
        if self._lenses:
            ideal_uv, ideal_heading, lens_det = uv.copy(), heading.copy(), np.ones(seen.shape)
            for c in self._lenses:
                hit = seen[c]
                if hit.any():
                    lens = self.cameras[c].lens
                    ideal = lens.undistort_poses(np.column_stack([uv[c, hit], heading[c, hit]]))
                    ideal_uv[c, hit], ideal_heading[c, hit] = ideal[:, :2], ideal[:, 2]
                    lens_det[c, hit] = np.abs(jacobian_det(lens.K, lens.D, lens.model, ideal[:, :2]))
        xy, cos, sin, px_per_m2 = _floor_poses(self.H_inv, ideal_uv, ideal_heading)
        f = self.filter
        if self._lagged:                                                   # to the estimate's time
            rates = np.where(f.started[:, None], f.gh.dx, 0.0)
            xy = xy + self.lag[:, None, None] * rates[None, :, :2]
            turn = self.lag[:, None] * rates[None, :, 2]
            cos, sin = cos * np.cos(turn) - sin * np.sin(turn), sin * np.cos(turn) + cos * np.sin(turn)
        rejected = self._gate(xy, cos, sin) & seen
        ok = seen & ~rejected
        weight = px_per_m2 * lens_det * (self._border_ramp(uv) + FLOOR_WEIGHT)
        weight = np.where(ok & np.isfinite(weight), weight, 0.0)
        total = weight.sum(axis=0)                                         # (n,)
        any_seen = total > 0
        wn = weight / np.where(any_seen, total, 1.0)
        xy0 = np.where(ok[..., None], xy, 0.0)
        fused = np.full((self.n, 3), np.nan)
        fused[any_seen, :2] = (wn[..., None] * xy0).sum(axis=0)[any_seen]
        c_sum = (wn * np.where(ok, cos, 0.0)).sum(axis=0)
        s_sum = (wn * np.where(ok, sin, 0.0)).sum(axis=0)
        fused[any_seen, 2] = np.arctan2(s_sum, c_sum)[any_seen]
        poses = np.full(xy.shape[:2] + (3,), np.nan)
        poses[ok, :2] = xy[ok]
        poses[ok, 2] = np.arctan2(sin[ok], cos[ok])
        return poses, (weight > 0).T, wn.T, fused, rejected

    def _gate(self, xy: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
        """(k, n): floor poses (positions (k, n, 2), headings' cos and sin) too
        far from their robot's live track's prediction."""
        f = self.filter
        gap = f.age + self.dt
        live = f.started & (gap <= self.max_coast)
        if not live.any():
            return np.zeros(cos.shape, bool)
        pred = f.gh.predict()
        d = xy - pred[None, :, :2]
        with np.errstate(invalid="ignore"):
            far = d[..., 0] ** 2 + d[..., 1] ** 2 > (GATE_M + GATE_SPEED * gap) ** 2
            turned = cos * np.cos(pred[:, 2]) + sin * np.sin(pred[:, 2]) < np.cos(GATE_TURN)
        return (far | turned) & live[None]

    def _border_ramp(self, uv: np.ndarray) -> np.ndarray:
        """(k, n): 0 to 1 with each raw detection's distance from its frame's
        border, beyond the reach of the robot's marks (its tracker's learned
        spacing and mark extent; NaN uv: 0)."""
        d = np.minimum(uv + 0.5, self._far_edge - uv).min(axis=2)          # px to the nearest border
        x = (d - self._reach()) * self._per_ramp
        x = np.fmin(np.fmax(x, 0.0), 1.0)                                  # fmax: NaN -> 0
        return x * x * (3.0 - 2.0 * x)

    def _reach(self) -> np.ndarray:
        """(k, n) px from each robot's centre to its marks' far ends in each
        view, as that camera's tracker learned them (not yet learned: the
        largest it learned, else 0), plus BORDER_PAD."""
        g = np.stack([c.tracker.geom for c in self.cameras])               # (k, n, 4)
        reach = (g[..., 0] + g[..., 3]) * 0.5
        fill = np.fmax(np.fmax.reduce(reach, axis=1), 0.0)                  # all NaN -> 0
        return np.where(reach == reach, reach, fill[:, None]) + BORDER_PAD

    def _count_handovers(self, weights: np.ndarray, seen: Mask) -> None:
        """A robot's main camera changes (a handover) when the one it had keeps
        less than HANDOVER_WEIGHT of its weight (hysteresis: no count for a robot
        resting where two views weigh alike)."""
        held = np.take_along_axis(weights, np.maximum(self._main, 0)[:, None], axis=1)[:, 0]
        change = seen & ((self._main < 0) | (held < HANDOVER_WEIGHT))
        main = np.where(change, np.argmax(weights, axis=1), self._main)
        self.handovers += change & (self._main >= 0) & (main != self._main)
        self._main = main

    def report(self) -> dict:
        """The summary's keys: per camera its frames, steps without one,
        detections and detections rejected by the gate; per robot its
        handovers (changes of the camera weighing most)."""
        return {"cameras": [{"id": c.rig.id, "frames": int(f), "frames_missing": int(m), "detections": int(d),
                             "rejected": int(r)}
                            for c, f, m, d, r in zip(self.cameras, self.frames, self.missing, self.detections,
                                                     self.rejected)],
                "handovers": [int(h) for h in self.handovers]}


def _floor_poses(H_inv: np.ndarray, uv: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, ...]:
    """Ideal image points (k, n, 2) and headings (k, n) through each camera's
    ideal -> floor map H_inv (k, 3, 3): floor points (k, n, 2), the floor
    headings' cos and sin (k, n) (through the map's local Jacobian) and the
    ideal pixels per square metre there (k, n), 1 / |det J|."""
    Hx, Hy, Hc = H_inv[:, None, :, 0], H_inv[:, None, :, 1], H_inv[:, None, :, 2]     # (k, 1, 3) columns
    q = uv[..., :1] * Hx + uv[..., 1:] * Hy + Hc
    w = q[..., 2]
    xy = q[..., :2] / w[..., None]
    A, h = H_inv[:, None, :2, :2], H_inv[:, None, 2, :2]                 # (k, 1, 2, 2), (k, 1, 2)
    J = (A - xy[..., :, None] * h[..., None, :]) / w[..., None, None]     # (k, n, 2, 2) d(floor)/d(ideal)
    c, s = np.cos(heading), np.sin(heading)
    dx, dy = J[..., 0, 0] * c + J[..., 0, 1] * s, J[..., 1, 0] * c + J[..., 1, 1] * s
    with np.errstate(divide="ignore", invalid="ignore"):
        norm = np.hypot(dx, dy)
        det = np.abs(J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0])
        return xy, dx / norm, dy / norm, 1.0 / det
