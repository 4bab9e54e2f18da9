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

from visform.calibrate.colours import classes_from_calibration
from visform.camera.homography import unproject
from visform.camera.render import Renderer
from visform.common.errors import InputError
from visform.common.types import Frame, Voltages
from visform.estimation.jacobian import (
    JacobianEstimator,
    homography_jacobians,
    image_rates,
)
from visform.io.markers import calibration_marker, calibration_roi
from visform.report.overlay import draw_overlay, open_writer
from visform.sim.faults.camera import DeliveryFaults, SceneFaults
from visform.sim.perception import Perception
from visform.sim.scenario import Scenario
from visform.sim.sensing import Measurement
from visform.vision.colours import MarkerColours

_STREAMS = 0xFA_0175   # entropy word that keeps fault randomness apart from the renderer's


class FrameSource(Protocol):
    def capture(self, t: float) -> Frame | None:
        """The frame for control time t (s), or None when none arrived."""

    def close(self) -> None:
        """Release the source."""


class RenderedCamera:
    """The simulated camera: the renderer's view of the world's true poses."""

    def __init__(self, renderer: Renderer, world):
        self.renderer, self.world = renderer, world

    def capture(self, t: float) -> Frame:
        return self.renderer.render(self.world.poses, t)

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
    video when given a `video` writer; `desired` (t -> slots (n, 2) in slot
    order, ideal px, and each robot's slot (n,) or None) is drawn on it through
    the perception's lens, if any (:meth:`draw_slots`: a run's assignment)."""

    def __init__(self, source: FrameSource, perception: Perception, jacobian: JacobianEstimator,
                 robot_ids, max_coast: float, homography=None, video=None, desired=None):
        self.source, self.perception, self.jacobian = source, perception, jacobian
        self.distort = perception.lens.distort if perception.lens is not None else None
        self.ids, self.max_coast = list(robot_ids), max_coast
        self.homography, self.video, self.desired = homography, video, desired
        n = len(self.ids)
        self.frames = 0
        self.last_u = np.zeros((n, 2))
        self.last_frame: Frame | None = None
        self.J: tuple[np.ndarray, np.ndarray] | None = None

    def measure(self, t: float) -> Measurement:
        frame = self.source.capture(t)
        self.frames += 1
        est = self.perception.update(frame)           # None (dropped): the filter coasts
        f, det = est.filtered, est.detections
        speed, turn = image_rates(f.pose, f.rates)
        # A re-acquired track's rates need a second to settle before they teach J.
        J_v, J_phi = self.jacobian.update(self.last_u, speed, turn,
                                          valid=~f.coasting & (f.track_age > 1.0))
        self.J = (J_v, J_phi)
        if self.video is not None:
            self.last_frame = frame if frame is not None else self.last_frame
            if self.last_frame is not None:
                slots, slot_of = self.desired(t) if self.desired is not None else (None, None)
                label = f"t = {t:5.2f} s   J_v = {np.nanmean(J_v):.0f} px/m"
                self.video.write(draw_overlay(self.last_frame, self.ids, det.detected, det.uv,
                                              det.heading, slots, label, self.distort, slot_of))
        return Measurement(f.pose, speed, turn, J_v, J_phi, f.coasting, f.age > self.max_coast)

    def draw_slots(self, assignment) -> None:
        """Draw each robot's slot as `assignment` (a SlotAssignment) assigns it."""
        if self.video is not None:
            self.desired = assignment.drawn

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


def calibrated_lens(calibration, size: tuple[int, int], where: str):
    """The calibration's lens model, checked against the frames' `size`; None without one."""
    cam = calibration.camera if calibration is not None else None
    if cam is None or cam.lens is None:
        return None
    if tuple(cam.image_size) != tuple(size):
        raise InputError(f"{calibration.path}: camera.image_size: the lens was calibrated on "
                         f"{cam.image_size[0]}x{cam.image_size[1]} frames, {where} gives {size[0]}x{size[1]}")
    return cam.lens


