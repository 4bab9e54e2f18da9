"""Alpha-beta (g-h) filtering of robot poses, vectorised over robots.

One :class:`GH` state carries all the (n, 3) states ``[u, v, heading]``
(pixels and image radians, or metres and radians on the world plane): a
constant-velocity predictor corrected by ``g`` times the residual in position
and ``h / dt`` times it in rate.

filterpy is the reference, not an import: the g-h step and the critically
damped and Benedict-Bordner gain rules below are filterpy's ``gh.GHFilter.update``,
``critical_damping_parameters`` and ``benedict_bornder_constants`` operation
for operation (bit-identical, tested against filterpy), written out because
importing filterpy loads all of scipy.stats -- 70 MB, more than a camera run's
own working memory -- for these few lines.

Heading residuals are angle-aware: the filter is fed the measurement unwrapped
to the prediction, ``z' = x_pred + wrap(z - x_pred)``, so a jump across +-pi is
a small residual, not a spin; the heading state is kept wrapped to (-pi, pi].

Track rules (per robot):

- first detection: the state is initialised at the measurement with zero rate;
- a missed detection coasts on the prediction (residual zero) and is flagged;
- after ``max_coast`` seconds without a detection the track is stale: its pose
  is held and its rate zeroed (an extrapolation over a long gap is no
  information), and the next detection re-initialises it at the measurement
  with zero rate, so there is no position transient on re-acquisition.

Gain rules (all return ``(g, h)``):

- :func:`gains_critically_damped` -- fading-memory (discounted least squares)
  polynomial filter of order 1 with discount ``theta`` (Brookner 1998, ch. 1);
- :func:`gains_benedict_bordner` -- ``h = g^2 / (2 - g)``, the best transient
  (lag) for a given noise reduction (Benedict and Bordner 1962);
- :func:`gains_kalata` -- the steady-state Kalman gains of the white-acceleration
  model from the tracking index ``lambda = sigma_a dt^2 / sigma_z`` (Kalata 1984).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from visform.common.angles import wrap_angle as wrap
from visform.common.tables import Table
from visform.common.types import Mask, Poses, Rates, Vector


HEADING = 2  # column of the angle
_all_of_rows = np.logical_and.reduce   # ndarray.all's values without its Python wrapper


def gains_critically_damped(theta: float) -> tuple[float, float]:
    """Critically damped g-h gains ``(1 - theta^2, (1 - theta)^2)``, 0 < theta < 1
    (larger theta: longer memory, more smoothing, more lag): filterpy's
    ``critical_damping_parameters(theta, order=2)``."""
    if not 0.0 < theta < 1.0:
        raise ValueError(f"theta must be in (0, 1), got {theta}")
    return float(1. - theta**2), float((1. - theta)**2)


def gains_benedict_bordner(g: float) -> tuple[float, float]:
    """Benedict-Bordner gains ``(g, g^2 / (2 - g))``, 0 < g < 1: filterpy's
    ``benedict_bornder_constants(g)``."""
    if not 0.0 < g < 1.0:
        raise ValueError(f"g must be in (0, 1), got {g}")
    return float(g), float(g**2 / (2. - g))


def gains_kalata(sigma_accel: float, sigma_meas: float, dt: float) -> tuple[float, float]:
    """Kalata's steady-state alpha-beta gains for white acceleration noise of
    standard deviation `sigma_accel` and measurement noise `sigma_meas`:
    ``lambda = sigma_accel dt^2 / sigma_meas``,
    ``g = -(l^2 + 8 l - (l + 4) sqrt(l^2 + 8 l)) / 8``,
    ``h = (l^2 + 4 l - l sqrt(l^2 + 8 l)) / 4``."""
    if sigma_accel <= 0 or sigma_meas <= 0 or dt <= 0:
        raise ValueError("sigma_accel, sigma_meas and dt must be > 0")
    lam = sigma_accel * dt * dt / sigma_meas
    r = np.sqrt(lam * lam + 8.0 * lam)
    return float(-(lam * lam + 8.0 * lam - (lam + 4.0) * r) / 8.0), \
        float((lam * lam + 4.0 * lam - lam * r) / 4.0)


@dataclass(frozen=True)
class GainRule:
    """A stated rule for (g, h): ``critical`` (theta), ``benedict-bordner`` (g),
    ``kalata`` (sigma_accel, sigma_meas; dt from the filter) or ``manual`` (g, h)."""

    rule: str = "critical"
    theta: float = 0.7
    g: float = 0.5
    h: float = 0.1
    sigma_accel: float = 10.0
    sigma_meas: float = 0.3

    RULES = ("critical", "benedict-bordner", "kalata", "manual")

    def gains(self, dt: float) -> tuple[float, float]:
        if self.rule == "critical":
            return gains_critically_damped(self.theta)
        if self.rule == "benedict-bordner":
            return gains_benedict_bordner(self.g)
        if self.rule == "kalata":
            return gains_kalata(self.sigma_accel, self.sigma_meas, dt)
        return self.g, self.h

    @classmethod
    def from_table(cls, t: Table, default: "GainRule | None" = None) -> "GainRule":
        d = default or cls()
        rule = cls(
            rule=t.str("rule", d.rule, choices=cls.RULES),
            theta=t.float("theta", d.theta, low=1e-6, high=1.0 - 1e-6),
            g=t.float("g", d.g, low=1e-6, high=1.0 - 1e-6),
            h=t.float("h", d.h, positive=True, high=2.0),
            sigma_accel=t.float("sigma_accel", d.sigma_accel, positive=True),
            sigma_meas=t.float("sigma_meas", d.sigma_meas, positive=True),
        )
        t.done()   # 0 < g < 1 and 0 < h <= 2 keep the loop stable (2g + h < 4)
        return rule


@dataclass(frozen=True)
class FilteredPoses:
    """The filter's output at one step. Robots never detected have NaN pose and rates."""

    pose: Poses        # (n, 3) filtered [u, v, heading], heading in (-pi, pi]
    rates: Rates       # (n, 3) [du/dt, dv/dt, dheading/dt]
    coasting: Mask     # (n,) True where this step had no detection
    age: Vector        # (n,) s since the last detection (0 when detected, inf if never)
    track_age: Vector  # (n,) s since the track was (re)initialised (inf if never): its
                       # rates need a few 1/h steps to settle after that


