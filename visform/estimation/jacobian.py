"""Online estimation of the image Jacobians J_v and J_phi per robot (seed eqs. 17-20).

The seed's image-plane model is ``vbar = J_v v`` and ``phibar' = J_phi phi'``:
image speed along the image heading, and image heading rate, against the world
speed and turn rate.  The world rates are not measured; the controller's motor
model (eq. 6) predicts them from the voltages it applied, integrated exactly
over each zero-order-hold interval.  The estimate is the ratio of measured
image rate to model rate.

Estimator (default ``method="rls"``): a recursive least squares of image rate
``y`` on model rate ``x`` through the origin, with exponential forgetting
``lambda``: ``J = sum lambda^k x y / sum lambda^k x^2``.  It is better founded
than smoothing the instantaneous ratio ``y / x`` with an alpha-beta filter
(``method="alphabeta"``, the seed's choice, kept for comparison): the noise on
``y`` (filtered image rates) is roughly constant, so the ratio's noise grows as
``1 / |x|`` and is heavy-tailed near the guard threshold, whereas least squares
weights each sample by ``x^2``, the inverse of the ratio's noise variance
(the Gauss-Markov weighting), and is unbiased under that noise model.

Guards and prior:
- no update when ``|x|`` is below ``v_min`` (m/s) or ``omega_min`` (rad/s), or
  when the caller marks the robot invalid (coasting, or just re-acquired: e.g.
  ``valid = ~f.coasting & (f.track_age > 1.0)`` for the pose filter's output f);
- forgetting applies only on updated steps, so standing still keeps the estimate;
- the sums start from a prior ``J0`` worth ``prior_samples`` samples at the
  threshold rate (e.g. from a calibration homography's local scale,
  :func:`homography_jacobians`, or a configured guess);
- ``|J|`` is kept within ``[|J0| / bound_ratio, |J0| bound_ratio]``; J_v is
  positive; the sign of J_phi is learned (it is the sign of ``det`` of the
  homography's local affine map, about -1 for a top-down camera because image
  v points down) and starts from the prior's.

Lag matching (``match_gains``): the image rates come out of the pose filter's
g-h loop and lag the true rates during accelerations.  Passing the model rates
through an identical g-h loop (fed with the model's exactly integrated
displacement) gives both sides the same linear lag, so the ratio is unbiased
during transients.  ``delay`` (frames) delays the model by the camera latency.

Since the model's gains Kv, Kphi enter the prediction, an error in them is
absorbed into J; this is what the laws of eqs. (18)-(19) need, as they use
only the products ``J K``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from visform.camera.homography import heading_rate_scale, local_scale
from visform.common.errors import InputError
from visform.common.tables import Table
from visform.common.types import Matrix3, Vector


def zoh_step(rate: Vector, gain: Vector, tau: Vector, u: Vector, dt: float,
             decay: Vector | None = None) -> tuple[Vector, Vector]:
    """Exact step of ``rate + tau rate' = gain u`` with `u` held over `dt`:
    the rate at the end and its integral over the interval. `decay`:
    ``exp(-dt / tau)``, if the caller keeps it."""
    a = np.exp(-dt / tau) if decay is None else decay
    target = gain * u
    return target + (rate - target) * a, target * dt + (rate - target) * tau * (1.0 - a)


def homography_jacobians(H: Matrix3, xy: ArrayLike, phi: ArrayLike) -> tuple[Vector, Vector]:
    """The true local J_v (px/m along the heading) and J_phi (image heading rate
    per heading rate) of homography `H` at world points `xy` (n, 2) with headings
    `phi` (n,): the prior from a calibration, and the truth in tests."""
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    phi = np.atleast_1d(np.asarray(phi, dtype=float))
    return local_scale(H, xy, phi), heading_rate_scale(H, xy, phi)


def image_rates(pose: ArrayLike, rates: ArrayLike) -> tuple[Vector, Vector]:
    """Signed image speed along the image heading and the image heading rate,
    from filtered poses (n, 3) and rates (n, 3)."""
    pose, rates = np.asarray(pose, dtype=float), np.asarray(rates, dtype=float)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    return rates[:, 0] * c + rates[:, 1] * s, rates[:, 2]


@dataclass(frozen=True)
class JacobianSettings:
    """Tunables of :class:`JacobianEstimator` (the ``[estimation.jacobian]`` table)."""

    method: str = "rls"          # "rls" or "alphabeta"
    forgetting: float = 0.985    # rls: per updated step (memory ~ 1 / (1 - lambda) samples)
    g: float = 0.05              # alphabeta: gains of the g-h filter on the ratio
    h: float = 0.001
    prior_samples: float = 10.0  # weight of the prior, in samples at the threshold rate
    v_min: float = 0.01          # m/s
    omega_min: float = 0.1       # rad/s
    bound_ratio: float = 3.0
    gate: float = 2.0            # rls: a sample is an outlier when y / (J x) is outside [1/gate, gate]
    hold_s: float = 1.0          # rls: no learning until this long without an outlier
    rearm_s: float = 3.0         # rls: an episode this long whose own fit is consistent re-arms

    METHODS = ("rls", "alphabeta")

    @classmethod
    def from_table(cls, t: Table) -> "JacobianSettings":
        d = cls()
        s = cls(
            method=t.str("method", d.method, choices=cls.METHODS),
            forgetting=t.float("forgetting", d.forgetting, low=0.5, high=1.0),
            g=t.float("g", d.g, positive=True, high=1.0),
            h=t.float("h", d.h, positive=True, high=1.0),
            prior_samples=t.float("prior_samples", d.prior_samples, positive=True),
            v_min=t.float("v_min", d.v_min, positive=True),
            omega_min=t.float("omega_min", d.omega_min, positive=True),
            bound_ratio=t.float("bound_ratio", d.bound_ratio, low=1.0),
            gate=t.float("gate", d.gate, low=1.0),
            hold_s=t.float("hold_s", d.hold_s, nonnegative=True),
            rearm_s=t.float("rearm_s", d.rearm_s, positive=True),
        )
        t.done()
        if s.method == "alphabeta" and 2 * s.g + s.h >= 4:
            raise InputError(f"{t.where}: g, h: unstable (need 2g + h < 4)")
        return s


class _RateLag:
    """A bank of g-h filters fed with displacements, mirroring the pose filter's
    lag. State: the offset `e` of the true (integrated) position from the
    filter's, and the filter's rate `dx`."""

    def __init__(self, shape: tuple[int, ...], dt: float, g: NDArray, h: NDArray):
        self.e, self.dx = np.zeros(shape), np.zeros(shape)
        self.dt, self.g, self.h = dt, g, h
        self._keep = 1.0 - g

    def update(self, displacement: NDArray) -> NDArray:
        y = self.e + displacement - self.dx * self.dt    # residual against the prediction
        self.dx = self.dx + self.h * y / self.dt
        self.e = self._keep * y
        return self.dx


class JacobianEstimator:
    """J_v and J_phi for n robots from the applied voltages and the measured
    image rates, one :meth:`update` per control step `dt` (s).

    Kv, Tv, Kphi, Tphi: (n,) the controller's motor model (SI); J_v0, J_phi0:
    (n,) priors (px/m and image rad per rad); `match_gains`: the pose filter's
    ``(g, h)`` for [speed, heading] as two (2,) arrays, or None for no lag
    matching; `delay`: camera latency in steps."""

    def __init__(self, Kv: ArrayLike, Tv: ArrayLike, Kphi: ArrayLike, Tphi: ArrayLike,
                 dt: float, J_v0: ArrayLike, J_phi0: ArrayLike,
                 settings: JacobianSettings = JacobianSettings(),
                 match_gains: tuple[ArrayLike, ArrayLike] | None = None, delay: int = 0):
        self.K = np.column_stack([np.asarray(Kv, float), np.asarray(Kphi, float)])    # (n, 2)
        self.T = np.column_stack([np.asarray(Tv, float), np.asarray(Tphi, float)])
        n = len(self.K)
        J0 = np.column_stack([np.broadcast_to(np.asarray(J_v0, float), n),
                              np.broadcast_to(np.asarray(J_phi0, float), n)])
        if np.any(self.K <= 0) or np.any(self.T <= 0) or dt <= 0:
            raise ValueError("motor constants and dt must be > 0")
        if np.any(J0[:, 0] <= 0) or np.any(J0[:, 1] == 0) or not np.all(np.isfinite(J0)):
            raise ValueError("priors: need J_v0 > 0 and J_phi0 != 0")
        self.n, self.dt, self.s = n, float(dt), settings
        self.xmin = np.array([settings.v_min, settings.omega_min])
        self.lo, self.hi = np.abs(J0) / settings.bound_ratio, np.abs(J0) * settings.bound_ratio
        self.rate = np.zeros((n, 2))                    # model v, omega
        self.decay = np.exp(-self.dt / self.T)          # the model's exp(-dt / T) over one step
        self.history = np.zeros((delay + 1, n, 2))      # model rates, a ring: the oldest at `_oldest`
        self._oldest = 0
        self._u = np.empty((n, 2))                      # this step's u+, u-
        self._y = np.empty((n, 2))                      # this step's image rates
        self.lag = None if match_gains is None else _RateLag(
            (n, 2), self.dt, np.asarray(match_gains[0], float), np.asarray(match_gains[1], float))
        # rls sums, or alphabeta state (J, dJ)
        self.sxx = np.full((n, 2), settings.prior_samples) * self.xmin ** 2
        self.sxy = self.sxx * J0
        self.J = J0.copy()
        self.dJ = np.zeros((n, 2))
        # rls gate: valid samples since the last outlier, the current episode's
        # own sums, length and how well its samples fit their own estimate
        self.quiet = np.full((n, 2), 10 ** 9)
        self.cxx, self.cxy = np.zeros((n, 2)), np.zeros((n, 2))
        self.episode_len = np.zeros((n, 2), dtype=int)
        self.episode_fit = np.zeros((n, 2))
        self.hold_samples = max(1, int(round(settings.hold_s / self.dt)))
        self.rearm_samples = max(1, int(round(settings.rearm_s / self.dt)))
        self.rejected = 0                                          # outlier samples, for the record
        self.rearmed = 0
        self._episodes = False     # some episode state is not zero (an episode is open or just closed)

    @property
    def model_rates(self) -> NDArray[np.float64]:
        """(n, 2) the model's world v, omega that the image rates are compared with now."""
        return self.history[self._oldest]

    def update(self, voltages_applied: ArrayLike, image_speed: ArrayLike, image_turn_rate: ArrayLike,
               valid: ArrayLike | None = None) -> tuple[Vector, Vector]:
        """`voltages_applied` (n, 2) [uR, uL]: held over the step that ends at the
        instant the image rates (n,) refer to; `valid` (n,) bool marks robots whose
        rates are measured (not coasting)."""
        u = np.asarray(voltages_applied, dtype=float).reshape(self.n, 2)
        uc = self._u
        np.add(u[:, 0], u[:, 1], out=uc[:, 0])                          # u+
        np.subtract(u[:, 0], u[:, 1], out=uc[:, 1])                     # u-
        self.rate, moved = zoh_step(self.rate, self.K, self.T, uc, self.dt, self.decay)
        x_now = self.rate if self.lag is None else self.lag.update(moved)
        self.history[self._oldest] = x_now                              # the oldest makes room
        self._oldest = (self._oldest + 1) % len(self.history)
        x = self.history[self._oldest]
        y = self._y
        y[:, 0] = image_speed
        y[:, 1] = image_turn_rate
        ok = np.isfinite(y) & (np.abs(x) >= self.xmin)
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool).reshape(self.n)[:, None]
        y = np.where(ok, y, 0.0)

        if self.s.method == "rls":
            J = self._robust_rls(x, y, ok)
        else:
            J_pred = self.J + self.dJ * self.dt
            r = np.where(ok, y / np.where(ok, x, 1.0) - J_pred, 0.0)
            J = np.where(ok, J_pred + self.s.g * r, self.J)
            self.dJ = np.where(ok, self.dJ + self.s.h * r / self.dt, self.dJ)
        bounded = np.minimum(np.maximum(np.abs(J), self.lo), self.hi)     # np.clip's values (bounds > 0)
        bounded[:, 1] *= np.where(J[:, 1] < 0, -1.0, 1.0)                # J_phi keeps its sign
        self.J = bounded
        return self.J[:, 0].copy(), self.J[:, 1].copy()

    def _robust_rls(self, x: NDArray, y: NDArray, ok: NDArray) -> NDArray:
        """One gated RLS step on samples (n, 2); the new unclipped J.

        An outlier is a sample whose ratio to the prediction, y / (J x), lies
        outside [1/gate, gate]: a push (the robot moves faster than its voltages
        say), a stall, a collision or a runaway (slower, or the other way). It
        opens an episode: until ``hold_s`` of valid samples pass without an
        outlier, J learns nothing (the samples between outliers are disturbed
        too, and learning from them would walk J, and its gate, away: a
        ratchet). The episode's samples have their own fit; if the episode lasts
        ``rearm_s`` and that fit is consistent (most of its samples within the
        gate of it) and within J's bounds, it is a real change (e.g. a camera
        moved) and replaces the estimate (re-armed); a stall's fit (near 0) or a
        collision's jumble never does. Without outliers this is the plain RLS."""
        lam = self.s.forgetting
        inside = self._inside_gate(self.J, x, y)
        out = ok & ~inside
        self.quiet = np.where(out, 0, self.quiet + ok)
        episode = self.quiet < self.hold_samples
        use = ok & ~episode
        lam_in = np.where(use, lam, 1.0)
        self.sxx = lam_in * self.sxx + np.where(use, x * x, 0.0)
        self.sxy = lam_in * self.sxy + np.where(use, x * y, 0.0)
        open_now = bool(np.count_nonzero(episode))
        if not (self._episodes or open_now):
            # no episode open or just closed (so no outlier either): the plain RLS step is
            # all, the episode's state stays zero
            return self.sxy / self.sxx
        self._episodes = open_now
        in_ep = ok & episode
        self.cxx = np.where(episode, np.where(in_ep, lam * self.cxx + x * x, self.cxx), 0.0)
        self.cxy = np.where(episode, np.where(in_ep, lam * self.cxy + x * y, self.cxy), 0.0)
        self.episode_len = np.where(episode, self.episode_len + in_ep, 0)
        self.rejected += int(np.count_nonzero(out))
        cand = self.cxy / np.where(self.cxx > 0, self.cxx, 1.0)
        fits = np.where(in_ep, self._inside_gate(cand, x, y), False)
        self.episode_fit = np.where(episode, lam * self.episode_fit + in_ep * (fits - self.episode_fit), 0.0)
        if np.count_nonzero(self.episode_len >= self.rearm_samples):
            rearm = ((self.episode_len >= self.rearm_samples) & (self.episode_fit >= 0.8)
                     & (np.abs(cand) >= self.lo) & (np.abs(cand) <= self.hi))
            rearm[:, 0] &= cand[:, 0] > 0                  # J_v stays positive
            self.sxx = np.where(rearm, self.cxx, self.sxx)
            self.sxy = np.where(rearm, self.cxy, self.sxy)
            self.quiet = np.where(rearm, self.hold_samples, self.quiet)
            self.episode_len = np.where(rearm, 0, self.episode_len)
            self.rearmed += int(rearm.sum())
        return self.sxy / self.sxx

    def _inside_gate(self, J: NDArray, x: NDArray, y: NDArray) -> NDArray:
        """y / (J x) within [1/gate, gate], without dividing (J x != 0 where ok)."""
        pred = J * x
        ratio = y * np.sign(pred)
        mag = np.abs(pred)
        return (ratio >= mag / self.s.gate) & (ratio <= mag * self.s.gate)
