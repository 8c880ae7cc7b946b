"""Tests of hzd_pin.floquet against analytic toy hybrid systems (Sect. 4.3, eqs. (15)-(16)).

* a bouncing ball (closed-form flow, restitution e): saltation, apex Poincare map e^2,
  the conservative case e = 1, and the saltation/fundamental-matrix product against finite
  differences of the closed-form time-T map across a bounce;
* a vertical spring-damper hopper with a take-off thrust, whose stance is linear, so its
  multiplier is known in closed form (gravity-compensated stance) or from the closed-form
  stance solution plus a scalar root (plain gravity);
* the same hopper with a 3-D flight state (a decaying flight actuator state that the
  landing map forgets): saltation between spaces of different dimension on a periodic
  orbit, and section independence across the dimension change;
* random monodromies with a known spectrum, grazing, shapes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.linalg import expm
from scipy.optimize import brentq

from hzd_pin.floquet import (
    FD_RELATIVE_STEP,
    GRAZING_TOL,
    METHODS,
    STABILITY_ROWS,
    FloquetResult,
    GrazingError,
    finite_difference_jacobian,
    floquet_multipliers,
    monodromy_from_pieces,
    orthogonal_complement,
    project_monodromy,
    saltation_matrix,
    stability_margins,
)

G = 9.81  # m/s^2
RTOL = 1e-12  # DOP853 tolerances for the hopper phases and their variational equations
ATOL = 1e-12
# FD step for maps evaluated by the integrator: the rule RTOL^(1/3) = 1e-4 is safe, but on
# these smooth phases DOP853 is far more accurate than RTOL, and 1e-5 is measured to be the
# sweet spot (FD error ~1e-10 against ~1e-8 at 1e-4, truncation ~h^2 dominating above it)
FD_STEP_INTEGRATED = 1e-5
T_MAX = 10.0  # s, no phase of the toys lasts this long
EXACT = 1e-12  # agreement expected between closed forms (rounding only)
MULT_TOL = 1e-8  # saltation+variational multipliers against closed forms / each other
FD_TOL = 1e-6  # the brief's bound for saltation monodromy against FD of a step map


def nontrivial_close(a, b, tol):
    """Max distance between two multiplier lists (same length), matched greedily."""
    a, b = list(np.asarray(a, complex)), list(np.asarray(b, complex))
    assert len(a) == len(b)
    worst = 0.0
    for x in a:
        j = int(np.argmin([abs(x - y) for y in b]))
        worst = max(worst, abs(x - b.pop(j)))
    assert worst <= tol, f"multipliers differ by {worst:.3e} > {tol:.1e}"
    return worst


# =================================================================== bouncing ball
# State (z, w): height (m) and vertical velocity (m/s).  Flow z' = w, w' = -G; guard z = 0
# with w < 0; reset (z, w) -> (0, -e w).


def ball_field(z):
    return np.array([z[1], -G])


def ball_fundamental(t):
    """dPhi/dz0 of the ballistic flow over time t: [[1, t], [0, 1]]."""
    return np.array([[1.0, t], [0.0, 1.0]])


def ball_impact_saltation(w_minus, e):
    z_minus = np.array([0.0, w_minus])
    z_plus = np.array([0.0, -e * w_minus])
    return saltation_matrix(
        reset_jacobian=[[0.0, 0.0], [0.0, -e]],
        f_minus=ball_field(z_minus),
        f_plus=ball_field(z_plus),
        guard_gradient=[1.0, 0.0],
    )


def ball_time_to_impact(z0):
    z, w = z0
    return (w + math.sqrt(w * w + 2.0 * G * z)) / G


def ball_time_map(z0, T, e):
    """Closed-form state after time T from z0 = (z, w), with exactly one bounce in (0, T)."""
    z, w = z0
    t_hit = ball_time_to_impact(z0)
    w_plus = -e * (w - G * t_hit)
    tau = T - t_hit
    assert 0.0 < tau < 2.0 * w_plus / G, "the toy time map handles exactly one bounce"
    return np.array([w_plus * tau - 0.5 * G * tau**2, w_plus - G * tau])


def ball_monodromy(z0, T, e):
    """Eq. (15) for one bounce: dPhi(T - t_hit) C_impact dPhi(t_hit)."""
    t_hit = ball_time_to_impact(z0)
    w_minus = z0[1] - G * t_hit
    return monodromy_from_pieces(
        [ball_fundamental(t_hit), ball_impact_saltation(w_minus, e), ball_fundamental(T - t_hit)]
    )


def ball_apex_map(h, e):
    """Apex height -> next apex height, from the closed-form motion (= e^2 h)."""
    w_minus = -G * math.sqrt(2.0 * h / G)
    return (e * w_minus) ** 2 / (2.0 * G)


def test_ball_impact_saltation_closed_form():
    """C = [[-e, 0], [-(1 + e) g / w-, -e]] (Leine & Nijmeijer), det C = e^2."""
    e, w_minus = 0.7, -3.0
    C = ball_impact_saltation(w_minus, e)
    expected = np.array([[-e, 0.0], [-(1.0 + e) * G / w_minus, -e]])
    np.testing.assert_allclose(C, expected, rtol=EXACT, atol=EXACT)
    assert np.linalg.det(C) == pytest.approx(e**2, rel=EXACT)


def test_ball_saltation_independent_of_reset_off_the_guard():
    """Only the reset on the guard matters: (0, -e w) and (z, -e w) give the same C."""
    e, w_minus = 0.7, -3.0
    f_minus, f_plus = ball_field([0.0, w_minus]), ball_field([0.0, -e * w_minus])
    C_zero = saltation_matrix([[0.0, 0.0], [0.0, -e]], f_minus, f_plus, [1.0, 0.0])
    C_keep = saltation_matrix([[1.0, 0.0], [0.0, -e]], f_minus, f_plus, [1.0, 0.0])
    np.testing.assert_allclose(C_zero, C_keep, rtol=EXACT, atol=EXACT)


@pytest.mark.parametrize("e", [1.0, 0.8, 0.3])
@pytest.mark.parametrize("z0, frac", [((1.0, 0.3), 0.3), ((0.4, -2.0), 0.8), ((2.0, 0.0), 0.55)])
def test_ball_monodromy_matches_fd_of_time_map(e, z0, frac):
    """Saltation x fundamental matrices = FD Jacobian of the closed-form time-T map.

    Not a periodic orbit: T ends a fraction ``frac`` into the flight after the bounce.
    """
    z0 = np.array(z0)
    t_hit = ball_time_to_impact(z0)
    T = t_hit + frac * 2.0 * e * (G * t_hit - z0[1]) / G
    M = ball_monodromy(z0, T, e)
    J = finite_difference_jacobian(lambda z: ball_time_map(z, T, e), z0)
    err = np.abs(M - J).max() / np.abs(J).max()
    assert err <= FD_TOL, f"relative error {err:.2e}"


def test_ball_conservative_orbit_has_double_multiplier_one():
    """e = 1: every apex height is a periodic orbit (period 2 sqrt(2h/g)).

    The nontrivial multiplier is 1 too: a perturbation of the energy lands on the
    neighbouring periodic orbit, which neither approaches nor leaves (neutral).  M is then a
    Jordan block [[1, 0], [2g/sqrt(2gh), 1]] -- the shear is the change of the period with
    the energy -- so eig(M) finds the double 1 only to ~sqrt(eps), while the projection of
    eq. (16) removes the flow direction and returns 1 to rounding.
    """
    h = 1.3
    z_apex = np.array([h, 0.0])
    T = 2.0 * math.sqrt(2.0 * h / G)
    np.testing.assert_allclose(ball_time_map(z_apex, T, 1.0), z_apex, atol=EXACT)
    M = ball_monodromy(z_apex, T, 1.0)
    np.testing.assert_allclose(M, [[1.0, 0.0], [2.0 * G / math.sqrt(2.0 * G * h), 1.0]], atol=EXACT)
    res = floquet_multipliers(M, ball_field(z_apex))
    assert res.flow_residual <= EXACT
    assert abs(res.multipliers[0] - 1.0) <= EXACT
    assert abs(res.trivial - 1.0) <= 1e-7  # defective M: sqrt(eps)-accurate only

    # the same orbit based at a point in mid-fall: the flow is no longer axis-aligned
    z_mid = np.array([0.5, -math.sqrt(2.0 * G * (h - 0.5))])
    M_mid = ball_monodromy(z_mid, T, 1.0)
    np.testing.assert_allclose(ball_time_map(z_mid, T, 1.0), z_mid, atol=EXACT)
    res_mid = floquet_multipliers(M_mid, ball_field(z_mid))
    assert res_mid.flow_residual <= EXACT
    assert abs(res_mid.multipliers[0] - 1.0) <= 1e-10
    assert abs(res_mid.trivial - 1.0) <= 1e-7  # measured 2.3e-8: the Jordan block again


@pytest.mark.parametrize("e", [0.9, 0.6, 0.2])
def test_ball_apex_poincare_map_equals_projected_monodromy(e):
    """e < 1: no periodic orbit, but the apex map h -> e^2 h has multiplier e^2.

    From the apex (h, 0): fall time t1 = sqrt(2h/g), impact velocity w- = -g t1, rise time
    t2 = e t1 to the next apex (e^2 h, 0).  M = dPhi(t2) C dPhi(t1) = [[e^2, 0], [-(1+e) g/w-, 1]].
    The Poincare map of the apex section {w = 0} in the coordinate h has derivative
    DP = Q^T (I - f1 n^T / (n . f1)) M Q with n = (0, 1), Q = (1, 0) and f1 = f at the next
    apex.  The apex field is (0, -g) for *every* apex height, so f1 = f0 is parallel to n,
    the oblique projection is the orthogonal one, and DP = Q^T M Q = M_11 = e^2: eq. (16)
    at the apex is the Poincare map Jacobian although the orbit is not periodic.  For the
    same reason M f0 = f0 exactly: the trivial multiplier 1 is there, det M = e^2.
    """
    h = 1.3
    z_apex = np.array([h, 0.0])
    T = (1.0 + e) * math.sqrt(2.0 * h / G)
    M = ball_monodromy(z_apex, T, e)
    np.testing.assert_allclose(ball_time_map(z_apex, T, e), [e**2 * h, 0.0], atol=EXACT)
    w_minus = -math.sqrt(2.0 * G * h)
    np.testing.assert_allclose(M, [[e**2, 0.0], [-(1.0 + e) * G / w_minus, 1.0]], atol=EXACT)

    D = project_monodromy(M, ball_field(z_apex))
    assert D.shape == (1, 1)
    assert D[0, 0] == pytest.approx(e**2, abs=EXACT)

    dP = finite_difference_jacobian(lambda x: [ball_apex_map(x[0], e)], [h])
    assert dP[0, 0] == pytest.approx(e**2, abs=1e-9)
    res = floquet_multipliers(M, ball_field(z_apex))
    assert res.multipliers[0].real == pytest.approx(dP[0, 0], abs=1e-9)
    assert abs(res.trivial - 1.0) <= 1e-12 and res.flow_residual <= EXACT


def test_ball_grazing_raises():
    """Touching the ground with zero velocity is a grazing contact: no saltation matrix."""
    with pytest.raises(GrazingError, match="grazing"):
        ball_impact_saltation(0.0, 0.8)
    with pytest.raises(ValueError, match="grazing"):  # GrazingError is a ValueError
        ball_impact_saltation(-1e-12, 0.8)  # |dg.f|/(|dg||f|) = 1e-13 < GRAZING_TOL
    ball_impact_saltation(-1e-6, 0.8)  # transversal enough: fine


# =================================================================== hopper
# Point mass on a massless vertical leg, state (z, w): height of the mass (m), vertical
# velocity (m/s); rest length l0.  Flight (z > l0): z'' = -g.  Stance (z < l0): z'' = -g_s
# - (k (z - l0) + c w) / m with g_s = 0 when a constant actuator force m g compensates
# gravity in stance, g_s = g otherwise.  Touchdown: z = l0 descending, identity reset.
# Take-off: z = l0 ascending -- the spring is at rest length (zero spring force); the damper
# still pulls with -c w, a toy simplification that makes the stance time state-independent
# when gravity is compensated.  Energy injection: a take-off thrust w+ = w- + dw.  The
# augmented variant adds a flight actuator state p: z'' = -g + kappa p, p' = -p / tau,
# set to p0 at take-off and dropped at touchdown (3-D flight state, 2-D stance state).


@dataclass(frozen=True)
class Hopper:
    mass: float = 1.0  # kg
    stiffness: float = 1000.0  # N/m
    damping: float = 4.0  # N s/m
    rest_length: float = 1.0  # m
    thrust: float = 0.4  # m/s, take-off velocity increment
    compensate_gravity: bool = True
    flight_gain: float | None = None  # m/s^2 per unit p; None: no flight state p
    flight_p0: float = 1.0
    flight_tau: float = 0.1  # s

    # --- derived constants of the linear stance
    @property
    def sigma(self):
        return self.damping / (2.0 * self.mass)

    @property
    def omega0(self):
        return math.sqrt(self.stiffness / self.mass)

    @property
    def omega_d(self):
        return math.sqrt(self.omega0**2 - self.sigma**2)

    @property
    def g_stance(self):
        return 0.0 if self.compensate_gravity else G

    @property
    def augmented(self):
        return self.flight_gain is not None

    @property
    def n_flight(self):
        return 3 if self.augmented else 2

    # --- vector fields and their Jacobians
    def flight(self, z):
        if not self.augmented:
            return np.array([z[1], -G])
        return np.array([z[1], -G + self.flight_gain * z[2], -z[2] / self.flight_tau])

    def flight_jac(self, z):
        if not self.augmented:
            return np.array([[0.0, 1.0], [0.0, 0.0]])
        return np.array([[0.0, 1.0, 0.0], [0.0, 0.0, self.flight_gain],
                         [0.0, 0.0, -1.0 / self.flight_tau]])

    def stance(self, z):
        y = z[0] - self.rest_length
        return np.array([z[1], -self.g_stance - (self.stiffness * y + self.damping * z[1]) / self.mass])

    def stance_jac(self, z):
        return np.array([[0.0, 1.0], [-self.stiffness / self.mass, -self.damping / self.mass]])

    # --- guards and resets
    def leg_guard(self, z):
        return z[0] - self.rest_length

    def leg_guard_grad(self, z):
        return np.eye(len(z))[0]

    def touchdown(self, z):
        return np.array(z[:2], dtype=float)

    def touchdown_jac(self, z):
        return np.eye(2, self.n_flight)

    def takeoff(self, z):
        out = [z[0], z[1] + self.thrust] + ([self.flight_p0] if self.augmented else [])
        return np.array(out)

    def takeoff_jac(self, z):
        return np.eye(self.n_flight, 2)

    # --- closed-form stance (from touchdown at z = l0 with speed v)
    def stance_takeoff(self, v):
        """(stance time t_s, take-off speed v_to, d v_to / d v) from the linear solution.

        y = z - l0 = exp(-sigma t) (delta cos wd t + B sin wd t) - delta, delta = g_s/w0^2,
        B = (sigma delta - v)/wd; take-off at the first return y(t_s) = 0; derivatives by
        the implicit-function theorem: dt_s/dv = -(dy/dv)/y', dv_to/dv = dy'/dv + y'' dt_s/dv.
        """
        s, wd, w0 = self.sigma, self.omega_d, self.omega0
        delta = self.g_stance / w0**2
        B = (s * delta - v) / wd

        def y(t):
            return math.exp(-s * t) * (delta * math.cos(wd * t) + B * math.sin(wd * t)) - delta

        def ydot(t):
            return math.exp(-s * t) * ((wd * B - s * delta) * math.cos(wd * t)
                                       - (s * B + wd * delta) * math.sin(wd * t))

        if delta == 0.0:
            t_s = math.pi / wd  # y = -(v/wd) exp(-sigma t) sin(wd t): state-independent
        else:
            grid = np.linspace(0.0, 2.0 * math.pi / wd, 4001)[1:]
            vals = np.array([y(t) for t in grid])
            up = np.flatnonzero((vals[:-1] < 0.0) & (vals[1:] >= 0.0))
            assert up.size, f"no lift-off for touchdown speed {v}"
            t_s = brentq(y, grid[up[0]], grid[up[0] + 1], xtol=1e-16, rtol=4 * np.finfo(float).eps)
        v_to = ydot(t_s)
        dy_dv = -math.exp(-s * t_s) * math.sin(wd * t_s) / wd
        dydot_dv = -math.exp(-s * t_s) * (wd * math.cos(wd * t_s) - s * math.sin(wd * t_s)) / wd
        yddot = -self.g_stance - 2.0 * s * v_to
        dts_dv = -dy_dv / v_to
        return t_s, v_to, dydot_dv + yddot * dts_dv

    def analytic_orbit(self):
        """(apex height h*, nontrivial multiplier) of the plain (2-D) hopper.

        The flight is conservative, so touchdown speed = take-off speed after the thrust:
        v_{k+1} = v_to(v_k) + dw.  Fixed point v*; the multiplier is v_to'(v*) (the same in
        the apex coordinate h = l0 + v^2/(2g): conjugation by a smooth map at a fixed point).
        Gravity-compensated: v_to = r v, r = exp(-sigma pi / wd), v* = dw / (1 - r).
        """
        assert not self.augmented
        if self.compensate_gravity:
            r = math.exp(-self.sigma * math.pi / self.omega_d)
            v_star = self.thrust / (1.0 - r)
        else:
            guess = self.thrust / (1.0 - math.exp(-self.sigma * math.pi / self.omega_d))
            v_star = brentq(lambda v: self.stance_takeoff(v)[1] + self.thrust - v,
                            0.5 * guess, 3.0 * guess, xtol=1e-15, rtol=4 * np.finfo(float).eps)
        return self.rest_length + v_star**2 / (2.0 * G), self.stance_takeoff(v_star)[2]


# --- a small generic hybrid simulator producing the pieces of eq. (15)
@dataclass(frozen=True)
class Flow:
    field: Callable
    jac: Callable
    guard: Callable | None  # terminal event g(z) = 0 ...
    direction: float = 0.0  # ... crossed in this direction


@dataclass(frozen=True)
class Jump:
    reset: Callable
    reset_jac: Callable
    guard_grad: Callable
    field_minus: Callable
    field_plus: Callable


def _flow(seg: Flow, z0, duration=None):
    """Integrate a phase and its variational equation; returns (t, z, dPhi)."""
    n = len(z0)

    def rhs(t, y):
        z, Phi = y[:n], y[n:].reshape(n, n)
        return np.concatenate([seg.field(z), (seg.jac(z) @ Phi).ravel()])

    y0 = np.concatenate([z0, np.eye(n).ravel()])
    if duration is not None:
        sol = solve_ivp(rhs, (0.0, duration), y0, method="DOP853", rtol=RTOL, atol=ATOL)
        assert sol.success, sol.message
        return duration, sol.y[:n, -1], sol.y[n:, -1].reshape(n, n)

    def event(t, y):
        return seg.guard(y[:n])

    event.terminal, event.direction = True, seg.direction
    sol = solve_ivp(rhs, (0.0, T_MAX), y0, method="DOP853", rtol=RTOL, atol=ATOL, events=event)
    assert sol.status == 1 and len(sol.t_events[0]) == 1, "the phase did not reach its guard"
    y = sol.y_events[0][0]
    return sol.t_events[0][0], y[:n], y[n:].reshape(n, n)


def run(segments, z0, t_final=None):
    """Run a hybrid cycle; returns (z_end, total time, pieces, states before each segment).

    With ``t_final`` the last flow runs for the remaining time instead of to its guard
    (the time-T map, whose Jacobian is the product of the pieces).
    """
    z, t, pieces, states = np.asarray(z0, float), 0.0, [], []
    for k, seg in enumerate(segments):
        states.append(z)
        if isinstance(seg, Jump):
            pieces.append(saltation_matrix(seg.reset_jac(z), seg.field_minus(z),
                                           seg.field_plus(seg.reset(z)), seg.guard_grad(z)))
            z = seg.reset(z)
        else:
            last = t_final is not None and k == len(segments) - 1
            dt, z, Phi = _flow(seg, z, duration=t_final - t if last else None)
            t += dt
            pieces.append(Phi)
    return z, t, pieces, states


def hopper_cycle(hp: Hopper, section: str):
    """The segments of one period starting at a section (base point of the monodromy).

    'apex': flight apex; 'touchdown': z_f^-, before the landing map (eq. (15)'s base);
    'stance_start': z_s^+ just after landing; 'takeoff': z_s^-, before the take-off map.
    Returns (segments, field at the base point).
    """
    flight_td = Flow(hp.flight, hp.flight_jac, hp.leg_guard, -1.0)
    flight_apex = Flow(hp.flight, hp.flight_jac, lambda z: z[1], -1.0)
    stance = Flow(hp.stance, hp.stance_jac, hp.leg_guard, +1.0)
    td = Jump(hp.touchdown, hp.touchdown_jac, hp.leg_guard_grad, hp.flight, hp.stance)
    to = Jump(hp.takeoff, hp.takeoff_jac, hp.leg_guard_grad, hp.stance, hp.flight)
    cycles = {
        "apex": ([flight_td, td, stance, to, flight_apex], hp.flight),
        "touchdown": ([td, stance, to, flight_td], hp.flight),
        "stance_start": ([stance, to, flight_td, td], hp.stance),
        "takeoff": ([to, flight_td, td, stance], hp.stance),
    }
    return cycles[section]


def hopper_base_points(hp: Hopper, z_apex):
    """Points of the orbit through z_apex at which each section's cycle starts."""
    segments, _ = hopper_cycle(hp, "apex")
    _, _, _, states = run(segments, z_apex)
    return {"apex": states[0], "touchdown": states[1], "stance_start": states[2], "takeoff": states[3]}


def hopper_monodromy(hp: Hopper, z_base, section):
    segments, field = hopper_cycle(hp, section)
    z_end, period, pieces, _ = run(segments, z_base)
    return monodromy_from_pieces(pieces), field(z_base), z_end, period


def apex_state(hp: Hopper, h, p=None):
    return np.array([h, 0.0] + ([hp.flight_p0 if p is None else p] if hp.augmented else []))


def apex_poincare_map(hp: Hopper, x):
    """Apex section {w = 0} in coordinates (h[, p]) -> next apex."""
    segments, _ = hopper_cycle(hp, "apex")
    z0 = apex_state(hp, x[0], x[1] if hp.augmented else None)
    z_end = run(segments, z0)[0]
    return np.delete(z_end, 1)


HOPPERS = {
    "gravity-compensated": Hopper(compensate_gravity=True),
    "plain-gravity": Hopper(compensate_gravity=False),
}


@pytest.fixture(scope="module", params=sorted(HOPPERS))
def hopper_orbit(request):
    hp = HOPPERS[request.param]
    h_star, lam = hp.analytic_orbit()
    z_apex = apex_state(hp, h_star)
    M, f, z_end, period = hopper_monodromy(hp, z_apex, "apex")
    return hp, z_apex, lam, M, f, z_end, period


def test_hopper_closed_form_multiplier():
    """Gravity-compensated stance: t_s = pi/wd for every v, multiplier r = exp(-sigma pi/wd)."""
    hp = HOPPERS["gravity-compensated"]
    r = math.exp(-hp.sigma * math.pi / hp.omega_d)
    for v in (1.0, 2.2, 5.0):
        t_s, v_to, dv = hp.stance_takeoff(v)
        assert t_s == pytest.approx(math.pi / hp.omega_d, rel=EXACT)
        assert v_to == pytest.approx(r * v, rel=EXACT) and dv == pytest.approx(r, rel=EXACT)
    assert hp.analytic_orbit()[1] == pytest.approx(r, rel=EXACT)


def test_hopper_orbit_is_periodic(hopper_orbit):
    hp, z_apex, _, _, _, z_end, _ = hopper_orbit
    np.testing.assert_allclose(z_end, z_apex, atol=1e-10)


def test_hopper_trivial_multiplier_is_one(hopper_orbit):
    """(a) M f = f and the eigenvalue of M at 1, on the periodic orbit."""
    _, _, _, M, f, _, _ = hopper_orbit
    res = floquet_multipliers(M, f)
    assert res.flow_residual <= 1e-9
    assert abs(res.trivial - 1.0) <= 1e-8


def test_hopper_multiplier_matches_fd_poincare_map(hopper_orbit):
    """(b) eq. (16) from saltation + variational matrices = FD of the apex-to-apex map."""
    hp, z_apex, _, M, f, _, _ = hopper_orbit
    res = floquet_multipliers(M, f)
    dP = finite_difference_jacobian(lambda x: apex_poincare_map(hp, x), [z_apex[0]],
                                    step=FD_STEP_INTEGRATED)
    assert dP.shape == (1, 1) and res.multipliers.shape == (1,)
    assert abs(res.multipliers[0] - dP[0, 0]) <= FD_TOL


def test_hopper_multiplier_matches_analytic(hopper_orbit):
    """(c) ... and equals the closed-form / closed-form-plus-root value v_to'(v*)."""
    _, _, lam, M, f, _, _ = hopper_orbit
    for method in METHODS:
        res = floquet_multipliers(M, f, method=method)
        assert res.method == method
        assert abs(res.multipliers[0] - lam) <= MULT_TOL
        assert res.max_abs == pytest.approx(abs(lam), abs=MULT_TOL)
    assert 0.0 < lam < 1.0  # a stable hop


def test_hopper_monodromy_matches_fd_of_time_map(hopper_orbit):
    """The whole 2x2 product of eq. (15) = FD Jacobian of the time-T map (T fixed)."""
    hp, z_apex, _, M, _, _, period = hopper_orbit
    segments, _ = hopper_cycle(hp, "apex")
    J = finite_difference_jacobian(lambda z: run(segments, z, t_final=period)[0], z_apex,
                                   step=FD_STEP_INTEGRATED)
    assert np.abs(M - J).max() / np.abs(J).max() <= FD_TOL


@pytest.mark.parametrize("section", ["touchdown", "stance_start", "takeoff"])
def test_hopper_multiplier_is_section_independent(hopper_orbit, section):
    """Monodromy based at the landing surface (eq. (15)), after landing, at take-off."""
    hp, z_apex, lam, M_apex, f_apex, _, period = hopper_orbit
    z_base = hopper_base_points(hp, z_apex)[section]
    M, f, z_end, period_here = hopper_monodromy(hp, z_base, section)
    assert period_here == pytest.approx(period, rel=1e-10)
    res = floquet_multipliers(M, f)
    assert res.flow_residual <= 1e-9
    assert abs(res.multipliers[0] - floquet_multipliers(M_apex, f_apex).multipliers[0]) <= MULT_TOL
    assert abs(res.multipliers[0] - lam) <= MULT_TOL
    assert not np.allclose(M, M_apex, atol=1e-3)  # different matrices, same spectrum


def test_hopper_flow_from_the_wrong_side_of_the_reset_is_caught(hopper_orbit):
    """At z_f^- the flow is the flight field; the stance field after landing is wrong."""
    hp, z_apex, lam, _, _, _, _ = hopper_orbit
    z_f_minus = hopper_base_points(hp, z_apex)["touchdown"]
    M, f_right, _, _ = hopper_monodromy(hp, z_f_minus, "touchdown")
    f_wrong = hp.stance(hp.touchdown(z_f_minus))
    good, bad = floquet_multipliers(M, f_right), floquet_multipliers(M, f_wrong)
    assert good.flow_residual <= 1e-9 and bad.flow_residual >= 1e-2
    assert abs(good.multipliers[0] - lam) <= MULT_TOL
    assert abs(bad.multipliers[0] - lam) >= 1e-3


# --- the dimension-changing hopper (3-D flight, 2-D stance)
AUGMENTED = Hopper(compensate_gravity=False, flight_gain=3.0, flight_p0=1.0, flight_tau=0.1)


@pytest.fixture(scope="module")
def augmented_orbit():
    """Periodic orbit found on the take-off section {z = l0} (1-D: the stance velocity)."""
    hp = AUGMENTED
    segments, _ = hopper_cycle(hp, "takeoff")

    def excess(w):
        return run(segments, [hp.rest_length, w])[0][1] - w

    w_star = brentq(excess, 1.0, 4.0, xtol=1e-14)
    z_takeoff = np.array([hp.rest_length, w_star])
    # the apex of this orbit: run take-off -> apex
    to = hopper_cycle(hp, "apex")[0][3]
    flight_apex = hopper_cycle(hp, "apex")[0][4]
    z_apex = run([to, flight_apex], z_takeoff)[0]
    return hp, z_takeoff, z_apex


def test_augmented_saltation_shapes(augmented_orbit):
    hp, _, z_apex = augmented_orbit
    _, _, pieces, _ = run(hopper_cycle(hp, "apex")[0], z_apex)
    assert [p.shape for p in pieces] == [(3, 3), (2, 3), (2, 2), (3, 2), (3, 3)]


def test_augmented_multipliers_across_dimensions(augmented_orbit):
    """3x3 monodromy at the apex / landing surface, 2x2 at take-off: same nonzero multipliers.

    M(apex) = B A and M(take-off) = A B with A (2x3), B (3x2): the 3x3 one has rank <= 2 and
    so one extra multiplier 0.
    """
    hp, z_takeoff, z_apex = augmented_orbit
    M3, f3, z_end, _ = hopper_monodromy(hp, z_apex, "apex")
    np.testing.assert_allclose(z_end, z_apex, atol=1e-10)
    res3 = floquet_multipliers(M3, f3)
    M2, f2, _, _ = hopper_monodromy(hp, z_takeoff, "takeoff")
    res2 = floquet_multipliers(M2, f2)
    z_f_minus = hopper_base_points(hp, z_apex)["touchdown"]
    M3b, f3b, _, _ = hopper_monodromy(hp, z_f_minus, "touchdown")
    res3b = floquet_multipliers(M3b, f3b)

    assert M3.shape == (3, 3) and M2.shape == (2, 2)
    for res in (res2, res3, res3b):
        assert res.flow_residual <= 1e-9 and abs(res.trivial - 1.0) <= 1e-8
    assert res3.multipliers.shape == (2,) and res2.multipliers.shape == (1,)
    assert abs(res3.multipliers[1]) <= 1e-9  # the extra zero
    assert abs(res3b.multipliers[1]) <= 1e-9
    assert abs(res3.multipliers[0] - res2.multipliers[0]) <= MULT_TOL
    assert abs(res3b.multipliers[0] - res2.multipliers[0]) <= MULT_TOL
    assert res3.max_abs == pytest.approx(res2.max_abs, abs=MULT_TOL)

    # the independent check: FD Jacobian of the 2-D apex Poincare map (h, p) -> (h', p')
    x_apex = np.delete(z_apex, 1)
    dP = finite_difference_jacobian(lambda x: apex_poincare_map(hp, x), x_apex, step=FD_STEP_INTEGRATED)
    nontrivial_close(np.linalg.eigvals(dP), res3.multipliers, FD_TOL)


# =================================================================== random monodromies
def _random_monodromy(seed, n):
    """M = S diag(1, lambdas, complex pair as a real 2x2 block) S^-1, first column of S = f."""
    rng = np.random.default_rng(seed)
    n_real = n - 3
    lam_real = rng.uniform(-0.95, 0.95, n_real)
    rho, theta = rng.uniform(0.1, 1.5), rng.uniform(0.2, 3.0)
    a, b = rho * math.cos(theta), rho * math.sin(theta)
    J = np.zeros((n, n))
    J[0, 0] = 1.0
    J[1:1 + n_real, 1:1 + n_real] = np.diag(lam_real)
    J[-2:, -2:] = [[a, -b], [b, a]]
    while True:
        S = rng.normal(size=(n, n)) * rng.uniform(0.1, 10.0)
        if np.linalg.cond(S) < 1e3:
            break
    f = S[:, 0]
    M = S @ J @ np.linalg.inv(S)
    return M, f, np.concatenate([lam_real, [a + 1j * b, a - 1j * b]])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 8))
