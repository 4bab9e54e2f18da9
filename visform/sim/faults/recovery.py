"""How the loop recovered from each fault, measured on the true poses after the
run (the summary's ``faults``; see :mod:`visform.sim.faults.spec` for the keys)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from visform.camera.homography import project
from visform.common.types import Matrix3
from visform.sim.faults.spec import CAMERA_KINDS, FaultsSpec


def deviation(truth_xy: NDArray, desired: NDArray) -> NDArray[np.float64]:
    """(T,) the largest distance of a robot from its desired position, from
    positions (T, n, 2) and desired positions (T, n, 2) in the same units."""
    if len(truth_xy) == 0:
        return np.zeros(0)
    return np.max(np.linalg.norm(truth_xy - desired, axis=2), axis=1)


def recovery_time(t: NDArray, dev: NDArray, end: float, until: float, tol: float) -> float | None:
    """Seconds after `end` until `dev` is within `tol` and stays there for every
    step before `until`; 0 if it never left, None if it is out at the last step."""
    window = np.nonzero((t >= end - 1e-9) & (t < until - 1e-9))[0]
    if len(window) == 0:
        return None
    out = window[dev[window] > tol]
    if len(out) == 0:
        return 0.0
    if out[-1] == window[-1]:
        return None
    return float(t[out[-1] + 1] - end)


def true_deviations(t: NDArray, truth: NDArray, formation, H: Matrix3 | None) -> NDArray[np.float64]:
    """(T,) formation deviation of the true poses (T, n, 3): px through the true
    camera `H` on the image plane, m on the world plane (H None)."""
    if len(t) == 0:
        return np.zeros(0)
    xy = truth[..., :2]
    if H is not None:
        xy = project(H, xy.reshape(-1, 2)).reshape(xy.shape)
    desired = np.array([formation.at(float(tk))[0] for tk in t])
    return deviation(xy, desired)


def fault_records(spec: FaultsSpec, ids: tuple[int, ...], units: str, t: NDArray, dev: NDArray,
                  t_run: float, coast: NDArray, stale: NDArray, dropped: dict[int, int],
                  collisions) -> list[dict[str, Any]]:
    """One record per fault: its parameters, when it ended and how long the
    formation took to come back within tolerance. `coast`, `stale` (T, n) are the
    sensing's per-step flags at times `t`; `collisions` the runaway record of
    :class:`~visform.sim.faults.world.FaultyActuation` (or None)."""
    starts = sorted(f.t_on for f in spec.faults)
    records = []
    for i, f in enumerate(spec.faults):
        rec = f.record(ids)
        end = collisions.released.get(i, f.t_off) if collisions is not None else f.t_off
        if end >= t_run:
            end = f.t_on               # lasts to the end: how it settles with the fault on
        until = min([x for x in starts if x > end + 1e-9] + [t_run])
        before = (t >= f.t_on - 1.0) & (t < f.t_on)
        during = (t >= f.t_on) & (t < until)
        rec.update(end=end, tolerance=spec.tolerance, units=units,
                   recovery_s=recovery_time(t, dev, end, until, spec.tolerance),
                   deviation_before=float(dev[before].max()) if before.any() else None,
                   peak_deviation=float(dev[during].max()) if during.any() else None)
        if f.kind in CAMERA_KINDS and len(coast):
            rows = (t >= f.t_on - 1e-9) & (t < f.t_off - 1e-9)
            for key, flags in (("frames_coasted", coast[rows]), ("frames_stopped", stale[rows])):
                rec[key] = int(flags[:, f.robot].sum()) if f.robot is not None \
                    else [int(c) for c in flags.sum(axis=0)]
        if f.kind == "frame_drops":
            rec["frames_dropped"] = int(dropped.get(i, 0))
        if f.kind == "collision" and collisions is not None:
            rec["contact"] = i in collisions.contact
            rec["t_contact"] = collisions.contact.get(i)
            rec["min_gap_m"] = collisions.min_gap.get(i)
        records.append(rec)
    return records
