"""Zero dynamics of the single-support and flight phases (eqs. 12-13; [53, eq. 9.18]).

On a phase's zero-dynamics manifold the four outputs vanish, ``q_b = q_r(x)``, and the
robot has the degrees of freedom its actuators cannot command.  Each class below is the
vector field ``f(t, z)`` of one phase in the paper's local coordinates, its analytic
Jacobian ``df/dz`` (for Radau and the variational equations), the guard that ends the
phase, and the lift back to the full 7-DoF state with the torques that impose the
constraints.

Coordinates (x is always the CoM's horizontal position relative to the touchdown point of
the phase's stance foot, so that the vector fields are translation invariant):

* :class:`CompliantStance`, 6-D, ``z_s = [x_CM, z_CM, theta_HAT, p_x, p_z, sigma_CM]``:
  ``p = [m xdot_CM, m zdot_CM, sigma_CM]`` are the momenta conjugate to ``(x_CM, z_CM,
  theta_HAT)`` in the paper's coordinates (``p_{z,s} = [I_3 0] M_f qdot_f``, Sect. 4.1;
  in CoM coordinates they are the centroidal momenta, see
  :meth:`hzd_pin.robot.FiveLinkRobot.paper_momenta`).  Newton-Euler about the CoM:
  ``pdot_x = F_x``, ``pdot_z = F_z - m g``, ``sigmadot = ((r_foot - r_CM) x F)_y``; the
  pitch rate follows from ``sigma = I(s) thetadot + beta(s) sdot`` (:mod:`hzd_pin.posture`).
* :class:`Flight`, 6-D, ``z_f = [x_CM, z_CM, theta_HAT, xdot_CM, zdot_CM, sigma_CM]``:
  ballistic CoM, conserved sigma_CM.

Units: m, rad, kg m/s, kg m^2/s; forces in N on the foot, world axes.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .ground import CompliantGround, ExponentialNormal, HertzNormal, SilvaNormal
from .posture import OMEGA, Posture, PostureMap, rotation
from .robot import GRAVITY, FiveLinkRobot
from .virtual_constraints import VirtualConstraint

__all__ = ["CompliantStance", "Flight", "ContactState", "FullState", "TAKEOFF_GUARDS"]


class ContactState(NamedTuple):
    """Stance-foot quantities at one SSP state (world axes; x from the touchdown point)."""

    posture: Posture
    theta_dot: float  # rad/s
    d: np.ndarray  # (2,) r_foot - r_CM, m
    d_dot: np.ndarray  # (2,) its rate, m/s
    deformation: np.ndarray  # (4,) [dx, dz, dx_dot, dz_dot] of GAIT_FORMAT.md
    force: np.ndarray  # (2,) [F_x, F_z], N
    dforce: np.ndarray  # (2, 4) d force / d deformation


class FullState(NamedTuple):
    """The full-order quantities at one instant (Pinocchio coordinates)."""

    q: np.ndarray  # (7,)
    v: np.ndarray  # (7,)
    a: np.ndarray  # (7,)
    tau: np.ndarray  # (4,) actuator torques, paper q_b order, N m
    force: np.ndarray  # (2,) ground force on the stance foot, N


def _penetration_guard(deformation, law) -> float:
    """F_z = 0 exactly when the penetration is 0 (laws positive for every dz > 0)."""
    return deformation[1]


def _force_guard(deformation, law) -> float:
    """F_z itself (a law that can pull reaches F_z = 0 while still in the ground)."""
    return float(law(deformation[1], deformation[3]))


# take-off guard per normal law (eq. 8: take-off when F_1z = 0)
TAKEOFF_GUARDS = {ExponentialNormal: _penetration_guard, HertzNormal: _penetration_guard, SilvaNormal: _force_guard}


class _Phase:
    """Shared by both phases: posture map, pitch rate and lift to the full state."""

    dim = 6

    def __init__(self, robot: FiveLinkRobot, constraint: VirtualConstraint, stance: int = 1):
        self.robot = robot
        self.constraint = constraint
        self.stance = stance
        self.mass = robot.mass
        self.posture = PostureMap(robot, constraint, stance)
        self._index = robot.qb_index(stance)
        self._sign = robot.qb_sign(stance)
        st, sw = robot.legs if stance == 1 else robot.legs[::-1]
        self.stance_foot, self.swing_foot = st.foot, sw.foot

    def _theta_dot(self, P: Posture, sigma: float, s_dot: float) -> float:
        return (sigma - P.beta * s_dot) / P.inertia

    def _theta_dot_gradient(self, P: Posture, theta_dot: float, s_dot: float):
        """d thetadot / d(x, s_dot, sigma)."""
        span = self.constraint.span
        return (
            (-P.dbeta * s_dot - theta_dot * P.dinertia) / (P.inertia * span),
            -P.beta / P.inertia,
            1.0 / P.inertia,
        )

    def _lift(self, x, zc, theta, xd, zd, theta_dot, P: Posture):
        """(q, v) of the Pinocchio model from CoM state, pitch and posture."""
        robot = self.robot
        q = P.q.copy()
        q[2] = theta
        q[:2] = np.array([x, zc]) - robot.com(q)
        v = P.dq * (xd / self.constraint.span)
        v[2] = theta_dot
        v[:2] = np.array([xd, zd]) - robot.com_jacobian(q) @ v
        return q, v

    def _full_order(self, q, v, P: Posture, xd, xdd, force) -> FullState:
        """Accelerations and torques from M a + h = B u + J^T F with q_b'' imposed.

        The unactuated rows (root x, z, pitch) give the root accelerations, the actuated
        rows the torques u.
        """
        robot = self.robot
        span = self.constraint.span
        s_dot, s_ddot = xd / span, xdd / span
        a = P.ddq * s_dot**2 + P.dq * s_ddot  # joints imposed; root rows solved below
        M = robot.mass_matrix(q)
        h = robot.nonlinear_effects(q, v)
        gen = -h.copy()
        if force is not None:
            gen += robot.foot_jacobian(q, self.stance_foot).T @ force
        u_rows = np.arange(3)
        a[u_rows] = np.linalg.solve(M[np.ix_(u_rows, u_rows)], gen[u_rows] - M[u_rows] @ a)
        tau = self._sign * (M @ a - gen)[self._index]
        return FullState(q, v, a, tau, np.zeros(2) if force is None else np.asarray(force, float))


class CompliantStance(_Phase):
    """Compliant single-support zero dynamics, z_s = [x, z, theta, p_x, p_z, sigma] (eq. 13).

    Parameters
    ----------
    robot : FiveLinkRobot
    constraint : VirtualConstraint
        The SSP virtual constraint alpha_s and its phase normalisation.
    ground : CompliantGround
        The force on the stance foot from its deformation (GAIT_FORMAT.md conventions;
        the touchdown point is x = 0).
    stance : {1, 2}
        Which physical leg is the stance leg.
    """

    def __init__(self, robot: FiveLinkRobot, constraint: VirtualConstraint, ground: CompliantGround, stance: int = 1):
        super().__init__(robot, constraint, stance)
        if not isinstance(ground, CompliantGround):
            raise TypeError("CompliantStance needs a CompliantGround")
        self.ground = ground
        self._guard = TAKEOFF_GUARDS[type(ground.normal)]

    # ------------------------------------------------------------------ state
    def contact(self, z) -> ContactState:
        x, zc, theta, px, pz, sigma = z
        m, span = self.mass, self.constraint.span
        P = self.posture(self.constraint.phase(x))
        s_dot = px / (m * span)
        theta_dot = self._theta_dot(P, sigma, s_dot)
        R = rotation(theta)
        d = R @ P.rho_stance
        d_dot = R @ (OMEGA @ P.rho_stance * theta_dot + P.drho_stance * s_dot)
        deformation = (x + d[0], -(zc + d[1]), px / m + d_dot[0], -(pz / m + d_dot[1]))
        force, dforce = self.ground.contact_force(*deformation)
        return ContactState(P, theta_dot, d, d_dot, np.array(deformation), force, dforce)

    def __call__(self, t, z) -> np.ndarray:
        c = self.contact(z)
        F = c.force
        return np.array([
            z[3] / self.mass,
            z[4] / self.mass,
            c.theta_dot,
            F[0],
            F[1] - self.mass * GRAVITY,
            c.d[1] * F[0] - c.d[0] * F[1],
        ])

    def _partials(self, z, c: ContactState):
        """d(thetadot)/dz (6,), dd/dz (2, 6), ddeformation/dz (4, 6)."""
        x, zc, theta, px, pz, sigma = z
        m, span = self.mass, self.constraint.span
        P = c.posture
        s_dot = px / (m * span)
        R = rotation(theta)
        dth_dx, dth_dsdot, dth_dsigma = self._theta_dot_gradient(P, c.theta_dot, s_dot)
        dth = np.array([dth_dx, 0.0, 0.0, dth_dsdot / (m * span), 0.0, dth_dsigma])
        Orho = OMEGA @ P.rho_stance
        e = Orho * c.theta_dot + P.drho_stance * s_dot
        # e = Omega rho thetadot + rho' sdot, in the body frame; d_dot = R e
        de = np.outer(Orho, dth)
        de[:, 0] += (OMEGA @ P.drho_stance * c.theta_dot + P.ddrho_stance * s_dot) / span
        de[:, 3] += P.drho_stance / (m * span)
        dd = np.zeros((2, 6))
        dd[:, 0] = R @ P.drho_stance / span
        dd[:, 2] = R @ Orho
        dd_dot = R @ de
        dd_dot[:, 2] += R @ (OMEGA @ e)
        ddef = np.zeros((4, 6))
        ddef[0] = dd[0]
        ddef[0, 0] += 1.0
        ddef[1] = -dd[1]
        ddef[1, 1] -= 1.0
        ddef[2] = dd_dot[0]
        ddef[2, 3] += 1.0 / m
        ddef[3] = -dd_dot[1]
        ddef[3, 4] -= 1.0 / m
        return dth, dd, ddef

    def jacobian(self, t, z) -> np.ndarray:
        """Analytic df/dz, (6, 6)."""
        c = self.contact(z)
        dth, dd, ddef = self._partials(z, c)
        dF = c.dforce @ ddef
        F, d = c.force, c.d
        J = np.zeros((6, 6))
        J[0, 3] = J[1, 4] = 1.0 / self.mass
        J[2] = dth
        J[3] = dF[0]
        J[4] = dF[1]
        J[5] = dd[1] * F[0] + d[1] * dF[0] - dd[0] * F[1] - d[0] * dF[1]
        return J

    # ----------------------------------------------------------------- guard
    def takeoff_guard(self, z) -> float:
        """Zero at take-off (eq. 8, F_1z = 0), positive in contact."""
        return self._guard(self.contact(z).deformation, self.ground.normal)

    def takeoff_guard_gradient(self, z) -> np.ndarray:
        """d(guard)/dz, (6,)."""
        c = self.contact(z)
        _, _, ddef = self._partials(z, c)
        if self._guard is _penetration_guard:
            return ddef[1]
        dFz = np.asarray(self.ground.normal.partials(c.deformation[1], c.deformation[3]), dtype=float)
        return dFz[0] * ddef[1] + dFz[1] * ddef[3]

    # ------------------------------------------------------------ full order
    def full_state(self, z) -> FullState:
        """(q, v, a, tau, F) of the full model at z (stance touchdown point at x = 0)."""
        c = self.contact(z)
        m = self.mass
        xd, zd = z[3] / m, z[4] / m
        q, v = self._lift(z[0], z[1], z[2], xd, zd, c.theta_dot, c.posture)
        return self._full_order(q, v, c.posture, xd, c.force[0] / m, c.force)

    @staticmethod
    def from_flight(z_flight, mass: float) -> np.ndarray:
        """z_s from flight coordinates (velocities -> momenta)."""
        z = np.array(z_flight, dtype=float)
        z[3:5] *= mass
        return z


class Flight(_Phase):
    """Flight zero dynamics, z_f = [x, z, theta, xdot, zdot, sigma] ([53, eq. 9.18]).

    ``x`` is measured from the touchdown point of the leg that just took off (the
    phase's ``stance`` leg); the phase ends when the swing foot reaches z = 0.
    """

    def __call__(self, t, z) -> np.ndarray:
        x, zc, theta, xd, zd, sigma = z
        P = self.posture(self.constraint.phase(x))
        theta_dot = self._theta_dot(P, sigma, xd / self.constraint.span)
        return np.array([xd, zd, theta_dot, 0.0, -GRAVITY, 0.0])

    def jacobian(self, t, z) -> np.ndarray:
        """Analytic df/dz, (6, 6)."""
        x, zc, theta, xd, zd, sigma = z
        span = self.constraint.span
        P = self.posture(self.constraint.phase(x))
        s_dot = xd / span
        theta_dot = self._theta_dot(P, sigma, s_dot)
        dth_dx, dth_dsdot, dth_dsigma = self._theta_dot_gradient(P, theta_dot, s_dot)
        J = np.zeros((6, 6))
        J[0, 3] = J[1, 4] = 1.0
        J[2, 0], J[2, 3], J[2, 5] = dth_dx, dth_dsdot / span, dth_dsigma
        return J

    def theta_dot(self, z) -> float:
        P = self.posture(self.constraint.phase(z[0]))
        return self._theta_dot(P, z[5], z[3] / self.constraint.span)

    def foot_positions(self, z):
        """World (x, z) of the stance (trailing) and swing (leading) feet, each (2,)."""
        P = self.posture(self.constraint.phase(z[0]))
        R = rotation(z[2])
        com = np.array([z[0], z[1]])
        return com + R @ P.rho_stance, com + R @ P.rho_swing

    def landing_guard(self, z) -> float:
        """Height of the swing foot, m: zero at landing (eq. 9, z_2 = 0)."""
        return float(self.foot_positions(z)[1][1])

    def landing_guard_gradient(self, z) -> np.ndarray:
        """d(swing foot height)/dz, (6,)."""
        P = self.posture(self.constraint.phase(z[0]))
        R = rotation(z[2])
        g = np.zeros(6)
        g[0] = (R @ P.drho_swing)[1] / self.constraint.span
        g[1] = 1.0
        g[2] = (R @ OMEGA @ P.rho_swing)[1]
        return g

    def swing_foot_x_gradient(self, z) -> np.ndarray:
        """d(swing foot x)/dz, (6,): the landing map's shift of the origin."""
        P = self.posture(self.constraint.phase(z[0]))
        R = rotation(z[2])
        g = np.zeros(6)
        g[0] = 1.0 + (R @ P.drho_swing)[0] / self.constraint.span
        g[2] = (R @ OMEGA @ P.rho_swing)[0]
        return g

    def full_state(self, z) -> FullState:
        """(q, v, a, tau, F = 0) of the full model at z."""
        P = self.posture(self.constraint.phase(z[0]))
        theta_dot = self._theta_dot(P, z[5], z[3] / self.constraint.span)
        q, v = self._lift(z[0], z[1], z[2], z[3], z[4], theta_dot, P)
        return self._full_order(q, v, P, z[3], 0.0, None)
