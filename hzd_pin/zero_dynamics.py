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

import functools
import math
from typing import NamedTuple

import numpy as np

from . import stance_field
from .chebyshev import series_at
from .ground import CompliantGround, ExponentialNormal, HertzNormal, SilvaNormal
from .posture import FOOT_TERMS, JACOBIAN_TERMS, OMEGA, PITCH_TERMS, STANCE_TERMS, SWING_TERMS, Posture, PostureCache, PostureMap, PostureTable, rotation
from .robot import GRAVITY, FiveLinkRobot
from .virtual_constraints import VirtualConstraint

__all__ = ["CompliantStance", "CompliantStanceBatch", "Flight", "FlightArc", "PinnedArc", "RigidStance", "ContactState",
           "FullState", "TAKEOFF_GUARDS"]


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


POSTURE_Q_ROWS = np.arange(21)  # q(s), dq/ds, d2q/ds2 in the flattened posture (hzd_pin.posture)

# take-off guard per normal law (eq. 8: take-off when F_1z = 0)
TAKEOFF_GUARDS = {ExponentialNormal: _penetration_guard, HertzNormal: _penetration_guard, SilvaNormal: _force_guard}


def _cramer3(a, b_, c, d, e, f, g, h, i, r0, r1, r2):
    """The solution of ``[[a, b_, c], [d, e, f], [g, h, i]] x = r`` by Cramer's rule, for floats or
    arrays of systems (entry by entry)."""
    co0, co1, co2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co0 + b_ * co1 + c * co2
    return ((r0 * co0 + b_ * (f * r2 - r1 * i) + c * (r1 * h - e * r2)) / det,
            (a * (r1 * i - f * r2) + r0 * co1 + c * (d * r2 - r1 * g)) / det,
            (a * (e * r2 - r1 * h) + b_ * (r1 * g - d * r2) + r0 * co2) / det)


def _solve3(A, b) -> np.ndarray:
    """``A^-1 b`` for 3 x 3 ``A`` by Cramer's rule -- the root block of the mass matrix (SPD, well
    conditioned); 1.5 us against np.linalg.solve's 9 us for one system -- or for a stack of them
    (``A`` (N, 3, 3), ``b`` (N, 3)): the full-order lift at every quadrature node at once."""
    A, b = np.asarray(A, dtype=float), np.asarray(b, dtype=float)
    if A.ndim == 2:
        return np.array(_cramer3(*A.ravel().tolist(), *b.tolist()))
    return np.column_stack(_cramer3(*A.reshape(-1, 9).T, *b.T))


def _stance_kinematics(state, terms, m: float, span: float, cos, sin):
    """``(theta_dot, d, d_dot, deformation)`` of the stance foot at a compliant SSP state: ``d =
    r_foot - r_CM = R(theta) rho`` and its rate, the deformation ``[dx, dz, dx_dot, dz_dot]`` of
    GAIT_FORMAT.md (x from the touchdown point).  ``state`` = (x, z, theta, p_x, p_z, sigma), ``terms``
    the posture's STANCE_TERMS; written once for floats (math.cos, math.sin: the integrators' inner
    loop) and for arrays of states (np.cos, np.sin: the guard scans)."""
    x, zc, theta, px, pz, sigma = state
    rx, rz, drx, drz, inertia, beta = terms
    s_dot = px / (m * span)
    theta_dot = (sigma - beta * s_dot) / inertia
    c, s = cos(theta), sin(theta)
    d = (c * rx + s * rz, -s * rx + c * rz)  # R(theta) rho
    e0, e1 = rz * theta_dot + drx * s_dot, -rx * theta_dot + drz * s_dot  # Omega rho thetadot + rho' sdot
    d_dot = (c * e0 + s * e1, -s * e0 + c * e1)
    return theta_dot, d, d_dot, (x + d[0], -(zc + d[1]), px / m + d_dot[0], -(pz / m + d_dot[1]))


class _Phase:
    """Shared by both phases: posture map, pitch rate and lift to the full state."""

    dim = 6

    def __init__(self, robot: FiveLinkRobot, constraint: VirtualConstraint, stance: int = 1, tabulate: bool = True,
                 postures: PostureCache | None = None):
        self.robot = robot
        self.constraint = constraint
        self.stance = stance
        self.mass = robot.mass
        # the integrators evaluate the Chebyshev table; the full-order lift uses the exact map
        if postures is not None:
            self.exact_posture, self.posture = postures.get(robot, constraint, stance, tabulate)
        else:
            self.exact_posture = PostureMap(robot, constraint, stance)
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

    def _lift(self, x, zc, theta, xd, zd, theta_dot, q_s, dq_s):
        """(q, v) of the Pinocchio model from CoM state, pitch and the posture ``q(s)``, ``dq/ds``
        (root entries 0): :meth:`_lift_at` of one state."""
        Q, V = self._lift_at([x], [zc], [theta], [xd], [zd], [theta_dot], np.asarray(q_s)[None], np.asarray(dq_s)[None])
        return Q[0], V[0]

    def _lift_at(self, x, zc, theta, xd, zd, theta_dot, Q_s, DQ_s):
        """(q, v) of the Pinocchio model, each (N, 7), at N states from the CoM state, pitch and the
        posture ``q(s)``, ``dq/ds`` (N, 7; root entries 0).  The CoM and its Jacobian do not depend
        on the root's translation: both from one pass at the unshifted ``q``."""
        Q = np.array(Q_s, dtype=float)
        Q[:, 2] = theta
        V = np.asarray(DQ_s, dtype=float) * (np.asarray(xd, dtype=float) / self.constraint.span)[:, None]
        V[:, 2] = theta_dot
        com, com_jacobian = self.robot.com_and_jacobian_at(Q)
        rate = np.einsum("nij,nj->ni", com_jacobian, V)  # V[:, :2] is still 0: the CoM rate of the joints and the pitch
        Q[:, 0], Q[:, 1] = np.asarray(x, dtype=float) - com[:, 0], np.asarray(zc, dtype=float) - com[:, 1]
        V[:, 0], V[:, 1] = np.asarray(xd, dtype=float) - rate[:, 0], np.asarray(zd, dtype=float) - rate[:, 1]
        return Q, V

    def _full_order(self, q, v, dq_s, ddq_s, xd, xdd, force) -> FullState:
        """Accelerations and torques from M a + h = B u + J^T F with q_b'' imposed (``dq_s``,
        ``ddq_s``: the posture's s-derivatives): :meth:`_full_order_at` of one state."""
        force = None if force is None else np.asarray(force, dtype=float)
        A, tau = self._full_order_at(np.asarray(q)[None], np.asarray(v)[None], np.asarray(dq_s)[None],
                                     np.asarray(ddq_s)[None], [xd], [xdd], None if force is None else force[None])
        return FullState(q, v, A[0], tau[0], np.zeros(2) if force is None else force)

    def _full_order_at(self, Q, V, DQ_s, DDQ_s, xd, xdd, forces):
        """``(a (N, 7), u (N, 4))`` at N states from M a + h = B u + J^T F with q_b'' imposed
        (``DQ_s``, ``DDQ_s`` (N, 7): the posture's s-derivatives; ``forces`` (N, 2) on the stance
        foot, or None in flight).  The unactuated rows (root x, z, pitch) give the root
        accelerations, the actuated rows the torques u.  One Pinocchio pass per state (CRBA, RNEA,
        the foot Jacobian), the algebra of all states in one product each."""
        robot = self.robot
        span = self.constraint.span
        s_dot, s_ddot = np.asarray(xd, dtype=float) / span, np.asarray(xdd, dtype=float) / span
        A = DDQ_s * (s_dot**2)[:, None] + DQ_s * s_ddot[:, None]  # joints imposed; root rows solved below
        M, h, J = robot.dynamics_at(Q, V, None if forces is None else self.stance_foot)
        gen = -h if forces is None else np.einsum("nji,nj->ni", J, forces) - h
        # the unactuated root rows (A's root columns were 0)
        A[:, :3] = _solve3(M[:, :3, :3], gen[:, :3] - np.einsum("nij,nj->ni", M[:, :3], A))
        tau = self._sign * (np.einsum("nij,nj->ni", M[:, self._index], A) - gen[:, self._index])
        return A, tau

    def joint_powers(self, Z, exact: bool = False) -> np.ndarray:
        """The actuators' joint powers ``u_i qdot_b,i`` (W; paper q_b order of this phase's stance
        leg) at the states ``Z`` (dim, N), (N, 4): the torques and rates of :meth:`full_state` at
        many states, the posture and the reduced quantities of all of them in one product each
        (the CoT's quadrature, :func:`hzd_pin.gait_builder.phase_work`).  ``exact``: the Pinocchio
        posture, else the table."""
        x, zc, theta, xd, zd, theta_dot, xdd, force = self._lift_quantities(np.asarray(Z, dtype=float), exact)
        rows = (self.exact_posture if exact else self.posture).terms_at(self.constraint.phase(x), POSTURE_Q_ROWS)
        Q_s, DQ_s, DDQ_s = rows[0:7].T, rows[7:14].T, rows[14:21].T
        Q, V = self._lift_at(x, zc, theta, xd, zd, theta_dot, Q_s, DQ_s)
        _, tau = self._full_order_at(Q, V, DQ_s, DDQ_s, xd, xdd, None if force is None else np.asarray(force).T)
        out = tau * self._sign * V[:, self._index]
        if not np.all(np.isfinite(out)):  # the array arithmetic does not raise where the scalar code did
            raise ArithmeticError("non-finite joint powers: the phase's map is singular at a quadrature node")
        return out


