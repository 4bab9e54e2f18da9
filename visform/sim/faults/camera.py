"""Camera faults as wrappers around a frame source (``capture(t) -> frame |
None``): what the camera sees (occlusion, lighting, noise bursts) and which
frames reach the tracker (extra latency, frame drops)."""

from __future__ import annotations

from collections import deque

import cv2
import numpy as np

from visform.camera.homography import project
from visform.common.types import Frame, Matrix3
from visform.sim.faults.spec import FaultsSpec, active
from visform.world import footprint


class SceneFaults:
    """Occluders over robots, a lighting step and noise bursts drawn into the
    frames of `source` (a new array while one is active, else the frame itself).
    An occluder covers the robot's true image footprint, as a hand over it would."""

    def __init__(self, source, spec: FaultsSpec, world, H: Matrix3, rng: np.random.Generator):
        self.source, self.world, self.H, self.rng = source, world, H, rng
        self.occlusion = [f for _, f in spec.of("occlusion")]
        self.lighting = [f for _, f in spec.of("lighting")]
        self.noise = [f for _, f in spec.of("noise")]

    def capture(self, t: float) -> Frame | None:
        frame = self.source.capture(t)
        occl = [f for f in self.occlusion if active(f, t)]
        light = [f for f in self.lighting if active(f, t)]
        noise = [f for f in self.noise if active(f, t)]
        if frame is None or not (occl or light or noise):
            return frame
        img = frame.copy()
        if occl:
            corners = footprint(self.world.poses, self.world.geometry)
            for f in occl:
                uv = project(self.H, corners[f.robot])
                m = f.params["margin"]
                lo, hi = np.floor(uv.min(0) - m), np.ceil(uv.max(0) + m)
                r, g, b = f.params["colour"]
                cv2.rectangle(img, (int(lo[0]), int(lo[1])), (int(hi[0]), int(hi[1])), (b, g, r), -1)
        for f in light:
            cv2.convertScaleAbs(img, dst=img, alpha=f.params["gain"])
        if noise:
            sigma = float(np.hypot.reduce([f.params["sigma"] for f in noise]))
            n = self.rng.standard_normal(img.shape, dtype=np.float32)
            img = np.clip(np.rint(img + sigma * n), 0, 255).astype(np.uint8)
        return img

    def close(self) -> None:
        self.source.close()


class DeliveryFaults:
    """Frames of `source` delayed by latency faults the estimator does not know
    of, or lost (None) with a frame-drop fault's probability; counts the drops
    per fault (``dropped``, by index in the spec)."""

    def __init__(self, source, spec: FaultsSpec, rng: np.random.Generator):
        self.source, self.rng = source, rng
        self.latency = [f for _, f in spec.of("latency")]
        self.drops = spec.of("frame_drops")
        self.dropped = {i: 0 for i, _ in self.drops}
        kmax = max([f.params["frames"] for f in self.latency], default=0)
        self.frames: deque[Frame] = deque(maxlen=kmax + 1)

    def capture(self, t: float) -> Frame | None:
        frame = self.source.capture(t)
        if self.latency and frame is not None:
            self.frames.append(frame.copy())
            k = max([f.params["frames"] for f in self.latency if active(f, t)], default=0)
            frame = self.frames[max(0, len(self.frames) - 1 - k)]
        lost = False
        for i, f in self.drops:
            if active(f, t) and self.rng.random() < f.params["probability"]:
                self.dropped[i] += 1
                lost = True
        return None if lost else frame

    def close(self) -> None:
        self.source.close()
