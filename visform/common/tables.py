"""Validated reading of TOML/JSON tables: every field checked once, every
unknown key reported, every error naming the file and the field."""

from __future__ import annotations

import csv
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from visform.common.errors import InputError

_MISSING = object()


def load_toml(path: str | Path) -> dict:
    """Parse a TOML file, turning every failure into an InputError."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: malformed TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None


def load_json(path: str | Path) -> Any:
    """Parse a JSON file, turning every failure into an InputError."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a JSON file") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: malformed JSON: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None


def load_csv_rows(path: str | Path) -> list[list[str]]:
    """All rows of a CSV file, turning every read failure into an InputError."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            return list(csv.reader(fh))
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a CSV file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None


class Table:
    """A dict read field by field. `where` prefixes every message: ``"s.toml:"``
    at the top gives ``"s.toml: formation.kg"`` below; `done()` rejects unknown keys."""

    def __init__(self, data: Any, where: str):
        if not isinstance(data, dict):
            raise InputError(f"{where}: expected a table, got {type(data).__name__}")
        self.data = data
        self.where = where
        self.seen: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.where} {key}" if self.where.endswith(":") else f"{self.where}.{key}"

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = _MISSING) -> Any:
        self.seen.add(key)
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise InputError(f"{self._name(key)}: missing")
        return default

    def table(self, key: str, required: bool = False) -> "Table":
        value = self.raw(key, _MISSING if required else {})
        return Table(value, self._name(key))

    def tables(self, key: str) -> list["Table"]:
        """An array of tables (``[[robots]]``)."""
        value = self.raw(key)
        if not isinstance(value, list) or not value:
            raise InputError(f"{self._name(key)}: expected a non-empty array of tables")
        return [Table(v, f"{self._name(key)}[{i}]") for i, v in enumerate(value)]

    def float(self, key: str, default: Any = _MISSING, *, positive: bool = False,
              nonnegative: bool = False, low: float | None = None, high: float | None = None) -> float:
        value = self.raw(key, default)
        if value is None and default is None:
            return None  # type: ignore[return-value]
        return check_number(value, self._name(key), positive=positive,
                            nonnegative=nonnegative, low=low, high=high)

    def int(self, key: str, default: Any = _MISSING, *, low: int | None = None,
            high: int | None = None) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{self._name(key)}: expected an integer, got {value!r}")
        if (low is not None and value < low) or (high is not None and value > high):
            raise InputError(f"{self._name(key)}: {value} is outside [{low}, {high}]")
        return value

    def str(self, key: str, default: Any = _MISSING, choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(key, default)
        if value is None and default is None:
            return None  # type: ignore[return-value]
        if not isinstance(value, str):
            raise InputError(f"{self._name(key)}: expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise InputError(f"{self._name(key)}: {value!r} is not one of {', '.join(choices)}")
        return value

    def bool(self, key: str, default: Any = _MISSING) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise InputError(f"{self._name(key)}: expected true or false, got {value!r}")
        return value

    def vector(self, key: str, length: int | None = None, default: Any = _MISSING, *,
               positive: bool = False, nonnegative: bool = False,
               bound: float | None = None) -> np.ndarray:
        value = self.raw(key, default)
        return check_vector(value, self._name(key), length, positive=positive,
                            nonnegative=nonnegative, bound=bound)

    def matrix(self, key: str, shape: tuple[int, int], default: Any = _MISSING) -> np.ndarray:
        value = self.raw(key, default)
        if value is None and default is None:
            return None  # type: ignore[return-value]
        return check_matrix(value, self._name(key), shape)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.seen)
        if unknown:
            key = unknown[0] if unknown[0].isprintable() else repr(unknown[0])
            raise InputError(f"{self._name(key)}: unknown key")


def check_number(value: Any, name: str, *, positive: bool = False, nonnegative: bool = False,
                 low: float | None = None, high: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{name}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise InputError(f"{name}: must be finite, got {value}")
    if positive and value <= 0:
        raise InputError(f"{name}: must be > 0, got {value:g}")
    if nonnegative and value < 0:
        raise InputError(f"{name}: must be >= 0, got {value:g}")
    if low is not None and value < low:
        raise InputError(f"{name}: must be >= {low:g}, got {value:g}")
    if high is not None and value > high:
        raise InputError(f"{name}: must be <= {high:g}, got {value:g}")
    return value


def check_vector(value: Any, name: str, length: int | None = None, *, positive: bool = False,
                 nonnegative: bool = False, bound: float | None = None) -> np.ndarray:
    """A list of finite numbers; `bound`: each within +-bound (absurd values rejected)."""
    if not isinstance(value, (list, tuple)):
        raise InputError(f"{name}: expected a list of numbers, got {value!r}")
    if length is not None and len(value) != length:
        raise InputError(f"{name}: expected {length} numbers, got {len(value)}")
    low = None if bound is None else -bound
    return np.array([check_number(v, f"{name}[{i}]", positive=positive, nonnegative=nonnegative,
                                  low=low, high=bound)
                     for i, v in enumerate(value)], dtype=float)


def check_matrix(value: Any, name: str, shape: tuple[int, int]) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != shape[0]:
        raise InputError(f"{name}: expected a {shape[0]}x{shape[1]} matrix")
    return np.stack([check_vector(row, f"{name}[{i}]", shape[1]) for i, row in enumerate(value)])


def check_rgb(value: Any, name: str) -> tuple[int, int, int]:
    if (not isinstance(value, (list, tuple)) or len(value) != 3
            or any(isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= 255 for c in value)):
        raise InputError(f"{name}: expected an RGB triple of integers 0-255, got {value!r}")
    return (int(value[0]), int(value[1]), int(value[2]))
