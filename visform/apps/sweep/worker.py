"""What a Dask worker runs: one closed-loop run of a resolved scenario, as a
plain module-level function of picklable arguments, returning its metrics.

A run that raises is not an exception for Dask: the worker returns status
``error`` and the message, and the sweep goes on. A worker process that dies
never returns; the scheduler runs the task again elsewhere.
"""

from __future__ import annotations

import tempfile
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from visform.apps.sweep import metrics


@dataclass(frozen=True)
class RunTask:
    key: str
    data: dict            # the resolved scenario's TOML data
    filename: str         # the base scenario's file name (errors name it)
    source: str
    keep: str | None      # directory for the run's own outputs (--keep-runs), else none kept


# what _modules imports: the run's modules, which a local cluster's fork server
# imports before it forks any worker (engine.start_fork_server)
RUN_MODULES = ("cv2", "visform.sim.scenario", "visform.session.driver")


def dask_setup(worker) -> None:  # noqa: ARG001
    """Dask's preload hook (``dask worker --preload visform.apps.sweep.worker``;
    local clusters preload it): a worker loads the run's modules as it starts."""
    _modules()


def _modules():
    import cv2

    from visform.sim import scenario
    from visform.session.driver import run

    cv2.setNumThreads(1)          # one core per worker: the cluster's parallelism is its workers
    return scenario, run


def run_task(task: RunTask) -> dict[str, Any]:
    """Run one scenario; return ``{"status": "ok" | "error", "error": str, **metrics}``."""
    scenario, run = _modules()
    try:
        s = scenario.parse(task.data, task.filename, task.source)
        if task.keep is not None:
            summary = run(s, Path(task.keep), video=False, progress=False).summary
        else:      # only the summary is needed: no figures
            with tempfile.TemporaryDirectory(prefix=f"visform-sweep-{task.key}-") as d:
                summary = run(s, Path(d), video=False, progress=False, figures=False).summary
    except Exception as exc:  # recorded in the table; the sweep goes on
        last = traceback.extract_tb(exc.__traceback__)[-1]
        where = f" ({Path(last.filename).name}:{last.lineno})" if last else ""
        message = f"{type(exc).__name__}: {exc}{where}".replace("\n", " ")
        return {"status": "error", "error": message}
    return {"status": "ok", "error": "", **metrics.from_summary(summary)}
