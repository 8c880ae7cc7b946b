"""Virtual constraints, posture, phase vector fields and transitions against Pinocchio and FD."""

import numpy as np
import pytest

from conftest import make_runner as runner_for
from fd import assert_jacobian, numerical_jacobian
from hzd_pin import bezier
from hzd_pin.ground import CompliantGround, HertzNormal, load_ground
from hzd_pin.posture import PostureMap, PostureTable, _flatten, rotation
from hzd_pin.robot import GRAVITY
from hzd_pin.step import HybridRunner
from hzd_pin.transitions import (compliant_landing, compliant_takeoff, inelastic_impact, relabel, rigid_landing,
                                 rigid_takeoff)
from hzd_pin.virtual_constraints import VirtualConstraint

COMPLIANT_GROUNDS = ["peat", "peat_silva", "hertz"]  # exponential, Silva and Hertz normal laws


def stance_ground(name):
    """A packaged ground, or ``"hertz"``: a Hertz normal law (K = 2e5 N/m^1.5, nu = 3/2) with
    peat's tangential law and mu, so that every normal law is exercised."""
    if name != "hertz":
        return load_ground(name)
    peat = load_ground("peat")
    return CompliantGround("hertz", peat.mu, HertzNormal(K=2e5), peat.tangential)


def stance_runner(robot, guess, name):
    """The heuristic controller on :func:`stance_ground` ``(name)``."""
    return HybridRunner(robot, guess.alpha_ssp, guess.alpha_flight, guess.xi_ssp, guess.xi_flight, stance_ground(name))


def in_contact_state(runner, penetration=0.004, xdot=2.0, zdot=-0.3, x=-0.05, theta=0.08, theta_dot=0.4):
    """A compliant SSP state with the stance foot in the ground."""
    m = runner.mass
    z = np.array([x, 0.0, theta, m * xdot, m * zdot, 0.0])
    P = runner.ssp.posture(runner.vc_ssp.phase(x))
    z[5] = P.inertia * theta_dot + P.beta * xdot / runner.vc_ssp.span
    z[1] = -(rotation(theta) @ P.rho_stance)[1] - penetration
    return z


# ------------------------------------------------------------------ Bézier
def test_bezier_boundary_semantics():
    alpha = np.random.default_rng(0).normal(size=(4, 7))
    vc = VirtualConstraint(alpha, -0.1, 0.2)
    q0, dq0, _ = vc.reference_s(0.0)
    q1, dq1, _ = vc.reference_s(1.0)
    np.testing.assert_allclose(q0, alpha[:, 0], atol=1e-14)
    np.testing.assert_allclose(q1, alpha[:, 6], atol=1e-13)
    np.testing.assert_allclose(dq0, 6 * (alpha[:, 1] - alpha[:, 0]), atol=1e-13)
    np.testing.assert_allclose(dq1, 6 * (alpha[:, 6] - alpha[:, 5]), atol=1e-12)
    assert vc.phase(-0.1) == 0.0 and vc.phase(0.2) == pytest.approx(1.0)


@pytest.mark.parametrize("s", [-0.3, 0.0, 0.37, 1.0, 1.2])
def test_bezier_derivatives_match_finite_differences(s):
    alpha = np.random.default_rng(1).normal(size=(4, 7))
    vc = VirtualConstraint(alpha, -0.1, 0.2)
    x = vc.xi_start + s * vc.span
    assert_jacobian(lambda y: vc.reference(y[0])[0], [x], vc.reference(x)[1])
    assert_jacobian(lambda y: vc.reference(y[0])[1], [x], vc.reference(x)[2])
    assert_jacobian(lambda a: VirtualConstraint(a.reshape(4, 7), -0.1, 0.2).reference(x)[0], alpha.ravel(),
                    vc.reference_alpha_jacobian(x))
    # the fast power-basis path equals the Bernstein definition
    np.testing.assert_allclose(vc.reference_s(s)[0], bezier.evaluate(alpha, s)[0], atol=1e-12)


def test_bad_virtual_constraint():
    with pytest.raises(ValueError, match="alpha must be 4 x"):
        VirtualConstraint(np.zeros((3, 7)), 0.0, 1.0)
    with pytest.raises(ValueError, match="phase span"):
        VirtualConstraint(np.zeros((4, 7)), 0.1, 0.1)


