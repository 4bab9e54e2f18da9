"""The closed loop: world at its physics step, sensing at the control rate,
formation law and robot laws, voltages back into the world.

Two kinds of sensing share one loop:
- world plane (the seed's simulations): ideal sensing of the true poses and
  velocities, errors in metres;
- image plane (the seed's experiment): the camera renders the world, the
  tracker measures, the alpha-beta filters estimate poses, rates and the image
  Jacobians; errors in pixels. The controller never reads the world's truth;
  only the log records it.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path

import numpy as np
from tqdm import tqdm

from visform import scenario as scenario_mod
from visform.errors import InputError
from visform.formation.controller import control_step
from visform.formation.error_model import formation_error
from visform.formation.robot_laws import RobotLaws
from visform.io.runlog import RunLog, settle_time
from visform.io.tables import Table, check_vector
from visform.report.figures import errors_figure, trajectories_figure
from visform.scenario import Scenario
from visform.world import World


@dataclass
class Measurement:
    """What the controller knows at a control step, in control-plane units."""

    pose: np.ndarray        # (n, 3) position and heading used by the controller (NaN: unknown)
    speed: np.ndarray       # (n,) signed speed along the heading
    turn_rate: np.ndarray   # (n,) heading rate
    J_v: np.ndarray | None = None     # (n,) image Jacobians (image plane only)
    J_phi: np.ndarray | None = None


class IdealSensing:
    """World-plane runs: the seed's simulations read the true state."""

    def __init__(self, world: World):
        self.world = world

    def measure(self, t: float) -> Measurement:
        v = self.world.velocities
        return Measurement(self.world.poses, v[:, 0], v[:, 1])

    def applied(self, voltages: np.ndarray) -> None:
        """Ideal sensing needs no model of the applied voltages."""

    def close(self) -> dict:
        return {}


class StepSchedule:
    """Open-loop voltages for motor identification (the `[step_test]` table):
    `schedule = [[t_start, uR, uL], ...]`, each pair held until the next start.
    Every robot gets the same schedule."""

    def __init__(self, table: Table, n: int):
        rows = table.raw("schedule")
        if not isinstance(rows, list) or not rows:
            raise InputError(f"{table.where}.schedule: expected a non-empty list of [t, uR, uL]")
        sched = np.stack([check_vector(r, f"{table.where}.schedule[{i}]", 3) for i, r in enumerate(rows)])
        table.done()
        if np.any(np.diff(sched[:, 0]) <= 0):
            raise InputError(f"{table.where}.schedule: start times must increase")
        self.starts, self.u = sched[:, 0], sched[:, 1:]
        self.n = n

    def voltages(self, t: float) -> np.ndarray:
        k = np.searchsorted(self.starts, t + 1e-9, side="right") - 1
        u = self.u[k] if k >= 0 else np.zeros(2)
        return np.tile(u, (self.n, 1))


class Interrupted(Exception):
    """SIGTERM during a run: treated like Ctrl-C."""


@dataclass
class RunResult:
    summary: dict
    out: Path


def _raise_interrupted(signum, frame):  # noqa: ARG001
    raise Interrupted()


def make_sensing(s: Scenario, world: World, out: Path, video: bool, record: str | None,
                 calibration):
    if s.plane == "world":
        return IdealSensing(world)
    from visform.camera_loop import CameraSensing

    return CameraSensing(s, world, out, video=video, record=record, calibration=calibration)


