"""`control_step.nN` and `safety_filter.n100`: the formation law and robot
laws of n robots against a dense solve, and the barrier filter alone."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from visform.apps.bench.harness import Budget, Figure, Skipped, Target, case, per_call, per_call_many, times_ms
from visform.apps.bench.cases.shared import control_inputs, load_scenario, robot_laws

def _control_case(n: int, target: Target | None):
    name = f"control_step.n{n}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.formation.step import control_step
        from visform.formation.error_model import formation_error, jacobian
        from visform.formation.law import saturating_gain
        x = control_inputs(n)
        laws = robot_laws(n)

        def ours():
            return control_step(laws, x["xi"], x["phi"], x["v"], x["phi_dot"], x["xi_d"],
                                x["xi_d_dot"], x["kg"], x["a"])[0]
        note = "formation law + robot laws"
        bname = f"{name}.dense_solve"
        if n > b.dense_max_n:
            return [times_ms(name, per_call(ours, b), target=target, note=note),
                    Skipped(bname, f"--quick: one dense {2 * n}x{2 * n} solve takes seconds")]
        J = jacobian(n)
        yd_dot = J @ np.ravel(x["xi_d_dot"])

        def dense():
            e = formation_error(x["xi"], x["xi_d"])
            xr = np.linalg.solve(J, yd_dot + saturating_gain(e, x["kg"], x["a"])).reshape(n, 2)
            return laws.voltages(xr, x["v"], x["phi"], x["phi_dot"])
        if not np.allclose(ours(), dense(), atol=1e-9):
            raise RuntimeError(f"{name}: the dense baseline disagrees with the O(n) law")
        t_ours, t_dense = per_call_many([ours, dense], b)
        return [times_ms(name, t_ours, target=target, baseline=bname, note=note),
                times_ms(bname, t_dense, note="numpy.linalg.solve on the dense J")]


for _n, _t in ((3, None), (30, None), (300, None), (3000, Target("<=", 0.5))):
    _control_case(_n, _t)


@case("safety_filter.n100")
def _safety_filter(b: Budget) -> list[Figure]:
    """The barrier filter alone at n = 100: the QP's inputs of a grid-to-ring-100
    run (its first 20 s, where the robots crowd), replayed in order on a fresh
    filter (warm starts as in the run), beside the control step without it."""
    from visform.formation.step import control_step
    from visform.session import driver
    from visform.sim.loop import Probes
    from visform.sim.safety import SafetyFilter
    s = load_scenario("grid-to-ring-100")
    s = s.with_overrides(duration=min(20.0, b.loop_duration or 20.0))
    calls: list[tuple] = []        # the QP's inputs, step by step
    with tempfile.TemporaryDirectory() as d:
        driver.run(s, Path(d), video=False, progress=False, figures=False, probes=Probes(qp_inputs=calls))
    replay = SafetyFilter(s).qp
    it = iter(())

    def one():
        nonlocal it
        try:
            args = next(it)
        except StopIteration:
            replay.__init__(s.n, replay.distance, replay.gamma, replay.arena, replay.obstacles,
                            sidestep_gain=replay.sidestep_gain)
            it = iter(calls)
            args = next(it)
        return replay.filter(*args)
    laws = robot_laws(s.n)
    slots = s.formation.at(0.0)
    kg, a = s.controller.kg, s.controller.a
    states = [(p, np.zeros(s.n), np.zeros(s.n), np.zeros(s.n)) for p, _, _ in calls]
    k = [0]

    def control():
        p, phi, v, w = states[k[0] % len(states)]
        k[0] += 1
        return control_step(laws, p, phi, v, w, slots[0], slots[1], kg, a)[0]
    t_filter, t_control = per_call_many([one, control], b)
    active = replay.stats.active_steps / max(replay.stats.steps, 1)
    note = f"{len(calls)} steps of grid-to-ring-100 replayed, {100 * active:.0f} % needing the QP"
    return [times_ms("safety_filter.n100", t_filter, target=Target("<=", 1.0), note=note,
                     baseline="control_step.n100.no_filter"),
            times_ms("control_step.n100.no_filter", t_control,
                     note="formation law + robot laws, n = 100, the same states")]
