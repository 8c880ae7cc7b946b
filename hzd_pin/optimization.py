"""Gait optimization: the problem of eq. (24) by multiple shooting, solved with SLSQP or trust-constr.

``min CoT(x_opt)  s.t.  g(x_opt) = 0,  h(x_opt) >= 0``  with the decision vector of eq. (18)
(:class:`hzd_pin.shooting.ShootingLayout`).  Each evaluation integrates the two phases as
separate shooting segments (:class:`Segment`), each from its own initial state for its own
duration.  Written here with the convention ``h >= 0`` (the paper writes ``h < 0``).

Equalities ``g``:

* ``g1`` continuity through take-off and landing (incl. periodicity) -- see
  :mod:`hzd_pin.shooting`;
* hybrid invariance: the post-transition joint angles and rates lie on the next phase's
  zero-dynamics manifold (``q_b`` and ``qdot_b`` continuous at take-off; relabelled at
  landing; on rigid ground, the post-impact rates of the 7-DoF impact);
* ``g2`` speed, ``g3`` take-off guard, ``g4`` landing guard (eqs. 19-20).

Inequalities ``h`` over every cell of both segments (eqs. 21-22; minima between grid points): ``F_1z >= 0``, friction
cone ``mu F_1z - |F_1x| >= 0``, stance foot not above the ground in the SSP (compliant), swing
foot clear, knees not hyperextended, both feet clear in flight; on rigid ground the landing
impulse pushes and lies in the friction cone; on compliant ground the foot moves into the
ground at touchdown.

Contact ends (:meth:`GaitProblem.endpoint_rows`).  Where a guard or continuity forces a
path constraint to 0 -- ``F_z`` at take-off (g3), the stance foot at the surface at touchdown
and take-off on compliant ground, the trailing foot at take-off, the leading foot at landing
-- the row would be ``0 >= 0`` at the solution, or a pair ``+-F_x >= 0``: inequalities with
no interior, which stall an interior-point method.  Those rows are left out of the samples and
replaced by what the cone needs *near* the end: ``F_x = 0`` at take-off (an equality), and
the cone on the force *rates* at the contact ends, ``mu |dF_z/dt| >= |dF_x/dt|``.  Where the
normal law starts with zero slope (exponential and Hertz laws with ``nu > 1``:
``F_z ~ dz**nu``) while Silva's tangential spring grows linearly, that cone is the equality
``dF_x/dt = 0`` (to first order the foot does not slide relative to the ground as it lands
or leaves); where the normal force starts infinitely steep (Silva's ``dz**0.9`` damping) it
holds by itself and no row is added.

Derivatives are forward differences that exploit the shooting structure: a variable of the
SSP block (alpha_s, z_s+, t_s) re-integrates only the SSP segment, one of the flight block
only the flight segment (``x(z_f+)`` enters both phase normalisations, so it re-runs both).
"""

from __future__ import annotations

import dataclasses
import functools
import multiprocessing
import os
import pickle
import signal
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm
from scipy.optimize import BFGS, NonlinearConstraint, minimize
from threadpoolctl import threadpool_limits

from .errors import ParameterError
from .floquet import STABILITY_ROW_NAMES, STABILITY_ROWS, floquet_multipliers, monodromy_from_pieces, stability_margins
from .gait_builder import gauss_legendre_nodes, phase_work
from .ground import GROUND_KINDS, is_number
from .posture import SWING_TERMS, PostureCache
from .robot import GRAVITY
from .shooting import N_ALPHA, ShootingLayout
from .step import HybridRunner, StanceBatch, StepOptions
from .transitions import inelastic_impact

__all__ = ["OptimizationOptions", "GaitProblem", "OptimizationResult", "optimize_gait", "solve", "restore_feasibility",
           "initial_decision_vector", "decision_vector_from_gait", "gait_from_solution", "violations", "METHODS"]

# path constraints h1..h10: each phase is cut into CONSTRAINT_CELLS equal cells, each of CELL_POINTS
# grid intervals; a row is the minimum of one constraint over one cell, refined between grid
# points by the vertex of the parabola through the smallest value and its neighbours (the
# constraint then holds between samples too -- measured on a compliant SSP: the refined minimum
# is within 1.4e-5 m g of the minimum over a 20000-point grid, below it, i.e. conservative)
CONSTRAINT_CELLS, CELL_POINTS = 30, 4
# where a path constraint is active along an arc (not at an isolated minimum) the optimizer holds
# it at the grid points only, and it dips between them (the parabola through three zeros has no
# vertex).  Measured on a rigid 2.0 m/s |Lambda| <= 0.9 gait: the friction cone dipped to -3.4e-6
# (5e-4 N) between grid points, above the gait-file verifier's 1e-6 m g.  The rows therefore hold
# h >= PATH_BACKOFF (scaled; 7e-4 N of force, 50 nm of foot height), which covers such dips; the
# check's margin tolerance (1e-5) accepts points optimized without it.
PATH_BACKOFF = 5e-6
WORK_PANELS, WORK_POINTS = 10, 4  # Gauss-Legendre panels x points per phase for the CoT
# s: a Newton step on a guard shorter than this is not taken (_contact_piece); an integration over less
# is at round-off (eps t ~ 2e-17 at t ~ 0.1 s; LSODA returns nan for a span of 1e-300 s)
NEWTON_DT = 1e-15
FD_RELATIVE_STEP = 3e-5  # forward differences: ~sqrt(rtol) balances truncation O(h) and noise rtol/h (rtol 1e-9)
MIN_PHASE_DURATION = 0.02  # s; a phase shorter than this is not a phase of a running gait
FAILED_PENALTY = 1e3  # scaled residual returned where a segment cannot be integrated
FOOT_CLEARANCE = 0.0  # m; h9, h10 as written in the paper (>= 0): the flight feet end on the ground
FLOQUET_SCALE = 0.01  # h_Lambda's rows (floquet.stability_margins, ~ r - |Lambda| near the bound) in units of 0.01
# h_Lambda's Jacobian rows need the fundamental matrix of every perturbed segment (the variational
# equations: 56 % of a compliant Jacobian).  Where the bound is slack by more than this (in |Lambda|)
# the rows are not recomputed: they keep their last computed values (zero before the first), the other
# rows are exact (forward differences of plain segments) and so are h_Lambda's values at every point.
# Inside the margin, and whenever the bound is violated, the rows are computed as before.  Compliant
# ground only: the rigid stance's Phi is 2 x 2 and the row ~10 % of a Jacobian (measured 1.87 vs
# 1.70 s), not worth a path through stale rows
FLOQUET_LAZY_MARGIN = 0.05
# the secant rows (OptimizationOptions.floquet_row_refresh) only across a step at least this long in
# some scaled variable: its rank-1 term divides the rows' change by |dy|^2, so over steps shorter than
# the finite differences' (FD_RELATIVE_STEP) the integrator's noise in the rows would dominate it
SECANT_MIN_STEP = 10 * FD_RELATIVE_STEP
# m/s; the landing foot must approach the ground: at zero speed the landing is grazing (the
# guard's rate vanishes), the saltation matrix is undefined and perturbed steps miss the ground
MIN_TOUCHDOWN_SPEED = 0.05
GAIT_FILE_RTOL = 1e-12  # integrator tolerance of the orbit written to a gait file
ORBIT_RESOLVE_ABOVE = 1e-10  # |P(z) - z| of the polished point above which the file's orbit is re-solved
FILE_POLISH_ITERATIONS, FILE_POLISH_TOLERANCE = 6, 1e-9  # projected Newton at GAIT_FILE_RTOL before writing
# trust-constr starts from the restored (feasible to ~1e-10) point, so a small initial barrier
# parameter does not throw it back into the interior: measured on rigid 2 m/s, 60 iterations
# reach CoT 0.363 (default barrier 0.1: 0.60, still infeasible by 1e-2)
TRUST_CONSTR_OPTIONS = {"initial_tr_radius": 1.0, "initial_barrier_parameter": 1e-3, "initial_barrier_tolerance": 1e-3}
# stop the optimizer when it stalls: the CoT fell by less than STALL_RTOL (relative) over the last
# STALL_WINDOW iterations at a point within STALL_VIOLATION of feasibility (the polish then
# removes the rest: measured, it converges quadratically from 3e-2); trust-constr otherwise
# creeps to max_iterations
STALL_WINDOW, STALL_RTOL, STALL_VIOLATION = 15, 1e-3, 0.1
# SLSQP creeps along the constraints (measured, rigid 2 m/s: 0.5 % per 15 iterations for 80+
# iterations): a stall is less than 0.5 % over 20 iterations
SLSQP_STALL_WINDOW, SLSQP_STALL_RTOL = 20, 5e-3
# ... and (OptimizationOptions.stall_window / stall_rtol) SLSQP stops when its *best* iterate (the
# one that would be polished) has not improved by stall_rtol over stall_window iterations: measured
# on a rigid warm start 2.0 -> 2.1 m/s, the best CoT was 0.15828 at iteration 7, 0.15815 at 10 and
# 0.15803 at 15, while the iterates bounced (violations 1e-4..6e-2) and then left the feasible
# region (violation 2.7 from iteration 20) until the divergence stop at 27
WARM_FLOQUET_SLACK = 0.1  # a warm start this close to the Floquet bound goes straight to stage 2
WARM_RESTORE_ABOVE = 1e-3  # scaled violation of a warm start above which feasibility is restored first
# SLSQP safeguards: the best iterate is the most efficient one within BEST_VIOLATION (the polish
# converges quadratically from there); the run stops when DIVERGED_WINDOW iterations in a row
# are beyond DIVERGED_VIOLATION after a best iterate exists
BEST_VIOLATION, DIVERGED_VIOLATION, DIVERGED_WINDOW = 0.05, 1.0, 8
# restore_feasibility stops once the violation is below this multiple of the integrator's rtol and
# an iteration no longer halves it (measured, compliant warm start at rtol 1e-9: 1.3e-7 after 4
# iterations, then 12 more Jacobians creeping 2.8e-8 -> 1.0e-8 toward the 1e-10 target)
RESTORE_NOISE_FLOOR = 100.0
# ... and when RESTORE_STALL_WINDOW iterations reduced it by less than RESTORE_STALL_RTOL (measured,
# heuristic start on peat at 2 m/s: 2.93e-3 -> 2.78e-3 over iterations 31-40, the minimax LP at a
# balance of rows; SLSQP from there reached feasibility)
RESTORE_STALL_WINDOW, RESTORE_STALL_RTOL = 5, 0.1
# restoration steps (_feasibility_steps): the QP's minimum-norm step alone when it brings the
# linearised violation below this fraction of the current one, else the minimax LP step too; the LP
# leaves out inequality rows satisfied by more than FAR_INEQUALITY (scaled)
CONSISTENT_LINEARISATION, FAR_INEQUALITY = 1e-3, 1e3
# SLSQP exits that are breakdowns, not convergence (4 inequality constraints incompatible, 5/6
# singular matrix E/C in the LSQ subproblem, 7 rank-deficient equality subproblem, 8 positive
# directional derivative in the line search), and our divergence stop (DIVERGED_STATUS): optimize_gait
# restarts from the polished best point, with a fresh quasi-Newton Hessian
DIVERGED_STATUS = -1
SLSQP_BREAKDOWN, SLSQP_RESTARTS = (4, 5, 6, 7, 8, DIVERGED_STATUS), 3
POLISH_ITERATIONS = 60  # projected-Newton feasibility polish after the optimizer (restore_feasibility)
SSP_CONSTRAINTS = ("h1 normal force", "h2 friction cone, F_x <= mu F_z", "h2 friction cone, -F_x <= mu F_z",
                   "h3 stance foot in ground", "h4 swing foot clear (>= swing_clearance)", "h5 stance knee", "h6 swing knee")
FLIGHT_CONSTRAINTS = ("h7 knee 1", "h8 knee 2", "h9 trailing foot clear", "h10 leading foot clear")
RIGID_IMPACT_CONSTRAINTS = ("landing impulse normal", "landing impulse friction cone, P_x <= mu P_z",
                            "landing impulse friction cone, -P_x <= mu P_z")