def test_random_monodromy_recovers_nontrivial_multipliers(seed, n):
    M, f, expected = _random_monodromy(seed, n)
    res = floquet_multipliers(M, f)
    assert isinstance(res, FloquetResult)
    assert res.multipliers.shape == (n - 1,)
    assert np.all(np.diff(np.abs(res.multipliers)) <= 1e-12)  # decreasing modulus
    nontrivial_close(res.multipliers, expected, 1e-9)
    nontrivial_close(np.linalg.eigvals(project_monodromy(M, f)), expected, 1e-9)
    nontrivial_close(floquet_multipliers(M, f, method="deflation").multipliers, expected, 1e-9)
    assert abs(res.trivial - 1.0) <= 1e-9 and res.flow_residual <= 1e-12
    assert res.max_abs == pytest.approx(np.abs(expected).max(), abs=1e-9)
    # any other orthonormal basis of the complement gives a similar matrix
    R = np.linalg.qr(np.random.default_rng(seed + 1).normal(size=(n - 1, n - 1)))[0]
    Q = orthogonal_complement(f) @ R
    nontrivial_close(np.linalg.eigvals(Q.T @ M @ Q), expected, 1e-9)
    # the flow's scale and sign do not matter
    nontrivial_close(floquet_multipliers(M, -3.7 * f).multipliers, expected, 1e-9)


