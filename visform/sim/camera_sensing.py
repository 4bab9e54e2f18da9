"""Image-plane sensing for the closed loop: a frame source -> perception ->
online Jacobians. The simulated camera renders the world (as a real camera
sees it); everything after the frame uses only the frame and the voltages the
controller itself applied.

The simulated camera's chain of frame sources (each ``capture(t) -> frame |
None``): the renderer, scene faults (occlusion, lighting, noise), the lossless
recording, the camera's known latency, delivery faults (extra latency, drops).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Protocol

import numpy as np

from visform.camera.render import Renderer
from visform.common.errors import InputError
from visform.common.rig import Rig
from visform.common.stage_clock import NO_CLOCK, StageClock
from visform.common.types import Frame, Voltages
from visform.estimation.jacobian import JacobianEstimator, image_rates
from visform.report.overlay import draw_overlay, open_writer
from visform.sim.faults.camera import DeliveryFaults, SceneFaults
from visform.sim.perception import Perception
from visform.sim.scenario import Scenario
from visform.sim.sensing import Measurement

_STREAMS = 0xFA_0175   # entropy word that keeps fault randomness apart from the renderer's


class FrameSource(Protocol):
    def capture(self, t: float) -> Frame | None:
        """The frame for control time t (s), or None when none arrived."""

    def close(self) -> None:
        """Release the source."""


class RenderedCamera:
    """The simulated camera: the renderer's view of the world's true poses
    (`clock` times the render, "render")."""

    def __init__(self, renderer: Renderer, world, clock: StageClock | None = None):
        self.renderer, self.world = renderer, world
        self.clock = clock or NO_CLOCK

    def capture(self, t: float) -> Frame:
        return self.clock.timed("render", self.renderer.render, self.world.poses, t)

    def close(self) -> None:
        """Nothing to release."""


class Recording:
    """Writes every frame of `source` to a lossless (FFV1) video file."""

    def __init__(self, source: FrameSource, path: Path, fps: float, size: tuple[int, int]):
        self.source = source
        self.writer = open_writer(path, fps, size, "FFV1")

    def capture(self, t: float) -> Frame | None:
        frame = self.source.capture(t)
        if frame is not None:
            self.writer.write(frame)
        return frame

    def close(self) -> None:
        self.writer.release()
        self.source.close()


class KnownLatency:
    """Frames of `source` delivered `frames` frames late: the camera's latency,
    which the estimator knows of and compensates."""

    def __init__(self, source: FrameSource, frames: int):
        self.source = source
        self.queue: deque[Frame] = deque(maxlen=frames + 1)

    def capture(self, t: float) -> Frame | None:
        frame = self.source.capture(t)
        # the renderer reuses its buffers: a queue longer than one keeps copies
        self.queue.append(frame if self.queue.maxlen == 1 else frame.copy())
        return self.queue[0]

    def close(self) -> None:
        self.source.close()


class CameraSensing:
    """Measurement for image-plane runs from any frame source: perception, then
    speed and turn rate in the image and the online Jacobians J_v, J_phi
    (seed eqs. 17-20) learnt from the voltages applied. Writes the annotated
    video when given a `video` writer (``write(frame)``, ``release()``);
    `desired` (t -> slots (n, 2) in slot order, ideal px, and each robot's
    slot (n,) or None: a run's SlotAssignment.drawn) is drawn on it through the
    perception's lens, if any. `clock` times the Jacobians ("jacobian");
    `on_estimate(estimate)` is called with each delivered frame's perception
    (a live run's pose stream)."""

    def __init__(self, source: FrameSource, perception: Perception, jacobian: JacobianEstimator,
                 robot_ids, max_coast: float, homography=None, video=None, desired=None,
                 clock: StageClock | None = None, on_estimate=None):
        self.source, self.perception, self.jacobian = source, perception, jacobian
        self.on_estimate = on_estimate
        self.distort = perception.lens.distort if perception.lens is not None else None
        self.ids, self.max_coast = list(robot_ids), max_coast
        self.homography, self.video, self.desired = homography, video, desired
        self.clock = clock or NO_CLOCK
        n = len(self.ids)
        self.frames = 0
        self.last_u = np.zeros((n, 2))
        self._frame: Frame | None = None
        self.J: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def frame(self) -> Frame | None:
        """The last frame the camera delivered (the tracker's view), None before any."""
        return self._frame

    def measure(self, t: float) -> Measurement:
        frame = self.source.capture(t)
        self.frames += 1
        if frame is not None:
            self._frame = frame
        est = self.perception.update(frame)           # None (dropped): the filter coasts
        f, det = est.filtered, est.detections
        if frame is not None and self.on_estimate is not None:
            self.on_estimate(est)
        speed, turn = image_rates(f.pose, f.rates)
        # A re-acquired track's rates need a second to settle before they teach J.
        J_v, J_phi = self.clock.timed("jacobian", self.jacobian.update, self.last_u, speed, turn,
                                      ~f.coasting & (f.track_age > 1.0))
        self.J = (J_v, J_phi)
        if self.video is not None and self._frame is not None:
            slots, slot_of = self.desired(t) if self.desired is not None else (None, None)
            label = f"t = {t:5.2f} s   J_v = {np.nanmean(J_v):.0f} px/m"
            self.video.write(draw_overlay(self._frame, self.ids, det.detected, det.uv,
                                          det.heading, slots, label, self.distort, slot_of))
        return Measurement(f.pose, speed, turn, J_v, J_phi, f.coasting, f.age > self.max_coast)

    def applied(self, voltages: Voltages) -> None:
        self.last_u = voltages

    def close(self) -> dict:
        self.source.close()
        if self.video is not None:
            self.video.release()
        J_v, J_phi = self.J if self.J is not None else (None, None)
        out = {"frames": self.frames,
               "jacobians_final": None if J_v is None else {"J_v": J_v.tolist(), "J_phi": J_phi.tolist()}}
        if self.homography is not None:
            out = {"homography": self.homography.tolist(), **out}
        return out


def simulated_camera(s: Scenario, world, record: str | None = None,
                     clock: StageClock | None = None, camera: int = 0) -> tuple[FrameSource, dict]:
    """The chain of frame sources of scenario `s`'s camera number `camera`
    watching `world`, and its delivery-fault wrapper's drop counts (by fault index).
    Each camera draws its own sensor noise and faults (the first camera's are
    those of a one-camera run); `record` is the first camera's recording, the
    others' beside it (``NAME.cam<id>.mkv``)."""
    cam, effects = s.cameras[camera], s.effects_of(camera)
    if effects.codec != "none":
        raise InputError(f"{s.name}: effects.codec {effects.codec!r}: a codec round trip is made by "
                         "`visform dataset make` only (the closed loop's camera renders frames without it)")
    colours = [(r.front, r.back) for r in s.robots]
    streams = [s.seed, _STREAMS] + ([cam.id] if camera else [])
    seed = s.seed if not camera else int(np.random.SeedSequence(streams).generate_state(1)[0])
    renderer = Renderer(cam, s.markers, colours, effects, seed, arena=s.arena, board=s.board)
    drop_ss, noise_ss = np.random.SeedSequence(streams).spawn(2)
    source: FrameSource = RenderedCamera(renderer, world, clock)
    if s.faults.of("occlusion", "lighting", "noise"):
        source = SceneFaults(source, s.faults, world, cam.homography(), np.random.default_rng(noise_ss))
    if record:
        path = Path(record) if not camera else Path(record).with_stem(f"{Path(record).stem}.cam{cam.id}")
        source = Recording(source, path, cam.fps, cam.size)
    source = KnownLatency(source, cam.latency_frames)
    dropped: dict = {}
    if s.faults.of("latency", "frame_drops"):
        source = DeliveryFaults(source, s.faults, np.random.default_rng(drop_ss))
        dropped = source.dropped
    return source, dropped


def estimators(s: Scenario, rig: Rig, camera: int = 0,
               clock: StageClock | None = None) -> tuple[Perception, JacobianEstimator]:
    """The perception of `rig`'s camera and the online Jacobian estimator of
    scenario `s` (its estimation settings; the rig's motor models and J
    priors): what any camera in the loop, simulated or live, is read through."""
    est, dt = s.estimation, s.timing.control_dt
    if rig.jv_prior is None or rig.jphi_prior is None:
        raise InputError(f"{s.name}: estimation.jv_prior and jphi_prior are needed when "
                         "no calibration file gives a camera homography")
    perception = Perception.of_rig(rig, dt, est, camera=camera, clock=clock)
    models = np.array([[r.model.Kv, r.model.Tv, r.model.Kphi, r.model.Tphi] for r in rig.robots])
    jacobian = JacobianEstimator(*models.T, dt=dt, J_v0=rig.jv_prior, J_phi0=rig.jphi_prior,
                                 settings=est.jacobian, match_gains=perception.filter.speed_turn_gains(),
                                 delay=rig.cameras[camera].latency_frames)
    return perception, jacobian


def camera_sensing(s: Scenario, rig: Rig, world, video=None, record: str | None = None,
                   desired=None, clock: StageClock | None = None) -> tuple[CameraSensing, dict]:
    """Camera-in-the-loop sensing of scenario `s` through `rig` (the simulated
    camera renders the world; the rig is what the tracker and estimator know),
    and the frame-drop counts of its faults. `video`: the annotated video's
    writer; `desired`: the slots drawn on it."""
    source, dropped = simulated_camera(s, world, record, clock)
    perception, jacobian = estimators(s, rig, clock=clock)
    sensing = CameraSensing(source, perception, jacobian, rig.ids, s.estimation.max_coast,
                            homography=s.camera.homography(), video=video, desired=desired, clock=clock)
    return sensing, dropped
