"""One driver for every run: ``visform run`` (and ``run --view``), ``visform
live``, sweeps and the library's :func:`run`.

:func:`drive` owns a run's lifecycle around an assembled
:class:`~visform.sim.loop.ClosedLoop`: stop signals (SIGINT and SIGTERM end
the run after the step in progress), the progress bar, the step loop, the
parts' closing, the atomic ``summary.json`` (``"interrupted"``), and the
figures. What differs between commands comes in as :class:`RunHooks`: a
step's record for a live view or a pacing clock, a reason to end early (a
live camera lost), and more summary keys.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from visform.common.errors import InputError
from visform.common.rig import Rig
from visform.formation.plan import SlotAssignment
from visform.io.runlog import RunLog
from visform.sim.controller import Controller
from visform.sim.loop import ClosedLoop, Probes, StepRecord, build_parts, planned_steps
from visform.sim.safety import obstacle_outlines
from visform.sim.scenario import Scenario
from visform.sim.sensing import Sensing
from visform.world import World

MAX_STEPS = 1e9   # control steps a run may have (a year at 30 frames/s): beyond, a typo


class StopSignals:
    """While installed, SIGINT and SIGTERM only note that a stop was asked for:
    the loop ends after the step in progress and the outputs are written whole
    (no half row, no half summary). Main thread only; an ignored signal stays
    ignored."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.asked = False
        self._old: dict = {}

    def _note(self, signum, frame):  # noqa: ARG002
        self.asked = True

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                if signal.getsignal(sig) is not signal.SIG_IGN:
                    self._old[sig] = signal.signal(sig, self._note)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, signal.SIG_DFL if old is None else old)


@dataclass(frozen=True)
class RunHooks:
    """What a command adds to the driven loop, each optional: `on_step(record)`
    after every step (a live view, pacing to the wall clock); `end_reason()`
    after every step, a reason to end the run early or None (a live camera
    lost); `report()` after the parts closed, more summary keys."""

    on_step: Callable[[StepRecord], None] | None = None
    end_reason: Callable[[], str | None] | None = None
    report: Callable[[], dict] | None = None


@dataclass
class RunResult:
    summary: dict
    out: Path
    ended: str | None = None      # why the run ended before its duration (None: ran its course or interrupted)


def check_steps(s: Scenario) -> None:
    """InputError when the scenario's duration asks for an absurd number of steps."""
    if not s.timing.duration / s.timing.control_dt <= MAX_STEPS:
        raise InputError(f"{Path(s.source).name or s.name}: duration: {s.timing.duration:g} s is more "
                         f"than {MAX_STEPS:g} control steps of {s.timing.control_dt:g} s")


def drive(s: Scenario, loop: ClosedLoop, out: Path, hooks: RunHooks = RunHooks(),
          progress: bool | None = None, figures: bool = True) -> RunResult:
    """Run `loop` for scenario `s`'s duration (or until a stop signal or
    ``hooks.end_reason``), close its parts, write `out`/summary.json and the
    figures; `progress` None: a bar when stderr is a terminal."""
    check_steps(s)
    steps = planned_steps(s)
    interrupted, ended = False, None
    wall0 = time.perf_counter()
    show = sys.stderr.isatty() if progress is None else progress
    bar = _progress_bar(steps, s.name) if show else None
    with StopSignals() as stop, np.errstate(all="ignore"):
        try:
            for _ in range(steps):
                if stop.asked:
                    interrupted = True
                    break
                record = loop.step()
                if hooks.on_step is not None:
                    hooks.on_step(record)
                if bar is not None:
                    bar.update()
                if hooks.end_reason is not None and (ended := hooks.end_reason()) is not None:
                    break
        except KeyboardInterrupt:        # how signals arrive outside the main thread
            interrupted = True
        except BaseException:
            loop.close()                 # the parts released; no summary of a failed run
            raise
        finally:
            if bar is not None:
                bar.close()
        summary = finish(s, loop, out, time.perf_counter() - wall0, interrupted, hooks, figures)
    return RunResult(summary, out, ended)


def finish(s: Scenario, loop: ClosedLoop, out: Path | None, wall: float, interrupted: bool = False,
           hooks: RunHooks = RunHooks(), figures: bool = True) -> dict:
    """The end of every run, driven here or stepped from outside (the
    environments): close the parts, the summary (with ``hooks.report()``),
    written whole to `out`/summary.json with the figures (`out` None: the
    summary only)."""
    extra = loop.close()
    if hooks.report is not None:
        extra.update(hooks.report())
    summary = summarise(s, loop.log, wall, interrupted, extra)
    if out is not None:
        write_summary(out, summary)
        if figures:
            write_figures(s, loop.log, out, loop.slots)
    return summary


