"""The closed loop: sensing at the control rate, the controller, the safety
stages, and actuation holding the voltages until the next step.

The seams (each one small object, replaceable on its own):

- sensing (:mod:`visform.sim.sensing`): ideal sensing of the world's state on
  the world plane (the seed's simulations, errors in m), or the camera in the
  loop (:mod:`visform.sim.camera_sensing`; errors in px), which never reads
  the world's truth: only the log records it;
- controller (:mod:`visform.sim.controller`): the seed's laws by default;
- safety (:mod:`visform.sim.safety`): the voltage guard, always last;
- actuation (:mod:`visform.sim.actuation`): the simulated world's motors;
- faults (:mod:`visform.sim.faults`): wrappers around the camera's frame
  source and around the actuation.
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
from typing import Callable

import numpy as np

from visform.common.errors import InputError
from visform.common.types import Voltages
from visform.formation.error_model import formation_error
from visform.formation.plan import SlotAssignment
from visform.io.runlog import LOG_FORMATS, RunLog
from visform.sim.actuation import Actuation, WorldActuation
from visform.sim.controller import Controller, SeedController
from visform.sim.faults.recovery import fault_records, true_deviations
from visform.sim.faults.world import FaultyActuation
from visform.sim.safety import SafetyFilter, VoltageGuard, body_radius, obstacle_outlines, truth_report
from visform.sim.scenario import Scenario
from visform.sim.sensing import IdealSensing, Measurement, Sensing
from visform.world import World

MAX_STEPS = 1e9   # control steps a run may have (a year at 30 frames/s): beyond, a typo


@dataclass
class Parts:
    """What a run is assembled from; `run` builds the defaults for a scenario.
    A live run has no world (None): the log's truth columns stay empty."""

    world: World | None
    sensing: Sensing
    controller: Controller
    actuation: Actuation
    guard: VoltageGuard
    log: RunLog
    dropped: dict            # frame drops per fault index (camera delivery faults)
    safety: SafetyFilter | None = None   # the barrier filter inside the seed controller, if on


def build_parts(s: Scenario, out: Path | None, video: bool = True, record: str | None = None,
                calibration=None, controller: Controller | None = None,
                sensing: Callable[[Scenario, World], Sensing] | None = None,
                log_format: str | None = "csv", log_every: int = 1) -> Parts:
    """The default parts for scenario `s`: its world, ideal or camera sensing,
    the seed's controller (or `controller`), the voltage guard and the world's
    motors wrapped in the scenario's world faults, and the log `out`/log.csv.
    `sensing`, if given, builds the sensing from the scenario and the world instead.
    `log_format` None: no log file (the log's running values and history, the
    summary's and the fault report's, are kept); `out` may then be None if
    nothing else is written (no video, no recording)."""
    if log_format is not None and log_format not in LOG_FORMATS:
        raise InputError(f"--log-format {log_format}: expected one of {', '.join(LOG_FORMATS)}")
    if not (isinstance(log_every, int) and log_every >= 1):
        raise InputError(f"--log-every {log_every}: expected a whole number of control steps >= 1")
    world = World.from_scenario(s)
    dropped: dict = {}
    if sensing is not None:
        sense = sensing(s, world)
    elif s.plane == "world":
        sense = IdealSensing(world)
    else:
        from visform.sim.camera_sensing import (
            camera_sensing,  # OpenCV only for camera runs
        )

        sense, dropped = camera_sensing(s, world, out, video=video, record=record, calibration=calibration)
    safety = None
    if controller is None and s.step_test:
        controller = s.step_test.controller(s.n)
    elif controller is None:
        safety = SafetyFilter(s, calibration) if s.safety.enabled else None
        controller = SeedController.from_scenario(s, reference_filter=safety)
    actuation: Actuation = WorldActuation(world)
    if s.faults.of("push", "motor", "collision"):
        actuation = FaultyActuation(actuation, s.faults, s.robots)
    # fault recovery and the safety report read every step: those runs keep their whole history
    log = RunLog(None if log_format is None else out / f"log.{log_format}", s.n, every=log_every,
                 keep_all=bool(s.faults.faults) or safety is not None, planned_steps=planned_steps(s))
    return Parts(world, sense, controller, actuation, VoltageGuard(s.controller.u_max), log, dropped, safety)


@dataclass
class Observed:
    """What is known at the start of a control step, before any voltage."""

    t: float
    measurement: Measurement
    desired: tuple[np.ndarray, np.ndarray]   # xi_d, xi_d_dot (n, 2) at t, slots assigned
    error: np.ndarray    # (2n,) formation error, seed eq. (2) order, control-plane units