def test_projection_needs_m_f_equal_f():
    """With M f != f the projected eigenvalues are not M's: flow_residual says so."""
    M, f, expected = _random_monodromy(7, 5)
    rng = np.random.default_rng(0)
    M_bad = M + 1e-3 * rng.normal(size=M.shape)
    res = floquet_multipliers(M_bad, f)
    assert res.flow_residual >= 1e-4
    lam_M = np.linalg.eigvals(M_bad)
    lam_M = np.delete(lam_M, np.argmin(abs(lam_M - 1.0)))
    with pytest.raises(AssertionError):
        nontrivial_close(res.multipliers, lam_M, 1e-9)


def test_result_is_immutable_and_sorted():
    M, f, _ = _random_monodromy(3, 6)
    res = floquet_multipliers(M, f)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.max_abs = 0.0
    with pytest.raises(ValueError):
        res.multipliers[0] = 0.0
    mods = np.abs(res.multipliers)
    assert np.all(mods[:-1] >= mods[1:] - 1e-12)
    assert res.max_abs == pytest.approx(mods[0])
    pair = np.flatnonzero(np.abs(res.multipliers.imag) > 1e-9)
    assert res.multipliers[pair[0]].imag > 0  # conjugate pair: positive imaginary part first


# =================================================================== saltation properties
@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_minus=st.integers(1, 6), n_plus=st.integers(1, 6))
def test_saltation_maps_flow_to_flow_and_is_reset_on_the_guard(seed, n_minus, n_plus):
    """C f- = f+ and C v = DDelta v for v tangent to the guard (dg . v = 0)."""
    rng = np.random.default_rng(seed)
    DDelta = rng.normal(size=(n_plus, n_minus))
    f_minus, f_plus, dg = rng.normal(size=n_minus), rng.normal(size=n_plus), rng.normal(size=n_minus)
    f_minus += dg * (0.5 + abs(dg @ f_minus)) / (dg @ dg)  # transversal: dg.f- well away from 0
    C = saltation_matrix(DDelta, f_minus, f_plus, dg)
    assert C.shape == (n_plus, n_minus)
    np.testing.assert_allclose(C @ f_minus, f_plus, atol=1e-10 * (1 + np.abs(f_plus).max()))
    if n_minus > 1:
        T = orthogonal_complement(dg)
        np.testing.assert_allclose(C @ T, DDelta @ T, atol=1e-10 * (1 + np.abs(DDelta).max()))


