"""The sweep file: a base scenario, the keys to vary and how, and the seeds.
Every run it asks for is resolved to a full scenario and validated here,
before anything runs.

```toml
name = "latency-noise"            # default: the file's stem
description = "settle time against camera latency and sensor noise"
base = "paper-experiment"         # a built-in scenario, or a TOML path (relative to this file)
seeds = 4                         # seeds 0..3 for every point; or a list, seeds = [1, 7, 9];
                                  # default: the base scenario's own seed

[set]                             # fixed changes to the base, for every run (key paths)
duration = 20.0
"effects.blur_sigma" = 0.6

[grid]                            # every combination of these values (last key varies fastest)
"camera.latency_frames" = [0, 1, 2, 3, 4, 5, 6]
"effects.noise_sigma" = [0, 5, 10, 15, 20]

# or, instead of [grid], a seeded random sample of points:
# [random]
# samples = 40                    # points
# seed = 7                        # of the sample (each run keeps its own seeds above)
# "controller.a" = { uniform = [20.0, 80.0] }
# "robots[2].motor.Kv" = { loguniform = [0.008, 0.016] }
# "camera.latency_frames" = { integers = [0, 6] }          # both ends included
# "effects.floor" = { choice = ["plain", "texture"] }

[success]                         # what the figures count as a success (default: settled,
metric = "error_norm_final"       # i.e. the metric has a value); optional bound below / above
below = 2.0
```

Keys are dotted paths into the scenario's TOML (``visform.apps.sweep.paths``):
``effects.noise_sigma``, ``camera.latency_frames``, ``controller.kg`` (a whole
list per value) or ``controller.kg[4]``, ``robots[2].motor.Kv`` (0-based: the
third robot), ``faults.frame_drops[0].probability``; quote a key that has
dots or brackets (``"robots[2].motor.Kv" = [...]``). ``seed`` is set by
``seeds``, not swept.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from visform.apps.sweep.metrics import is_metric_name
from visform.apps.sweep.paths import Step, parse_path, path_text, set_value
from visform.common.errors import InputError
from visform.common.tables import Table, load_toml
from visform.sim import scenario as scenario_mod
from visform.sim.scenario import Scenario

DISTRIBUTIONS = ("uniform", "loguniform", "integers", "choice")
MAX_RUNS = 1_000_000


@dataclass(frozen=True)
class Run:
    """One run of the sweep: point `point` (its swept `values`, in parameter
    order) with `seed`; `data` the resolved scenario (TOML data), `key` its hash."""

    point: int
    values: tuple
    seed: int
    key: str
    data: dict


@dataclass(frozen=True)
class Success:
    """A run succeeds when it ran and `metric` has a value (within the bounds)."""

    metric: str = "settle_time"
    below: float | None = None
    above: float | None = None

    def __call__(self, value: float | None) -> bool:
        if value is None or not math.isfinite(value):
            return False
        return (self.below is None or value < self.below) and (self.above is None or value > self.above)

    def text(self) -> str:
        bounds = [f"< {self.below:g}" if self.below is not None else "",
                  f"> {self.above:g}" if self.above is not None else ""]
        cond = " and ".join(b for b in bounds if b) or "has a value"
        return f"{self.metric} {cond}"


@dataclass(frozen=True)
class Sweep:
    name: str
    description: str
    source: str                  # the sweep file
    base: str                    # the base scenario as written
    base_file: str               # its file name (errors name it)
    base_source: str             # its path
    mode: str                    # "grid" or "random"
    parameters: tuple[str, ...]  # key paths, in the file's order
    seeds: tuple[int, ...]
    success: Success
    runs: tuple[Run, ...]
    units: str = ""              # the base scenario's control-plane units (m or px)

    @property
    def points(self) -> int:
        return len({r.point for r in self.runs})


def builtin_names() -> list[str]:
    folder = resources.files("visform.apps.sweep").joinpath("sweeps")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def builtin_path(name: str) -> Path:
    return Path(str(resources.files("visform.apps.sweep").joinpath("sweeps", f"{name}.toml")))


def load(name_or_path: str) -> Sweep:
    """A built-in sweep name or a sweep TOML path, parsed and every run validated."""
    path = builtin_path(name_or_path) if name_or_path in builtin_names() else Path(name_or_path)
    return parse(load_toml(path), path)


def run_key(data: dict) -> str:
    """The hash of a resolved scenario: equal keys, equal scenarios."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def check_scenario(data: dict, filename: str, source: str) -> Scenario:
    """Validate resolved scenario data as `visform run` does before it starts
    (``scenario.parse`` reads every table, faults and estimation included)."""
    return scenario_mod.parse(data, filename, source)


