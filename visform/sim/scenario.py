"""Scenarios: frozen, validated parameters of a run, read once from TOML.

A scenario names the control plane (``world``: ideal sensing in metres, the
seed's simulations; ``image``: camera in the loop, pixels, the seed's
experiment), the robots with their true motor constants and the controller's
belief of them, the desired formation and its motion, and (image plane) the
camera, its effects and the estimator.  The built-in files live in
``visform/scenarios``; their comments document every key.

Cameras: one ``[camera]`` table, or a ``[[cameras]]`` list of them (each with
its own ``id``) for a floor larger than one view; one ``[camera]`` is a list
of one. ``sensing`` says what the world-plane controller reads: ``ideal``
(the true state, the seed's simulations) or ``cameras`` (every camera's
detections fused into floor poses); the image plane reads its one camera.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from visform.camera.board import BoardSpec
from visform.camera.spec import CameraSpec, EffectsSpec
from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry, MotorModel, ObstacleSpec, RobotSpec
from visform.common.tables import Table, check_rgb, check_vector, load_toml
from visform.common.types import Vector
from visform.estimation.spec import EstimationSpec
from visform.formation.plan import FormationPlan
from visform.sim.controller import StepSchedule
from visform.sim.faults.spec import FaultsSpec


# Beyond these a value is a typo, not a setting: rejected at load time rather
# than met at run time as overflowing arithmetic and NaN voltages.
GAIN_MAX = 1e6      # gains, rates and speeds (control units, 1/s)
COORD_MAX = 1e6     # positions (m or px)


@dataclass(frozen=True)
class Timing:
    duration: float     # s simulated
    physics_dt: float   # s, fixed pymunk step
    control_dt: float   # s, world-plane control period (image plane, sensing = "cameras": 1/camera fps)


@dataclass(frozen=True)
class ControllerSpec:
    kg: Vector          # (2n,) saturating-gain numerators, seed eq. (13)
    a: float            # saturating-gain offset, seed eq. (13)
    u_max: float        # V, per-motor voltage limit
    v_hold: float       # control units/s: below this reference speed phi_r is held


@dataclass(frozen=True)
class SafetySpec:
    """The ``[safety]`` table: the barrier filter between the formation law and
    the robot laws (``visform.sim.safety``). distance, margin in control-plane
    units (m; px in the image plane), gamma 1/s; obstacles in world metres."""

    enabled: bool = False
    distance: float = 0.12
    margin: float | None = None          # None: derived from the robots' lag (visform.sim.safety)
    gamma: float = 2.0
    speed_fraction: float = 0.6          # of the motors' top speed Kv u_max (J_v Kv u_max in px)
    sidestep: float = 0.5                # the deadlock breaker's gain (0: off)
    obstacles: tuple[ObstacleSpec, ...] = ()

    @classmethod
    def from_table(cls, t: Table) -> "SafetySpec":
        d = cls()
        obstacles = tuple(ObstacleSpec.from_table(o) for o in t.tables("obstacles")) \
            if t.has("obstacles") else ()
        spec = cls(enabled=t.bool("enabled", d.enabled),
                   distance=t.float("distance", d.distance, positive=True, high=COORD_MAX),
                   margin=t.float("margin", None, nonnegative=True, high=COORD_MAX),
                   gamma=t.float("gamma", d.gamma, positive=True, high=GAIN_MAX),
                   speed_fraction=t.float("speed_fraction", d.speed_fraction, positive=True, high=1.0),
                   sidestep=t.float("sidestep", d.sidestep, nonnegative=True, high=GAIN_MAX),
                   obstacles=obstacles)
        t.done()
        return spec


@dataclass(frozen=True)
class StepTest:
    """``[step_test]``: open-loop voltages for motor identification,
    ``schedule = [[t_start, uR, uL], ...]``, each pair held by every robot until
    the next start."""

    starts: Vector      # (k,) s, increasing
    u: NDArray[np.float64]  # (k, 2) V

    @classmethod
    def from_table(cls, t: Table) -> "StepTest":
        rows = t.raw("schedule")
        if not isinstance(rows, list) or not rows:
            raise InputError(f"{t.where}.schedule: expected a non-empty list of [t, uR, uL]")
        sched = np.stack([check_vector(r, f"{t.where}.schedule[{i}]", 3, bound=1000.0)
                          for i, r in enumerate(rows)])
        t.done()
        if np.any(np.diff(sched[:, 0]) <= 0):
            raise InputError(f"{t.where}.schedule: start times must increase")
        return cls(sched[:, 0], sched[:, 1:])

    def controller(self, n: int) -> StepSchedule:
        return StepSchedule(self.starts, self.u, n)


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    plane: str          # "world" or "image"
    seed: int
    timing: Timing
    controller: ControllerSpec
    formation: FormationPlan
    arena: Vector       # (4,) xmin, xmax, ymin, ymax in m; walls on these lines
    robots: tuple[RobotSpec, ...]
    markers: MarkerGeometry
    cameras: tuple[CameraSpec, ...]     # one or more views of the floor, ids unique
    effects: EffectsSpec
    estimation: EstimationSpec = EstimationSpec()   # pose filters, track rules, online Jacobians
    faults: FaultsSpec = FaultsSpec()               # faults injected into the run (none)
    step_test: StepTest | None = None               # open-loop voltage steps instead of the controller
    board: BoardSpec | None = None   # a calibration chessboard lying on the floor, if any
    source: str = ""    # where it was read from
    safety: SafetySpec = SafetySpec()                # the barrier filter (off)
    calibration: str | None = None   # a calibration file the run uses without --calibration
    sensing: str = "ideal"           # "ideal", "cameras" (world plane) or "camera" (image plane)

    @property
    def camera(self) -> CameraSpec:
        """The first camera (the only one of an image-plane run)."""
        return self.cameras[0]

    def effects_of(self, camera: int) -> EffectsSpec:
        """The effects camera number `camera` renders with: its own, else the scenario's."""
        return self.cameras[camera].effects or self.effects

    @property
    def n(self) -> int:
        return len(self.robots)

    @property
    def units(self) -> str:
        return "m" if self.plane == "world" else "px"

    def with_overrides(self, duration: float | None = None, seed: int | None = None) -> "Scenario":
        timing = self.timing if duration is None else replace(self.timing, duration=duration)
        return replace(self, timing=timing, seed=self.seed if seed is None else seed)