def test_saltation_dimension_change_matches_fd():
    """R^3 -> R^2 transition: sphere guard, nonlinear reset, linear flow after; vs FD."""
    a = np.array([0.8, -0.3, 0.5])  # constant field before: dPhi = I
    R = 1.5
    B = np.array([[-0.2, 1.0], [-2.0, -0.1]])  # linear field after: dPhi = expm(B t)
    T = 2.0

    def reset(x):
        return np.array([x[0] + x[1] ** 2, math.sin(x[2]) + x[0] * x[1]])

    def reset_jac(x):
        return np.array([[1.0, 2.0 * x[1], 0.0], [x[1], x[0], math.cos(x[2])]])

    def hit_time(x):
        xa, aa = x @ a, a @ a
        return (-xa + math.sqrt(xa**2 - aa * (x @ x - R**2))) / aa

    def time_map(x):
        tau = hit_time(x)
        return expm(B * (T - tau)) @ reset(x + a * tau)

    x0 = np.array([0.2, 0.4, -0.1])
    tau = hit_time(x0)
    x_hit = x0 + a * tau
    C = saltation_matrix(reset_jac(x_hit), a, B @ reset(x_hit), 2.0 * x_hit)
    assert C.shape == (2, 3)
    M = expm(B * (T - tau)) @ C  # (2, 3): a transition Jacobian, not a monodromy
    J = finite_difference_jacobian(time_map, x0)
    assert np.abs(M - J).max() / np.abs(J).max() <= 1e-8