def parse(data: dict, path: Path) -> Sweep:
    where = path.name
    top = Table(data, f"{where}:")
    name = top.str("name", path.stem)
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        raise InputError(f"{where}: name: {name!r}: use letters, digits, '_', '.', '-' (it names the "
                         "output folder)")
    description = top.str("description", "")
    base = top.str("base")
    base_path = _base_path(base, path)
    if not base_path.is_file():
        raise InputError(f"{where}: base {base!r}: not a built-in scenario (visform scenarios lists them), "
                         f"and {base_path}: no such file")
    base_data = load_toml(base_path)
    base_file, base_source = base_path.name, str(base_path)
    try:
        base_s = check_scenario(base_data, base_file, base_source)
    except InputError as exc:
        raise InputError(f"{where}: base {base}: {exc}") from None
    seeds = _seeds(top, base_s.seed)
    fixed = _flatten(top.raw("set", {}), f"{where}: set")
    has_grid, has_random = top.has("grid"), top.has("random")
    if has_grid == has_random:
        raise InputError(f"{where}: needs exactly one of [grid] or [random] (the keys to vary)")
    success = _success(top.table("success"))
    if has_grid:
        params, points = _grid(top.raw("grid"), f"{where}: grid")
    else:
        params, points = _random(top.raw("random"), f"{where}: random")
    top.done()

    resolved = copy.deepcopy(base_data)
    for p, (steps, value) in fixed.items():
        set_value(resolved, steps, value, f"{where}: set {p} = {value!r}")
    try:
        check_scenario(resolved, base_file, base_source)
    except InputError as exc:
        raise InputError(f"{where}: set: {exc}") from None
    section = "grid" if has_grid else "random"
    names = tuple(params)
    steps_of = [params[p] for p in names]
    _check_each_value(resolved, names, steps_of, points, section, where, base_file, base_source)
    if len(points) * len(seeds) > MAX_RUNS:
        raise InputError(f"{where}: {len(points)} points x {len(seeds)} seeds is more than {MAX_RUNS} runs")
    runs = []
    for i, values in enumerate(points):
        point = copy.deepcopy(resolved)
        for p, steps, v in zip(names, steps_of, values):
            set_value(point, steps, v, f"{where}: {section} {p} = {v!r}")
        what = ", ".join(f"{p} = {v!r}" for p, v in zip(names, values))
        for seed in seeds:
            run = copy.deepcopy(point)
            run["seed"] = seed
            try:
                check_scenario(run, base_file, base_source)
            except InputError as exc:
                raise InputError(f"{where}: {section} point {what}, seed {seed}: {exc}") from None
            runs.append(Run(i, tuple(values), seed, run_key(run), run))
    return Sweep(name, description, str(path), base, base_file, base_source, section, names, seeds,
                 success, tuple(runs), base_s.units)


def _base_path(base: str, sweep_path: Path) -> Path:
    if base in scenario_mod.builtin_names():
        return scenario_mod.builtin_path(base)
    p = Path(base)
    return p if p.is_absolute() else sweep_path.parent / p


def _seeds(top: Table, default: int) -> tuple[int, ...]:
    value = top.raw("seeds", None)
    where = f"{top.where} seeds"
    if value is None:
        return (default,)
    if isinstance(value, int) and not isinstance(value, bool):
        if not 1 <= value <= 10_000:
            raise InputError(f"{where}: {value} is outside [1, 10000]")
        return tuple(range(value))
    if (isinstance(value, list) and value
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value)):
        if len(set(value)) != len(value):
            raise InputError(f"{where}: a seed is listed twice")
        return tuple(value)
    raise InputError(f"{where}: expected a count >= 1 or a non-empty list of integers >= 0, got {value!r}")


def _success(t: Table) -> Success:
    metric = t.str("metric", "settle_time")
    if not is_metric_name(metric):
        raise InputError(f"{t.where}.metric: {metric!r} is not a metric of the results table")
    rule = Success(metric, t.float("below", None), t.float("above", None))
    t.done()
    return rule