_NO_J, _NO_D = np.empty((6, 6)), np.empty((4, 6))  # CompliantStance.__call__: not written (no Jacobian)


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
                 stance: int = 1, tabulate: bool = True, postures: PostureCache | None = None):
        super().__init__(robot, constraint, stance, tabulate, postures)
        if not isinstance(ground, CompliantGround):
            raise TypeError("CompliantStance needs a CompliantGround")
        self.ground = ground
        self._guard = TAKEOFF_GUARDS[type(ground.normal)]
        self._last = (None, None)  # (z bytes, ContactState): the integrator's events re-ask for the same z
        # the compiled field (hzd_pin.stance_field): the table's coefficients of JACOBIAN_TERMS and the
        # parameter vector
        table = self.posture if isinstance(self.posture, PostureTable) else None
        self._C = np.ascontiguousarray(table._coeffs[JACOBIAN_TERMS]) if table is not None else np.zeros((10, 1))
        self._P = stance_field.parameters(table, constraint, self.mass, ground, GRAVITY)

    # ------------------------------------------------------------------ state
    def contact(self, z, exact: bool = False) -> ContactState:
        """Stance-foot kinematics and ground force at z (``exact``: no posture table).

        Written in scalar arithmetic: this is the integrators' inner loop.
        """
        key = z.tobytes() if isinstance(z, np.ndarray) else None
        if not exact and key is not None and key == self._last[0]:
            return self._last[1]
        state = np.asarray(z, dtype=float).tolist()
        phase = (state[0] - self.constraint.xi_start) / self.constraint.span
        terms = (self.exact_posture if exact else self.posture).terms(phase, STANCE_TERMS)
        theta_dot, d, d_dot, deformation = _stance_kinematics(state, terms, self.mass, self.constraint.span,
                                                              math.cos, math.sin)
        force, dforce = self.ground.contact_force(*deformation)
        out = ContactState(phase, theta_dot, d, d_dot, deformation, force, dforce)
        if not exact and key is not None:
            self._last = (key, out)
        return out

    def left_limit(self, z) -> np.ndarray:
        """f at z as the limit from inside the contact (dz -> 0+): at take-off the force of
        :meth:`contact` is already 0 but the Silva tangential spring still pulls."""
        c = self.contact(z)
        fx, fz = c.force
        if c.deformation[1] <= 0.0:
            fx, fz = self.ground.surface_force(c.deformation[0], c.deformation[2])
        return self._field(z, c, fx, fz)

    def surface_limit(self, z) -> np.ndarray:
        """f at z with the foot on the surface (the laws at dz -> 0+, the actual rates) whatever
        its penetration: the field at the instant of touchdown.  A landing state's foot is on the
        surface only as far as hybrid invariance holds (the stance posture places it); with the
        force of its actual penetration, ``F_z ~ dz^nu`` (nu = 1.14 on peat), the landing
        saltation had a kink at every feasible point -- this is smooth in z.  (A damped linear
        normal law keeps its ``c dz_dot`` here: the right limit at touchdown.)"""
        from .ground import SURFACE_LIMIT_DZ

        c = self.contact(z)
        dx, _, dx_dot, dz_dot = c.deformation
        fx = float(self.ground.tangential(dx, SURFACE_LIMIT_DZ, dx_dot))
        fz = float(self.ground.normal(SURFACE_LIMIT_DZ, dz_dot))
        return self._field(z, c, fx, fz)

    def _field(self, z, c: ContactState, fx: float, fz: float) -> np.ndarray:
        """Eq. (13)'s right-hand side at z for the stance-foot force (fx, fz)."""
        m = self.mass
        return np.array([z[3] / m, z[4] / m, c.theta_dot, fx, fz - m * GRAVITY, c.d[1] * fx - c.d[0] * fz])

    def __call__(self, t, z) -> np.ndarray:
        """Eq. (13)'s right-hand side at z (:func:`hzd_pin.stance_field.field_from_terms`)."""
        z = np.ascontiguousarray(z, dtype=float)
        f = np.empty(6)
        if not stance_field.table_field(z, self._C, self._P, f, _NO_J, _NO_D, False):
            stance_field.field_from_terms(z, self._exact_terms(z), self._P, f, _NO_J, _NO_D, False)
        return f

    def jacobian(self, t, z) -> np.ndarray:
        """Analytic df/dz, (6, 6)."""
        return self.linearization(z)[1]

    def linearization(self, z, with_deformation: bool = False):
        """``(f(z), df/dz)`` in one pass (the variational equations' inner loop): the chain rule
        through the posture's s-derivatives and the planar rotation, compiled
        (:func:`hzd_pin.stance_field.field_from_terms`).  With ``with_deformation`` also
        d[dx, dz, dx_dot, dz_dot]/dz, (4, 6)."""
        z = np.ascontiguousarray(z, dtype=float)
        f, J, D = np.empty(6), np.empty((6, 6)), np.empty((4, 6))
        if not stance_field.table_field(z, self._C, self._P, f, J, D, True):
            stance_field.field_from_terms(z, self._exact_terms(z), self._P, f, J, D, True)
        return (f, J, D) if with_deformation else (f, J)

    def variational_field(self, y) -> np.ndarray:
        """The variational system's right-hand side ``[f(z), (df/dz) Phi]`` (42,) at ``y = [z, Phi]``
        (Phi row-major), compiled in one call."""
        y = np.ascontiguousarray(y, dtype=float)
        out = np.empty(42)
        if not stance_field.table_variational(y, self._C, self._P, out):
            stance_field.variational_from_terms(y, self._exact_terms(y), self._P, out)
        return out

    def _exact_terms(self, z) -> np.ndarray:
        """JACOBIAN_TERMS of ``self.posture`` at z's phase (outside the table's domain: the exact
        map's), for the compiled field where the table does not cover the phase."""
        phase = (z[0] - self.constraint.xi_start) / self.constraint.span
        return np.asarray(self.posture.terms(phase, JACOBIAN_TERMS), dtype=float)

    # ----------------------------------------------------------------- guard
    def com_height(self, z) -> float:
        return float(z[1])

    def takeoff_guard(self, z) -> float:
        """Zero at take-off (eq. 8, F_1z = 0), positive in contact."""
        return self._guard(self.contact(z).deformation, self.ground.normal)

    def _kinematics_at(self, Z, exact: bool = False):
        """:func:`_stance_kinematics` at the states ``Z`` (6, N), the posture terms of all in one product."""
        terms = (self.exact_posture if exact else self.posture).terms_at(self.constraint.phase(Z[0]), STANCE_TERMS)
        return _stance_kinematics(Z, terms, self.mass, self.constraint.span, np.cos, np.sin)

    def deformation_at(self, Z) -> np.ndarray:
        """``[dx, dz, dx_dot, dz_dot]`` of :meth:`contact` at the states ``Z`` (6, N), (4, N) (the
        guard scans of :mod:`hzd_pin.step`)."""
        return np.array(self._kinematics_at(np.asarray(Z, dtype=float))[3])

    def takeoff_guard_at(self, Z) -> np.ndarray:
        """:meth:`takeoff_guard` at the states ``Z`` (6, N), (N,)."""
        dx, dz, dx_dot, dz_dot = self.deformation_at(Z)
        if self._guard is _penetration_guard:
            return dz
        return np.asarray(self.ground.normal(dz, dz_dot), dtype=float)

    def takeoff_guard_gradient(self, z) -> np.ndarray:
        """d(guard)/dz, (6,)."""
        c = self.contact(z)
        ddef = self.linearization(z, with_deformation=True)[2]
        if self._guard is _penetration_guard:
            return ddef[1]
        dFz = np.asarray(self.ground.normal.partials(c.deformation[1], c.deformation[3]), dtype=float)
        return dFz[0] * ddef[1] + dFz[1] * ddef[3]

    # ------------------------------------------------------------ full order
    def full_state(self, z, exact: bool = True) -> FullState:
        """(q, v, a, tau, F) of the full model at z (stance touchdown point at x = 0;
        ``exact``: Pinocchio posture, else the table)."""
        c = self.contact(z, exact=exact)
        m = self.mass
        xd, zd = z[3] / m, z[4] / m
        P = (self.exact_posture if exact else self.posture)(c.s)
        q, v = self._lift(z[0], z[1], z[2], xd, zd, c.theta_dot, P.q, P.dq)
        return self._full_order(q, v, P.dq, P.ddq, xd, c.force[0] / m, c.force)

    def _lift_quantities(self, Z, exact: bool):
        """(x, z, theta, xdot, zdot, thetadot, xddot, F (2, N)) at the states Z (6, N), as in :meth:`full_state`."""
        theta_dot, _, _, deformation = self._kinematics_at(Z, exact)
        force = np.array(self.ground.force(*deformation), dtype=float)
        m = self.mass
        return Z[0], Z[1], Z[2], Z[3] / m, Z[4] / m, theta_dot, force[0] / m, force