def test_grazing_tolerance_is_relative():
    """Scaling the field or the gradient does not change the grazing decision."""
    DDelta = np.eye(2)
    for scale in (1e-8, 1.0, 1e8):
        f = scale * np.array([1.0, 0.5 * GRAZING_TOL])
        with pytest.raises(GrazingError):
            saltation_matrix(DDelta, f, f, [0.0, 1.0])
        f_ok = scale * np.array([1.0, 2.0 * GRAZING_TOL])
        saltation_matrix(DDelta, f_ok, f_ok, [0.0, 1e-3])
    with pytest.raises(GrazingError):
        saltation_matrix(DDelta, [0.0, 0.0], [1.0, 0.0], [1.0, 0.0])  # zero field
    with pytest.raises(GrazingError):
        saltation_matrix(DDelta, [1.0, 0.0], [1.0, 0.0], [0.0, 0.0])  # zero gradient


# =================================================================== shapes and inputs
@pytest.mark.parametrize("args, match", [
    (([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]), "f_minus"),
    (([[1.0, 0.0], [0.0, 1.0]], [1.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0]), "f_plus"),
    (([[1.0, 0.0], [0.0, 1.0]], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0, 0.0]), "guard_gradient"),
    (([1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]), "2-D"),
    (([[1.0, 0.0], [0.0, np.nan]], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]), "non-finite"),
])
def test_saltation_shape_errors(args, match):
    with pytest.raises(ValueError, match=match):
        saltation_matrix(*args)