class GH:
    """The g-h filter's state and step (filterpy's ``GHFilter.update``): x, dx
    arrays of any one shape, per-column gains g, h, step dt."""

    def __init__(self, x: NDArray, dx: NDArray, dt: float, g: NDArray, h: NDArray):
        self.x, self.dx, self.dt, self.g, self.h = x, dx, dt, g, h

    def predict(self) -> NDArray:
        """The prediction of x at the next step."""
        return self.x + (self.dx * self.dt)

    def update(self, z: NDArray, x_prediction: NDArray | None = None) -> tuple[NDArray, NDArray]:
        """One step toward `z`; `x_prediction`: :meth:`predict`'s, if the caller has it."""
        if x_prediction is None:
            x_prediction = self.predict()
        y = z - x_prediction
        self.dx = self.dx + self.h * y / self.dt
        self.x = x_prediction + self.g * y
        return self.x, self.dx


class PoseFilter:
    """g-h filter of n robots' poses at a fixed step `dt` (s).

    `g`, `h` are scalars or (3,) arrays (per column: u, v, heading);
    `max_coast` (s) is how long a missed robot is extrapolated before its
    track goes stale (see the module docstring for the rules)."""

    def __init__(self, n: int, dt: float, g: ArrayLike, h: ArrayLike, max_coast: float = 0.5):
        if n < 1 or dt <= 0 or max_coast < 0:
            raise ValueError("need n >= 1, dt > 0, max_coast >= 0")
        g, h = np.broadcast_to(np.asarray(g, float), (3,)), np.broadcast_to(np.asarray(h, float), (3,))
        if np.any(g <= 0) or np.any(h <= 0) or np.any(2 * g + h >= 4):
            raise ValueError(f"unstable g-h gains g={g}, h={h} (need g, h > 0, 2g + h < 4)")
        self.n, self.dt, self.max_coast = n, float(dt), float(max_coast)
        self.gh = GH(np.zeros((n, 3)), np.zeros((n, 3)), self.dt, g.copy(), h.copy())
        self.started = np.zeros(n, dtype=bool)
        self.age = np.full(n, np.inf)
        self.track_age = np.full(n, np.inf)

    @classmethod
    def from_rules(cls, n: int, dt: float, position: GainRule, heading: GainRule,
                   max_coast: float = 0.5) -> "PoseFilter":
        (gp, hp), (ga, ha) = position.gains(dt), heading.gains(dt)
        return cls(n, dt, [gp, gp, ga], [hp, hp, ha], max_coast)

    def speed_turn_gains(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(g, h) for [position, heading]: the lag of the image speed and turn rate
        (for :class:`~visform.estimation.jacobian.JacobianEstimator`'s `match_gains`)."""
        return self.gh.g[[0, HEADING]].copy(), self.gh.h[[0, HEADING]].copy()

    def update(self, z: ArrayLike, detected: ArrayLike) -> FilteredPoses:
        """One step: `z` (n, 3) measurements, `detected` (n,) bool (rows of `z`
        where it is False, or not finite, are ignored)."""
        z = np.asarray(z, dtype=float).reshape(self.n, 3)
        seen = np.asarray(detected, dtype=bool).reshape(self.n) & _all_of_rows(np.isfinite(z), axis=1)
        gh = self.gh
        gap = self.age + self.dt                      # s since the last detection, now
        late = gap > self.max_coast
        stale = ~seen & late
        if np.count_nonzero(stale):
            gh.dx[stale] = 0.0                        # stale: hold the pose
        fresh = seen & (~self.started | late)

        x_pred = gh.predict()
        zf = np.where(seen[:, None], z, x_pred)
        zf[:, HEADING] = x_pred[:, HEADING] + wrap(zf[:, HEADING] - x_pred[:, HEADING])
        gh.update(zf, x_pred)
        if np.count_nonzero(fresh):
            gh.x[fresh] = z[fresh]
            gh.dx[fresh] = 0.0
        gh.x[:, HEADING] = wrap(gh.x[:, HEADING])
        self.started |= seen
        self.age = np.where(seen, 0.0, gap)
        self.track_age = np.where(fresh, 0.0, self.track_age + self.dt)

        pose = np.where(self.started[:, None], gh.x, np.nan)
        rates = np.where(self.started[:, None], gh.dx, np.nan)
        return FilteredPoses(pose, rates, ~seen, self.age.copy(), self.track_age.copy())
