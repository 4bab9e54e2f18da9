"""`visform run`: load a scenario, resolve its rig (``--calibration``, else
the scenario's ``calibration`` key), drive the loop and print a one-line
summary."""

from __future__ import annotations

import sys
from dataclasses import replace
from datetime import datetime
from pathlib import Path

from visform.common.errors import InputError, check_writable
from visform.session.driver import RunHooks, error_summary, run
from visform.sim import scenario as scenario_mod
from visform.sim.loop import Probes


def run_command(args) -> int:
    s = scenario_mod.load(args.scenario).with_overrides(args.duration, args.seed)
    if args.no_safety:
        s = replace(s, safety=replace(s.safety, enabled=False))
    if args.assignment:
        s = replace(s, formation=replace(s.formation, assignment=args.assignment))
    if args.record and s.plane != "image" and s.sensing != "cameras":
        raise InputError(f"--record: scenario {s.name} is a world-plane run with ideal sensing and has no camera")
    out = Path(args.out) if args.out else Path("runs") / f"{s.name}-{datetime.now():%Y%m%d-%H%M%S}"
    check_writable(out)
    view, hooks, probes = None, RunHooks(), Probes()
    if getattr(args, "view", None) is not None:
        from visform.apps.view import LiveView, Paced

        view = LiveView(args.view, s.name, "run", s.units, [r.id for r in s.robots], s.controller.u_max)
        hooks = RunHooks(on_step=Paced(view, s.timing.control_dt))
        if s.plane == "image" or s.sensing == "cameras":
            probes = Probes(frames=(view.server.publish_frame,))
        print(f"live view: {view.url} (the run goes in real time)", flush=True)
    # SIGTERM before the loop starts is Ctrl-C (cli.main); inside it, the driver ends the step first.
    try:
        result = run(s, out, video=not args.no_video, record=args.record, calibration=args.calibration, probes=probes,
                     hooks=hooks, figures=not args.no_figures, log_format=args.log_format,
                     log_every=args.log_every)
    finally:
        if view is not None:
            view.close()
    sm = result.summary
    print(f"{s.name}: {sm['steps']} steps, {sm['duration']:.1f} s simulated in {sm['wall_time_s']:.1f} s; "
          f"{error_summary(sm)}; max |u| {sm['max_abs_voltage']:.2f} V")
    print(f"outputs in {out}/")
    if sm["interrupted"]:
        sys.stderr.write("visform: interrupted; outputs hold every completed step\n")
        return 130
    return 0
