"""Specs shared by several stages: the motor model of seed eq. (6), a robot's
spec, and the marker geometry that the world, the renderer and the tracker
all read (so what is simulated, drawn and searched for cannot drift apart)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from visform.common.errors import InputError
from visform.common.tables import Table, check_rgb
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


MARKER_MODELS = ("bars", "dots", "halves")
_SIZES = {   # the size keys of each model (besides the body's)
    "bars": ("bar_length", "bar_width", "bar_offset"),
    "dots": ("front_radius", "back_radius", "spacing"),
    "halves": ("tag_length", "tag_width"),
}


@dataclass(frozen=True)
class Mark:
    """One colour mark of a marker model, in the robot's frame with x along the
    back-to-front axis: a rectangle (`along` x `across`) or a disc (`radius`)
    centred at `offset` on that axis."""

    offset: float
    along: float = 0.0
    across: float = 0.0
    radius: float = 0.0

    @property
    def disc(self) -> bool:
        return self.radius > 0

    @property
    def area(self) -> float:
        return float(np.pi * self.radius ** 2) if self.disc else self.along * self.across

    @property
    def extent(self) -> float:
        """Longer side (diameter of a disc)."""
        return 2 * self.radius if self.disc else max(self.along, self.across)


@dataclass(frozen=True)
class MarkerGeometry:
    """A marker model: the robot's body and its two colour marks, one frozen spec
    read by the world (body), the renderer (what is drawn) and the tracker
    (what is searched for). Sizes in `units` (``"m"`` or ``"px"``).

    - ``bars`` (the default): rectangles centred on the heading axis at +/-
      `bar_offset`, `bar_length` across the axis and `bar_width` along it, on a
      body darker than the bars;
    - ``dots``: discs of `front_radius` and `back_radius`, centres `spacing`
      apart (default: touching, the sum of the radii), on any body;
    - ``halves``: a `tag_length` (along the axis) x `tag_width` tag split
      across the axis into a front and a back half.

    The marks' midpoint is the robot's centre. `heading_offset` (degrees) is
    the angle from the back-to-front direction to the robot's forward
    direction, counterclockwise seen from above (as on the screen of a camera
    looking down): 90 when the colours sit side by side, back on the right of
    forward.
    `body_colour` (RGB) is the body the renderer draws under the marks."""

    body_length: float = 0.075
    body_width: float = 0.065
    bar_length: float = 0.05
    bar_width: float = 0.016
    bar_offset: float = 0.02
    model: str = "bars"
    units: str = "m"
    front_radius: float = 0.015
    back_radius: float = 0.015
    spacing: float | None = None
    tag_length: float = 0.06
    tag_width: float = 0.06
    heading_offset: float = 0.0
    body_colour: tuple[int, int, int] = (35, 37, 40)

    @classmethod
    def from_table(cls, t: Table) -> "MarkerGeometry":
        """``[markers]`` of a scenario or a calibration file, the ``marker``
        object of a markers file or a dataset's meta.json: `model` and `units`,
        then only that model's size keys (any other is an unknown key)."""
        d = cls()
        model = t.str("model", "bars", choices=MARKER_MODELS)
        keys = ("body_length", "body_width") + _SIZES[model]
        sizes = {k: t.float(k, getattr(d, k), positive=True) for k in keys if k != "spacing"}
        if "spacing" in keys:
            sizes["spacing"] = t.float("spacing", None, positive=True)
        g = cls(model=model, units=t.str("units", "m", choices=("m", "px")),
                heading_offset=t.float("heading_offset", 0.0, low=-360.0, high=360.0),
                body_colour=check_rgb(t.raw("body_colour", list(d.body_colour)), f"{t.where}.body_colour"),
                **sizes)
        t.done()
        if model == "bars" and g.bar_offset * 2 < g.bar_width:
            raise InputError(f"{t.where}.bar_offset: bars overlap (2*bar_offset < bar_width)")
        if model == "dots" and g.spacing is not None and g.spacing < g.front_radius + g.back_radius:
            raise InputError(f"{t.where}.spacing: dots overlap (spacing < front_radius + back_radius)")
        return g

    def to_table(self) -> dict:
        """The table :meth:`from_table` reads back (this model's keys only)."""
        keys = ("model", "units", "body_length", "body_width") + _SIZES[self.model] + ("heading_offset",)
        table = {k: getattr(self, k) for k in keys if getattr(self, k) is not None}
        table["body_colour"] = list(self.body_colour)
        return table

    @property
    def marks(self) -> tuple[Mark, Mark]:
        """The (front, back) marks."""
        if self.model == "bars":
            bar = dict(along=self.bar_width, across=self.bar_length)
            return Mark(self.bar_offset, **bar), Mark(-self.bar_offset, **bar)
        if self.model == "dots":
            return Mark(self.mark_spacing / 2, radius=self.front_radius), \
                Mark(-self.mark_spacing / 2, radius=self.back_radius)
        half = dict(along=self.tag_length / 2, across=self.tag_width)
        return Mark(self.tag_length / 4, **half), Mark(-self.tag_length / 4, **half)

    @property
    def mark_spacing(self) -> float:
        """Distance between the two marks' centres."""
        if self.model == "bars":
            return 2 * self.bar_offset
        if self.model == "dots":
            return self.spacing if self.spacing is not None else self.front_radius + self.back_radius
        return self.tag_length / 2

    @property
    def touching(self) -> bool:
        """The marks share a border (no body between them)."""
        return self.model == "halves" or (self.model == "dots" and self.mark_spacing
                                           <= (self.front_radius + self.back_radius) * 1.001)

    @property
    def footprint(self) -> tuple[float, float]:
        """Sides (along, across the back-to-front axis) of the rectangle that
        holds both marks, centred on the robot."""
        ext = [(abs(m.offset) + (m.radius if m.disc else m.along / 2), m.radius if m.disc else m.across / 2)
               for m in self.marks]
        return 2 * max(e[0] for e in ext), 2 * max(e[1] for e in ext)

    def scaled(self, k: float, units: str) -> "MarkerGeometry":
        """The same model with every size multiplied by `k`, in `units`."""
        sizes = ("body_length", "body_width", "bar_length", "bar_width", "bar_offset", "front_radius",
                 "back_radius", "tag_length", "tag_width")
        changes = {s: getattr(self, s) * k for s in sizes}
        changes["spacing"] = None if self.spacing is None else self.spacing * k
        return replace(self, units=units, **changes)


