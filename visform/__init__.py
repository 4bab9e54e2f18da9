"""visform: vision-in-the-loop formation control of non-holonomic mobile robots.

Data flow: world (pymunk) -> camera (homography, render, effects) -> vision
(segment, blobs, marker pairs, pose) -> estimation (alpha-beta, online
Jacobians) -> formation (error, formation law, robot laws) -> voltages -> world.

The public API is what this package exports (``__all__``); names load on
first use, so ``import visform.world`` stays free of OpenCV::

    import visform
    s = visform.load_scenario("paper-experiment")
    result = visform.run(s, "runs/mine", controller=MyController(s))
    print(result.summary["error_norm_final"])
"""

from __future__ import annotations

import importlib

__version__ = "0.2.0"

_EXPORTS = {
    "load_scenario": ("visform.sim.scenario", "load"),
    "parse_scenario": ("visform.sim.scenario", "parse"),
    "Scenario": ("visform.sim.scenario", "Scenario"),
    "run": ("visform.session.driver", "run"),
    "RunResult": ("visform.session.driver", "RunResult"),
    "drive": ("visform.session.driver", "drive"),
    "RunHooks": ("visform.session.driver", "RunHooks"),
    "resolve_rig": ("visform.session.resolver", "resolve"),
    "Rig": ("visform.common.rig", "Rig"),
    "Probes": ("visform.sim.loop", "Probes"),
    "ClosedLoop": ("visform.sim.loop", "ClosedLoop"),
    "build_parts": ("visform.sim.loop", "build_parts"),
    "Measurement": ("visform.sim.sensing", "Measurement"),
    "Sensing": ("visform.sim.sensing", "Sensing"),
    "IdealSensing": ("visform.sim.sensing", "IdealSensing"),
    "Controller": ("visform.sim.controller", "Controller"),
    "SeedController": ("visform.sim.controller", "SeedController"),
    "Actuation": ("visform.sim.actuation", "Actuation"),
    "Perception": ("visform.sim.perception", "Perception"),
    "reference_velocity": ("visform.formation.law", "reference_velocity"),
    "formation_error": ("visform.formation.error_model", "formation_error"),
    "wrap_angle": ("visform.common.angles", "wrap_angle"),
    "InputError": ("visform.common.errors", "InputError"),
}
__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'visform' has no attribute {name!r}")
    module, attr = _EXPORTS[name]
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
