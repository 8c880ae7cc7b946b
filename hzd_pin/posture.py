"""The robot's posture along a virtual constraint: everything the zero dynamics need from
the multibody model, as functions of the phase ``s`` alone.

On a zero-dynamics manifold the actuated joints follow ``q_b = q_r(s)``, so the body's
*shape* is a function of ``s``.  In the plane, the quantities below are then invariant
under translating the robot and rotate rigidly with the torso pitch ``theta``:

* ``rho_stance(s)``, ``rho_swing(s)`` -- position of each foot relative to the CoM with
  ``theta = 0`` (m).  With pitch, ``r_foot - r_CM = R(theta) rho(s)``;
* ``inertia(s)`` and ``beta(s)`` -- the angular momentum about the CoM (sigma_CM, the
  third of the paper's conjugate momenta p_{z,s}) is ``sigma = inertia(s) thetadot +
  beta(s) sdot``: the composite inertia about the CoM, and the momentum that the shape
  change generates (kg m^2).

:class:`PostureMap` evaluates them with one Pinocchio pass (forward kinematics with
``v = dq/ds``, ``a = d2q/ds2`` and the centroidal map and its variation along ``dq/ds``),
together with their first (and for ``rho`` second) derivatives in ``s`` -- exactly, no
finite differences.  The zero dynamics (:mod:`hzd_pin.zero_dynamics`) combine them with
the closed-form planar rotation below.

Rotation about +y restricted to (x, z): ``R(theta) = [[cos, sin], [-sin, cos]]``, so a
positive pitch turns +z towards +x; ``dR/dtheta = R(theta) @ OMEGA``.
"""

from __future__ import annotations

import contextlib
import functools
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from .chebyshev import series_at, series_point
from .robot import FiveLinkRobot
from .virtual_constraints import VirtualConstraint

__all__ = ["Posture", "PostureMap", "PostureTable", "PostureCache", "rotation", "OMEGA"]

OMEGA = np.array([[0.0, 1.0], [-1.0, 0.0]])  # R(theta)^T dR/dtheta, planar generator
_WORLD = pin.LOCAL_WORLD_ALIGNED
_SIGMA_ROW = 4  # row of the y angular momentum in Pinocchio's 6 x nv centroidal map