# ----------------------------------------------------------------- posture
@pytest.mark.parametrize("stance", [1, 2])
def test_posture_against_pinocchio(robot, guess, stance):
    pm = PostureMap(robot, VirtualConstraint(guess.alpha_ssp, *guess.xi_ssp), stance)
    P = pm(0.3)
    for value, deriv in [("rho_stance", "drho_stance"), ("drho_stance", "ddrho_stance"), ("rho_swing", "drho_swing"),
                         ("drho_swing", "ddrho_swing"), ("inertia", "dinertia"), ("beta", "dbeta")]:
        assert_jacobian(lambda s: np.atleast_1d(getattr(pm(s[0]), value)), [0.3], getattr(P, deriv))
    theta, s_dot, theta_dot = 0.2, 1.7, -0.8
    q = pm.configuration(0.3, theta)
    st, sw = ("foot1", "foot2") if stance == 1 else ("foot2", "foot1")
    np.testing.assert_allclose(robot.foot_position(q, st) - robot.com(q), rotation(theta) @ P.rho_stance, atol=1e-14)
    np.testing.assert_allclose(robot.foot_position(q, sw) - robot.com(q), rotation(theta) @ P.rho_swing, atol=1e-14)
    v = P.dq * s_dot
    v[2] = theta_dot
    assert robot.centroidal_momentum(q, v)[2] == pytest.approx(P.inertia * theta_dot + P.beta * s_dot, abs=1e-13)


def test_posture_table_is_exact_to_round_off(robot, guess):
    for alpha, xi in [(guess.alpha_ssp, guess.xi_ssp), (guess.alpha_flight, guess.xi_flight)]:
        exact = PostureMap(robot, VirtualConstraint(alpha, *xi))
        table = PostureTable(exact)
        assert table.converged
        for s in np.linspace(*table.domain, 97):
            e, t = _flatten(exact(s)), _flatten(table(s))
            np.testing.assert_allclose(t, e, rtol=0, atol=1e-11 * max(1.0, np.abs(e).max()))
        np.testing.assert_array_equal(_flatten(table(2.0)), _flatten(exact(2.0)))  # outside: the exact map


@pytest.mark.parametrize("which", ["ssp", "flight"])
def test_posture_table_near_another_equals_a_fresh_one(robot, guess, which):
    """A table made from a nearby one (``near``: base + the difference's interpolant on fewer
    Lobatto points) has the coefficients of one made afresh to the tables' own accuracy, for every
    finite-difference step of the optimizer; the cache finds the base for such a step (one
    coefficient moved; not for a larger change, nor for two coefficients moved, nor outside its
    ``finite_differences()``) and keeps it as the most recently used entry."""
    from hzd_pin.optimization import FD_RELATIVE_STEP
    from hzd_pin.posture import NEAR_ALPHA, TABLE_FLOOR, TABLE_TOL, PostureCache

    alpha, xi = (guess.alpha_ssp, guess.xi_ssp) if which == "ssp" else (guess.alpha_flight, guess.xi_flight)
    base = PostureTable(PostureMap(robot, VirtualConstraint(alpha, *xi)))
    scale = np.maximum(np.abs(base._coeffs).max(axis=1), TABLE_FLOOR)
    samples = {}
    for j, k in [(0, 0), (1, 3), (2, 6), (3, 2)]:
        perturbed = np.array(alpha, dtype=float)
        perturbed[j, k] += FD_RELATIVE_STEP * max(abs(perturbed[j, k]), 0.1)
        exact = PostureMap(robot, VirtualConstraint(perturbed, *xi))
        fresh, near = PostureTable(exact), PostureTable(exact, near=base)
        assert near.nodes == fresh.nodes == base.nodes and near.converged
        np.testing.assert_array_less(np.abs(near._coeffs - fresh._coeffs).max(axis=1), 10 * TABLE_TOL * scale)
        samples[(j, k)] = near.samples
        assert (near.values is None) == (near.samples < base.nodes)  # a difference table is no base
    assert max(samples.values()) <= base.nodes  # never more Pinocchio passes than a fresh table
    fewest = min(samples, key=samples.get)
    assert samples[fewest] < base.nodes  # measured: 25 of 49 for some columns at the cold start
    cache = PostureCache(size=3)
    cached_base = cache.get(robot, VirtualConstraint(alpha, *xi), 1, True)[1]
    far = cache.get(robot, VirtualConstraint(np.array(alpha, dtype=float) + 0.1, *xi), 1, True)[1]
    assert far.values is not None  # 0.1 rad away: made afresh
    step = np.array(alpha, dtype=float)
    step[fewest] += FD_RELATIVE_STEP * max(abs(step[fewest]), 0.1)
    assert cache.get(robot, VirtualConstraint(step, *xi), 1, True)[1].values is not None  # outside: afresh
    cache._entries.popitem()
    with cache.finite_differences():
        table = cache.get(robot, VirtualConstraint(step, *xi), 1, True)[1]
        tables = [entry[1] for entry in cache._entries.values()]
        assert tables == [far, cached_base, table]  # the base counted as used, the new table last
        assert table.samples == samples[fewest] and table.values is None
        np.testing.assert_allclose(table(0.4).q, PostureMap(robot, VirtualConstraint(step, *xi))(0.4).q, atol=1e-12)
        step[(fewest[0] + 1) % 4, 1] += 0.5 * NEAR_ALPHA  # a second coefficient moved: made afresh
        assert cache.get(robot, VirtualConstraint(step, *xi), 1, True)[1].values is not None