# which path rows a contact end forces to zero (left out there; see endpoint_rows)
DEGENERATE_ROWS = {
    ("rigid", "ssp", "start"): (), ("rigid", "ssp", "end"): SSP_CONSTRAINTS[:3],
    ("compliant", "ssp", "start"): SSP_CONSTRAINTS[:4], ("compliant", "ssp", "end"): SSP_CONSTRAINTS[:3],
    "flight start": ("h9 trailing foot clear",), "flight end": ("h10 leading foot clear",),
}
FORCE_RATE_SCALE = 0.01  # s; force rates in units of m g per 10 ms
RATE_FD_STEP = 1e-6  # s; rigid ground: central difference of the contact force along the flow
# N/m; dF_z/d dz at dz = SURFACE_LIMIT_DZ (1e-300 m) classifies how a normal law starts: below
# ONSET_ZERO it starts flat (dz**nu, nu > 1: 1e-300**0.14 ~ 1e-43), above ONSET_INFINITE infinitely steep
ONSET_ZERO, ONSET_INFINITE = 1e-6, 1e20
METHODS = ("SLSQP", "trust-constr")  # scipy.optimize.minimize methods (OptimizationOptions.method)
# OptimizationOptions.objective_scale's default per ground kind.  Measured (session 21, one run per
# case -- SLSQP is deterministic --, |Lambda| <= 1, CoT of C = 1 / 10 / 100): rigid cold starts 2.0 m/s
# 0.1643 / 0.1443 / 0.1441, 2.6 m/s 0.2188 / 0.1922 / 0.1984, 3.2 m/s 0.2329 / 0.2175 / 0.2257, rigid
# warm start 2.0 -> 2.3 m/s 0.1769 / 0.1733 / 0.1712, every stage on its 60-iteration cap but 2.0 m/s's
# stage 2 at C = 10 / 100 (44 / 55); the 2.0 m/s cold start's wall time unchanged (median of 3, 2
# processes: 75.0 s at C = 10 against one run of 75.0 s at C = 1);
# peat cold start 2.0 m/s 0.1830 / 0.1871 (C on every stage; with 10 on its rigid stage only 0.1935,
# so _from_rigid uses the compliant problem's C there), warm 2.1 -> 2.0 m/s 0.1705 in 14
# iterations / 0.1692 in 42 (3.4x the time), warm 2.0 -> 2.3 m/s 0.1978 / 0.1923 (60 / 60)
OBJECTIVE_SCALE = {"rigid": 10.0, "compliant": 1.0}
RIGID_TOUCHDOWN_XI = -0.05  # m; cold start on rigid ground: CoM 5 cm behind the foot at touchdown


@dataclass(frozen=True)
class OptimizationOptions:
    """Solver settings (defaults in one place)."""

    # SLSQP by default -- measured on rigid ground at 2 m/s from the same cold start: SLSQP 60
    # iterations to CoT 0.184 (feasible after the polish); trust-constr 115 iterations to 0.406,
    # still 5e-3 infeasible (its interior point creeps along the many active path constraints)
    method: str = "SLSQP"
    # per optimizer stage; SLSQP creeps after ~50 (measured: the bundled gaits' stages ran 50-118), and a
    # cold compliant start runs three stages, so the default bounds the wall time (--max-iterations)
    max_iterations: int = 60
    tolerance: float = 1e-6  # trust-constr gtol / xtol; SLSQP ftol
    # SLSQP minimizes objective_scale * CoT.  Its quasi-Newton model starts from the identity
    # Hessian in the scaled variables, so this sets the length of its first steps; the capped
    # stages' result depends on it.  None (default): OBJECTIVE_SCALE of the ground kind (10 on
    # rigid ground, 1 on compliant ground; measured, see there); --objective-scale
    objective_scale: float | None = None
    # accept a point whose scaled max violation is below this: 10x the noise floor of the residuals
    # at the optimizer's rtol 1e-9 (measured ~1e-6); the gait file is then polished to 1e-9 at rtol 1e-12
    constraint_tolerance: float = 1e-5
    max_floquet: float | None = None  # h_Lambda (eq. 23): max |Lambda| <= this; None: unconstrained
    # m; h4: the swing foot's height over the SSP.  The paper writes h4 >= 0; with 0 the rigid 2 m/s
    # optima brush the ground with the swing foot (h4 active: 2e-9 m) and trip in the closed loop
    # at the paper's 20 % perturbation (measured, both gains), so the default keeps 2 cm
    swing_clearance: float = 0.02
    # h_Lambda holds max|Lambda| <= max_floquet - floquet_backoff: the gait file's orbit, re-solved
    # at rtol 1e-12, moved |Lambda| by ~1e-8 and check's strict max|Lambda| < bound then failed
    # points the optimizer left on the bound (measured: rigid 3.0 m/s, |Lambda| <= 0.8: 0.8000000x).
    # check judges the file against the bound itself (backoff 0)
    floquet_backoff: float = 1e-6
    # SLSQP stops when its best iterate improved the CoT by less than stall_rtol (relative) over the
    # last stall_window iterations (see SLSQP_STALL_WINDOW); stall_window 0: no such stop
    stall_window: int = 6
    stall_rtol: float = 1e-3
    # s; lower bound on t_flight (the paper has none; the optimizer then shortens the flight to
    # ~0.02 s, a gait that a perturbed closed loop may not lift off from in time)
    min_flight_time: float = 0.0
    step: StepOptions = field(default_factory=lambda: StepOptions(rtol=1e-9, atol=1e-11))
    verbose: int = 0
    # compliant ground, inside the bound: h_Lambda's rows by finite differences (the variational
    # equations in every SSP column: ~40 % of a Jacobian) in every floquet_row_refresh-th Jacobian,
    # by Broyden's secant update of the last rows in between (GaitProblem._secant_row), seeded only
    # by the previous Jacobian's rows when those were inside the bound too, and only across steps of
    # at least SECANT_MIN_STEP; outside the bound always exact; 1 (default): always exact.
    # Measured, peat 2 m/s, --jobs 2 (session 12), against 1: warm start 2.1 -> 2.0 m/s 41.3 s, CoT
    # 0.1751, 18 iterations; with 2 (this rule) 36.5 s, CoT 0.1762, 23 iterations (medians of 3); with
    # 2 before the seed / step rules 31.6 s, 0.1751, 18 -- but its 32-point sweep took 1553 s against
    # 1563 s (each point's SLSQP path moved: no net gain), and its cold start 310 s / CoT 0.1803
    # against 315 s / 0.1855 with a stage 2 that wandered outside the bound (|Lambda| up to 1.13).
    # Not faster where it counts, a changed path: not the default
    floquet_row_refresh: int = 1
    # compliant ground: the SSP block's Bezier and initial-state columns of a Jacobian integrated
    # together, one LSODA call on all of them (GaitProblem._batch_plan, _batched_columns); False
    # (default): one per column.  Measured (session 13, peat, a machine ~2x slower than session 12's):
    # one Jacobian 5.17 -> 3.71 s serial, 4.24 -> 3.47 s on 2 processes, its columns more accurate far from feasible (less so in the h_Lambda rows at the bundled gait, test_batched_ssp_columns_are_as_accurate_as_one_by_one) --
    # but the optimizer's path moves with them: warm start 2.1 -> 2.0 m/s 70.0 -> 135.2 s (18 -> 29
    # iterations, CoT 0.1750 -> 0.1738), the peat chain 2.0..2.3 m/s 584 -> 708 s of work (91 -> 126
    # iterations, 13 % less per iteration; CoT +0.2 % at 2.1, -0.6 % at 2.2, -3.2 % at 2.3 m/s).
    # Slower where the time targets are measured: not the default
    batch_columns: bool = False
    # processes that share the finite-difference columns of one Jacobian (this one + forked copies;
    # POSIX only, else 1).  1 in studies, whose workers are already one optimization per core
    jacobian_workers: int = 1

    def __post_init__(self):
        """One-line :class:`~hzd_pin.errors.ParameterError` for a setting out of range or of the wrong
        type (before any computation: a misspelt method used to fail after the warm start's restoration)."""
        if self.method not in METHODS:
            raise ParameterError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.max_floquet is not None and not (is_number(self.max_floquet) and 0.0 < self.max_floquet < np.inf):
            raise ParameterError(f"max_floquet must be a number > 0 (None: no stability constraint), got "
                                 f"{self.max_floquet!r}")
        for names, least in ((("max_iterations", "jacobian_workers", "floquet_row_refresh"), 1), (("stall_window",), 0)):
            for name in names:
                value = getattr(self, name)
                if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= least):
                    raise ParameterError(f"{name} must be an integer >= {least}, got {value!r}")
        for name in ("tolerance", "objective_scale", "constraint_tolerance"):
            value = getattr(self, name)
            if name == "objective_scale" and value is None:
                continue  # the ground kind's OBJECTIVE_SCALE
            if not (is_number(value) and 0.0 < value < np.inf):
                raise ParameterError(f"{name} must be a number > 0, got {value!r}")
        for name in ("swing_clearance", "floquet_backoff", "stall_rtol", "min_flight_time"):
            value = getattr(self, name)
            if not (is_number(value) and 0.0 <= value < np.inf):
                raise ParameterError(f"{name} must be a number >= 0, got {value!r}")
        if not isinstance(self.step, StepOptions):
            raise ParameterError(f"step must be a StepOptions, got {type(self.step).__name__}")


@functools.lru_cache(maxsize=64)
def _sample_times(duration: float):
    """``(grid, nodes, both)``: the times at which :meth:`GaitProblem._segment_from` samples a phase
    of ``duration`` -- the path constraints' grid (CONSTRAINT_CELLS x CELL_POINTS intervals) and the
    work quadrature's nodes (:func:`phase_work`'s, WORK_PANELS x WORK_POINTS) -- and both in one
    sorted array (:meth:`GaitProblem._segment`'s output times).  Read-only, made once per duration
    (most of a Jacobian's columns share the base point's phase durations)."""
    grid = np.linspace(0.0, duration, CONSTRAINT_CELLS * CELL_POINTS + 1)
    nodes = gauss_legendre_nodes(duration, WORK_PANELS, WORK_POINTS)[0]
    merged = np.sort(np.concatenate([grid, nodes]))
    grid.flags.writeable = merged.flags.writeable = False
    return grid, nodes, merged


@dataclass(frozen=True)
class Segment:
    """One phase integrated for a fixed duration, with everything the problem needs of it."""

    ok: bool
    message: str
    z_end: np.ndarray | None = None
    samples: np.ndarray | None = None  # path-constraint values (scaled, >= 0 feasible)
    positive_work: float = 0.0
    negative_work: float = 0.0
    sol: object = None  # dense output: the solve_ivp interpolant, or the flight's FlightArc
    phi: np.ndarray | None = None  # fundamental matrix over the segment (with the Floquet constraint)