def test_monodromy_from_pieces_order_and_errors():
    A = np.array([[1.0, 2.0], [0.0, 1.0]])
    B = np.array([[0.0, 1.0], [1.0, 0.0]])
    np.testing.assert_array_equal(monodromy_from_pieces([A, B]), B @ A)  # A applied first
    P = np.ones((3, 2))
    np.testing.assert_array_equal(monodromy_from_pieces([P, P.T]), P.T @ P)
    with pytest.raises(ValueError, match="piece 1"):
        monodromy_from_pieces([A, np.ones((2, 3))])
    with pytest.raises(ValueError, match="not a square"):
        monodromy_from_pieces([A, P])
    with pytest.raises(ValueError, match="at least one"):
        monodromy_from_pieces([])
    with pytest.raises(ValueError, match="2-D"):
        monodromy_from_pieces([np.ones(3)])


def test_projection_and_multiplier_input_errors():
    M = np.eye(3)
    with pytest.raises(ValueError, match="square"):
        project_monodromy(np.ones((3, 2)), [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="flow has 2"):
        project_monodromy(M, [1.0, 0.0])
    with pytest.raises(ValueError, match="zero vector"):
        project_monodromy(M, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="dimension >= 2"):
        floquet_multipliers([[1.0]], [1.0])
    with pytest.raises(ValueError, match="deflation, projection"):
        floquet_multipliers(M, [1.0, 0.0, 0.0], method="qz")
    with pytest.raises(ValueError, match="equilibrium"):
        floquet_multipliers(M, [0.0, 0.0, 0.0], method="deflation")


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 9),
       log_scale=st.floats(-150, 150), axis=st.booleans())