class CompliantStanceBatch:
    """Many :class:`CompliantStance` fields integrated as one system: the SSP segments of one
    Jacobian's finite-difference columns (their own Bezier coefficients, normalisations and
    initial states, one ground), so that one integrator call and one array evaluation of eq. (13)
    per step serve all of them (:meth:`hzd_pin.optimization.GaitProblem.jacobians`).

    The state is column-major, ``y = [y_0, y_1, ...]`` with ``y_c = z_c`` (6) or, with the
    variational equations, ``[z_c, Phi_c]`` (6 + 36, Phi row-major): the system's Jacobian is block
    diagonal, banded with half-bandwidth ``band`` (5; 30 with Phi, whose block ``kron(df/dz, I)``
    couples entries 6 apart: :meth:`banded_jacobian`, LSODA's ``lband``/``uband``).  Every column
    needs its posture table (the phases' ``posture``); a phase outside the tables' common domain
    takes that column's exact map, as in :meth:`PostureTable.terms`."""

    def __init__(self, phases, variational: bool):
        self.phases = list(phases)
        first = self.phases[0]
        self.mass, self.ground, self.size = first.mass, first.ground, len(self.phases)
        self.variational = bool(variational)
        self.width = 42 if variational else 6
        tables = [p.posture for p in self.phases]
        if not all(isinstance(t, PostureTable) and t.domain == tables[0].domain for t in tables):
            raise ValueError("CompliantStanceBatch needs the phases' posture tables on one domain")
        nk = max(t.nodes for t in tables)
        self._coeffs = np.zeros((self.size, len(JACOBIAN_TERMS), nk))  # shorter tables padded with zeros
        for c, table in enumerate(tables):
            self._coeffs[c, :, :table.nodes] = table._coeffs[JACOBIAN_TERMS]
        self._k = np.arange(nk, dtype=float)
        self._center, self._half = tables[0]._center, tables[0]._half
        self._xi0 = np.array([p.constraint.xi_start for p in self.phases])
        self._span = np.array([p.constraint.span for p in self.phases])
        w, n = self.width, self.size * self.width
        self.band = 30 if variational else 5
        # banded storage of the block-diagonal Jacobian: packed[band + i - j, j] = jac[i, j], the
        # blocks' entries within the band (those outside it vanish identically)
        i, j = np.meshgrid(np.arange(w), np.arange(w), indexing="ij")
        inside = (np.abs(i - j) <= self.band).ravel()
        offsets = (np.arange(self.size) * w)[:, None, None]
        rows, cols = (self.band + i - j + 0 * offsets).reshape(self.size, -1), (j + offsets).reshape(self.size, -1)
        self._band_rows, self._band_cols = rows[:, inside].ravel(), cols[:, inside].ravel()
        self._band_inside = inside
        self._band_shape = (2 * self.band + 1, n)

    def initial_state(self, Z0) -> np.ndarray:
        """``y(0)`` from the columns' initial states ``Z0`` (C, 6) (Phi(0) = I)."""
        Z0 = np.asarray(Z0, dtype=float)
        if not self.variational:
            return Z0.ravel().copy()
        return np.hstack([Z0, np.tile(np.eye(6).ravel(), (self.size, 1))]).ravel()

    def columns(self, y) -> np.ndarray:
        """``y`` (C * width,) or (C * width, N) as (C, width) or (C, width, N)."""
        return np.asarray(y).reshape((self.size, self.width) + np.shape(y)[1:])

    def _terms(self, x) -> np.ndarray:
        """JACOBIAN_TERMS of every column at its CoM position ``x`` (C,), (10, C)."""
        phase = (x - self._xi0) / self._span
        u = (phase - self._center) / self._half
        T = np.cos(np.arccos(np.clip(u, -1.0, 1.0))[:, None] * self._k)  # (C, nk)
        out = np.matmul(self._coeffs, T[:, :, None])[:, :, 0].T
        for c in np.flatnonzero(np.abs(u) > 1.0):
            out[:, c] = self.phases[c].exact_posture.terms(phase[c], JACOBIAN_TERMS)
        return out

    def linearization_at(self, Z, with_jacobian: bool = True):
        """Eq. (13)'s right-hand side ``f`` (6, C) of every column at its state ``Z`` (6, C), and
        ``df/dz`` (C, 6, 6): :meth:`CompliantStance.linearization` in array arithmetic."""
        x, zc, theta, px, pz, sigma = Z
        m, span = self.mass, self._span
        rx, rz, drx, drz, ddrx, ddrz, inertia, dinertia, beta, dbeta = self._terms(x)
        s_dot = px / (m * span)
        th = (sigma - beta * s_dot) / inertia
        c, sn = np.cos(theta), np.sin(theta)
        e0, e1 = rz * th + drx * s_dot, -rx * th + drz * s_dot  # Omega rho thetadot + rho' sdot (body frame)
        if not with_jacobian:
            (d0, dd0), (d1, dd1) = c * np.array([[rx, e0], [rz, e1]]) + sn * np.array([[rz, e1], [-rx, -e0]])
        else:
            th_x = (-dbeta * s_dot - th * dinertia) / (inertia * span)
            th_px = -beta / (inertia * m * span)
            th_sig = 1.0 / inertia
            # body-frame vectors rotated by R(theta) in one product: rho, e, d rho/dx, Omega rho, de/dx,
            # Omega e, de/dp_x, de/dsigma (the rotated ones: d, d_dot and their derivatives)
            b0 = np.array([rx, e0, drx / span, rz, rz * th_x + (drz * th + ddrx * s_dot) / span, e1,
                           rz * th_px + drx / (m * span), rz * th_sig])
            b1 = np.array([rz, e1, drz / span, -rx, -rx * th_x + (-drx * th + ddrz * s_dot) / span, -e0,
                           -rx * th_px + drz / (m * span), -rx * th_sig])
            w0, w1 = c * b0 + sn * b1, c * b1 - sn * b0
            d0, dd0, d0_x, d0_t, v0_x, v0_t, v0_p, v0_s = w0
            d1, dd1, d1_x, d1_t, v1_x, v1_t, v1_p, v1_s = w1
        fx, fz, a0, a1, a2, b1, b3 = self.ground.contact_partials_at(x + d0, -(zc + d1), px / m + dd0, -(pz / m + dd1))
        f = np.array([px / m, pz / m, th, fx, fz - m * GRAVITY, d1 * fx - d0 * fz])
        if not with_jacobian:
            return f, None
        J = np.zeros((6, 6, self.size))
        J[0, 3] = J[1, 4] = 1.0 / m
        J[2, 0], J[2, 3], J[2, 5] = th_x, th_px, th_sig
        J[3, 0], J[3, 1] = a0 * (1.0 + d0_x) - a1 * d1_x + a2 * v0_x, -a1
        J[3, 2], J[3, 3], J[3, 5] = a0 * d0_t - a1 * d1_t + a2 * v0_t, a2 * (1.0 / m + v0_p), a2 * v0_s
        J[4, 0], J[4, 1], J[4, 2] = -b1 * d1_x - b3 * v1_x, -b1, -b1 * d1_t - b3 * v1_t
        J[4, 3], J[4, 4], J[4, 5] = -b3 * v1_p, -b3 / m, -b3 * v1_s
        J[5] = d1 * J[3] - d0 * J[4]  # sigma_dot = d1 F_x - d0 F_z
        J[5, 0] += d1_x * fx - d0_x * fz
        J[5, 2] += d1_t * fx - d0_t * fz
        return f, J.transpose(2, 0, 1)

    def __call__(self, t, y) -> np.ndarray:
        """The batch's right-hand side (with ``Phi' = (df/dz) Phi`` per column when variational)."""
        Y = y.reshape(self.size, self.width)
        f, J = self.linearization_at(Y[:, :6].T, self.variational)
        if not self.variational:
            return f.T.ravel()
        dPhi = np.matmul(J, Y[:, 6:].reshape(self.size, 6, 6))
        return np.hstack([f.T, dPhi.reshape(self.size, 36)]).ravel()

    def banded_jacobian(self, t, y) -> np.ndarray:
        """d(rhs)/dy in LSODA's banded storage (``lband = uband = band``): per column df/dz,
        and with Phi the block ``kron(df/dz, I)`` (d/dz of ``(df/dz) Phi`` neglected, as in
        :meth:`hzd_pin.step.HybridRunner.integrate_phase`)."""
        Y = y.reshape(self.size, self.width)
        _, J = self.linearization_at(Y[:, :6].T)
        if self.variational:
            blocks = np.zeros((self.size, 42, 42))
            blocks[:, :6, :6] = J
            blocks[:, 6:, 6:] = np.einsum("cij,kl->cikjl", J, np.eye(6)).reshape(self.size, 36, 36)
        else:
            blocks = J
        packed = np.zeros(self._band_shape)
        packed[self._band_rows, self._band_cols] = blocks.reshape(self.size, -1)[:, self._band_inside].ravel()
        return packed

    def penetration(self, y) -> np.ndarray:
        """Every column's stance-foot penetration dz (C,) at the batch state ``y`` (the contact
        branch of the ground laws is ``dz > 0``)."""
        Z = y.reshape(self.size, self.width)[:, :6].T
        x, zc, theta = Z[0], Z[1], Z[2]
        rx, rz = self._terms(x)[:2]
        return -(zc - np.sin(theta) * rx + np.cos(theta) * rz)