def rotation(theta: float) -> np.ndarray:
    """R(theta) acting on (x, z) vectors: rotation by ``theta`` about +y."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, s], [-s, c]])


class Posture(NamedTuple):
    """Shape quantities at one phase value (see the module docstring). Units m, kg m^2.

    ``q``, ``dq``, ``ddq`` are Pinocchio-ordered 7-vectors of the posture and its s-
    derivatives with the root at the origin (x = z = pitch = 0).
    """

    s: float
    q: np.ndarray  # (7,) rad
    dq: np.ndarray  # (7,) rad per unit s
    ddq: np.ndarray  # (7,)
    rho_stance: np.ndarray  # (2,)
    drho_stance: np.ndarray  # (2,) per unit s
    ddrho_stance: np.ndarray  # (2,)
    rho_swing: np.ndarray
    drho_swing: np.ndarray
    ddrho_swing: np.ndarray
    inertia: float
    dinertia: float  # per unit s
    beta: float
    dbeta: float


class PostureMap:
    """Evaluates :class:`Posture` for one robot, stance leg and virtual constraint.

    Owns a private Pinocchio ``Data``; cheap to build (one per phase of a step).
    """

    def __init__(self, robot: FiveLinkRobot, constraint: VirtualConstraint, stance: int = 1):
        self.robot = robot
        self.constraint = constraint
        self.stance = stance
        self._model = robot.model
        self._data = robot.model.createData()
        st, sw = robot.legs if stance == 1 else robot.legs[::-1]
        self._foot_ids = (self._model.getFrameId(st.foot), self._model.getFrameId(sw.foot))
        # q_r in Pinocchio order and signs, in the power basis: q(s) = C @ [1, s, ..., s^M]
        M = constraint.degree
        C = np.zeros((robot.nq, M + 1))
        C[robot.qb_index(stance)] = robot.qb_sign(stance)[:, None] * constraint.power_coefficients
        k = np.arange(M + 1, dtype=float)
        self._C, self._C1, self._C2 = C, C[:, 1:] * k[1:], C[:, 2:] * (k[2:] * (k[2:] - 1.0))
        self._k = k

    def configuration(self, s: float, theta: float = 0.0) -> np.ndarray:
        """Pinocchio q of the posture at ``s`` with root translation 0 and pitch ``theta``."""
        q = self._C @ np.power(s, self._k)
        q[2] = theta
        return q

    def terms(self, s: float, rows) -> list:
        """Selected fields as plain floats (see :data:`STANCE_TERMS` etc.)."""
        return self.flat(s)[rows].tolist()

    def terms_at(self, s, rows) -> np.ndarray:
        """Selected fields at many phases ``s`` (N,), (len(rows), N)."""
        return self.flat_at(np.asarray(s, dtype=float).ravel())[:, rows].T

    def __call__(self, s: float) -> Posture:
        return _unflatten(s, self.flat(s))

    def flat_at(self, s) -> np.ndarray:
        """:meth:`flat` at many phases ``s`` (N,), (N, 37): the posture polynomials of all in one
        product each, then one Pinocchio pass per phase -- forward kinematics with ``v = dq/ds``,
        ``a = d2q/ds2`` (inside ``centerOfMass``), the CoM and both feet, the centroidal map and its
        variation -- whose results are only copied out, and the arithmetic on them for all phases
        at once (``dq``, ``ddq`` vanish on the root columns, so the products only see the joints).
        The CoM and the centroidal map are read through views of the ``Data``'s own storage, which
        Pinocchio overwrites in place (fetching them anew per pass was a fifth of its cost; the
        per-pass subtractions and products, now done once, a third of the rest)."""
        model, data = self._model, self._data
        s = np.atleast_1d(np.asarray(s, dtype=float))
        n = s.size
        powers = s[:, None] ** self._k  # (N, M + 1)
        out = np.empty((n, 37))
        out[:, 0:7], out[:, 7:14] = powers @ self._C.T, powers[:, :-1] @ self._C1.T
        out[:, 14:21] = powers[:, :-2] @ self._C2.T
        Q, DQ, DDQ = out[:, 0:7], out[:, 7:14], out[:, 14:21]
        com, vcom, acom = data.com[0], data.vcom[0], data.acom[0]
        sigma, dsigma = data.Ag[_SIGMA_ROW], data.dAg[_SIGMA_ROW]
        centre = np.empty((n, 3, 3))  # the CoM's (position, velocity, acceleration)
        feet = np.empty((n, 2, 3, 3))  # (stance, swing) x the same, of the foot
        rows = np.empty((n, 2, 7))  # the centroidal map's sigma row and its variation's
        placement, velocity, acceleration = pin.updateFramePlacement, pin.getFrameVelocity, \
            pin.getFrameClassicalAcceleration
        for k in range(n):
            q, dq = Q[k], DQ[k]
            pin.centerOfMass(model, data, q, dq, DDQ[k], False)
            c = centre[k]
            c[0], c[1], c[2] = com, vcom, acom
            for foot, fid in zip(feet[k], self._foot_ids):
                foot[0] = placement(model, data, fid).translation
                foot[1] = velocity(model, data, fid, _WORLD).linear
                foot[2] = acceleration(model, data, fid, _WORLD).linear
            pin.computeCentroidalMapTimeVariation(model, data, q, dq)
            r = rows[k]
            r[0], r[1] = sigma, dsigma
        # rho, drho/ds, d2rho/ds2 of the stance then the swing foot, (x, z) of each
        out[:, 21:33] = (feet - centre[:, None])[..., ::2].reshape(n, 12)
        out[:, 33], out[:, 34] = rows[:, 0, 2], rows[:, 1, 2]
        out[:, 35] = np.einsum("ni,ni->n", rows[:, 0], DQ)
        out[:, 36] = np.einsum("ni,ni->n", rows[:, 1], DQ) + np.einsum("ni,ni->n", rows[:, 0], DDQ)
        return out

    def flat(self, s: float) -> np.ndarray:
        """The fields of :class:`Posture` at ``s`` (all but ``s``) as one flat (37,) vector."""
        return self.flat_at([s])[0]


TABLE_DOMAIN = (-0.25, 1.25)  # phases of perturbed steps stay in here; beyond it the exact map is used
TABLE_TOL = 1e-13  # relative size of the dropped Chebyshev coefficients (round-off level)
# the first Lobatto grid (then doubled).  Measured, not adopted (session 10): from 16 the bundled
# gaits' tables converge at 33 points (49 from 24), 1/3 fewer Pinocchio samples per table, the step map
# within 4e-13 -- but the finite-difference Poincare map of the peat fixture moved from 8e-7 to 3e-6
# off the variational one (the table's derivative fields vs the derivative of its values)
TABLE_START_NODES = 24
TABLE_MAX_NODES = 192
TABLE_TAIL = 3  # trailing coefficients inspected for convergence
TABLE_FLOOR = 1e-9  # absolute scale floor: fields that vanish identically (root rows of q)


@functools.lru_cache(maxsize=8)
def _dct_terms(n: int):
    """The DCT-I's end weights (n + 1,) and ``T_k(u_j) = cos(pi j k / n)`` (n + 1, n + 1, symmetric)
    of the Lobatto grid of n (:meth:`PostureTable._fit`; made once per grid)."""
    weights = np.ones(n + 1)
    weights[[0, -1]] = 0.5
    j = np.arange(n + 1)
    T = np.cos(np.pi * np.outer(j, j) / n)
    weights.flags.writeable = T.flags.writeable = False
    return weights, T


class PostureTable:
    """A :class:`PostureMap` replaced by Chebyshev interpolants on a phase interval.

    Every field of :class:`Posture` is an analytic function of ``s`` (the Bézier posture
    composed with the multibody kinematics), so its Chebyshev interpolant converges
    geometrically.  The table samples the exact map at Chebyshev-Lobatto points
    ``cos(pi j / n)`` of ``domain`` -- nested under doubling, so a doubling evaluates only the
    new points -- doubling ``n`` until the trailing coefficients of every field fall
    below ``tol`` times the field's scale, and then evaluates all fields with one
    matrix-vector product -- several times faster than a Pinocchio pass, which is what the
    integrators spend their time on.  Outside ``domain`` it falls back to the exact map.

    Parameters
    ----------
    posture_map : PostureMap
    domain : (float, float)
        Phase interval to tabulate.
    tol : float
        Relative size of the neglected Chebyshev coefficients.
    near : PostureTable, optional
        A table of the same robot and stance at nearby Bezier coefficients: this one is made as
        ``near``'s plus the interpolant of the difference, on fewer points (:meth:`_near_fit`).
    """

    def __init__(self, posture_map: PostureMap, domain=TABLE_DOMAIN, tol: float = TABLE_TOL,
                 near: "PostureTable | None" = None):
        self.exact = posture_map
        self.constraint = posture_map.constraint
        self.domain = (float(domain[0]), float(domain[1]))
        self._center = 0.5 * (self.domain[0] + self.domain[1])
        self._half = 0.5 * (self.domain[1] - self.domain[0])
        self._blocks: dict = {}  # row selection (bytes) -> its coefficient rows, for terms()
        n = TABLE_START_NODES
        rows = self._sample(np.arange(n + 1), n)
        if near is not None and near.values is not None and near.domain == self.domain:
            rows, n = self._near_fit(near, rows, tol)
            if rows is None:
                return
        while True:
            coeffs, converged = self._fit(rows, tol)
            if converged or 2 * n > TABLE_MAX_NODES:
                break
            rows, n = self._refined(rows, n), 2 * n
        self._set(coeffs, converged, n + 1, rows)

    def _refined(self, rows, n: int) -> np.ndarray:
        """The samples ``rows`` at the n + 1 Lobatto points and the exact map at the new points of 2 n."""
        refined = np.empty((2 * n + 1, rows.shape[1]))
        refined[::2] = rows  # the points of n are the even points of 2 n
        refined[1::2] = self._sample(np.arange(1, 2 * n, 2), 2 * n)
        return refined

    def _set(self, coeffs, converged: bool, samples: int, values) -> None:
        self.nodes = coeffs.shape[1]  # the interpolant's coefficients per field (its degree + 1)
        self.samples = samples  # the exact map's evaluations it took (Pinocchio passes)
        self.converged = converged
        self.values = values  # the exact map at the nodes' Lobatto points (None: a difference table)
        self._coeffs = coeffs  # (n_rows, nodes)

    def _near_fit(self, near: "PostureTable", rows, tol: float):
        """The table as ``near``'s plus the interpolant of the difference of the two exact maps
        (``near``: a table of the same robot, stance and domain at nearby Bezier coefficients, e.g.
        one finite-difference step away).  The difference is small and as smooth as the posture,
        so its interpolant converges on fewer of ``near``'s Lobatto points (they are nested): the
        exact map is sampled at 25, 49, ... of them (``rows``: at the first 25) until the
        difference's trailing coefficients fall below ``tol`` times the scale of ``near``'s fields
        -- the absolute accuracy of a table made afresh.  Measured on the bundled gaits'
        finite-difference columns: the stance difference converges at 49 of 97 points (tails <=
        5e-15 of the scale; 1.8e-8 at 25), the flight one needs all 49 of 49.  Returns ``(None,
        None)`` when the table is set, else the samples so far and their grid, from which the
        table is made afresh."""
        n, m = near.nodes - 1, rows.shape[0] - 1
        if n % m or (n // m) & (n // m - 1):
            return rows, m  # not a doubling of the first grid: the points are not nested
        scale = np.maximum(np.abs(near._coeffs).max(axis=1), TABLE_FLOOR)
        while m < n:
            coeffs, converged = self._fit(rows - near.values[::n // m], tol, scale)
            if converged:
                total = near._coeffs.copy()
                total[:, :m + 1] += coeffs
                self._set(total, near.converged, m + 1, None)
                return None, None
            rows, m = self._refined(rows, m), 2 * m
        return rows, m

    def _sample(self, j, n: int) -> np.ndarray:
        """The flattened exact map at the Lobatto points ``j`` of ``n``, (len(j), n_rows)."""
        return self.exact.flat_at(self._center + self._half * np.cos(np.pi * np.asarray(j) / n))

    @staticmethod
    def _fit(rows, tol: float, scale=None):
        """Chebyshev coefficients of the values ``rows`` at the n + 1 Lobatto points (a DCT-I), and
        whether their trailing ones are below ``tol`` times ``scale`` (per field; default: their own
        largest, at least TABLE_FLOOR)."""
        n = rows.shape[0] - 1
        weights, T = _dct_terms(n)
        coeffs = (2.0 / n) * ((rows * weights[:, None]).T @ T)
        coeffs[:, [0, -1]] *= 0.5
        if scale is None:
            scale = np.maximum(np.abs(coeffs).max(axis=1), TABLE_FLOOR)
        tail = np.abs(coeffs[:, -TABLE_TAIL:]).max(axis=1)
        return coeffs, bool(np.all(tail <= tol * scale))

    def __call__(self, s: float) -> Posture:
        u = (s - self._center) / self._half
        if not -1.0 <= u <= 1.0:
            return self.exact(s)
        v = np.empty(self._coeffs.shape[0])
        series_point(self._coeffs, u, v)
        return _unflatten(s, v)

    def covers(self, *s) -> bool:
        """Whether the phases ``s`` are all inside the table's domain (the Chebyshev fit)."""
        return bool(np.all(np.abs((np.asarray(s, dtype=float) - self._center) / self._half) <= 1.0))

    def terms(self, s: float, rows) -> list:
        """Selected fields as plain floats: the integrators' fast path (:meth:`_block`)."""
        u = (s - self._center) / self._half
        if not -1.0 <= u <= 1.0:
            return self.exact.terms(s, rows)
        block = self._block(rows)
        T = np.empty(block.shape[0])
        series_point(block, u, T)
        return T.tolist()

    def _block(self, rows) -> np.ndarray:
        """The coefficient rows of a row selection, copied out once per selection and keyed by its
        contents (a slice made afresh per call, ``STANCE_TERMS[:2]``, finds its block again)."""
        key = np.asarray(rows).tobytes()
        block = self._blocks.get(key)
        if block is None:
            block = self._blocks[key] = np.ascontiguousarray(self._coeffs[rows])
        return block

    def terms_at(self, s, rows) -> np.ndarray:
        """Selected fields at many phases ``s`` (N,), (len(rows), N): the table's series at all of them
        in one compiled call (:func:`hzd_pin.chebyshev.series_at`), the exact map outside its domain."""
        s = np.asarray(s, dtype=float)
        u = (s - self._center) / self._half
        inside = np.abs(u) <= 1.0
        if inside.all():
            return series_at(self._block(rows), u)
        out = np.empty((len(rows), s.size))
        out[:, inside] = series_at(self._block(rows), u[inside])
        out[:, ~inside] = self.exact.terms_at(s[~inside], rows)
        return out


