"""Specs shared by several stages: the motor model of seed eq. (6), a robot's
spec, and the marker geometry that the world, the renderer and the tracker
all read (so what is simulated, drawn and searched for cannot drift apart)."""

from __future__ import annotations

from dataclasses import dataclass

from visform.common.errors import InputError
from visform.common.tables import Table
from visform.common.types import Vector


@dataclass(frozen=True)
class MotorModel:
    """Seed eq. (6) constants, SI units: Kv m/(s V), Tv s, Kphi rad/(s V), Tphi s."""

    Kv: float
    Tv: float
    Kphi: float
    Tphi: float

    @classmethod
    def from_table(cls, t: Table) -> "MotorModel":
        m = cls(**{k: t.float(k, positive=True, high=1e3) for k in ("Kv", "Tv", "Kphi", "Tphi")})
        t.done()
        return m


@dataclass(frozen=True)
class RobotSpec:
    id: int
    pose: Vector            # (3,) x, y in m, phi in rad: the world's initial pose
    gains: Vector           # (3,) k1, k2, k3 of seed eqs. (7), (9)
    motor: MotorModel       # the world's true constants
    model: MotorModel       # the controller's belief (defaults to `motor`)
    front: tuple[int, int, int]   # RGB marker colours
    back: tuple[int, int, int]


@dataclass(frozen=True)
class MarkerGeometry:
    """Robot body and colour bars, metres. Bars are rectangles centred on the
    robot's heading axis at +/- bar_offset from the robot's centre, `bar_length`
    across the heading and `bar_width` along it."""

    body_length: float = 0.075
    body_width: float = 0.065
    bar_length: float = 0.05
    bar_width: float = 0.016
    bar_offset: float = 0.02

    @classmethod
    def from_table(cls, t: Table) -> "MarkerGeometry":
        d = cls()
        g = cls(**{k: t.float(k, getattr(d, k), positive=True) for k in d.__dataclass_fields__})
        t.done()
        if g.bar_offset * 2 < g.bar_width:
            raise InputError(f"{t.where}.bar_offset: bars overlap (2*bar_offset < bar_width)")
        return g