# the flight arc's pitch integrands are interpolated on Chebyshev points of the arc's phase interval:
# degree ARC_DEGREE, accepted when the last ARC_TAIL coefficients are below ARC_TOL of the largest
# (else the arc is integrated numerically); measured on the four bundled flights: the coefficients
# of 1/I fall below 1e-14 of the largest from degree 20-24, those of beta/I from 24-28, and the
# last four at degree 32 are 1e-15..8e-15
ARC_DEGREE, ARC_TAIL, ARC_TOL = 32, 4, 1e-13
MIN_ARC_SPEED = 1e-2  # m/s; below this CoM speed the phase hardly moves and the arc is not used


@functools.lru_cache(maxsize=4)
def _lobatto_transform(degree: int) -> np.ndarray:
    """The matrix from values at the Lobatto points ``cos(pi j / degree)`` of [-1, 1] to the
    coefficients of their Chebyshev interpolant (a DCT-I; the points of :func:`_lobatto`)."""
    j = np.arange(degree + 1)
    weights = np.ones(degree + 1)
    weights[[0, -1]] = 0.5
    T = (2.0 / degree) * np.cos(np.pi * np.outer(j, j) / degree) * weights  # [k, j]
    T[[0, -1]] *= 0.5
    T.flags.writeable = False
    return T