POSTURE_CACHE_SIZE = 6  # a Jacobian sweep reuses the two base phases; perturbed alphas are used once
# a table whose Bezier coefficients differ from a cached table's in one entry, by at most this (rad), is
# made as that table plus the difference (PostureTable's ``near``); finite-difference steps: 3e-6..1e-4 rad
NEAR_ALPHA = 1e-3


class PostureCache:
    """Posture maps and tables keyed by what they depend on: the Bézier coefficients and the
    stance leg (not the phase normalisation xi, which only maps x to s).  Least recently used
    entries are dropped beyond ``size``.  Owned by one optimization problem (not global)."""

    def __init__(self, size: int = POSTURE_CACHE_SIZE):
        self.size = size
        self._entries: dict = {}
        self.hits = self.misses = 0
        self._near_tables = False  # inside finite_differences()

    @contextlib.contextmanager
    def finite_differences(self):
        """Within it, a table one finite-difference step from a cached one (one Bezier coefficient
        moved, by at most NEAR_ALPHA) is made from it (:class:`PostureTable`'s ``near``): the
        optimizer's Jacobian columns (:meth:`hzd_pin.optimization.GaitProblem.jacobians`).  Outside
        it every table is made afresh, so that a point's tables do not depend on what was
        evaluated before it."""
        previous, self._near_tables = self._near_tables, True
        try:
            yield self
        finally:
            self._near_tables = previous

    def get(self, robot: FiveLinkRobot, constraint: VirtualConstraint, stance: int, tabulate: bool):
        """``(PostureMap, table or the map)`` for this robot, constraint and stance."""
        key = (id(robot), constraint.alpha.tobytes(), stance, tabulate)
        entry = self._entries.pop(key, None)
        if entry is None:
            self.misses += 1
            exact = PostureMap(robot, constraint, stance)
            near = self._near(key, constraint.alpha) if tabulate and self._near_tables else None
            entry = (exact, PostureTable(exact, near=near) if tabulate else exact)
        else:
            self.hits += 1
        self._entries[key] = entry  # most recent last
        while len(self._entries) > self.size:
            self._entries.pop(next(iter(self._entries)))
        return entry

    def _near(self, key, alpha) -> PostureTable | None:
        """The cached table made afresh (not itself a difference table) of the same robot and stance
        whose Bezier coefficients differ from ``alpha`` in exactly one entry, by at most NEAR_ALPHA
        (rad): the base of a finite-difference column's table (:class:`PostureTable`'s ``near``).
        The base counts as used (moved last), so that a Jacobian's columns keep it in the cache."""
        def is_base(other, table) -> bool:
            if (other[0], other[2], other[3]) != (key[0], key[2], key[3]) or table.values is None:
                return False
            if table.constraint.alpha.shape != alpha.shape:
                return False
            gap = np.abs(table.constraint.alpha - alpha)
            return np.count_nonzero(gap) == 1 and gap.max() <= NEAR_ALPHA

        found = next((other for other, (_, table) in reversed(self._entries.items()) if is_base(other, table)), None)
        if found is None:
            return None
        self._entries[found] = self._entries.pop(found)
        return self._entries[found][1]