class GaitProblem:
    """Eq. (24) for one robot, ground and target speed (objective, constraints, derivatives).

    Parameters
    ----------
    robot : FiveLinkRobot
    ground : CompliantGround | RigidGround
    speed : float
        Target average speed, m/s.
    options : OptimizationOptions
    """

    def __init__(self, robot, ground, speed: float, options: OptimizationOptions = OptimizationOptions()):
        if not (is_number(speed) and 0.3 <= speed <= 6.0):
            raise ParameterError(f"speed must be in [0.3, 6] m/s, got {speed!r}")
        if not isinstance(options, OptimizationOptions):
            raise ParameterError(f"options must be an OptimizationOptions, got {type(options).__name__}")
        if getattr(ground, "kind", None) not in GROUND_KINDS:
            raise ParameterError(f"ground must be a ground model (hzd_pin.ground.load_ground(...)), got {ground!r}")
        self.robot, self.ground, self.speed, self.options = robot, ground, float(speed), options
        self.kind = ground.kind
        self.layout = ShootingLayout(2 if self.kind == "rigid" else 6)
        self.mass = robot.mass
        self._cache: dict = {}
        self._postures = PostureCache()  # the base phases' tables survive a Jacobian sweep
        self._last_impact = (None, None)  # (key, value) of _impact
        self.evaluations = 0
        # h_Lambda's last computed Jacobian row, and how many Jacobians reused it (FLOQUET_LAZY_MARGIN)
        self._floquet_row: np.ndarray | None = None
        self.floquet_rows_reused = 0
        # (x, h_Lambda rows) of the last Jacobian whose rows (in _floquet_row) seed a secant update,
        # and how many secant updates since the last exact rows (OptimizationOptions.floquet_row_refresh)
        self._secant = None
        self._secant_age = 0
        self.floquet_rows_updated = 0
        m = self.mass
        L = self.layout
        # variable scales (typical sizes) and constraint scales
        self.x_scale = np.ones(L.size)
        self.x_scale[:2 * N_ALPHA] = 0.1  # rad
        self.x_scale[L.z_ssp] = [0.05, 20.0] if self.kind == "rigid" else [0.05, 0.05, 0.05, m * 0.2, m * 0.2, 0.5]
        self.x_scale[L.z_flight] = [0.05, 0.05, 0.05, 0.2, 0.2, 0.5]
        self.x_scale[[L.t_ssp, L.t_flight]] = 0.05
        self._dropped = {which: self._dropped_rows(which, names)
                         for which, names in (("ssp", SSP_CONSTRAINTS), ("flight", FLIGHT_CONSTRAINTS))}
        self._onset = self._onset_kinds()
        # on rigid ground the stance foot is pinned: h3 is identically 0, a row to keep (the
        # layout is the same on both grounds) but not to back off (0 >= PATH_BACKOFF never holds)
        self._backoff = {"ssp": np.array([0.0 if (self.kind == "rigid" and name.startswith("h3")) else PATH_BACKOFF
                                          for name in SSP_CONSTRAINTS]),
                         "flight": np.full(len(FLIGHT_CONSTRAINTS), PATH_BACKOFF)}

    def _dropped_rows(self, which: str, names) -> dict:
        """``{0: rows, -1: rows}``: indices of the path rows a contact end forces to zero at the
        phase's first / last instant (left out there; see :meth:`endpoint_rows`)."""
        out = {}
        for k, end in ((0, "start"), (-1, "end")):
            dropped = set(DEGENERATE_ROWS.get((self.kind, which, end), DEGENERATE_ROWS.get(f"{which} {end}", ())))
            if (self.kind, which, end) == ("compliant", "ssp", "end") and self._penetration_takeoff():
                dropped.add("h3 stance foot in ground")  # F_z = 0 exactly at the surface: the foot is there
            out[k] = np.array([i for i, name in enumerate(names) if name in dropped], dtype=int)
        return out

    def _penetration_takeoff(self) -> bool:
        from .zero_dynamics import TAKEOFF_GUARDS, _penetration_guard

        return self.kind == "compliant" and TAKEOFF_GUARDS[type(self.ground.normal)] is _penetration_guard

    def _onset_kinds(self) -> dict:
        """How the friction cone constrains the force rates at each contact end:
        ``"equality"`` (dF_x/dt = 0), ``"cone"`` (two rate inequalities) or ``None``."""
        if self.kind == "rigid":
            return {"touchdown": None, "takeoff": "cone"}  # after the impact F_z > 0; at take-off F_z -> 0 linearly
        from .ground import SURFACE_LIMIT_DZ

        slope = float(self.ground.normal.partials(SURFACE_LIMIT_DZ, 1.0)[0])  # dF_z/d dz at dz -> 0+, N/m
        surface = "equality" if slope < ONSET_ZERO else (None if slope > ONSET_INFINITE else "cone")
        return {"touchdown": surface, "takeoff": surface if self._penetration_takeoff() else "cone"}

    @property
    def objective_scale(self) -> float:
        """C of SLSQP's objective C * CoT: the option, else the ground kind's OBJECTIVE_SCALE."""
        c = self.options.objective_scale
        return OBJECTIVE_SCALE[self.kind] if c is None else float(c)

    # ------------------------------------------------------------- structure
    def duration_bounds(self) -> tuple[float, float]:
        """Lower bounds of (t_s, t_f), s."""
        return MIN_PHASE_DURATION, max(MIN_PHASE_DURATION, self.options.min_flight_time)

    def normalisation(self, x):
        L = self.layout
        x_to = x[L.z_flight][0]
        return (float(x[L.z_ssp][0]), float(x_to)), (float(x_to), float(x_to + x[L.z_flight][3] * x[L.t_flight]))

    def runner(self, x) -> HybridRunner:
        L = self.layout
        xi_s, xi_f = self.normalisation(x)
        return HybridRunner(self.robot, x[L.alpha_ssp].reshape(4, 7), x[L.alpha_flight].reshape(4, 7),
                            xi_s, xi_f, self.ground, self.options.step, postures=self._postures)

    def blocks(self):
        """Indices of the variables that move only the SSP, only the flight, or both."""
        L = self.layout
        idx = np.arange(L.size)
        ssp = np.r_[idx[L.alpha_ssp], idx[L.z_ssp], L.t_ssp]
        flight = np.r_[idx[L.alpha_flight], idx[L.z_flight][1:], L.t_flight]
        both = np.array([idx[L.z_flight][0]])
        return ssp, flight, both

    # -------------------------------------------------------------- segments
    def _segment(self, run: HybridRunner, which: str, z0, duration: float, variational: bool | None = None) -> Segment:
        """One phase for ``duration`` from ``z0``; with its fundamental matrix when ``variational``
        (default: when the problem has the Floquet bound)."""
        phase = run.ssp if which == "ssp" else run.flight
        method = run.ssp_method if which == "ssp" else self.options.step.flight_method
        if not duration > 0.0:
            return Segment(False, "non-positive phase duration")
        if variational is None:
            variational = self.options.max_floquet is not None
        n = phase.dim
        try:
            # the flight and the rigid stance in closed form where that applies (FlightArc, PinnedArc:
            # no integrator error in their columns); the compliant stance is integrated
            closed_form = getattr(phase, "arc", None)
            arc = closed_form(z0, duration) if closed_form is not None else None
            if arc is not None:
                dense, z_end, phi = arc, arc.y_end, (arc.phi if variational else None)
            else:
                # integrated through the times _segment_from samples (the path grid and the work
                # nodes, in one sorted list; the last is the end)
                times = _sample_times(float(duration))[2]
                Y, dense, _, message = run.integrate_at(phase, np.asarray(z0, float), times, method, variational)
                if Y is None:
                    return Segment(False, message)
                z_end = Y[:n, -1]
                phi = Y[n:, -1].reshape(n, n) if variational else None
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            return Segment(False, str(exc))
        return self._segment_from(run, which, dense, z_end, phi, duration)

    def _segment_from(self, run: HybridRunner, which: str, dense, z_end, phi, duration: float) -> Segment:
        """The :class:`Segment` of one phase from its integrated solution: ``dense(t)`` (the state, then
        Phi's entries, at times t), the end state and Phi; the path rows and the work quadrature."""
        phase = run.ssp if which == "ssp" else run.flight
        n = phase.dim
        try:
            times = _sample_times(float(duration))[0]
            values = self._path_constraints(run, which, dense(times)[:n])
            samples = self._cell_minima(which, values)
            positive, negative = phase_work(run, phase, dense, duration, WORK_PANELS, WORK_POINTS, exact=False)
            return Segment(True, "ok", z_end, samples, positive, negative, dense, phi)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            return Segment(False, str(exc))

    def _cell_minima(self, which: str, values) -> np.ndarray:
        """Rows of the path constraints from their values on the phase grid, (G+1, n_rows):
        the minimum over each cell, with the parabolic vertex between grid points (see
        CONSTRAINT_CELLS) less PATH_BACKOFF; cell-major, flattened."""
        values = np.array(values, dtype=float)
        for k, rows in self._dropped[which].items():
            values[k, rows] = np.inf  # forced to 0 by a contact end: not a constraint there
        refined = values.copy()
        left, mid, right = values[:-2], values[1:-1], values[2:]
        with np.errstate(invalid="ignore"):
            curvature = left - 2.0 * mid + right
            local_min = (mid <= left) & (mid <= right) & (curvature > 0.0) & np.isfinite(curvature)
            vertex = mid - (right - left) ** 2 / (8.0 * np.where(local_min, curvature, 1.0))
        refined[1:-1] = np.where(local_min, np.minimum(mid, vertex), mid)
        cells = [refined[c * CELL_POINTS:(c + 1) * CELL_POINTS + 1].min(axis=0) for c in range(CONSTRAINT_CELLS)]
        return (np.array(cells) - self._backoff[which]).ravel()

    def _path_constraints(self, run: HybridRunner, which: str, Z) -> np.ndarray:
        """h at the states ``Z`` (n, N) of one phase, scaled to O(1), feasible when >= 0
        (eqs. 21-22); (N, rows).  The contact force, the posture terms and q_b at all samples in one
        product each (the stance laws' and the pinned stance's array code)."""
        weight = self.mass * GRAVITY
        Z = np.asarray(Z, dtype=float)
        if which == "ssp":
            vc = run.vc_ssp
            if self.kind == "compliant":
                deformation = run.ssp.deformation_at(Z)  # CompliantStance.contact at all samples
                fx, fz = (np.asarray(f, dtype=float) for f in self.ground.force(*deformation))
                stance_z = -deformation[1]
                x, zc, theta = Z[0], Z[1], Z[2]
            else:
                geometry = run.ssp.geometry_at(Z[0])
                theta, zc = geometry[:2]
                _, xidd, _, zdd = run.ssp.accelerations_at(Z, geometry=geometry)
                fx, fz = self.mass * xidd, self.mass * (zdd + GRAVITY)  # RigidStance.contact_force
                stance_z = np.zeros(Z.shape[1])
                x = Z[0]
            rx, rz = run.ssp.posture.terms_at(vc.phase(x), SWING_TERMS)
            swing_z = zc - np.sin(theta) * rx + np.cos(theta) * rz
            q_b = vc.positions(x)
            # the friction cone |F_x| <= mu F_z as two smooth rows: at take-off F_z = 0 (g3) forces
            # F_x = 0, and the kink of |F_x| there spoils both the finite differences and Newton
            return np.column_stack([fz / weight, (self.ground.mu * fz - fx) / weight, (self.ground.mu * fz + fx) / weight,
                                    -stance_z / 0.01, (swing_z - self.options.swing_clearance) / 0.01, q_b[2] / 0.1,
                                    q_b[3] / 0.1])
        stance_foot, swing_foot = run.flight.foot_positions(Z)
        q_b = run.vc_flight.positions(Z[0])
        return np.column_stack([q_b[2] / 0.1, q_b[3] / 0.1, stance_foot[1] / 0.01,
                                (swing_foot[1] - FOOT_CLEARANCE) / 0.01])

    # ------------------------------------------------------------ evaluation
    def evaluate(self, x, segments=None, run: HybridRunner | None = None) -> dict:
        """Objective, equalities, inequalities (all scaled) at x; cached by x.  ``segments(run)``:
        the two segments instead of integrating them; ``run``: the point's runner if made already."""
        x = np.asarray(x, dtype=float)
        key = x.tobytes()
        if segments is None and key in self._cache:
            return self._cache[key]
        self.evaluations += 1
        L = self.layout
        own = segments is None and run is None  # only what evaluate() itself integrates is cached
        try:
            run = self.runner(x) if run is None else run
        except ValueError as exc:
            return self._failed(str(exc))
        if segments is None:
            seg_s = self._segment(run, "ssp", x[L.z_ssp], x[L.t_ssp])
            seg_f = self._segment(run, "flight", x[L.z_flight], x[L.t_flight])
        else:
            seg_s, seg_f = segments(run)
        out = self._assemble(run, x, seg_s, seg_f)
        out["segments"] = (seg_s, seg_f)
        if own:
            self._cache = {key: out}
        return out

    def _failed(self, message: str) -> dict:
        n_eq, n_in = self.sizes
        return {"ok": False, "message": message, "cot": FAILED_PENALTY, "eq": np.full(n_eq, FAILED_PENALTY),
                "ineq": np.full(n_in, -FAILED_PENALTY), "segments": None}

    @property
    def sizes(self):
        """(equality rows, inequality rows): counted from their names, the one list of the rows."""
        names_eq, names_in = _constraint_names(self)
        return len(names_eq), len(names_in)

    # ----------------------------------------------------------- contact ends
    def endpoint_names(self) -> tuple[list, list]:
        """Names of the contact-end rows (equalities, inequalities) of :meth:`endpoint_rows`."""
        eq = ["take-off tangential force F_1x = 0"]
        ineq = []
        for end in ("touchdown", "takeoff"):
            label = "touchdown" if end == "touchdown" else "take-off"
            if self._onset[end] == "equality":
                eq.append(f"{label} tangential force rate dF_1x/dt = 0")
            elif self._onset[end] == "cone":
                ineq += [f"{label} friction cone on rates, dF_1x/dt <= mu |dF_1z/dt|",
                         f"{label} friction cone on rates, -dF_1x/dt <= mu |dF_1z/dt|"]
        return eq, ineq

    def _force_and_rate(self, run: HybridRunner, z):
        """Stance-foot force (2,) and its time derivative (2,) at a contact end, the limit from
        inside the contact (N, N/s)."""
        if self.kind == "rigid":
            f = run.ssp(0.0, z)
            dF = (run.ssp.contact_force(z + RATE_FD_STEP * f) - run.ssp.contact_force(z - RATE_FD_STEP * f)) / (
                2.0 * RATE_FD_STEP)
            return run.ssp.contact_force(z), dF
        from .ground import SURFACE_LIMIT_DZ

        ssp = run.ssp
        D = ssp.linearization(z, with_deformation=True)[2]
        f = ssp.left_limit(z)  # the field in contact (dz -> 0+): the force law's branch at both ends
        dx, dz, dx_dot, dz_dot = ssp.contact(z).deformation
        rates = D @ f  # d/dt [dx, dz, dx_dot, dz_dot]
        # the tangential branch continued through the surface (smooth at dz = 0, where the ends sit)
        fx, fx_dx, fx_dz, fx_dxd = self.ground.tangential.in_contact(dx, dz, dx_dot)
        fz, fz_dz, fz_dzd = self.ground.normal.scalar(max(dz, SURFACE_LIMIT_DZ), dz_dot)
        return (np.array([fx, fz]), np.array([fx_dx * rates[0] + fx_dz * rates[1] + fx_dxd * rates[2],
                                              fz_dz * rates[1] + fz_dzd * rates[3]]))

    def endpoint_rows(self, run: HybridRunner, z_touchdown, z_takeoff):
        """The contact-end rows (scaled): ``F_1x = 0`` at take-off, and the friction cone on the
        force rates at touchdown (right limit) and take-off (left limit) -- see the module
        docstring.  Returns ``(eq, ineq)`` in the order of :meth:`endpoint_names`."""
        weight, mu = self.mass * GRAVITY, self.ground.mu
        rate_scale = weight / FORCE_RATE_SCALE
        takeoff_force, takeoff_rate = self._force_and_rate(run, z_takeoff)
        eq, ineq = [takeoff_force[0] / weight], []
        for end, z in (("touchdown", z_touchdown), ("takeoff", z_takeoff)):
            kind = self._onset[end]
            if kind is None:
                continue
            rate = takeoff_rate if end == "takeoff" else self._force_and_rate(run, z)[1]
            if kind == "equality":
                eq.append(rate[0] / rate_scale)
            else:
                bound = mu * abs(rate[1])
                ineq += [(bound - rate[0]) / rate_scale, (bound + rate[0]) / rate_scale]
        return np.array(eq), np.array(ineq)

    def _assemble(self, run: HybridRunner, x, seg_s: Segment, seg_f: Segment) -> dict:
        if not (seg_s.ok and seg_f.ok):
            return self._failed(seg_s.message if not seg_s.ok else seg_f.message)
        L, m = self.layout, self.mass
        z_s, z_f = x[L.z_ssp], x[L.z_flight]
        t_s, t_f = x[L.t_ssp], x[L.t_flight]
        try:
            z_f_plus = run.takeoff_map(seg_s.z_end)
            z_next, step_length = run.landing_map(seg_f.z_end)
            invariance, impact = self._invariance(run, seg_s.z_end, z_f, seg_f.z_end, z_s)
            end_eq, end_in = self.endpoint_rows(run, z_s, seg_s.z_end)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            return self._failed(str(exc))
        sc_f = self.x_scale[L.z_flight]
        sc_s = self.x_scale[L.z_ssp]
        guard_scale = 0.001 if self.kind == "compliant" and run.ssp._guard.__name__ == "_penetration_guard" else m * GRAVITY
        eq = np.concatenate([
            (z_f_plus - z_f) / sc_f,
            (z_next - z_s) / sc_s,
            [(self.speed - step_length / (t_s + t_f)) / 0.01],
            [run.ssp.takeoff_guard(seg_s.z_end) / guard_scale],
            [run.flight.landing_guard(seg_f.z_end) / 0.001],
            invariance,
            end_eq,
        ])
        ineq = np.concatenate([seg_s.samples, seg_f.samples, end_in, impact])
        max_abs = np.nan
        if self.options.max_floquet is not None and (seg_s.phi is None or seg_f.phi is None):
            ineq = np.append(ineq, np.full(STABILITY_ROWS, np.nan))  # a lazy Jacobian column (FLOQUET_LAZY_MARGIN)
        elif self.options.max_floquet is not None:
            try:
                z_to, phi_s = self._contact_piece(run, seg_s, t_s)
                z_ld, phi_f = self._landing_piece(run, seg_f)
                M = monodromy_from_pieces([run.saltation_landing(z_ld, surface=True), phi_s, run.saltation_takeoff(z_to),
                                           phi_f])
                floquet = floquet_multipliers(M, run.flight(0.0, z_ld))
            except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
                return self._failed(f"monodromy: {exc}")
            max_abs = floquet.max_abs
            # h_Lambda (23) as the smooth rows of stability_margins (the dominant pair's Jury
            # conditions), not bound - max|Lambda|: measured from the same start (cold peat 2 m/s,
            # stage 2), SLSQP's iterates bounced across the bound with the one non-smooth row
            # (|Lambda| 0.98 <-> 1.2, CoT 0.2185 after 60 iterations) and kept to it with these
            # (0.997-1.001 from iteration 20 on, CoT 0.1837)
            bound = self.options.max_floquet - self.options.floquet_backoff
            ineq = np.append(ineq, stability_margins(floquet.multipliers, bound) / FLOQUET_SCALE)
        positive = seg_s.positive_work + seg_f.positive_work
        cot = positive / (m * GRAVITY * max(step_length, 1e-3))
        return {"ok": True, "message": "ok", "cot": cot, "eq": eq, "ineq": ineq, "step_length": step_length,
                "max_abs": max_abs,
                "positive_work": positive, "negative_work": seg_s.negative_work + seg_f.negative_work}

    def _contact_piece(self, run: HybridRunner, seg: Segment, duration: float, newton: int = 4):
        """``(z, Phi)`` of the part of the SSP segment that is in contact: ``z`` where it meets its
        take-off guard, ``Phi`` from the touchdown crossing to there.  The monodromy's stance piece
        and take-off saltation (eq. 15) belong to the guard crossings, which the fixed-duration
        segment's ends are at only at a feasible point (the stance foot on the surface at
        touchdown, g3 = 0 at take-off).

        On compliant ground a segment end on the wrong side of the surface runs on the no-contact
        branch of the force law (the Silva tangential spring is off there), so its Phi and the
        saltation at its end are those of another vector field: max |Lambda| of the plain ends had
        kinks at feasible points (measured on the bundled 2.0 m/s peat gait: d|Lambda|/dt_s -13.1
        forward, -8.46 backward), and the forward-difference Floquet row mixed the two sides.  Here
        a piece beyond a crossing is cut off by Newton's method on the guard along the segment (the
        rate from the contact field continued, :meth:`CompliantStance.left_limit`; the times kept
        inside the segment; each step an integration of the stance field with Phi from the last
        iterate, none below NEWTON_DT), and a piece short of one is added by integrating the stance
        field from the segment's end on to it (one first-order step).
        On rigid ground the stance continues smoothly past take-off (the foot stays pinned,
        F_z < 0) and starts at the impact: the segment itself is used."""
        if self.kind == "rigid":
            return seg.z_end, seg.phi
        ssp, n = run.ssp, run.ssp.dim

        def to_guard(z):  # time to the guard's zero along the contact field, to first order
            rate = float(ssp.takeoff_guard_gradient(z) @ ssp.left_limit(z))
            return -ssp.takeoff_guard(z) / rate if rate != 0.0 else 0.0

        def to_crossing(z, phi, dt, t, lo, hi, steps):
            # (z, Phi) moved by up to `steps` Newton steps on the guard from the state z at time t of
            # the segment (dt: the first step), each step integrated from the last iterate, its times
            # kept in [lo, hi]
            for _ in range(steps):
                t_next = min(max(t + dt, lo), hi)
                if abs(t_next - t) <= NEWTON_DT:
                    break
                Y = run.integrate_at(ssp, z, [0.0, t_next - t], run.ssp_method, True)[0]
                if Y is None:
                    raise ArithmeticError("carrying the stance segment to its guard: the integration failed")
                z, phi, t = Y[:n, -1], Y[n:, -1].reshape(n, n) @ phi, t_next
                dt = to_guard(z)
            return z, phi

        # take-off: the guard falls through 0 (dt > 0: not there yet, one step on; dt < 0: past it,
        # Newton along the segment)
        dt = to_guard(seg.z_end)
        if dt > 0.0:
            z_to, phi = to_crossing(seg.z_end, seg.phi, dt, duration, -np.inf, np.inf, 1)
        else:
            z_to, phi = to_crossing(seg.z_end, seg.phi, dt, duration, 0.0, duration, newton + 1)
        # touchdown: the guard rises through 0 (dt > 0: the segment starts above the surface, Newton
        # along it; dt < 0: in the ground, one step back); Phi(T) Phi(0 -> t_c)^-1
        z0 = seg.sol(0.0)[:n]
        dt = to_guard(z0)
        if dt > 0.0:
            phi = np.linalg.solve(to_crossing(z0, np.eye(n), dt, 0.0, 0.0, duration, newton + 1)[1].T, phi.T).T
        elif dt < 0.0:
            phi = np.linalg.solve(to_crossing(z0, np.eye(n), dt, 0.0, -np.inf, np.inf, 1)[1].T, phi.T).T
        return z_to, phi

    def _landing_piece(self, run: HybridRunner, seg: Segment):
        """``(z, Phi)`` of the flight segment carried on (or back) to its landing guard, the swing
        foot at z = 0, where the landing saltation belongs (see :meth:`_contact_piece`).

        The flight field is smooth through the surface, but the landing state is not: a flight
        that ends below the surface lands with the foot already in the ground, where the normal
        law's ``F_z ~ dz^nu`` (nu = 1.14 on peat: a slope ``dz^0.14`` that vanishes only very
        slowly) enters the saltation, and one that ends above it lands at ``F_z = 0`` --
        measured on the bundled peat gait, d|Lambda|/dt_f +1.88 forward, +2.48 backward (now -2.47).  The flight
        is smooth, so one second-order Taylor step to the guard's zero suffices (``z + f dt +
        J f dt^2 / 2``, ``expm(J dt) Phi``; the guard is then zero to O(dt^2)).  Rigid ground: the
        impact map is smooth in the flight's end state, the end itself is used."""
        if self.kind == "rigid":
            return seg.z_end, seg.phi
        flight, z = run.flight, seg.z_end
        f = flight(0.0, z)
        rate = float(flight.landing_guard_gradient(z) @ f)
        if not rate < 0.0:  # not descending: no crossing to go to
            return z, seg.phi
        dt = -flight.landing_guard(z) / rate
        J = flight.jacobian(0.0, z)
        return z + f * dt + 0.5 * (J @ f) * dt**2, expm(J * dt) @ seg.phi

    def _invariance(self, run: HybridRunner, z_s_end, z_f0, z_f_end, z_s0):
        """Hybrid invariance residuals (16, scaled) and the impact/touchdown inequalities."""
        vc_s, vc_f = run.vc_ssp, run.vc_flight
        swap = [1, 0, 3, 2]  # relabelling R of eq. (10) on q_b
        # take-off: q_b and dq_b/dt continuous
        x_s, xd_s = self._x_and_rate(run, z_s_end)
        qs, dqs, _ = vc_s.reference(x_s)
        qf, dqf, _ = vc_f.reference(z_f0[0])
        res = [(qf - qs) / 0.01, (dqf * z_f0[3] - dqs * xd_s) / 0.1]
        # landing
        qf1, dqf1, _ = vc_f.reference(z_f_end[0])
        x_n, xd_n = self._x_and_rate(run, z_s0)
        qs0, dqs0, _ = vc_s.reference(x_n)
        res.append((qs0 - qf1[swap]) / 0.01)
        if self.kind == "compliant":
            res.append((dqs0 * xd_n - dqf1[swap] * z_f_end[3]) / 0.1)
            touchdown = run.ssp.contact(z_s0).deformation[3]  # penetration rate at touchdown
            extra = [(touchdown - MIN_TOUCHDOWN_SPEED) / 0.1]
        else:
            qdot, impulse = self._impact(run, z_f_end)
            res.append((dqs0 * qdot[0] - qdot[3:]) / 0.1)
            mu_n = self.ground.mu * impulse[1]
            extra = [impulse[1] / (self.mass * 0.1), (mu_n - impulse[0]) / (self.mass * 0.1),
                     (mu_n + impulse[0]) / (self.mass * 0.1)]
        return np.concatenate(res), np.array(extra)

    def _impact(self, run: HybridRunner, z_f_end):
        """``(qdot+ in paper coordinates, impulse)`` of the rigid landing impact at the flight's end
        state.  It depends on the flight alone: the last one is kept, so that a Jacobian's SSP columns
        (the base's flight segment) reuse the base's."""
        vc = run.vc_flight
        key = (vc.alpha.tobytes(), vc.xi_start, vc.xi_end, np.asarray(z_f_end, dtype=float).tobytes())
        if self._last_impact[0] != key:
            fs = run.flight.full_state(z_f_end)
            v_plus, impulse = inelastic_impact(self.robot, fs.q, fs.v, run.flight.swing_foot)
            _, qdot = self.robot.to_paper(fs.q, v_plus, stance=2)  # the landing leg is the new stance leg
            self._last_impact = (key, (qdot, impulse))
        return self._last_impact[1]

    def _x_and_rate(self, run: HybridRunner, z_s):
        if self.kind == "compliant":
            return z_s[0], z_s[3] / self.mass
        return z_s[0], z_s[1] / run.ssp.kappa(z_s[0])

    # ----------------------------------------------------------- derivatives
    def jacobians(self, x, base: dict | None = None):
        """Forward-difference gradient of the CoT and Jacobians of eq/ineq, by blocks (``base``:
        :meth:`evaluate` at ``x`` if the caller has it; the one-entry cache may hold another point).

        With ``options.jacobian_workers`` > 1 the columns are shared between this process and
        forked copies of it (:func:`_columns_in_fork`); every column is computed exactly as in
        the serial loop, so the result is the same to the last bit (the batched SSP columns'
        shared integration, ``options.batch_columns``, runs before the fork; each process carries
        on its own share of the columns from it)."""
        x = np.asarray(x, dtype=float)
        base = self.evaluate(x) if base is None else base
        n = self.layout.size
        bound = self.options.max_floquet
        # far inside the stability bound h_Lambda's row is reused (FLOQUET_LAZY_MARGIN): the
        # perturbed segments then need no fundamental matrices
        lazy = bool(bound is not None and self.kind == "compliant" and base["ok"]
                    and bound - base["max_abs"] > FLOQUET_LAZY_MARGIN)
        # inside the bound, between exact rows (every floquet_row_refresh-th Jacobian), a secant
        # update of the last ones from h_Lambda's exact values here (OptimizationOptions)
        refresh = self.options.floquet_row_refresh
        rows_here = base["ineq"][-STABILITY_ROWS:].copy() if base["ok"] and bound is not None else None
        inside = bool(bound is not None and base["ok"] and base["max_abs"] <= bound and np.all(np.isfinite(rows_here)))
        secant = bool(not lazy and inside and self.kind == "compliant" and refresh > 1 and self._secant is not None
                      and self._secant_age < refresh - 1
                      and np.max(np.abs((x - self._secant[0]) / self.x_scale)) >= SECANT_MIN_STEP)
        if lazy:
            self._secant = None  # a reused far-inside row is no seed: the next rows near the bound are exact
        lazy = lazy or secant
        if lazy:
            # the differences are taken against plain segments too (the variational integration
            # takes other steps: its end state differs by ~rtol, a bias of rtol / h in every column)
            L = self.layout
            plain = self.evaluate(x, segments=lambda run: (self._segment(run, "ssp", x[L.z_ssp], x[L.t_ssp], False),
                                                           self._segment(run, "flight", x[L.z_flight],
                                                                         x[L.t_flight], False)))
            lazy = plain["ok"]
            secant = secant and lazy  # else the columns below are variational: the exact rows
            base = plain if lazy else base
        variational = bound is not None and not lazy
        workers = min(self.options.jacobian_workers, n) if base["ok"] and _CAN_FORK else 1
        # the batched SSP columns' shared integration, before any fork: the children inherit it
        plan = self._batch_plan(x, base, variational)
        if workers <= 1:
            columns = self._columns(x, base, range(n), variational, plan)
        else:
            # the SSP columns re-integrate the stiff phase (~10x the cost of a flight column):
            # deal each block out in turn so that every process gets its share of both
            ssp, flight, both = self.blocks()
            order = np.concatenate([ssp, flight, both])
            shares = [order[k::workers] for k in range(workers)]
            global _FORK_TASK
            _FORK_TASK = (self, x, base, variational, plan)  # inherited by the forked children
            children = []
            try:
                # one BLAS thread per process while they share the columns (the children inherit
                # the limit): OpenBLAS's own threads on top of the processes oversubscribe the cores
                with threadpool_limits(limits=1, user_api="blas"):
                    for share in shares[1:]:
                        children.append(_fork_columns(share))
                    columns = self._columns(x, base, shares[0], variational, plan)
                    for share, forked in zip(shares[1:], children):
                        part = _received(*forked) if forked is not None else None
                        if part is None:
                            # no fork, or the child ended without its columns (the OOM killer, a signal,
                            # an exception: multiprocessing printed its traceback): its share here
                            warnings.warn("a --jobs process ended without its Jacobian columns "
                                          f"(exit code {forked[0].exitcode if forked else 'no fork'}); "
                                          "computed in the main process", RuntimeWarning, stacklevel=2)
                            part = self._columns(x, base, share, variational, plan)
                        else:
                            part, evaluations = part
                            self.evaluations += evaluations
                        columns.update(part)
            finally:
                _FORK_TASK = None
                for forked in children:  # after an exception here (e.g. Ctrl-C): no child outlives it
                    if forked is not None:
                        child, pipe = forked
                        pipe.close()
                        if child.is_alive():
                            child.kill()
                        child.join()
        g = np.array([columns[i][0] for i in range(n)])
        Je = np.column_stack([columns[i][1] for i in range(n)])
        Ji = np.column_stack([columns[i][2] for i in range(n)])
        if secant:
            Ji[-STABILITY_ROWS:] = self._secant_row(x, rows_here)
            self._secant_age += 1
            self.floquet_rows_updated += 1
        elif lazy:
            Ji[-STABILITY_ROWS:] = 0.0 if self._floquet_row is None else self._floquet_row
            self.floquet_rows_reused += 1
        elif bound is not None and base["ok"]:
            self._floquet_row = Ji[-STABILITY_ROWS:].copy()
            # exact rows inside the bound seed the next Jacobian's update; outside it, none
            seed = inside and np.all(np.isfinite(self._floquet_row))
            self._secant = (x.copy(), rows_here) if seed else None
            self._secant_age = 0
        return g, Je, Ji

    def _secant_row(self, x, rows) -> np.ndarray:
        """Broyden's update of the last h_Lambda rows (``_floquet_row``, in the scaled variables
        ``x / x_scale``) to the exact values ``rows`` at ``x``: the rows' change along the step is
        matched, the rest of the last rows kept."""
        x0, rows0 = self._secant
        J0 = self._floquet_row
        S = self.x_scale
        dy = (x - x0) / S
        Jy = J0 * S
        if dy @ dy > 0.0:
            Jy = Jy + np.outer(rows - rows0 - Jy @ dy, dy) / (dy @ dy)
        self._secant = (x.copy(), rows)
        self._floquet_row = Jy / S
        return self._floquet_row.copy()

    def _columns(self, x, base, indices, variational: bool | None = None, plan=None) -> dict:
        """``{i: (dCoT/dx_i, deq/dx_i, dineq/dx_i)}`` by forward differences; a variable of one
        shooting block re-integrates only that block's segment (with its fundamental matrix when
        ``variational``; without it h_Lambda's entries are NaN)."""
        L = self.layout
        if variational is None:
            variational = self.options.max_floquet is not None
        ssp_vars, flight_vars, _ = self.blocks()
        seg_s0, seg_f0 = base["segments"] if base["segments"] else (None, None)
        out_columns = self._batched_columns(plan, base, indices) if plan is not None else {}
        with self._postures.finite_differences():  # a column's tables from the base point's
            for i in indices:
                i = int(i)
                if i in out_columns:
                    continue
                xp, h = self._perturbed(x, i)
                if base["ok"] and i in ssp_vars:
                    out = self.evaluate(xp, segments=lambda run, xp=xp: (
                        self._segment(run, "ssp", xp[L.z_ssp], xp[L.t_ssp], variational), seg_f0))
                elif base["ok"] and i in flight_vars:
                    out = self.evaluate(xp, segments=lambda run, xp=xp: (
                        seg_s0, self._segment(run, "flight", xp[L.z_flight], xp[L.t_flight], variational)))
                else:
                    out = self.evaluate(xp, segments=lambda run, xp=xp: (
                        self._segment(run, "ssp", xp[L.z_ssp], xp[L.t_ssp], variational),
                        self._segment(run, "flight", xp[L.z_flight], xp[L.t_flight], variational)))
                out_columns[i] = ((out["cot"] - base["cot"]) / h, (out["eq"] - base["eq"]) / h,
                                  (out["ineq"] - base["ineq"]) / h)
        return out_columns

    def _perturbed(self, x, i: int):
        """``(x + h e_i, h)``: the forward-difference point of variable i (FD_RELATIVE_STEP)."""
        h = FD_RELATIVE_STEP * max(abs(x[i]), self.x_scale[i])
        xp = x.copy()
        xp[i] += h
        return xp, h

    def _batch_plan(self, x, base, variational: bool):
        """The shared part of the batched SSP columns (``options.batch_columns``, compliant ground,
        LSODA): the SSP block's Bezier and initial-state variables' points, steps and runners and
        their :class:`hzd_pin.step.StanceBatch` with the base point as column 0, or None."""
        L = self.layout
        if not (self.options.batch_columns and self.kind == "compliant" and base["ok"]):
            return None
        initial = set(np.arange(L.size)[L.z_ssp].tolist())
        # the initial-state columns first: they share the base point's posture table (PostureCache)
        chosen = sorted((int(i) for i in self.blocks()[0] if int(i) != L.t_ssp), key=lambda i: (i not in initial, i))
        points, steps = [x], [0.0]
        for i in chosen:
            xp, h = self._perturbed(x, i)
            points.append(xp)
            steps.append(h)
        try:
            with self._postures.finite_differences():
                runners = [self.runner(p) for p in points]
        except ValueError:
            return None
        if runners[0].ssp_method != "LSODA":
            return None
        batch = StanceBatch(runners, [p[L.z_ssp] for p in points], x[L.t_ssp], variational)
        return (chosen, points, steps, runners, batch) if batch.column(0) is not None else None

    def _batched_columns(self, plan, base, indices) -> dict:
        """The columns of :meth:`_columns` among ``indices`` that the batch ``plan`` (:meth:`_batch_plan`)
        has, differenced against the batch's own base column.  Columns it leaves out (or all, where
        its base fails) are not returned: :meth:`_columns` integrates them alone."""
        chosen, points, steps, runners, batch = plan
        seg_f0 = base["segments"][1]
        t_s = points[0][self.layout.t_ssp]

        def evaluate(k):
            dense, z_end, phi = batch.column(k)
            seg = self._segment_from(runners[k], "ssp", dense, z_end, phi, t_s)
            return self.evaluate(points[k], segments=lambda run: (seg, seg_f0), run=runners[k])

        wanted = set(int(i) for i in indices)
        todo = [(k, i) for k, i in enumerate(chosen, start=1) if i in wanted and batch.column(k) is not None]
        if not todo:
            return {}
        base_b = evaluate(0)
        if not base_b["ok"]:
            return {}
        out_columns = {}
        for k, i in todo:
            out, h = evaluate(k), steps[k]
            out_columns[i] = ((out["cot"] - base_b["cot"]) / h, (out["eq"] - base_b["eq"]) / h,
                              (out["ineq"] - base_b["ineq"]) / h)
        return out_columns