def test_orthogonal_complement_is_orthonormal(seed, n, log_scale, axis):
    rng = np.random.default_rng(seed)
    v = np.eye(n)[rng.integers(n)] if axis else rng.normal(size=n)
    v = v * 10.0**log_scale
    Q = orthogonal_complement(v)
    assert Q.shape == (n, n - 1)
    np.testing.assert_allclose(Q.T @ Q, np.eye(n - 1), atol=1e-14)
    np.testing.assert_allclose(Q.T @ (v / np.linalg.norm(v)), 0.0, atol=1e-14)


def test_finite_difference_jacobian():
    def F(x):
        return np.array([math.sin(x[0] * x[1]), math.exp(x[2]), x[0] ** 2, 1e3 * x[1]])

    x = np.array([0.3, -1.2, 40.0])  # a large coordinate: relative step
    J_exact = np.array([
        [x[1] * math.cos(x[0] * x[1]), x[0] * math.cos(x[0] * x[1]), 0.0],
        [0.0, 0.0, math.exp(x[2])],
        [2.0 * x[0], 0.0, 0.0],
        [0.0, 1e3, 0.0],
    ])
    J = finite_difference_jacobian(F, x)
    assert J.shape == (4, 3)
    np.testing.assert_allclose(J, J_exact, rtol=1e-8, atol=1e-9)
    assert finite_difference_jacobian(lambda x: x[0] ** 3, [2.0]).shape == (1, 1)  # scalar map
    J_per = finite_difference_jacobian(F, x, step=[1e-5, 1e-5, 1e-7])
    np.testing.assert_allclose(J_per, J_exact, rtol=1e-7, atol=1e-8)
    assert FD_RELATIVE_STEP == pytest.approx(6.06e-6, rel=1e-2)