def builtin_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("visform.scenarios").iterdir()
                  if p.name.endswith(".toml"))


def builtin_path(name: str) -> Path:
    return Path(str(resources.files("visform.scenarios").joinpath(f"{name}.toml")))


def resolve(name_or_path: str) -> Path:
    """A built-in scenario name or a TOML path."""
    if name_or_path in builtin_names():
        return builtin_path(name_or_path)
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        return path
    raise InputError(f"scenario {name_or_path!r}: neither a built-in "
                     f"({', '.join(builtin_names())}) nor a TOML file")


def load(name_or_path: str) -> Scenario:
    path = resolve(name_or_path)
    return parse(load_toml(path), path.name, str(path))


def parse(data: dict, filename: str, source: str = "") -> Scenario:
    """Validate a parsed TOML scenario; errors name ``filename: field``."""
    top = Table(data, f"{filename}:")
    name = top.str("name", Path(filename).stem)
    description = top.str("description", "")
    plane = top.str("plane", choices=("world", "image"))
    sensing = top.str("sensing", "ideal", choices=("ideal", "cameras")) if plane == "world" else "camera"
    seed = top.int("seed", 0, low=0)
    duration = top.float("duration", positive=True)

    robots_t = top.tables("robots")
    robots = tuple(_robot(t) for t in robots_t)
    n = len(robots)
    if n < 2:
        raise InputError(f"{filename}: robots: need at least 2 robots, got {n}")
    ids = [r.id for r in robots]
    if len(set(ids)) != n:
        raise InputError(f"{filename}: robots: duplicate id")
    same = [r.id for r in robots if r.front == r.back]
    if same:
        raise InputError(f"{filename}: robots: robot {same[0]}'s front and back colours are equal "
                         "(its heading would be ambiguous)")
    pairs = [(r.front, r.back) for r in robots]
    if len(set(pairs)) != n:
        raise InputError(f"{filename}: robots: two robots share the same (front, back) colours")

    timing_t = top.table("timing")
    physics_dt = timing_t.float("physics_dt", 0.002, positive=True, low=1e-5)  # finer: endless runs
    control_dt = timing_t.float("control_dt", 0.02, positive=True)
    timing_t.done()
    if control_dt < physics_dt:
        raise InputError(f"{filename}: timing.control_dt: must be >= physics_dt ({physics_dt:g})")

    ctl = top.table("controller", required=True)
    controller = ControllerSpec(
        kg=ctl.vector("kg", 2 * n, positive=True, bound=GAIN_MAX),
        a=ctl.float("a", positive=True, high=GAIN_MAX),
        u_max=ctl.float("u_max", 12.0, positive=True, high=1000.0),
        v_hold=ctl.float("v_hold", 1e-3 if plane == "world" else 0.5, nonnegative=True, high=GAIN_MAX),
    )
    ctl.done()

    formation = FormationPlan.from_table(top.table("formation", required=True), n,
                                         Path(source).parent if source else None)

    arena = top.vector("arena", 4, [-1.5, 1.5, -1.5, 1.5], bound=COORD_MAX)
    if arena[0] >= arena[1] or arena[2] >= arena[3]:
        raise InputError(f"{filename}: arena: expected [xmin, xmax, ymin, ymax] with min < max")

    markers = MarkerGeometry.from_table(top.table("markers"))
    cameras = _cameras(top, filename)
    camera = cameras[0]
    if markers.units == "px":      # the world and the renderer work in metres
        from visform.vision.tracker_setup import px_per_unit

        markers = markers.scaled(1.0 / px_per_unit("m", camera.homography(), camera.size), "m")
    effects = EffectsSpec.from_table(top.table("effects"))
    estimation = EstimationSpec.from_table(top.table("estimation"))
    faults = FaultsSpec.from_table(top.table("faults"), plane, ids, controller.u_max)
    step_test = StepTest.from_table(top.table("step_test")) if top.has("step_test") else None
    board = BoardSpec.from_table(top.table("board")) if top.has("board") else None
    safety = SafetySpec.from_table(top.table("safety"))
    calibration = top.str("calibration", None)      # relative to the scenario's folder
    if calibration is not None:
        calibration = str((Path(source).parent if source else Path(".")) / calibration)
    top.done()

    if plane == "image":
        timing = Timing(duration, physics_dt, 1.0 / camera.fps)
        if len(cameras) > 1:
            raise InputError(f"{filename}: cameras: the image plane is one camera's view; several cameras "
                             'need plane = "world" with sensing = "cameras"')
    elif sensing == "cameras":           # one control step a frame of every camera
        rates = sorted({c.fps for c in cameras})
        if len(rates) > 1:
            raise InputError(f"{filename}: cameras: fps: the cameras over one floor run at one frame rate, "
                             f"got {', '.join(f'{r:g}' for r in rates)}")
        timing = Timing(duration, physics_dt, 1.0 / camera.fps)
    else:
        timing = Timing(duration, physics_dt, control_dt)
    return Scenario(name, description, plane, seed, timing, controller,
                    formation, arena, robots, markers, cameras,
                    effects, estimation, faults, step_test, board, source, safety, calibration, sensing)


