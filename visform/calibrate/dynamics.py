"""`visform calibrate dynamics`: identify each robot's motor model (seed eq. 6)

    v + Tv v' = Kv (uR + uL),    phi' + Tphi phi'' = Kphi (uR - uL)

from a step-response log: the applied voltages and the measured poses.

The fit is on positions and headings, not on differentiated (noisy) speeds:
the model's speed and turn rate are simulated from the voltages (exact
zero-order hold per sample interval: ``r_{k+1} = a r_k + (1 - a) K u_k``,
``a = exp(-dt / T)``) and integrated to poses (the heading in closed form within
each interval, the position by Simpson's rule on 4 sub-intervals); scipy's
``least_squares`` adjusts Kv, Tv, Kphi, Tphi (as logarithms, so they stay
positive) together with the initial pose and rates. Positions and headings are
weighted by their noise, estimated from the residuals of a first fit.
Standard errors come from the Jacobian at the optimum, ``(J^T J)^-1 s^2``.

The log is `log.csv` of `visform run step-test` (columns ``t``, ``mu{i}``,
``mv{i}``, ``mphi{i}``: the camera's filtered measurement, px and image radians,
``uR{i}``, ``uL{i}``; the truth columns ``x{i}, y{i}, phi{i}`` are never read),
mapped to the floor with the homography of the run's ``summary.json`` or of
``--calibration``'s ``[camera]``. The voltages of row k are held from t_k to
t_{k+1}. The camera's filter lag and latency are not modelled.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.signal import lfilter

from visform.calibrate.file import read_calibration, write_table
from visform.camera.homography import unproject, unproject_heading
from visform.common.angles import wrap_angle as wrap
from visform.common.errors import InputError
from visform.common.specs import MotorModel
from visform.common.tables import load_csv_rows
from visform.common.types import Matrix3, Series


MIN_SAMPLES = 30
MIN_DURATION = 1.0       # s
_NODES = 4               # Simpson sub-intervals per sample interval


def _first_order(r0: float, gain: float, tau: float, u: Series, dt: float) -> Series:
    """Rates at the T sample instants of ``r + tau r' = gain u`` with u[k] held
    over [t_k, t_k+1], from r0 at t_0 (exact ZOH, as a linear recursion)."""
    a = np.exp(-dt / tau)
    s = lfilter([1.0], [1.0, -a], (1.0 - a) * gain * u[:-1])
    return np.concatenate([[r0], a ** np.arange(1, len(u)) * r0 + s])


def simulate_poses(dt: float, uR: Series, uL: Series, model: MotorModel,
                   pose0=(0.0, 0.0, 0.0), rates0=(0.0, 0.0)) -> tuple[NDArray, Series, Series]:
    """Poses (T, 3) at the sample instants, and the speed and turn rate (T,),
    of a robot obeying eq. (6) under the voltages (T,) from `pose0`, `rates0`."""
    up, um = np.asarray(uR) + np.asarray(uL), np.asarray(uR) - np.asarray(uL)
    v = _first_order(rates0[0], model.Kv, model.Tv, up, dt)
    w = _first_order(rates0[1], model.Kphi, model.Tphi, um, dt)
    tau = np.linspace(0.0, dt, _NODES + 1)[None, :]                                 # (1, M+1)
    tv, vk, vinf = model.Tv, v[:-1, None], (model.Kv * up[:-1])[:, None]
    tp, wk, winf = model.Tphi, w[:-1, None], (model.Kphi * um[:-1])[:, None]
    dphi = winf * tau + (wk - winf) * tp * (1.0 - np.exp(-tau / tp))                 # (T-1, M+1)
    phi_k = pose0[2] + np.concatenate([[0.0], np.cumsum(dphi[:, -1])])
    vel = vinf + (vk - vinf) * np.exp(-tau / tv)
    ph = phi_k[:-1, None] + dphi
    simpson = np.array([1, 4, 2, 4, 1], float) * (dt / _NODES / 3.0)
    dx = (vel * np.cos(ph)) @ simpson
    dy = (vel * np.sin(ph)) @ simpson
    x = pose0[0] + np.concatenate([[0.0], np.cumsum(dx)])
    y = pose0[1] + np.concatenate([[0.0], np.cumsum(dy)])
    return np.column_stack([x, y, phi_k]), v, w


@dataclass(frozen=True)
class MotorFit:
    model: MotorModel          # the estimate
    stderr: MotorModel         # one standard error of each constant
    residuals: NDArray         # (T, 3) measured - fitted x, y (m), heading (rad); NaN where unmeasured
    pose0: tuple[float, float, float]
    rates0: tuple[float, float]
    rms_position: float        # m
    rms_heading: float         # rad


def _check_excitation(t: Series, up: Series, um: Series, valid: NDArray, where: str) -> float:
    if len(t) < MIN_SAMPLES or t[-1] - t[0] < MIN_DURATION:
        raise InputError(f"{where}: too short ({len(t)} samples, {t[-1] - t[0] if len(t) else 0:.2f} s); "
                         f"need at least {MIN_SAMPLES} samples over {MIN_DURATION:g} s")
    dts = np.diff(t)
    dt = float(np.median(dts))
    if not dt > 0 or np.any(np.abs(dts - dt) > 0.05 * dt):
        raise InputError(f"{where}: t: sample times must increase at a uniform step")
    if np.ptp(up) == 0:
        raise InputError(f"{where}: no speed step: uR + uL never changes, so Kv, Tv are not identifiable")
    if np.ptp(um) == 0:
        raise InputError(f"{where}: no turning step: uR - uL never changes, so Kphi, Tphi are not identifiable")
    if valid.sum() < MIN_SAMPLES:
        raise InputError(f"{where}: only {int(valid.sum())} measured samples; need {MIN_SAMPLES}")
    return dt


def fit_motor_model(t: Series, uR: Series, uL: Series, x: Series, y: Series, phi: Series,
                    where: str = "robot") -> MotorFit:
    """Least-squares fit of eq. (6) to world-plane measurements (T,) (m, rad;
    NaN where a sample was not measured) under the applied voltages (T,)."""
    t, uR, uL = (np.asarray(a, dtype=float) for a in (t, uR, uL))
    meas = np.column_stack([x, y, phi]).astype(float)
    valid = np.all(np.isfinite(meas), axis=1)
    up, um = uR + uL, uR - uL
    dt = _check_excitation(t, up, um, valid, where)
    first = int(np.argmax(valid))

    def unpack(p):
        K = np.exp(p[:4])
        return MotorModel(*K), (p[4], p[5], p[6]), (p[7], p[8])

    def residual(p, w_pos, w_phi):
        model, pose0, rates0 = unpack(p)
        sim, _, _ = simulate_poses(dt, uR, uL, model, pose0, rates0)
        r = np.column_stack([(meas[:, 0] - sim[:, 0]) * w_pos, (meas[:, 1] - sim[:, 1]) * w_pos,
                             wrap(meas[:, 2] - sim[:, 2]) * w_phi])
        return r[valid].ravel()

    # Initial constants from a lag-free regression of finite-difference rates on the voltages.
    m = meas.copy()
    m[:, 2] = np.unwrap(np.where(valid, m[:, 2], np.interp(t, t[valid], m[valid, 2])))
    for c in range(2):
        m[:, c] = np.interp(t, t[valid], meas[valid, c])
    speed = np.gradient(m[:, 0], t) * np.cos(m[:, 2]) + np.gradient(m[:, 1], t) * np.sin(m[:, 2])
    turn = np.gradient(m[:, 2], t)
    kv0 = abs(np.dot(speed, up) / np.dot(up, up)) or 0.01
    kp0 = abs(np.dot(turn, um) / np.dot(um, um)) or 0.1
    pose0 = meas[first]
    best = None
    w_pos, w_phi = 1.0 / 1e-3, 1.0 / 1e-2       # first pass: 1 mm, 0.01 rad
    for tau0 in (0.05, 0.2, 0.8):
        p0 = np.r_[np.log([kv0, tau0, kp0, tau0]), pose0, 0.0, 0.0]
        sol = least_squares(residual, p0, args=(w_pos, w_phi), x_scale="jac", method="lm")
        if best is None or sol.cost < best.cost:
            best = sol
    # Second pass: weight each kind of measurement by its own residual noise.
    r = residual(best.x, 1.0, 1.0).reshape(-1, 3)
    s_pos = max(float(np.sqrt(np.mean(r[:, :2] ** 2))), 1e-9)
    s_phi = max(float(np.sqrt(np.mean(r[:, 2] ** 2))), 1e-12)
    best = least_squares(residual, best.x, args=(1.0 / s_pos, 1.0 / s_phi), x_scale="jac", method="lm")
    if not best.success or not np.all(np.isfinite(best.x)):
        raise InputError(f"{where}: the motor-model fit did not converge ({best.message})")

    model, pose, rates = unpack(best.x)
    dof = max(best.fun.size - best.x.size, 1)
    s2 = float(best.fun @ best.fun) / dof
    try:
        cov = np.linalg.inv(best.jac.T @ best.jac) * s2
    except np.linalg.LinAlgError:
        raise InputError(f"{where}: the constants are not identifiable from this log "
                         "(singular Jacobian at the optimum)") from None
    se_log = np.sqrt(np.clip(np.diag(cov)[:4], 0.0, None))
    K = np.array([model.Kv, model.Tv, model.Kphi, model.Tphi])
    if np.any(se_log > 1.0):   # worse than a factor e: the log does not determine the constants
        raise InputError(f"{where}: the constants are not determined by this log "
                         "(standard errors larger than the values: too little motion?)")
    sim, _, _ = simulate_poses(dt, uR, uL, model, pose, rates)
    res = np.full((len(t), 3), np.nan)
    res[valid] = np.column_stack([meas[valid, :2] - sim[valid, :2], wrap(meas[valid, 2] - sim[valid, 2])])
    return MotorFit(model, MotorModel(*(K * se_log)), res, tuple(map(float, pose)), tuple(map(float, rates)),
                    float(np.sqrt(np.nanmean(np.sum(res[:, :2] ** 2, axis=1)))),
                    float(np.sqrt(np.nanmean(res[:, 2] ** 2))))


# --- the log -------------------------------------------------------------------------


@dataclass(frozen=True)
class StepLog:
    t: Series                  # (T,)
    uR: NDArray                # (T, n)
    uL: NDArray
    pose: NDArray              # (T, n, 3) world x, y (m), phi (rad); NaN where unmeasured
    source: str


def read_step_log(path: str | Path, calibration: str | None = None) -> StepLog:
    """A step-test log (file or run directory) mapped to the world plane."""
    path = Path(path)
    if path.is_dir():
        path = path / "log.csv"
    rows = load_csv_rows(path)
    if not rows:
        raise InputError(f"{path}: empty log")
    header = [h.strip() for h in rows[0]]
    n = 0
    while f"mu{n + 1}" in header:
        n += 1
    if n == 0:
        raise InputError(f"{path}: missing column mu1 (expected a `visform run` log.csv)")
    need = ["t"] + [f"{c}{i}" for i in range(1, n + 1) for c in ("mu", "mv", "mphi", "uR", "uL")]
    missing = [c for c in need if c not in header]
    if missing:
        raise InputError(f"{path}: missing column {missing[0]}")
    col = {h: k for k, h in enumerate(header)}
    data = np.full((len(rows) - 1, len(need)), np.nan)
    for r, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise InputError(f"{path}: line {r + 2}: expected {len(header)} fields, got {len(row)}")
        for c, name in enumerate(need):
            text = row[col[name]].strip()
            if text:
                try:
                    data[r, c] = float(text)
                except ValueError:
                    raise InputError(f"{path}: line {r + 2}: {name}: not a number: {text!r}") from None
            elif not name.startswith(("mu", "mv", "mphi")):
                raise InputError(f"{path}: line {r + 2}: {name}: empty")
    t = data[:, 0]
    per = data[:, 1:].reshape(len(t), n, 5)
    meas, uR, uL = per[:, :, :3], per[:, :, 3], per[:, :, 4]
    H = _homography(path, calibration)
    if H is not None:
        flat = meas.reshape(-1, 3)
        ok = np.all(np.isfinite(flat), axis=1)
        world = np.full_like(flat, np.nan)
        world[ok, :2] = unproject(H, flat[ok, :2])
        world[ok, 2] = unproject_heading(H, flat[ok, :2], flat[ok, 2])
        meas = world.reshape(meas.shape)
    return StepLog(t, uR, uL, meas, str(path))


def _homography(log: Path, calibration: str | None) -> Matrix3 | None:
    """The world-to-image homography for an image-plane log, None for a world-plane one."""
    if calibration:
        cal = read_calibration(calibration)
        if cal.camera is None or cal.camera.homography is None:
            raise InputError(f"{calibration}: camera.homography: missing (run `visform calibrate camera` first)")
        return cal.camera.homography
    summary = log.parent / "summary.json"
    if not summary.exists():
        raise InputError(f"{log}: no summary.json beside it and no --calibration: "
                         "cannot map the measurements to the floor")
    try:
        data = json.loads(summary.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{summary}: cannot read: {exc}") from None
    if data.get("plane") == "world":
        return None
    H = np.asarray(data.get("homography", None), dtype=float) if data.get("homography") is not None else None
    if H is None or H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        raise InputError(f"{summary}: homography: missing or not a valid 3x3 matrix")
    return H


# --- figure and command ---------------------------------------------------------------


def _measured_rates(t: Series, pose: NDArray) -> tuple[Series, Series]:
    """Signed speed and turn rate from measured poses (T, 3), for display only:
    gaps interpolated, then a Savitzky-Golay derivative over 9 samples."""
    from scipy.signal import savgol_filter

    ok = np.all(np.isfinite(pose), axis=1)
    p = np.column_stack([np.interp(t, t[ok], pose[ok, c]) for c in range(3)])
    p[:, 2] = np.unwrap(p[:, 2])
    dt = float(np.median(np.diff(t)))
    d = savgol_filter(p, 9, 2, deriv=1, delta=dt, axis=0)
    return d[:, 0] * np.cos(p[:, 2]) + d[:, 1] * np.sin(p[:, 2]), d[:, 2]


def fit_figure(log: StepLog, fits: list[MotorFit], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(fits)
    dt = float(np.median(np.diff(log.t)))
    fig, axes = plt.subplots(n, 2, figsize=(10, 2.6 * n), sharex=True, squeeze=False)
    for i, fit in enumerate(fits):
        _, v, w = simulate_poses(dt, log.uR[:, i], log.uL[:, i], fit.model, fit.pose0, fit.rates0)
        mv, mw = _measured_rates(log.t, log.pose[:, i])
        m = fit.model
        for ax, meas, model, label in ((axes[i, 0], mv, v, "speed (m/s)"), (axes[i, 1], mw, w, "turn rate (rad/s)")):
            ax.plot(log.t, meas, ".", ms=2, color="0.5", label="measured (differentiated)")
            ax.plot(log.t, model, "-", lw=1.3, color="C3", label="fitted model")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[i, 0].set_title(f"robot {i + 1}: Kv={m.Kv:.4g} m/(s V), Tv={m.Tv:.3g} s", fontsize=9)
        axes[i, 1].set_title(f"Kphi={m.Kphi:.4g} rad/(s V), Tphi={m.Tphi:.3g} s", fontsize=9)
    axes[0, 0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def calibrate_dynamics_command(args) -> int:
    """`visform calibrate dynamics LOG --out FILE [--calibration FILE]`."""
    log = read_step_log(args.log, args.calibration)
    fits = [fit_motor_model(log.t, log.uR[:, i], log.uL[:, i], *log.pose[:, i].T,
                            where=f"{log.source}: robot {i + 1}") for i in range(log.pose.shape[1])]
    print("robot        Kv m/(s V)              Tv s          Kphi rad/(s V)           Tphi s     rms mm  rms deg")
    for i, f in enumerate(fits):
        m, s = f.model, f.stderr
        print(f"{i + 1:5d}  {m.Kv:.6f} ± {s.Kv:.6f}  {m.Tv:.4f} ± {s.Tv:.4f}  {m.Kphi:.5f} ± {s.Kphi:.5f}  "
              f"{m.Tphi:.4f} ± {s.Tphi:.4f}  {f.rms_position * 1e3:7.2f}  {np.degrees(f.rms_heading):7.2f}")
    out = Path(args.out)
    keys = tuple(MotorModel.__dataclass_fields__)     # Kv, Tv, Kphi, Tphi
    for i, f in enumerate(fits):                      # robots not in this log keep their tables
        write_table(out, f"robots.{i + 1}", {k: float(f"{getattr(f.model, k):.6g}") for k in keys})
    quality = {}
    for i, f in enumerate(fits):
        quality[str(i + 1)] = {f"{k}_se": float(f"{getattr(f.stderr, k):.3g}") for k in keys}
        quality[str(i + 1)].update(rms_position_mm=round(f.rms_position * 1e3, 3),
                                   rms_heading_deg=round(float(np.degrees(f.rms_heading)), 3))
    write_table(out, "dynamics", {"log": log.source, "robots": quality})
    figure = out.with_name(f"{out.stem}-dynamics.png")
    fit_figure(log, fits, figure)
    print(f"wrote [robots.1..{len(fits)}] to {out}; fit figure {figure}")
    return 0
