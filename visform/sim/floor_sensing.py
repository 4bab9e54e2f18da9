"""World-plane sensing through several cameras over one floor (a scenario's
``sensing = "cameras"``): every camera's frame -> the fused floor perception
(:mod:`visform.sim.floor_perception`) -> the seed's world-plane law with the
camera-measured poses (metres), speeds and turn rates. Nothing here reads the
world's truth: the simulated cameras render it, as real cameras see it.

The cameras come as one object, ``capture(t) -> one frame (or None) per
camera`` and ``close()``: the simulated cameras here, a live rig's
synchronised streams elsewhere.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from typing import Callable, Protocol, Sequence

import numpy as np

from visform.camera.coverage import unseen_area
from visform.camera.homography import project
from visform.common.rig import Rig
from visform.common.stage_clock import NO_CLOCK, StageClock
from visform.common.types import Frame, Voltages
from visform.report.overlay import draw_overlay
from visform.sim.camera_sensing import FrameSource, simulated_camera
from visform.sim.floor_perception import FloorEstimate, FloorPerception
from visform.sim.scenario import Scenario
from visform.sim.sensing import Measurement

MOSAIC_WIDTH = 1280     # px: the annotated video's width when it shows several cameras side by side


class CameraSet(Protocol):
    def capture(self, t: float) -> Sequence[Frame | None]:
        """One frame per camera for control time t (s), None where none arrived."""

    def close(self) -> None:
        """Release the cameras."""


class SimulatedCameras:
    """The scenario's simulated cameras, each its own chain of frame sources
    (:func:`visform.sim.camera_sensing.simulated_camera`) over one world."""

    def __init__(self, sources: Sequence[FrameSource]):
        self.sources = list(sources)

    def capture(self, t: float) -> list[Frame | None]:
        return [s.capture(t) for s in self.sources]

    def close(self) -> None:
        for s in self.sources:
            s.close()


class Mosaic:
    """Several cameras' frames side by side, on a grid of ``cols`` columns
    (two up to four cameras, then the square root), each cell scaled to fit
    :data:`MOSAIC_WIDTH`."""

    def __init__(self, sizes: Sequence[tuple[int, int]]):
        k = len(sizes)
        self.cols = k if k <= 2 else (2 if k <= 4 else math.ceil(math.sqrt(k)))
        rows = math.ceil(k / self.cols)
        w, h = max(s[0] for s in sizes), max(s[1] for s in sizes)
        self.scale = min(1.0, MOSAIC_WIDTH / (self.cols * w))
        self.cell = (int(round(w * self.scale)), int(round(h * self.scale)))
        self.size = (self.cell[0] * self.cols, self.cell[1] * rows)
        self._out = np.zeros((self.size[1], self.size[0], 3), np.uint8)

    def compose(self, frames: Sequence[Frame]) -> Frame:
        import cv2

        for i, f in enumerate(frames):
            r, c = divmod(i, self.cols)
            cell = self._out[r * self.cell[1]:(r + 1) * self.cell[1], c * self.cell[0]:(c + 1) * self.cell[0]]
            if f.shape[:2] == cell.shape[:2]:
                cell[:] = f
            else:
                cv2.resize(f, self.cell, dst=cell, interpolation=cv2.INTER_AREA)
        return self._out


class FloorSensing:
    """Measurement for world-plane runs from several cameras: the fused floor
    perception's filtered poses, and speed and turn rate from its rates.
    `video` (``write(frame)``, ``release()``) gets every camera's frame with
    its detections and the desired slots (`desired(t)`: slots (n, 2) m in slot
    order and each robot's slot, drawn through each camera's calibration), side
    by side (:class:`Mosaic`); `on_estimate(estimate)` is called with each
    step's :class:`~visform.sim.floor_perception.FloorEstimate`."""

    def __init__(self, cameras: CameraSet, perception: FloorPerception, rig: Rig, max_coast: float,
                 video=None, desired=None, clock: StageClock | None = None,
                 on_estimate: Callable[[FloorEstimate], None] | None = None):
        self.cameras, self.perception, self.rig = cameras, perception, rig
        self.max_coast, self.video, self.desired = max_coast, video, desired
        self.clock = clock or NO_CLOCK
        self.on_estimate = on_estimate
        self.ids = rig.ids
        self.mosaic = Mosaic([c.size for c in rig.cameras]) if video is not None else None
        self._frames: list[Frame | None] = [None] * len(rig.cameras)
        self.estimate: FloorEstimate | None = None

    def measure(self, t: float) -> Measurement:
        frames = self.cameras.capture(t)
        est = self.perception.update(frames)
        self.estimate = est
        if self.on_estimate is not None:
            self.on_estimate(est)
        f = est.filtered
        heading = f.pose[:, 2]
        speed = f.rates[:, 0] * np.cos(heading) + f.rates[:, 1] * np.sin(heading)
        if self.video is not None:
            self._write_video(t, frames, est)
        return Measurement(f.pose, speed, f.rates[:, 2].copy(), None, None, f.coasting, f.age > self.max_coast)

    def _write_video(self, t: float, frames: Sequence[Frame | None], est: FloorEstimate) -> None:
        for c, frame in enumerate(frames):
            if frame is not None:
                self._frames[c] = frame
        if any(f is None for f in self._frames):
            return
        slots, slot_of = self.desired(t) if self.desired is not None else (None, None)
        drawn = []
        for c, (cam, frame, det) in enumerate(zip(self.rig.cameras, self._frames, est.detections)):
            ideal = None if slots is None else project(cam.homography, slots)
            label = f"t = {t:5.2f} s   camera {cam.id}"
            distort = cam.lens.distort if cam.lens is not None else None
            drawn.append(draw_overlay(frame, self.ids, det.detected, det.uv, det.heading, ideal, label,
                                      distort, slot_of))
        self.video.write(self.mosaic.compose(drawn))

    def applied(self, voltages: Voltages) -> None:
        """The fused floor perception needs no model of the applied voltages."""

    def close(self) -> dict:
        self.cameras.close()
        if self.video is not None:
            self.video.release()
        return {**self.perception.report(), "frames": int(self.perception.frames.max(initial=0))}


