"""Image-plane sensing for the closed loop: render -> track -> filter ->
Jacobians. The camera sees the world (it renders the true poses, as a real
camera would); everything after the frame uses only the frame and the
voltages the controller itself applied."""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np

from visform.calibrate.colours import classes_from_calibration
from visform.camera.homography import unproject
from visform.camera.render import Renderer
from visform.common.errors import InputError
from visform.common.tables import Table
from visform.estimation.jacobian import (
    JacobianEstimator,
    homography_jacobians,
    image_rates,
)
from visform.estimation.spec import EstimationSpec
from visform.report.overlay import draw_overlay, open_writer
from visform.sim.loop import Measurement
from visform.sim.scenario import Scenario
from visform.vision.colours import MarkerColours
from visform.vision.tracker import Detections, Tracker


class CameraSensing:
    """Measurement for image-plane runs, with the optional annotated video
    and lossless recording of the camera stream. `faults` (a
    :class:`visform.sim.faults.FaultInjector`) alters what the camera sees and which
    frames reach the tracker."""

    def __init__(self, s: Scenario, world, out: Path, video: bool = True, record: str | None = None,
                 calibration=None, faults=None):
        self.s = s
        self.world = world
        self.faults = faults
        self.missed = Detections(np.zeros(s.n, bool), np.full((s.n, 2), np.nan), np.full(s.n, np.nan))
        cam = s.camera
        self.homography = cam.homography()
        self.est = EstimationSpec.from_table(Table(s.extra.get("estimation", {}),
                                                   f"{Path(s.source).name or s.name}: estimation"))
        J_v0, J_phi0 = self._priors(calibration)
        colours = [(r.front, r.back) for r in s.robots]
        self.renderer = Renderer(cam, s.markers, colours, s.effects, s.seed, arena=s.arena,
                                 board=s.board)
        self.tracker = Tracker([MarkerColours(r.id, r.front, r.back) for r in s.robots], cam.size,
                               colour_classes=classes_from_calibration(calibration))   # [colours], if any
        dt = s.timing.control_dt
        self.filter = self.est.pose_filter(s.n, dt)
        models = np.array([[r.model.Kv, r.model.Tv, r.model.Kphi, r.model.Tphi] for r in s.robots])
        self.jacobian = JacobianEstimator(*models.T, dt=dt, J_v0=J_v0, J_phi0=J_phi0,
                                          settings=self.est.jacobian,
                                          match_gains=self.filter.speed_turn_gains(),
                                          delay=cam.latency_frames)
        self.frames = 0
        self.queue: deque[np.ndarray] = deque(maxlen=cam.latency_frames + 1)
        self.last_u = np.zeros((s.n, 2))
        self.video = open_writer(out / "video.mp4", cam.fps, cam.size) if video else None
        self.record = open_writer(Path(record), cam.fps, cam.size, "FFV1") if record else None
        self.J: tuple[np.ndarray, np.ndarray] | None = None

    def _priors(self, calibration) -> tuple[np.ndarray, np.ndarray]:
        """J_v and J_phi starting values: the configured guesses, else the local
        Jacobians of a calibration homography at the image centre (never the
        true camera, which only the renderer knows)."""
        n, est = self.s.n, self.est
        H = calibration.camera.homography if calibration is not None and calibration.camera else None
        if H is None and (est.jv_prior is None or est.jphi_prior is None):
            raise InputError(f"{self.s.name}: estimation.jv_prior and jphi_prior are needed when "
                             "no --calibration file gives a camera homography")
        if H is not None:
            centre = unproject(H, np.array([[self.s.camera.width / 2, self.s.camera.height_px / 2]]))
            jv, jphi = homography_jacobians(H, np.repeat(centre, n, axis=0), np.zeros(n))
        jv = np.full(n, est.jv_prior) if est.jv_prior is not None else jv
        jphi = np.full(n, est.jphi_prior) if est.jphi_prior is not None else jphi
        return jv, jphi

    def measure(self, t: float) -> Measurement:
        poses = self.world.poses
        frame = self.renderer.render(poses, t)
        if self.faults is not None:
            frame = self.faults.camera(frame, poses, t)      # occluders, lighting, noise bursts
        self.frames += 1
        if self.record is not None:
            self.record.write(frame)
        self.queue.append(frame if self.queue.maxlen == 1 else frame.copy())
        seen = self.queue[0]
        delivered = seen if self.faults is None else self.faults.deliver(seen, t)
        det = self.missed if delivered is None else self.tracker.update(delivered)   # dropped: coast
        z = np.column_stack([det.uv, det.heading])
        f = self.filter.update(z, det.detected)
        speed, turn = image_rates(f.pose, f.rates)
        # A re-acquired track's rates need a second to settle before they teach J.
        J_v, J_phi = self.jacobian.update(self.last_u, speed, turn,
                                          valid=~f.coasting & (f.track_age > 1.0))
        self.J = (J_v, J_phi)
        if self.video is not None:
            desired = self.s.formation.at(t)[0]
            label = f"t = {t:5.2f} s   J_v = {np.nanmean(J_v):.0f} px/m"
            self.video.write(draw_overlay(seen if delivered is None else delivered, det.detected,
                                          det.uv, det.heading, desired, label))
        pose = np.where(np.isfinite(f.pose), f.pose, np.nan)
        return Measurement(pose, speed, turn, J_v, J_phi, f.coasting, f.age > self.est.max_coast)

    def applied(self, voltages: np.ndarray) -> None:
        self.last_u = voltages

    def close(self) -> dict:
        for w in (self.video, self.record):
            if w is not None:
                w.release()
        J_v, J_phi = self.J if self.J is not None else (None, None)
        return {"homography": self.homography.tolist(), "frames": self.frames,
                "jacobians_final": None if J_v is None else {"J_v": J_v.tolist(), "J_phi": J_phi.tolist()}}