# ------------------------------------------------------ compliant single support
def test_posture_cache_shares_tables_by_alpha_not_by_xi(robot, guess):
    """The cache keys on what a posture depends on (alpha, stance): a runner with another phase
    normalisation reuses the tables and gives the same vector field as one built afresh; the
    least recently used entries are dropped beyond the size."""
    from hzd_pin.posture import PostureCache
    from hzd_pin.step import HybridRunner, StepOptions

    cache = PostureCache(size=2)
    ground = load_ground("peat")
    xi_s = np.asarray(guess.xi_ssp) + [0.01, -0.02]  # another normalisation, same alpha
    a = HybridRunner(robot, guess.alpha_ssp, guess.alpha_flight, guess.xi_ssp, guess.xi_flight, ground, postures=cache)
    b = HybridRunner(robot, guess.alpha_ssp, guess.alpha_flight, xi_s, guess.xi_flight, ground, postures=cache)
    assert (cache.misses, cache.hits) == (2, 2) and b.ssp.posture is a.ssp.posture
    fresh = HybridRunner(robot, guess.alpha_ssp, guess.alpha_flight, xi_s, guess.xi_flight, ground, StepOptions())
    z = np.array([xi_s[0] + 0.03, 0.8, 0.05, 30.0, -5.0, 0.5])
    np.testing.assert_array_equal(b.ssp(0.0, z), fresh.ssp(0.0, z))
    other = np.array(guess.alpha_ssp) + 0.01
    HybridRunner(robot, other, guess.alpha_flight, xi_s, guess.xi_flight, ground, postures=cache)
    assert len(cache._entries) == 2 and cache.misses == 3  # the new SSP table evicted the oldest entry


@pytest.mark.parametrize("ground", COMPLIANT_GROUNDS)
def test_compliant_stance_is_the_full_order_dynamics(robot, guess, ground):
    """z_s matches Pinocchio's coordinates and momenta; f matches Newton-Euler of the full model."""
    run = stance_runner(robot, guess, ground)
    z = in_contact_state(run)
    f = run.ssp(0.0, z)
    fs = run.ssp.full_state(z)
    qf, qf_dot = robot.to_paper(fs.q, fs.v)
    np.testing.assert_allclose(qf[:3], z[:3], atol=1e-14)
    np.testing.assert_allclose(robot.paper_momenta(fs.q, fs.v)[:3], z[3:], atol=1e-11)
    assert qf_dot[2] == pytest.approx(f[2], abs=1e-12)
    np.testing.assert_allclose(qf[3:], run.vc_ssp.reference(z[0])[0], atol=1e-14)  # on the manifold: y = 0
    # the ground force is the law at the foot's deformation (GAIT_FORMAT.md conventions)
    foot, foot_v = robot.foot_position(fs.q, "foot1"), robot.foot_velocity(fs.q, fs.v, "foot1")
    law = stance_ground(ground)
    np.testing.assert_allclose(fs.force, law.force(foot[0], -foot[1], foot_v[0], -foot_v[1]), rtol=1e-12)
    # equations of motion and the CoM / centroidal rates
    M, h = robot.mass_matrix(fs.q), robot.nonlinear_effects(fs.q, fs.v)
    J = robot.foot_jacobian(fs.q, "foot1")
    np.testing.assert_allclose(M @ fs.a + h, robot.actuation_matrix(1) @ fs.tau + J.T @ fs.force, atol=1e-9)
    com_acc = robot.com_jacobian(fs.q) @ fs.a + (robot.com_jacobian(fs.q + 1e-7 * fs.v)
                                                 - robot.com_jacobian(fs.q - 1e-7 * fs.v)) @ fs.v / 2e-7
    np.testing.assert_allclose(robot.mass * com_acc, f[3:5], rtol=1e-6)
    d = foot - robot.com(fs.q)
    assert f[5] == pytest.approx(d[1] * fs.force[0] - d[0] * fs.force[1], rel=1e-12)


