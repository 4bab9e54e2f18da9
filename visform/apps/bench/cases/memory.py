"""`memory.*`: peak and growth of resident memory of closed-loop runs, each
in a fresh process (the probes below are the child processes)."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from visform.apps.bench.harness import QUICK, Budget, Figure, Skip, Skipped, Target, case
from visform.apps.bench.cases.shared import EXPERIMENT, load_scenario

def peak_rss_mb() -> float:
    """This process's peak resident memory, MB: VmHWM (the high-water mark of
    this address space, which an exec starts afresh), else ru_maxrss."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory_probe(scenario_name: str, duration: float) -> None:
    """Child process of the memory case: run one closed loop (no video, no
    figures) and print its peak RSS after set-up and after the run, MB, as JSON."""
    from visform.session import driver
    s = load_scenario(scenario_name).with_overrides(duration=duration)
    if s.plane == "image":
        import visform.sim.camera_sensing  # noqa: F401
    before = peak_rss_mb()
    with tempfile.TemporaryDirectory() as d:
        driver.run(s, Path(d), video=False, progress=False, figures=False)
    print(json.dumps({"before_mb": before, "peak_mb": peak_rss_mb()}))


def _memory_case(scenario_name: str):
    name = f"memory.closed_loop.{scenario_name.replace('-', '_')}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        s = load_scenario(scenario_name)
        duration = s.timing.duration if b.loop_duration is None else min(b.loop_duration, s.timing.duration)
        code = f"from visform.apps.bench.cases.memory import memory_probe; memory_probe({scenario_name!r}, {duration!r})"
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
        if p.returncode != 0:
            last = (p.stderr.strip().splitlines() or ["no output"])[-1]
            if "ImportError" in p.stderr or "ModuleNotFoundError" in p.stderr:
                raise Skip(last)
            raise RuntimeError(f"memory probe failed: {last}")
        m = json.loads(p.stdout.strip().splitlines()[-1])
        note = f"fresh process, {duration:g} s simulated, no video"
        return [Figure(f"{name}.peak_rss", "MB", (m["peak_mb"],), note=note,
                       target=Target("<=", 150) if scenario_name == EXPERIMENT else None),
                Figure(f"{name}.run_growth", "MB", (m["peak_mb"] - m["before_mb"],),
                       note="peak RSS during the run minus after imports and set-up")]


_memory_case("paper-sim1")
_memory_case(EXPERIMENT)


def rss_mb() -> float:
    """This process's resident memory now, MB (VmRSS)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise Skip("no /proc/self/status: resident memory unknown")


def growth_probe(scenario_name: str, duration: float, every_s: float) -> None:
    """Child process of the long-run memory case: one closed loop of
    `duration` simulated s (no video, no figures), its resident memory sampled
    every `every_s` simulated s; prints the samples (t, MB) and the peak, JSON."""
    from visform.session import driver
    s = load_scenario(scenario_name).with_overrides(duration=duration)
    if s.plane == "image":
        import visform.sim.camera_sensing  # noqa: F401
    samples: list[tuple[float, float]] = []
    next_t = [0.0]

    def sample(record) -> None:
        if record.t >= next_t[0]:
            samples.append((record.t, rss_mb()))
            next_t[0] += every_s
    with tempfile.TemporaryDirectory() as d:
        driver.run(s, Path(d), video=False, progress=False, figures=False, hooks=driver.RunHooks(on_step=sample))
    print(json.dumps({"samples": samples, "peak_mb": peak_rss_mb()}))


LONG_RUN_S = 3600.0     # a 1-hour simulated camera run
SETTLED_S = 60.0        # growth is measured from here on


@case("memory.long_run.paper_experiment")
def _long_run(b: Budget) -> list[Figure]:
    if b is QUICK:
        return [Skipped("memory.long_run.paper_experiment", "--quick: a 1-hour run is for the full suite")]
    code = (f"from visform.apps.bench.cases.memory import growth_probe; "
            f"growth_probe({EXPERIMENT!r}, {LONG_RUN_S!r}, 30.0)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=7200)
    if p.returncode != 0:
        raise RuntimeError(f"memory probe failed: {(p.stderr.strip().splitlines() or ['no output'])[-1]}")
    m = json.loads(p.stdout.strip().splitlines()[-1])
    t, mb = np.array(m["samples"]).T
    at = float(mb[np.searchsorted(t, SETTLED_S)])
    later = float(mb[t >= SETTLED_S].max())
    note = f"fresh process, {LONG_RUN_S:g} s simulated, RSS sampled every 30 s"
    return [Figure("memory.long_run.paper_experiment.growth", "%", (100 * (later - at) / at,),
                   target=Target("<=", 5), note=f"{note}: largest RSS after {SETTLED_S:g} s over RSS at it"),
            Figure("memory.long_run.paper_experiment.rss_at_60s", "MB", (at,), note=note),
            Figure("memory.long_run.paper_experiment.rss_max", "MB", (later,), note=note),
            Figure("memory.long_run.paper_experiment.peak_rss", "MB", (m["peak_mb"],), note=note)]