@pytest.mark.parametrize("kwargs, match", [
    (dict(step_map=lambda x: x, z=np.ones((2, 2))), "1-D"),
    (dict(step_map=lambda x: x, z=[1.0], step=0.0), "positive"),
    (dict(step_map=lambda x: [np.nan], z=[1.0]), "finite"),
    (dict(step_map=lambda x: np.ones(int(x[0] > 1.0) + 1), z=[1.0]), "different lengths"),
    (dict(step_map=lambda x: x, z=[]), "empty"),
])
def test_finite_difference_jacobian_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        finite_difference_jacobian(**kwargs)


# ------------------------------------------------------------ stability_margins (constraint 23)
@pytest.mark.parametrize("seed", range(4))
def test_stability_margins_hold_exactly_when_max_modulus_is_within_the_bound(seed):
    """All rows >= 0 iff max |Lambda| <= r, on random real matrices of every size (the Jury
    conditions of the dominant pair plus the rest's max modulus are an exact reformulation)."""
    rng = np.random.default_rng(seed)
    checked = 0
    for _ in range(2000):
        n = int(rng.integers(1, 7))
        lam = np.linalg.eigvals(rng.normal(size=(n, n)) * rng.uniform(0.05, 0.8))
        r = rng.uniform(0.3, 1.5)
        if abs(np.abs(lam).max() - r) < 1e-9:
            continue  # on the boundary: either answer is right to rounding
        rows = stability_margins(rng.permutation(lam), r)  # any input order
        assert rows.shape == (STABILITY_ROWS,)
        assert bool(np.all(rows > 0)) == bool(np.abs(lam).max() < r)
        checked += 1
    assert checked > 1900


def test_stability_margins_are_r_minus_modulus_to_first_order_for_a_pair():
    r, eps = 0.9, 1e-4
    lam = (r - eps) * np.exp(1j * np.array([0.7, -0.7]))
    rows = stability_margins(np.append(lam, [0.3, -0.1]), r)
    assert rows[0] == pytest.approx(eps, rel=1e-3)
    assert rows[3] == pytest.approx(r - 0.3)
    assert rows[1] > 0 and rows[2] > 0


def _colliding(s):
    """Multipliers of a real matrix whose two largest, 0.95 +- sqrt(s), meet at s = 0 (a
    conjugate pair for s < 0, two reals for s > 0), beside a fixed pair of modulus 0.3."""
    A = np.zeros((4, 4))
    A[:2, :2] = [[0.95, 1.0], [s, 0.95]]
    A[2:, 2:] = 0.3 * np.array([[np.cos(1.0), -np.sin(1.0)], [np.sin(1.0), np.cos(1.0)]])
    return np.linalg.eigvals(A)


def test_stability_margins_are_smooth_where_the_dominant_multipliers_meet():
    """Through the collision at s = 0 max |Lambda| has a square-root branch point (its slope
    from the real side is 1 / (2 sqrt(s))); the rows are linear in s there (T = 1.9,
    D = 0.9025 - s): their difference quotients agree on both sides and at every step."""
    r = 1.0
    for h in (1e-3, 1e-5, 1e-7):
        left = (stability_margins(_colliding(0.0), r) - stability_margins(_colliding(-h), r)) / h
        right = (stability_margins(_colliding(h), r) - stability_margins(_colliding(0.0), r)) / h
        np.testing.assert_allclose(left, right, atol=1e-6)
        np.testing.assert_allclose(right[:3], [1.0 / (2 * r), -1.0 / (2 * r), -1.0 / (2 * r)], atol=1e-6)
        assert right[3] == pytest.approx(0.0, abs=1e-6)
    slope = [(np.abs(_colliding(h)).max() - 0.95) / h for h in (1e-3, 1e-5)]
    assert slope[1] > 9 * slope[0]  # the old row, max |Lambda|: ~1/(2 sqrt(h))


def test_stability_margins_input_errors():
    with pytest.raises(ValueError, match="bound"):
        stability_margins([0.5], 0.0)
    with pytest.raises(ValueError, match="no multipliers"):
        stability_margins([], 1.0)