@pytest.mark.parametrize("ground", COMPLIANT_GROUNDS)
def test_compliant_stance_jacobians(robot, guess, ground):
    """The stance field's Jacobian (it uses the ground's contact_partials) against central
    differences, on each normal law.  FD error relative to a row's scale: truncation
    |F'''| h^2 / 6 / |F'|, for Hertz |(nu-1)(nu-2)|/6 (h/dz)^2 = 2.6e-9 at dz = 4 mm, h = 1e-6
    (measured 2.6e-9, the largest; Silva 0.6e-9, exponential 1.2e-9); round-off eps |f| / h
    ~ 7e-7 N/m against row scales >= 1e4 N/m.  rtol 1e-7 is 40x the worst."""
    run = stance_runner(robot, guess, ground)
    z = in_contact_state(run)
    scale = np.abs(numerical_jacobian(lambda y: run.ssp(0.0, y), z)).max()
    assert_jacobian(lambda y: run.ssp(0.0, y), z, run.ssp.jacobian(0.0, z), rtol=1e-7)
    assert scale > 1e4  # the contact stiffness really is in there
    assert_jacobian(lambda y: np.array([run.ssp.takeoff_guard(y)]), z, run.ssp.takeoff_guard_gradient(z), rtol=1e-7)


@pytest.mark.parametrize("ground", COMPLIANT_GROUNDS)
def test_compiled_stance_field_from_the_table_is_the_exact_postures(robot, guess, ground):
    """The compiled stance field (hzd_pin.stance_field) from the posture table's coefficients equals
    the same field from the exact posture map (tabulate=False: its terms from Pinocchio) to the
    table's accuracy, in contact and out of it and beyond the table's domain (there it takes the
    exact map's terms); the variational right-hand side is [f, (df/dz) Phi]; an unregistered law is
    refused."""
    from hzd_pin.stance_field import parameters
    from hzd_pin.zero_dynamics import CompliantStance

    law = stance_ground(ground)
    run = HybridRunner(robot, guess.alpha_ssp, guess.alpha_flight, guess.xi_ssp, guess.xi_flight, law)
    exact = CompliantStance(robot, run.vc_ssp, law, tabulate=False)
    beyond = in_contact_state(run)
    beyond[0] = run.vc_ssp.xi_start + 1.4 * run.vc_ssp.span  # phase 1.4: outside TABLE_DOMAIN
    for z in (in_contact_state(run), in_contact_state(run, penetration=-0.002), beyond):
        (f, J), (f_e, J_e) = run.ssp.linearization(z), exact.linearization(z)
        np.testing.assert_allclose(f, f_e, rtol=1e-11, atol=1e-11 * np.abs(f_e).max())
        np.testing.assert_allclose(J, J_e, rtol=1e-11, atol=1e-11 * np.abs(J_e).max())
        np.testing.assert_array_equal(run.ssp(0.0, z), f)
        phi = np.random.default_rng(3).standard_normal((6, 6))
        y = np.concatenate([z, phi.ravel()])
        np.testing.assert_allclose(run.ssp.variational_field(y), np.concatenate([f, (J @ phi).ravel()]),
                                   rtol=1e-14, atol=1e-14 * np.abs(J).max())

    class Other(HertzNormal):
        pass

    with pytest.raises(TypeError, match="compiled stance field has no law Other"):
        parameters(None, run.vc_ssp, robot.mass, CompliantGround("x", law.mu, Other(K=2e5), law.tangential), GRAVITY)


def test_out_of_contact_stance_has_no_ground_force(robot, guess):
    run = runner_for(robot, guess, "peat")
    z = in_contact_state(run, penetration=-0.01)
    f = run.ssp(0.0, z)
    assert f[3] == 0.0 and f[4] == pytest.approx(-robot.mass * GRAVITY) and f[5] == 0.0


