"""Image-plane sensing for the closed loop: render -> track -> filter ->
Jacobians. The camera sees the world (it renders the true poses, as a real
camera would); everything after the frame uses only the frame and the
voltages the controller itself applied."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from visform.camera.homography import local_scale
from visform.camera.render import Renderer
from visform.estimation.alphabeta import PoseFilter
from visform.errors import InputError
from visform.estimation.jacobian import JacobianEstimator
from visform.io.tables import Table
from visform.loop import Measurement
from visform.report.overlay import draw_overlay, open_writer
from visform.scenario import Scenario
from visform.vision.tracker import MarkerColours, Tracker


@dataclass(frozen=True)
class EstimationSpec:
    """The `[estimation]` table of an image-plane scenario."""

    pose_g: float          # alpha-beta gains on image position and heading
    pose_h: float
    jv_prior: float | None  # px/m; None: from the calibration homography
    jphi_prior: float       # d(image heading)/d(heading), about -1 for a camera looking down

    @classmethod
    def from_table(cls, t: Table) -> "EstimationSpec":
        spec = cls(
            pose_g=t.float("pose_g", 0.5, positive=True, high=1.0),
            pose_h=t.float("pose_h", 0.15, positive=True, high=2.0),
            jv_prior=t.float("jv_prior", None, positive=True) if t.has("jv_prior") else None,
            jphi_prior=t.float("jphi_prior", -1.0),
        )
        t.done()
        if spec.jphi_prior == 0:
            raise InputError(f"{t.where}.jphi_prior: must be non-zero")
        return spec


class CameraSensing:
    """Measurement for image-plane runs, with the optional annotated video
    and lossless recording of the camera stream."""

    def __init__(self, s: Scenario, world, out: Path, video: bool = True, record: str | None = None,
                 calibration=None):
        self.s = s
        self.world = world
        cam = s.camera
        self.homography = cam.homography()
        self.est = EstimationSpec.from_table(Table(s.extra.get("estimation", {}),
                                                   f"{Path(s.source).name or s.name}: estimation"))
        colours = [(r.front, r.back) for r in s.robots]
        self.renderer = Renderer(cam, s.markers, colours, s.effects, s.seed, arena=s.arena)
        classes = getattr(calibration, "colours", None) if calibration is not None else None
        self.tracker = Tracker([MarkerColours(r.id, r.front, r.back) for r in s.robots], cam.size,
                               colour_classes=classes)
        dt = s.timing.control_dt
        self.filter = PoseFilter(s.n, dt, g=self.est.pose_g, h=self.est.pose_h)
        models = np.array([[r.model.Kv, r.model.Tv, r.model.Kphi, r.model.Tphi] for r in s.robots])
        self.jacobian = JacobianEstimator(*models.T, dt=dt, J_v0=self._jv_prior(calibration),
                                          J_phi0=np.full(s.n, self.est.jphi_prior))
        self.frames = 0
        self.queue: deque[np.ndarray] = deque(maxlen=cam.latency_frames + 1)
        self.last_u = np.zeros((s.n, 2))
        self.video = open_writer(out / "video.mp4", cam.fps, cam.size) if video else None
        self.record = open_writer(Path(record), cam.fps, cam.size, "FFV1") if record else None
        self.last_detected = np.zeros(s.n, bool)

    def _jv_prior(self, calibration) -> np.ndarray:
        """J_v's starting value: the configured guess, else the local scale of a
        calibration homography at the image centre (never the true camera)."""
        n = self.s.n
        if self.est.jv_prior is not None:
            return np.full(n, self.est.jv_prior)
        H = getattr(calibration, "homography", None) if calibration is not None else None
        if H is None:
            raise InputError(f"{self.s.name}: estimation.jv_prior: needed when no --calibration "
                             "file gives a camera homography")
        centre = np.linalg.solve(H, [self.s.camera.width / 2, self.s.camera.height_px / 2, 1.0])
        xy = np.tile(centre[:2] / centre[2], (n, 1))
        return local_scale(H, xy, np.zeros(n))

    def measure(self, t: float) -> Measurement:
        frame = self.renderer.render(self.world.poses, t)
        self.frames += 1
        if self.record is not None:
            self.record.write(frame)
        self.queue.append(frame if self.queue.maxlen == 1 else frame.copy())
        seen = self.queue[0]
        det = self.tracker.update(seen)
        z = np.column_stack([det.uv, det.heading])
        f = self.filter.update(z, det.detected)
        heading = f.pose[:, 2]
        speed = f.rates[:, 0] * np.cos(heading) + f.rates[:, 1] * np.sin(heading)
        turn = f.rates[:, 2]
        J_v, J_phi = self.jacobian.update(self.last_u, speed, turn)
        if self.video is not None:
            desired = self.s.formation.at(t)[0]
            label = f"t = {t:5.2f} s   J_v = {np.nanmean(J_v):.0f} px/m"
            self.video.write(draw_overlay(seen, det.detected, det.uv, det.heading, desired, label))
        self.last_detected = det.detected
        pose = np.where(np.isfinite(f.pose), f.pose, np.nan)
        return Measurement(pose, speed, turn, J_v, J_phi)

    def applied(self, voltages: np.ndarray) -> None:
        self.last_u = voltages

    def close(self) -> dict:
        for w in (self.video, self.record):
            if w is not None:
                w.release()
        return {"homography": self.homography.tolist(), "frames": self.frames}
