"""The timing harness: figures, targets, budgets, per-call timing, the
machine's description and the suite runner over registered cases."""

from __future__ import annotations

import os
import platform
import sys
import time
import traceback
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from visform.common.errors import InputError

FORMAT = "visform-bench/1"


# -- figures ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Target:
    """One of the project's speed targets (benchmarks/README.md lists them):
    the figure must be `op` (">=" or "<=") `value`."""

    op: str
    value: float

    def met(self, x: float) -> bool:
        return x >= self.value if self.op == ">=" else x <= self.value

    def gap(self, x: float) -> float:
        """How many times too slow (>1 when missed)."""
        return self.value / x if self.op == ">=" else x / self.value

    def text(self, unit: str) -> str:
        return f"{self.op} {self.value:g} {unit}"


@dataclass(frozen=True)
class Figure:
    """One measured figure: `values` (one per timed repeat) in `unit`.

    `lower_is_better` says which way is faster; `baseline` names the figure it
    is compared with (the ratio is how many times faster than the baseline)."""

    name: str
    unit: str
    values: tuple[float, ...]
    lower_is_better: bool = True
    target: Target | None = None
    baseline: str | None = None
    note: str = ""
    wall: tuple[float, ...] = ()    # the same by the wall clock, where it was kept

    @property
    def median(self) -> float:
        return float(np.median(self.values))

    @property
    def quartiles(self) -> tuple[float, float]:
        q1, q3 = np.percentile(self.values, [25, 75])
        return float(q1), float(q3)

    def speedup(self, base: "Figure") -> float:
        """Times faster than `base` (>1: this one is faster)."""
        r = base.median / self.median
        return r if self.lower_is_better else 1.0 / r


@dataclass(frozen=True)
class Timing:
    """Seconds per call, one value per timed repeat, by the process's CPU clock
    (the figure) and by the wall clock."""

    cpu: tuple[float, ...]
    wall: tuple[float, ...]


def times_ms(name: str, t: Timing | Sequence[float], **kw) -> Figure:
    """A time figure in ms from a Timing (or from plain seconds)."""
    if isinstance(t, Timing):
        return Figure(name, "ms", tuple(1e3 * x for x in t.cpu), wall=tuple(1e3 * x for x in t.wall), **kw)
    return Figure(name, "ms", tuple(1e3 * x for x in t), **kw)


def rates(name: str, t: Timing, unit: str, **kw) -> Figure:
    """A throughput figure (calls per second, e.g. frames/s)."""
    return Figure(name, unit, tuple(1.0 / x for x in t.cpu), lower_is_better=False,
                  wall=tuple(1.0 / x for x in t.wall), **kw)


# -- the harness -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Budget:
    """How long to measure: `--quick` for CI (under a minute), full otherwise."""

    repeats: int          # timed repeats per figure (at most)
    warmup_s: float       # untimed calls first, at least one, for about this long
    batch_s: float        # each timed repeat loops the call until it lasts this long
    figure_s: float       # fewer repeats (at least 3) when a figure would take longer
    loop_duration: float | None   # simulated s per closed-loop run (None: the scenario's)
    loop_repeats: int
    frames: int           # frames in a tracker sequence (one period of the motion)
    dense_max_n: int      # largest n of the dense-solve baseline
    tracker_max_pixels: int   # largest frame of the tracker throughput cases


QUICK = Budget(repeats=5, warmup_s=0.02, batch_s=0.01, figure_s=0.4, loop_duration=3.0,
               loop_repeats=3, frames=24, dense_max_n=300, tracker_max_pixels=1280 * 720)
FULL = Budget(repeats=21, warmup_s=0.3, batch_s=0.05, figure_s=4.0, loop_duration=None,
              loop_repeats=5, frames=64, dense_max_n=3000, tracker_max_pixels=1920 * 1080)


class Skip(Exception):
    """A case that cannot run here; the message says why."""


@dataclass(frozen=True)
class Skipped:
    """A figure of a case that ran, left out with the reason (e.g. a baseline too slow for --quick)."""

    name: str
    reason: str


def _batch(fn: Callable, number: int, setup: Callable[[], object] | None) -> tuple[float, float]:
    """CPU and wall seconds of `number` calls of fn (with `setup`: of
    fn(setup()), timing fn only)."""
    if setup is None:
        c0, w0 = time.process_time(), time.perf_counter()
        for _ in range(number):
            fn()
        return time.process_time() - c0, time.perf_counter() - w0
    cpu = wall = 0.0
    for _ in range(number):
        state = setup()
        c0, w0 = time.process_time(), time.perf_counter()
        fn(state)
        cpu += time.process_time() - c0
        wall += time.perf_counter() - w0
    return cpu, wall


