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
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from visform.common.errors import InputError
from visform.common.tables import Table, check_vector
from visform.formation.controller import control_step
from visform.formation.error_model import formation_error
from visform.formation.robot_laws import RobotLaws
from visform.io.runlog import RunLog, settle_time
from visform.report.figures import errors_figure, trajectories_figure
from visform.sim.faults import FaultInjector
from visform.sim.scenario import Scenario
from visform.world import World


@dataclass
class Measurement:
    """What the controller knows at a control step, in control-plane units."""

    pose: np.ndarray        # (n, 3) position and heading used by the controller (NaN: unknown)
    speed: np.ndarray       # (n,) signed speed along the heading
    turn_rate: np.ndarray   # (n,) heading rate
    J_v: np.ndarray | None = None     # (n,) image Jacobians (image plane only)
    J_phi: np.ndarray | None = None
    coasting: np.ndarray | None = None  # (n,) bool: estimate extrapolated this step (image plane)
    stale: np.ndarray | None = None     # (n,) bool: not seen for longer than the estimator coasts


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


MAX_STEPS = 1e9   # control steps a run may have (a year at 30 frames/s): beyond, a typo


class _StopSignals:
    """While installed, SIGINT and SIGTERM only note that a stop was asked for:
    the loop ends after the step in progress and the outputs are written whole
    (no half row, no half summary). Main thread only; an ignored signal stays
    ignored."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.asked = False
        self._old: dict = {}

    def _note(self, signum, frame):  # noqa: ARG002
        self.asked = True

    def __enter__(self) -> "_StopSignals":
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                if signal.getsignal(sig) is not signal.SIG_IGN:
                    self._old[sig] = signal.signal(sig, self._note)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, signal.SIG_DFL if old is None else old)


@dataclass
class RunResult:
    summary: dict
    out: Path


def make_sensing(s: Scenario, world: World, out: Path, video: bool, record: str | None,
                 calibration, faults: FaultInjector | None = None):
    if s.plane == "world":
        return IdealSensing(world)
    from visform.sim.camera_sensing import CameraSensing

    return CameraSensing(s, world, out, video=video, record=record, calibration=calibration,
                         faults=faults)


def run(s: Scenario, out: Path, video: bool = True, record: str | None = None,
        calibration=None, progress: bool | None = None) -> RunResult:
    """Run scenario `s`, writing log.csv, summary.json and the figures into `out`.
    SIGINT or SIGTERM ends the run after the step in progress (summary
    ``"interrupted": true``)."""
    if not s.timing.duration / s.timing.control_dt <= MAX_STEPS:
        raise InputError(f"{Path(s.source).name or s.name}: duration: {s.timing.duration:g} s is more "
                         f"than {MAX_STEPS:g} control steps of {s.timing.control_dt:g} s")
    faults = FaultInjector.from_scenario(s)
    out.mkdir(parents=True, exist_ok=True)
    world = World.from_scenario(s)
    laws = RobotLaws.from_scenario(s)
    sensing = make_sensing(s, world, out, video, record, calibration, faults)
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
    with _StopSignals() as stop:
        try:
            for k in range(steps):
                if stop.asked:
                    interrupted = True
                    break
                t = k * dt
                faults.world(world, t)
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
                u = faults.guard(u)      # last guard: non-finite -> 0 V, |u| <= u_max, counted
                if m.stale is not None and m.stale.any():
                    u = np.where(m.stale[:, None], 0.0, u)   # long unseen: stopped, not driven blind
                faults.observe(t, m.coasting, m.stale)
                truth = world.poses
                log.write(t, truth, m.pose, u, e)
                sensing.applied(u)
                world.step_to(faults.actuate(u, truth, t), (k + 1) * dt)
                bar.update()
        except KeyboardInterrupt:        # how signals arrive outside the main thread
            interrupted = True
        finally:
            bar.close()
            log.close()
            extra = sensing.close()
        arr = log.arrays()
        extra.update(faults.report(arr["t"], arr["truth"]))
        summary = summarise(s, log, time.perf_counter() - wall0, interrupted, extra)
        tmp = out / "summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(tmp, out / "summary.json")    # never a half-written summary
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
        "error_norm_initial": float(norms[0]) if len(norms) and np.isfinite(norms[0]) else None,
        "error_norm_final": float(norms[-1]) if len(norms) and np.isfinite(norms[-1]) else None,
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
