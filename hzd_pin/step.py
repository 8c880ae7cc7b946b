"""One hybrid step of the running zero dynamics (eq. 14): SSP -> take-off -> flight -> landing.

:func:`hybrid_step` integrates the single-support zero dynamics (compliant, 6-D, or rigid,
2-D) from ``z_s+``
until the take-off guard (eq. 8, F_1z = 0), maps to flight (continuous CoM state and
sigma_CM), integrates the flight zero dynamics until the swing foot reaches the ground
(eq. 9) and applies the landing map (eq. 9-10: relabelling, the origin moves to the new
touchdown point).  With ``variational=True`` it also integrates the variational equations
``Phi' = (df/dz) Phi`` of both phases and evaluates the saltation matrices of both
transitions, so that the monodromy matrix of eq. (15) is one product away
(:func:`monodromy`).

Failures are results, never exceptions: :class:`StepResult` has ``success``, ``status``
(one of :data:`STATUS`) and ``message``, like scipy's ``OdeResult``.

Integrators come from a registry (``METHODS``); the defaults were chosen by
``scripts/bench.py`` (fastest at equal accuracy).
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from .floquet import saltation_matrix
from .posture import PostureCache, rotation
from .robot import FiveLinkRobot
from .transitions import compliant_landing, compliant_takeoff, rigid_landing, rigid_takeoff
from .virtual_constraints import VirtualConstraint
from .zero_dynamics import CompliantStance, Flight, RigidStance

__all__ = ["StepOptions", "StepResult", "HybridRunner", "hybrid_step", "sample_step", "integrate_stance_batch", "StanceBatch", "STATUS", "METHODS", "GROUND_PHASES"]

METHODS = ("Radau", "BDF", "LSODA", "DOP853", "RK45")  # scipy solve_ivp methods we allow
STATUS = {
    "ok": "step completed",
    "no_takeoff": "the stance phase reached its time limit without take-off",
    "no_landing": "the flight phase reached its time limit without landing",
    "takeoff_at_touchdown": "the stance foot leaves the ground at touchdown (negative normal force or penetration rate)",
    "landing_at_takeoff": "the swing foot is not above the ground at take-off (a landing at once)",
    "bad_state": "the initial state has the wrong size or non-finite entries",
    "excessive_penetration": "the stance foot sank deeper than StepOptions.max_penetration",
    "fell": "the CoM dropped below StepOptions.min_com_height",
    "phase_out_of_range": "the phase variable left StepOptions.phase_range (the posture would be extrapolated far)",
    "integration_failure": "the integrator failed",
}
MIN_PHASE_DURATION = 1e-6  # s; a phase shorter than this is a failed touchdown, not a step
TOUCHDOWN_TOLERANCE = 1e-12  # relative round-off of the rigid normal force at a touchdown state
TOUCHDOWN_GAP = 1e-4  # m; a compliant "touchdown" with the foot higher than this above the ground is refused
# exceptions that a map, guard or integrator raises at a state where it is undefined; they
# become failed steps (GrazingError is a ValueError; solve_ivp raises RuntimeError)
ERRORS_AS_FAILURES = (ValueError, ArithmeticError, RuntimeError, np.linalg.LinAlgError)
# stance-phase integrator when StepOptions.ssp_method is None: fastest at equal accuracy in
# scripts/bench.py (compliant: LSODA; rigid: DOP853)
DEFAULT_SSP_METHOD = {"compliant": "LSODA", "rigid": "DOP853"}
GUARD_MASK = 1e-7  # s; guards are not armed before this time into a phase (round-off at the start)
# dense-output samples per phase scanned for a guard crossing that the event location stepped
# over (see _first_guard_crossing).  Its cost, measured on the bundled 2.0 m/s gaits (median of 7):
# one step 6.9 -> 14.3 ms (rigid), 24.4 -> 34.7 ms (peat) with the guards called per sample; since
# session 10 the phases' vectorised guards (takeoff_guard_at, landing_guard_at) scan in one call:
# 5-7x cheaper scans (test orbits: rigid stance 5.1 -> 0.7 ms, flight 2.7 -> 0.6 ms, peat stance
# 10.8 -> 1.6 ms)
GUARD_SCAN = 400
TOUCHDOWN_GRID = 41  # samples of the phase range scanned for the touchdown posture
SAMPLES_PER_PHASE = 400  # GAIT_FORMAT.md: >= 200 per phase; 400 keeps the verifier's trapezoid CoT within 3e-4

# ground kind -> (stance zero dynamics, take-off map, landing map)
GROUND_PHASES = {
    "compliant": (CompliantStance, compliant_takeoff, compliant_landing),
    "rigid": (RigidStance, rigid_takeoff, rigid_landing),
}


@dataclass(frozen=True)
class StepOptions:
    """Numerical settings of one step (defaults in one place)."""

    rtol: float = 1e-8
    atol: float = 1e-10
    ssp_method: str | None = None  # None: DEFAULT_SSP_METHOD of the ground kind
    flight_method: str = "DOP853"
    t_max_ssp: float = 1.0  # s
    t_max_flight: float = 1.0  # s
    max_penetration: float = 0.05  # m, ~6 x the nominal delta_max: the contact model is meaningless beyond
    min_com_height: float = 0.2  # m, CoM this low means the robot has collapsed
    phase_range: tuple = (-0.5, 1.5)  # extrapolation of the Bezier posture beyond this is not trusted
    # the work of one integration before it is a failed step (budgeted_solve_ivp): right-hand-side
    # evaluations x the state's size (at least BUDGET_MIN_SIZE).  8e6 is 190 000 evaluations of a 6-D
    # phase, with or without its fundamental matrix (42 values), 5 400 of a 35-column StanceBatch
    # (1470 values, which then falls back to its columns one by one).  The dense output it bounds:
    # LSODA keeps ~14 floats per value per step, about one step per evaluation, so ~1 GB at the
    # budget for 42 values or more, ~0.3 GB for a plain 6-D phase (measured at the former 2e7:
    # a creeping plain 6-D trial stance, 476 000 evaluations, held ~0.7 GB).  Measured maxima in
    # normal use (42 values): the bundled peat gait's Jacobian (rtol 1e-9) 1468, its check (rtol
    # 1e-12) 2436, the check of the stiffness study's factor-16 gait 13 806; the peat batch 2136
    evaluation_budget: int = 8_000_000

    def __post_init__(self):
        for name in ("ssp_method", "flight_method"):
            if getattr(self, name) not in METHODS and not (name == "ssp_method" and self.ssp_method is None):
                raise ValueError(f"unknown {name} {getattr(self, name)!r}; valid: {', '.join(METHODS)}")
        if not (0 < self.rtol < 1 and self.atol > 0):
            raise ValueError("rtol must be in (0, 1) and atol > 0")
        check_evaluation_budget(self.evaluation_budget)


BUDGET_MIN_SIZE = 42  # values: a 6-D phase with its fundamental matrix


def check_evaluation_budget(budget) -> None:
    """StepOptions / SimulationOptions: the budget is an integer >= 1 (ValueError otherwise)."""
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < 1:
        raise ValueError(f"evaluation_budget must be an integer >= 1, got {budget!r}")


_PASSED_ON: dict = {}  # warnings' "once per location" registry of _pass_through


def _is_lsoda_warning(w) -> bool:
    """One of the messages scipy's LSODA wrapper issues as a ``UserWarning`` when it fails."""
    return issubclass(w.category, UserWarning) and str(w.message).lstrip().lower().startswith("lsoda")


