"""Per-robot speed and heading laws, seed eqs. (7), (9) and their image-plane
form (18), (19), vectorised over robots.

Each robot follows its reference velocity xi_ri' = v_ri angle(phi_ri) with
inverse-dynamics laws on the motor model of eq. (6):

    u- = 1/(J_phi Kphi) [Tphi (phi_r'' + k2 (phi_r' - phi') + k3 wrap(phi_r - phi)) + phi']
    u+ = 1/(J_v Kv)     [Tv (v_r' + k1 (v_r - v) cos(phi~)) + v]

J_v = J_phi = 1 is the world plane (eqs. 7, 9).  With the image Jacobians
(v_bar = J_v v, phi_bar' = J_phi phi', eq. 17) all quantities are image-plane
ones and the same error-form laws give eqs. (18)-(19).  As printed, eqs. (18)-(19)
drop the tildes on the error terms (k2 phi_bar', k3 phi_bar, k1 v_bar); the error
form used here is the one that makes eq. (17) close to eqs. (8) and (10).

Reference rates.  v_r', phi_r' and phi_r'' are estimated at the control rate:
a backward difference (of the wrapped increment of phi_r, so crossing +-pi is a
small step), then a first-order low-pass with time constant ``tau``
(``beta = dt / (tau + dt)``); phi_r'' is the same filter applied to the backward
difference of the filtered phi_r'.  The first step of a robot, and every step on
which its heading is held or leaves a hold, sets the heading rates to zero; the
first step sets v_r' to zero.

Hold rule.  When v_r < v_hold the last reference heading is held (or, before any,
the robot's own heading), so a robot near its goal does not spin to follow the
direction of a vanishing velocity.

Saturation.  The differential voltage is kept first, so that turning is not lost:
u- is clipped to +-2 u_max, then u+ to the room left, +-(2 u_max - |u-|); this
keeps uR = (u+ + u-)/2 and uL = (u+ - u-)/2 within +-u_max.

A robot whose inputs are not finite (e.g. not measured this step) gets 0 V and
its estimator state is left unchanged; outputs are never NaN or inf.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from visform.common.angles import wrap_angle
from visform.common.types import Mask, PerRobot, PlaneVelocities, Voltages


_STATE = ("_phi_r", "_phi_r_dot", "_phi_r_ddot", "_v_r", "_v_r_dot", "_held", "_started")


def heading_voltage(phi_err: PerRobot, phi_err_dot: PerRobot, phi_r_ddot: PerRobot,
                    phi_dot: PerRobot, k2: PerRobot, k3: PerRobot, Tphi: PerRobot,
                    gain: ArrayLike) -> PerRobot:
    """u- of eq. (7) (gain = Kphi) or its image form (18) (gain = J_phi Kphi)."""
    return (Tphi * (phi_r_ddot + k2 * phi_err_dot + k3 * phi_err) + phi_dot) / gain


def speed_voltage(v_err: PerRobot, v_r_dot: PerRobot, v: PerRobot, phi_err: PerRobot,
                  k1: PerRobot, Tv: PerRobot, gain: ArrayLike) -> PerRobot:
    """u+ of eq. (9) (gain = Kv) or its image form (19) (gain = J_v Kv)."""
    return (Tv * (v_r_dot + k1 * v_err * np.cos(phi_err)) + v) / gain


def saturate(u_plus: PerRobot, u_minus: PerRobot, u_max: float) -> tuple[Voltages, Mask]:
    """[uR, uL] (n, 2) from common and differential voltages, differential part first,
    and the mask of robots whose voltages were limited."""
    um = np.minimum(np.maximum(u_minus, -2.0 * u_max), 2.0 * u_max)   # np.clip's values (bounds != 0)
    room = 2.0 * u_max - np.abs(um)
    up = np.minimum(np.maximum(u_plus, -room), room)
    limited = (um != u_minus) | (up != u_plus)
    u = np.empty((up.shape[0], 2))
    np.add(up, um, out=u[:, 0])
    np.subtract(up, um, out=u[:, 1])
    u *= 0.5
    np.maximum(u, -u_max, out=u)                        # the final clip is for rounding only
    return np.minimum(u, u_max, out=u), limited


def low_pass(prev: PerRobot, raw: PerRobot, beta: float, fresh: Mask) -> PerRobot:
    """One first-order low-pass step toward raw; zero where fresh."""
    return np.where(fresh, 0.0, prev + beta * (raw - prev))


class LawDiagnostics(NamedTuple):
    """One control step's internals, each (n,), for logging (a named tuple: cheap to make)."""

    v_r: PerRobot          # reference speed |xi_ri'|
    phi_r: PerRobot        # reference heading (held while v_r < v_hold)
    v_r_dot: PerRobot      # estimated reference rates
    phi_r_dot: PerRobot
    phi_r_ddot: PerRobot
    v_err: PerRobot        # v_r - v
    phi_err: PerRobot      # wrap(phi_r - phi)
    u_plus: PerRobot       # law outputs before saturation (V)
    u_minus: PerRobot
    held: Mask             # heading held this step
    saturated: Mask        # the voltages were limited


