"""Vectorised SE(2) residuals and their Jacobians for every constraint at once.

Convention (the same as gtsam's ``BetweenFactorPose2`` and ``PriorFactorPose2`` in gtsam 4.3,
checked in the tests): the error of an edge i->j with measurement z is
``Log(z^-1 * (x_i^-1 * x_j))``, the SE(2) logarithm of the error pose, and the error of a prior
z on x is ``Log(z^-1 * x)``. For an error pose ``E = (t, theta)`` the logarithm is
``(V(theta)^-1 t, theta)``; it differs from the simple "rotate the translation difference and
wrap the angle" residual only by the factor ``V^-1`` (close to the identity for small angle
errors), but using the exact logarithm makes our cost the number gtsam's ``graph.error``
reports.

The optimiser updates poses additively in the world frame (``x += dx``, angle wrapped), as in
SPA; the Jacobians below are with respect to that parametrisation (the minimum of the cost does
not depend on it).

Layout: "structure of arrays". Poses come in as ``(3, m)`` component rows, errors go out as
``(3, m)`` and Jacobians as ``(3, 3, m)``. Stacked 3x3 products over the last axis with
``einsum`` are an order of magnitude faster than ``matmul`` on ``(m, 3, 3)`` stacks, whose
per-matrix overhead dominates at this size.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.geometry import wrap_angle

_SMALL = 1e-4


def _log_factors(theta: NDArray, derivative: bool = True) -> tuple[NDArray, NDArray, NDArray]:
    """``V(theta)^-1 = [[a, b], [-b, a]]`` with ``b = theta/2``; returns a, b, da/dtheta.

    ``a = (theta/2) cot(theta/2)``; a Taylor series near zero avoids 0/0. ``db/dtheta = 1/2``.
    ``da`` is None when ``derivative`` is False (cost-only evaluations).
    """
    half = 0.5 * theta
    small = np.abs(theta) < _SMALL
    safe = np.where(small, 1.0, half)
    tan_half = np.tan(safe)
    a = np.where(small, 1.0 - theta * theta / 12.0, safe / tan_half)
    if not derivative:
        return a, half, None
    sin_half = np.sin(safe)
    # d/dtheta [ (t/2) cot(t/2) ] = cot(t/2)/2 - (t/4) csc^2(t/2)
    da = np.where(small, -theta / 6.0, 0.5 / tan_half - 0.5 * safe / (sin_half * sin_half))
    return a, half, da


def _log(tx: NDArray, ty: NDArray, th: NDArray, jac: bool) -> tuple[NDArray, NDArray | None]:
    """``Log`` of error poses and its Jacobian ``d log / d (tx, ty, th)`` as ``(3, 3, m)``."""
    a, b, da = _log_factors(th, jac)
    err = np.empty((3,) + th.shape)
    err[0] = a * tx + b * ty
    err[1] = a * ty - b * tx
    err[2] = th
    if not jac:
        return err, None
    d = np.zeros((3, 3) + th.shape)
    d[0, 0] = a
    d[0, 1] = b
    d[0, 2] = da * tx + 0.5 * ty
    d[1, 0] = -b
    d[1, 1] = a
    d[1, 2] = da * ty - 0.5 * tx
    d[2, 2] = 1.0
    return err, d


def between_linearize(
    xi: NDArray, xj: NDArray, z: NDArray, jacobians: bool = True
) -> tuple[NDArray, NDArray | None, NDArray | None]:
    """Errors ``(3, m)`` and Jacobians ``A = de/dx_i``, ``B = de/dx_j`` (``(3, 3, m)`` each).

    ``xi``, ``xj``, ``z`` are ``(3, m)`` component rows.
    """
    ci, si = np.cos(xi[2]), np.sin(xi[2])
    cz, sz = np.cos(z[2]), np.sin(z[2])
    dx = xj[0] - xi[0]
    dy = xj[1] - xi[1]
    # c, s of theta_i + theta_z: R_z^T R_i^T = [[c, s], [-s, c]]
    c = ci * cz - si * sz
    s = si * cz + ci * sz
    # E = z^-1 x_i^-1 x_j: t = R_z^T (R_i^T (x_j - x_i) - t_z)
    tzx = cz * z[0] + sz * z[1]
    tzy = -sz * z[0] + cz * z[1]
    tx = c * dx + s * dy - tzx
    ty = -s * dx + c * dy - tzy
    th = wrap_angle(xj[2] - xi[2] - z[2])
    err, d = _log(tx, ty, th, jacobians)
    if not jacobians:
        return err, None, None
    # B = d . Js with Js = [[c, s, 0], [-s, c, 0], [0, 0, 1]]
    b_jac = np.empty_like(d)
    for r in range(3):
        b_jac[r, 0] = d[r, 0] * c - d[r, 1] * s
        b_jac[r, 1] = d[r, 0] * s + d[r, 1] * c
        b_jac[r, 2] = d[r, 2]
    # A = d . Jsi with Jsi = -Js except column 2: (-s dx + c dy, -c dx - s dy, -1)
    k0 = -s * dx + c * dy
    k1 = -c * dx - s * dy
    a_jac = np.empty_like(d)
    a_jac[:, :2] = -b_jac[:, :2]
    a_jac[:, 2] = d[:, 0] * k0 + d[:, 1] * k1 - d[:, 2]
    return err, a_jac, b_jac


def prior_linearize(
    x: NDArray, z: NDArray, jacobians: bool = True
) -> tuple[NDArray, NDArray | None]:
    """Errors ``Log(z^-1 x)`` ``(3, m)`` of unary priors and Jacobians ``(3, 3, m)``."""
    cz, sz = np.cos(z[2]), np.sin(z[2])
    ux, uy = x[0] - z[0], x[1] - z[1]
    tx = cz * ux + sz * uy
    ty = -sz * ux + cz * uy
    th = wrap_angle(x[2] - z[2])
    err, d = _log(tx, ty, th, jacobians)
    if not jacobians:
        return err, None
    p_jac = np.empty_like(d)
    for r in range(3):
        p_jac[r, 0] = d[r, 0] * cz - d[r, 1] * sz
        p_jac[r, 1] = d[r, 0] * sz + d[r, 1] * cz
        p_jac[r, 2] = d[r, 2]
    return err, p_jac


def chi2(err: NDArray, info: NDArray) -> NDArray:
    """``r^T Omega r`` per constraint for errors ``(3, m)`` and information ``(3, 3, m)``."""
    return np.einsum("am,abm,bm->m", err, info, err)
