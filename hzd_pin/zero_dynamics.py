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

import math
from typing import NamedTuple

import numpy as np

from .ground import CompliantGround, ExponentialNormal, HertzNormal, SilvaNormal
from .posture import OMEGA, PITCH_TERMS, STANCE_TERMS, SWING_TERMS, Posture, PostureMap, PostureTable, rotation
from .robot import GRAVITY, FiveLinkRobot
from .virtual_constraints import VirtualConstraint

__all__ = ["CompliantStance", "Flight", "ContactState", "FullState", "TAKEOFF_GUARDS"]


class ContactState(NamedTuple):
    """Stance-foot quantities at one SSP state (world axes; x from the touchdown point)."""

    s: float  # phase
    theta_dot: float  # rad/s
    d: tuple  # (2,) r_foot - r_CM, m
    d_dot: tuple  # (2,) its rate, m/s
    deformation: tuple  # (4,) [dx, dz, dx_dot, dz_dot] of GAIT_FORMAT.md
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

    def __init__(self, robot: FiveLinkRobot, constraint: VirtualConstraint, stance: int = 1, tabulate: bool = True):
        self.robot = robot
        self.constraint = constraint
        self.stance = stance
        self.mass = robot.mass
        self.exact_posture = PostureMap(robot, constraint, stance)
        # the integrators evaluate the Chebyshev table; the full-order lift uses the exact map
        self.posture = PostureTable(self.exact_posture) if tabulate else self.exact_posture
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

    def __init__(self, robot: FiveLinkRobot, constraint: VirtualConstraint, ground: CompliantGround,
                 stance: int = 1, tabulate: bool = True):
        super().__init__(robot, constraint, stance, tabulate)
        if not isinstance(ground, CompliantGround):
            raise TypeError("CompliantStance needs a CompliantGround")
        self.ground = ground
        self._guard = TAKEOFF_GUARDS[type(ground.normal)]
        self._last = (None, None)  # (z bytes, ContactState): the integrator's events re-ask for the same z

    # ------------------------------------------------------------------ state
    def contact(self, z, exact: bool = False) -> ContactState:
        """Stance-foot kinematics and ground force at z (``exact``: no posture table).

        Written in scalar arithmetic: this is the integrators' inner loop.
        """
        key = z.tobytes() if isinstance(z, np.ndarray) else None
        if not exact and key is not None and key == self._last[0]:
            return self._last[1]
        x, zc, theta, px, pz, sigma = np.asarray(z, dtype=float).tolist()
        m, span = self.mass, self.constraint.span
        phase = (x - self.constraint.xi_start) / span
        rx, rz, drx, drz, inertia, beta = (self.exact_posture if exact else self.posture).terms(phase, STANCE_TERMS)
        s_dot = px / (m * span)
        theta_dot = (sigma - beta * s_dot) / inertia
        c, s = math.cos(theta), math.sin(theta)
        d = (c * rx + s * rz, -s * rx + c * rz)  # R(theta) rho
        e0, e1 = rz * theta_dot + drx * s_dot, -rx * theta_dot + drz * s_dot  # Omega rho thetadot + rho' sdot
        d_dot = (c * e0 + s * e1, -s * e0 + c * e1)
        deformation = (x + d[0], -(zc + d[1]), px / m + d_dot[0], -(pz / m + d_dot[1]))
        force, dforce = self.ground.contact_force(*deformation)
        out = ContactState(phase, theta_dot, d, d_dot, deformation, force, dforce)
        if not exact and key is not None:
            self._last = (key, out)
        return out

    def __call__(self, t, z) -> np.ndarray:
        c = self.contact(z)
        fx, fz = c.force
        m = self.mass
        return np.array([z[3] / m, z[4] / m, c.theta_dot, fx, fz - m * GRAVITY, c.d[1] * fx - c.d[0] * fz])

    def _partials(self, z, c: ContactState):
        """d(thetadot)/dz (6,), dd/dz (2, 6), ddeformation/dz (4, 6)."""
        x, zc, theta, px, pz, sigma = z
        m, span = self.mass, self.constraint.span
        P = self.posture(c.s)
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
    def com_height(self, z) -> float:
        return float(z[1])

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
        c = self.contact(z, exact=True)
        m = self.mass
        xd, zd = z[3] / m, z[4] / m
        P = self.exact_posture(c.s)
        q, v = self._lift(z[0], z[1], z[2], xd, zd, c.theta_dot, P)
        return self._full_order(q, v, P, xd, c.force[0] / m, c.force)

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
        x, zc, theta, xd, zd, sigma = np.asarray(z, dtype=float).tolist()
        inertia, beta = self.posture.terms(self.constraint.phase(x), PITCH_TERMS)
        theta_dot = (sigma - beta * xd / self.constraint.span) / inertia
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

    def com_height(self, z) -> float:
        return float(z[1])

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
        x, zc, theta = np.asarray(z[:3], dtype=float).tolist()
        rx, rz = self.posture.terms(self.constraint.phase(x), SWING_TERMS)
        return zc - math.sin(theta) * rx + math.cos(theta) * rz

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
        P = self.exact_posture(self.constraint.phase(z[0]))
        theta_dot = self._theta_dot(P, z[5], z[3] / self.constraint.span)
        q, v = self._lift(z[0], z[1], z[2], z[3], z[4], theta_dot, P)
        return self._full_order(q, v, P, z[3], 0.0, None)


