"""Fault injection for closed-loop runs, and the record of how the loop recovered.

A scenario may carry a ``[faults]`` table. Every entry is an array of tables
(``[[faults.<kind>]]``; a single ``[faults.<kind>]`` table counts as one entry).
Times are simulated seconds; a window ``[t_on, t_off)`` is active at the control
steps whose time t satisfies ``t_on <= t < t_off``; ``t_off`` left out means until
the end of the run.  Robots are named by their scenario ``id``.  Camera faults
need an image-plane scenario; world faults work on both planes.

```toml
[faults]
tolerance = 2.0                # recovery tolerance: px (image plane; default 2) or m (world; 0.01)

# -- camera faults: they change what the camera sees or what reaches the tracker --
[[faults.occlusion]]           # a hand over one robot: an opaque rectangle drawn over the
robot = 2                      # robot's image footprint in every frame of the window
t_on = 3.0
t_off = 4.0
margin = 8.0                   # px added around the footprint (default 8)
colour = [90, 80, 70]          # RGB (default: dark cloth)

[[faults.frame_drops]]         # each frame is lost with this probability (seeded by the run
probability = 0.3              # seed): it never reaches the tracker, the estimates coast
t_on = 3.0                     # (default 0)
t_off = 5.0

[[faults.latency]]             # extra camera latency the estimator does not know of (the
frames = 3                     # scenario's camera.latency_frames is known and compensated)
t_on = 3.0                     # (default 0)

[[faults.noise]]               # a burst of sensor noise: Gaussian, sigma grey levels
sigma = 20.0
t_on = 3.0
t_off = 3.5

[[faults.lighting]]            # a light switched on or off: frame brightness times gain
gain = 1.5                     # from t_on (until t_off, if given)
t_on = 3.0

# -- world faults: they act on the robots --
[[faults.push]]                # an external impulse at the robot's centre (World.push)
robot = 1
t = 3.0
impulse = [0.08, 0.0]          # N s; world frame [x, y], or [forward, left] with frame = "robot"
frame = "world"                # the wheels do not slip sideways: only the part along the
                               # robot's heading moves it

[[faults.motor]]               # motors weaker (or stronger) than the controller's model:
robot = 3                      # the world's Kv, Kphi times these scales from t_on (default 0)
kv_scale = 0.6                 # until t_off (if given); the controller keeps its model
kphi_scale = 0.6

[[faults.collision]]           # a runaway robot: its commands are lost and it drives into
robot = 1                      # robot `into` (steering on the true poses) from t_on until it
into = 2                       # has touched it for `hold` s, or until t_off
t_on = 3.0
t_off = 6.0                    # (default t_on + 3)
voltage = 8.0                  # V per motor while it runs away (default: controller.u_max)
hold = 0.3                     # s of pushing after the first contact (default 0.3)
```

Recorded in ``summary.json``: ``"faults"``, one object per entry in order of
``t_on``, with its kind, robot, window and parameters and the measured recovery:
``end`` (s; when the fault stopped acting: ``t_off``, ``t`` for a push, the
release for a collision, ``t_on`` for a fault that lasts to the end of the run),
``recovery_s`` (s after ``end`` until the true formation deviation -- the
largest distance of a robot from its desired position, px through the true
camera, or m -- is back within ``tolerance`` and stays there until the next
fault starts or the run ends; 0 when it never left; null when it never came
back), ``deviation_before`` (largest deviation over the second before
``t_on``), ``peak_deviation``, and per kind: ``frames_dropped``;
``frames_coasted`` and ``frames_stopped`` for camera faults (of the robot, or
per robot); ``contact``, ``t_contact`` and ``min_gap_m`` for a collision.
Besides: ``"coasting_frames"`` and ``"stopped_frames"`` (per robot, whole run:
steps with no detection, and steps with none for longer than the estimator
coasts, on which the loop sends the robot 0 V rather than drive it blind) and
``"voltage_guard"`` (voltages the loop's last guard found not finite and set to
0 V, or beyond ``u_max`` and clipped: both should stay 0).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.camera.homography import project
from visform.common.errors import InputError
from visform.common.tables import Table, check_rgb
from visform.sim.scenario import Scenario
from visform.world import footprint

Frame = NDArray[np.uint8]        # (H, W, 3) BGR
Poses = NDArray[np.float64]      # (n, 3) x, y (m), phi (rad)
Voltages = NDArray[np.float64]   # (n, 2) [uR, uL]
Corners = NDArray[np.float64]    # (4, 2) a box's corners in order

INF = float("inf")
CAMERA_KINDS = ("occlusion", "frame_drops", "latency", "noise", "lighting")
KINDS = CAMERA_KINDS + ("push", "motor", "collision")   # camera faults, then world faults
CONTACT_GAP = 1e-3               # m: boxes closer than this touch (pymunk's slop is 0.2 mm)
_STREAMS = 0xFA_0175             # entropy word that keeps fault randomness apart from the renderer's


@dataclass(frozen=True)
class Fault:
    """One ``[[faults.<kind>]]`` entry: `robot` is an index (or None), the window
    [t_on, t_off) (t_off = t_on for instantaneous kinds), `params` its own keys."""

    kind: str
    t_on: float
    t_off: float
    robot: int | None = None
    params: dict[str, Any] = field(default_factory=dict)

    def record(self, ids: tuple[int, ...]) -> dict[str, Any]:
        rec: dict[str, Any] = {"kind": self.kind}
        if self.robot is not None:
            rec["robot"] = ids[self.robot]
        rec["t_on"] = self.t_on
        rec["t_off"] = None if self.t_off == INF else self.t_off
        for k, v in self.params.items():
            rec[k] = ids[v] if k == "into" else (list(v) if isinstance(v, tuple) else v)
        return rec


# -- parsing -------------------------------------------------------------------------------

def parse_faults(data: Any, s: Scenario) -> tuple[tuple[Fault, ...], float]:
    """The faults of a ``[faults]`` table and the recovery tolerance; errors name
    ``file: faults.<kind>[i].<key>``."""
    where = f"{Path(s.source).name or s.name}: faults"
    top = Table(data, where)
    tol = top.float("tolerance", 2.0 if s.plane == "image" else 0.01, positive=True)
    ids = [r.id for r in s.robots]
    faults = []
    for kind in KINDS:
        if not top.has(kind):
            continue
        raw = top.raw(kind)
        entries = [Table(raw, f"{where}.{kind}")] if isinstance(raw, dict) else top.tables(kind)
        if kind in CAMERA_KINDS and s.plane != "image":
            raise InputError(f"{where}.{kind}: a camera fault needs an image-plane scenario "
                             f"(plane = \"image\"), this one is {s.plane!r}")
        faults += [_PARSERS[kind](t, ids, s) for t in entries]
        for t in entries:
            t.done()
    top.done()
    return tuple(sorted(faults, key=lambda f: f.t_on)), tol


def _robot(t: Table, ids: list[int], key: str = "robot") -> int:
    rid = t.int(key)
    if rid not in ids:
        raise InputError(f"{t.where}.{key}: no robot with id {rid} (ids: {ids})")
    return ids.index(rid)


def _window(t: Table, required: bool = False, default_len: float | None = None) -> tuple[float, float]:
    """[t_on, t_off): t_on defaults to 0 unless `required`; t_off to the end of
    the run, or t_on + `default_len`."""
    t_on = t.float("t_on", nonnegative=True) if required else t.float("t_on", 0.0, nonnegative=True)
    t_off = t.float("t_off", None, nonnegative=True)
    if t_off is None:
        t_off = INF if default_len is None else t_on + default_len
    if t_off <= t_on:
        raise InputError(f"{t.where}.t_off: must be > t_on ({t_on:g}), got {t_off:g}")
    return t_on, t_off


def _occlusion(t: Table, ids: list[int], s: Scenario) -> Fault:
    robot = _robot(t, ids)
    t_on, t_off = _window(t, required=True)
    params = {"margin": t.float("margin", 8.0, nonnegative=True, high=1000.0),
              "colour": check_rgb(t.raw("colour", [90, 80, 70]), f"{t.where}.colour")}
    return Fault("occlusion", t_on, t_off, robot, params)


def _frame_drops(t: Table, ids: list[int], s: Scenario) -> Fault:
    p = t.float("probability", low=0.0, high=1.0)
    return Fault("frame_drops", *_window(t), params={"probability": p})


def _latency(t: Table, ids: list[int], s: Scenario) -> Fault:
    k = t.int("frames", low=1, high=100)
    return Fault("latency", *_window(t), params={"frames": k})


def _noise(t: Table, ids: list[int], s: Scenario) -> Fault:
    sigma = t.float("sigma", positive=True, high=100.0)
    return Fault("noise", *_window(t, required=True), params={"sigma": sigma})


def _lighting(t: Table, ids: list[int], s: Scenario) -> Fault:
    gain = t.float("gain", positive=True, high=10.0)
    return Fault("lighting", *_window(t, required=True), params={"gain": gain})


def _push(t: Table, ids: list[int], s: Scenario) -> Fault:
    robot = _robot(t, ids)
    at = t.float("t", nonnegative=True)
    impulse = t.vector("impulse", 2)
    if np.hypot(*impulse) > 10.0:
        raise InputError(f"{t.where}.impulse: at most 10 N s, got {np.hypot(*impulse):g}")
    frame = t.str("frame", "world", choices=("world", "robot"))
    return Fault("push", at, at, robot, {"impulse": tuple(float(j) for j in impulse), "frame": frame})


def _motor(t: Table, ids: list[int], s: Scenario) -> Fault:
    robot = _robot(t, ids)
    params = {k: t.float(k, 1.0, positive=True, high=10.0) for k in ("kv_scale", "kphi_scale")}
    return Fault("motor", *_window(t), robot, params)


def _collision(t: Table, ids: list[int], s: Scenario) -> Fault:
    robot, into = _robot(t, ids), _robot(t, ids, "into")
    if robot == into:
        raise InputError(f"{t.where}.into: a robot cannot collide with itself")
    t_on, t_off = _window(t, required=True, default_len=3.0)
    params = {"into": into,
              "voltage": t.float("voltage", s.controller.u_max, positive=True, high=s.controller.u_max),
              "hold": t.float("hold", 0.3, nonnegative=True)}
    return Fault("collision", t_on, t_off, robot, params)


_PARSERS = {"occlusion": _occlusion, "frame_drops": _frame_drops, "latency": _latency,
            "noise": _noise, "lighting": _lighting, "push": _push, "motor": _motor,
            "collision": _collision}


# -- pure pieces ---------------------------------------------------------------------------

def guard_voltages(u: Voltages, u_max: float) -> tuple[Voltages, int, int]:
    """The last guard before the motors: non-finite voltages become 0 V and
    voltages beyond +-u_max are clipped. Returns (voltages, non-finite count,
    clipped count)."""
    u = np.asarray(u, dtype=float)
    bad = ~np.isfinite(u)
    over = ~bad & (np.abs(u) > u_max)
    if not (bad.any() or over.any()):
        return u, 0, 0
    return np.clip(np.where(bad, 0.0, u), -u_max, u_max), int(bad.sum()), int(over.sum())


def box_gap(a: Corners, b: Corners) -> float:
    """The largest separation of two convex quadrilaterals along their edge
    normals (separating-axis theorem): <= 0 when they overlap, else a lower
    bound of their distance (exact when a corner or face meets a face)."""
    edges = np.concatenate([np.roll(a, -1, axis=0) - a, np.roll(b, -1, axis=0) - b])
    axes = np.column_stack([-edges[:, 1], edges[:, 0]])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    pa, pb = a @ axes.T, b @ axes.T                     # (4, 8) projections
    return float(np.max(np.maximum(pb.min(0) - pa.max(0), pa.min(0) - pb.max(0))))


def pursuit_voltages(me: NDArray, target: NDArray, voltage: float) -> tuple[float, float]:
    """[uR, uL] that turn a robot at pose `me` (3,) toward the point `target` (2,)
    and drive it forward once roughly facing it (a runaway's steering)."""
    d = target - me[:2]
    err = np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - me[2])))
    forward = voltage * max(np.cos(err), 0.0)
    turn = voltage * float(np.clip(err, -1.0, 1.0))
    return (float(np.clip(forward + turn, -voltage, voltage)),
            float(np.clip(forward - turn, -voltage, voltage)))


