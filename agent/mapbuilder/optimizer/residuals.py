"""Vectorised SE(2) residuals and their Jacobians for every constraint at once.

Convention (the same as gtsam's ``BetweenFactorPose2`` and ``PriorFactorPose2`` in gtsam 4.3):
the error of an edge i->j with measurement z is ``Log(z^-1 * (x_i^-1 * x_j))``, the SE(2)
logarithm of the error pose, and the error of a prior z on x is ``Log(z^-1 * x)``. For an error
pose ``E = (t, theta)`` the logarithm is ``(V(theta)^-1 t, theta)``; it differs from the simple
"rotate the translation difference and wrap the angle" residual only by the factor ``V^-1``
(close to the identity for small angle errors), but using the exact logarithm makes our cost the
number gtsam's ``graph.error(values)`` reports.

The optimiser updates poses additively in the world frame (``x += dx``, angle wrapped), as in
SPA; the Jacobians below are with respect to that parametrisation. The minimum of the cost
does not depend on the parametrisation.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.geometry import wrap_angle

_SMALL = 1e-4


def _log_factors(theta: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """``V(theta)^-1 = [[a, b], [-b, a]]`` and the derivatives ``da/dtheta``, ``db/dtheta``.

    ``a = (theta/2) cot(theta/2)``, ``b = theta/2``; a Taylor series near zero avoids 0/0.
    """
    half = 0.5 * theta
    small = np.abs(theta) < _SMALL
    safe = np.where(small, 1.0, half)
    tan_half = np.tan(safe)
    a = np.where(small, 1.0 - theta * theta / 12.0, safe / tan_half)
    # d/dtheta [ (t/2) cot(t/2) ] = cot(t/2)/2 - (t/4) csc^2(t/2)
    sin_half = np.sin(safe)
    da = np.where(small, -theta / 6.0, 0.5 / tan_half - 0.5 * safe / (sin_half * sin_half))
    return a, half, da, np.full_like(theta, 0.5)


def _apply_log(tx: NDArray, ty: NDArray, th: NDArray) -> tuple[NDArray, NDArray]:
    """The logarithm of error poses ``(tx, ty, th)`` and the 3x3 Jacobians d log / d (t, th)."""
    a, b, da, db = _log_factors(th)
    err = np.empty(th.shape + (3,))
    err[..., 0] = a * tx + b * ty
    err[..., 1] = -b * tx + a * ty
    err[..., 2] = th
    dlog = np.zeros(th.shape + (3, 3))
    dlog[..., 0, 0] = a
    dlog[..., 0, 1] = b
    dlog[..., 0, 2] = da * tx + db * ty
    dlog[..., 1, 0] = -b
    dlog[..., 1, 1] = a
    dlog[..., 1, 2] = -db * tx + da * ty
    dlog[..., 2, 2] = 1.0
    return err, dlog


def between_errors(xi: NDArray, xj: NDArray, z: NDArray) -> NDArray:
    """Errors ``Log(z^-1 x_i^-1 x_j)``, shape ``(m, 3)``, without Jacobians (cost only)."""
    return between_linearize(xi, xj, z, jacobians=False)[0]


def between_linearize(
    xi: NDArray, xj: NDArray, z: NDArray, jacobians: bool = True
) -> tuple[NDArray, NDArray | None, NDArray | None]:
    """Errors ``(m, 3)`` and Jacobians ``A = de/dx_i``, ``B = de/dx_j`` (each ``(m, 3, 3)``)."""
    ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    dx = xj[:, 0] - xi[:, 0]
    dy = xj[:, 1] - xi[:, 1]
    # relative pose r = x_i^-1 x_j (translation part), then E = z^-1 r.
    rx = ci * dx + si * dy
    ry = -si * dx + ci * dy
    ux, uy = rx - z[:, 0], ry - z[:, 1]
    tx = cz * ux + sz * uy
    ty = -sz * ux + cz * uy
    th = wrap_angle(xj[:, 2] - xi[:, 2] - z[:, 2])
    err, dlog = _apply_log(tx, ty, th)
    if not jacobians:
        return err, None, None
    # c = cos(theta_i + theta_z), s = sin(...): R_z^T R_i^T = [[c, s], [-s, c]].
    c = ci * cz - si * sz
    s = si * cz + ci * sz
    # Jacobian of the simple error (tx, ty, th) w.r.t. x_j; w.r.t. x_i it is minus that plus
    # the derivative of the rotation: d t / d theta_i = (ty, -tx) + ... computed exactly below.
    js = np.zeros(th.shape + (3, 3))
    js[:, 0, 0], js[:, 0, 1] = c, s
    js[:, 1, 0], js[:, 1, 1] = -s, c
    js[:, 2, 2] = 1.0
    # d/dtheta_i of R^T(theta_i + theta_z) (x_j - x_i) = (-s dx + c dy, -c dx - s dy)
    jsi = -js
    jsi[:, 0, 2] = -s * dx + c * dy
    jsi[:, 1, 2] = -c * dx - s * dy
    jsi[:, 2, 2] = -1.0
    a_jac = np.matmul(dlog, jsi)
    b_jac = np.matmul(dlog, js)
    return err, a_jac, b_jac


def prior_linearize(
    x: NDArray, z: NDArray, jacobians: bool = True
) -> tuple[NDArray, NDArray | None]:
    """Errors ``Log(z^-1 x)`` ``(m, 3)`` of unary priors and Jacobians ``de/dx`` ``(m, 3, 3)``."""
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    ux, uy = x[:, 0] - z[:, 0], x[:, 1] - z[:, 1]
    tx = cz * ux + sz * uy
    ty = -sz * ux + cz * uy
    th = wrap_angle(x[:, 2] - z[:, 2])
    err, dlog = _apply_log(tx, ty, th)
    if not jacobians:
        return err, None
    js = np.zeros(th.shape + (3, 3))
    js[:, 0, 0], js[:, 0, 1] = cz, sz
    js[:, 1, 0], js[:, 1, 1] = -sz, cz
    js[:, 2, 2] = 1.0
    return err, np.matmul(dlog, js)