def _cameras(top: Table, filename: str) -> tuple[CameraSpec, ...]:
    """``[camera]`` (a list of one) or ``[[cameras]]``, ids unique."""
    if top.has("camera") and top.has("cameras"):
        raise InputError(f"{filename}: camera, cameras: give one [camera] or a [[cameras]] list, not both")
    if not top.has("cameras"):
        return (CameraSpec.from_table(top.table("camera")),)
    shared = top.data.get("effects", {})
    cameras = tuple(_camera(t, shared) for t in top.tables("cameras"))
    ids = [c.id for c in cameras]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise InputError(f"{filename}: cameras: camera id {dup[0]} is given twice (ids must be unique)")
    return cameras


def _camera(t: Table, shared: dict) -> CameraSpec:
    """One of ``[[cameras]]``; its ``effects`` sub-table, if any, sets keys
    over the scenario's ``[effects]`` for that camera alone."""
    own = t.data.get("effects")
    if own is None:
        return CameraSpec.from_table(t)
    if not isinstance(own, dict):
        raise InputError(f"{t.where}.effects: expected a table, got {type(own).__name__}")
    spec = CameraSpec.from_table(Table({k: v for k, v in t.data.items() if k != "effects"}, t.where))
    return replace(spec, effects=EffectsSpec.from_table(Table({**shared, **own}, f"{t.where}.effects")))


def _robot(t: Table) -> RobotSpec:
    motor = MotorModel.from_table(t.table("motor", required=True))
    model = MotorModel.from_table(t.table("model")) if t.has("model") else motor
    spec = RobotSpec(
        id=t.int("id", low=1),
        pose=t.vector("pose", 3, bound=COORD_MAX),
        gains=t.vector("gains", 3, positive=True, bound=GAIN_MAX),
        motor=motor,
        model=model,
        front=check_rgb(t.raw("front", [220, 40, 40]), f"{t.where}.front"),
        back=check_rgb(t.raw("back", [235, 215, 40]), f"{t.where}.back"),
    )
    t.done()
    return spec