def _lobatto(lo: float, hi: float, degree: int) -> np.ndarray:
    """Chebyshev-Lobatto points of [lo, hi], degree + 1 of them."""
    return 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.cos(np.pi * np.arange(degree + 1) / degree)


def _interpolant(values, degree: int):
    """The Chebyshev coefficients of the interpolant of ``values`` (degree + 1, ...) at the Lobatto
    points of an interval (``_lobatto``), or None when its last ARC_TAIL coefficients are not below
    ARC_TOL of the largest (not resolved)."""
    if not np.all(np.isfinite(values)):
        return None
    coef = _lobatto_transform(degree) @ values
    c = np.abs(coef)
    return coef if c[-ARC_TAIL:].max() <= ARC_TOL * max(c.max(), 1e-300) else None


@functools.lru_cache(maxsize=8)
def _integration_matrix(size: int) -> np.ndarray:
    """(size + 1, size): Chebyshev coefficients to those of the antiderivative (in u) that vanishes
    at u = -1 -- numpy's ``chebint(c, lbnd=-1)`` as one matrix (it is linear in c)."""
    from numpy.polynomial import chebyshev

    S = chebyshev.chebint(np.eye(size), lbnd=-1.0, axis=0)
    S.flags.writeable = False
    return S


class FlightArc:
    """The flight zero dynamics solved in closed form over ``[0, duration]``.

    The CoM is ballistic and ``sigma`` constant, so with ``s(t) = phase(x_0 + xdot t)`` and
    ``a = 1 / I(s)``, ``b = beta(s) / I(s)`` the pitch of eq. (9.18) of [53],
    ``thetadot = (sigma - beta sdot) / I``, integrates by the change of variable ``dt = span /
    xdot ds``::

        theta(t) = theta_0 + (sigma span / xdot) (A(s(t)) - A(s_0)) - (B(s(t)) - B(s_0))

    with ``A, B`` antiderivatives of ``a, b`` (Chebyshev interpolants on the arc's phase
    interval, integrated exactly).  The fundamental matrix ``Phi = dz(T)/dz_0`` is differentiated
    from the same formula (:meth:`Flight.jacobian` integrated, without an integrator).
    Callable like ``solve_ivp``'s dense output on ``[0, duration]`` (beyond it the phase is held
    at the interval's ends, no extrapolation): ``arc(t)`` is (6,) or (6, N).  ``coefficients``
    (2, degree + 1): the Chebyshev coefficients of ``a`` and ``b`` on ``[lo, hi] = [s_0, s_T]``."""

    def __init__(self, z0, duration: float, constraint: VirtualConstraint, lo: float, hi: float, coefficients):
        self.z0, self.duration = np.asarray(z0, dtype=float), float(duration)
        self._constraint = constraint  # its phase() is s(x)
        half = 0.5 * (hi - lo)
        self._center, self._half = lo + half, half
        self._coefficients = _with_antiderivatives(coefficients, 2, half)  # a, b, A, B (zero at s_0)
        self.y_end = self(self.duration)

    def _rows(self, s, rows=slice(None)) -> np.ndarray:
        """``(a, b, A, B)[rows]`` at the phases ``s`` (N,), (len(rows), N)."""
        return _rows_at(self._coefficients, self._center, self._half, s, rows)

    def __call__(self, t):
        x0, z0, theta0, xd, zd, sigma = self.z0
        t = np.asarray(t, dtype=float)
        x = x0 + xd * t
        A, B = self._rows(self._constraint.phase(x), slice(2, 4)).reshape((2,) + t.shape)
        theta = theta0 + sigma * self._constraint.span / xd * A - B
        return np.array([x, z0 + zd * t - 0.5 * GRAVITY * t**2, theta,
                         np.full_like(t, xd), zd - GRAVITY * t, np.full_like(t, sigma)])

    @property
    def phi(self) -> np.ndarray:
        """dz(T)/dz_0, (6, 6)."""
        x0, _, _, xd, _, sigma = self.z0
        T, span = self.duration, self._constraint.span
        (a0, aT), (b0, bT), (_, A_T), _ = self._rows([self._constraint.phase(x0), self._constraint.phase(x0 + xd * T)])
        k = sigma * span / xd
        Phi = np.eye(6)
        Phi[0, 3] = Phi[1, 4] = T
        Phi[2, 0] = (k * (aT - a0) - (bT - b0)) / span
        Phi[2, 3] = -sigma * span / xd**2 * A_T + (k * aT - bT) * T / span
        Phi[2, 5] = span / xd * A_T
        return Phi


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

    def arc(self, z0, duration: float) -> FlightArc | None:
        """The flight from ``z0`` for ``duration`` s in closed form (:class:`FlightArc`), or None
        where it does not apply (CoM speed below MIN_ARC_SPEED, the phase leaves the posture
        table's domain, or the integrands are not resolved at ARC_DEGREE)."""
        z0 = np.asarray(z0, dtype=float)
        xd = float(z0[3])
        vc = self.constraint
        s0, sT = vc.phase(z0[0]), vc.phase(z0[0] + xd * duration)
        if not (xd > MIN_ARC_SPEED and isinstance(self.posture, PostureTable) and self.posture.covers(s0, sT)):
            return None
        s = _lobatto(s0, sT, ARC_DEGREE)
        inertia, beta = self.posture.terms_at(s, PITCH_TERMS)
        a = _interpolant(1.0 / inertia, ARC_DEGREE)
        b = _interpolant(beta / inertia, ARC_DEGREE)
        if a is None or b is None:
            return None
        return FlightArc(z0, duration, vc, s0, sT, np.array([a, b]))

    def com_height(self, z) -> float:
        return float(z[1])

    def theta_dot(self, z) -> float:
        P = self.posture(self.constraint.phase(z[0]))
        return self._theta_dot(P, z[5], z[3] / self.constraint.span)

    def foot_positions(self, z):
        """World (x, z) of the stance (trailing) and swing (leading) feet, ``r_CM + R(theta) rho``:
        each (2,) at one state (6,), each (2, N) at states (6, N) (the posture terms of all in
        one product)."""
        x, zc, theta = np.asarray(z, dtype=float)[:3]
        rho = self.posture.terms_at(np.atleast_1d(self.constraint.phase(x)), FOOT_TERMS)
        c, s = np.cos(theta), np.sin(theta)  # R(theta) = [[c, s], [-s, c]] (posture.rotation)
        shape = (2,) + np.shape(x)
        return tuple(np.reshape([x + c * rho[k] + s * rho[k + 1], zc - s * rho[k] + c * rho[k + 1]], shape)
                     for k in (0, 2))

    def landing_guard(self, z) -> float:
        """Height of the swing foot, m: zero at landing (eq. 9, z_2 = 0)."""
        x, zc, theta = np.asarray(z[:3], dtype=float).tolist()
        rx, rz = self.posture.terms(self.constraint.phase(x), SWING_TERMS)
        return zc - math.sin(theta) * rx + math.cos(theta) * rz

    def landing_guard_at(self, Z) -> np.ndarray:
        """:meth:`landing_guard` at the states ``Z`` (6, N), (N,)."""
        return self.foot_positions(np.asarray(Z, dtype=float))[1][1]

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

    def full_state(self, z, exact: bool = True) -> FullState:
        """(q, v, a, tau, F = 0) of the full model at z (``exact``: Pinocchio posture, else the table)."""
        P = (self.exact_posture if exact else self.posture)(self.constraint.phase(z[0]))
        theta_dot = self._theta_dot(P, z[5], z[3] / self.constraint.span)
        q, v = self._lift(z[0], z[1], z[2], z[3], z[4], theta_dot, P.q, P.dq)
        return self._full_order(q, v, P.dq, P.ddq, z[3], 0.0, None)

    def _lift_quantities(self, Z, exact: bool):
        """(x, z, theta, xdot, zdot, thetadot, xddot = 0, F = None) at the states Z (6, N)."""
        inertia, beta = (self.exact_posture if exact else self.posture).terms_at(self.constraint.phase(Z[0]),
                                                                                 PITCH_TERMS)
        theta_dot = (Z[5] - beta * Z[3] / self.constraint.span) / inertia
        return Z[0], Z[1], Z[2], Z[3], Z[4], theta_dot, np.zeros(Z.shape[1]), None


