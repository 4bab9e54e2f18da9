"""`closed_loop.camera_n30_1080p` and `world_scale.nN`: the closed loop as
the number of robots and the frame grow."""

from __future__ import annotations

from visform.apps.bench.harness import QUICK, Budget, Figure, Skipped, Target, case
from visform.apps.bench.cases.shared import loop_figures

@case("closed_loop.camera_n30_1080p")
def _camera_30(b: Budget) -> list[Figure]:
    """The camera loop with 30 robots at 1920x1080 (>= 5x real time)."""
    import visform.sim.camera_sensing  # noqa: F401
    from visform.apps.bench.scale import camera_grid_scenario
    if b is QUICK:
        return [Skipped("closed_loop.camera_n30_1080p", "--quick: run in the full suite only")]
    s = camera_grid_scenario(30, (1920, 1080), 5.0)
    return loop_figures("closed_loop.camera_n30_1080p", s, b, Target(">=", 5),
                        "5 s simulated, n=30, 1920x1080, noise and blur")


SCALE_N = (3, 10, 30, 100, 300, 1000)
SCALE_TARGETS = {100: Target(">=", 10), 1000: Target(">=", 1)}
QUICK_SCALE_MAX = 100       # --quick: up to this many robots


def scale_duration(n: int, b: Budget) -> float:
    """Simulated seconds of a scaling run: 10 s up to 100 robots, then fewer
    (2 s at 1000: the cost per step is what is measured); 1 s in --quick."""
    return 1.0 if b is QUICK else float(max(2.0, min(10.0, 1000.0 / n)))


def _scale_case(n: int):
    name = f"world_scale.n{n}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.apps.bench.scale import grid_scenario
        if b is QUICK and n > QUICK_SCALE_MAX:
            return [Skipped(name, "--quick: run in the full suite only")]
        s = grid_scenario(n, scale_duration(n, b))
        return loop_figures(name, s, b, SCALE_TARGETS.get(n),
                            f"{s.timing.duration:g} s simulated, grid to a moving grid, log.csv")


for _n in SCALE_N:
    _scale_case(_n)