def deviation(truth_xy: NDArray, desired: NDArray) -> NDArray[np.float64]:
    """(T,) the largest distance of a robot from its desired position, from
    positions (T, n, 2) and desired positions (T, n, 2) in the same units."""
    if len(truth_xy) == 0:
        return np.zeros(0)
    return np.max(np.linalg.norm(truth_xy - desired, axis=2), axis=1)


def recovery_time(t: NDArray, dev: NDArray, end: float, until: float, tol: float) -> float | None:
    """Seconds after `end` until `dev` is within `tol` and stays there for every
    step before `until`; 0 if it never left, None if it is out at the last step."""
    window = np.nonzero((t >= end - 1e-9) & (t < until - 1e-9))[0]
    if len(window) == 0:
        return None
    out = window[dev[window] > tol]
    if len(out) == 0:
        return 0.0
    if out[-1] == window[-1]:
        return None
    return float(t[out[-1] + 1] - end)


# -- the stateful injector -----------------------------------------------------------------

class FaultInjector:
    """Applies a scenario's faults during a run and records them. The loop calls,
    per control step at time t: :meth:`world` (world events), the sensing's
    :meth:`camera` and :meth:`deliver` (image plane), :meth:`guard` on the
    controller's voltages, :meth:`observe`, and :meth:`actuate` for the voltages
    that reach the motors; :meth:`report` at the end. With no faults it only
    guards and counts."""

    def __init__(self, s: Scenario, faults: tuple[Fault, ...] = (), tolerance: float | None = None):
        self.s, self.faults = s, faults
        self.tol = tolerance if tolerance is not None else (2.0 if s.plane == "image" else 0.01)
        self.ids = tuple(r.id for r in s.robots)
        self.H = s.camera.homography() if s.plane == "image" else None
        drop_ss, noise_ss = np.random.SeedSequence([s.seed, _STREAMS]).spawn(2)
        self._drop_rng, self._noise_rng = np.random.default_rng(drop_ss), np.random.default_rng(noise_ss)
        self._of = {k: [(i, f) for i, f in enumerate(faults) if f.kind == k] for k in KINDS}
        kmax = max([f.params["frames"] for _, f in self._of["latency"]], default=0)
        self._frames: deque[Frame] = deque(maxlen=kmax + 1)
        self._done: set[int] = set()                 # instantaneous events applied / windows opened
        self._closed: set[int] = set()
        self._end: dict[int, float] = {}             # when a collision released its robot
        self._contact: dict[int, float] = {}
        self._min_gap: dict[int, float] = {}
        self.dropped = np.zeros(len(faults), dtype=int)
        self.nonfinite = self.clipped = 0
        self._t: list[float] = []
        self._coast: list[NDArray[np.bool_]] = []
        self._stale: list[NDArray[np.bool_]] = []

    @classmethod
    def from_scenario(cls, s: Scenario) -> "FaultInjector":
        if "faults" not in s.extra:
            return cls(s)
        faults, tol = parse_faults(s.extra["faults"], s)
        return cls(s, faults, tol)

    @staticmethod
    def _on(f: Fault, t: float) -> bool:
        return f.t_on - 1e-9 <= t < f.t_off - 1e-9

    # world side ---------------------------------------------------------------------------
    def world(self, world, t: float) -> None:
        """Pushes due at t, and motor changes whose window opens or closes."""
        for i, f in self._of["push"]:
            if i not in self._done and t >= f.t_on - 1e-9:
                j = np.asarray(f.params["impulse"])
                if f.params["frame"] == "robot":
                    c, sn = np.cos(world.poses[f.robot, 2]), np.sin(world.poses[f.robot, 2])
                    j = np.array([c * j[0] - sn * j[1], sn * j[0] + c * j[1]])
                world.push(f.robot, (float(j[0]), float(j[1])))
                self._done.add(i)
        for i, f in self._of["motor"]:
            true = self.s.robots[f.robot].motor
            if i not in self._done and t >= f.t_on - 1e-9:
                world.set_motor(f.robot, replace(true, Kv=true.Kv * f.params["kv_scale"],
                                                 Kphi=true.Kphi * f.params["kphi_scale"]))
                self._done.add(i)
            if i not in self._closed and t >= f.t_off - 1e-9:
                world.set_motor(f.robot, true)
                self._closed.add(i)

    def actuate(self, u: Voltages, poses: Poses, t: float) -> Voltages:
        """The voltages that reach the motors: the controller's, except for a
        runaway robot (collision fault), which drives into its target."""
        if not self._of["collision"]:
            return u
        out = u
        corners = None
        for i, f in self._of["collision"]:
            if not self._on(f, t) or i in self._end:
                continue
            if corners is None:
                corners = footprint(poses, self.s.markers)
            gap = box_gap(corners[f.robot], corners[f.params["into"]])
            self._min_gap[i] = min(self._min_gap.get(i, INF), gap)
            if gap <= CONTACT_GAP and i not in self._contact:
                self._contact[i] = t
            if i in self._contact and t >= self._contact[i] + f.params["hold"] - 1e-9:
                self._end[i] = t
                continue
            out = out.copy() if out is u else out
            out[f.robot] = pursuit_voltages(poses[f.robot], poses[f.params["into"], :2],
                                            f.params["voltage"])
        return out

    # camera side --------------------------------------------------------------------------
    def camera(self, frame: Frame, poses: Poses, t: float) -> Frame:
        """What the camera sees at t: occluders over robots, a lighting step, a
        noise burst (a new array when any is active, else `frame` itself)."""
        occl = [f for _, f in self._of["occlusion"] if self._on(f, t)]
        light = [f for _, f in self._of["lighting"] if self._on(f, t)]
        noise = [f for _, f in self._of["noise"] if self._on(f, t)]
        if not (occl or light or noise):
            return frame
        img = frame.copy()
        if occl:
            corners = footprint(poses, self.s.markers)
            for f in occl:
                uv = project(self.H, corners[f.robot])
                m = f.params["margin"]
                lo, hi = np.floor(uv.min(0) - m), np.ceil(uv.max(0) + m)
                r, g, b = f.params["colour"]
                cv2.rectangle(img, (int(lo[0]), int(lo[1])), (int(hi[0]), int(hi[1])), (b, g, r), -1)
        for f in light:
            cv2.convertScaleAbs(img, dst=img, alpha=f.params["gain"])
        if noise:
            sigma = float(np.hypot.reduce([f.params["sigma"] for f in noise]))
            n = self._noise_rng.standard_normal(img.shape, dtype=np.float32)
            img = np.clip(np.rint(img + sigma * n), 0, 255).astype(np.uint8)
        return img

    def deliver(self, frame: Frame, t: float) -> Frame | None:
        """The frame that reaches the tracker at t: delayed by any latency fault,
        or None when it is dropped."""
        if self._of["latency"]:
            self._frames.append(frame.copy())
            k = max([f.params["frames"] for _, f in self._of["latency"] if self._on(f, t)], default=0)
            frame = self._frames[max(0, len(self._frames) - 1 - k)]
        lost = False
        for i, f in self._of["frame_drops"]:
            if self._on(f, t) and self._drop_rng.random() < f.params["probability"]:
                self.dropped[i] += 1
                lost = True
        return None if lost else frame

    # guard and record ---------------------------------------------------------------------
    def guard(self, u: Voltages) -> Voltages:
        """:func:`guard_voltages` with the controller's limit, counted."""
        u, bad, over = guard_voltages(u, self.s.controller.u_max)
        self.nonfinite += bad
        self.clipped += over
        return u

    def observe(self, t: float, coasting: NDArray[np.bool_] | None,
                stale: NDArray[np.bool_] | None = None) -> None:
        """The estimator's flags (n,) at t: coasting (no detection this step) and
        stale (none for longer than it coasts: the robot is stopped); None:
        ideal sensing."""
        none = np.zeros(self.s.n, bool)
        self._t.append(t)
        self._coast.append(none if coasting is None else np.asarray(coasting, bool))
        self._stale.append(none if stale is None else np.asarray(stale, bool))

    def report(self, t: NDArray, truth: NDArray) -> dict[str, Any]:
        """The summary's ``faults``, ``coasting_frames`` and ``voltage_guard``
        from the log's times (T,) and true poses (T, n, 3)."""
        s = self.s
        dev = self.deviations(t, truth)
        coast = np.array(self._coast).reshape(-1, s.n)
        stale = np.array(self._stale).reshape(-1, s.n)
        t_run = float(t[-1]) + s.timing.control_dt if len(t) else 0.0
        starts = sorted(f.t_on for f in self.faults)
        records = []
        for i, f in enumerate(self.faults):
            rec = f.record(self.ids)
            end = self._end.get(i, f.t_off)
            if end >= t_run:
                end = f.t_on               # lasts to the end: how it settles with the fault on
            until = min([x for x in starts if x > end + 1e-9] + [t_run])
            before = (t >= f.t_on - 1.0) & (t < f.t_on)
            during = (t >= f.t_on) & (t < until)
            rec.update(end=end, tolerance=self.tol, units=s.units,
                       recovery_s=recovery_time(t, dev, end, until, self.tol),
                       deviation_before=float(dev[before].max()) if before.any() else None,
                       peak_deviation=float(dev[during].max()) if during.any() else None)
            seen = np.array(self._t)
            if f.kind in CAMERA_KINDS and len(coast):
                rows = (seen >= f.t_on - 1e-9) & (seen < f.t_off - 1e-9)
                for key, flags in (("frames_coasted", coast[rows]), ("frames_stopped", stale[rows])):
                    rec[key] = int(flags[:, f.robot].sum()) if f.robot is not None \
                        else [int(c) for c in flags.sum(axis=0)]
            if f.kind == "frame_drops":
                rec["frames_dropped"] = int(self.dropped[i])
            if f.kind == "collision":
                rec["contact"] = i in self._contact
                rec["t_contact"] = self._contact.get(i)
                rec["min_gap_m"] = self._min_gap.get(i)
            records.append(rec)
        return {"faults": records,
                "coasting_frames": [int(c) for c in coast.sum(axis=0)] if len(coast) else [0] * s.n,
                "stopped_frames": [int(c) for c in stale.sum(axis=0)] if len(stale) else [0] * s.n,
                "voltage_guard": {"nonfinite": self.nonfinite, "clipped": self.clipped}}

    def deviations(self, t: NDArray, truth: NDArray) -> NDArray[np.float64]:
        """(T,) formation deviation of the true poses (T, n, 3): px through the
        true camera on the image plane, m on the world plane."""
        if len(t) == 0:
            return np.zeros(0)
        xy = truth[..., :2]
        if self.H is not None:
            xy = project(self.H, xy.reshape(-1, 2)).reshape(xy.shape)
        f = self.s.formation
        desired = f.desired[None] + f.velocity[None, None] * np.asarray(t)[:, None, None]
        return deviation(xy, desired)
