"""The ``[faults]`` table of a scenario, parsed whole at load time.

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

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from visform.common.errors import InputError
from visform.common.tables import Table, check_rgb

INF = float("inf")
CAMERA_KINDS = ("occlusion", "frame_drops", "latency", "noise", "lighting")
KINDS = CAMERA_KINDS + ("push", "motor", "collision")   # camera faults, then world faults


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

@dataclass(frozen=True)
class FaultsSpec:
    """A scenario's faults in order of ``t_on`` and the recovery tolerance
    (control-plane units)."""

    faults: tuple[Fault, ...] = ()
    tolerance: float = 0.01

    def of(self, *kinds: str) -> list[tuple[int, Fault]]:
        """(index, fault) of the given kinds, in order."""
        return [(i, f) for i, f in enumerate(self.faults) if f.kind in kinds]

    @classmethod
    def none(cls, plane: str) -> "FaultsSpec":
        return cls((), default_tolerance(plane))

    @classmethod
    def from_table(cls, top: Table, plane: str, ids: list[int], u_max: float) -> "FaultsSpec":
        """Errors name ``file: faults.<kind>[i].<key>``."""
        ctx = _Context(plane, u_max)
        tol = top.float("tolerance", default_tolerance(plane), positive=True)
        faults = []
        for kind in KINDS:
            if not top.has(kind):
                continue
            raw = top.raw(kind)
            entries = [Table(raw, f"{top.where}.{kind}")] if isinstance(raw, dict) else top.tables(kind)
            if kind in CAMERA_KINDS and plane != "image":
                raise InputError(f"{top.where}.{kind}: a camera fault needs an image-plane scenario "
                                 f"(plane = \"image\"), this one is {plane!r}")
            faults += [_PARSERS[kind](t, ids, ctx) for t in entries]
            for t in entries:
                t.done()
        top.done()
        return cls(tuple(sorted(faults, key=lambda f: f.t_on)), tol)


def default_tolerance(plane: str) -> float:
    return 2.0 if plane == "image" else 0.01


@dataclass(frozen=True)
class _Context:
    plane: str
    u_max: float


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


def _occlusion(t: Table, ids: list[int], ctx: _Context) -> Fault:
    robot = _robot(t, ids)
    t_on, t_off = _window(t, required=True)
    params = {"margin": t.float("margin", 8.0, nonnegative=True, high=1000.0),
              "colour": check_rgb(t.raw("colour", [90, 80, 70]), f"{t.where}.colour")}
    return Fault("occlusion", t_on, t_off, robot, params)


def _frame_drops(t: Table, ids: list[int], ctx: _Context) -> Fault:
    p = t.float("probability", low=0.0, high=1.0)
    return Fault("frame_drops", *_window(t), params={"probability": p})


def _latency(t: Table, ids: list[int], ctx: _Context) -> Fault:
    k = t.int("frames", low=1, high=100)
    return Fault("latency", *_window(t), params={"frames": k})


def _noise(t: Table, ids: list[int], ctx: _Context) -> Fault:
    sigma = t.float("sigma", positive=True, high=100.0)
    return Fault("noise", *_window(t, required=True), params={"sigma": sigma})


def _lighting(t: Table, ids: list[int], ctx: _Context) -> Fault:
    gain = t.float("gain", positive=True, high=10.0)
    return Fault("lighting", *_window(t, required=True), params={"gain": gain})


def _push(t: Table, ids: list[int], ctx: _Context) -> Fault:
    robot = _robot(t, ids)
    at = t.float("t", nonnegative=True)
    impulse = t.vector("impulse", 2)
    if np.hypot(*impulse) > 10.0:
        raise InputError(f"{t.where}.impulse: at most 10 N s, got {np.hypot(*impulse):g}")
    frame = t.str("frame", "world", choices=("world", "robot"))
    return Fault("push", at, at, robot, {"impulse": tuple(float(j) for j in impulse), "frame": frame})


def _motor(t: Table, ids: list[int], ctx: _Context) -> Fault:
    robot = _robot(t, ids)
    params = {k: t.float(k, 1.0, positive=True, high=10.0) for k in ("kv_scale", "kphi_scale")}
    return Fault("motor", *_window(t), robot, params)


def _collision(t: Table, ids: list[int], ctx: _Context) -> Fault:
    robot, into = _robot(t, ids), _robot(t, ids, "into")
    if robot == into:
        raise InputError(f"{t.where}.into: a robot cannot collide with itself")
    t_on, t_off = _window(t, required=True, default_len=3.0)
    params = {"into": into,
              "voltage": t.float("voltage", ctx.u_max, positive=True, high=ctx.u_max),
              "hold": t.float("hold", 0.3, nonnegative=True)}
    return Fault("collision", t_on, t_off, robot, params)


_PARSERS = {"occlusion": _occlusion, "frame_drops": _frame_drops, "latency": _latency,
            "noise": _noise, "lighting": _lighting, "push": _push, "motor": _motor,
            "collision": _collision}


def active(f: Fault, t: float) -> bool:
    """Whether the control step at time t lies in the fault's window [t_on, t_off)."""
    return f.t_on - 1e-9 <= t < f.t_off - 1e-9