@dataclass
class StepRecord:
    """One control step as the log keeps it."""

    t: float
    measurement: Measurement
    voltages: Voltages
    error: np.ndarray    # (2n,) formation error, seed eq. (2) order, control-plane units


class ClosedLoop:
    """The fixed-step loop over assembled `parts`: ``step()`` runs one control
    step (or applies the given voltages in place of the controller's), writes
    its log row and returns its record. ``observe()`` gives the step's
    measurement before its voltages are chosen (measured once a step: an
    outside policy reads it, then passes its voltages to ``step``)."""

    def __init__(self, s: Scenario, parts: Parts, log_extra: Callable[[], tuple] | None = None):
        """`log_extra()`, called after each step's voltages went out, gives the
        values of the log's extra columns (live runs: their timing)."""
        self.s, self.parts, self.log = s, parts, parts.log
        self.dt = s.timing.control_dt
        self.k = 0
        self._no_truth = np.full((s.n, 3), np.nan)
        self.log_extra = log_extra
        self.slots = SlotAssignment(s.formation)     # robots to formation slots, per phase
        draw = getattr(parts.sensing, "draw_slots", None)
        if draw is not None:                         # a camera's video shows each robot's slot
            draw(self.slots)
        self._observed: Observed | None = None
        parts.actuation.start(0.0)

    def observe(self) -> Observed:
        """The measurement at the current control time, the desired formation and the error."""
        if self._observed is None:
            t = self.k * self.dt
            m = self.parts.sensing.measure(t)
            desired = self.slots.desired(t, m.pose[:, :2])
            self._observed = Observed(t, m, desired, formation_error(m.pose[:, :2], desired[0]))
        return self._observed

    def step(self, voltages: Voltages | None = None) -> StepRecord:
        o, p = self.observe(), self.parts
        t, m, desired, e = o.t, o.measurement, o.desired, o.error
        self._observed = None
        u = p.controller.voltages(t, m, desired) if voltages is None else voltages
        u = p.guard(u, m.stale)   # last: non-finite -> 0 V, |u| <= u_max, long unseen -> 0 V
        truth = self._no_truth if p.world is None else p.world.poses    # before the world moves on
        p.sensing.applied(u)
        self.k += 1
        p.actuation.apply(u, t, self.k * self.dt)
        self.log.write(t, truth, m.pose, u, e, () if self.log_extra is None else self.log_extra(),
                       m.coasting, m.stale)
        return StepRecord(t, m, u, e)

    def close(self) -> dict:
        """Close the parts and the log; the summary's extra keys from every stage."""
        p = self.parts
        self.log.close()
        extra = p.sensing.close()
        extra.update(p.actuation.close())
        extra.update(self._fault_report())
        extra.update(p.guard.report())
        extra.update(self.slots.report())
        log = self.log
        extra["path_length_m"] = log.path_length if np.isfinite(log.path_length) else None
        if p.world is not None:
            extra["contacts"] = dict(p.world.contacts)
        if log.t_last is not None:
            err = float(np.max(np.linalg.norm(
                log.measured_last[:, :2] - self.slots.at(log.t_last)[0], axis=1)))
            extra["slot_error_final_max"] = err if np.isfinite(err) else None
        if p.safety is not None:         # the log kept every step of a safety run
            H = self.s.camera.homography() if self.s.plane == "image" else None   # the true camera: the record only
            truth = {} if p.world is None else truth_report(    # a live run has no truth
                log.arrays()["truth"], self.s.safety.obstacles, body_radius(self.s.markers), H)
            extra["safety"] = {**p.safety.report(), **truth}
        return extra

    def _fault_report(self) -> dict:
        s, log = self.s, self.log
        out: dict = {}
        if s.faults.faults:       # the log kept every step of a fault run
            arr = log.arrays()
            t, truth, coast, stale = arr["t"], arr["truth"], arr["coasting"], arr["stale"]
            H = s.camera.homography() if s.plane == "image" else None
            dev = true_deviations(t, truth, self.slots, H)
            t_run = float(t[-1]) + s.timing.control_dt if len(t) else 0.0
            runaways = self.parts.actuation if isinstance(self.parts.actuation, FaultyActuation) else None
            out["faults"] = fault_records(s.faults, tuple(r.id for r in s.robots), s.units, t, dev,
                                          t_run, coast, stale, self.parts.dropped, runaways)
        else:
            out["faults"] = []
        out["coasting_frames"] = [int(c) for c in log.coasting]
        out["stopped_frames"] = [int(c) for c in log.stopped]
        return out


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


