"""What the controller knows at a control step, and the sensing protocol that
supplies it: ideal sensing of the world's state (the seed's simulations) or a
camera (:mod:`visform.sim.camera_sensing`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from visform.common.types import Mask, Poses, Voltages


@dataclass
class Measurement:
    """What the controller knows at a control step, in control-plane units."""

    pose: Poses             # (n, 3) position and heading used by the controller (NaN: unknown)
    speed: np.ndarray       # (n,) signed speed along the heading
    turn_rate: np.ndarray   # (n,) heading rate
    J_v: np.ndarray | None = None     # (n,) image Jacobians (image plane only)
    J_phi: np.ndarray | None = None
    coasting: Mask | None = None      # (n,) estimate extrapolated this step (camera)
    stale: Mask | None = None         # (n,) not seen for longer than the estimator coasts


class Sensing(Protocol):
    def measure(self, t: float) -> Measurement:
        """The measurement at control time t (s)."""

    def applied(self, voltages: Voltages) -> None:
        """The voltages sent after this step's measurement (for estimators that use them)."""

    def close(self) -> dict:
        """Release resources; what it returns is merged into summary.json."""


class IdealSensing:
    """World-plane runs: the seed's simulations read the true state."""

    def __init__(self, world):
        self.world = world

    def measure(self, t: float) -> Measurement:
        v = self.world.velocities
        return Measurement(self.world.poses.copy(), v[:, 0], v[:, 1])   # the world's stays read-only

    def applied(self, voltages: Voltages) -> None:
        """Ideal sensing needs no model of the applied voltages."""

    def close(self) -> dict:
        return {}