_SCALAR_MATH = (math.sqrt, math.atan2, math.acos, bool)
_ARRAY_MATH = (np.sqrt, np.arctan2, np.arccos, np.any)


def _pinned_geometry(xi, terms, span: float, lib):
    """The closed form of :meth:`RigidStance.geometry` from the posture terms (JACOBIAN_TERMS) at
    ``xi``, written once for floats (``lib`` = _SCALAR_MATH: the integrators' inner loop) and for
    arrays (_ARRAY_MATH: many xi at once)."""
    sqrt, atan2, acos, anywhere = lib
    rx, rz, drx, drz, ddrx, ddrz, inertia, dinertia, beta, dbeta = terms
    drx, drz, ddrx, ddrz = drx / span, drz / span, ddrx / span**2, ddrz / span**2  # per m of xi
    A2 = rx * rx + rz * rz
    if anywhere(xi * xi >= A2):
        k = np.flatnonzero(np.atleast_1d(xi * xi >= A2))[0]
        raise ValueError(f"xi = {np.atleast_1d(xi)[k]:.4g} m is beyond the leg's reach "
                         f"{math.sqrt(np.atleast_1d(A2)[k]):.4g} m")
    A = sqrt(A2)
    dA = (rx * drx + rz * drz) / A
    ddA = (drx * drx + drz * drz + rx * ddrx + rz * ddrz - dA * dA) / A
    phi = atan2(rz, rx)
    dphi = (rx * drz - rz * drx) / A2
    ddphi = (rx * ddrz - rz * ddrx) / A2 - 2.0 * dphi * dA / A
    u = -xi / A
    du = -1.0 / A + xi * dA / A2
    ddu = 2.0 * dA / A2 + xi * ddA / A2 - 2.0 * xi * dA * dA / (A2 * A)
    w = sqrt(1.0 - u * u)
    theta = phi + acos(u)
    dtheta = dphi - du / w
    ddtheta = ddphi - ddu / w - u * du * du / w**3
    zc = sqrt(A2 - xi * xi)
    dz = (A * dA - xi) / zc
    ddz = (dA * dA + A * ddA - 1.0 - dz * dz) / zc
    return theta, zc, dtheta, dz, ddtheta, ddz, inertia, dinertia / span, beta, dbeta / span


def _pinned_kappa(xi, geometry, span: float, m: float):
    """``(kappa, dkappa/dxi)`` of ``L = kappa(xi) xidot`` from :meth:`RigidStance.geometry` (floats or arrays)."""
    theta, zc, dtheta, dz, ddtheta, ddz, inertia, dinertia, beta, dbeta = geometry
    k = inertia * dtheta + beta / span + m * (zc - xi * dz)
    dk = dinertia * dtheta + inertia * ddtheta + dbeta / span - m * xi * ddz
    return k, dk


def _pinned_accelerations(xi, L, geometry, span: float, m: float):
    """``(xidot, xiddot, zdot, zddot)`` of the CoM on the pinned-foot manifold (floats or arrays)."""
    k, dk = _pinned_kappa(xi, geometry, span, m)
    xid = L / k
    xidd = (m * GRAVITY * xi - dk * xid * xid) / k
    return xid, xidd, geometry[3] * xid, geometry[5] * xid * xid + geometry[3] * xidd


# the pinned arc (RigidStance.arc): its interval [xi_0, xi_hi] starts at the first-order reach of the
# stance, xidot_0 T + PINNED_MARGIN, and is widened (at most PINNED_WIDENINGS times) by PINNED_REACH x
# the time still missing at its end x the speed there; its integrands are interpolated at ARC_DEGREE,
# then at PINNED_FINE_DEGREE where that does not resolve them
PINNED_REACH, PINNED_MARGIN, PINNED_WIDENINGS, PINNED_FINE_DEGREE = 1.2, 0.005, 4, 64
PINNED_NEWTON = 30  # at most this many Newton steps of tau(xi) = t (quadratic: 4-6 from the secant start)


def _with_antiderivatives(values, kept: int, half: float) -> np.ndarray:
    """The arcs' coefficient rows on one basis: the first ``kept`` of the Chebyshev series ``values``
    (rows, degree + 1) in u on an interval of half-width ``half``, then the antiderivatives of all of
    them in the interval's variable, vanishing at its start (one coefficient more: the kept rows are
    padded with a zero)."""
    values = np.asarray(values, dtype=float)
    rows, size = values.shape
    out = np.zeros((kept + rows, size + 1))  # (np.pad cost ~20 us, a tenth of a flight arc)
    out[:kept, :size] = values[:kept]
    out[kept:] = half * (values @ _integration_matrix(size).T)
    return out


def _rows_at(coefficients, center: float, half: float, x, rows=slice(None)) -> np.ndarray:
    """The series ``coefficients[rows]`` (in u = (x - center) / half, clipped to [-1, 1]) at the
    points ``x`` (N,): (len(rows), N), or (N,) for one row index."""
    u = (np.asarray(x, dtype=float) - center) / half
    if isinstance(rows, (int, np.integer)):
        return series_at(coefficients[rows:rows + 1], u)[0]
    return series_at(coefficients[rows], u)


