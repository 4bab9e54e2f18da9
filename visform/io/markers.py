"""The markers file of `visform track --markers` and `calibrate colours
--markers`: JSON with the robots' nominal marker colours, the same ``robots``
list as a labelled-frames dataset's meta.json."""

from __future__ import annotations

from pathlib import Path

from visform.common.errors import InputError
from visform.common.tables import load_json
from visform.vision.colours import MarkerColours, robots_from_json


def load_markers(path: str | Path) -> tuple[MarkerColours, ...]:
    """The ``robots`` list of a --markers JSON file."""
    data = load_json(path)
    if not isinstance(data, dict) or "robots" not in data:
        raise InputError(f"{path}: robots: missing (expected {{\"robots\": [{{\"id\", \"front\", \"back\"}}, ...]}})")
    return robots_from_json(data["robots"], f"{path}: robots")