# ------------------------------------------------------------------- flight
def test_flight_is_the_full_order_dynamics(robot, guess):
    run = runner_for(robot, guess, "peat")
    z = np.array([0.2, 0.62, 0.05, 2.0, 0.4, 0.3])
    f = run.flight(0.0, z)
    fs = run.flight.full_state(z)
    M, h = robot.mass_matrix(fs.q), robot.nonlinear_effects(fs.q, fs.v)
    np.testing.assert_allclose(M @ fs.a + h, robot.actuation_matrix(1) @ fs.tau, atol=1e-10)
    np.testing.assert_allclose(robot.centroidal_momentum(fs.q, fs.v), [robot.mass * 2.0, robot.mass * 0.4, 0.3],
                               atol=1e-12)
    assert robot.to_paper(fs.q, fs.v)[1][2] == pytest.approx(f[2], abs=1e-12)
    assert robot.foot_position(fs.q, "foot2")[1] == pytest.approx(run.flight.landing_guard(z), abs=1e-12)
    assert_jacobian(lambda y: run.flight(0.0, y), z, run.flight.jacobian(0.0, z))
    assert_jacobian(lambda y: np.array([run.flight.landing_guard(y)]), z, run.flight.landing_guard_gradient(z))


@pytest.mark.parametrize("z", [[0.2, 0.62, 0.05, 2.0, 0.4, 0.3], [0.16, 0.7, -0.1, 1.6, 0.9, -0.6]])
def test_flight_arc_is_the_integrated_flight(robot, guess, z):
    """The closed-form flight (FlightArc) equals solve_ivp of the flight field at tight
    tolerance, and its Phi equals the variational equations and central differences of
    the arc's end state."""
    from scipy.integrate import solve_ivp

    run = runner_for(robot, guess, "peat")
    z, T = np.array(z), 0.12
    arc = run.flight.arc(z, T)
    ref = solve_ivp(run.flight, (0.0, T), z, method="DOP853", rtol=1e-13, atol=1e-14, dense_output=True)
    t = np.linspace(0.0, T, 37)
    np.testing.assert_allclose(arc(t), ref.sol(t), rtol=0, atol=1e-11)
    assert arc(T).shape == (6,) and arc(t).shape == (6, t.size)
    np.testing.assert_allclose(arc.y_end, ref.y[:, -1], rtol=0, atol=1e-11)
    var = run.integrate_phase(run.flight, z, T, "DOP853", True)
    np.testing.assert_allclose(arc.phi, var.y[6:, -1].reshape(6, 6), rtol=0, atol=1e-7)
    assert_jacobian(lambda y: run.flight.arc(y, T).y_end, z, arc.phi)


def test_flight_arc_declines_where_it_does_not_apply(robot, guess):
    run = runner_for(robot, guess, "peat")
    assert run.flight.arc([0.2, 0.62, 0.05, 0.0, 0.4, 0.3], 0.1) is None  # the phase does not advance
    assert run.flight.arc([0.2, 0.62, 0.05, 2.0, 0.4, 0.3], 5.0) is None  # beyond the posture table


# --------------------------------------------------------------- rigid stance
def periodic_rigid_stance(robot):
    """The rigid stance of the periodic rigid-ground test orbit: (runner, z_s+, t_ssp)."""
    import json
    from pathlib import Path

    data = json.loads((Path(__file__).parent / "data" / "periodic_rigid.json").read_text())
    run = HybridRunner(robot, data["alpha_ssp"], data["alpha_flight"], data["xi_ssp"], data["xi_flight"],
                       load_ground(data["ground"]))
    z0 = np.array(data["z_ssp_plus"])
    return run, z0, run.step(z0).t_ssp


