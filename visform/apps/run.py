"""`visform run`: load a scenario, apply --calibration, run the loop and
print a one-line summary."""

from __future__ import annotations

import sys
from dataclasses import replace
from datetime import datetime
from pathlib import Path

from visform.common.errors import InputError
from visform.sim import scenario as scenario_mod
from visform.sim.loop import run
from visform.sim.scenario import Scenario


def with_calibrated_models(s: Scenario, calibration) -> Scenario:
    """The controller's motor model (its belief) from a calibration file's
    `[robots.N]` tables, where it has them; the world's truth is untouched."""
    robots = tuple(replace(r, model=calibration.robots.get(r.id, r.model)) for r in s.robots)
    return replace(s, robots=robots)


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".visform-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write there: {exc.strerror or exc}") from None


def run_command(args) -> int:
    s = scenario_mod.load(args.scenario).with_overrides(args.duration, args.seed)
    if args.no_safety:
        s = replace(s, safety=replace(s.safety, enabled=False))
    if args.assignment:
        s = replace(s, formation=replace(s.formation, assignment=args.assignment))
    calibration = None
    if args.calibration:
        from visform.calibrate.file import read_calibration

        calibration = read_calibration(args.calibration)
        s = with_calibrated_models(s, calibration)
    if args.record and s.plane != "image":
        raise InputError(f"--record: scenario {s.name} is a world-plane run and has no camera")
    out = Path(args.out) if args.out else Path("runs") / f"{s.name}-{datetime.now():%Y%m%d-%H%M%S}"
    _check_writable(out)
    view = None
    if getattr(args, "view", None) is not None:
        from visform.apps.view import LiveView, viewed

        view = LiveView(args.view, s.name, "run", s.units, [r.id for r in s.robots], s.controller.u_max)
        print(f"live view: {view.url} (the run goes in real time)", flush=True)
    # SIGTERM before the loop starts is Ctrl-C (cli.main); inside it, run() ends the step first.
    try:
        result = run(s, out, video=not args.no_video, record=args.record, calibration=calibration,
                     instrument=None if view is None else viewed(view, s.timing.control_dt),
                     log_format=args.log_format, log_every=args.log_every)
    finally:
        if view is not None:
            view.close()
    sm = result.summary
    settle = "never" if sm["settle_time"] is None else f"{sm['settle_time']:.2f} s"
    norms = [("-" if sm[k] is None else f"{sm[k]:.4g}") for k in ("error_norm_initial", "error_norm_final")]
    print(f"{s.name}: {sm['steps']} steps, {sm['duration']:.1f} s simulated in {sm['wall_time_s']:.1f} s; "
          f"error norm {norms[0]} -> {norms[1]} {sm['units']}, "
          f"settled (1 %) at {settle}; max |u| {sm['max_abs_voltage']:.2f} V")
    print(f"outputs in {out}/")
    if sm["interrupted"]:
        sys.stderr.write("visform: interrupted; outputs hold every completed step\n")
        return 130
    return 0