class RigidStance(_Phase):
    """Rigid-ground single-support zero dynamics, z = [xi, L] (one degree of underactuation).

    The stance foot is pinned at the origin.  ``xi = x_CM - x_foot`` (m) and ``L`` the
    angular momentum about the stance foot (kg m^2/s, about +y), so that ``Ldot = m g xi``
    (gravity is the only external moment about the pinned foot) -- the rigid-ground HZD of
    Westervelt et al. [53, Sect. 9] with the CoM position as the phase variable.

    The configuration follows from the constraint and the CoM definition: with the posture
    ``rho(s(xi)) = A (cos phi, sin phi)`` (foot relative to CoM at zero pitch), the foot at
    the origin requires ``A cos(theta - phi) = -xi``; the branch with the CoM above the
    foot is ``theta = phi + arccos(-xi / A)``, and then ``z_CM = sqrt(A^2 - xi^2)`` -- a
    closed form, so no iterative solve can fail.  All velocities are proportional to
    ``xidot``, and ``L = kappa(xi) xidot``.
    """

    dim = 2

    def geometry(self, xi: float, exact: bool = False):
        """``(theta, z_CM, dtheta/dxi, dz_CM/dxi, inertia, beta)`` of the posture at xi."""
        span = self.constraint.span
        rx, rz, drx, drz, inertia, beta = (self.exact_posture if exact else self.posture).terms(
            (xi - self.constraint.xi_start) / span, STANCE_TERMS)
        A2 = rx * rx + rz * rz
        if xi * xi >= A2:
            raise ValueError(f"xi = {xi:.4g} m is beyond the leg's reach {math.sqrt(A2):.4g} m")
        A = math.sqrt(A2)
        phi = math.atan2(rz, rx)
        theta = phi + math.acos(-xi / A)
        zc = math.sqrt(A2 - xi * xi)
        dA = (rx * drx + rz * drz) / (A * span)
        dphi = (rx * drz - rz * drx) / (A2 * span)
        dtheta = dphi + (1.0 / A - xi * dA / A2) / math.sqrt(1.0 - xi * xi / A2)
        dz = (A * dA - xi) / zc
        return theta, zc, dtheta, dz, inertia, beta

    def kappa(self, xi: float, exact: bool = False) -> float:
        """``L = kappa(xi) xidot`` (kg m^2 / m ... i.e. kg m)."""
        theta, zc, dtheta, dz, inertia, beta = self.geometry(xi, exact)
        return inertia * dtheta + beta / self.constraint.span + self.mass * (zc - xi * dz)

    def com_height(self, z) -> float:
        """CoM height above the pinned foot, m (0 when the posture cannot reach xi)."""
        xi = float(z[0])
        rx, rz = self.posture.terms(self.constraint.phase(xi), STANCE_TERMS[:2])
        return math.sqrt(max(rx * rx + rz * rz - xi * xi, 0.0))

    def _dkappa(self, xi: float) -> float:
        h = RIGID_FD_STEP
        return (self.kappa(xi + h) - self.kappa(xi - h)) / (2 * h)

    def __call__(self, t, z) -> np.ndarray:
        xi, L = float(z[0]), float(z[1])
        return np.array([L / self.kappa(xi), self.mass * GRAVITY * xi])

    def jacobian(self, t, z) -> np.ndarray:
        """df/dz, (2, 2); dkappa/dxi by central differences of the closed-form kappa."""
        xi, L = float(z[0]), float(z[1])
        k = self.kappa(xi)
        return np.array([[-L * self._dkappa(xi) / k**2, 1.0 / k], [self.mass * GRAVITY, 0.0]])

    def accelerations(self, z):
        """``(xidot, xiddot, zdot, zddot)`` of the CoM on the manifold, m/s and m/s^2."""
        xi, L = float(z[0]), float(z[1])
        k, dk = self.kappa(xi), self._dkappa(xi)
        xid = L / k
        xidd = (self.mass * GRAVITY * xi - dk * xid * xid) / k
        h = RIGID_FD_STEP
        dz = self.geometry(xi)[3]
        ddz = (self.geometry(xi + h)[3] - self.geometry(xi - h)[3]) / (2 * h)
        return xid, xidd, dz * xid, ddz * xid * xid + dz * xidd

    def contact_force(self, z) -> np.ndarray:
        """Ground reaction on the pinned foot, ``F = m (r_CM'' + g e_z)``, (2,), N."""
        _, xidd, _, zdd = self.accelerations(z)
        return self.mass * np.array([xidd, zdd + GRAVITY])

    def takeoff_guard(self, z) -> float:
        """F_1z (N): zero at take-off (eq. 8), positive in contact."""
        return float(self.contact_force(z)[1])

    def takeoff_guard_gradient(self, z) -> np.ndarray:
        """d F_z / dz, (2,), by central differences of the smooth guard."""
        z = np.asarray(z, dtype=float)
        out = np.zeros(2)
        for i, h in enumerate((RIGID_FD_STEP, RIGID_FD_STEP * max(1.0, abs(z[1])))):
            e = np.zeros(2)
            e[i] = h
            out[i] = (self.takeoff_guard(z + e) - self.takeoff_guard(z - e)) / (2 * h)
        return out

    def flight_state(self, z) -> np.ndarray:
        """z_f = [x, z, theta, xdot, zdot, sigma_CM] of the state on the manifold (x from the foot)."""
        xi, L = float(z[0]), float(z[1])
        theta, zc, dtheta, dz, inertia, beta = self.geometry(xi)
        xid = L / self.kappa(xi)
        zd = dz * xid
        sigma = L - self.mass * (zc * xid - xi * zd)
        return np.array([xi, zc, theta, xid, zd, sigma])

    def full_state(self, z) -> FullState:
        """(q, v, a, tau, F) of the full model, stance foot pinned at the origin."""
        xi = float(z[0])
        theta, zc, dtheta, dz, inertia, beta = self.geometry(xi, exact=True)
        xid, xidd, zd, zdd = self.accelerations(z)
        P = self.exact_posture(self.constraint.phase(xi))
        q, v = self._lift(xi, zc, theta, xid, zd, dtheta * xid, P)
        return self._full_order(q, v, P, xid, xidd, self.mass * np.array([xidd, zdd + GRAVITY]))


RIGID_FD_STEP = 1e-6  # m; central differences of closed-form smooth functions of xi (error ~1e-12)
