"""The tracker for a marker model seen through a camera view: the marks' size
in pixels (`px_per_unit`), the view's handedness (`mirrored`), the Tracker's
keyword arguments that follow from them (`tracker_options`) and the tracker
itself (`make_tracker`). The homography, when there is one, is the floor's
world-to-image map (a calibration file's ``[camera]``, a dataset's meta.json
or a scenario's camera)."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from visform.common.specs import MarkerGeometry
from visform.vision.colours import ColourClasses, MarkerColours
from visform.vision.tracker import Tracker


def _centre_jacobian(H: NDArray, size: tuple[int, int]) -> NDArray[np.float64]:
    """The homography's 2 x 2 Jacobian at the image centre (the floor point seen there)."""
    from visform.camera.homography import jacobian, unproject

    centre = unproject(H, np.array([[(size[0] - 1) / 2, (size[1] - 1) / 2]]))
    return jacobian(H, centre)[0]


def px_per_unit(units: str, H: NDArray | None, size: tuple[int, int]) -> float | None:
    """Image pixels per unit of a marker model's sizes: 1 in px; in m, the
    homography's scale at the image centre (None without a homography)."""
    if units == "px":
        return 1.0
    if H is None:
        return None
    return float(np.sqrt(abs(np.linalg.det(_centre_jacobian(H, size)))))


def mirrored(H: NDArray | None, size: tuple[int, int]) -> bool:
    """Whether the homography shows the floor mirrored (the Jacobian's
    determinant at the image centre is positive; a camera looking down gives
    a negative one, as image v points down). False without a homography."""
    if H is None:
        return False
    return bool(np.linalg.det(_centre_jacobian(H, size)) > 0)


def tracker_options(model: MarkerGeometry | None, H: NDArray | None, size: tuple[int, int],
                    roi: NDArray | None = None) -> dict:
    """The Tracker's keyword arguments for a marker model (None: bars, as
    learned from the frames), with the marks' size in px and the view's
    handedness when a homography tells them, and a region of interest."""
    options = {} if roi is None else {"roi": roi}
    if model is not None:
        options.update(marker=model, px_per_unit=px_per_unit(model.units, H, size), mirrored=mirrored(H, size))
    return options


def make_tracker(robots: Sequence[MarkerColours], size: tuple[int, int], model: MarkerGeometry | None = None,
                 H: NDArray | None = None, classes: ColourClasses | None = None,
                 roi: NDArray | None = None) -> Tracker:
    """The tracker for these robots and this marker model (see `tracker_options`)."""
    return Tracker(robots, size, colour_classes=classes, **tracker_options(model, H, size, roi))