@pytest.mark.parametrize("stretch", [1.0, 0.6])
def test_pinned_arc_is_the_integrated_stance(robot, stretch):
    """The rigid stance by quadrature (PinnedArc: the integral of motion L^2 = L_0^2 + 2 W(xi) and
    the time tau(xi)) equals solve_ivp of the pinned field at tight tolerance, over the orbit's
    stance and a shorter one; its Phi equals the variational equations and central differences
    of the arc's end state."""
    from scipy.integrate import solve_ivp

    from hzd_pin.zero_dynamics import PinnedArc

    run, z0, T = periodic_rigid_stance(robot)
    T *= stretch
    arc = run.ssp.arc(z0, T)
    assert isinstance(arc, PinnedArc)
    ref = solve_ivp(run.ssp, (0.0, T), z0, method="DOP853", rtol=1e-13, atol=1e-14, dense_output=True)
    t = np.linspace(0.0, T, 37)
    # measured on the orbit's stance: xi within 2e-14 m, L within 3.1e-13 kg m^2/s (L_0 = 16.9)
    np.testing.assert_allclose(arc(t), ref.sol(t), rtol=1e-11, atol=1e-12)
    assert arc(T).shape == (2,) and arc(t).shape == (2, t.size)
    np.testing.assert_allclose(arc.y_end, ref.y[:, -1], rtol=1e-11, atol=1e-12)
    var = run.integrate_phase(run.ssp, z0, T, "DOP853", True)
    np.testing.assert_allclose(arc.phi, var.y[2:, -1].reshape(2, 2), rtol=1e-7, atol=1e-9)
    assert_jacobian(lambda y: run.ssp.arc(y, T).y_end, z0, arc.phi)


def test_pinned_arc_declines_where_it_does_not_apply(robot):
    run, z0, T = periodic_rigid_stance(robot)
    assert run.ssp.arc(z0, 5.0) is None  # beyond the posture table
    assert run.ssp.arc(z0 * [1.0, -1.0], T) is None  # the CoM moves backwards
    # too slow to get over the foot: L falls through 0 while xi < 0 (the stance turns back)
    from scipy.integrate import solve_ivp

    slow = np.array([-0.05, 0.5])
    assert run.ssp.arc(slow, 0.15) is None
    back = solve_ivp(run.ssp, (0.0, 0.15), slow, method="DOP853", rtol=1e-10, atol=1e-12)
    assert back.y[1].min() < 0.0  # the integrated field does turn back there


@pytest.mark.parametrize("xi", [-0.08, 0.0, 0.1])
def test_rigid_stance_pins_the_foot_and_conserves_nothing_else(robot, guess, xi):
    run = runner_for(robot, guess, "rigid")
    z = np.array([xi, run.ssp.kappa(xi) * 1.8])
    fs = run.ssp.full_state(z)
    np.testing.assert_allclose(robot.foot_position(fs.q, "foot1"), 0.0, atol=1e-14)
    np.testing.assert_allclose(robot.foot_velocity(fs.q, fs.v, "foot1"), 0.0, atol=1e-13)
    J = robot.foot_jacobian(fs.q, "foot1")
    # pinned foot, acceleration level: J a + Jdot v = 0 to rounding.  The lift goes through solves
    # of condition ~2e3 (M and the KKT matrix with J), so the residual is ~ eps * 2e3 * max|a| =
    # 5e-13 max|a| at worst (measured: 3e-16 max|a|, |a| ~ 100); 1e-10 max|a| allows 200x that.
    np.testing.assert_allclose(J @ fs.a + robot.foot_drift(fs.q, fs.v, "foot1"), 0.0,
                               rtol=0, atol=1e-10 * np.abs(fs.a).max())
    M, h = robot.mass_matrix(fs.q), robot.nonlinear_effects(fs.q, fs.v)
    np.testing.assert_allclose(M @ fs.a + h, robot.actuation_matrix(1) @ fs.tau + J.T @ fs.force, atol=1e-9)
    # L is the angular momentum about the pinned foot, and Ldot = m g xi
    r, vcm = robot.com(fs.q), robot.com_velocity(fs.q, fs.v)
    L = robot.centroidal_momentum(fs.q, fs.v)[2] + robot.mass * (r[1] * vcm[0] - r[0] * vcm[1])
    assert L == pytest.approx(z[1], rel=1e-12)
    assert run.ssp(0.0, z)[1] == pytest.approx(robot.mass * GRAVITY * xi)
    assert_jacobian(lambda y: run.ssp(0.0, y), z, run.ssp.jacobian(0.0, z), rtol=1e-6)
    # flight coordinates of the same state
    np.testing.assert_allclose(run.ssp.flight_state(z)[:3], robot.to_paper(fs.q)[:3], atol=1e-13)