class PinnedArc:
    """The rigid-ground stance zero dynamics (:class:`RigidStance`) solved by quadrature over
    ``[0, duration]`` -- no integrator.

    ``Ldot = m g xi`` and ``xidot = L / kappa(xi)`` give ``d(L^2 / 2) / dxi = m g xi kappa(xi)``:
    the two-dimensional HZD has an integral of motion (the "zero-dynamics energy" of Westervelt et
    al. [53]), so along the arc::

        L(xi)^2 = L_0^2 + 2 W(xi),   W(xi) = int_{xi_0}^{xi} m g s kappa(s) ds,
        tau(xi) = int_{xi_0}^{xi} kappa / L ds          (the time to reach xi)

    with ``W`` and ``tau`` antiderivatives of Chebyshev interpolants on ``[xi_0, xi_hi]``.  The
    state at time t is ``xi = tau^-1(t)`` (Newton) and ``L(xi)``.  The fundamental matrix
    ``Phi = d(xi_T, L_T) / d(xi_0, L_0)`` follows from differentiating ``tau(xi_T) = T`` and
    ``L(xi_T)`` (one more integral, ``I_3 = int kappa / L^3``).  Callable like ``solve_ivp``'s
    dense output: ``arc(t)`` is (2,) or (2, N).

    ``coefficients`` (3, degree + 1): the Chebyshev coefficients of ``w = m g xi kappa``,
    ``g = kappa / L`` and ``g_3 = kappa / L^3`` in ``u = (2 xi - xi_0 - xi_hi) / (xi_hi - xi_0)``."""

    def __init__(self, z0, duration: float, lo: float, hi: float, coefficients, sign: float):
        self.z0, self.duration = np.asarray(z0, dtype=float), float(duration)
        self._lo, self._hi, self._sign = lo, hi, sign
        half = 0.5 * (hi - lo)
        self._center, self._half = lo + half, half
        size = np.shape(coefficients)[1]
        self._coefficients = _with_antiderivatives(coefficients, 2, half)  # w, g | W, tau, I_3 (zero at xi_0)
        self._nodes_xi = lo + half * (1.0 + np.cos(np.pi * np.arange(size)[::-1] / (size - 1)))
        self._nodes_tau = self._rows(self._nodes_xi)[3]  # tau at the Lobatto points, increasing: the Newton start
        self.reaches = bool(self._nodes_tau[-1] >= self.duration)  # else the interval ends before T
        self.y_end = self(self.duration) if self.reaches else None

    def _rows(self, xi, rows=slice(None)) -> np.ndarray:
        """``(w, g, W, tau, I_3)[rows]`` at ``xi`` (N,), (len(rows), N)."""
        return _rows_at(self._coefficients, self._center, self._half, xi, rows)

    def missing_reach(self) -> float:
        """The distance in xi still to go at the interval's end, to first order: (T - tau(xi_hi)) xidot(xi_hi)."""
        g_hi = self._rows([self._hi])[1, 0]
        return float((self.duration - self._nodes_tau[-1]) / g_hi)

    def xi_at(self, t) -> np.ndarray:
        """``tau^-1(t)`` at the times ``t`` (N,): Newton (tau' = g = kappa / L > 0) from the piecewise-linear
        inverse through the Lobatto points (3 steps on the bundled stance: its error is ~1e-5 of the interval)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        lo, hi = self._lo, self._hi
        xi = np.interp(t, self._nodes_tau, self._nodes_xi)
        tiny = 4.0 * np.finfo(float).eps * max(abs(lo), abs(hi))
        for _ in range(PINNED_NEWTON):
            g, tau = self._rows(xi, [1, 3])
            step = (tau - t) / g
            xi = np.clip(xi - step, lo, hi)
            if np.all(np.abs(step) <= tiny):
                break
        return xi

    def __call__(self, t):
        xi = self.xi_at(t)
        L = self._sign * np.sqrt(self.z0[1] ** 2 + 2.0 * self._rows(xi, 2))
        out = np.array([xi, L])
        return out[:, 0] if np.ndim(t) == 0 else out

    @property
    def phi(self) -> np.ndarray:
        """d(xi_T, L_T) / d(xi_0, L_0), (2, 2), from ``tau(xi_T; xi_0, L_0) = T``:
        ``dL(xi)/dL_0 = L_0 / L``, ``dL(xi)/dxi_0 = -w(xi_0) / L``, hence ``dtau/dL_0 = -L_0 I_3``,
        ``dtau/dxi_0 = -g(xi_0) + w(xi_0) I_3`` and ``dtau/dxi_T = g(xi_T)`` (g = kappa / L, w = m g xi kappa)."""
        xi0, L0 = self.z0
        xiT, LT = self.y_end
        (w0, wT), (g0, gT), _, _, (_, I3) = self._rows([xi0, xiT])
        dxi = np.array([(g0 - w0 * I3) / gT, L0 * I3 / gT])  # d xi_T / d(xi_0, L_0)
        dL = np.array([-w0 / LT, L0 / LT]) + (wT / LT) * dxi
        return np.array([dxi, dL])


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
    _last_geometry = (None, None)  # ((xi, exact), result): the force, kappa and pitch all ask for the same xi

    def geometry(self, xi: float, exact: bool = False):
        """Posture on the pinned foot at xi, with xi-derivatives, all closed form.

        Returns ``(theta, z, theta', z', theta'', z'', I, I', beta, beta')`` where ' is
        d/dxi; ``I``, ``beta`` as in :mod:`hzd_pin.posture` (beta per unit phase rate).
        """
        key = (float(xi), exact)
        if key == self._last_geometry[0]:
            return self._last_geometry[1]
        out = self._geometry(*key)
        self._last_geometry = (key, out)
        return out

    def _geometry(self, xi: float, exact: bool):
        span = self.constraint.span
        terms = (self.exact_posture if exact else self.posture).terms((xi - self.constraint.xi_start) / span,
                                                                      JACOBIAN_TERMS)
        return _pinned_geometry(xi, terms, span, _SCALAR_MATH)

    def geometry_at(self, xi, exact: bool = False) -> np.ndarray:
        """:meth:`geometry` at many ``xi`` (N,), (10, N) (the guard scans, the CoT's quadrature)."""
        xi = np.asarray(xi, dtype=float)
        terms = (self.exact_posture if exact else self.posture).terms_at(self.constraint.phase(xi), JACOBIAN_TERMS)
        return np.array(_pinned_geometry(xi, terms, self.constraint.span, _ARRAY_MATH))

    def kappa(self, xi: float, exact: bool = False) -> float:
        """``L = kappa(xi) xidot`` (kg m)."""
        return self.kappa_and_derivative(xi, exact)[0]

    def kappa_and_derivative(self, xi: float, exact: bool = False):
        """``(kappa, dkappa/dxi)``, closed form (second derivatives of the posture)."""
        return _pinned_kappa(xi, self.geometry(xi, exact), self.constraint.span, self.mass)

    def arc(self, z0, duration: float) -> PinnedArc | None:
        """The stance from ``z0`` for ``duration`` s by quadrature (:class:`PinnedArc`), or None
        where that does not apply: the CoM slower than MIN_ARC_SPEED at the start, the interval
        beyond the posture table or the leg's reach, L or kappa through zero on it (the stance
        turns back), or the integrands not resolved.  Then the caller integrates the field."""
        z0 = np.asarray(z0, dtype=float)
        xi0, L0 = float(z0[0]), float(z0[1])
        if not (duration > 0.0 and isinstance(self.posture, PostureTable)):
            return None
        try:
            xid0 = L0 / self.kappa(xi0)
        except (ValueError, ZeroDivisionError):
            return None
        if not xid0 > MIN_ARC_SPEED:
            return None
        hi = xi0 + xid0 * duration + PINNED_MARGIN
        for _ in range(PINNED_WIDENINGS + 1):
            arc = self._arc_on(z0, duration, xi0, hi)
            if arc is None or arc.reaches:
                return arc
            hi += PINNED_REACH * arc.missing_reach() + PINNED_MARGIN
        return None

    def _arc_on(self, z0, duration: float, lo: float, hi: float) -> PinnedArc | None:
        """:meth:`arc` on the interval ``[lo, hi]`` of xi (its ``reaches`` says whether T is inside)."""
        vc, m, L0 = self.constraint, self.mass, float(z0[1])
        if not self.posture.covers(vc.phase(lo), vc.phase(hi)):
            return None
        sign = math.copysign(1.0, L0)
        half = 0.5 * (hi - lo)
        for degree in (ARC_DEGREE, PINNED_FINE_DEGREE):
            transform = _lobatto_transform(degree)
            u = np.cos(np.pi * np.arange(degree + 1) / degree)  # the Lobatto points of _lobatto_transform
            xi = lo + half * (1.0 + u)
            try:
                kappa = _pinned_kappa(xi, self.geometry_at(xi), vc.span, m)[0]
            except ValueError:  # beyond the leg's reach somewhere on the interval
                return None
            w = transform @ (m * GRAVITY * xi * kappa)
            V = L0 * L0 + 2.0 * half * series_at((_integration_matrix(degree + 1) @ w)[None], u)[0]  # L^2
            if not (np.all(np.isfinite(V)) and np.all(V > 0.0) and np.all(sign * kappa > 0.0)):
                return None
            L = sign * np.sqrt(V)
            coefficients = np.array([w, transform @ (kappa / L), transform @ (kappa / L**3)])
            scale = np.maximum(np.abs(coefficients).max(axis=1), 1e-300)
            if np.all(np.abs(coefficients[:, -ARC_TAIL:]).max(axis=1) <= ARC_TOL * scale):
                return PinnedArc(z0, duration, lo, hi, coefficients, sign)
        return None

    def com_height(self, z) -> float:
        """CoM height above the pinned foot, m (0 when the posture cannot reach xi)."""
        xi = float(z[0])
        rx, rz = self.posture.terms(self.constraint.phase(xi), STANCE_TERMS[:2])
        return math.sqrt(max(rx * rx + rz * rz - xi * xi, 0.0))

    def __call__(self, t, z) -> np.ndarray:
        xi, L = float(z[0]), float(z[1])
        return np.array([L / self.kappa(xi), self.mass * GRAVITY * xi])

    def jacobian(self, t, z) -> np.ndarray:
        """Analytic df/dz, (2, 2)."""
        xi, L = float(z[0]), float(z[1])
        k, dk = self.kappa_and_derivative(xi)
        return np.array([[-L * dk / k**2, 1.0 / k], [self.mass * GRAVITY, 0.0]])

    def accelerations(self, z, exact: bool = False):
        """``(xidot, xiddot, zdot, zddot)`` of the CoM on the manifold, m/s and m/s^2."""
        xi, L = float(z[0]), float(z[1])
        return _pinned_accelerations(xi, L, self.geometry(xi, exact), self.constraint.span, self.mass)

    def contact_force(self, z) -> np.ndarray:
        """Ground reaction on the pinned foot, ``F = m (r_CM'' + g e_z)``, (2,), N."""
        _, xidd, _, zdd = self.accelerations(z)
        return self.mass * np.array([xidd, zdd + GRAVITY])

    def takeoff_guard(self, z) -> float:
        """F_1z (N): zero at take-off (eq. 8), positive in contact."""
        return float(self.contact_force(z)[1])

    def accelerations_at(self, Z, exact: bool = False, geometry=None):
        """:meth:`accelerations` at the states ``Z`` (2, N): ``(xidot, xiddot, zdot, zddot)``,
        each (N,) (``geometry``: the caller's :meth:`geometry_at` of these states)."""
        xi, L = np.asarray(Z, dtype=float)
        geometry = self.geometry_at(xi, exact) if geometry is None else geometry
        return _pinned_accelerations(xi, L, geometry, self.constraint.span, self.mass)

    def takeoff_guard_at(self, Z) -> np.ndarray:
        """:meth:`takeoff_guard` at the states ``Z`` (2, N), (N,)."""
        return self.mass * (self.accelerations_at(Z)[3] + GRAVITY)

    def takeoff_guard_gradient(self, z) -> np.ndarray:
        """d F_z / dz, (2,), by central differences of the closed-form guard (its analytic
        form would need third derivatives of the posture)."""
        z = np.asarray(z, dtype=float)
        out = np.zeros(2)
        for i, h in enumerate((RIGID_FD_STEP, RIGID_FD_STEP * max(1.0, abs(z[1])))):
            e = np.zeros(2)
            e[i] = h
            out[i] = (self.takeoff_guard(z + e) - self.takeoff_guard(z - e)) / (2 * h)
        return out

    def flight_state(self, z, with_jacobian: bool = False):
        """z_f = [x, z, theta, xdot, zdot, sigma_CM] of the state on the manifold (x from the
        foot); with ``with_jacobian`` also d z_f / d(xi, L), (6, 2), closed form."""
        xi, L = float(z[0]), float(z[1])
        theta, zc, dtheta, dz, ddtheta, ddz, *_ = self.geometry(xi)
        k, dk = self.kappa_and_derivative(xi)
        m = self.mass
        xid = L / k
        zd = dz * xid
        lever = zc - xi * dz  # (r_CM x v_CM)_y = xid (z - xi z')
        z_f = np.array([xi, zc, theta, xid, zd, L - m * lever * xid])
        if not with_jacobian:
            return z_f
        dxid = (-L * dk / k**2, 1.0 / k)
        D = np.array([
            [1.0, 0.0],
            [dz, 0.0],
            [dtheta, 0.0],
            list(dxid),
            [ddz * xid + dz * dxid[0], dz * dxid[1]],
            [-m * (-xi * ddz * xid + lever * dxid[0]), 1.0 - m * lever * dxid[1]],
        ])
        return z_f, D

    def full_state(self, z, exact: bool = True) -> FullState:
        """(q, v, a, tau, F) of the full model, stance foot pinned at the origin (``exact``:
        Pinocchio posture, else the table)."""
        xi = float(z[0])
        theta, zc, dtheta, *_ = self.geometry(xi, exact=exact)
        xid, xidd, zd, zdd = self.accelerations(z, exact=exact)
        P = (self.exact_posture if exact else self.posture)(self.constraint.phase(xi))
        q, v = self._lift(xi, zc, theta, xid, zd, dtheta * xid, P.q, P.dq)
        return self._full_order(q, v, P.dq, P.ddq, xid, xidd, self.mass * np.array([xidd, zdd + GRAVITY]))

    def _lift_quantities(self, Z, exact: bool):
        """(xi, z, theta, xidot, zdot, thetadot, xiddot, F (2, N)) at the states Z (2, N), foot pinned."""
        xi = Z[0]
        geometry = self.geometry_at(xi, exact)
        theta, zc, dtheta = geometry[:3]
        xid, xidd, zd, zdd = self.accelerations_at(Z, exact, geometry)
        return xi, zc, theta, xid, zd, dtheta * xid, xidd, self.mass * np.array([xidd, zdd + GRAVITY])


RIGID_FD_STEP = 1e-6  # m (and relative for L): central differences of the closed-form guard (error ~1e-11)