def per_call_many(fns: list[Callable], b: Budget,
                  setups: list[Callable[[], object] | None] | None = None) -> list[Timing]:
    """Seconds per call of each of `fns`, one value per timed repeat.

    Each function is warmed up, then its batch size is doubled until a batch
    lasts `b.batch_s`; the timed repeats then take turns (f0, f1, f0, f1, ...)
    so that a change of load on a shared machine hits a figure and its
    baseline alike. With a set-up, its result is passed to the function and
    only the function is timed, call by call (for calls that need fresh state)."""
    setups = setups or [None] * len(fns)
    numbers, first = [], []
    for fn, setup in zip(fns, setups):
        end = time.perf_counter() + b.warmup_s
        _batch(fn, 1, setup)
        while time.perf_counter() < end:
            _batch(fn, 1, setup)
        number, took = 1, _batch(fn, 1, setup)
        while took[1] < b.batch_s:
            number *= 2
            took = _batch(fn, number, setup)
        numbers.append(number)
        first.append(took)
    repeats = [int(max(3, min(b.repeats, b.figure_s / t[1]))) for t in first]
    runs = [[t] for t in first]
    for r in range(1, max(repeats)):
        for i, (fn, setup) in enumerate(zip(fns, setups)):
            if r < repeats[i]:
                runs[i].append(_batch(fn, numbers[i], setup))
    return [Timing(tuple(c / k for c, _ in rs), tuple(w / k for _, w in rs)) for rs, k in zip(runs, numbers)]


def per_call(fn: Callable, b: Budget, setup: Callable[[], object] | None = None) -> Timing:
    """Seconds per call of `fn`, one value per timed repeat (see `per_call_many`)."""
    return per_call_many([fn], b, [setup])[0]


# -- machine and threads ---------------------------------------------------------------------

def machine_info() -> dict:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "cpu": model,
        "cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
    }
    try:
        import pymunk
        info["pymunk"] = pymunk.version
    except ImportError:
        info["pymunk"] = None
    return info


def limit_threads(env_names: Sequence[str], loaded_before: Sequence[str]) -> dict:
    """Hold every thread pool to one thread; return what was set (`env_names`
    set by the entry point, before numpy and OpenCV loaded unless `loaded_before`)."""
    cv2.setNumThreads(1)
    info = {"env": {k: os.environ.get(k) for k in env_names},
            "env_set_before_import": not loaded_before,
            "cv2_num_threads": cv2.getNumThreads()}
    try:
        from threadpoolctl import threadpool_info, threadpool_limits
        threadpool_limits(1)
        info["threadpoolctl"] = [{"api": p.get("user_api"), "library": p.get("internal_api"),
                                  "threads": p.get("num_threads")} for p in threadpool_info()]
    except ImportError:
        info["threadpoolctl"] = "not installed (limits set through the environment)"
    return info


CASES: dict[str, Callable[[Budget], list["Figure | Skipped"]]] = {}
PLUGINS = "visform.bench"   # entry-point group: case modules of layers above apps (visform.envs.bench)


def case(name: str):
    """Register a benchmark case: a function of the budget returning figures."""
    def register(fn):
        CASES[name] = fn
        return fn
    return register


def load_plugins() -> None:
    """Import the case modules installed under the PLUGINS entry-point group;
    one that cannot load (its optional extra is missing) becomes a case that
    is reported as skipped with the reason."""
    for ep in entry_points(group=PLUGINS):
        try:
            ep.load()
        except ImportError as exc:
            reason = f"{ep.value}: {exc}"

            def unavailable(b: Budget, reason: str = reason) -> list:
                raise Skip(reason)
            CASES.setdefault(ep.name, unavailable)


# -- the suite -------------------------------------------------------------------------------

@dataclass
class Results:
    figures: list[Figure] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)   # wall time of each case
    cpu_share: dict[str, float] = field(default_factory=dict)  # CPU time / wall time of each case


def select(only: str | None) -> list[str]:
    """The cases whose name contains `only`, or any of its comma-separated parts."""
    parts = None if only is None else [p for p in only.split(",") if p]
    names = [n for n in CASES if parts is None or any(p in n for p in parts)]
    if not names:
        raise InputError(f"--only {only}: no benchmark matches; names: {', '.join(CASES)}")
    return names


def run_suite(names: list[str], b: Budget, progress: Callable[[str], None] = lambda _: None) -> Results:
    res = Results()
    for name in names:
        progress(name)
        t0, c0, measured = time.perf_counter(), _cpu_seconds(), len(res.figures)
        try:
            for item in CASES[name](b):
                if isinstance(item, Skipped):
                    res.skipped[item.name] = item.reason
                else:
                    res.figures.append(item)
        except Skip as exc:
            res.skipped[name] = str(exc)
        except ImportError as exc:
            res.skipped[name] = f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # a broken case is reported, and makes the exit status 1
            res.errors[name] = f"{type(exc).__name__}: {exc}"
            traceback.print_exc(file=sys.stderr)
        wall = time.perf_counter() - t0
        res.seconds[name] = round(wall, 2)
        if len(res.figures) > measured:
            res.cpu_share[name] = round((_cpu_seconds() - c0) / max(wall, 1e-9), 2)
    return res


def _cpu_seconds() -> float:
    """CPU time of this process and its finished children (user + system), s."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