# --------------------------------------------------------------- transitions
def test_transition_jacobians_match_finite_differences(robot, guess):
    comp, rig = runner_for(robot, guess, "peat"), runner_for(robot, guess, "rigid")
    z_f = np.array([0.3, 0.55, -0.05, 2.1, -0.6, 0.2])
    z_s = in_contact_state(comp)
    assert_jacobian(lambda y: compliant_takeoff(comp.ssp, y)[0], z_s, compliant_takeoff(comp.ssp, z_s)[1])
    assert_jacobian(lambda y: compliant_landing(comp.flight, y)[0], z_f, compliant_landing(comp.flight, z_f)[1])
    assert_jacobian(lambda y: rigid_landing(rig.flight, y)[0], z_f, rigid_landing(rig.flight, z_f)[1])
    z_r = np.array([0.05, 20.0])
    assert_jacobian(lambda y: rig.ssp.flight_state(y), z_r, rigid_takeoff(rig.ssp, z_r)[1], rtol=1e-6)


def test_landing_map_moves_the_origin_to_the_new_foot(robot, guess):
    run = runner_for(robot, guess, "peat")
    z_f = np.array([0.3, 0.55, -0.05, 2.1, -0.6, 0.2])
    z_s, step_length = run.landing_map(z_f)
    stance_foot, swing_foot = run.flight.foot_positions(z_f)
    assert step_length == pytest.approx(swing_foot[0])
    assert z_s[0] == pytest.approx(z_f[0] - swing_foot[0])
    np.testing.assert_allclose(z_s[1:3], z_f[1:3])
    np.testing.assert_allclose(z_s[3:5], robot.mass * z_f[3:5])
    assert z_s[5] == z_f[5]  # sigma_CM is continuous through a compliant landing


def test_inelastic_impact_agrees_with_the_reduced_rigid_landing(robot, guess):
    comp = runner_for(robot, guess, "peat")
    z_f = comp.step(comp.touchdown_state(guess.theta, guess.xdot, guess.zdot)).z_flight_minus  # a real landing
    run = runner_for(robot, guess, "rigid")
    fs = run.flight.full_state(z_f)
    assert robot.foot_position(fs.q, "foot2")[1] == pytest.approx(0.0, abs=1e-9)
    assert robot.foot_velocity(fs.q, fs.v, "foot2")[1] < 0.0
    v_plus, impulse = inelastic_impact(robot, fs.q, fs.v, "foot2")
    np.testing.assert_allclose(robot.foot_velocity(fs.q, v_plus, "foot2"), 0.0, atol=1e-13)
    M, J = robot.mass_matrix(fs.q), robot.foot_jacobian(fs.q, "foot2")
    np.testing.assert_allclose(M @ (v_plus - fs.v), J.T @ impulse, atol=1e-12)  # impulse at the foot only
    assert robot.kinetic_energy(fs.q, v_plus) < robot.kinetic_energy(fs.q, fs.v)  # plastic: loses energy
    z_s, _ = run.landing_map(z_f)
    d = robot.com(fs.q) - robot.foot_position(fs.q, "foot2")
    vcm = robot.com_velocity(fs.q, v_plus)
    L_plus = robot.centroidal_momentum(fs.q, v_plus)[2] + robot.mass * (d[1] * vcm[0] - d[0] * vcm[1])
    assert z_s[0] == pytest.approx(d[0], abs=1e-14)
    assert z_s[1] == pytest.approx(L_plus, rel=1e-12)


def test_relabel_is_an_involution(robot):
    rng = np.random.default_rng(3)
    q, v = rng.normal(size=7), rng.normal(size=7)
    q2, v2 = relabel(robot, q, v)
    np.testing.assert_allclose(robot.to_paper(q2, v2, stance=2)[0], robot.to_paper(q, v, stance=1)[0])
    q3, v3 = relabel(robot, q2, v2)
    np.testing.assert_array_equal(q3, q)
    np.testing.assert_array_equal(v3, v)


def test_solve3_is_a_linear_solve():
    """The full-order lift's 3 x 3 solve (Cramer's rule) against LAPACK, on SPD and general matrices."""
    from hzd_pin.zero_dynamics import _solve3

    rng = np.random.default_rng(3)
    for _ in range(50):
        A = rng.normal(size=(3, 3))
        for M in (A, A @ A.T + 0.1 * np.eye(3)):
            b = rng.normal(size=3)
            np.testing.assert_allclose(_solve3(M, b), np.linalg.solve(M, b), rtol=1e-9, atol=1e-9)