def _per_robot(x: ArrayLike, n: int, name: str, positive: bool = False) -> PerRobot:
    a = np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)).copy()
    if not np.all(np.isfinite(a)) or (positive and not np.all(a > 0)):
        raise ValueError(f"{name}: expected {'positive ' if positive else ''}finite values, got {a}")
    return a


class RobotLaws:
    """Speed and heading laws of all n robots, with the reference-rate estimators' state.

    Kv, Tv, Kphi, Tphi are the controller's belief of eq. (6), (n,) or scalars.
    u_max: V per motor; v_hold: reference speed (control-plane units/s) below which
    the heading is held; dt: control period (s); tau: low-pass time constant of the
    reference-rate estimates (default 2 dt); j_min: smallest |J_v|, |J_phi| used.
    """

    def __init__(self, gains: ArrayLike, Kv: ArrayLike, Tv: ArrayLike, Kphi: ArrayLike,
                 Tphi: ArrayLike, u_max: float, v_hold: float, dt: float,
                 tau: float | None = None, j_min: float = 1e-6):
        gains = np.asarray(gains, dtype=np.float64)
        if gains.ndim != 2 or gains.shape[1] != 3 or not np.all(gains > 0):
            raise ValueError(f"gains: expected positive (n, 3) k1, k2, k3, got {gains!r}")
        n = gains.shape[0]
        self.n = n
        self.k1, self.k2, self.k3 = (gains[:, i].copy() for i in range(3))
        self.Kv = _per_robot(Kv, n, "Kv", positive=True)
        self.Tv = _per_robot(Tv, n, "Tv", positive=True)
        self.Kphi = _per_robot(Kphi, n, "Kphi", positive=True)
        self.Tphi = _per_robot(Tphi, n, "Tphi", positive=True)
        tau = 2.0 * dt if tau is None else tau
        if not (u_max > 0 and v_hold >= 0 and dt > 0 and tau >= 0 and j_min > 0):
            raise ValueError("need u_max > 0, v_hold >= 0, dt > 0, tau >= 0, j_min > 0")
        self.u_max, self.v_hold, self.dt, self.tau, self.j_min = u_max, v_hold, dt, tau, j_min
        self._beta = dt / (tau + dt)
        self._all = np.ones(n, dtype=bool)
        self.diagnostics: LawDiagnostics | None = None
        self.reset()

    @classmethod
    def from_scenario(cls, scenario, tau: float | None = None) -> "RobotLaws":
        """Gains and model belief from ``RobotSpec.gains``/``.model``; limits and period
        from ``controller.u_max``, ``controller.v_hold``, ``timing.control_dt``."""
        robots = scenario.robots
        model = {k: np.array([getattr(r.model, k) for r in robots])
                 for k in ("Kv", "Tv", "Kphi", "Tphi")}
        return cls(np.stack([r.gains for r in robots]), **model,
                   u_max=scenario.controller.u_max, v_hold=scenario.controller.v_hold,
                   dt=scenario.timing.control_dt, tau=tau)

    def reset(self) -> None:
        """Forget the reference history: the next step is a first step."""
        z = np.zeros(self.n)
        self._phi_r, self._phi_r_dot, self._phi_r_ddot = z.copy(), z.copy(), z.copy()
        self._v_r, self._v_r_dot = z.copy(), z.copy()
        self._held = np.ones(self.n, dtype=bool)      # a first step counts as leaving a hold
        self._started = np.zeros(self.n, dtype=bool)  # a reference heading exists
        self.diagnostics = None

    def voltages(self, xi_r_dot: ArrayLike, v: ArrayLike, phi: ArrayLike, phi_dot: ArrayLike,
                 J_v: ArrayLike | None = None, J_phi: ArrayLike | None = None) -> Voltages:
        """[uR, uL] (n, 2) for reference velocities (n, 2) and speeds, headings, heading
        rates (n,); with J_v, J_phi (n,) everything is in image-plane units."""
        xr = np.asarray(xi_r_dot, dtype=np.float64)
        v, phi, phi_dot = (np.asarray(x, dtype=np.float64) for x in (v, phi, phi_dot))
        jv = 1.0 if J_v is None else self._guard(J_v)
        jphi = 1.0 if J_phi is None else self._guard(J_phi)
        if xr.shape != (self.n, 2) or v.shape != phi.shape or v.shape != phi_dot.shape \
                or v.shape != (self.n,):
            raise ValueError(f"expected xi_r_dot ({self.n}, 2) and v, phi, phi_dot ({self.n},)")
        r = xr.ravel()
        # finite only if every input is (r.r: a reference beyond 1e154 would overflow v_r);
        # anything else takes the per-robot path, which gives the same for finite inputs
        total = r.dot(r) + v.dot(v) + phi.dot(phi) + phi_dot.dot(phi_dot)
        if J_v is not None:
            total += jv.dot(jv)
        if J_phi is not None:
            total += jphi.dot(jphi)
        if math.isfinite(total):
            return self._step(xr, v, phi, phi_dot, jv, jphi)
        return self._step_missing(xr, v, phi, phi_dot, jv, jphi)

    def _guard(self, J: ArrayLike) -> PerRobot:
        """J with |J| >= j_min, keeping its sign (J_phi is near -1 for a top-down camera)."""
        J = np.asarray(J, dtype=np.float64)
        return np.where(np.abs(J) < self.j_min, np.copysign(self.j_min, J), J)

    def _step(self, xr: PlaneVelocities, v: PerRobot, phi: PerRobot, phi_dot: PerRobot,
              jv: ArrayLike, jphi: ArrayLike) -> Voltages:
        dt, beta = self.dt, self._beta
        vx, vy = xr.T.copy()                   # contiguous columns: faster ufuncs
        v_r = np.sqrt(vx * vx + vy * vy)       # not hypot: 4x faster, inputs are far below 1e150
        hold = v_r < self.v_hold
        held_heading = np.where(self._started, self._phi_r, phi)
        phi_r = np.where(hold, held_heading, np.arctan2(vy, vx))
        fresh = hold | self._held
        phi_r_dot = low_pass(self._phi_r_dot, wrap_angle(phi_r - self._phi_r) / dt, beta, fresh)
        phi_r_ddot = low_pass(self._phi_r_ddot, (phi_r_dot - self._phi_r_dot) / dt, beta, fresh)
        v_r_dot = low_pass(self._v_r_dot, (v_r - self._v_r) / dt, beta, ~self._started)

        phi_err = wrap_angle(phi_r - phi)
        v_err = v_r - v
        u_minus = heading_voltage(phi_err, phi_r_dot - phi_dot, phi_r_ddot, phi_dot,
                                  self.k2, self.k3, self.Tphi, jphi * self.Kphi)
        u_plus = speed_voltage(v_err, v_r_dot, v, phi_err, self.k1, self.Tv, jv * self.Kv)
        u, saturated = saturate(u_plus, u_minus, self.u_max)

        self._phi_r, self._phi_r_dot, self._phi_r_ddot = phi_r, phi_r_dot, phi_r_ddot
        self._v_r, self._v_r_dot, self._held = v_r, v_r_dot, hold
        self._started = self._all.copy()
        self.diagnostics = LawDiagnostics(v_r, phi_r, v_r_dot, phi_r_dot, phi_r_ddot, v_err,
                                          phi_err, u_plus, u_minus, hold, saturated)
        return u

    def _step_missing(self, xr: PlaneVelocities, v: PerRobot, phi: PerRobot, phi_dot: PerRobot,
                      jv: ArrayLike, jphi: ArrayLike) -> Voltages:
        """Robots with a non-finite input (or a reference speed beyond 1e154) get 0 V
        and keep their previous state."""
        jv_b, jphi_b = np.broadcast_to(jv, v.shape), np.broadcast_to(jphi, v.shape)
        bad = ~(np.isfinite((xr * xr).sum(axis=1)) & np.isfinite(v) & np.isfinite(phi)
                & np.isfinite(phi_dot) & np.isfinite(jv_b) & np.isfinite(jphi_b))
        saved = {k: getattr(self, k).copy() for k in _STATE}
        clean = [np.where(bad, 0.0, x) for x in (v, phi, phi_dot)]
        u = self._step(np.where(bad[:, None], 0.0, xr), *clean,
                       np.where(bad, 1.0, jv_b), np.where(bad, 1.0, jphi_b))
        for k, old in saved.items():
            getattr(self, k)[bad] = old[bad]
        u[bad] = 0.0
        d = self.diagnostics
        self.diagnostics = d._replace(u_plus=np.where(bad, 0.0, d.u_plus),
                                      u_minus=np.where(bad, 0.0, d.u_minus),
                                      saturated=d.saturated & ~bad)
        return u
