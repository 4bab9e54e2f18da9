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

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from visform.common.errors import InputError
from visform.common.rig import Rig
from visform.common.stage_clock import NO_CLOCK, StageClock
from visform.common.types import Frame, Voltages
from visform.formation.error_model import formation_error
from visform.formation.plan import SlotAssignment
from visform.io.runlog import LOG_FORMATS, RunLog
from visform.sim.actuation import Actuation, WorldActuation
from visform.sim.controller import Controller, SeedController
from visform.sim.faults.recovery import fault_records, true_deviations
from visform.sim.faults.world import FaultyActuation
from visform.sim.safety import SafetyFilter, VoltageGuard, body_radius, truth_report
from visform.sim.scenario import Scenario
from visform.sim.sensing import IdealSensing, Measurement, Sensing
from visform.world import World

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
    slots: SlotAssignment    # robots to formation slots, per phase (the video draws them)
    safety: SafetyFilter | None = None   # the barrier filter inside the seed controller, if on


@dataclass(frozen=True)
class Probes:
    """What may watch a run besides its outputs, each optional: `clock` times
    the stages (sense, control, physics, log; in camera runs also render,
    track, filter, jacobian); `frames` more sinks of the annotated frames (the
    live view's stream; written with the video off the loop's thread);
    `qp_inputs` collects the safety filter's QP inputs (for replays)."""

    clock: StageClock | None = None
    frames: tuple[Callable[[Frame], None], ...] = ()
    qp_inputs: list | None = None


def build_parts(s: Scenario, rig: Rig | None, out: Path | None, video: bool = True, record: str | None = None,
                controller: Controller | None = None,
                sensing: Callable[[Scenario, World], Sensing] | None = None,
                log_format: str | None = "csv", log_every: int = 1, probes: Probes = Probes()) -> Parts:
    """The default parts for scenario `s` seen through `rig` (what the
    controller and the tracker know: :func:`visform.session.resolve`; None on
    the world plane, where nothing is calibrated): its world, ideal or camera
    sensing, the seed's controller (or `controller`) with the rig's motor
    models, the voltage guard and the world's motors wrapped in the
    scenario's world faults, and the log `out`/log.csv.
    `sensing`, if given, builds the sensing from the scenario and the world instead.
    `log_format` None: no log file (the log's running values and history, the
    summary's and the fault report's, are kept); `out` may then be None if
    nothing else is written (no video, no recording)."""
    if log_format is not None and log_format not in LOG_FORMATS:
        raise InputError(f"log_format {log_format!r}: expected one of {', '.join(LOG_FORMATS)}", "log_format")
    if not (isinstance(log_every, int) and log_every >= 1):
        raise InputError(f"log_every {log_every!r}: expected a whole number of control steps >= 1", "log_every")
    if rig is None and s.plane == "image":
        raise InputError(f"{s.name}: an image-plane run needs its rig (visform.session.resolve)")
    if rig is not None:
        s = rig.believed(s)
    world = World.from_scenario(s)
    slots = SlotAssignment(s.formation)
    dropped: dict = {}
    if sensing is not None:
        sense = sensing(s, world)
    elif s.plane == "world" and s.sensing == "cameras":
        from visform.sim.floor_sensing import Mosaic, floor_sensing  # OpenCV only for camera runs

        if rig is None:
            raise InputError(f"{s.name}: sensing = \"cameras\" needs a calibration file with each camera's "
                             "homography (calibration = \"...\" or --calibration)", "calibration")
        size = Mosaic([c.size for c in s.cameras]).size
        sense, dropped = floor_sensing(s, rig, world, _annotated(s, out, video, probes.frames, size), record,
                                       slots.drawn, probes.clock)
    elif s.plane == "world":
        sense = IdealSensing(world)
    else:
        from visform.sim.camera_sensing import camera_sensing  # OpenCV only for camera runs

        sense, dropped = camera_sensing(s, rig, world, _annotated(s, out, video, probes.frames), record,
                                        slots.drawn, probes.clock)
    safety = None
    if controller is None and s.step_test:
        controller = s.step_test.controller(s.n)
    elif controller is None:
        H = rig.camera.homography if rig is not None else None
        safety = SafetyFilter(s, H, qp_inputs=probes.qp_inputs) if s.safety.enabled else None
        controller = SeedController.from_scenario(s, reference_filter=safety)
    actuation: Actuation = WorldActuation(world)
    if s.faults.of("push", "motor", "collision"):
        actuation = FaultyActuation(actuation, s.faults, s.robots)
    # fault recovery and the safety report read every step: those runs keep their whole history
    log = RunLog(None if log_format is None else out / f"log.{log_format}", s.n, every=log_every,
                 keep_all=bool(s.faults.faults) or safety is not None, planned_steps=planned_steps(s))
    return Parts(world, sense, controller, actuation, VoltageGuard(s.controller.u_max), log, dropped, slots,
                 safety)


