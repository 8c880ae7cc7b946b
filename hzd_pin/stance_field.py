"""The compliant single-support field of eq. (13) and its Jacobian, compiled (numba).

The integrators spend their time in one function: ``f(z)`` of the compliant stance (and ``df/dz``
with the variational equations), called some 600 times per stance segment.  Written in Python
scalars it cost ~17 us per call (``PostureTable.terms`` a third of it), as much as LSODA's own work;
here it is one compiled function of the state, the posture table's Chebyshev coefficients and a
vector of parameters (the phase normalisation, the mass and the ground laws), ~1 us per call from
Python.  :class:`hzd_pin.zero_dynamics.CompliantStance` calls it; its other methods (the contact
state, guards, the full-order lift) stay in Python and numpy.

One implementation of the field's arithmetic: :func:`field_from_terms` takes the posture terms
(JACOBIAN_TERMS of :mod:`hzd_pin.posture`) however they were obtained -- from the table inside this
kernel (:func:`table_field`), or from the exact posture map where the phase leaves the table
(the caller passes them in).  The ground laws are the same source as their Python ``scalar``
methods (:func:`hzd_pin.ground.exponential_normal_scalar` etc., compiled here).

Parameter vector (:func:`parameters`)::

    [center, half, xi_start, span, mass, gravity, normal law code, n0, n1, n2, K_x, c_x]

``half = 0`` means no table (an exact posture map): :func:`table_field` then returns False.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import ground as _ground
from .chebyshev import series_point

__all__ = ["parameters", "table_field", "table_variational", "field_from_terms", "variational_from_terms",
           "NORMAL_LAW_CODES"]

# the normal laws' codes in the parameter vector and how their parameters are packed (n0, n1, n2)
NORMAL_LAW_CODES = {_ground.SilvaNormal: 0, _ground.ExponentialNormal: 1, _ground.HertzNormal: 2}

_silva_normal = njit(cache=True)(_ground.silva_normal_scalar)
_exponential_normal = njit(cache=True)(_ground.exponential_normal_scalar)
_hertz_normal = njit(cache=True)(_ground.hertz_normal_scalar)
_silva_tangential = njit(cache=True)(_ground.silva_tangential_scalar)


def parameters(table, constraint, mass: float, ground, gravity: float) -> np.ndarray:
    """The kernel's parameter vector for one stance: ``table`` a PostureTable (None: the exact
    map), the phase normalisation ``constraint``, the mass and the ground (its laws must be
    registered ones: TypeError otherwise)."""
    normal, tangential = ground.normal, ground.tangential
    code = NORMAL_LAW_CODES.get(type(normal))
    if code is None or type(tangential) is not _ground.SilvaTangential:
        raise TypeError(f"the compiled stance field has no law {type(normal).__name__} / {type(tangential).__name__}")
    packed = {0: lambda: (normal.K, normal.damping_coefficient, 0.0), 1: lambda: (normal.K, normal.eta, normal.nu),
              2: lambda: (normal.K, normal.nu, 0.0)}[code]()
    center, half = (table._center, table._half) if table is not None else (0.0, 0.0)
    return np.array([center, half, constraint.xi_start, constraint.span, mass, gravity, float(code), *packed,
                     tangential.K, tangential.damping_coefficient])


@njit(cache=True)
def _ground_partials(P, dx, dz, dx_dot, dz_dot):
    """``(Fx, Fz, dFx/d dx, dFx/d dz, dFx/d dx_dot, dFz/d dz, dFz/d dz_dot)`` of the packed laws."""
    code = P[6]
    if code == 0.0:
        fz, fz_dz, fz_dzd = _silva_normal(P[7], P[8], dz, dz_dot)
    elif code == 1.0:
        fz, fz_dz, fz_dzd = _exponential_normal(P[7], P[8], P[9], dz, dz_dot)
    else:
        fz, fz_dz, fz_dzd = _hertz_normal(P[7], P[8], dz, dz_dot)
    fx, fx_dx, fx_dz, fx_dxd = _silva_tangential(P[10], P[11], dx, dz, dx_dot)
    return fx, fz, fx_dx, fx_dz, fx_dxd, fz_dz, fz_dzd


@njit(cache=True)
def field_from_terms(z, T, P, f, J, D, jacobian):
    """Eq. (13) at the state ``z`` = (x, z, theta, p_x, p_z, sigma) into ``f`` (6,), and with
    ``jacobian`` df/dz into ``J`` (6, 6) and d[dx, dz, dx_dot, dz_dot]/dz into ``D`` (4, 6): the chain
    rule through the posture's s-derivatives ``T`` (JACOBIAN_TERMS: rho, rho', rho'', I, I',
    beta, beta') and the planar rotation."""
    x, zc, theta, px, pz, sigma = z[0], z[1], z[2], z[3], z[4], z[5]
    m, span = P[4], P[3]
    rx, rz, drx, drz, ddrx, ddrz, inertia, dinertia, beta, dbeta = T[0], T[1], T[2], T[3], T[4], T[5], T[6], T[7], T[8], T[9]
    s_dot = px / (m * span)
    th = (sigma - beta * s_dot) / inertia
    c, sn = math.cos(theta), math.sin(theta)
    e0, e1 = rz * th + drx * s_dot, -rx * th + drz * s_dot  # Omega rho thetadot + rho' sdot (body frame)
    d0, d1 = c * rx + sn * rz, -sn * rx + c * rz  # d = R(theta) rho
    dd0, dd1 = c * e0 + sn * e1, -sn * e0 + c * e1  # d_dot
    fx, fz, a0, a1, a2, b1, b3 = _ground_partials(P, x + d0, -(zc + d1), px / m + dd0, -(pz / m + dd1))
    f[0], f[1], f[2] = px / m, pz / m, th
    f[3], f[4], f[5] = fx, fz - m * P[5], d1 * fx - d0 * fz  # sigma_dot = d1 F_x - d0 F_z
    if not jacobian:
        return
    th_x = (-dbeta * s_dot - th * dinertia) / (inertia * span)
    th_px = -beta / (inertia * m * span)
    th_sig = 1.0 / inertia
    # body-frame derivatives of e, then rotated
    ex_x = rz * th_x + (drz * th + ddrx * s_dot) / span
    ez_x = -rx * th_x + (-drx * th + ddrz * s_dot) / span
    ex_p, ez_p = rz * th_px + drx / (m * span), -rx * th_px + drz / (m * span)
    ex_s, ez_s = rz * th_sig, -rx * th_sig
    r0, r1 = drx / span, drz / span
    d0_x, d1_x = c * r0 + sn * r1, -sn * r0 + c * r1  # d(d)/dx
    d0_t, d1_t = c * rz - sn * rx, -sn * rz - c * rx  # d(d)/dtheta = R Omega rho
    v0_x, v1_x = c * ex_x + sn * ez_x, -sn * ex_x + c * ez_x  # d(d_dot)/(x, theta, p_x, sigma)
    v0_t, v1_t = c * e1 - sn * e0, -sn * e1 - c * e0  # R Omega e
    v0_p, v1_p = c * ex_p + sn * ez_p, -sn * ex_p + c * ez_p
    v0_s, v1_s = c * ex_s + sn * ez_s, -sn * ex_s + c * ez_s
    # D = d(deformation)/dz on its nonzero entries
    D[:] = 0.0
    D[0, 0], D[0, 2] = 1.0 + d0_x, d0_t
    D[1, 0], D[1, 1], D[1, 2] = -d1_x, -1.0, -d1_t
    D[2, 0], D[2, 2], D[2, 3], D[2, 5] = v0_x, v0_t, 1.0 / m + v0_p, v0_s
    D[3, 0], D[3, 2], D[3, 3], D[3, 4], D[3, 5] = -v1_x, -v1_t, -v1_p, -1.0 / m, -v1_s
    # dF = G D with G = [[a0, a1, a2, 0], [0, b1, 0, b3]]
    J[:] = 0.0
    J[0, 3] = 1.0 / m
    J[1, 4] = 1.0 / m
    J[2, 0], J[2, 3], J[2, 5] = th_x, th_px, th_sig
    for j in range(6):
        J[3, j] = a0 * D[0, j] + a1 * D[1, j] + a2 * D[2, j]
        J[4, j] = b1 * D[1, j] + b3 * D[3, j]
        J[5, j] = d1 * J[3, j] - d0 * J[4, j]
    J[5, 0] += d1_x * fx - d0_x * fz
    J[5, 2] += d1_t * fx - d0_t * fz