_CAN_FORK = "fork" in multiprocessing.get_all_start_methods()

_FORK_TASK = None  # (problem, x, base evaluation, variational, batch plan) of the Jacobian in progress, for the forked children


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _columns_in_fork(indices, pipe) -> None:
    """A forked child's share of :meth:`GaitProblem.jacobians` (the problem is inherited, not
    pickled), sent back through ``pipe``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it ends the children (jacobians)
    problem, x, base, variational, plan = _FORK_TASK
    before = problem.evaluations
    columns = problem._columns(x, base, indices, variational, plan)
    pipe.send((columns, problem.evaluations - before))
    pipe.close()


def _fork_columns(indices):
    """``(process, receiving end)`` of a forked child computing the columns ``indices`` (None where
    the fork fails: the OS out of processes or memory; the parent then computes them).  Plain
    processes and pipes rather than a pool: a ``multiprocessing.Pool`` waits forever for a child
    that died, and ``concurrent.futures``, which notices, cost ~0.1 s more per Jacobian
    (measured on peat, 2 processes, 4 alternated pairs beside another job: medians 1.45 vs 1.35 s)."""
    context = multiprocessing.get_context("fork")
    receive, send = context.Pipe(duplex=False)
    child = context.Process(target=_columns_in_fork, args=(indices, send), daemon=True)
    try:
        child.start()
    except OSError:
        receive.close()
        return None
    finally:
        send.close()  # the child's copy is the only writer left: its death ends the pipe
    return child, receive


def _received(child, pipe):
    """``(columns, evaluations)`` a forked child sent, or None if it ended first (the pipe ends
    without them).  An exception while waiting (Ctrl-C) leaves the child to the caller, which
    kills it: joining here would wait for its whole share.  (Not joining a child that sent its
    columns, so that the parent goes on during its teardown, was measured in session 25 and not
    kept: rigid cold start on 2 processes 26.2 / 26.6 / 26.9 s against 27.8 / 22.5 / 19.9 s with the
    join, alternated run by run.)"""
    try:
        part = pipe.recv()
    except (EOFError, OSError, pickle.UnpicklingError):
        part = None
    pipe.close()
    child.join()
    return part


@dataclass
class OptimizationResult:
    """Outcome of :func:`optimize_gait`."""

    success: bool
    message: str
    x: np.ndarray
    cot: float
    max_violation: float
    iterations: int
    evaluations: int
    wall_time: float
    worst_constraints: list  # (name, violation) of the most violated
    status: int = 0  # scipy's status of the run whose point this is; DIVERGED_STATUS: our divergence stop
    # the pipeline of :func:`solve`: one dict per optimizer stage (``iterations``, ``wall_time``
    # above are the last stage's), and the wall time of the whole pipeline (restorations included)
    stages: tuple = ()
    total_wall_time: float = float("nan")

    @property
    def total_iterations(self) -> int:
        """Optimizer iterations of all :attr:`stages`."""
        return sum(stage["iterations"] for stage in self.stages)


def _stage(name: str, result: "OptimizationResult") -> dict:
    """One entry of :attr:`OptimizationResult.stages`."""
    return {"stage": name, "iterations": result.iterations, "wall_time_s": result.wall_time,
            "cost_of_transport": result.cot, "converged": bool(result.success)}



def _constraint_names(problem: GaitProblem) -> tuple[list, list]:
    n_s = problem.layout.n_ssp
    eq = ([f"g1 take-off continuity [{i}]" for i in range(6)] + [f"g1 landing continuity [{i}]" for i in range(n_s)]
          + ["g2 speed", "g3 take-off guard", "g4 landing guard"]
          + [f"hybrid invariance take-off q_b[{i}]" for i in range(4)]
          + [f"hybrid invariance take-off qdot_b[{i}]" for i in range(4)]
          + [f"hybrid invariance landing q_b[{i}]" for i in range(4)]
          + [f"hybrid invariance landing qdot_b[{i}]" for i in range(4)])
    end_eq, end_in = problem.endpoint_names()
    eq += end_eq
    ineq = ([f"{n} (SSP cell {k})" for k in range(CONSTRAINT_CELLS) for n in SSP_CONSTRAINTS]
            + [f"{n} (flight cell {k})" for k in range(CONSTRAINT_CELLS) for n in FLIGHT_CONSTRAINTS])
    ineq += end_in
    ineq += (list(RIGID_IMPACT_CONSTRAINTS) if problem.kind == "rigid" else ["touchdown penetration rate >= 0.05 m/s"])
    if problem.options.max_floquet is not None:
        ineq += [f"h_Lambda stability rows ({row})" for row in STABILITY_ROW_NAMES]  # one group in check
    return eq, ineq


def violations(problem: GaitProblem, x, top: int = 5):
    """Max scaled violation and the ``top`` most violated constraints at x."""
    out = problem.evaluate(x)
    names_eq, names_in = _constraint_names(problem)
    v = np.concatenate([np.abs(out["eq"]), np.maximum(-out["ineq"], 0.0)])
    names = names_eq + names_in
    order = np.argsort(-v)[:top]
    return float(v.max()), [(names[i], float(v[i])) for i in order if v[i] > 0]


def initial_decision_vector(problem: GaitProblem, guess=None) -> np.ndarray:
    """Cold start: x_opt from the heuristic gait (hzd_pin.initial_guess), consistent with its
    phase normalisation.

    The touchdown state is put at ``x = xi_ssp[0]`` (compliant: the torso pitch is solved so
    that the stance foot is exactly at the touchdown point), the SSP is integrated until the
    CoM reaches ``xi_ssp[1]`` (its end state gives z_f+ and t_s), and the flight lasts until
    the ballistic CoM reaches ``xi_flight[1]``.  So the joint angles are continuous through
    both transitions (the heuristic's postures are) and take-off continuity holds; the
    optimizer's feasibility phase repairs the rest (guards, rates, periodicity).
    """
    from scipy.optimize import brentq

    from .initial_guess import heuristic_gait
    from .posture import rotation

    guess = heuristic_gait(problem.speed) if guess is None else guess
    run = HybridRunner(problem.robot, guess.alpha_ssp, guess.alpha_flight, guess.xi_ssp, guess.xi_flight,
                       problem.ground, problem.options.step)
    x_td, x_to = guess.xi_ssp
    m = problem.mass
    if problem.kind == "compliant":
        P = run.ssp.posture(0.0)
        theta = brentq(lambda th: x_td + (rotation(th) @ P.rho_stance)[0], -1.0, 1.0)
        z_s = np.array([x_td, -(rotation(theta) @ P.rho_stance)[1], theta, m * guess.xdot, m * guess.zdot,
                        P.inertia * 0.0 + P.beta * guess.xdot / run.vc_ssp.span])
    else:
        z_s = np.array([x_td, run.ssp.kappa(x_td) * guess.xdot])

    def reach(t, y):
        return y[0] - x_to

    reach.terminal, reach.direction = True, 1.0
    sol = run.integrate_phase(run.ssp, z_s, problem.options.step.t_max_ssp, run.ssp_method, False, events=[reach])
    if sol.status == -1:
        raise ValueError(f"the heuristic stance phase failed ({sol.message}); give an initial gait")
    if not len(sol.t_events[0]):
        raise ValueError("the heuristic stance phase does not reach its take-off position; give an initial gait")
    t_s = float(sol.t_events[0][0])
    z_f = run.takeoff_map(sol.y_events[0][0])
    t_f = (guess.xi_flight[1] - z_f[0]) / z_f[3]
    if not t_f > 0.0:
        raise ValueError("the heuristic flight phase does not move forward; give an initial gait")
    return problem.layout.pack(guess.alpha_ssp, guess.alpha_flight, z_s, z_f, t_s, t_f)


def _max_violation(out) -> float:
    """Max scaled violation of an evaluation; inf where the step failed (infeasible, not a crash)."""
    if not out["ok"]:
        return np.inf
    return float(max(np.abs(out["eq"]).max(), np.maximum(-out["ineq"], 0.0).max()))


def _linear_violation(eq, ineq, Je, Ji, d) -> float:
    """Max violation of the linearised constraints after the step ``d``."""
    return float(max(np.abs(eq + Je @ d).max(), np.maximum(-(ineq + Ji @ d), 0.0).max(initial=0.0)))


def _feasibility_steps(eq, ineq, Je, Ji, lower, upper) -> list:
    """Candidate steps of one restoration iteration in the box ``lower <= d <= upper``.

    First the minimum-norm solution of the linearised constraints, ``min |d|^2 / 2`` s.t.
    ``eq + Je d = 0``, ``ineq + Ji d >= 0`` (a QP, solved by SLSQP: its first iterate is the
    exact QP step, the objective's Hessian being the identity): Newton's step, quadratic near a
    regular feasible point.  Where the linearisation is inconsistent in the box, SLSQP returns a
    compromise -- often a good step (measured: the rigid cold start, 8 Jacobians to 1e-11), but
    not always (measured from the rigid optimum on peat: the linearised violation reduced by < 1 %,
    or d = 0; the restoration stalled at 27-37) -- so the step minimising the linearised *max*
    violation (:func:`_minimax_step`) is offered too; the caller keeps the better one.
    """
    from scipy.optimize import Bounds

    n = Je.shape[1]
    constraints = [{"type": "eq", "fun": lambda d: eq + Je @ d, "jac": lambda d: Je},
                   {"type": "ineq", "fun": lambda d: ineq + Ji @ d, "jac": lambda d: Ji}]
    res = minimize(lambda d: 0.5 * d @ d, np.clip(np.zeros(n), lower, upper), jac=lambda d: d, method="SLSQP",
                   constraints=constraints, bounds=Bounds(lower, upper),
                   options={"maxiter": 100, "ftol": 1e-15})
    d = np.clip(res.x, lower, upper) if np.all(np.isfinite(res.x)) else np.zeros(n)
    reached = _linear_violation(eq, ineq, Je, Ji, d)
    if res.success and reached <= CONSISTENT_LINEARISATION * _linear_violation(eq, ineq, Je, Ji, np.zeros(n)):
        return [d]
    # SLSQP's d ~ 0 (measured |d| 8e-14 from the rigid optimum on peat) is no candidate: the
    # line search would spend 10 simulations at the same point and shrink the trust region to nothing
    steps = [d] if np.abs(d).max() > 1e-8 * np.abs(upper).max() else []
    minimax = _minimax_step(eq, ineq, Je, Ji, lower, upper)
    if minimax is not None and _linear_violation(eq, ineq, Je, Ji, minimax) < reached:
        steps.append(minimax)
    return steps


def _minimax_step(eq, ineq, Je, Ji, lower, upper):
    """``argmin_d max(|eq + Je d|, -(ineq + Ji d))`` in the box (+ a 1e-6 |d|_1 tie-break), the
    linear programme of a sequential-linear-programming restoration, solved by HiGHS; ``None``
    if HiGHS fails.

    Inequality rows that stay satisfied anywhere in the box, and rows satisfied by more than
    :data:`FAR_INEQUALITY` (measured: a take-off force-rate row of 1e29 when take-off sat at the
    surface, whose Jacobian HiGHS rejects as a model error), are left out.
    """
    from scipy.optimize import linprog

    reach = np.abs(Ji) @ np.maximum(np.abs(lower), np.abs(upper))
    keep = np.isfinite(ineq) & (ineq < FAR_INEQUALITY) & (ineq - reach < 0.0)
    ineq, Ji = ineq[keep], Ji[keep]
    n = Je.shape[1]
    # variables [d+ (n), d- (n), t]: d = d+ - d-, the max violation t
    cost = np.concatenate([np.full(2 * n, 1e-6), [1.0]])
    A = np.vstack([np.hstack([Je, -Je, -np.ones((len(eq), 1))]),
                   np.hstack([-Je, Je, -np.ones((len(eq), 1))]),
                   np.hstack([-Ji, Ji, -np.ones((len(ineq), 1))])])
    b = np.concatenate([-eq, eq, ineq])
    bounds = ([(max(lo, 0.0), max(u, 0.0)) for lo, u in zip(lower, upper)]
              + [(max(-u, 0.0), max(-lo, 0.0)) for lo, u in zip(lower, upper)] + [(0.0, None)])
    res = linprog(cost, A_ub=A, b_ub=b, bounds=bounds, method="highs")
    return np.clip(res.x[:n] - res.x[n:2 * n], lower, upper) if res.success else None


def restore_feasibility(problem: GaitProblem, x0, max_iterations: int = 60, progress=None, tolerance: float = 1e-10,
                        keep_floquet: bool = False, stall_stop: bool = True):
    """Projected (Gauss-)Newton on the constraints ``g = 0, h >= 0`` in scaled variables: each
    iteration takes the minimum-norm step of the linearised constraints (equalities and *all*
    inequalities, so an inactive one is not driven across zero by the step) inside a trust
    region -- where that linearisation is inconsistent, also the minimax step, keeping the one
    that does better (:func:`_feasibility_steps`) -- with a backtracking line search on the max
    scaled violation.  Converges quadratically near a regular feasible point.  The cold-start phase before the optimizer
    and its final polish.  ``max_iterations`` counts Jacobian evaluations.  ``keep_floquet``: the
    stability bound h_Lambda is one of the constraints (the polish of an optimized point, which
    is near it); else it is left out.  Returns the restored x."""
    from dataclasses import replace

    if problem.options.max_floquet is not None and not keep_floquet:
        # restore g = 0, h >= 0 first: the Floquet bound (non-smooth, and huge far from an orbit)
        # would dominate; the optimizer imposes it afterwards
        problem = GaitProblem(problem.robot, problem.ground, problem.speed, replace(problem.options, max_floquet=None))
    S = problem.x_scale
    L = problem.layout
    lb = np.full(L.size, -np.inf)
    lb[[L.t_ssp, L.t_flight]] = np.array(problem.duration_bounds()) / S[[L.t_ssp, L.t_flight]]
    y = np.maximum(x0 / S, lb + 1e-9)
    radius = 1.0
    out = problem.evaluate(y * S)
    viol = _max_violation(out)
    jac_y, Je, Ji = None, None, None
    history = [viol]
    for iteration in range(1, max_iterations + 1):
        if progress is not None:
            progress({"iteration": iteration, "stage": "feasibility", "violation": viol, "cot": out["cot"],
                      "max_abs": float(out.get("max_abs", np.nan))})
        if viol <= tolerance or not out["ok"]:
            break
        if jac_y is None or not np.array_equal(jac_y, y):  # after a failed line search: same point
            _, Je, Ji = problem.jacobians(y * S, base=out)  # out: the evaluation at y (the cache may hold a trial)
            jac_y = y.copy()
        candidates = []  # (violation after the full step, order, step, evaluation)
        for d in _feasibility_steps(out["eq"], out["ineq"], Je * S, Ji * S, np.maximum(lb - y, -radius),
                                    np.full(L.size, radius)):
            trial = problem.evaluate((y + d) * S)
            candidates.append((_max_violation(trial), len(candidates), d, trial))
        if not candidates:
            break  # no step of the linearisation reduces the violation
        v_trial, _, d, trial = min(candidates, key=lambda c: c[:2])  # the full step that does best
        t = 1.0
        for k in range(10):  # backtracking t = 1, 1/2, ..., 1/512
            if k:
                t = 0.5**k
                trial = problem.evaluate((y + t * d) * S)
                v_trial = _max_violation(trial)
            if v_trial < (1.0 - 1e-4 * t) * viol:
                break
        else:
            radius = 0.25 * min(radius, np.abs(d).max())
            if radius < 1e-12:
                break
            continue
        if t == 1.0 and np.all(y + 2.0 * d >= lb):
            # the doubled step: where the max violation is a row that behaves like a double root
            # (measured: h_Lambda near its bound, each full Newton step halved it -- 23 iterations
            # from 1e-2 to 1e-7), 2 d lands on it; kept only if better
            doubled = problem.evaluate((y + 2.0 * d) * S)
            v_doubled = _max_violation(doubled)
            if v_doubled < v_trial:
                t, trial, v_trial = 2.0, doubled, v_doubled
        y, out, viol, progress_ratio = y + t * d, trial, v_trial, v_trial / viol
        history.append(viol)
        if viol < RESTORE_NOISE_FLOOR * problem.options.step.rtol and progress_ratio > 0.5:
            break  # at the integrator's noise floor Newton no longer converges: stop, don't creep
        window = history[-1 - RESTORE_STALL_WINDOW:]
        if stall_stop and len(window) > RESTORE_STALL_WINDOW and viol > (1.0 - RESTORE_STALL_RTOL) * window[0]:
            break  # stalled (no longer Newton-like): the optimizer takes it from here
        radius = min(2.0 * radius, 10.0) if t >= 1.0 else max(t * np.abs(d).max(), 1e-9)
    return y * S


def optimize_gait(problem: GaitProblem, x0, progress=None) -> OptimizationResult:
    """Solve eq. (24) from ``x0`` with scipy ``minimize`` (trust-constr or SLSQP).

    The solver works in scaled variables ``y = x / problem.x_scale``.  ``progress(info)``
    is called once per iteration with a dict (iteration, cot, violation).  When SLSQP breaks
    down early (its LSQ subproblem singular, no descent in its line search, or the divergence
    stop) and the polish makes its best point feasible, it is restarted from there with the
    iterations left (measured, heuristic start on peat_silva at 2 m/s: "Singular matrix C in
    LSQ subproblem" after 2 iterations at CoT 0.92; run again by hand from the polished point it
    went on to 0.185 in 60 iterations).
    """
    opts = problem.options
    result = _optimize_once(problem, x0, progress, opts.max_iterations, 0)
    for _ in range(SLSQP_RESTARTS):
        left = opts.max_iterations - result.iterations
        if not (opts.method == "SLSQP" and result.success and result.status in SLSQP_BREAKDOWN and left > 0):
            break
        if progress is not None:
            progress({"message": f"SLSQP stopped ({result.message}); restarting from the polished point"})
        again = _optimize_once(problem, result.x, progress, left, result.iterations)
        again = dataclasses.replace(again, wall_time=result.wall_time + again.wall_time)
        if not (again.success and again.cot <= result.cot):
            return dataclasses.replace(result, iterations=again.iterations, wall_time=again.wall_time,
                                       evaluations=again.evaluations)
        improved = again.cot < (1.0 - opts.stall_rtol) * result.cot
        result = again
        if not improved:
            break  # (status 8 is also SLSQP's exit at a noise-limited optimum: no more restarts)
    return result


def _optimize_once(problem: GaitProblem, x0, progress, max_iterations: int, first_iteration: int):
    """One scipy ``minimize`` run of :func:`optimize_gait`, its iterations numbered from
    ``first_iteration + 1``, then the best-iterate choice and the polish."""
    opts = problem.options
    S = problem.x_scale
    L = problem.layout
    state = {"jac_x": None, "jac": None, "iteration": first_iteration}

    def jac_at(y):
        if state["jac_x"] is None or not np.array_equal(state["jac_x"], y):
            if state["jac_x"] is not None and opts.method == "SLSQP":
                report(y)  # SLSQP asks for derivatives only at the point its line search accepted
            g, Je, Ji = problem.jacobians(y * S)
            state["jac_x"], state["jac"] = y.copy(), (g * S, Je * S, Ji * S)
        return state["jac"]

    def report(y):
        """``progress`` of an accepted iterate (SLSQP's callback sees the first trial point of each
        iteration instead: its full QP step, before the line search cuts it back)."""
        if progress is not None:
            out = problem.evaluate(y * S)
            progress({"iteration": state["iteration"], "cot": out["cot"], "violation": _max_violation(out),
                      "max_abs": float(out.get("max_abs", np.nan)), "time": time.perf_counter() - t0})

    # (OptimizationOptions.objective_scale; trust-constr unscaled: not measured with a scale)
    c = problem.objective_scale if opts.method == "SLSQP" else 1.0
    fun = lambda y: c * problem.evaluate(y * S)["cot"]  # noqa: E731
    eq = lambda y: problem.evaluate(y * S)["eq"]  # noqa: E731
    ineq = lambda y: problem.evaluate(y * S)["ineq"]  # noqa: E731
    lb = np.full(L.size, -np.inf)
    lb[[L.t_ssp, L.t_flight]] = np.array(problem.duration_bounds()) / S[[L.t_ssp, L.t_flight]]
    from scipy.optimize import Bounds

    bounds = Bounds(lb, np.full(L.size, np.inf))
    t0 = time.perf_counter()

    history = []
    best = {"cot": np.inf, "y": None}  # the most efficient iterate within BEST_VIOLATION of feasibility
    best_history = []  # best["cot"] after each iteration

    def callback(*args):
        # SLSQP (scipy's loop) calls this once per iteration at its first trial point -- the full QP
        # step, which the line search may then cut back -- and trust-constr at its accepted iterate.
        # The stops below judge those points (the divergence stop: the full steps keep landing far
        # outside, SLSQP's linearisation is wrong there and its line search creeps; measured on the
        # warm start 2.1 -> 2.0 m/s, 7 trial points at violation ~8 while the accepted point stayed at
        # CoT 0.17501, violation 6e-4); the best iterate is any evaluated point.  Progress reports
        # accepted iterates (report(), from jac_at for SLSQP)
        state["iteration"] += 1
        y = args[0]
        out = problem.evaluate(y * S)
        viol = _max_violation(out)
        if opts.method != "SLSQP":
            report(y)
        history.append((out["cot"], viol))
        if viol <= BEST_VIOLATION and out["cot"] < best["cot"]:
            best.update(cot=out["cot"], y=np.array(y, dtype=float))
        best_history.append(best["cot"])
        cots = [c for c, _ in history]
        window, rtol = (SLSQP_STALL_WINDOW, SLSQP_STALL_RTOL) if opts.method == "SLSQP" else (STALL_WINDOW, STALL_RTOL)
        stalled = (len(history) > window and viol <= STALL_VIOLATION
                   and cots[-1 - window] - cots[-1] < rtol * abs(cots[-1]))
        w = opts.stall_window
        if opts.method == "SLSQP" and w > 0 and len(best_history) > w and np.isfinite(best_history[-1 - w]):
            # ... at a near-feasible iterate: far outside, the best is stale because SLSQP is still
            # on its way back (measured: 6 iterates at violation 0.1-0.4 with CoT below the best)
            stalled = stalled or (viol <= BEST_VIOLATION
                                  and best_history[-1 - w] - best_history[-1] < opts.stall_rtol * best_history[-1])
        # SLSQP can leave the feasible region for good (measured: a step to violation 27 on rigid
        # ground from which it did not return): stop once it stays far out for a while
        diverged = (best["y"] is not None and len(history) >= DIVERGED_WINDOW
                    and all(v > DIVERGED_VIOLATION for _, v in history[-DIVERGED_WINDOW:]))
        state["diverged"], state["stalled"] = diverged, stalled
        return bool(stalled or diverged)

    def slsqp_callback(y):
        if callback(y):
            raise StopIteration  # scipy >= 1.11 ends SLSQP cleanly with the current iterate

    if opts.method == "trust-constr":
        constraints = [NonlinearConstraint(eq, 0.0, 0.0, jac=lambda y: jac_at(y)[1], hess=BFGS()),
                       NonlinearConstraint(ineq, 0.0, np.inf, jac=lambda y: jac_at(y)[2], hess=BFGS())]
        res = minimize(fun, x0 / S, method="trust-constr", jac=lambda y: jac_at(y)[0], hess=BFGS(),
                       constraints=constraints, bounds=bounds, callback=lambda y, info: callback(y),
                       options={"maxiter": max_iterations, "gtol": opts.tolerance, "xtol": 1e-10,
                                "verbose": opts.verbose, **TRUST_CONSTR_OPTIONS})
    else:
        constraints = [{"type": "eq", "fun": eq, "jac": lambda y: jac_at(y)[1]},
                       {"type": "ineq", "fun": ineq, "jac": lambda y: jac_at(y)[2]}]
        res = minimize(fun, x0 / S, method="SLSQP", jac=lambda y: c * jac_at(y)[0], constraints=constraints,
                       bounds=bounds, callback=slsqp_callback,
                       options={"maxiter": max_iterations, "ftol": opts.tolerance})
    x = res.x * S
    viol, worst = violations(problem, x)
    if best["y"] is not None and not (viol <= BEST_VIOLATION and problem.evaluate(x)["cot"] <= best["cot"]):
        x = best["y"] * S  # the last iterate is worse or farther out than the best one: polish that
        viol, worst = violations(problem, x)
    if viol > opts.constraint_tolerance and problem.evaluate(x)["ok"]:
        # the quasi-Newton SQP leaves small violations; a projected-Newton polish removes them
        # (it moves the point along the constraint manifold only as far as needed)
        polished = restore_feasibility(problem, x, max_iterations=POLISH_ITERATIONS, keep_floquet=True,
                                       stall_stop=False)  # nothing follows the polish
        if violations(problem, polished)[0] < viol:
            x = polished
            viol, worst = violations(problem, x)
    success = viol <= opts.constraint_tolerance and problem.evaluate(x)["ok"]
    message = res.message  # (scipy's for a callback stop: "`callback` raised `StopIteration`.")
    if state.get("diverged"):
        message = (f"the divergence stop: the last {DIVERGED_WINDOW} iterates were beyond violation "
                   f"{DIVERGED_VIOLATION:g}")
    elif state.get("stalled"):
        message = "the stall rule: the CoT no longer improved (OptimizationOptions.stall_window / stall_rtol)"
    return OptimizationResult(success, message, x, problem.evaluate(x)["cot"], viol,
                              state["iteration"], problem.evaluations, time.perf_counter() - t0, worst,
                              DIVERGED_STATUS if state.get("diverged") else int(getattr(res, "status", 0)))


# ------------------------------------------------------------- orchestration
def decision_vector_from_gait(problem: GaitProblem, gait) -> np.ndarray:
    """Warm start: x_opt from a gait file's parameters (any speed; the other ground too)."""
    from .gait import controller_parameters

    p = controller_parameters(gait)
    return _convert(problem, p.alpha_ssp, p.alpha_flight, p.z_ssp_plus, p.z_flight_plus, gait.t_ssp, gait.t_flight,
                    p.xi_ssp, p.xi_flight)


def _convert(problem: GaitProblem, alpha_s, alpha_f, z_s, z_f, t_s, t_f, xi_s, xi_f) -> np.ndarray:
    """x_opt for ``problem`` from a gait of either ground kind.

    From the other ground kind the stance state is converted at the same CoM state:
    compliant -> rigid ``L = sigma + z p_x - x p_z`` (angular momentum about the foot at the
    origin); rigid -> compliant the rigid stance lift (pitch, height, velocities).
    """
    z_s = np.asarray(z_s, float)
    m = problem.mass
    if problem.kind == "rigid" and len(z_s) == 6:
        x, zc, _, px, pz, sigma = z_s
        z_s = np.array([x, sigma + zc * px - x * pz])
    elif problem.kind == "compliant" and len(z_s) == 2:
        from .ground import RigidGround

        rigid = HybridRunner(problem.robot, alpha_s, alpha_f, xi_s, xi_f, RigidGround("rigid", problem.ground.mu),
                             problem.options.step)
        lifted = rigid.ssp.flight_state(z_s)
        z_s = np.array([lifted[0], lifted[1], lifted[2], m * lifted[3], m * lifted[4], lifted[5]])
    return problem.layout.pack(alpha_s, alpha_f, z_s, z_f, t_s, t_f)


def _file_violation(problem: GaitProblem, run: HybridRunner, x, z_star, step=None) -> float:
    """Max scaled constraint violation of the decision vector a gait file with the orbit through
    ``z_star`` gives (controller of ``x``; ``z_f+``, ``t_s``, ``t_f`` of the event-located step,
    as :func:`decision_vector_from_gait` reads them back); inf if the step fails.  ``step``: the
    step from ``z_star`` when already integrated."""
    step = run.step(z_star) if step is None else step
    if not step.success:
        return np.inf
    L = problem.layout
    x_file = problem.layout.pack(x[L.alpha_ssp], x[L.alpha_flight], z_star, step.z_flight_plus, step.t_ssp,
                                 step.t_flight)
    out = problem.evaluate(x_file)
    return _max_violation(out)


def gait_from_solution(problem: GaitProblem, x, result: OptimizationResult | None = None):
    """The gait file of an optimized decision vector: event-located step, Floquet, samples."""
    from . import __version__
    from dataclasses import replace

    from .gait_builder import build_gait
    from .stability import floquet_variational, periodic_orbit

    L = problem.layout
    # the file gets the orbit of the optimized controller solved tightly (Newton on the step
    # map at rtol 1e-12), so that its periodicity does not carry the optimizer's tolerance
    tight = GaitProblem(problem.robot, problem.ground, problem.speed,
                        replace(problem.options, step=replace(problem.options.step, rtol=GAIT_FILE_RTOL,
                                                              atol=GAIT_FILE_RTOL)))
    if result is not None and result.success:
        # polish the constraints at the file's tolerance: the optimizer's rtol leaves ~1e-6
        # mismatches of the joint rates that the gait file's own physics check would see
        x = restore_feasibility(tight, x, max_iterations=FILE_POLISH_ITERATIONS, tolerance=FILE_POLISH_TOLERANCE,
                                keep_floquet=True)
    run = tight.runner(x)
    z_star = x[L.z_ssp]
    first = run.step(z_star)
    residual = float(np.abs(first.z_next - z_star).max()) if first.success else np.inf
    if residual > ORBIT_RESOLVE_ABOVE:
        # re-solve only when the polished point is not periodic already: with a multiplier near 1
        # the fixed point is ill-determined along its eigenvector, and a root finder drifts along
        # it (measured: |Lambda| = 0.99997, z moved by ~1e-6 from a point periodic to 1e-12)
        # ... and the re-solved orbit is kept only if the gait file it makes satisfies the
        # constraints better (as hzd-pin check rebuilds x from the file): on the bound |Lambda| = 1
        # the drift along the multiplier-1 direction broke g2 and hybrid invariance by up to 8e-4
        # while the polished point held them to 1e-10 (measured on rigid 3.0 m/s)
        try:
            candidate, step, res = periodic_orbit(run, z_star)
            if res < residual and (_file_violation(tight, run, x, candidate)
                                   < _file_violation(tight, run, x, z_star, first)):
                z_star = candidate
        except ValueError:
            pass  # not periodic to the file's tolerance: check will say so
    floquet, step = floquet_variational(run, z_star)
    solver = {"optimizer": problem.options.method, "max_floquet": problem.options.max_floquet,
              "swing_clearance_m": problem.options.swing_clearance,
              "min_flight_time_s": problem.options.min_flight_time,
              "objective_scale": problem.objective_scale,
              "derivatives": "forward differences, block-sparse over the two shooting segments"
                             + ("" if problem.options.max_floquet is None or problem.kind == "rigid" else
                                f"; the h_Lambda rows reused while max |Lambda| is more than {FLOQUET_LAZY_MARGIN} "
                                "below its bound"
                                + ("" if problem.options.floquet_row_refresh <= 1 else
                                   f"; inside the bound computed once per {problem.options.floquet_row_refresh} "
                                   "Jacobians and Broyden-updated in between, exact outside it")),
              "stability_constraint": None if problem.options.max_floquet is None else
              "floquet.stability_margins: Jury conditions of the dominant multiplier pair + r - max|rest|",
              "package_version": __version__}
    if result is not None:
        solver.update({"iterations": result.iterations, "evaluations": result.evaluations,
                       "wall_time_s": result.wall_time, "constraint_violation": result.max_violation,
                       "status": "converged" if result.success else "infeasible", "message": str(result.message)})
        if result.stages:  # the whole pipeline of solve(); iterations / wall_time_s above: its last stage
            solver.update({"stages": [dict(stage) for stage in result.stages],
                           "iterations_total": result.total_iterations,
                           "wall_time_total_s": result.total_wall_time})
    gait = build_gait(run, step, problem.speed, floquet, solver)
    return gait, step, floquet


def solve(robot, ground, speed: float, options: OptimizationOptions = OptimizationOptions(), init=None,
          progress=None):
    """The whole pipeline of ``hzd-pin optimize``: ``(problem, OptimizationResult)``.

    Cold start (``init`` None): :func:`initial_decision_vector` (the heuristic gait) and
    :func:`restore_feasibility` -- on compliant ground the rigid-ground homotopy
    :func:`_from_rigid` --, then, when a stability bound is set, first the most efficient gait
    without it and then the bound from there (the bound alone from a cold start stalls).  Warm
    start: the gait ``init`` (a :class:`~hzd_pin.gait.Gait` or a gait file's path; any speed,
    either ground) through :func:`decision_vector_from_gait`.
    """
    from .gait import Gait, load_gait

    if isinstance(init, (str, os.PathLike)):
        init = load_gait(init)
    elif not (init is None or isinstance(init, Gait)):
        raise ParameterError(f"init must be a Gait, a gait file's path or None (cold start), got {type(init).__name__}")
    started = time.perf_counter()
    problem, result = _solve(robot, ground, speed, options, init, progress)
    return problem, dataclasses.replace(result, total_wall_time=time.perf_counter() - started)


def _solve(robot, ground, speed: float, options: OptimizationOptions, init, progress):
    """:func:`solve` without its wall clock."""
    from dataclasses import replace

    problem = GaitProblem(robot, ground, speed, options)
    if init is not None:
        x0 = decision_vector_from_gait(problem, init)
        free = GaitProblem(robot, ground, speed, replace(options, max_floquet=None))
        if violations(free, x0)[0] > WARM_RESTORE_ABOVE:
            # another speed or ground: first back onto g = 0, h >= 0 (measured: trust-constr from
            # the rigid gait on peat with the bound starts at violation ~1e2 and stalls)
            # a start near its bound goes straight to stage 2 (below): restore the bound with the rest,
            # else SLSQP starts outside it (measured, compliant 2.0 -> 2.1 m/s: |Lambda| 0.028 over
            # the bound after the restoration without it, and the SLSQP path from there depended on
            # 1e-8 details of the start)
            start = problem.evaluate(x0)
            near = bool(problem.options.max_floquet is not None and start["ok"]
                        and start["max_abs"] < problem.options.max_floquet + WARM_FLOQUET_SLACK)
            if progress is not None:
                progress({"message": "warm start: restoring feasibility first"
                                     + (" (with the stability bound)" if near else "")})
            x0 = restore_feasibility(problem, x0, progress=progress, keep_floquet=near)
        return problem, _bounded_after_free(problem, x0, progress, slack=WARM_FLOQUET_SLACK)
    before = ()  # the stages of the rigid-ground homotopy
    if problem.kind == "compliant":
        # rigid ground first, then continue to the compliant ground from that gait (measured at
        # 2 m/s on peat: the restoration from the heuristic stalls at violation 0.86 after 25
        # Jacobians; from the rigid optimum it reaches 3e-8 in 9)
        x0, before = _from_rigid(robot, ground, problem, options, progress)
    else:
        x0 = restore_feasibility(problem, initial_decision_vector(problem), progress=progress)
    result = _bounded_after_free(problem, x0, progress)
    return problem, replace(result, stages=before + result.stages)


def _from_rigid(robot, ground, problem: GaitProblem, options: OptimizationOptions, progress=None):
    """Cold-start homotopy: the most efficient rigid-ground gait of the same speed, converted to
    ``problem``'s compliant ground (:func:`_convert`) and restored to feasibility there.
    Returns ``(x0, the rigid stages)``."""
    from dataclasses import replace

    from .ground import RigidGround

    if progress is not None:
        progress({"message": "rigid ground first (homotopy to compliant ground)"})
    # the compliant problem's objective scale on the rigid stage too (measured, peat 2.0 m/s: with
    # the rigid ground's 10 the rigid stage ended at CoT 0.1475 instead of 0.1852, and the compliant
    # gait from it at 0.1935 instead of 0.1830)
    rigid, rigid_result = solve(robot, RigidGround("rigid", ground.mu), problem.speed,
                                replace(options, max_floquet=None, objective_scale=problem.objective_scale),
                                progress=progress)
    stages = tuple(dict(stage, stage=f"rigid ground first: {stage['stage']}") for stage in rigid_result.stages)
    if not rigid_result.success:
        if progress is not None:
            progress({"message": "the rigid gait did not converge: restoring the heuristic gait on the compliant "
                                 "ground instead"})
        return restore_feasibility(problem, initial_decision_vector(problem), progress=progress), stages
    L = rigid.layout
    x_r = rigid_result.x
    x0 = _convert(problem, x_r[L.alpha_ssp].reshape(4, 7), x_r[L.alpha_flight].reshape(4, 7), x_r[L.z_ssp],
                  x_r[L.z_flight], x_r[L.t_ssp], x_r[L.t_flight], *rigid.normalisation(x_r))
    if progress is not None:
        progress({"message": "compliant ground from the rigid gait: restoring feasibility first"})
    return restore_feasibility(problem, x0, progress=progress), stages


def _bounded_after_free(problem: GaitProblem, x0, progress=None, slack: float = -np.inf) -> OptimizationResult:
    """Stage 1, the most efficient gait without the stability bound, then the bound restored
    (:func:`restore_feasibility` with the h_Lambda row) and stage 2 with it (the bound alone from
    a cold start stalls).  Stage 1 is skipped when ``x0`` is within ``slack``
    of the bound (a warm start from a neighbouring stable gait); the default always runs it."""
    from dataclasses import replace

    bound = problem.options.max_floquet
    if bound is None:
        result = optimize_gait(problem, x0, progress=progress)
        return replace(result, stages=(_stage("optimize", result),))
    stages = []
    out = problem.evaluate(x0)
    if not (out["ok"] and out["max_abs"] < bound + slack):
        if progress is not None:
            progress({"message": "stage 1: the most efficient gait without the stability bound"})
        free = GaitProblem(problem.robot, problem.ground, problem.speed, replace(problem.options, max_floquet=None))
        first = optimize_gait(free, x0, progress=progress)
        stages.append(_stage("stage 1: without the stability bound", first))
        if first.success:
            x0 = first.x
        if progress is not None:
            progress({"message": f"stage 2: with max |Lambda| <= {bound} (restoring it first)"})
        # SLSQP started outside the bound diverged (measured, cold compliant start at 2 m/s: stage 1
        # ended at CoT 0.193 with the bound violated by 14 (scaled), stage 2's iterates reached
        # violation 1e8 within 10 iterations); the restoration with h_Lambda lands inside it
        x0 = restore_feasibility(problem, x0, progress=progress, keep_floquet=True)
    result = optimize_gait(problem, x0, progress=progress)
    stages.append(_stage(f"{'stage 2: ' if stages else ''}with max |Lambda| <= {bound}", result))
    return replace(result, stages=tuple(stages))