def _annotated(s: Scenario, out: Path | None, video: bool, sinks: Sequence[Callable[[Frame], None]],
               size: tuple[int, int] | None = None):
    """The annotated frames' writer: `out`/video.mp4 (if `video`) and `sinks`,
    off the loop's thread when there are sinks; None when nothing is written.
    `size`: the frames' (default the camera's)."""
    from visform.report.overlay import open_writer

    writer = open_writer(out / "video.mp4", s.camera.fps, size or s.camera.size) if video else None
    if not sinks:
        return writer
    from visform.io.background_frames import BackgroundFrames

    return BackgroundFrames(([writer.write] if writer else []) + list(sinks), [writer.release] if writer else [])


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

    def __init__(self, s: Scenario, parts: Parts, log_extra: Callable[[], tuple] | None = None,
                 clock: StageClock | None = None):
        """`log_extra()`, called after each step's voltages went out, gives the
        values of the log's extra columns (live runs: their timing); `clock`
        times the stages (sense, control, physics, log)."""
        self.s, self.parts, self.log = s, parts, parts.log
        self.dt = s.timing.control_dt
        self.k = 0
        self._no_truth = np.full((s.n, 3), np.nan)
        self.log_extra = log_extra
        self.clock = clock or NO_CLOCK
        self.slots = parts.slots
        self._observed: Observed | None = None
        parts.actuation.start(0.0)

    def observe(self) -> Observed:
        """The measurement at the current control time, the desired formation and the error."""
        if self._observed is None:
            t = self.k * self.dt
            m = self.clock.timed("sense", self.parts.sensing.measure, t)
            desired = self.slots.desired(t, m.pose[:, :2])
            self._observed = Observed(t, m, desired, formation_error(m.pose[:, :2], desired[0]))
        return self._observed

    def step(self, voltages: Voltages | None = None) -> StepRecord:
        o, p = self.observe(), self.parts
        t, m, desired, e = o.t, o.measurement, o.desired, o.error
        self._observed = None
        u = self.clock.timed("control", p.controller.voltages, t, m, desired) if voltages is None else voltages
        u = p.guard(u, m.stale)   # last: non-finite -> 0 V, |u| <= u_max, long unseen -> 0 V
        truth = self._no_truth if p.world is None else p.world.poses    # before the world moves on
        p.sensing.applied(u)
        self.k += 1
        self.clock.timed("physics", p.actuation.apply, u, t, self.k * self.dt)
        self.clock.timed("log", self.log.write, t, truth, m.pose, u, e,
                         () if self.log_extra is None else self.log_extra(), m.coasting, m.stale)
        return StepRecord(t, m, u, e)

    def close(self) -> dict:
        """Close the parts and the log; the summary's extra keys from every stage."""
        p = self.parts
        self.clock.timed("log", self.log.close)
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


def planned_steps(s: Scenario) -> int:
    """The control steps of a whole run of `s`."""
    return int(round(s.timing.duration / s.timing.control_dt))