def run(s: Scenario, out: str | Path, video: bool = True, record: str | None = None,
        calibration=None, progress: bool | None = None, *, controller: Controller | None = None,
        sensing: Callable[[Scenario, World], Sensing] | None = None, figures: bool = True,
        instrument: Callable[[Parts], None] | None = None, log_format: str = "csv",
        log_every: int = 1) -> RunResult:
    """Run scenario `s`, writing log.csv (or log.npz, every `log_every`-th
    step), summary.json and the figures into `out`.
    `controller` replaces the seed's laws; `sensing(s, world)` builds the sensing;
    `instrument(parts)` sees the assembled parts before the first step (the
    benchmarks time the stages through it). SIGINT or SIGTERM ends the run after
    the step in progress (summary ``"interrupted": true``)."""
    if not s.timing.duration / s.timing.control_dt <= MAX_STEPS:
        raise InputError(f"{Path(s.source).name or s.name}: duration: {s.timing.duration:g} s is more "
                         f"than {MAX_STEPS:g} control steps of {s.timing.control_dt:g} s")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    parts = build_parts(s, out, video, record, calibration, controller, sensing, log_format, log_every)
    if instrument is not None:
        instrument(parts)
    loop = ClosedLoop(s, parts)
    log = parts.log
    steps = planned_steps(s)
    interrupted = False
    wall0 = time.perf_counter()
    show = sys.stderr.isatty() if progress is None else progress
    bar = _progress_bar(steps, s.name) if show else None
    with _StopSignals() as stop, np.errstate(all="ignore"):
        try:
            for _ in range(steps):
                if stop.asked:
                    interrupted = True
                    break
                loop.step()
                if bar is not None:
                    bar.update()
        except KeyboardInterrupt:        # how signals arrive outside the main thread
            interrupted = True
        finally:
            if bar is not None:
                bar.close()
            extra = loop.close()
        summary = summarise(s, log, time.perf_counter() - wall0, interrupted, extra)
        tmp = out / "summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(tmp, out / "summary.json")    # never a half-written summary
        if figures:
            write_figures(s, log, out, loop.slots)
    return RunResult(summary, out)


def planned_steps(s: Scenario) -> int:
    """The control steps of a whole run of `s`."""
    return int(round(s.timing.duration / s.timing.control_dt))


def _progress_bar(steps: int, name: str):
    from tqdm import tqdm   # loaded only when a bar is shown
    return tqdm(total=steps, desc=name, unit="step", leave=False)


def summarise(s: Scenario, log: RunLog, wall: float, interrupted: bool, extra: dict) -> dict:
    """summary.json from the log's running values (every step, whatever was written)."""
    def finite(x: float) -> float | None:
        return float(x) if np.isfinite(x) else None
    summary = {
        "scenario": s.name,
        "plane": s.plane,
        "units": s.units,
        "n": s.n,
        "duration": float(log.steps * s.timing.control_dt),
        "steps": int(log.steps),
        "error_norm_initial": finite(log.norm_initial),
        "error_norm_final": finite(log.norm_final),
        "error_norm_peak": finite(log.norm_peak),
        "settle_time": log.settle_time,
        "max_abs_voltage": float(log.max_abs_voltage),
        "wall_time_s": round(wall, 3),
        "interrupted": interrupted,
        "seed": s.seed,
    }
    summary.update(extra)
    return summary


def write_figures(s: Scenario, log: RunLog, out: Path, slots: SlotAssignment | None = None) -> None:
    """trajectories.png (with each assignment drawn when it is optimal, and the
    obstacles) and errors.png, from the log's bounded history."""
    arr = log.arrays()
    if len(arr["t"]) < 2:
        return
    from visform.report.figures import errors_figure, trajectories_figure  # matplotlib: only now
    image = s.plane == "image"
    poses = arr["measured"] if image else arr["truth"]
    slots = SlotAssignment(s.formation) if slots is None else slots
    links = ([(r["t"], slots.at(r["t"])[0]) for r in slots.records]
             if s.formation.assignment == "optimal" else None)
    trajectories_figure(out / "trajectories.png", arr["t"], poses, lambda t: slots.at(t)[0],
                        s.units, f"{s.name}: formation evolution", image_plane=image,
                        moving=s.formation.moving, links=links,
                        obstacles=None if image else obstacle_outlines(s.safety.obstacles))
    errors_figure(out / "errors.png", arr["t"], arr["errors"], s.units,
                  f"{s.name}: formation error")