def _pass_through(caught) -> None:
    """Issue again the recorded warnings that :func:`budgeted_solve_ivp` does not take over."""
    for w in caught:
        if not _is_lsoda_warning(w):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, registry=_PASSED_ON, source=w.source)


@contextlib.contextmanager
def _quietly():
    """The recorded warnings of one integration, numpy's floating-point ones off.  Where the
    trajectory blows up (a trial point of an optimization far from any gait) the right-hand side
    overflows and LSODA gives up ("Unexpected istate in LSODA.", after a warning of its own): both
    are that result's failure, not the user's business on stderr (they reached a study's log).  The
    caller makes LSODA's warning part of its failed result and passes any other on (_pass_through)."""
    with warnings.catch_warnings(record=True) as caught, np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        warnings.simplefilter("always")
        yield caught


class _BudgetExceeded(Exception):
    """Raised by a budgeted right-hand side; never leaves :func:`budgeted_solve_ivp`."""


def _counted(fun, budget: int, size: int):
    """``(fun counted, limit)``: ``fun`` raising _BudgetExceeded once called more than ``limit =
    budget / max(size, BUDGET_MIN_SIZE)`` times (a step of solve_ivp's dense output costs ~14 floats
    per value plus a floor of Python objects, ~0.7 kB: a state of fewer than BUDGET_MIN_SIZE values
    counts as that many)."""
    limit = max(1, int(budget) // max(BUDGET_MIN_SIZE, size))
    calls = [0]

    def counted(t, y):
        calls[0] += 1
        if calls[0] > limit:
            raise _BudgetExceeded
        return fun(t, y)

    return counted, limit


def budgeted_solve_ivp(fun, t_span, y0, budget: int, option: str = "StepOptions.evaluation_budget", **kwargs):
    """:func:`scipy.integrate.solve_ivp` that gives up once ``fun`` was called more than
    ``budget / max(len(y0), BUDGET_MIN_SIZE)`` times (:attr:`StepOptions.evaluation_budget`): then a failed result
    (``status`` -1, ``success`` False, ``message`` saying so, no ``sol``, no events) like the one
    solve_ivp returns when its step size underflows; ``option`` names the budget in the message.

    solve_ivp has no step limit, and its dense output keeps every step (its size grows as the
    evaluations times the state's size, hence the budget's unit): a trial point of an optimization
    where the stance integration creeps (stiffness factor 32: LSODA on a 0.02 s trial stance, 2 GB
    after 15 min) grew one study worker to 24 GB in ~33 min until the system killed it (session 16).
    """
    from scipy.integrate._ivp.ivp import OdeResult

    y0 = np.asarray(y0, dtype=float)
    counted, limit = _counted(fun, budget, y0.size)
    try:
        # LSODA's warning becomes the failed result's message (_quietly)
        with _quietly() as caught:
            sol = solve_ivp(counted, t_span, y0, **kwargs)
        _pass_through(caught)
        lsoda = [str(w.message) for w in caught if _is_lsoda_warning(w)]
        if sol.status == 0 and not np.all(np.isfinite(sol.y)):
            sol.status, sol.success, sol.message = -1, False, "the solution is not finite (the state overflowed)"
        if not sol.success and lsoda:
            sol.message = f"{sol.message} ({lsoda[-1].strip()})"
        return sol
    except _BudgetExceeded:
        events = kwargs.get("events")
        n_events = 0 if events is None else (len(events) if isinstance(events, (list, tuple)) else 1)
        return OdeResult(t=np.array([float(t_span[0])]), y=y0[:, None], sol=None,
                         t_events=None if events is None else [np.empty(0)] * n_events,
                         y_events=None if events is None else [np.empty((0, y0.size))] * n_events,
                         nfev=limit, njev=0, nlu=0, status=-1, success=False,
                         message=f"gave up after {limit} right-hand-side evaluations of {y0.size} values ({option})")


def budgeted_odeint(fun, jac, y0, times, budget: int, rtol: float, atol, option: str = "StepOptions.evaluation_budget"):
    """LSODA from ``y0`` at ``times[0]`` through the monotone output ``times`` in one call of
    :func:`scipy.integrate.odeint` -- the same ODEPACK LSODA that ``solve_ivp(method="LSODA")``
    drives one step at a time from Python -- with the budget of :func:`budgeted_solve_ivp`
    (``fun(t, y)``, ``jac(t, y)``: solve_ivp's signatures).  Returns ``(Y, nfev, njev, message)``:
    ``Y`` (len(y0), len(times)) the solution at ``times``, or None where the integration failed
    (``message`` says why).

    LSODA interpolates the outputs from its own steps (its Nordsieck history, as solve_ivp's dense
    output does), so the times do not change the steps; it does not step beyond the last time
    (``tcrit``, as solve_ivp's ``t_bound``).  Measured on the bundled 2.0 m/s peat gait's stance
    (161 output times): 11.4 ms against solve_ivp's 20.9 ms with its dense output, 28.8 against
    46.8 ms with the fundamental matrix (session 24): solve_ivp's per-step Python was half the cost."""
    from scipy.integrate import ODEintWarning, odeint

    y0 = np.asarray(y0, dtype=float)
    times = np.asarray(times, dtype=float)
    counted, limit = _counted(fun, budget, y0.size)
    try:
        with _quietly() as caught:  # odeint's own warning: the failure's message below
            Y, info = odeint(counted, y0, times, Dfun=jac, tfirst=True, full_output=True, printmessg=False,
                             rtol=rtol, atol=atol, tcrit=times[-1:], mxstep=limit)
        _pass_through([w for w in caught if not issubclass(w.category, ODEintWarning)])
    except _BudgetExceeded:
        return None, limit, 0, f"gave up after {limit} right-hand-side evaluations of {y0.size} values ({option})"
    nfev, njev = int(info["nfe"][-1]), int(info["nje"][-1])
    if info["message"] != "Integration successful.":
        return None, nfev, njev, f"LSODA failed: {info['message']}"
    if not np.all(np.isfinite(Y)):
        return None, nfev, njev, "the solution is not finite (the state overflowed)"
    return Y.T, nfev, njev, "ok"


class SampledSolution:
    """A fixed-duration integration's solution at the output times it was integrated for,
    callable like solve_ivp's dense output: ``sol(t)`` the state (then Phi's rows) at ``t``, a
    scalar or an array of times.  At the output ``times`` (increasing, (N,); ``values`` (n, N)) it is
    the stored value; at any other time it integrates the same system from the last output time
    before it (``extend(y, dt)``: the state ``dt`` later), so that it is accurate to the
    integrator's tolerance everywhere, as a dense output is; those are the exceptions (the
    optimizer's segments are evaluated on the times they were integrated for)."""

    def __init__(self, times, values, extend):
        self.times, self.values, self._extend = np.asarray(times, dtype=float), np.asarray(values), extend

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        ts = np.atleast_1d(t)
        idx = np.minimum(np.searchsorted(self.times, ts), self.times.size - 1)
        hit = self.times[idx] == ts
        out = np.empty((self.values.shape[0], ts.size))
        out[:, hit] = self.values[:, idx[hit]]
        for j in np.flatnonzero(~hit):
            k = min(max(int(np.searchsorted(self.times, ts[j], side="right")) - 1, 0), self.times.size - 1)
            out[:, j] = self._extend(self.values[:, k], ts[j] - self.times[k])
        return out[:, 0] if t.ndim == 0 else out


@dataclass
class StepResult:
    """Outcome of :func:`hybrid_step` (attributes in the paper's names).

    ``z_ssp_plus``/``z_ssp_minus`` (SSP start/end), ``z_flight_plus``/``z_flight_minus``
    (flight start/end), ``z_next`` (the next step's ``z_s+`` after the landing map), the
    phase durations, ``step_length`` (m, CoM advance = distance between successive
    touchdown points), dense solutions ``sol_ssp``/``sol_flight`` (callables of the phase
    time), and when variational: the fundamental matrices ``phi_ssp``/``phi_flight`` and
    saltation matrices ``salt_takeoff``/``salt_landing``.
    """

    success: bool
    status: str
    message: str
    z_ssp_plus: np.ndarray
    z_ssp_minus: np.ndarray | None = None
    z_flight_plus: np.ndarray | None = None
    z_flight_minus: np.ndarray | None = None
    z_next: np.ndarray | None = None
    t_ssp: float = float("nan")
    t_flight: float = float("nan")
    step_length: float = float("nan")
    sol_ssp: object = None
    sol_flight: object = None
    nfev: int = 0
    njev: int = 0
    phi_ssp: np.ndarray | None = None
    phi_flight: np.ndarray | None = None
    salt_takeoff: np.ndarray | None = None
    salt_landing: np.ndarray | None = None

    @property
    def t_step(self) -> float:
        return self.t_ssp + self.t_flight


def _event(fun, direction: float, terminal: bool = True):
    fun.direction = direction
    fun.terminal = terminal
    return fun


class HybridRunner:
    """The phases and transitions of one gait's hybrid zero dynamics.

    Parameters
    ----------
    robot : FiveLinkRobot
    alpha_ssp, alpha_flight : (4, 7) array_like
        Bézier coefficients of the two phases (:mod:`hzd_pin.virtual_constraints`).
    xi_ssp, xi_flight : (2,) array_like
        Phase normalisation ``(xi_start, xi_end)`` of each phase, m.
    ground : CompliantGround | RigidGround
        Selects the stance zero dynamics (6-D compliant or 2-D rigid) and transitions.
    options : StepOptions
    postures : PostureCache, optional
        Reuse posture tables across runners that share Bézier coefficients (the optimizer's
        finite differences).
    """

    def __init__(self, robot: FiveLinkRobot, alpha_ssp, alpha_flight, xi_ssp, xi_flight,
                 ground, options: StepOptions = StepOptions(), postures: PostureCache | None = None):
        if ground.kind not in GROUND_PHASES:
            raise ValueError(f"unknown ground kind {ground.kind!r}; valid: {', '.join(GROUND_PHASES)}")
        self.robot = robot
        self.options = options
        self.ground = ground
        self.kind = ground.kind
        self.vc_ssp = VirtualConstraint(alpha_ssp, *xi_ssp)
        self.vc_flight = VirtualConstraint(alpha_flight, *xi_flight)
        stance_cls, self._takeoff, self._landing = GROUND_PHASES[ground.kind]
        if ground.kind == "compliant":
            self.ssp = stance_cls(robot, self.vc_ssp, ground, stance=1, postures=postures)
        else:
            self.ssp = stance_cls(robot, self.vc_ssp, stance=1, postures=postures)
        self.flight = Flight(robot, self.vc_flight, stance=1, postures=postures)
        self.mass = robot.mass
        self.ssp_method = options.ssp_method or DEFAULT_SSP_METHOD[ground.kind]

    # ------------------------------------------------------------- transitions
    def takeoff_map(self, z_s) -> np.ndarray:
        """Delta_TO (eq. 8): z_f+ from z_s-."""
        return self._takeoff(self.ssp, z_s)[0]

    def landing_map(self, z_f):
        """Delta_LD (eqs. 9-10, or the rigid impact): ``(z_s+, step_length)`` from z_f-."""
        z_s, _, step_length = self._landing(self.flight, z_f)
        return z_s, step_length

    def saltation_takeoff(self, z_s_minus) -> np.ndarray:
        """C_TO at the take-off state (Müller/Leine saltation matrix, [58, eq. 2])."""
        z_f, D = self._takeoff(self.ssp, z_s_minus)
        f_minus = self.ssp.left_limit(z_s_minus) if hasattr(self.ssp, "left_limit") else self.ssp(0.0, z_s_minus)
        return saltation_matrix(D, f_minus, self.flight(0.0, z_f),
                                self.ssp.takeoff_guard_gradient(z_s_minus))

    def saltation_landing(self, z_f_minus, surface: bool = False) -> np.ndarray:
        """C_LD at the landing state (includes the impact Jacobian on rigid ground).

        Compliant ground: the stance field as the limit from inside the contact (above the
        surface the no-contact branch has no tangential spring; a landing state's foot is there
        to round-off).  ``surface``: with the foot's force *on* the surface whatever the landing
        state's penetration (:meth:`CompliantStance.surface_limit`) -- the optimizer's smooth
        extension off hybrid invariance, equal where the landing puts the foot on the surface;
        an orbit that lands with the foot in the ground (hybrid invariance not imposed, like
        the test fixtures') needs the actual field, the default."""
        z_s, D, _ = self._landing(self.flight, z_f_minus)
        if surface and hasattr(self.ssp, "surface_limit"):
            f_plus = self.ssp.surface_limit(z_s)
        else:
            f_plus = self.ssp.left_limit(z_s) if hasattr(self.ssp, "left_limit") else self.ssp(0.0, z_s)
        return saltation_matrix(D, self.flight(0.0, z_f_minus), f_plus, self.flight.landing_guard_gradient(z_f_minus))

    def touchdown_state(self, theta: float, xdot: float, zdot: float, theta_dot: float = 0.0) -> np.ndarray:
        """Compliant z_s+ with the stance foot exactly at the touchdown point (x = 0, z = 0).

        Solves ``x + d_x(x, theta) = 0`` for the CoM position relative to the foot (the
        posture depends on x through the phase) by Brent's method, then ``z = -d_z``; the
        momenta follow from the CoM velocity and the pitch rate.
        """
        from scipy.optimize import brentq

        if self.kind != "compliant":
            raise ValueError("touchdown_state is for compliant ground; on rigid ground z_s+ = [xi, kappa(xi) xdot] "
                             "(see RigidStance.kappa)")
        vc, m = self.vc_ssp, self.mass
        R = rotation(theta)

        def foot_x(x):
            return x + (R @ self.ssp.posture(vc.phase(x)).rho_stance)[0]

        # the root nearest to the nominal phase start (the Bezier posture may give others
        # far out in extrapolation)
        grid = vc.xi_start + vc.span * np.linspace(*self.options.phase_range, TOUCHDOWN_GRID)
        values = np.array([foot_x(x) for x in grid])
        brackets = np.flatnonzero(np.sign(values[:-1]) != np.sign(values[1:]))
        if not len(brackets):
            raise ValueError("no posture of the SSP constraint puts the stance foot under the CoM")
        k = brackets[np.argmin(np.abs(grid[brackets] - vc.xi_start))]
        x = brentq(foot_x, grid[k], grid[k + 1], xtol=1e-14)
        P = self.ssp.posture(vc.phase(x))
        zc = -(R @ P.rho_stance)[1]
        sigma = P.inertia * theta_dot + P.beta * xdot / vc.span
        return np.array([x, zc, theta, m * xdot, m * zdot, sigma])

    # ------------------------------------------------------------------ phases
    def _guards(self, phase, guard):
        """Terminal events of a phase: its guard (first), then the failure checks."""
        opts = self.options
        lo, hi = opts.phase_range

        def phase_margin(t, y):
            s = phase.constraint.phase(y[0])
            return (s - lo) * (hi - s)

        armed = {"on": not isinstance(phase, CompliantStance)}

        def masked_guard(t, y):
            # A phase starts on (compliant SSP) or next to its guard surface; round-off in the
            # first instants must not fake a crossing: the guard is masked for GUARD_MASK s, and
            # the compliant take-off guard only arms once the foot is in the ground (a perturbed
            # landing may leave it a hair above the surface, moving in)
            g = guard(y[:phase.dim])
            if not armed["on"] and g > 0.0:
                armed["on"] = True
            return g if (t > GUARD_MASK and armed["on"]) else abs(g) + GUARD_MASK

        events = [_event(masked_guard, -1.0),
                  _event(lambda t, y: phase.com_height(y[:phase.dim]) - opts.min_com_height, -1.0),
                  _event(phase_margin, -1.0)]
        names = ["guard", "fell", "phase_out_of_range"]
        if isinstance(phase, CompliantStance):
            events.append(_event(lambda t, y: opts.max_penetration - phase.contact(y[:6]).deformation[1], -1.0))
            names.append("excessive_penetration")
        return events, names

    def _system(self, phase, z0, variational: bool):
        """``(rhs, jac, y0, atol)`` of one phase's zero dynamics from z0, with Phi when ``variational``."""
        opts = self.options
        n = phase.dim
        if not variational:
            return phase, phase.jacobian, np.asarray(z0, float), opts.atol
        linearization = getattr(phase, "linearization", None) or (lambda z: (phase(0.0, z), phase.jacobian(0.0, z)))
        compiled = getattr(phase, "variational_field", None)  # the compliant stance's, in one call

        def assembled(t, y):
            f, J = linearization(y[:n])
            out = np.empty(n + n * n)
            out[:n] = f
            np.matmul(J, y[n:].reshape(n, n), out=out[n:].reshape(n, n))  # Phi' = (df/dz) Phi
            return out

        rhs = assembled if compiled is None else (lambda t, y: compiled(y))

        def jac(t, y):
            J = phase.jacobian(t, y[:n])
            out = np.zeros((n + n * n, n + n * n))
            out[:n, :n] = J
            out[n:, n:] = np.kron(J, np.eye(n))  # d(J Phi)/dPhi, row-major Phi; d/dz of J Phi neglected
            return out

        y0 = np.concatenate([z0, np.eye(n).ravel()])
        # Phi(0) = I: its entries are controlled to rtol absolute (relative accuracy rtol of
        # the unit columns); the state's atol would demand ~1e-11 of entries that pass
        # through 0 (measured on the compliant SSP: 4x the steps, |Lambda| equal to 4e-10)
        atol = np.concatenate([np.full(n, opts.atol), np.full(n * n, opts.rtol)])
        return rhs, jac, y0, atol

    def integrate_phase(self, phase, z0, t_max: float, method: str, variational: bool, events=None,
                        first_step: float | None = None):
        """solve_ivp of one phase's zero dynamics (optionally with Phi), dense output."""
        opts = self.options
        rhs, jac, y0, atol = self._system(phase, z0, variational)
        kwargs = {"jac": jac} if method in ("Radau", "BDF", "LSODA") else {}
        if first_step is not None:
            kwargs["first_step"] = first_step
        return budgeted_solve_ivp(rhs, (0.0, t_max), y0, opts.evaluation_budget, method=method, rtol=opts.rtol,
                                  atol=atol, dense_output=True, events=events, **kwargs)

    def integrate_at(self, phase, z0, times, method: str, variational: bool):
        """One phase's zero dynamics (optionally with Phi) from z0 at ``times[0] = 0`` through the
        monotone output ``times``, no events (the optimizer's fixed-duration segments):
        ``(Y, sol, nfev, message)`` with ``Y`` (n, len(times)) the solution at ``times`` and
        ``sol`` a :class:`SampledSolution` (None for decreasing times), or ``(None, None, nfev,
        message)`` where it failed.  LSODA by :func:`budgeted_odeint`, the other methods by
        solve_ivp's dense output."""
        opts = self.options
        times = np.asarray(times, dtype=float)
        if method != "LSODA":
            sol = self.integrate_phase(phase, z0, float(times[-1]), method, variational)
            if sol.status != 0:
                return None, None, sol.nfev, sol.message
            return sol.sol(times), sol.sol, sol.nfev, "ok"
        rhs, jac, y0, atol = self._system(phase, z0, variational)

        def extend(y, dt):
            if dt == 0.0:
                return y
            Y_dt = budgeted_odeint(rhs, jac, y, [0.0, dt], opts.evaluation_budget, opts.rtol, atol)[0]
            if Y_dt is None:
                raise ArithmeticError("the segment's integration failed between its output times")
            return Y_dt[:, -1]

        Y, nfev, _, message = budgeted_odeint(rhs, jac, y0, times, opts.evaluation_budget, opts.rtol, atol)
        if Y is None or times[-1] < times[0]:
            return Y, None, nfev, message
        return Y, SampledSolution(times, Y, extend), nfev, message

    def step(self, z_ssp_plus, variational: bool = False) -> StepResult:
        """One hybrid step from z_s+ (see the module docstring); never raises."""
        z0 = np.asarray(z_ssp_plus, dtype=float).ravel()
        res = StepResult(False, "", "", z_ssp_plus=z0)
        if z0.shape != (self.ssp.dim,) or not np.all(np.isfinite(z0)):
            got = f"{z0.size} values" if z0.shape != (self.ssp.dim,) else f"non-finite values {z0.tolist()}"
            self._fail(res, "bad_state", f"{STATUS['bad_state']}: expected {self.ssp.dim} finite values, got {got}")
            return res
        try:
            self._step(res, z0, variational)
        except ERRORS_AS_FAILURES as exc:  # a map or guard undefined at a visited state
            self._fail(res, "integration_failure", f"{STATUS['integration_failure']}: {type(exc).__name__}: {exc}")
        return res

    def _start_checks(self, phase, z0) -> str | None:
        """Failure conditions already true at a phase start (the events only see crossings)."""
        opts = self.options
        lo, hi = opts.phase_range
        if not lo <= phase.constraint.phase(z0[0]) <= hi:
            return "phase_out_of_range"
        if phase.com_height(z0) < opts.min_com_height:
            return "fell"
        if isinstance(phase, CompliantStance) and phase.contact(z0).deformation[1] > opts.max_penetration:
            return "excessive_penetration"
        return None

    def _step(self, res: StepResult, z0, variational: bool) -> None:
        opts = self.options
        # --- single support, until take-off
        failure = self._start_checks(self.ssp, z0)
        if failure:
            self._fail(res, failure)
            return
        if self._not_a_touchdown(z0):
            self._fail(res, "takeoff_at_touchdown")
            return
        events, names = self._guards(self.ssp, self.ssp.takeoff_guard)
        sol = self._run(res, self.ssp, z0, opts.t_max_ssp, self.ssp_method, variational, events, names, "no_takeoff",
                        self.ssp.takeoff_guard, self.ssp.takeoff_guard_at)
        if sol is None:
            return
        y_end = sol.y_events[0][0]
        res.t_ssp, res.sol_ssp = float(sol.t_events[0][0]), sol.sol
        if res.t_ssp < MIN_PHASE_DURATION:
            self._fail(res, "takeoff_at_touchdown")
            return
        n = self.ssp.dim
        res.z_ssp_minus = y_end[:n]
        res.z_flight_plus = self.takeoff_map(res.z_ssp_minus)
        if variational:
            res.phi_ssp = y_end[n:].reshape(n, n)
            res.salt_takeoff = self.saltation_takeoff(res.z_ssp_minus)
        # --- flight, until landing
        failure = self._start_checks(self.flight, res.z_flight_plus)
        if failure:
            self._fail(res, failure)
            return
        if self.flight.landing_guard(res.z_flight_plus) <= 0.0:
            self._fail(res, "landing_at_takeoff")
            return
        events, names = self._guards(self.flight, self.flight.landing_guard)
        sol = self._run(res, self.flight, res.z_flight_plus, opts.t_max_flight, opts.flight_method,
                        variational, events, names, "no_landing", self.flight.landing_guard, self.flight.landing_guard_at)
        if sol is None:
            return
        y_end = sol.y_events[0][0]
        res.t_flight, res.sol_flight = float(sol.t_events[0][0]), sol.sol
        if res.t_flight < MIN_PHASE_DURATION:
            self._fail(res, "landing_at_takeoff")
            return
        res.z_flight_minus = y_end[:6]
        res.z_next, res.step_length = self.landing_map(res.z_flight_minus)
        if variational:
            res.phi_flight = y_end[6:].reshape(6, 6)
            res.salt_landing = self.saltation_landing(res.z_flight_minus)
        res.success, res.status, res.message = True, "ok", STATUS["ok"]

    def _not_a_touchdown(self, z0) -> bool:
        """Rigid: the normal force would pull.  Compliant: the foot is clearly above the ground,
        or at/above it and moving away (a foot a hair above the ground and moving into it
        touches down at once: perturbed landings put it there)."""
        if not isinstance(self.ssp, CompliantStance):
            return self.ssp.takeoff_guard(z0) < -TOUCHDOWN_TOLERANCE * self.mass * 9.81
        dz, dz_dot = self.ssp.contact(z0).deformation[1], self.ssp.contact(z0).deformation[3]
        return dz < -TOUCHDOWN_GAP or (dz <= 0.0 and dz_dot <= 0.0)

    def _run(self, res, phase, z0, t_max, method, variational, events, names, timeout_status, guard, guard_at):
        try:
            sol = self.integrate_phase(phase, z0, t_max, method, variational, events)
        except ERRORS_AS_FAILURES as exc:
            return self._fail(res, "integration_failure", f"{STATUS['integration_failure']}: {exc}")
        res.nfev += sol.nfev
        res.njev += sol.njev
        if sol.status == -1:
            return self._fail(res, "integration_failure", f"{STATUS['integration_failure']}: {sol.message}")
        try:
            _first_guard_crossing(sol, phase.dim, guard, guard_at)
        except ERRORS_AS_FAILURES as exc:
            return self._fail(res, "integration_failure", f"{STATUS['integration_failure']}: {exc}")
        for name, t_ev in zip(names, sol.t_events):
            if name != "guard" and len(t_ev):
                return self._fail(res, name)
        if not len(sol.t_events[0]):
            return self._fail(res, timeout_status)
        return sol

    @staticmethod
    def _fail(res, status, message=None):
        res.success, res.status, res.message = False, status, message or STATUS[status]
        return None


# a column's own integration after the batch's first take-off, up to its own crossing of the surface
# and on from there: RK45 for a tail shorter than SHORT_TAIL (s; the first step the whole tail),
# measured on the bundled peat gait's Jacobian (tails ~35 us): 0.56 s for all tails against LSODA's
# 0.63 s, DOP853's 1.07 s and RK23's 1.80 s; a longer one (an infeasible point that takes off early and
# may land again) with the runner's SSP integrator, as the column alone would be
TAIL_METHOD, SHORT_TAIL = "RK45", 1e-3


class _BatchOutput:
    """The batch's dense output at arrays of times, as (C, width, N), the last few kept: every
    column asks for the same sample and quadrature times."""

    def __init__(self, sol, batch, keep: int = 4):
        self._sol, self._batch, self._keep, self._cache = sol, batch, keep, {}

    def __call__(self, t) -> np.ndarray:
        if t.size == 1:  # the guard's Newton iterations (optimization._contact_piece): one column's own times
            return self._batch.columns(self._sol(t))
        key = t.tobytes()
        out = self._cache.get(key)
        if out is None:
            out = self._batch.columns(self._sol(t))
            if len(self._cache) >= self._keep:
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = out
        return out


class _BatchColumn:
    """One column of a batched SSP integration as a dense output like solve_ivp's: the batch up to
    ``t_split``, after it the column's own pieces ``(t_start, dense, Phi(t_start))`` (each piece's
    Phi composed with the one it starts from)."""

    def __init__(self, shared: _BatchOutput, c: int, width: int, t_split: float, pieces=()):
        self._shared, self._c, self._width, self._t_split, self._pieces = shared, c, width, t_split, list(pieces)

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        tt = np.atleast_1d(t)
        out = np.full((self._width, tt.size), np.nan)  # NaN where t is (as solve_ivp's dense output would give)
        head = tt <= self._t_split
        if head.any():
            out[:, head] = self._shared(tt[head])[self._c]
        for k, (t0, dense, phi0) in enumerate(self._pieces):
            t1 = self._pieces[k + 1][0] if k + 1 < len(self._pieces) else np.inf
            mask = (tt > t0) & (tt <= t1) & ~head
            if not mask.any():
                continue
            y = np.array(dense(tt[mask] - t0)).reshape(self._width, -1)
            if self._width > 6:
                y[6:] = np.einsum("ijk,jl->ilk", y[6:].reshape(6, 6, -1), phi0).reshape(36, -1)
            out[:, mask] = y
        return out[:, 0] if t.ndim == 0 else out


def _tail(run, z, phi, t_start: float, duration: float, variational: bool):
    """One column of :class:`StanceBatch` carried on alone from ``t_start`` to ``duration``:
    TAIL_METHOD up to the foot's crossing of the surface (where the ground laws switch, a terminal
    event), then on the other branch (a tail longer than SHORT_TAIL in one piece with the runner's SSP
    method); ``(pieces, z_end, Phi_end)`` or None where an integration fails."""
    ssp = run.ssp

    def surface(t, y):
        return ssp.contact(y[:6]).deformation[1]

    surface.terminal, surface.direction = True, 0.0
    short = duration - t_start <= SHORT_TAIL
    pieces, t = [], t_start
    for _ in range(2):
        left = duration - t
        if short:
            sol = run.integrate_phase(ssp, z, left, TAIL_METHOD, variational, events=None if pieces else [surface],
                                      first_step=left)
        else:
            sol = run.integrate_phase(ssp, z, left, run.ssp_method, variational)
        if sol.status == -1:
            return None
        pieces.append((t, sol.sol, phi))
        z = sol.y[:6, -1].copy()
        if variational:
            phi = sol.y[6:, -1].reshape(6, 6) @ phi
        t += float(sol.t[-1])
        if sol.status == 0 or t >= duration:
            break
    return pieces, z, phi


class StanceBatch:
    """The compliant SSPs of ``runners`` (one finite-difference column each, same ground and
    options) from their states ``Z0`` (C, 6) for the same ``duration``, as one LSODA integration
    of :class:`~hzd_pin.zero_dynamics.CompliantStanceBatch` with its banded Jacobian; each column's
    own rest on demand (:meth:`column`).

    The ground laws switch where a foot crosses the surface, each column at its own instant, and
    the normal law's ``dz**nu`` is not smooth there: near take-off, where the steps are long, one
    integrator stepping through every column's switch would cut its steps at each.  The batch
    therefore stops where the first of its columns crosses the surface (a terminal event on the
    smallest penetration: the take-off of the laws whose guard is the penetration), and from there
    each column is carried on to ``duration`` by its own integration up to its own crossing and
    beyond (:func:`_tail`).  The touchdown switches stay in the batch:
    the first steps are short anyway (measured on the bundled peat gait raised by 1e-8..1e-4 m, the
    columns' errors against rtol 1e-13 stayed at or below the columns integrated one by one).  A
    column that starts above the surface and not moving in is left out.  The columns share the
    batch's steps, so their differences to the base column (the first) carry correlated, not
    independent, integration errors.

    The batch is integrated at construction (``ok``: it ran); the tails are each column's alone, so
    processes forked after it can share them (:meth:`hzd_pin.optimization.GaitProblem.jacobians`)."""

    def __init__(self, runners, Z0, duration: float, variational: bool):
        from .zero_dynamics import CompliantStanceBatch

        self.runners, self.duration, self.variational = list(runners), float(duration), bool(variational)
        Z0 = np.asarray(Z0, dtype=float)
        self.members, self._index, self._columns, self.ok = [], {}, {}, False
        try:
            deformation = [run.ssp.contact(z).deformation for run, z in zip(self.runners, Z0)]
            # in the ground, or moving in
            self.members = [c for c, d in enumerate(deformation) if d[1] > 0.0 or d[3] > 0.0]
            if len(self.members) < 2 or self.members[0] != 0:  # no batch without the base column (the first)
                return
            self._index = {c: k for k, c in enumerate(self.members)}
            opts = self.runners[0].options
            batch = self._batch = CompliantStanceBatch([self.runners[c].ssp for c in self.members], variational)
            atol = np.tile(np.concatenate([np.full(6, opts.atol), np.full(batch.width - 6, opts.rtol)]), batch.size)

            def first_crossing(t, y):
                return float(batch.penetration(y).min())

            first_crossing.terminal, first_crossing.direction = True, -1.0
            sol = budgeted_solve_ivp(batch, (0.0, self.duration), batch.initial_state(Z0[self.members]),
                                     opts.evaluation_budget, method="LSODA", rtol=opts.rtol, atol=atol,
                                     dense_output=True, events=first_crossing, jac=batch.banded_jacobian,
                                     lband=batch.band, uband=batch.band)
        except ERRORS_AS_FAILURES:
            return
        if sol.status == -1:
            return
        # at the first take-off the tails start from the last step before it: the step that crossed it
        # stepped over that column's switch, and the state the event interpolates inside it is off by
        # ~1e-6 (measured, peat gait, BDF steps); the step points before it are integrated states
        last = -2 if sol.status == 1 else -1  # t[-2] = 0 if it took off in the first step: the columns alone
        self.t_split = float(sol.t[last])
        self._shared = _BatchOutput(sol.sol, batch)
        self._Y = batch.columns(sol.y[:, last])
        self.ok = True

    def column(self, c: int):
        """Column c as ``(dense, z_end, Phi)`` like a solve_ivp solution (dense(t): the state, then
        Phi's rows), or None where it is left out or its tail fails (integrate it alone)."""
        if not self.ok or c not in self._index:
            return None
        if c not in self._columns:
            self._columns[c] = self._column(c)
        return self._columns[c]

    def _column(self, c: int):
        k, width = self._index[c], self._batch.width
        y = self._Y[k]
        phi = y[6:].reshape(6, 6) if self.variational else None
        if self.t_split >= self.duration:
            return _BatchColumn(self._shared, k, width, self.t_split), y[:6].copy(), phi
        try:
            tail = _tail(self.runners[c], y[:6].copy(), phi, self.t_split, self.duration, self.variational)
        except ERRORS_AS_FAILURES:
            return None
        if tail is None:
            return None
        pieces, z_end, phi_end = tail
        return _BatchColumn(self._shared, k, width, self.t_split, pieces), z_end, phi_end


def integrate_stance_batch(runners, Z0, duration: float, variational: bool) -> list:
    """:class:`StanceBatch`'s columns, all of them: per column ``(dense, z_end, Phi)`` or None."""
    batch = StanceBatch(runners, Z0, duration, variational)
    return [batch.column(c) for c in range(len(batch.runners))]


def first_stepped_over(sol, funs, times, detected: bool, xtol: float, values=None):
    """The earliest downward zero crossing of any of ``funs`` that the integrator stepped over,
    or None: ``(t, k, y)`` -- time, index in ``funs``, state.

    solve_ivp sees an event only as a sign change between the ends of a step, so a function
    that crosses zero and comes back within one step goes unseen (measured on a peat gait with
    8x the ground stiffness: the swing foot dips 66 um into the ground for 2.3 ms at landing and
    lifts again; DOP853 at rtol 1e-12 stepped over it and the flight ran on until the phase left
    its range).  Every ``funs[k](t, y)`` is sampled on the dense output ``sol.sol`` at ``times``
    (the caller's scan grid, ending at the first detected event when ``detected``, else at the
    segment's end), the earliest downward crossing located by Brent's method (``xtol``).  A
    crossing in the grid's last interval is the detected event itself: None.  ``values(times,
    Y)`` -> (N, len(funs)) evaluates all samples at once (the bracket is then confirmed on the
    functions themselves); without it the functions are called sample by sample in time order
    (event functions with state, such as a guard that arms, keep the state the integration left
    them in).  A dip shorter than the grid spacing can still be missed."""
    Y = sol.sol(times)
    if values is not None:
        V = np.asarray(values(times, Y), dtype=float).reshape(len(times), len(funs))
    else:
        V = np.array([[f(t, y) for f in funs] for t, y in zip(times, Y.T)])
    earliest = None
    for k in range(len(funs)):
        down = np.flatnonzero((V[:-1, k] > 0.0) & (V[1:, k] <= 0.0))
        if down.size and (earliest is None or down[0] < earliest[0]):
            earliest = (int(down[0]), k)
    if earliest is None:
        return None
    j, k = earliest
    if detected and j == len(times) - 2:
        return None  # the crossing the integrator found
    f = lambda t: funs[k](t, sol.sol(t))  # noqa: E731
    if values is not None and not (f(times[j]) > 0.0 >= f(times[j + 1])):
        return None  # the vectorised values differ by round-off: the functions themselves do not cross here
    t_cross = brentq(f, times[j], times[j + 1], xtol=xtol)
    return t_cross, k, sol.sol(t_cross)


def _first_guard_crossing(sol, n: int, guard, guard_at=None) -> None:
    """Make ``sol``'s guard event (its first event) the guard's first crossing from above
    (:func:`first_stepped_over` on GUARD_SCAN points of the phase up to the detected event, or
    its end; the events after a crossing found there are dropped: they happened after the phase
    ended).  ``guard_at``: the guard at states (n, N) in one call (the phase's vectorised guard)."""
    detected = len(sol.t_events[0]) > 0
    t_hi = float(sol.t_events[0][0]) if detected else float(sol.t[-1])
    times = np.linspace(0.0, t_hi, GUARD_SCAN + 1)
    times = times[times > GUARD_MASK]
    if times.size < 2:
        return
    values = None if guard_at is None else (lambda t, Y: guard_at(Y[:n]))
    found = first_stepped_over(sol, [lambda t, y: guard(y[:n])], times, detected, 1e-15, values)
    if found is None:
        return
    t_cross, _, y_cross = found
    sol.t_events = [np.array([t_cross])] + [np.empty(0) for _ in sol.t_events[1:]]
    sol.y_events = [y_cross[None, :]] + [np.empty((0, y_cross.size)) for _ in sol.t_events[1:]]


def sample_step(runner: HybridRunner, step: StepResult, n_per_phase: int = SAMPLES_PER_PHASE) -> dict:
    """The full-order trajectory of a step, sampled from the integrators' dense output.

    Returns a dict of arrays in the gait-file layout (GAIT_FORMAT.md ``trajectory``):
    ``t`` (N,), ``phase`` (N,) of "ssp"/"flight", ``q``, ``v``, ``a`` (N, 7), ``tau`` (N, 4)
    (paper q_b order of this step's stance leg 1, and the paper's signs: the actuator torques u --
    for a URDF whose joint axes are -y the file's torques about the URDF axes are ``-u``, which
    :func:`hzd_pin.gait_builder.build_gait` applies), ``force`` (N, 2).  Each phase has
    ``n_per_phase`` samples including both ends; the boundary time appears twice.
    """
    if not step.success:
        raise ValueError(f"cannot sample a failed step: {step.message}")
    out = {k: [] for k in ("t", "phase", "q", "v", "a", "tau", "force")}
    n_ssp = runner.ssp.dim
    for name, phase, sol, t0, duration, dim in (
        ("ssp", runner.ssp, step.sol_ssp, 0.0, step.t_ssp, n_ssp),
        ("flight", runner.flight, step.sol_flight, step.t_ssp, step.t_flight, 6),
    ):
        for t in np.linspace(0.0, duration, n_per_phase):
            fs = phase.full_state(sol(t)[:dim])
            out["t"].append(t0 + t)
            out["phase"].append(name)
            for key, value in zip(("q", "v", "a", "tau", "force"), fs):
                out[key].append(value)
    return {k: (np.array(v) if k != "phase" else v) for k, v in out.items()}


def hybrid_step(robot, alpha_ssp, alpha_flight, xi_ssp, xi_flight, ground, z_ssp_plus,
                options: StepOptions = StepOptions(), variational: bool = False) -> StepResult:
    """One-call convenience: build a :class:`HybridRunner` and take one step."""
    return HybridRunner(robot, alpha_ssp, alpha_flight, xi_ssp, xi_flight, ground, options).step(
        z_ssp_plus, variational)