def run(s: Scenario, out: str | Path, video: bool = True, record: str | None = None,
        calibration=None, progress: bool | None = None, *, rig: Rig | None = None,
        controller: Controller | None = None, sensing: Callable[[Scenario, World], Sensing] | None = None,
        figures: bool = True, probes: Probes = Probes(), hooks: RunHooks = RunHooks(),
        log_format: str = "csv", log_every: int = 1) -> RunResult:
    """Run scenario `s`, writing log.csv (or log.npz, every `log_every`-th
    step), summary.json and the figures into `out`.
    `calibration`: a calibration file (else the scenario's own, if any), or
    `rig` already resolved; `controller` replaces the seed's laws;
    `sensing(s, world)` builds the sensing; `probes` watch the stages (the
    benchmarks' clock), `hooks` the steps. SIGINT or SIGTERM ends the run
    after the step in progress (summary ``"interrupted": true``)."""
    check_steps(s)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if rig is None and (s.plane == "image" or s.sensing == "cameras" or calibration is not None
                        or s.calibration is not None):
        from visform.session.resolver import resolve   # OpenCV: not for a plain world-plane run

        rig = resolve(s, calibration=calibration)
    parts = build_parts(s, rig, out, video, record, controller, sensing, log_format, log_every, probes)
    loop = ClosedLoop(s, parts, clock=probes.clock)
    return drive(s, loop, out, hooks, progress, figures)


def write_summary(out: Path, summary: dict) -> None:
    """`out`/summary.json, replaced whole (never half written)."""
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, out / "summary.json")


def error_summary(sm: dict) -> str:
    """What a command prints of a finished run's error, from its summary:
    ``error norm A -> B UNITS, settled (1 %) at T``."""
    settle = "never" if sm["settle_time"] is None else f"{sm['settle_time']:.2f} s"
    norms = [("-" if sm[k] is None else f"{sm[k]:.4g}") for k in ("error_norm_initial", "error_norm_final")]
    return f"error norm {norms[0]} -> {norms[1]} {sm['units']}, settled (1 %) at {settle}"


def _progress_bar(steps: int, name: str):
    from tqdm import tqdm   # loaded only when a bar is shown
    return tqdm(total=steps, desc=name, unit="step", leave=False)


def summarise(s: Scenario, log: RunLog, wall: float, interrupted: bool, extra: dict) -> dict:
    """summary.json from the log's running values (every step, whatever was written)."""
    def finite(x: float) -> float | None:
        return float(x) if np.isfinite(x) else None
    summary = {
        "scenario": s.name,
        "plane": s.plane,
        "units": s.units,
        "n": s.n,
        "duration": float(log.steps * s.timing.control_dt),
        "steps": int(log.steps),
        "error_norm_initial": finite(log.norm_initial),
        "error_norm_final": finite(log.norm_final),
        "error_norm_peak": finite(log.norm_peak),
        "settle_time": log.settle_time,
        "max_abs_voltage": float(log.max_abs_voltage),
        "wall_time_s": round(wall, 3),
        "interrupted": interrupted,
        "seed": s.seed,
    }
    summary.update(extra)
    return summary


def write_figures(s: Scenario, log: RunLog, out: Path, slots: SlotAssignment | None = None) -> None:
    """trajectories.png (with each assignment drawn when it is optimal, and the
    obstacles) and errors.png, from the log's bounded history."""
    arr = log.arrays()
    if len(arr["t"]) < 2:
        return
    from visform.report.figures import errors_figure, trajectories_figure  # matplotlib: only now
    image = s.plane == "image"
    truth = np.isfinite(arr["truth"]).any()        # a live run has none: what it measured
    poses = arr["measured"] if image or not truth else arr["truth"]
    slots = SlotAssignment(s.formation) if slots is None else slots
    links = ([(r["t"], slots.at(r["t"])[0]) for r in slots.records]
             if s.formation.assignment == "optimal" else None)
    trajectories_figure(out / "trajectories.png", arr["t"], poses, lambda t: slots.at(t)[0],
                        s.units, f"{s.name}: formation evolution", image_plane=image,
                        moving=s.formation.moving, links=links,
                        obstacles=None if image else obstacle_outlines(s.safety.obstacles))
    errors_figure(out / "errors.png", arr["t"], arr["errors"], s.units,
                  f"{s.name}: formation error")
