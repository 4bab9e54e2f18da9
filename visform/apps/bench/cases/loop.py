"""`closed_loop.*`: simulated seconds per second of the closed loop on the
built-in scenarios, and the split by stage inside it."""

from __future__ import annotations

from dataclasses import replace

from visform.apps.bench.harness import Budget, Figure, Target, case
from visform.apps.bench.cases.shared import EXPERIMENT, load_scenario, loop_figures

def _closed_loop_case(name: str, scenario_name: str, effects: str, target: Target | None,
                      safety: bool | None = None, baseline: str | None = None,
                      max_duration: float | None = None):
    """`safety`: the scenario's [safety] filter on or off (None: as it is);
    `max_duration`: simulated seconds at most per run (the largest scenarios)."""
    @case(name)
    def run(b: Budget) -> list[Figure]:
        s = load_scenario(scenario_name)
        if safety is not None:
            s = replace(s, safety=replace(s.safety, enabled=safety))
        if max_duration is not None:
            s = s.with_overrides(duration=min(max_duration, s.timing.duration))
        if s.plane == "image":
            import visform.sim.camera_sensing  # noqa: F401  (skip cleanly while it cannot load)
        if effects == "off":
            from visform.camera.spec import EffectsSpec
            s = replace(s, effects=EffectsSpec())
        if b.loop_duration is not None:
            s = s.with_overrides(duration=min(b.loop_duration, s.timing.duration))
        note = f"{s.timing.duration:g} s simulated, n={s.n}"
        if s.plane == "image":
            note += f", effects {effects}"
        if safety is not None:
            note += f", barrier filter {'on' if safety else 'off'}"
        return loop_figures(name, s, b, target, note, baseline=baseline)


_closed_loop_case("closed_loop.paper_sim1", "paper-sim1", "n/a", Target(">=", 50))
_closed_loop_case("closed_loop.paper_experiment.effects", EXPERIMENT, "on", Target(">=", 30))
_closed_loop_case("closed_loop.paper_experiment.no_effects", EXPERIMENT, "off", Target(">=", 60))
_closed_loop_case("closed_loop.formation_22", "formation-22", "n/a", Target(">=", 30))
_closed_loop_case("closed_loop.formation_22.safety", "formation-22", "n/a", Target(">=", 30),
                  safety=True, baseline="closed_loop.formation_22")
_closed_loop_case("closed_loop.grid_to_ring_100.no_safety", "grid-to-ring-100", "n/a", None,
                  safety=False, max_duration=20.0)
_closed_loop_case("closed_loop.grid_to_ring_100.safety", "grid-to-ring-100", "n/a", Target(">=", 5),
                  safety=True, baseline="closed_loop.grid_to_ring_100.no_safety", max_duration=20.0)