@njit(cache=True)
def _table_terms(z, C, P, T):
    """The posture terms at the state's phase from the table's Chebyshev coefficients ``C``
    (10, nodes) into ``T``; False outside the table's domain (or with no table)."""
    half = P[1]
    if not half > 0.0:
        return False
    u = ((z[0] - P[2]) / P[3] - P[0]) / half
    if not -1.0 <= u <= 1.0:
        return False
    series_point(C, u, T)
    return True


@njit(cache=True)
def table_field(z, C, P, f, J, D, jacobian):
    """:func:`field_from_terms` with the terms from the table; False (nothing written) where the
    phase is outside the table's domain."""
    T = np.empty(C.shape[0])
    if not _table_terms(z, C, P, T):
        return False
    field_from_terms(z, T, P, f, J, D, jacobian)
    return True


@njit(cache=True)
def variational_from_terms(y, T, P, out):
    """The variational system's right-hand side ``[f(z), (df/dz) Phi]`` (42,) at ``y = [z, Phi]``
    (Phi row-major) into ``out``, from the posture terms ``T`` as :func:`field_from_terms`."""
    f, J, D = np.empty(6), np.empty((6, 6)), np.empty((4, 6))
    field_from_terms(y, T, P, f, J, D, True)
    out[:6] = f
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc += J[i, k] * y[6 + 6 * k + j]
            out[6 + 6 * i + j] = acc


@njit(cache=True)
def table_variational(y, C, P, out):
    """:func:`variational_from_terms` with the terms from the table; False (nothing written)
    outside the table's domain."""
    T = np.empty(C.shape[0])
    if not _table_terms(y, C, P, T):
        return False
    variational_from_terms(y, T, P, out)
    return True
