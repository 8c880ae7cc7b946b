"""Closed-loop simulation of the full 7-DoF running model under the HZD controller (Sect. 4, 6.1.3).

The reduced model of :mod:`hzd_pin.step` *assumes* the outputs are held at zero.  This
module closes the loop on the full planar model (Pinocchio, the PX-PZ-RY root of
GAIT_FORMAT.md) and lets the physics decide: the controller, the ground and the events
are those of a real robot, so a gait file is tested for what it promises.

Controller (Sect. 4, eq. 11; [53, Sect. 9.3.2])
    Input-output feedback linearization of the current phase's outputs
    ``y = q_b - q_r(x)`` (eq. 11a in the SSP with ``alpha_ssp``, eq. 11b in flight with
    ``alpha_flight``), ``x`` the CoM's horizontal position relative to the touchdown point of
    the step's stance foot, normalised as in :mod:`hzd_pin.virtual_constraints`.  With
    ``x' = J_x v`` and ``x'' = J_x a + Jdot_x v`` (CoM Jacobian and drift) the outputs obey
    ``y'' = H a - q_r'' x'^2 - q_r' Jdot_x v`` with ``H = S - q_r' J_x``, and the torques ``u``
    solve, together with the equations of motion, ``y'' = -K_P y - K_D y'`` (the paper's PD
    of footnote 6, default ``K_P = K_D = 1000``).  Torques can be saturated
    (:attr:`SimulationOptions.torque_limit`); then ``y`` no longer follows the PD exactly.

Gains
    ``y'' + K_D y' + K_P y = 0`` has the poles ``(-K_D +- sqrt(K_D^2 - 4 K_P)) / 2``: with the
    paper's 1000/1000 they are -999 and -1.001 1/s, so output *position* errors decay with a
    1 s time constant, about five steps.  Measured on the bundled rigid gaits: with those gains
    the full-order loop is not stable (a period-2 mode grows from a 0.1 % perturbation; the
    20 % study ends after 8-9 steps, ``takeoff_at_touchdown``), while with both poles at -100
    1/s (``kp = 1e4, kd = 200``) it converges at about the zero dynamics' rate (per-step ratio
    0.903 vs the file's max |Lambda| = 0.893 in the linear regime).

Ground
    *Compliant*: every foot is a free point in the ground; both feet are checked at every
    instant.  A foot is in contact from the instant it reaches ``z = 0`` moving down (its
    touchdown point ``x_td`` is recorded there) until its take-off guard, the one of
    :data:`hzd_pin.zero_dynamics.TAKEOFF_GUARDS` (penetration 0 for the exponential and
    Hertz laws, ``F_z = 0`` for Silva's); while in contact the ground law of
    :mod:`hzd_pin.ground` acts on it with ``dx = x_foot - x_td`` (GAIT_FORMAT.md).
    *Rigid*: in the SSP the stance foot is pinned (``J a + Jdot v = 0``; the contact force
    and the torques are solved together); take-off when the constraint's normal force
    reaches 0 going down -- the guard of :class:`hzd_pin.zero_dynamics.RigidStance`,
    ``F_1z = 0`` -- and the landing is the plastic impact
    :func:`hzd_pin.transitions.inelastic_impact` of the landing foot.

Events and phases
    SSP -> flight at the stance foot's take-off; flight -> SSP when the swing foot reaches
    ``z = 0`` going down (landing): the legs swap roles (eq. 10) -- the state itself stays in
    world coordinates with physical legs (``foot1`` stays ``foot1``), only the controller's
    labels change.  Guards are masked for :data:`hzd_pin.step.GUARD_MASK` after a segment
    start, as in :mod:`hzd_pin.step`.  A swing foot that reaches the ground during the SSP is
    a landing on compliant ground (a double support both feet's laws handle) and a
    ``swing_strike`` failure on rigid ground (the rigid double support is not modelled);
    a stance foot that touches down again in flight is back in contact on compliant ground
    and a ``stumble`` on rigid ground.

Failures (:data:`STATUS`) end the run, and every one of them counts as a fall
(:attr:`Simulation.fell`): the robot stopped running.  The fall conditions proper: the hip
(torso frame) below :attr:`SimulationOptions.min_hip_height`, a knee or the torso's upper
end at or below the ground, no take-off or landing within
:attr:`SimulationOptions.t_max_phase`.

Distance to the periodic orbit (:class:`OrbitSection`)
    At every landing (after the impact on rigid ground) the state is relabelled so that the
    new stance foot plays the gait file's stance foot, shifted in x so that its touchdown
    point is where the file's is, and compared with the gait's first trajectory sample
    ``(q_0, v_0)`` in the weighted root-mean-square norm::

        d = sqrt( (1/14) sum_i ((x_i - x0_i) / scale_i)^2 ),     x = (q, v) in R^14,

    ``scale_i`` the peak-to-peak range of coordinate ``i`` over the gait's sampled step,
    floored at :data:`STATE_SCALE_FLOOR` (SI units).  So ``d = 1e-3`` means the coordinates
    are off by 0.1 % of how much they move during a step, in the mean square.  Both states
    lie on the landing section (swing foot at z = 0), so ``d`` measures the Poincare map's
    distance from its fixed point.  (The RMS rather than the largest entry: far from the
    orbit the largest entry switches between coordinates -- e.g. the post-impact swing-knee
    rate, an off-manifold component -- and is not monotone where the RMS is.)

Units: SI (m, s, rad, N, N m); forces on the feet in world axes.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dgesv

from .atomic import atomic_open
from .errors import HzdPinError, SimulationFormatError
from .gait import Gait, check_urdf_matches, controller_parameters, gait_to_dict, resolve_urdf_path
from .ground import CompliantGround, ground_from_dict
from .robot import GRAVITY, FiveLinkRobot
from .step import GUARD_MASK, METHODS, TOUCHDOWN_TOLERANCE, budgeted_solve_ivp, check_evaluation_budget, first_stepped_over
from .transitions import inelastic_impact, relabel
from .virtual_constraints import VirtualConstraint
from .zero_dynamics import TAKEOFF_GUARDS

__all__ = [
    "FORMAT",
    "PHASE_FLIGHT",
    "PHASE_SSP",
    "SLIP_TOLERANCE_BW",
    "STATE_SCALE_FLOOR",
    "STATUS",
    "VERSION",
    "ClosedLoop",
    "ClosedLoopState",
    "Mode",
    "OrbitSection",
    "Segment",
    "Simulation",
    "SimulationFormatError",
    "SimulationOptions",
    "initial_state",
    "load_simulation",
    "save_simulation",
    "simulate",
]

FORMAT = "hzd-pin.sim"  # value of the "format" key of a SIM.npz
VERSION = 1  # the one version this module reads and writes
PHASE_SSP, PHASE_FLIGHT = 0, 1  # values of Simulation.phase
FEET = ("foot1", "foot2")  # foot index 0 and 1 of the force / contact_x / stance arrays
NV = 7  # nq = nv of the five-link biped on the planar root
N_ACT = 4
STATE_SCALE_FLOOR = 1e-2  # m, rad, m/s, rad/s: the smallest per-coordinate scale of the orbit distance
SLIP_TOLERANCE_BW = 1e-6  # |Fx| - mu Fz above this many body weights is a slip (round-off at Fz -> 0)
TOP_FRAME = "torso_top"  # the torso's upper end (optional frame); with the knees it must stay above ground
STATUS = {
    "ok": "all requested steps completed",
    "fell": "a knee or the torso touched the ground, or the hip dropped below min_hip_height",
    "no_takeoff": "the stance phase reached t_max_phase without take-off",
    "no_landing": "the flight phase reached t_max_phase without landing",
    "swing_strike": "the swing foot struck the rigid ground during the stance phase (a trip)",
    "stumble": "the stance foot touched the rigid ground again during flight",
    "takeoff_at_touchdown": "at the start of a stance phase the rigid ground would have to pull the foot (F_z < 0)",
    "phase_out_of_range": "the phase variable left SimulationOptions.phase_range (posture extrapolated far)",
    "excessive_penetration": "a foot sank deeper than SimulationOptions.max_penetration",
    "integration_failure": "the integrator failed",
}
# integrator per ground kind and phase when SimulationOptions leaves it None.  The closed loop is
# stiff in every phase -- the PD of footnote 6 puts an output mode at -K_D ~ -1000 1/s (the other at
# -K_P/K_D ~ -1 1/s) -- so, unlike the reduced model (hzd_pin.step), an implicit/multistep method
# wins in flight too.  Measured (one perturbed step of rigid_2.0_floquet0.9, rtol = atol = 1e-10,
# 2-core machine): LSODA/LSODA 0.58 s, LSODA/DOP853 0.92 s, DOP853/DOP853 1.92 s, Radau/Radau
# 3.15 s, RK45/RK45 2.17 s, all agreeing on the landing distance to 5e-10; compliant (one SSP of
# the heuristic controller on peat): LSODA 1.1 s, DOP853 1.2 s, Radau 4.0 s.
DEFAULT_METHODS = {
    "compliant": {"ssp": "LSODA", "flight": "LSODA"},
    "rigid": {"ssp": "LSODA", "flight": "LSODA"},
}
# exceptions of a solve at a state where the closed loop is undefined (singular decoupling matrix)
ERRORS_AS_FAILURES = (ValueError, ArithmeticError, RuntimeError, np.linalg.LinAlgError)
# dense-output samples per segment scanned for an event the integrator stepped over (_stepped_over)
EVENT_SCAN = 200


def _stepped_over(sol, funs, t0: float, fired=None):
    """The earliest terminal-event crossing of a segment that solve_ivp stepped over, or None:
    :func:`hzd_pin.step.first_stepped_over` (the reduced model's scan) of the event functions
    ``funs`` at EVENT_SCAN points of the segment after ``t0``, up to the first detected event of
    ``fired`` (sorted ``(t, k)``; default: from ``sol.t_events``) or the segment's end.  Returns
    ``(t, k, y)``."""
    if fired is None:
        fired = sorted((float(te[0]), k) for k, te in enumerate(sol.t_events) if len(te))
    t_hi = fired[0][0] if fired else float(sol.t[-1])
    times = np.linspace(t0, t_hi, EVENT_SCAN + 1)[1:]
    if t_hi <= t0 or times.size < 2:
        return None
    return first_stepped_over(sol, funs, times, bool(fired), 1e-14)


def _solve(K, b) -> np.ndarray:
    """x with K x = b (LAPACK gesv, without numpy.linalg.solve's per-call overhead)."""
    _, _, x, info = dgesv(K, b)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular closed-loop system (LAPACK gesv info {info}): the decoupling "
                                    "matrix of the outputs is not invertible at this state")
    return x


# ----------------------------------------------------------------------------------------
# Options
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SimulationOptions:
    """Controller gains and numerical settings of a closed-loop run (defaults in one place).

    Attributes
    ----------
    kp, kd : float
        PD gains of ``y'' = -kp y - kd y'`` (1/s^2, 1/s); paper footnote 6: 1000, 1000.
    torque_limit : float, sequence of 4 floats, or None
        Symmetric saturation ``|tau_j| <= limit_j`` (N m) of the joints in Pinocchio model
        order (:attr:`Simulation.joint_names`); None: unlimited.
    rtol, atol : float
        solve_ivp tolerances.
    ssp_method, flight_method : str or None
        solve_ivp method of each phase; None: :data:`DEFAULT_METHODS` of the ground kind.
    samples_per_phase : int
        Dense-output samples of every integration segment, both ends included (>= 100).
    t_max_phase : float
        s; a stance phase without take-off or a flight without landing for this long is a fall.
    min_hip_height : float
        m; the hip (torso frame) below this is a fall (the legs are 0.6 m, the nominal hip
        height about 0.57 m).
    max_penetration : float
        m; compliant ground: a foot deeper than this is a failure (as StepOptions).
    phase_range : (float, float)
        The phase variable outside this range is a failure (as StepOptions).
    evaluation_budget : int
        Right-hand-side evaluations x 42 (the state's 14 values count as
        :data:`hzd_pin.step.BUDGET_MIN_SIZE`) of one integration segment beyond which the run ends
        as an ``integration_failure`` (as :attr:`hzd_pin.step.StepOptions.evaluation_budget`).
    """

    kp: float = 1000.0
    kd: float = 1000.0
    torque_limit: object = None
    rtol: float = 1e-10
    atol: float = 1e-10
    ssp_method: str | None = None
    flight_method: str | None = None
    samples_per_phase: int = 100
    t_max_phase: float = 1.0
    min_hip_height: float = 0.3
    max_penetration: float = 0.05
    phase_range: tuple = (-0.5, 1.5)
    evaluation_budget: int = 8_000_000

    def __post_init__(self):
        for name in ("kp", "kd"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("ssp_method", "flight_method"):
            value = getattr(self, name)
            if value is not None and value not in METHODS:
                raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(METHODS)}")
        if not (0 < self.rtol < 1 and self.atol > 0):
            raise ValueError("rtol must be in (0, 1) and atol > 0")
        if int(self.samples_per_phase) < 100:
            raise ValueError(f"samples_per_phase must be >= 100, got {self.samples_per_phase}")
        if not self.t_max_phase > 0:
            raise ValueError(f"t_max_phase must be > 0 s, got {self.t_max_phase}")
        check_evaluation_budget(self.evaluation_budget)
        if self.torque_limit is not None:
            limit = np.broadcast_to(np.asarray(self.torque_limit, dtype=float), (N_ACT,)).copy()
            if not np.all(limit > 0):
                raise ValueError(f"torque_limit must be > 0 N m for every joint, got {self.torque_limit!r}")
            object.__setattr__(self, "torque_limit", tuple(limit.tolist()))


# ----------------------------------------------------------------------------------------
# Closed-loop dynamics
# ----------------------------------------------------------------------------------------
class Mode(NamedTuple):
    """The discrete state of the hybrid run (constant over an integration segment).

    ``anchors[i]`` is the x of foot i's current touchdown point (m, world) while it is in
    contact, nan otherwise; on rigid ground only the pinned stance foot has one.
    """

    step: int  # index of the step (SSP + flight, ends at a landing)
    stance: int  # 0 = foot1, 1 = foot2: the leg that touched down at the step's start
    phase: int  # PHASE_SSP or PHASE_FLIGHT
    x_touchdown: float  # m, touchdown point of the stance foot: origin of the phase variable
    anchors: tuple  # (2,) m


class ClosedLoopState(NamedTuple):
    """Everything the closed loop computes at one (q, v, mode)."""

    a: np.ndarray  # (7,) Pinocchio acceleration
    u: np.ndarray  # (4,) actuator torques, paper q_b order and signs of the current stance leg, N m
    tau: np.ndarray  # (4,) torques about the URDF joints in model order, N m
    force: np.ndarray  # (2, 2) [Fx, Fz] on foot1, foot2, world axes, N
    y: np.ndarray  # (4,) outputs (eq. 11), rad
    ydot: np.ndarray  # (4,) rad/s
    s: float  # phase variable
    feet: np.ndarray  # (2, 2) world [x, z] of foot1, foot2, m
    feet_velocity: np.ndarray  # (2, 2) m/s


@dataclass(frozen=True)
class _Leg:
    """Per stance leg: output selection, actuation, names."""

    S: np.ndarray  # (4, 7): q_b = S q (paper order and signs)
    B: np.ndarray  # (7, 4) = S^T: generalized force of u
    limit: np.ndarray | None  # (4,) torque limits in paper order
    stance: str
    swing: str


class ClosedLoop:
    """The full 7-DoF model under the HZD controller of one gait, on one ground.

    Parameters
    ----------
    robot : FiveLinkRobot
    alpha_ssp, alpha_flight : (4, 7) array_like
        Bézier coefficients (rad), rows in the paper's q_b order.
    xi_ssp, xi_flight : (2,) array_like
        Phase normalisation of each phase, m.
    ground : CompliantGround | RigidGround
    options : SimulationOptions
    """

    def __init__(self, robot: FiveLinkRobot, alpha_ssp, alpha_flight, xi_ssp, xi_flight, ground,
                 options: SimulationOptions = SimulationOptions()):
        if ground.kind not in DEFAULT_METHODS:
            raise ValueError(f"unknown ground kind {ground.kind!r}; valid: {', '.join(DEFAULT_METHODS)}")
        self.robot = robot
        self.ground = ground
        self.kind = ground.kind
        self.options = options
        self.constraints = (VirtualConstraint(alpha_ssp, *xi_ssp), VirtualConstraint(alpha_flight, *xi_flight))
        self.mass = robot.mass
        self.weight = robot.mass * GRAVITY
        self.methods = (options.ssp_method or DEFAULT_METHODS[ground.kind]["ssp"],
                        options.flight_method or DEFAULT_METHODS[ground.kind]["flight"])
        model = robot.model
        self.joint_names = tuple(model.names[j] for j in range(robot.first_joint, model.njoints))
        self._joint_v = np.array([model.joints[j].idx_v for j in range(robot.first_joint, model.njoints)])
        self._legs = tuple(self._leg(stance) for stance in (0, 1))
        self._com_data = model.createData()  # private scratch for the CoM drift (no robot helper)
        self._zero = np.zeros(robot.nv)
        self._takeoff_guard = TAKEOFF_GUARDS[type(ground.normal)] if isinstance(ground, CompliantGround) else None
        # points that must stay above the ground: the knees (their joint frames) and the torso top
        self._non_foot_points = tuple(leg.knee for leg in robot.legs) + (
            (TOP_FRAME,) if model.existFrame(TOP_FRAME) else ())
        self._cache = (None, None, None)  # (y bytes, mode, ClosedLoopState): events re-ask for the same y
        # scratch of the linear systems (every entry is overwritten at each evaluation)
        self._kkt_rigid = (np.zeros((NV + 2 + N_ACT, NV + N_ACT + 2)), np.zeros(NV + 2 + N_ACT))
        self._kkt_free = (np.zeros((NV + N_ACT, NV + N_ACT)), np.zeros(NV + N_ACT))

    def _leg(self, stance: int) -> _Leg:
        robot = self.robot
        leg = stance + 1
        S = np.zeros((N_ACT, robot.nv))
        S[np.arange(N_ACT), robot.qb_index(leg)] = robot.qb_sign(leg)
        limit = None
        if self.options.torque_limit is not None:
            by_name = dict(zip(self.joint_names, self.options.torque_limit))
            limit = np.array([by_name[n] for n in robot.actuated_joint_names(leg)])
        return _Leg(S, S.T.copy(), limit, FEET[stance], FEET[1 - stance])

    # ---------------------------------------------------------------- dynamics
    def _com_drift(self, q, v) -> np.ndarray:
        """Jdot_CM(q, v) v, world (x, z), m/s^2 (Pinocchio centerOfMass at a = 0)."""
        pin.centerOfMass(self.robot.model, self._com_data, q, v, self._zero, False)
        return self._com_data.acom[0][[0, 2]]

    def contact_forces(self, mode: Mode, feet, feet_velocity) -> np.ndarray:
        """Compliant ground: [Fx, Fz] on each foot from its deformation (GAIT_FORMAT.md), (2, 2)."""
        force = np.zeros((2, 2))
        for i in (0, 1):
            if not math.isnan(mode.anchors[i]):
                force[i] = self.ground.contact_force(
                    float(feet[i, 0] - mode.anchors[i]), float(-feet[i, 1]),
                    float(feet_velocity[i, 0]), float(-feet_velocity[i, 1]))[0]
        return force

    def deformation(self, mode: Mode, i: int, feet, feet_velocity) -> tuple:
        """``(dx, dz, dx_dot, dz_dot)`` of foot i (m, m/s)."""
        return (float(feet[i, 0] - mode.anchors[i]), float(-feet[i, 1]), float(feet_velocity[i, 0]),
                float(-feet_velocity[i, 1]))

    def evaluate(self, q, v, mode: Mode) -> ClosedLoopState:
        """Accelerations, torques, ground forces and outputs at ``(q, v)`` in ``mode``.

        Unknowns ``a`` (7), ``u`` (4) and, on a pinned rigid stance foot, the contact force
        ``lambda`` (2), from::

            M a + h = B u + J^T lambda (+ sum_i J_i^T F_i compliant)    (eqs. 3, 6)
            J a + Jdot v = 0                                             (pinned foot, rigid SSP)
            H a = q_r'' x'^2 + q_r' Jdot_x v - K_P y - K_D y'             (eq. 11, PD)

        With a torque limit the saturated ``u`` is kept and ``a`` (and ``lambda``) re-solved.
        ``feet_velocity`` is only computed on compliant ground (zeros on rigid ground).
        """
        robot, leg, opts = self.robot, self._legs[mode.stance], self.options
        vc = self.constraints[mode.phase]
        nv = NV
        M = robot.mass_matrix(q)
        h = robot.nonlinear_effects(q, v)
        Jc = robot.com_jacobian(q)[0]
        x = robot.com(q)[0] - mode.x_touchdown
        xd = float(Jc @ v)
        qr, dqr, ddqr = vc.reference(x)
        y = leg.S @ q - qr
        yd = leg.S @ v - dqr * xd
        r = ddqr * (xd * xd) + dqr * self._com_drift(q, v)[0] - opts.kp * y - opts.kd * yd
        feet = np.empty((2, 2))
        feet[0], feet[1] = robot.foot_position(q, FEET[0]), robot.foot_position(q, FEET[1])
        feet_velocity = np.zeros((2, 2))
        force = np.zeros((2, 2))
        if self.kind == "rigid" and mode.phase == PHASE_SSP:
            J = robot.foot_jacobian(q, leg.stance)
            K, b = self._kkt_rigid
            K[:nv, :nv], K[:nv, nv + N_ACT:], K[nv:nv + 2, :nv] = M, -J.T, J
            K[nv + 2:, :nv] = leg.S - np.outer(dqr, Jc)
            K[:nv, nv:nv + N_ACT] = -leg.B
            b[:nv], b[nv:nv + 2], b[nv + 2:] = -h, -robot.foot_drift(q, v, leg.stance), r
            sol = _solve(K, b)
            a, u, lam = sol[:nv], sol[nv:nv + N_ACT], sol[nv + N_ACT:]
            if leg.limit is not None and np.any(np.abs(u) > leg.limit):
                u = np.clip(u, -leg.limit, leg.limit)
                K2 = np.zeros((nv + 2, nv + 2))
                K2[:nv, :nv], K2[:nv, nv:], K2[nv:, :nv] = M, -J.T, J
                sol = _solve(K2, np.concatenate([leg.B @ u - h, b[nv:nv + 2]]))
                a, lam = sol[:nv], sol[nv:]
            force[mode.stance] = lam
        else:
            gen = -h
            if self.kind == "compliant":
                feet_velocity[0] = robot.foot_velocity(q, v, FEET[0])
                feet_velocity[1] = robot.foot_velocity(q, v, FEET[1])
                force = self.contact_forces(mode, feet, feet_velocity)
                for i in (0, 1):
                    if force[i].any():
                        gen = gen + robot.foot_jacobian(q, FEET[i]).T @ force[i]
            K, b = self._kkt_free
            K[:nv, :nv], K[nv:, :nv] = M, leg.S - np.outer(dqr, Jc)
            K[:nv, nv:] = -leg.B
            b[:nv], b[nv:] = gen, r
            sol = _solve(K, b)
            a, u = sol[:nv], sol[nv:]
            if leg.limit is not None and np.any(np.abs(u) > leg.limit):
                u = np.clip(u, -leg.limit, leg.limit)
                a = _solve(M, gen + leg.B @ u)
        tau = (leg.B @ u)[self._joint_v]
        return ClosedLoopState(a, u, tau, force, y, yd, float(vc.phase(x)), feet, feet_velocity)

    def _evaluate_y(self, yv, mode: Mode) -> ClosedLoopState:
        key = yv.tobytes()
        if key == self._cache[0] and mode is self._cache[1]:
            return self._cache[2]
        out = self.evaluate(yv[:NV], yv[NV:], mode)
        self._cache = (key, mode, out)
        return out

    def rhs(self, mode: Mode):
        """``f(t, [q, v]) = [v, a]`` of a mode, for solve_ivp."""
        def f(t, yv):
            return np.concatenate([yv[NV:], self._evaluate_y(yv, mode).a])
        return f

    # ------------------------------------------------------------------ events
    def _guard_value(self, mode: Mode, i: int, state: ClosedLoopState) -> float:
        """Take-off guard of foot i: positive in contact, zero at take-off (eq. 8)."""
        if self.kind == "rigid":
            return float(state.force[i, 1])  # F_1z, RigidStance.takeoff_guard
        deformation = self.deformation(mode, i, state.feet, state.feet_velocity)
        return float(self._takeoff_guard(deformation, self.ground.normal))

    def events(self, mode: Mode, t0: float):
        """Terminal events of a segment starting at ``t0``: ``[(name, foot, fun), ...]``.

        Names: ``takeoff`` (stance foot, SSP), ``landing`` (swing foot reaches z = 0 going
        down), ``release`` (compliant: a non-stance foot leaves the ground), ``touch``
        (a foot other than the swing foot reaches the ground: compliant contact, rigid
        ``stumble``), ``fell``, ``phase_out_of_range``, ``excessive_penetration``.
        """
        opts = self.options
        out = []

        def masked(g, armed_at_start: bool):
            armed = {"on": armed_at_start}

            def fun(t, yv):
                value = g(t, yv)
                if not armed["on"] and value > 0.0:
                    armed["on"] = True
                return value if (t - t0 > GUARD_MASK and armed["on"]) else abs(value) + GUARD_MASK
            return fun

        stance, swing = mode.stance, 1 - mode.stance
        in_contact = [not math.isnan(mode.anchors[i]) for i in (0, 1)]
        for i in (0, 1):
            if in_contact[i]:
                name = "takeoff" if (i == stance and mode.phase == PHASE_SSP) else "release"

                def guard(t, yv, i=i):
                    return self._guard_value(mode, i, self._evaluate_y(yv, mode))
                # a compliant guard arms only once the foot is in the ground (as hzd_pin.step)
                out.append((name, i, masked(guard, self.kind == "rigid")))
                if self.kind == "compliant":
                    def depth(t, yv, i=i):
                        return opts.max_penetration + float(self._evaluate_y(yv, mode).feet[i, 1])
                    out.append(("excessive_penetration", i, depth))
            else:
                name = "landing" if i == swing else "touch"

                def height(t, yv, i=i):
                    return float(self._evaluate_y(yv, mode).feet[i, 1])
                out.append((name, i, masked(height, True)))
        robot = self.robot

        def hip(t, yv):
            return float(yv[1]) - opts.min_hip_height
        out.append(("fell", -1, hip))
        for frame in self._non_foot_points:
            out.append(("fell", -1, lambda t, yv, frame=frame: float(robot.frame_position(yv[:NV], frame)[2])))
        lo, hi = opts.phase_range

        def phase_margin(t, yv):
            s = self._evaluate_y(yv, mode).s
            return (s - lo) * (hi - s)
        out.append(("phase_out_of_range", -1, phase_margin))
        for _, _, fun in out:
            fun.terminal, fun.direction = True, -1.0
        return out

    # ------------------------------------------------------------------- run
    def run(self, q0, v0, stance: int, n_steps: int, x_touchdown: float | None = None,
            section: OrbitSection | None = None) -> dict:
        """Simulate ``n_steps`` steps from ``(q0, v0)`` at the start of an SSP.

        Parameters
        ----------
        q0, v0 : (7,) array_like
            Pinocchio state, world coordinates; the stance foot should be at the ground.
        stance : {0, 1}
            Stance foot index (0 = foot1).
        n_steps : int
        x_touchdown : float, optional
            Touchdown point of the stance foot (m); default its x in ``q0``.
        section : OrbitSection, optional
            For the distance to the periodic orbit at each landing (nan without).

        Returns
        -------
        dict
            ``segments`` (list of :class:`Segment`), ``steps`` (list of per-step dicts),
            ``status``, ``message``.
        """
        robot, opts = self.robot, self.options
        q0, v0 = np.array(q0, float), np.array(v0, float)
        if x_touchdown is None:
            x_touchdown = float(robot.foot_position(q0, FEET[stance])[0])
        anchors = [math.nan, math.nan]
        anchors[stance] = x_touchdown
        mode = Mode(0, stance, PHASE_SSP, x_touchdown, tuple(anchors))
        t, yv = 0.0, np.concatenate([q0, v0])
        phase_start = 0.0
        segments, steps = [], []
        current = {"t_start": 0.0, "t_takeoff": math.nan, "x_touchdown": x_touchdown, "stance": stance,
                   "impulse": np.full(2, math.nan)}
        status = self._touchdown_check(yv, mode)
        while status is None:
            if t >= phase_start + opts.t_max_phase:  # a phase split into segments ran out of time
                status = "no_takeoff" if mode.phase == PHASE_SSP else "no_landing"
                break
            events = self.events(mode, t)
            method = self.methods[mode.phase]
            try:
                sol = budgeted_solve_ivp(self.rhs(mode), (t, phase_start + opts.t_max_phase), yv,
                                         opts.evaluation_budget, "SimulationOptions.evaluation_budget",
                                         method=method, rtol=opts.rtol, atol=opts.atol, dense_output=True,
                                         events=[e[2] for e in events])
            except ERRORS_AS_FAILURES as exc:
                status = "integration_failure"
                current["message"] = f"{STATUS[status]}: {type(exc).__name__}: {exc}"
                break
            if sol.status == -1:
                status = "integration_failure"
                current["message"] = f"{STATUS[status]}: {sol.message}"
                break
            t_end, y_end = float(sol.t[-1]), sol.y[:, -1].copy()
            fired = sorted((te[0], k) for k, te in enumerate(sol.t_events) if len(te))
            try:
                missed = _stepped_over(sol, [e[2] for e in events], t, fired)
            except ERRORS_AS_FAILURES as exc:
                status = "integration_failure"
                current["message"] = f"{STATUS[status]}: {type(exc).__name__}: {exc}"
                break
            if missed is not None:  # the segment ends at the crossing the integrator stepped over
                t_end, k, y_end = missed
                fired = [(t_end, k)]
            segments.append(Segment(t, t_end, sol.sol, mode))
            if not fired:
                status = "no_takeoff" if mode.phase == PHASE_SSP else "no_landing"
                break
            name, foot, _ = events[fired[0][1]]  # the earliest (ties: the order of self.events)
            t = t_end
            anchors = list(mode.anchors)
            if name == "takeoff":
                anchors[foot] = math.nan
                current["t_takeoff"] = t
                mode = mode._replace(phase=PHASE_FLIGHT, anchors=tuple(anchors))
                phase_start = t
            elif name == "release":
                anchors[foot] = math.nan
                mode = mode._replace(anchors=tuple(anchors))
            elif name == "touch":
                if self.kind == "rigid":
                    status = "stumble"
                    break
                anchors[foot] = float(robot.foot_position(y_end[:NV], FEET[foot])[0])
                mode = mode._replace(anchors=tuple(anchors))
            elif name == "landing":
                if self.kind == "rigid" and mode.phase == PHASE_SSP:
                    status = "swing_strike"
                    break
                q, v = y_end[:NV], y_end[NV:]
                x_new = float(robot.foot_position(q, FEET[foot])[0])
                if self.kind == "rigid":
                    v, impulse = inelastic_impact(robot, q, v, FEET[foot])
                    anchors = [math.nan, math.nan]
                    current["impulse"] = impulse
                yv = np.concatenate([q, v])
                anchors[foot] = x_new
                current.update(t_end=t, x_next=x_new,
                               distance=section.distance(robot, q, v, foot, x_new) if section else math.nan)
                steps.append(current)
                if len(steps) == n_steps:
                    status = "ok"
                    break
                mode = Mode(mode.step + 1, foot, PHASE_SSP, x_new, tuple(anchors))
                current = {"t_start": t, "t_takeoff": math.nan, "x_touchdown": x_new, "stance": foot,
                           "impulse": np.full(2, math.nan)}
                phase_start = t
                status = self._touchdown_check(yv, mode)
                continue
            else:  # fell, phase_out_of_range, excessive_penetration
                status = name
                break
            yv = y_end
        if status != "ok":
            current.setdefault("t_end", segments[-1].t_end if segments else 0.0)
            current.setdefault("x_next", math.nan)
            current.setdefault("distance", math.nan)
            current["completed"] = False
            steps.append(current)
        message = current.get("message", STATUS[status])
        for s in steps:
            s.setdefault("completed", True)
        return {"segments": segments, "steps": steps, "status": status, "message": message}

    def _touchdown_check(self, yv, mode: Mode):
        """Rigid ground: a stance phase whose constraint force pulls is not a touchdown."""
        if self.kind != "rigid":
            return None
        fz = self._evaluate_y(yv, mode).force[mode.stance, 1]
        return "takeoff_at_touchdown" if fz < -TOUCHDOWN_TOLERANCE * self.weight else None


@dataclass(frozen=True)
class Segment:
    """One integration segment of a run: a time interval of constant :class:`Mode`.

    ``sol(t)`` is solve_ivp's dense output of ``[q, v]`` (14,) for ``t_start <= t <= t_end``.
    """

    t_start: float
    t_end: float
    sol: object
    mode: Mode


# ----------------------------------------------------------------------------------------
# Distance to the periodic orbit
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class OrbitSection:
    """The gait's fixed point on the landing section and the weighted norm around it.

    Attributes
    ----------
    q_ref, v_ref : (7,)
        The gait's first trajectory sample (post-landing state of the orbit).
    stance : int
        Foot index (0 = foot1) of the gait's stance foot.
    x_touchdown : float
        Its touchdown point in the file's coordinates, m (its x at the first sample).
    scale : (14,)
        Per-coordinate scale of ``(q, v)``: peak-to-peak over the gait's step, floored at
        :data:`STATE_SCALE_FLOOR`.
    """

    q_ref: np.ndarray
    v_ref: np.ndarray
    stance: int
    x_touchdown: float
    scale: np.ndarray

    @classmethod
    def from_gait(cls, gait: Gait, robot: FiveLinkRobot) -> OrbitSection:
        traj = gait.trajectory
        stance = FEET.index(gait.robot["stance_foot"])
        q0, v0 = np.array(traj.q[0]), np.array(traj.v[0])
        x_td = float(robot.foot_position(q0, FEET[stance])[0])
        ptp = np.concatenate([np.ptp(traj.q, axis=0), np.ptp(traj.v, axis=0)])
        return cls(q0, v0, stance, x_td, np.maximum(ptp, STATE_SCALE_FLOOR))

    def deviation(self, robot: FiveLinkRobot, q, v, stance: int, x_touchdown: float) -> np.ndarray:
        """``((q, v) - (q_ref, v_ref)) / scale`` after relabelling (eq. 10) and the x shift, (14,)."""
        q, v = np.array(q, float), np.array(v, float)
        if stance != self.stance:
            q, v = relabel(robot, q, v)
        q[0] -= x_touchdown - self.x_touchdown
        return np.concatenate([q - self.q_ref, v - self.v_ref]) / self.scale

    def distance(self, robot: FiveLinkRobot, q, v, stance: int, x_touchdown: float) -> float:
        """Weighted RMS of :meth:`deviation` (dimensionless, see the module docstring)."""
        d = self.deviation(robot, q, v, stance, x_touchdown)
        return float(np.sqrt(np.mean(d * d)))


# ----------------------------------------------------------------------------------------
# The result / the SIM.npz file
# ----------------------------------------------------------------------------------------
_SAMPLE_KEYS = {  # key -> trailing shape of the (N, ...) sample arrays
    "t": (), "q": (NV,), "v": (NV,), "tau": (N_ACT,), "force": (2, 2), "contact_x": (2,),
    "stance": (), "phase": (), "step_index": (),
}
_STEP_KEYS = ("step_t_start", "step_t_end", "step_distance", "step_speed", "step_length", "step_peak_fz",
              "step_slipped")
_SCALAR_KEYS = ("fell", "perturb", "seed", "kp", "kd", "ground_kind")
_STRING_KEYS = ("gait_json", "ground_json", "urdf")
# keys this writer adds to the contract (optional for a reader)
_EXTRA_SAMPLE_KEYS = {"a": (NV,), "y": (N_ACT,), "ydot": (N_ACT,)}
_EXTRA_STEP_KEYS = {"step_t_takeoff": (), "step_peak_fx": (), "step_completed": (), "step_impulse": (2,)}
_INT_KEYS = ("stance", "phase", "step_index")


@dataclass(frozen=True, eq=False)
class Simulation:
    """A closed-loop run: the arrays of the SIM.npz file (format ``hzd-pin.sim`` v1).

    Sample arrays (N samples, dense output of every integration segment at
    ``samples_per_phase`` points, ends included, so a boundary time repeats; on rigid ground
    the two samples of a landing are the pre- and post-impact states): ``t`` (N,) s; ``q``,
    ``v`` (N, 7) Pinocchio state in world coordinates, physical legs (not relabelled), x
    advancing; ``tau`` (N, 4) N m about the URDF joints ``joint_names`` (model order);
    ``force`` (N, 2, 2) ``[Fx, Fz]`` on foot1/foot2, N (rigid: the constraint force;
    impacts are not in it, see ``step_impulse``); ``contact_x`` (N, 2) m, touchdown point of
    each foot in contact, nan otherwise; ``stance``, ``phase`` (0 SSP, 1 flight),
    ``step_index`` (N,) int.  Extra: ``a`` (N, 7), outputs ``y``, ``ydot`` (N, 4, paper
    q_b order of the current stance leg).

    Per step (n_steps; a step ends at its landing; a step cut short by a fall is the last
    entry, ``step_completed`` False, with nan where a landing is needed):
    ``step_t_start``, ``step_t_end`` s, ``step_distance`` (:class:`OrbitSection`, at the
    landing), ``step_speed`` m/s (``step_length`` / duration), ``step_length`` m (distance
    between successive touchdown points), ``step_peak_fz`` N (max F_z of either foot over
    the step's samples), ``step_slipped`` (``|Fx| > mu Fz`` at a sample of a foot in
    contact, beyond :data:`SLIP_TOLERANCE_BW` body weights -- note that on rigid ground the
    take-off guard is F_z = 0 alone, so a perturbed step, whose F_x does not vanish with F_z,
    violates the cone at its take-off sample); extra ``step_t_takeoff``,
    ``step_peak_fx`` (max |Fx|), ``step_impulse`` (n, 2) N s landing impulse (rigid; nan
    otherwise), ``step_completed``.

    Scalars: ``fell`` (the run ended before the requested steps; ``status`` says why,
    :data:`STATUS`), ``perturb``, ``seed``, ``kp``, ``kd``, ``ground_kind``; strings
    ``gait_json``, ``ground_json``, ``urdf`` (absolute path).  Extra: ``status``,
    ``message``, ``initial_distance`` (distance of the start state), ``torque_limit``
    (4,) N m or nan (none).

    ``segments`` and ``closed_loop`` (in-memory runs only, not saved): the :class:`Segment`
    list and the :class:`ClosedLoop`, for evaluating the run between samples
    (:meth:`state`, :meth:`evaluate`).
    """

    gait_json: str
    ground_json: str
    urdf: str
    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    joint_names: tuple
    force: np.ndarray
    contact_x: np.ndarray
    stance: np.ndarray
    phase: np.ndarray
    step_index: np.ndarray
    step_t_start: np.ndarray
    step_t_end: np.ndarray
    step_distance: np.ndarray
    step_speed: np.ndarray
    step_length: np.ndarray
    step_peak_fz: np.ndarray
    step_slipped: np.ndarray
    fell: bool
    perturb: float
    seed: int
    kp: float
    kd: float
    ground_kind: str
    a: np.ndarray | None = None
    y: np.ndarray | None = None
    ydot: np.ndarray | None = None
    step_t_takeoff: np.ndarray | None = None
    step_peak_fx: np.ndarray | None = None
    step_completed: np.ndarray | None = None
    step_impulse: np.ndarray | None = None
    status: str = ""
    message: str = ""
    initial_distance: float = math.nan
    torque_limit: np.ndarray | None = None
    segments: tuple = field(default=(), repr=False)
    closed_loop: object = field(default=None, repr=False)

    @property
    def n_steps(self) -> int:
        return len(self.step_t_start)

    @property
    def n_samples(self) -> int:
        return len(self.t)

    def state(self, t: float, side: str = "left"):
        """``(q, v)`` at time ``t`` from the dense output (in-memory runs).

        At a segment boundary ``side="left"`` takes the earlier segment (e.g. the pre-impact
        state), ``"right"`` the later one.
        """
        yv = self.segment_at(t, side).sol(t)
        return yv[:NV], yv[NV:]

    def segment_at(self, t: float, side: str = "left") -> Segment:
        """The :class:`Segment` holding ``t`` (``side`` as in :meth:`state`)."""
        if not self.segments:
            raise ValueError("no dense output: a loaded simulation has only its samples")
        candidates = [s for s in self.segments if s.t_start <= t <= s.t_end]
        if not candidates:
            raise ValueError(f"t = {t} s is outside the run [0, {self.segments[-1].t_end}] s")
        return candidates[0] if side == "left" else candidates[-1]

    def evaluate(self, t: float, side: str = "left") -> ClosedLoopState:
        """The closed loop (torques, forces, outputs, ...) at time ``t`` (in-memory runs)."""
        if self.closed_loop is None:
            raise ValueError("no closed loop: a loaded simulation has only its samples")
        seg = self.segment_at(t, side)
        yv = seg.sol(t)
        return self.closed_loop.evaluate(yv[:NV], yv[NV:], seg.mode)


def _sample(loop: ClosedLoop, segments, n: int) -> dict:
    keys = ("t", "q", "v", "a", "tau", "force", "contact_x", "stance", "phase", "step_index", "y", "ydot")
    out = {k: [] for k in keys}
    for seg in segments:
        contact_x = np.array(seg.mode.anchors, float)
        for t in np.linspace(seg.t_start, seg.t_end, n):
            t = min(max(t, seg.t_start), seg.t_end)
            yv = seg.sol(t)
            q, v = yv[:NV], yv[NV:]
            st = loop.evaluate(q, v, seg.mode)
            for key, value in (("t", t), ("q", q), ("v", v), ("a", st.a), ("tau", st.tau), ("force", st.force),
                               ("contact_x", contact_x), ("stance", seg.mode.stance), ("phase", seg.mode.phase),
                               ("step_index", seg.mode.step), ("y", st.y), ("ydot", st.ydot)):
                out[key].append(value)
    arrays = {k: np.array(v, dtype=int if k in _INT_KEYS else float) for k, v in out.items()}
    if not segments:
        for k, shape in {**_SAMPLE_KEYS, **_EXTRA_SAMPLE_KEYS}.items():
            arrays[k] = np.zeros((0, *shape), dtype=int if k in _INT_KEYS else float)
    return arrays


def _step_arrays(loop: ClosedLoop, samples: dict, steps: list) -> dict:
    mu, tol = float(loop.ground.mu), SLIP_TOLERANCE_BW * loop.weight
    rows = {k: [] for k in _STEP_KEYS + tuple(_EXTRA_STEP_KEYS)}
    for k, s in enumerate(steps):
        mask = samples["step_index"] == k
        F = samples["force"][mask]  # (n, 2, 2)
        contact = ~np.isnan(samples["contact_x"][mask])  # (n, 2)
        length = s["x_next"] - s["x_touchdown"]
        duration = s["t_end"] - s["t_start"]
        margin = np.where(contact, np.abs(F[..., 0]) - mu * F[..., 1], -np.inf)
        rows["step_t_start"].append(s["t_start"])
        rows["step_t_end"].append(s["t_end"])
        rows["step_distance"].append(s["distance"])
        rows["step_length"].append(length)
        rows["step_speed"].append(length / duration if duration > 0 else math.nan)
        rows["step_peak_fz"].append(float(F[..., 1].max()) if len(F) else math.nan)
        rows["step_peak_fx"].append(float(np.abs(F[..., 0]).max()) if len(F) else math.nan)
        rows["step_slipped"].append(bool(len(F) and margin.max() > tol))
        rows["step_t_takeoff"].append(s["t_takeoff"])
        rows["step_completed"].append(bool(s["completed"]))
        rows["step_impulse"].append(np.asarray(s["impulse"], float))
    out = {}
    for key, values in rows.items():
        dtype = bool if key in ("step_slipped", "step_completed") else float
        shape = _EXTRA_STEP_KEYS.get(key, ())
        out[key] = np.array(values, dtype=dtype).reshape((len(steps), *shape))
    return out


def initial_state(gait: Gait, robot: FiveLinkRobot, perturb: float = 0.0, seed: int = 0):
    """The gait's first trajectory sample with perturbed actuated joint velocities.

    Each actuated joint velocity (model order, :attr:`ClosedLoop.joint_names`) is multiplied
    by ``1 + perturb * u_j``, ``u = numpy.random.default_rng(seed).uniform(-1, 1, 4)`` (the
    paper's study: 20 % initial discrepancies of the four actuated joint velocities, Sect.
    6.1.3).  On rigid ground the stance foot is pinned, so the root's translational velocity
    is then re-solved from ``J v = 0`` keeping the pitch rate (the pinned model's
    coordinates are the pitch and the joints); on compliant ground the root velocity is kept.

    Returns
    -------
    q, v : (7,)
    u : (4,) the random factors.
    """
    if not 0.0 <= perturb <= 1.0:
        raise HzdPinError(f"perturb must be a fraction in [0, 1], got {perturb}")
    q, v = np.array(gait.trajectory.q[0]), np.array(gait.trajectory.v[0])
    u = np.random.default_rng(seed).uniform(-1.0, 1.0, N_ACT)
    model = robot.model
    iv = np.array([model.joints[j].idx_v for j in range(robot.first_joint, model.njoints)])
    v[iv] *= 1.0 + perturb * u
    if gait.ground["kind"] == "rigid":
        J = robot.foot_jacobian(q, gait.robot["stance_foot"])
        v[:2] = np.linalg.solve(J[:, :2], -J[:, 2:] @ v[2:])
    return q, v, u


def simulate(gait: Gait, n_steps: int = 10, perturb: float = 0.0, seed: int = 0,
             options: SimulationOptions = SimulationOptions(), project_root=None) -> Simulation:
    """Closed-loop simulation of ``n_steps`` steps of a gait file's controller.

    Starts from :func:`initial_state` (the first trajectory sample, joint velocities
    perturbed by ``perturb``), on the gait's own ground and URDF (checked by SHA-256).

    Returns
    -------
    Simulation
        With ``segments`` for dense evaluation; ``fell`` when the run ended early.

    Raises
    ------
    HzdPinError
        ``n_steps < 1``, ``perturb`` outside [0, 1], an unusable gait (URDF missing or
        mismatched, parameters incomplete).
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise HzdPinError(f"the number of steps must be an integer >= 1, got {n_steps!r}")
    urdf = resolve_urdf_path(gait, project_root)
    robot = FiveLinkRobot(urdf)
    check_urdf_matches(gait, robot)
    ground = ground_from_dict(gait.ground, name=gait.ground.get("kind", "ground"))
    alpha_s, alpha_f, xi_s, xi_f = controller_parameters(gait)[:4]
    loop = ClosedLoop(robot, alpha_s, alpha_f, xi_s, xi_f, ground, options)
    section = OrbitSection.from_gait(gait, robot)
    q0, v0, _ = initial_state(gait, robot, perturb, seed)
    stance = section.stance
    run = loop.run(q0, v0, stance, int(n_steps), x_touchdown=section.x_touchdown, section=section)
    samples = _sample(loop, run["segments"], int(options.samples_per_phase))
    steps = _step_arrays(loop, samples, run["steps"])
    limit = np.full(N_ACT, np.nan) if options.torque_limit is None else np.array(options.torque_limit)
    return Simulation(
        gait_json=json.dumps(gait_to_dict(gait)), ground_json=json.dumps(gait.ground), urdf=str(Path(urdf).resolve()),
        joint_names=loop.joint_names, fell=run["status"] != "ok", perturb=float(perturb), seed=int(seed),
        kp=float(options.kp), kd=float(options.kd), ground_kind=ground.kind, status=run["status"],
        message=run["message"], initial_distance=section.distance(robot, q0, v0, stance, section.x_touchdown),
        torque_limit=limit, segments=tuple(run["segments"]), closed_loop=loop, **samples, **steps,
    )


# ----------------------------------------------------------------------------------------
# SIM.npz I/O
# ----------------------------------------------------------------------------------------
def _npz_dict(sim: Simulation) -> dict:
    out = {"format": np.array(FORMAT), "version": np.array(VERSION)}
    for key in _STRING_KEYS + ("ground_kind", "status", "message"):
        out[key] = np.array(str(getattr(sim, key)))
    for key in tuple(_SAMPLE_KEYS) + _STEP_KEYS:
        out[key] = np.asarray(getattr(sim, key))
    out["joint_names"] = np.array(list(sim.joint_names), dtype=str)
    out["fell"] = np.array(bool(sim.fell))
    out["perturb"], out["seed"] = np.array(float(sim.perturb)), np.array(int(sim.seed))
    out["kp"], out["kd"] = np.array(float(sim.kp)), np.array(float(sim.kd))
    out["initial_distance"] = np.array(float(sim.initial_distance))
    for key in tuple(_EXTRA_SAMPLE_KEYS) + tuple(_EXTRA_STEP_KEYS) + ("torque_limit",):
        if getattr(sim, key) is not None:
            out[key] = np.asarray(getattr(sim, key))
    return out


def save_simulation(sim: Simulation, path) -> Path:
    """Write ``sim`` as a SIM.npz (``np.savez``), atomically (temp file + os.replace).

    The name is used as given (numpy would append ``.npz`` to a bare name; we do not).
    """
    path = Path(path)
    with atomic_open(path, binary=True) as fh:
        np.savez(fh, **_npz_dict(sim))
    return path


def _scalar(data, key, kind, source):
    arr = data[key]
    if arr.shape != ():
        raise SimulationFormatError(f"{source}: '{key}' must be a scalar, got shape {arr.shape}")
    value = arr.item()
    if kind is str and not isinstance(value, str):
        raise SimulationFormatError(f"{source}: '{key}' must be a string")
    return kind(value)


def load_simulation(path) -> Simulation:
    """Read a SIM.npz written by :func:`save_simulation` (or anyone following its layout).

    Raises
    ------
    SimulationFormatError
        One line starting with the path: unreadable, not an npz, not ``hzd-pin.sim``, another
        version, a missing key or a wrongly shaped array.
    """
    source = os.fspath(path)
    try:
        npz = np.load(path, allow_pickle=False)
    except OSError as exc:
        raise SimulationFormatError(f"{source}: cannot read simulation file: {exc.strerror or exc}") from None
    except (ValueError, EOFError) as exc:
        raise SimulationFormatError(f"{source}: not an npz file ({exc})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise SimulationFormatError(f"{source}: not an npz archive (a single .npy array); expected {FORMAT}")
    with npz as data:
        try:
            files = set(data.files)
            if "format" not in files or data["format"].shape != () or str(data["format"].item()) != FORMAT:
                fmt = str(data["format"].item()) if "format" in files and data["format"].shape == () else None
                raise SimulationFormatError(f"{source}: not an {FORMAT} file (format {fmt!r})")
            version = data["version"].item() if "version" in files and data["version"].shape == () else None
            if version != VERSION:
                raise SimulationFormatError(f"{source}: {FORMAT} version {version!r}; this reader supports version "
                                            f"{VERSION} (update hzd-pin or re-run the simulation)")
            required = set(_SAMPLE_KEYS) | set(_STEP_KEYS) | set(_SCALAR_KEYS) | set(_STRING_KEYS) | {"joint_names"}
            missing = sorted(required - files)
            if missing:
                raise SimulationFormatError(f"{source}: missing key(s) {', '.join(missing)}")
            kw = {k: _scalar(data, k, str, source) for k in _STRING_KEYS + ("ground_kind",)}
            kw.update(fell=_scalar(data, "fell", bool, source), perturb=_scalar(data, "perturb", float, source),
                      seed=_scalar(data, "seed", int, source), kp=_scalar(data, "kp", float, source),
                      kd=_scalar(data, "kd", float, source))
            n = data["t"].shape[0] if data["t"].ndim == 1 else -1
            for key, shape in {**_SAMPLE_KEYS, **_EXTRA_SAMPLE_KEYS}.items():
                if key not in files:
                    continue
                arr = np.array(data[key])
                if arr.shape != (n, *shape):
                    raise SimulationFormatError(f"{source}: '{key}' has shape {arr.shape}, expected {(n, *shape)}")
                arr.flags.writeable = False
                kw[key] = arr
            n_steps = data["step_t_start"].shape[0] if data["step_t_start"].ndim == 1 else -1
            for key in _STEP_KEYS + tuple(_EXTRA_STEP_KEYS):
                if key not in files:
                    continue
                arr = np.array(data[key])
                shape = (n_steps, *_EXTRA_STEP_KEYS.get(key, ()))
                if arr.shape != shape:
                    raise SimulationFormatError(f"{source}: '{key}' has shape {arr.shape}, expected {shape}")
                arr.flags.writeable = False
                kw[key] = arr
            names = data["joint_names"]
            if names.shape != (N_ACT,) or names.dtype.kind != "U":
                raise SimulationFormatError(f"{source}: 'joint_names' must be {N_ACT} strings")
            kw["joint_names"] = tuple(str(s) for s in names)
            for key in ("status", "message"):
                if key in files:
                    kw[key] = _scalar(data, key, str, source)
            if "initial_distance" in files:
                kw["initial_distance"] = _scalar(data, "initial_distance", float, source)
            if "torque_limit" in files:
                kw["torque_limit"] = np.array(data["torque_limit"], float)
        except ValueError as exc:  # an object array (allow_pickle=False) or a corrupt member
            raise SimulationFormatError(f"{source}: unreadable member ({exc})") from None
    return Simulation(**kw)
