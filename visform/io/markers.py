"""The markers file of `visform track --markers` and `calibrate colours
--markers`: JSON with the robots' nominal marker colours (the same ``robots``
list as a labelled-frames dataset's meta.json, so a meta.json serves too;
other keys are ignored) and, optionally, the marker model (the same keys as a
scenario's ``[markers]``)::

    {"marker": {"model": "dots", "units": "px", "front_radius": 8, "back_radius": 8,
                "heading_offset": 90},
     "robots": [{"id": 1, "front": [40, 200, 220], "back": [170, 220, 30], "team": "blue"}, ...]}

A robot's optional ``team`` (``"yellow"`` or ``"blue"``, default yellow) is
its team in SSL-Vision packets (visform.io.ssl_vision); a calibration file's
``[teams]`` table (``2 = "blue"``, keys the robots' ids) gives the same.

Sizes in ``"px"`` tell the tracker how large the marks are before it has seen
any; in ``"m"`` they do so when a homography is known (a calibration file's
``[camera]`` or a dataset's meta.json).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry
from visform.common.tables import Table, check_vector, load_json
from visform.vision.colours import MarkerColours, robots_from_json


TEAMS = ("yellow", "blue")     # SSL-Vision's two teams
DEFAULT_TEAM = "yellow"


@dataclass(frozen=True)
class Markers:
    robots: tuple[MarkerColours, ...]
    model: MarkerGeometry | None      # None: not given (the tracker's default, bars)
    teams: dict[int, str]             # robot id -> team, for the robots whose entry names one


def read_markers(path: str | Path) -> Markers:
    """The ``robots`` list and the optional ``marker`` model of a markers file."""
    data = load_json(path)
    if not isinstance(data, dict) or "robots" not in data:
        raise InputError(f"{path}: robots: missing (expected {{\"robots\": [{{\"id\", \"front\", \"back\"}}, ...]}})")
    model = MarkerGeometry.from_table(Table(data["marker"], f"{path}: marker")) if "marker" in data else None
    robots = robots_from_json(data["robots"], f"{path}: robots")
    teams = {r["id"]: check_team(r["team"], f"{path}: robots[{i}].team")
             for i, r in enumerate(data["robots"]) if "team" in r}
    return Markers(robots, model, teams)


def check_team(value: Any, where: str) -> str:
    """One of TEAMS, else InputError naming `where` and the value."""
    if value not in TEAMS:
        raise InputError(f"{where}: expected \"yellow\" or \"blue\", got {value!r}")
    return value


def calibration_teams(cal) -> dict[int, str]:
    """Robot id -> team of a calibration file's ``[teams]`` (empty without one)."""
    if cal is None or cal.teams is None:
        return {}
    teams = {}
    for key, value in cal.teams.items():
        where = f"{cal.path}: teams.{key}"
        if not str(key).isdigit() or int(key) < 1:
            raise InputError(f"{where}: keys are robot ids (positive integers: 1 = \"yellow\", 2 = \"blue\")")
        teams[int(key)] = check_team(value, where)
    return teams


def load_markers(path: str | Path) -> tuple[MarkerColours, ...]:
    """The ``robots`` list of a --markers JSON file."""
    return read_markers(path).robots


def read_roi(value: Any, where: str, size: tuple[int, int]) -> NDArray[np.float64]:
    """A region of interest: a polygon of >= 3 image points [[u, v], ...] px
    (the ``polygon`` of a calibration file's ``[roi]``)."""
    if not isinstance(value, list) or len(value) < 3:
        raise InputError(f"{where}: expected a polygon of at least 3 [u, v] points")
    pts = np.stack([check_vector(p, f"{where}[{i}]", 2) for i, p in enumerate(value)])
    w, h = size
    if not ((pts[:, 0] > -w) & (pts[:, 0] < 2 * w) & (pts[:, 1] > -h) & (pts[:, 1] < 2 * h)).all():
        raise InputError(f"{where}: points lie far off the {w}x{h} frame")
    x, y = pts[:, 0], pts[:, 1]
    if abs(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)) < 1.0:
        raise InputError(f"{where}: the polygon encloses no area")
    return pts


def calibration_marker(cal) -> MarkerGeometry | None:
    """The marker model of a calibration file's ``[markers]`` (None without one)."""
    if cal is None or cal.markers is None:
        return None
    return MarkerGeometry.from_table(Table(cal.markers, f"{cal.path}: markers"))


def calibration_roi(cal, size: tuple[int, int]) -> NDArray[np.float64] | None:
    """The region of interest of a calibration file's ``[roi] polygon`` (None without one)."""
    if cal is None or cal.roi is None:
        return None
    t = Table(cal.roi, f"{cal.path}: roi")
    roi = read_roi(t.raw("polygon"), f"{t.where}.polygon", size)
    t.done()
    return roi