def _flatten(table: Any, where: str, *, distributions: bool = False) -> dict[str, tuple[tuple[Step, ...], Any]]:
    """{path: (steps, value)}; nested tables (unquoted dotted TOML keys) are
    joined into paths, except a distribution table under [random]."""
    if not isinstance(table, dict):
        raise InputError(f"{where}: expected a table of key paths, got {table!r}")
    out: dict[str, tuple[tuple[Step, ...], Any]] = {}

    def walk(node: dict, prefix: tuple[Step, ...]) -> None:
        for key, value in node.items():
            steps = prefix + parse_path(key, f"{where} {key!r}")
            if isinstance(value, dict) and not (distributions and set(value) & set(DISTRIBUTIONS)):
                walk(value, steps)
                continue
            text = path_text(steps)
            if steps == ("seed",):
                raise InputError(f"{where} seed: set the seeds with the top-level `seeds`")
            if text in out:
                raise InputError(f"{where} {text}: given twice")
            out[text] = (steps, value)

    walk(table, ())
    return out


def _grid(table: Any, where: str) -> tuple[dict[str, tuple[Step, ...]], list[tuple]]:
    flat = _flatten(table, where)
    if not flat:
        raise InputError(f"{where}: empty (give at least one key path with a list of values)")
    for p, (_, values) in flat.items():
        if not isinstance(values, list):
            raise InputError(f"{where} {p}: expected a list of values, got {values!r}")
        if not values:
            raise InputError(f"{where} {p}: empty list of values")
    params = {p: steps for p, (steps, _) in flat.items()}
    points = list(itertools.product(*(values for _, values in flat.values())))
    if len(points) > MAX_RUNS:
        raise InputError(f"{where}: {len(points)} points is more than {MAX_RUNS}")
    return params, points


def _random(table: Any, where: str) -> tuple[dict[str, tuple[Step, ...]], list[tuple]]:
    if not isinstance(table, dict):
        raise InputError(f"{where}: expected a table, got {table!r}")
    t = Table(table, where)
    samples = t.int("samples", low=1, high=MAX_RUNS)
    seed = t.int("seed", 0, low=0)
    rest = {k: v for k, v in table.items() if k not in ("samples", "seed")}
    flat = _flatten(rest, where, distributions=True)
    if not flat:
        raise InputError(f"{where}: no key paths to sample")
    draws = {p: _distribution(value, f"{where} {p}") for p, (_, value) in flat.items()}
    rng = np.random.default_rng(seed)
    points = [tuple(draw(rng) for draw in draws.values()) for _ in range(samples)]
    return {p: steps for p, (steps, _) in flat.items()}, points


def _distribution(value: Any, where: str):
    """A sampler rng -> value for ``{uniform | loguniform | integers = [lo, hi]}``
    or ``{choice = [v, ...]}``."""
    if not isinstance(value, dict) or len(value) != 1 or next(iter(value)) not in DISTRIBUTIONS:
        raise InputError(f"{where}: expected one of {{{' | '.join(DISTRIBUTIONS)} = [...]}}, got {value!r}")
    kind, args = next(iter(value.items()))
    if kind == "choice":
        if not isinstance(args, list) or not args:
            raise InputError(f"{where}.choice: expected a non-empty list of values")
        return lambda rng: copy.deepcopy(args[int(rng.integers(len(args)))])
    if (not isinstance(args, list) or len(args) != 2
            or any(isinstance(a, bool) or not isinstance(a, (int, float)) for a in args)):
        raise InputError(f"{where}.{kind}: expected [low, high], got {args!r}")
    lo, hi = args
    if kind == "integers":
        if not all(isinstance(a, int) for a in args) or lo > hi:
            raise InputError(f"{where}.integers: expected integers [low, high] with low <= high, got {args!r}")
        return lambda rng: int(rng.integers(lo, hi, endpoint=True))
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise InputError(f"{where}.{kind}: expected finite [low, high] with low < high, got {args!r}")
    if kind == "uniform":
        return lambda rng: float(rng.uniform(lo, hi))
    if lo <= 0:
        raise InputError(f"{where}.loguniform: low must be > 0, got {lo!r}")
    return lambda rng: float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _check_each_value(resolved: dict, names: tuple[str, ...], steps_of: list, points: list[tuple],
                      section: str, where: str, base_file: str, base_source: str) -> None:
    """Each value of each key alone on the base: an error names that key and value
    (before the combinations, whose errors can only name the whole point)."""
    for j, (p, steps) in enumerate(zip(names, steps_of)):
        seen: set[str] = set()
        for values in points:
            v = values[j]
            if json.dumps(v, default=str) in seen:
                continue
            seen.add(json.dumps(v, default=str))
            one = copy.deepcopy(resolved)
            label = f"{where}: {section} {p} = {v!r}"
            set_value(one, steps, v, label)
            try:
                check_scenario(one, base_file, base_source)
            except InputError as exc:
                raise InputError(f"{label}: {exc}") from None
