"""Perception: frames in, estimated robot poses out. The one pipeline that
the camera loop, `visform track` and the benchmarks share:

tracker (colour segmentation, blobs, marker pairs) -> optional undistortion
through the lens model -> alpha-beta (g-h) filters -> coasting over missing
frames -> optional world mapping through a homography.

With a lens, the measured points are undistorted (cv2.undistortPoints,
iterated to convergence) before filtering: the filters, their rates, the
Jacobians and the world mapping all live in ideal (undistorted) pixels, the
plane of the seed's image-plane model (see visform.camera.lens); the raw
detections stay in the estimate for overlays on the raw frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
import numpy as np

from visform.camera.homography import unproject, unproject_heading
from visform.camera.lens import Lens
from visform.common.rig import Rig
from visform.common.stage_clock import NO_CLOCK, StageClock
from visform.common.types import Frame, Matrix3, Poses
from visform.estimation.alphabeta import FilteredPoses
from visform.estimation.spec import EstimationSpec
from visform.vision.tracker import Detections, Tracker
from visform.vision.tracker_setup import make_tracker


@dataclass(frozen=True)
class Estimate:
    """One frame's perception: the raw detections (raw frame pixels), the
    measured poses the filter took (n, 3) (ideal pixels: the detections
    undistorted; NaN where not detected), the filtered poses and rates, and
    (with a homography) the world poses (n, 6): measured x, y, theta then
    filtered x_f, y_f, theta_f (m, rad; NaN where unknown)."""

    detections: Detections
    filtered: FilteredPoses
    world: Poses | None = None
    measured: Poses | None = None


def world_poses(H: Matrix3, pose: Poses) -> Poses:
    """Image poses (n, 3) [u, v, heading] to world poses (n, 3) [x, y, theta]
    through the world-to-image homography H (NaN rows stay NaN)."""
    with np.errstate(invalid="ignore"):
        return np.column_stack([unproject(H, pose[:, :2]), unproject_heading(H, pose[:, :2], pose[:, 2])])


class Perception:
    """`tracker` (its robots, frame size, marker model, colour classes, region
    of interest) and a pose filter for frames arriving every `dt` s.
    ``update(None)`` is a frame that never came (dropped): the filter coasts
    one period. `lens` (the calibrated lens model) undistorts the
    measurements; `world` (a homography, world m -> ideal px) adds world
    poses to each estimate. `clock` (a StageClock) times the tracker
    ("track") and the filter ("filter")."""

    def __init__(self, tracker: Tracker, dt: float, estimation: EstimationSpec = EstimationSpec(),
                 lens: Lens | None = None, world: Matrix3 | None = None, clock: StageClock | None = None):
        n = len(tracker.robots)
        self.tracker = tracker
        self.filter = estimation.pose_filter(n, dt)
        self.world = world
        self.lens = lens
        self.clock = clock or NO_CLOCK
        self.max_gap = int(math.ceil(estimation.max_coast / dt)) + 1   # coasting longer changes nothing
        self.missed = Detections(np.zeros(n, bool), np.full((n, 2), np.nan), np.full(n, np.nan))
        self._unseen = np.full((n, 3), np.nan)

    @classmethod
    def of_rig(cls, rig: Rig, dt: float, estimation: EstimationSpec = EstimationSpec(), *,
               camera: int = 0, world: bool = False, clock: StageClock | None = None) -> "Perception":
        """The perception of `rig`'s camera number `camera`: its tracker takes
        the marks' size and the view's handedness from the camera's calibrated
        homography; `world`: estimates carry world poses through that homography."""
        cam = rig.cameras[camera]
        tracker = make_tracker(rig.colours, cam.size, rig.marker, cam.homography, rig.colour_classes, cam.roi)
        return cls(tracker, dt, estimation, cam.lens, cam.homography if world else None, clock)

    def update(self, frame: Frame | None, missing: int = 0) -> Estimate:
        """The estimate after `frame`; `missing` frames were lost before it (the
        filter coasts over their periods first, so its rates stay true)."""
        det = self.missed if frame is None else self.clock.timed("track", self.tracker.update, frame)
        for _ in range(min(missing, self.max_gap)):
            self.filter.update(self._unseen, self.missed.detected)
        z = np.empty((len(det.heading), 3))          # the measured poses [u, v, heading]
        z[:, :2] = det.uv
        z[:, 2] = det.heading
        if self.lens is not None and det.detected.any():
            z[det.detected] = self.lens.undistort_poses(z[det.detected])
        f = self.clock.timed("filter", self.filter.update, z, det.detected)
        world = None
        if self.world is not None:
            H = self.world
            world = np.column_stack([world_poses(H, z), world_poses(H, f.pose)])
        return Estimate(det, f, world, z)
