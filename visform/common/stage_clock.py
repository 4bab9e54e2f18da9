"""Per-stage CPU time of a run: the stages call through a clock, which the
benchmarks pass in to see where a control step's time goes (a run without
one goes through NO_CLOCK, which only calls)."""

from __future__ import annotations

import time
from typing import Callable, TypeVar

R = TypeVar("R")


class StageClock:
    """The thread CPU time (s) of every call timed, by stage name, in `times`."""

    def __init__(self):
        self.times: dict[str, list[float]] = {}

    def timed(self, stage: str, fn: Callable[..., R], *args) -> R:
        """``fn(*args)``, its CPU time appended to ``times[stage]``."""
        t0 = time.thread_time()
        try:
            return fn(*args)
        finally:
            self.times.setdefault(stage, []).append(time.thread_time() - t0)


class _NoClock:
    """Calls without timing."""

    def timed(self, stage: str, fn: Callable[..., R], *args) -> R:  # noqa: ARG002
        return fn(*args)


NO_CLOCK = _NoClock()
