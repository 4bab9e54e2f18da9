"""World-plane <-> image-plane maps through a homography, as pure array functions.

`H` maps world metres (x, y, 1) to image pixels (u, v, 1) up to scale.  Headings
are mapped exactly through the homography's Jacobian at the point: the image
heading of a world direction `phi` at `xy` is atan2(dv, du) of J(xy) (cos phi,
sin phi), in (-pi, pi] (spec conventions).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from visform.common.types import Angles, Jacobians, Matrix3, Points


def project_w(H: Matrix3, p: Points) -> tuple[Points, NDArray[np.float64]]:
    """Mapped points (N, 2) and their homogeneous scale w (N,) before division:
    its sign tells points in front of the camera from those behind it."""
    p = np.asarray(p, dtype=float)
    q = p @ H[:, :2].T + H[:, 2]
    w = q[..., 2]
    return q[..., :2] / w[..., None], w


def project(H: Matrix3, xy: Points) -> Points:
    """World points (N, 2) in metres to image points (N, 2) in pixels."""
    return project_w(H, xy)[0]


def unproject(H: Matrix3, uv: Points) -> Points:
    """Image points (N, 2) in pixels to world points (N, 2) in metres."""
    return project_w(np.linalg.inv(H), uv)[0]


def jacobian(H: Matrix3, xy: Points) -> Jacobians:
    """d(u, v)/d(x, y) at each world point, (N, 2, 2): (A - uv h^T) / w with
    A = H[:2, :2], h = H[2, :2]."""
    uv, w = project_w(H, xy)
    J = H[None, :2, :2] - uv[:, :, None] * H[None, 2, :2][:, None, :]
    return J / w[:, None, None]


def _directions(phi: Angles) -> Points:
    phi = np.asarray(phi, dtype=float)
    return np.stack([np.cos(phi), np.sin(phi)], axis=-1)


def _heading_of(d: Points) -> Angles:
    """atan2(dv, du), folded from [-pi, pi] into (-pi, pi]."""
    a = np.arctan2(d[..., 1], d[..., 0])
    return np.where(a <= -np.pi, a + 2 * np.pi, a)


def project_heading(H: Matrix3, xy: Points, phi: Angles) -> Angles:
    """Image heading (N,) of the world direction phi (N,) at world points xy (N, 2)."""
    d = np.einsum("nij,nj->ni", jacobian(H, xy), _directions(phi))
    return _heading_of(d)


def unproject_heading(H: Matrix3, uv: Points, heading: Angles) -> Angles:
    """World heading (N,) of the image direction `heading` (N,) at image points uv (N, 2)."""
    d = np.einsum("nij,nj->ni", jacobian(np.linalg.inv(H), uv), _directions(heading))
    return _heading_of(d)


def local_scale(H: Matrix3, xy: Points, phi: Angles) -> NDArray[np.float64]:
    """Pixels per metre (N,) along the heading phi at xy: |J t|, the seed's J_v
    (image speed over world speed for a robot moving along its heading)."""
    d = np.einsum("nij,nj->ni", jacobian(H, xy), _directions(phi))
    return np.hypot(d[:, 0], d[:, 1])


def heading_rate_scale(H: Matrix3, xy: Points, phi: Angles) -> NDArray[np.float64]:
    """d(image heading)/d(phi) (N,) at a fixed point: the seed's J_phi.  With
    d = J t, d' = J n (n = t turned +90 deg): (d x d') / |d|^2 = det J / |J t|^2.
    Negative when the map mirrors (the default camera: v along world -y)."""
    J = jacobian(H, xy)
    d = np.einsum("nij,nj->ni", J, _directions(phi))
    return np.linalg.det(J) / (d[:, 0] ** 2 + d[:, 1] ** 2)