def jacobian_priors(s: Scenario, calibration) -> tuple[np.ndarray, np.ndarray]:
    """J_v and J_phi starting values: the configured guesses, else the local
    Jacobians of a calibration homography at the image centre (never the true
    camera, which only the renderer knows)."""
    n, est = s.n, s.estimation
    H = calibration.camera.homography if calibration is not None and calibration.camera else None   # ideal px
    if H is None and (est.jv_prior is None or est.jphi_prior is None):
        raise InputError(f"{s.name}: estimation.jv_prior and jphi_prior are needed when "
                         "no --calibration file gives a camera homography")
    if H is not None:
        centre = unproject(H, np.array([[s.camera.width / 2, s.camera.height_px / 2]]))
        jv, jphi = homography_jacobians(H, np.repeat(centre, n, axis=0), np.zeros(n))
    jv = np.full(n, est.jv_prior) if est.jv_prior is not None else jv
    jphi = np.full(n, est.jphi_prior) if est.jphi_prior is not None else jphi
    return jv, jphi


def simulated_camera(s: Scenario, world, record: str | None = None) -> tuple[FrameSource, dict]:
    """The simulated camera's chain of frame sources for scenario `s` watching
    `world`, and its delivery-fault wrapper's drop counts (by fault index)."""
    cam = s.camera
    if s.effects.codec != "none":
        raise InputError(f"{s.name}: effects.codec {s.effects.codec!r}: a codec round trip is made by "
                         "`visform dataset make` only (the closed loop's camera renders frames without it)")
    colours = [(r.front, r.back) for r in s.robots]
    renderer = Renderer(cam, s.markers, colours, s.effects, s.seed, arena=s.arena, board=s.board)
    drop_ss, noise_ss = np.random.SeedSequence([s.seed, _STREAMS]).spawn(2)
    source: FrameSource = RenderedCamera(renderer, world)
    if s.faults.of("occlusion", "lighting", "noise"):
        source = SceneFaults(source, s.faults, world, cam.homography(), np.random.default_rng(noise_ss))
    if record:
        source = Recording(source, Path(record), cam.fps, cam.size)
    source = KnownLatency(source, cam.latency_frames)
    dropped: dict = {}
    if s.faults.of("latency", "frame_drops"):
        source = DeliveryFaults(source, s.faults, np.random.default_rng(drop_ss))
        dropped = source.dropped
    return source, dropped


def estimators(s: Scenario, calibration, size: tuple[int, int]) -> tuple[Perception, JacobianEstimator]:
    """The perception (frames of `size` px) and the online Jacobian estimator of
    scenario `s`, with a calibration's colour classes and J priors: what any
    camera in the loop, simulated or live, is read through."""
    est, dt = s.estimation, s.timing.control_dt
    if calibration is None and s.calibration is not None:     # the scenario's own calibration file
        from visform.calibrate.file import read_calibration

        calibration = read_calibration(s.calibration)
    J_v0, J_phi0 = jacobian_priors(s, calibration)
    robots = [MarkerColours(r.id, r.front, r.back) for r in s.robots]
    # the calibration's [markers], else the scenario's other than bars; mark sizes in px only from a
    # calibration's homography (never the truth); the calibration's [roi], if any
    model = calibration_marker(calibration) or (None if s.markers.model == "bars" else s.markers)
    H = calibration.camera.homography if model is not None and calibration and calibration.camera else None
    perception = Perception(robots, size, dt, est, colour_classes=classes_from_calibration(calibration),
                            homography=H, marker=model, roi=calibration_roi(calibration, size),
                            lens=calibrated_lens(calibration, size, f"scenario {s.name}'s camera"))
    models = np.array([[r.model.Kv, r.model.Tv, r.model.Kphi, r.model.Tphi] for r in s.robots])
    jacobian = JacobianEstimator(*models.T, dt=dt, J_v0=J_v0, J_phi0=J_phi0, settings=est.jacobian,
                                 match_gains=perception.filter.speed_turn_gains(),
                                 delay=s.camera.latency_frames)
    return perception, jacobian


def camera_sensing(s: Scenario, world, out: Path, video: bool = True, record: str | None = None,
                   calibration=None) -> tuple[CameraSensing, dict]:
    """Camera-in-the-loop sensing of scenario `s` (the simulated camera, the
    scenario's estimator, a calibration's colour classes and J priors), and the
    frame-drop counts of its faults."""
    cam, est = s.camera, s.estimation
    source, dropped = simulated_camera(s, world, record)
    perception, jacobian = estimators(s, calibration, cam.size)
    writer = open_writer(out / "video.mp4", cam.fps, cam.size) if video else None
    sensing = CameraSensing(source, perception, jacobian, [r.id for r in s.robots], est.max_coast,
                            homography=cam.homography(), video=writer,
                            desired=lambda t: (s.formation.at(t)[0], None))
    return sensing, dropped