@dataclass(frozen=True)
class ObstacleSpec:
    """A static obstacle on the floor, world metres: a ``circle`` (centre,
    radius) or a ``rect`` (centre, size = [width, height], angle in rad)."""

    shape: str
    centre: Vector                  # (2,)
    radius: float = 0.0
    size: Vector | None = None      # (2,) rect: width (along its x) and height
    angle: float = 0.0

    SHAPES = ("circle", "rect")

    @classmethod
    def from_table(cls, t: Table) -> "ObstacleSpec":
        shape = t.str("shape", choices=cls.SHAPES)
        centre = t.vector("centre", 2, bound=1e6)
        if shape == "circle":
            o = cls(shape, centre, radius=t.float("radius", positive=True, high=1e6))
        else:
            o = cls(shape, centre, size=t.vector("size", 2, positive=True, bound=1e6),
                    angle=float(np.radians(t.float("angle", 0.0, low=-1e6, high=1e6))))
        t.done()
        return o

    def corners(self):
        """A rect's corners (4, 2), counter-clockwise."""
        hw, hh = self.size / 2.0
        local = np.array([[hw, hh], [-hw, hh], [-hw, -hh], [hw, -hh]])
        c, s = np.cos(self.angle), np.sin(self.angle)
        return self.centre + local @ np.array([[c, s], [-s, c]])