def check_coverage(s: Scenario, rig: Rig) -> float:
    """The part of `s`'s arena (m^2) that the rig's calibrated views leave
    unseen; a warning on stderr when there is any."""
    area = unseen_area(rig.cameras, s.arena)
    if area > 0:
        arena = ", ".join(f"{v:g}" for v in s.arena)
        sys.stderr.write(f"visform: warning: {s.name}: the cameras' calibrated views leave {area:.4f} m^2 of "
                         f"the arena [{arena}] unseen (robots there coast, then stop)\n")
    return area


def floor_sensing(s: Scenario, rig: Rig, world, video=None, record: str | None = None, desired=None,
                  clock: StageClock | None = None) -> tuple[FloorSensing, dict]:
    """World-plane sensing of scenario `s` through its simulated cameras (the
    rig's calibrations are what the perception knows), and the frame-drop
    counts of the cameras' faults, summed over the cameras."""
    perception = FloorPerception.of_rig(rig, s.timing.control_dt, s.estimation, clock)
    check_coverage(s, rig)
    sources, drops = [], []
    for i in range(len(s.cameras)):
        source, dropped = simulated_camera(s, world, record, clock, camera=i)
        sources.append(source)
        drops.append(dropped)
    sensing = FloorSensing(SimulatedCameras(sources), perception, rig, s.estimation.max_coast, video, desired,
                           clock)
    return sensing, SummedDrops(drops)


class SummedDrops(Mapping):
    """Frame drops per fault index, summed over the cameras' delivery faults
    (each camera's counts grow during the run: summed when read)."""

    def __init__(self, per_camera: Sequence[dict]):
        self.per_camera = list(per_camera)

    def __getitem__(self, key) -> int:
        counts = [d[key] for d in self.per_camera if key in d]
        if not counts:
            raise KeyError(key)
        return sum(counts)

    def __iter__(self):
        return iter(sorted({k for d in self.per_camera for k in d}))

    def __len__(self) -> int:
        return len({k for d in self.per_camera for k in d})
