"""`closed_loop.arena_*`: simulated seconds per second of the world-plane loop
with several cameras over one floor (every camera rendered and tracked, the
detections fused per robot), and the cost per camera beside one camera over
the same floor in the same run."""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

from visform.apps.bench.harness import Budget, Figure, Target, case
from visform.apps.bench.cases.shared import load_scenario, loop_figures

ONE_CAMERA_FOCAL = 854.0    # px at 2 m: 427 px/m, one 1280x720 view holds arena-2cam's 3 m x 1.5 m floor


def _one_camera(s):
    """arena-2cam's floor, robots and formation under one camera that sees all
    of it, with its own calibration file fitted from its rendered frames (as
    the scenario's): the baseline of the cost per camera."""
    from visform.calibrate.file import write_table
    from visform.sim.floor_points import floor_calibration

    one = replace(s, cameras=(replace(s.cameras[0], position=(0.0, 0.0), focal_px=ONE_CAMERA_FOCAL),))
    path = Path(tempfile.mkdtemp(prefix="visform-bench-")) / "one-camera.calibration.toml"
    write_table(path, "cameras", floor_calibration(one))
    return replace(one, calibration=str(path))


def _arena_case(name: str, scenario_name: str, target: Target | None, one_camera: bool = False,
                baseline: str | None = None):
    @case(name)
    def run(b: Budget) -> list[Figure]:
        import visform.sim.floor_sensing  # noqa: F401  (skip cleanly while it cannot load)

        s = load_scenario(scenario_name)
        if one_camera:
            s = _one_camera(s)
        if b.loop_duration is not None:
            s = s.with_overrides(duration=min(b.loop_duration, s.timing.duration))
        note = (f"{s.timing.duration:g} s simulated, n={s.n}, {len(s.cameras)} camera(s) "
                f"{s.camera.width}x{s.camera.height_px}, effects on")
        return loop_figures(name, s, b, target, note, baseline=baseline)


_arena_case("closed_loop.arena_2cam.one_camera", "arena-2cam", None, one_camera=True)
_arena_case("closed_loop.arena_2cam.effects", "arena-2cam", Target(">=", 10),
            baseline="closed_loop.arena_2cam.one_camera")
_arena_case("closed_loop.arena_4cam", "arena-4cam", Target(">=", 3))