def test_posture_table_terms_are_the_asked_rows(robot, guess):
    """terms() keeps the coefficient rows of each row selection it has seen, by contents: a
    selection made afresh each call gets its own rows, and the same contents share one block
    (the store stays bounded by the distinct selections)."""
    from hzd_pin.posture import JACOBIAN_TERMS, STANCE_TERMS

    table = PostureTable(PostureMap(robot, VirtualConstraint(guess.alpha_ssp, *guess.xi_ssp)))
    for s in (0.1, 0.6):
        full = _flatten(table(s))
        for rows in (STANCE_TERMS, JACOBIAN_TERMS, STANCE_TERMS):
            np.testing.assert_allclose(table.terms(s, rows), full[rows], rtol=0, atol=1e-12 * np.abs(full).max())
        for k in range(30):
            rows = np.array([k % 37, (5 * k + 3) % 37])  # temporaries, new contents each time
            np.testing.assert_allclose(table.terms(s, rows), full[rows], rtol=0, atol=1e-12 * np.abs(full).max())
    seen = len(table._blocks)
    for _ in range(50):
        table.terms(0.3, STANCE_TERMS[:2])  # a new slice object per call: one block
    assert len(table._blocks) <= seen + 1


# ----------------------------------------------------- batched stance field
@pytest.mark.parametrize("ground", COMPLIANT_GROUNDS)
def test_batched_stance_field_is_each_columns_field(robot, guess, ground):
    """CompliantStanceBatch evaluates eq. (13) and its Jacobian of every column (own Bezier
    coefficients, normalisation and state) as the column's own CompliantStance does: in and out of
    contact, and for a column outside the posture tables' domain (its exact map)."""
    from hzd_pin.zero_dynamics import CompliantStanceBatch

    law = stance_ground(ground)
    runs = [HybridRunner(robot, np.asarray(guess.alpha_ssp) + 0.01 * k, guess.alpha_flight,
                         np.asarray(guess.xi_ssp) + [0.002 * k, 0.0], guess.xi_flight, law) for k in range(4)]
    Z = np.array([in_contact_state(runs[0], penetration=0.004), in_contact_state(runs[1], penetration=-0.002),
                  in_contact_state(runs[2], penetration=0.001, x=0.0), in_contact_state(runs[3], penetration=0.003)])
    Z[3, 0] = runs[3].vc_ssp.xi_start + 1.4 * runs[3].vc_ssp.span  # phase 1.4: beyond TABLE_DOMAIN
    # f's row 4 is F_z - m g, which cancels near F_z = m g: compared as F_z (rtol 1e-12 of the
    # difference would be 1e-13 of F_z, the posture tables' summation rounding amplified by dF_z/d dz:
    # the compiled field sums the table in its own order)
    weight = np.array([0.0, 0.0, 0.0, 0.0, runs[0].ssp.mass * GRAVITY, 0.0])
    for variational in (False, True):
        batch = CompliantStanceBatch([r.ssp for r in runs], variational)
        f, J = batch.linearization_at(Z.T)
        for c, run in enumerate(runs):
            f_c, J_c = run.ssp.linearization(Z[c])
            np.testing.assert_allclose(f[:, c] + weight, f_c + weight, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(J[c], J_c, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(batch.penetration(batch.initial_state(Z)),
                                   [run.ssp.contact(z).deformation[1] for run, z in zip(runs, Z)], rtol=1e-12, atol=1e-15)
        # the right-hand side and its banded Jacobian, against the dense block-diagonal one
        y = batch.initial_state(Z) + 1e-3 * np.random.default_rng(1).standard_normal(batch.size * batch.width)
        Y = batch.columns(y)
        rhs = batch.columns(batch(0.0, y))
        packed = batch.banded_jacobian(0.0, y)
        w = batch.width
        for c, run in enumerate(runs):
            f_c, J_c = run.ssp.linearization(Y[c, :6])
            expected = np.concatenate([f_c, (J_c @ Y[c, 6:].reshape(6, 6)).ravel()]) if variational else f_c
            np.testing.assert_allclose(rhs[c], expected, rtol=1e-12, atol=1e-9)
            block = np.zeros((w, w))
            block[:6, :6] = J_c
            if variational:
                block[6:, 6:] = np.kron(J_c, np.eye(6))
            dense = np.zeros((w, w))  # unpack: jac[i, j] = packed[band + i - j, j], 0 outside the band
            for i in range(w):
                for j in range(w):
                    dense[i, j] = packed[batch.band + i - j, c * w + j] if abs(i - j) <= batch.band else 0.0
            np.testing.assert_allclose(dense, block, rtol=1e-12, atol=1e-9)
        assert packed.shape == (2 * batch.band + 1, batch.size * w)
