"""A run's metrics: the figures of its ``summary.json`` that a sweep tabulates.

Always (``None`` where the summary has none, e.g. a run that never settles):
``settle_time`` (s after which the error norm stays below 1 % of its initial
value), ``error_norm_initial``, ``error_norm_final``, ``error_norm_peak``
(control-plane units), ``max_abs_voltage`` (V), ``steps``, ``duration`` (s
simulated), ``wall_time_s``. When the summary has them: ``coasting_frames``
and ``stopped_frames`` (summed over robots), ``voltage_guard.nonfinite`` and
``voltage_guard.clipped``; per fault ``faultNN.<kind>.recovery_s`` and
``.peak_deviation`` (``NN`` its place in the summary's fault list, from 01;
``.contact`` for a collision fault); ``slot_error_final_max``; and every number under ``safety`` (the barrier
filter's record: stops, deficits) and ``contacts`` (robot-robot, -obstacle,
-wall contact counts) as ``safety.<key>``, ``contacts.<key>`` (a list of numbers
summed).

Every metric but the measured times (``wall_time_s``, the safety filter's
``safety.qp_ms_*``) is a function of the resolved scenario: the same run key
gives the same numbers on any worker.
"""

from __future__ import annotations

from typing import Any

CORE = ("settle_time", "error_norm_initial", "error_norm_final", "error_norm_peak",
        "max_abs_voltage", "steps", "duration")
TIMING = ("wall_time_s",)                     # measured, differs between repeats of a run
# tabulated when the summary has them
SCALARS = ("slot_error_final_max",)
NESTED = ("safety", "contacts")               # tables whose numbers are tabulated as they are


def from_summary(summary: dict[str, Any]) -> dict[str, Any]:
    """The metrics of one run (see the module docstring)."""
    out: dict[str, Any] = {k: summary.get(k) for k in CORE + TIMING}
    for k in SCALARS:
        if k in summary:
            out[k] = summary[k]
    for k in ("coasting_frames", "stopped_frames"):
        if k in summary:
            v = summary[k]
            out[k] = int(sum(v)) if isinstance(v, list) else v
    guard = summary.get("voltage_guard")
    if isinstance(guard, dict):
        for k in ("nonfinite", "clipped"):
            if k in guard:
                out[f"voltage_guard.{k}"] = guard[k]
    for i, f in enumerate(summary.get("faults") or [], start=1):
        name = f"fault{i:02d}.{f.get('kind', 'fault')}"
        for k in ("recovery_s", "peak_deviation", "contact"):
            if k in f:
                out[f"{name}.{k}"] = f[k]
    for table in NESTED:
        if table in summary:
            _numbers(summary[table], table, out)
    return out


def _numbers(value: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _numbers(v, f"{prefix}.{k}", out)
    elif isinstance(value, (bool, int, float)) or value is None:
        out[prefix] = value
    elif isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                         for v in value):
        out[prefix] = sum(value)


def is_timing(name: str) -> bool:
    """A measured time (``wall_time_s``, ``safety.qp_ms_median``...): it differs
    between repeats of the same run."""
    return name in TIMING or "_ms_" in name or name.endswith("_ms")


def ordered(names: set[str] | list[str]) -> list[str]:
    """Metric columns in a fixed order: the core ones, then the others sorted,
    the measured times last (whatever order the runs finished in)."""
    names = set(names)
    first = [k for k in CORE if k in names]
    rest = sorted(k for k in names - set(CORE) if not is_timing(k))
    return first + rest + [k for k in TIMING if k in names] + sorted(
        k for k in names if is_timing(k) and k not in TIMING)


def is_metric_name(name: str) -> bool:
    """Whether `name` can be a metric column (for the sweep file's ``[success]``)."""
    return (name in CORE + SCALARS + ("coasting_frames", "stopped_frames") or name.startswith("fault")
            or name.startswith("voltage_guard.") or name.split(".")[0] in NESTED)