_VECTOR_FIELDS = [(name, 7 if name in ("q", "dq", "ddq") else 2) for name in Posture._fields[1:10]]
_SCALAR_FIELDS = Posture._fields[10:]


# rows of the flattened posture used by the vector fields' fast paths
STANCE_TERMS = np.array([21, 22, 23, 24, 33, 35])  # rho_stance (2), drho_stance (2), inertia, beta
SWING_TERMS = np.array([27, 28])  # rho_swing
PITCH_TERMS = np.array([33, 35])  # inertia, beta
FOOT_TERMS = np.array([21, 22, 27, 28])  # rho_stance (2), rho_swing (2)
# rho_stance, drho_stance, ddrho_stance, inertia, dinertia, beta, dbeta
JACOBIAN_TERMS = np.array([21, 22, 23, 24, 25, 26, 33, 34, 35, 36])


def _flatten(P: Posture) -> np.ndarray:
    return np.concatenate([np.asarray(getattr(P, name), float) for name, _ in _VECTOR_FIELDS]
                          + [np.array([getattr(P, name) for name in _SCALAR_FIELDS], float)])


def _unflatten(s: float, v: np.ndarray) -> Posture:
    return Posture(s, v[0:7], v[7:14], v[14:21], v[21:23], v[23:25], v[25:27], v[27:29], v[29:31], v[31:33],
                   v[33], v[34], v[35], v[36])