def run(s: Scenario, out: Path, video: bool = True, record: str | None = None,
        calibration=None, progress: bool | None = None) -> RunResult:
    """Run scenario `s`, writing log.csv, summary.json and the figures into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    world = World.from_scenario(s)
    laws = RobotLaws.from_scenario(s)
    sensing = make_sensing(s, world, out, video, record, calibration)
    dt = s.timing.control_dt
    steps = int(round(s.timing.duration / dt))
    kg, a = s.controller.kg, s.controller.a
    log = RunLog(out / "log.csv", s.n)
    zero = np.zeros((s.n, 2))
    schedule = (StepSchedule(Table(s.extra["step_test"], f"{Path(s.source).name}: step_test"), s.n)
                if "step_test" in s.extra else None)
    interrupted = False
    wall0 = time.perf_counter()
    show = sys.stderr.isatty() if progress is None else progress
    bar = tqdm(total=steps, desc=s.name, unit="step", disable=not show, leave=False)
    try:
        for k in range(steps):
            t = k * dt
            m = sensing.measure(t)
            xi_d, xi_d_dot = s.formation.at(t)
            if schedule is None and np.all(np.isfinite(m.pose)):
                u, e = control_step(laws, m.pose[:, :2], m.pose[:, 2], m.speed, m.turn_rate,
                                    xi_d, xi_d_dot, kg, a, m.J_v, m.J_phi)
            else:
                # Open-loop schedule, or a robot never acquired yet: the formation
                # law couples all robots through J^-1, so they wait in place.
                e = formation_error(m.pose[:, :2], xi_d)
                u = zero if schedule is None else schedule.voltages(t)
            log.write(t, world.poses, m.pose, u, e)
            sensing.applied(u)
            world.step_to(u, (k + 1) * dt)
            bar.update()
    except (KeyboardInterrupt, Interrupted):
        interrupted = True
    finally:
        bar.close()
        log.close()
        extra = sensing.close()
    summary = summarise(s, log, time.perf_counter() - wall0, interrupted, extra)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    write_figures(s, log, out)
    return RunResult(summary, out)


def summarise(s: Scenario, log: RunLog, wall: float, interrupted: bool, extra: dict) -> dict:
    arr = log.arrays()
    norms = np.linalg.norm(arr["errors"], axis=1) if len(arr["t"]) else np.zeros(0)
    summary = {
        "scenario": s.name,
        "plane": s.plane,
        "units": s.units,
        "n": s.n,
        "duration": float(len(arr["t"]) * s.timing.control_dt),
        "steps": int(len(arr["t"])),
        "error_norm_initial": float(norms[0]) if len(norms) else None,
        "error_norm_final": float(norms[-1]) if len(norms) else None,
        "settle_time": settle_time(arr["t"], norms),
        "max_abs_voltage": float(np.max(np.abs(arr["voltages"]))) if len(arr["t"]) else 0.0,
        "wall_time_s": round(wall, 3),
        "interrupted": interrupted,
        "seed": s.seed,
    }
    summary.update(extra)
    return summary


def write_figures(s: Scenario, log: RunLog, out: Path) -> None:
    arr = log.arrays()
    if len(arr["t"]) < 2:
        return
    image = s.plane == "image"
    poses = arr["measured"] if image else arr["truth"]
    moving = bool(np.any(s.formation.velocity != 0))
    trajectories_figure(out / "trajectories.png", arr["t"], poses, lambda t: s.formation.at(t)[0],
                        s.units, f"{s.name}: formation evolution", image_plane=image, moving=moving)
    errors_figure(out / "errors.png", arr["t"], arr["errors"], s.units,
                  f"{s.name}: formation error")


def with_calibrated_models(s: Scenario, calibration) -> Scenario:
    """The controller's motor model (its belief) from a calibration file's
    `[robots.N]` tables, where it has them; the world's truth is untouched."""
    robots = tuple(replace(r, model=calibration.robots.get(r.id, r.model)) for r in s.robots)
    return replace(s, robots=robots)


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".visform-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write there: {exc.strerror or exc}") from None


def run_command(args) -> int:
    s = scenario_mod.load(args.scenario).with_overrides(args.duration, args.seed)
    calibration = None
    if args.calibration:
        from visform.calibrate.file import read_calibration

        calibration = read_calibration(args.calibration)
        s = with_calibrated_models(s, calibration)
    if args.record and s.plane != "image":
        raise InputError(f"--record: scenario {s.name} is a world-plane run and has no camera")
    out = Path(args.out) if args.out else Path("runs") / f"{s.name}-{datetime.now():%Y%m%d-%H%M%S}"
    _check_writable(out)
    previous = signal.signal(signal.SIGTERM, _raise_interrupted)
    try:
        result = run(s, out, video=not args.no_video, record=args.record, calibration=calibration)
    finally:
        signal.signal(signal.SIGTERM, previous)
    sm = result.summary
    settle = "never" if sm["settle_time"] is None else f"{sm['settle_time']:.2f} s"
    print(f"{s.name}: {sm['steps']} steps, {sm['duration']:.1f} s simulated in {sm['wall_time_s']:.1f} s; "
          f"error norm {sm['error_norm_initial']:.4g} -> {sm['error_norm_final']:.4g} {sm['units']}, "
          f"settled (1 %) at {settle}; max |u| {sm['max_abs_voltage']:.2f} V")
    print(f"outputs in {out}/")
    if sm["interrupted"]:
        sys.stderr.write("visform: interrupted; outputs hold every completed step\n")
        return 130
    return 0
