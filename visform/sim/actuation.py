"""Where the loop's voltages go: the simulated world's motors here; real
robots over a link elsewhere. The loop calls :meth:`start` once, then
:meth:`apply` once a control step with the voltages to hold until t_next."""

from __future__ import annotations

from typing import Protocol

from visform.common.types import Voltages


class Actuation(Protocol):
    def start(self, t: float) -> None:
        """Before the first step, at time t (s)."""

    def apply(self, u: Voltages, t: float, t_next: float) -> None:
        """Hold voltages u (n, 2) [uR, uL] from control time t until t_next."""

    def close(self) -> dict:
        """Stop the motors and release resources; what it returns goes into summary.json."""


class WorldActuation:
    """The pymunk world's motors: holds the voltages while the world steps to t_next."""

    def __init__(self, world):
        self.world = world

    def start(self, t: float) -> None:
        """The world starts at its own time."""

    def apply(self, u: Voltages, t: float, t_next: float) -> None:
        self.world.step_to(u, t_next)

    def close(self) -> dict:
        return {}
