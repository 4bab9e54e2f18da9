"""The resolved rig: what the controller and the tracker know of the setup
beyond the scenario's dynamics (robots' colours and motor models, cameras,
marker model, colour classes, Jacobian priors), as one frozen value.
`visform.session.resolver.resolve` builds it from the files; the stages only
read it. It never holds the simulator's true camera (only the renderer has
that)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from visform.common.specs import MarkerGeometry, MotorModel
from visform.common.types import Matrix3, Points, Vector

if TYPE_CHECKING:
    from visform.camera.lens import Lens
    from visform.sim.scenario import Scenario
    from visform.vision.colours import ColourClasses, MarkerColours


@dataclass(frozen=True)
class CameraRig:
    """One camera as the loop and the tracker know it."""

    size: tuple[int, int]               # frames (width, height) px
    fps: float
    homography: Matrix3 | None = None   # world m -> ideal px, as calibrated (never the simulator's truth)
    lens: "Lens | None" = None          # the calibrated lens; measurements are undistorted through it
    roi: Points | None = None           # polygon (k, 2) px: nothing is searched or reported outside it
    latency_frames: int = 0             # the camera's known latency, compensated by the estimator
    id: int = 1                         # its id among the rig's cameras (the calibration's [[cameras]])


@dataclass(frozen=True)
class RobotRig:
    """One robot as the controller and the tracker know it."""

    id: int
    colours: "MarkerColours"            # nominal front and back marker colours
    model: MotorModel | None = None     # the controller's motor model (None: a track needs none)
    team: str = "yellow"                # its team in SSL-Vision packets: "yellow" or "blue"


@dataclass(frozen=True)
class Rig:
    """The resolved rig (see the module's docstring). ``cameras`` holds one
    camera per view, in the scenario's (or the live sources') order; one
    camera is a list of one, and ``camera`` is the first."""

    robots: tuple[RobotRig, ...]
    cameras: tuple[CameraRig, ...]
    marker: MarkerGeometry | None = None       # None: bars, their geometry learned from the frames
    colour_classes: "ColourClasses | None" = None   # calibrated classes (None: nominal colours)
    jv_prior: Vector | None = None             # (n,) J_v starting values, px/m
    jphi_prior: Vector | None = None           # (n,) J_phi starting values
    calibration: str | None = None             # the calibration file resolved, if any
    key_file: str | None = None                # the link key's file (the calibration's [link] key_file)

    @property
    def camera(self) -> CameraRig:
        return self.cameras[0]

    @property
    def ids(self) -> list[int]:
        return [r.id for r in self.robots]

    @property
    def teams(self) -> list[str]:
        return [r.team for r in self.robots]

    @property
    def colours(self) -> tuple["MarkerColours", ...]:
        return tuple(r.colours for r in self.robots)

    def believed(self, s: "Scenario") -> "Scenario":
        """Scenario `s` with the rig's motor models as the controller's belief
        (``RobotSpec.model``); the world's true motors are untouched."""
        models = {r.id: r.model for r in self.robots if r.model is not None}
        return replace(s, robots=tuple(replace(r, model=models.get(r.id, r.model)) for r in s.robots))
