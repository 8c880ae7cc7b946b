"""Take-off and landing maps of running (eqs. 8-10) and the rigid-ground impact.

Reduced maps act on the zero-dynamics coordinates of :mod:`hzd_pin.zero_dynamics`, each
with its Jacobian (the ``D Delta`` of the saltation matrices):

* compliant take-off (eq. 8): continuous state, ``z_f = diag(1, 1, 1, 1/m, 1/m, 1) z_s``;
* compliant landing (eqs. 9-10): continuous state; the origin moves to the landing foot's
  touchdown point (``x+ = x- - x_swing``) and the legs swap roles (the relabelling R is
  implicit in the role-based coordinates); velocities -> momenta;
* rigid take-off: the 2-D state ``(xi, L)`` lifted to the flight coordinates;
* rigid landing: the inelastic impact of the landing foot conserves the angular momentum
  about the impact point, so ``(xi+, L+)`` follow from the pre-impact flight state
  directly: ``xi+ = x_CM - x_foot``, ``L+ = sigma_CM + m ((r_CM - r_foot) x v_CM)_y``.

:func:`inelastic_impact` is the 7-DoF impact itself (post-impact foot velocity zero), used
for full-order trajectories and simulation; :func:`relabel` is eq. (10) on Pinocchio states.
"""

from __future__ import annotations

import numpy as np

from .posture import OMEGA, rotation
from .robot import FiveLinkRobot
from .zero_dynamics import CompliantStance, Flight, RigidStance

__all__ = ["compliant_takeoff", "compliant_landing", "rigid_takeoff", "rigid_landing",
           "inelastic_impact", "relabel"]


def compliant_takeoff(ssp: CompliantStance, z_s):
    """``(z_f+, D)`` of eq. (8): same configuration and velocities, momenta -> velocities."""
    D = np.diag([1.0, 1.0, 1.0, 1.0 / ssp.mass, 1.0 / ssp.mass, 1.0])
    return D @ np.asarray(z_s, float), D


def _swing_foot(flight: Flight, z_f):
    """Swing foot relative to the CoM, d = R(theta) rho_sw (2,), and its Jacobian (2, 6)."""
    P = flight.posture(flight.constraint.phase(z_f[0]))
    R = rotation(z_f[2])
    J = np.zeros((2, 6))
    J[:, 0] = R @ P.drho_swing / flight.constraint.span
    J[:, 2] = R @ OMEGA @ P.rho_swing
    return R @ P.rho_swing, J


def compliant_landing(flight: Flight, z_f):
    """``(z_s+, D, step_length)`` of eqs. (9)-(10) on compliant ground."""
    z_f = np.asarray(z_f, float)
    d, Jd = _swing_foot(flight, z_f)
    m = flight.mass
    z_s = z_f.copy()
    z_s[0] = -d[0]  # x_CM - x_swing
    z_s[3:5] *= m
    D = np.diag([0.0, 1.0, 1.0, m, m, 1.0])
    D[0] = -Jd[0]
    return z_s, D, float(z_f[0] + d[0])


def rigid_takeoff(ssp: RigidStance, z_s):
    """``(z_f+, D)``: the 2-D stance state lifted to flight coordinates, D (6, 2) closed form."""
    return ssp.flight_state(z_s, with_jacobian=True)


def rigid_landing(flight: Flight, z_f):
    """``(z_s+ = [xi, L], D (2, 6), step_length)`` across the inelastic impact."""
    z_f = np.asarray(z_f, float)
    d, Jd = _swing_foot(flight, z_f)
    m = flight.mass
    xd, zd, sigma = z_f[3], z_f[4], z_f[5]
    # r_CM - r_foot = -d
    xi = -d[0]
    L = sigma + m * (-d[1] * xd + d[0] * zd)
    D = np.zeros((2, 6))
    D[0] = -Jd[0]
    D[1] = m * (-Jd[1] * xd + Jd[0] * zd)
    D[1, 3] += -m * d[1]
    D[1, 4] += m * d[0]
    D[1, 5] += 1.0
    return np.array([xi, L]), D, float(z_f[0] + d[0])


def inelastic_impact(robot: FiveLinkRobot, q, v, foot: str):
    """Post-impact velocity and impulse of a plastic impact of ``foot`` (7-DoF model).

    ``M (v+ - v-) = J^T Lambda`` with ``J v+ = 0``: ``v+ = v- - M^-1 J^T (J M^-1 J^T)^-1 J v-``.

    Returns
    -------
    v_plus : (7,)
    impulse : (2,) world-axes impulse on the foot, N s.
    """
    q, v = np.asarray(q, float), np.asarray(v, float)
    M = robot.mass_matrix(q)
    J = robot.foot_jacobian(q, foot)
    MinvJt = np.linalg.solve(M, J.T)
    impulse = -np.linalg.solve(J @ MinvJt, J @ v)
    return v + MinvJt @ impulse, impulse


def relabel(robot: FiveLinkRobot, q, v=None):
    """Eq. (10) on Pinocchio states: swap the two legs' joint angles (and rates)."""
    i1, i2 = robot.qb_index(1), robot.qb_index(2)  # [H1, H2, K1, K2] and [H2, H1, K2, K1]
    s1, s2 = robot.qb_sign(1), robot.qb_sign(2)
    q2 = np.array(q, float)
    q2[i1] = s1 * (s2 * np.asarray(q, float)[i2])
    if v is None:
        return q2
    v2 = np.array(v, float)
    v2[i1] = s1 * (s2 * np.asarray(v, float)[i2])
    return q2, v2
