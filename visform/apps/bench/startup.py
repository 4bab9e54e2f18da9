"""The start-up benchmark: how long a user waits for a command that does
little, against ``python -c "import numpy"`` (the floor every visform command
stands on) in the same run.

Each command runs in a fresh interpreter, the commands taking turns (numpy,
--help, scenarios, the loop's import, a short run with and without its
figures, matplotlib's import; again), so a change of load
on a shared machine hits them alike. The figure is the child's CPU time (user +
system: on a quiet machine the wall time, which is kept beside it); the
baseline is the numpy import, so *vs baseline* says how many numpy imports a
command costs.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import visform
from visform.apps.bench.harness import Budget, Figure, Target

NUMPY = "startup.import_numpy"


def commands(out: str) -> dict[str, tuple[list[str], Target | None, str]]:
    """figure name -> (command, target, note)."""
    py = sys.executable
    return {
        NUMPY: ([py, "-c", "import numpy"], None, 'python -c "import numpy": the baseline'),
        "startup.help": ([py, "-m", "visform", "--help"], Target("<=", 0.3), "visform --help"),
        "startup.scenarios": ([py, "-m", "visform", "scenarios"], Target("<=", 0.3), "visform scenarios"),
        "startup.import_loop": ([py, "-c", "import visform.sim.loop"], Target("<=", 0.3),
                                'python -c "import visform.sim.loop"'),
        "startup.run_paper_sim1_0.1s": ([py, "-m", "visform", "run", "paper-sim1", "--duration", "0.1",
                                         "--out", out], Target("<=", 1.0),
                                        "visform run paper-sim1 --duration 0.1 (log, summary, figures)"),
        "startup.run_paper_sim1_0.1s_no_figures": ([py, "-m", "visform", "run", "paper-sim1", "--duration", "0.1",
                                                    "--no-figures", "--out", out], Target("<=", 1.0),
                                                   "the same run with --no-figures (log, summary)"),
        "startup.import_matplotlib": ([py, "-c", "import matplotlib.figure, matplotlib.backends.backend_agg"], None,
                                      "what the figures' library costs to import, before drawing"),
    }


def _child_env(tmp: str) -> dict[str, str]:
    """The environment of the commands: this process's, with the visform it
    imported first on the path (the commands run in the temporary folder
    `tmp`, so a checkout's working directory cannot put another one first),
    and the bytecode of every module cached as an installed package has it:
    in `tmp` (PYTHONPYCACHEPREFIX; the warm-up writes it), whatever
    PYTHONDONTWRITEBYTECODE says, so no figure includes compiling."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(visform.__file__)))
    path = os.environ.get("PYTHONPATH")
    env = {**os.environ, "PYTHONPATH": root if not path else root + os.pathsep + path,
           "PYTHONPYCACHEPREFIX": os.path.join(tmp, "pycache")}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _timed(cmd: list[str], tmp: str) -> tuple[float, float]:
    """(CPU seconds, wall seconds) of one run of `cmd` in `tmp`, which must succeed."""
    c0, w0 = os.times(), time.perf_counter()
    done = subprocess.run(cmd, cwd=tmp, env=_child_env(tmp), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                          text=True)
    wall, c1 = time.perf_counter() - w0, os.times()
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {done.returncode}: {done.stderr.strip()[-300:]}")
    return (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system), wall


def start_up(b: Budget) -> list[Figure]:
    rounds = 2 if b.loop_duration is not None else 9
    with tempfile.TemporaryDirectory() as tmp:
        cmds = commands(os.path.join(tmp, "run"))
        cpu: dict[str, list[float]] = {k: [] for k in cmds}
        wall: dict[str, list[float]] = {k: [] for k in cmds}
        for name, (cmd, _, _) in cmds.items():      # warm-up: the disk cache, the bytecode
            _timed(cmd, tmp)
        for _ in range(rounds):
            for name, (cmd, _, _) in cmds.items():
                c, w = _timed(cmd, tmp)
                cpu[name].append(c)
                wall[name].append(w)
    return [Figure(name, "s", tuple(cpu[name]), target=target, wall=tuple(wall[name]),
                   baseline=None if name == NUMPY else NUMPY,
                   note=f"{note}; a fresh interpreter, CPU time, {rounds} turns")
            for name, (_, target, note) in cmds.items()]
