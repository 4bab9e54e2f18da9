"""Dotted key paths into a scenario's TOML data: ``effects.noise_sigma``,
``camera.latency_frames``, ``controller.kg[4]``, ``robots[2].motor.Kv``,
``faults.frame_drops[0].probability``.

A path is names joined by dots; a name may carry ``[i]`` indices (0-based, as
in the scenario's own error messages: ``robots[0]`` is the first ``[[robots]]``
entry) into an array of tables or an array of numbers. Setting a path walks
the data and replaces the value at its end; tables missing on the way are
created (so ``faults.frame_drops.probability`` adds a frame-drop fault to a
scenario that has none), arrays never are: an index must exist. Whether the
result is a valid scenario is for ``scenario.parse`` to say.
"""

from __future__ import annotations

import copy
import re
from typing import Any

from visform.common.errors import InputError

_STEP = re.compile(r"^([A-Za-z0-9_-]+)((?:\[\d+\])*)$")
_INDEX = re.compile(r"\[(\d+)\]")

Step = str | int     # a table key or an array index


def parse_path(path: str, where: str) -> tuple[Step, ...]:
    """The steps of a dotted path; `where` names it in errors."""
    if not isinstance(path, str) or not path:
        raise InputError(f"{where}: expected a key path such as effects.noise_sigma, got {path!r}")
    steps: list[Step] = []
    for part in path.split("."):
        m = _STEP.match(part)
        if m is None:
            raise InputError(f"{where}: {path!r} is not a key path (names joined by dots, "
                             "each optionally indexed [i], e.g. robots[2].motor.Kv)")
        steps.append(m.group(1))
        steps.extend(int(i) for i in _INDEX.findall(m.group(2)))
    return tuple(steps)


def path_text(steps: tuple[Step, ...]) -> str:
    text = ""
    for s in steps:
        text += f"[{s}]" if isinstance(s, int) else (f".{s}" if text else s)
    return text


def with_value(data: dict, steps: tuple[Step, ...], value: Any, where: str) -> dict:
    """A deep copy of `data` with the value at `steps` replaced by `value`."""
    out = copy.deepcopy(data)
    set_value(out, steps, value, where)
    return out


def set_value(data: dict, steps: tuple[Step, ...], value: Any, where: str) -> None:
    """Set the value at `steps` in place (see the module docstring)."""
    node: Any = data
    for i, step in enumerate(steps):
        here = path_text(steps[:i]) or "the scenario"
        last = i == len(steps) - 1
        if isinstance(step, int):
            if not isinstance(node, list):
                raise InputError(f"{where}: {here} is not an array, cannot index it [{step}]")
            if step >= len(node):
                raise InputError(f"{where}: {path_text(steps[:i + 1])}: no such entry "
                                 f"({here} has {len(node)})")
            if last:
                node[step] = copy.deepcopy(value)
            else:
                node = node[step]
            continue
        if isinstance(node, list):
            raise InputError(f"{where}: {here} is an array of {len(node)}: give an index, "
                             f"e.g. {here}[0].{step}")
        if not isinstance(node, dict):
            raise InputError(f"{where}: {here} is a {type(node).__name__} value, not a table")
        if last:
            node[step] = copy.deepcopy(value)
        else:
            if step not in node:
                if isinstance(steps[i + 1], int):
                    raise InputError(f"{where}: {path_text(steps[:i + 1])}: no such array")
                node[step] = {}
            node = node[step]
