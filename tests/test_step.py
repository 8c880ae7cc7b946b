"""One hybrid step: events, typed failures, sampled full-order physics, energy balance,
fundamental and saltation matrices against finite differences of the flow and step maps."""

import numpy as np
import pytest
from scipy.integrate import quad

from conftest import make_runner
from hzd_pin.floquet import finite_difference_jacobian
from hzd_pin.ground import load_ground
from hzd_pin.step import SAMPLES_PER_PHASE, HybridRunner, StepOptions, sample_step
BUNDLED = __import__("pathlib").Path(__file__).resolve().parent.parent / "gaits"

SALTATION_RTOL = 1e-6  # the bound for saltation vs finite differences of the step map
ENERGY_RTOL = 1e-6  # work of torques + ground work = change of energy
EOM_TOL = 1e-8  # sampled trajectory satisfies M a + h = S^T tau + J^T F
FD_STEP = 3e-6  # relative step per coordinate: truncation ~h^2 vs integration noise 1e-12/h (measured best)
TIGHT = dict(rtol=1e-12, atol=1e-12)






def start_state(run, guess):
    if run.kind == "compliant":
        return run.touchdown_state(guess.theta, guess.xdot, guess.zdot)
    xi = -0.05  # a touchdown with a pushing normal force for this posture
    return np.array([xi, run.ssp.kappa(xi) * guess.xdot])


GROUNDS = ["peat", "peat_silva", "rigid"]


@pytest.fixture(scope="module", params=GROUNDS)
def stepped(request, robot, guess):
    run = make_runner(robot, guess, request.param, **TIGHT)
    z0 = start_state(run, guess)
    return run, z0, run.step(z0, variational=True)


# ----------------------------------------------------------------- the step
def test_step_completes_with_events_at_the_guards(stepped):
    run, z0, res = stepped
    assert res.success, res.message
    assert 0.02 < res.t_ssp < 0.5 and 0.01 < res.t_flight < 0.5
    assert abs(run.ssp.takeoff_guard(res.z_ssp_minus)) < 1e-8 * (1.0 if run.kind == "compliant" else 100.0)
    assert abs(run.flight.landing_guard(res.z_flight_minus)) < 1e-10
    assert res.step_length > 0.1
    np.testing.assert_allclose(res.z_flight_plus, run.takeoff_map(res.z_ssp_minus))


def test_sampled_trajectory_satisfies_the_equations_of_motion(stepped, robot):
    run, _, res = stepped
    traj = sample_step(run, res)
    assert len(traj["t"]) == 2 * SAMPLES_PER_PHASE and traj["phase"].count("ssp") == SAMPLES_PER_PHASE >= 200
    B = robot.actuation_matrix(1)
    worst = 0.0
    for q, v, a, tau, F in zip(traj["q"], traj["v"], traj["a"], traj["tau"], traj["force"]):
        M, h, J = robot.mass_matrix(q), robot.nonlinear_effects(q, v), robot.foot_jacobian(q, "foot1")
        worst = max(worst, np.abs(M @ a + h - B @ tau - J.T @ F).max() / max(np.abs(M @ a).max(), np.abs(h).max(), 1))
    assert worst < EOM_TOL
    assert np.all(traj["force"][traj["t"] > res.t_ssp] == 0.0)


def _power(run, res, phase_name):
    """Integrands for the energy balance: actuator power and ground power, W."""
    robot = run.robot
    phase, sol, n = (run.ssp, res.sol_ssp, run.ssp.dim) if phase_name == "ssp" else (run.flight, res.sol_flight, 6)

    def state(t):
        return phase.full_state(sol(t)[:n])

    def actuator(t):
        fs = state(t)
        return fs.tau @ (robot.qb_sign(1) * fs.v[robot.qb_index(1)])

    def ground(t):
        fs = state(t)
        return fs.force @ robot.foot_velocity(fs.q, fs.v, "foot1")

    return state, actuator, ground


@pytest.mark.parametrize("phase_name", ["ssp", "flight"])
def test_energy_balance_over_each_phase(stepped, phase_name):
    """Work of the torques + work of the ground = change of total energy (1e-6 relative)."""
    run, _, res = stepped
    duration = res.t_ssp if phase_name == "ssp" else res.t_flight
    state, actuator, ground = _power(run, res, phase_name)
    robot = run.robot
    e0, e1 = (robot.energy(state(t).q, state(t).v) for t in (0.0, duration))
    w_act = quad(actuator, 0.0, duration, epsabs=1e-10, epsrel=1e-10, limit=200)[0]
    w_ground = quad(ground, 0.0, duration, epsabs=1e-10, epsrel=1e-10, limit=200)[0]
    scale = max(abs(w_act), abs(w_ground), abs(e1 - e0), 1.0)
    assert abs(w_act + w_ground - (e1 - e0)) < ENERGY_RTOL * scale
    if run.kind == "rigid":
        assert abs(w_ground) < 1e-9  # a pinned foot does no work


# ----------------------------------------------------- variational vs. finite differences
def test_fundamental_matrices_equal_finite_differences_of_the_flow(stepped):
    run, z0, res = stepped
    # start 10 % into each phase: at touchdown the contact force is only C1 in the state
    # (dz**nu, nu ~ 1.14), which central differences straddling dz = 0 cannot resolve
    for phase, sol, duration, phi in ((run.ssp, res.sol_ssp, res.t_ssp, res.phi_ssp),
                                      (run.flight, res.sol_flight, res.t_flight, res.phi_flight)):
        z_start = sol(0.1 * duration)[:phase.dim]
        duration *= 0.8  # stay clear of the guard: a fixed-time flow map

        def flow(z, phase=phase, duration=duration):
            return run.integrate_phase(phase, z, duration, "DOP853", False).y[:, -1]

        fd = finite_difference_jacobian(flow, z_start, step=FD_STEP)
        var = run.integrate_phase(phase, z_start, duration, "DOP853", True).y[phase.dim:, -1].reshape(phase.dim, -1)
        assert np.abs(var - fd).max() <= 1e-6 * np.abs(fd).max()
    assert phi is not None


def _hybrid_time_map(run, first, second, guard, reset, t_total):
    """Flow of phase ``first`` until its guard, reset, then ``second`` up to total time."""

    def G(z):
        ev = lambda t, y: guard(y)  # noqa: E731
        ev.terminal, ev.direction = True, -1.0
        sol = run.integrate_phase(first, z, 1.0, "DOP853", False, events=[ev])
        t_hit, z_hit = sol.t_events[0][0], sol.y_events[0][0]
        return run.integrate_phase(second, reset(z_hit), t_total - t_hit, "DOP853", False).y[:, -1]

    return G


def test_saltation_matrices_equal_finite_differences_of_the_step_map(stepped):
    """Phi_after C Phi_before equals the FD Jacobian of the fixed-time map across each event."""
    run, z0, res = stepped
    # take-off: from 80 % of the SSP to 30 % into the flight
    tau0, tau1 = 0.8 * res.t_ssp, 0.3 * res.t_flight
    z_before = res.sol_ssp(tau0)[:run.ssp.dim]
    G = _hybrid_time_map(run, run.ssp, run.flight, run.ssp.takeoff_guard, run.takeoff_map, res.t_ssp - tau0 + tau1)
    phi_a = run.integrate_phase(run.ssp, z_before, res.t_ssp - tau0, "DOP853", True).y[run.ssp.dim:, -1]
    phi_b = run.integrate_phase(run.flight, res.z_flight_plus, tau1, "DOP853", True).y[6:, -1]
    analytic = phi_b.reshape(6, 6) @ run.saltation_takeoff(res.z_ssp_minus) @ phi_a.reshape(run.ssp.dim, -1)
    fd = finite_difference_jacobian(G, z_before, step=FD_STEP)
    print("takeoff rel err", np.abs(analytic - fd).max() / np.abs(fd).max())
    assert np.abs(analytic - fd).max() <= SALTATION_RTOL * np.abs(fd).max()
    # landing: from 70 % of the flight into the next SSP
    tau0 = 0.7 * res.t_flight
    z_before = res.sol_flight(tau0)[:6]
    z_next, _ = run.landing_map(res.z_flight_minus)
    tau1 = 0.2 * res.t_ssp
    G = _hybrid_time_map(run, run.flight, run.ssp, run.flight.landing_guard, lambda z: run.landing_map(z)[0],
                         res.t_flight - tau0 + tau1)
    phi_a = run.integrate_phase(run.flight, z_before, res.t_flight - tau0, "DOP853", True).y[6:, -1].reshape(6, 6)
    phi_b = run.integrate_phase(run.ssp, z_next, tau1, "DOP853", True).y[run.ssp.dim:, -1]
    analytic = phi_b.reshape(run.ssp.dim, -1) @ run.saltation_landing(res.z_flight_minus) @ phi_a
    fd = finite_difference_jacobian(G, z_before, step=FD_STEP)
    print("landing rel err", np.abs(analytic - fd).max() / np.abs(fd).max())
    assert np.abs(analytic - fd).max() <= SALTATION_RTOL * np.abs(fd).max()


# -------------------------------------------------------------- failures
def test_failures_are_typed_results_not_exceptions(robot, guess):
    run = make_runner(robot, guess, "peat")
    z0 = start_state(run, guess)
    res = make_runner(robot, guess, "peat", max_penetration=0.001).step(z0)  # nominal peak is several mm
    assert not res.success and res.status == "excessive_penetration"
    res = make_runner(robot, guess, "peat", min_com_height=0.53).step(z0)  # the CoM dips below 0.53 m
    assert not res.success and res.status == "fell"
    lift = z0.copy()
    lift[4] = +robot.mass * 1.0  # the foot leaves at once
    res = run.step(lift)
    assert not res.success and res.status == "takeoff_at_touchdown"
    res = make_runner(robot, guess, "peat", t_max_ssp=0.01).step(z0)
    assert not res.success and res.status == "no_takeoff" and "time limit" in res.message
    rigid = make_runner(robot, guess, "rigid")
    pulling = [np.array([xi, rigid.ssp.kappa(xi) * v]) for xi in np.linspace(-0.15, 0.1, 26) for v in (2.0, 3.0, 4.0)]
    pulling = [z for z in pulling if rigid.ssp.takeoff_guard(z) < -1.0]  # the ground would have to pull
    assert pulling
    res = rigid.step(pulling[0])
    assert not res.success and res.status == "takeoff_at_touchdown"


def test_an_integration_over_its_evaluation_budget_is_a_failed_step(robot, guess):
    """StepOptions.evaluation_budget (right-hand sides x state size): a phase integration that needs
    more is a failed step naming the budget (no unbounded run, no exception); within the budget the
    step is the unbudgeted one to the bit (counting changes nothing)."""
    z0 = start_state(make_runner(robot, guess, "peat"), guess)
    full = make_runner(robot, guess, "peat").step(z0, variational=True)
    assert full.success and full.nfev > 200
    res = make_runner(robot, guess, "peat", evaluation_budget=200 * 42).step(z0, variational=True)  # 6 + 36 values
    assert not res.success and res.status == "integration_failure"
    assert "gave up after 200 right-hand-side evaluations of 42 values" in res.message
    within = make_runner(robot, guess, "peat", evaluation_budget=full.nfev * 42).step(z0, variational=True)
    assert within.success and np.array_equal(within.z_next, full.z_next)
    assert "(StepOptions.evaluation_budget)" in res.message
    for bad in (0, float("inf"), 2.5e7):
        with pytest.raises(ValueError, match="evaluation_budget must be an integer >= 1"):
            StepOptions(evaluation_budget=bad)


def test_a_blown_up_integration_is_a_quiet_failure(monkeypatch):
    """Where the state blows up (an optimizer's trial point far from any gait) the integration
    fails without numpy's overflow warnings on stderr; LSODA's own UserWarning becomes the failed
    result's message (scipy's is only "Unexpected istate in LSODA."); other warnings pass through."""
    import warnings

    from scipy.integrate._ivp.ivp import OdeResult

    from hzd_pin import step

    def blows_up(t, y):
        return np.exp(1e3 * y)  # overflows at the first evaluation: inf

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning that escapes fails the test
        res = step.budgeted_solve_ivp(blows_up, (0.0, 1.0), [1.0], 10**6, method="RK45")
    assert res.status == -1 and not res.success

    def lsoda_fails(fun, t_span, y0, **kwargs):  # as scipy's LSODA does when its corrector fails
        warnings.warn("lsoda: Repeated convergence failures (perhaps bad Jacobian or tolerances).", UserWarning)
        return OdeResult(t=np.array([0.0]), y=np.array(y0, float)[:, None], status=-1, success=False,
                         message="Unexpected istate in LSODA.")

    monkeypatch.setattr(step, "solve_ivp", lsoda_fails)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = step.budgeted_solve_ivp(blows_up, (0.0, 1.0), [1.0], 10**6, method="LSODA")
    assert res.message == ("Unexpected istate in LSODA. (lsoda: Repeated convergence failures (perhaps bad "
                           "Jacobian or tolerances).)")

    def nan_success(fun, t_span, y0, **kwargs):  # a "successful" run whose state is not finite
        return OdeResult(t=np.array([0.0, 1.0]), y=np.array([[1.0, np.nan]]), status=0, success=True, message="ok")

    monkeypatch.setattr(step, "solve_ivp", nan_success)
    res = step.budgeted_solve_ivp(blows_up, (0.0, 1.0), [1.0], 10**6, method="LSODA")
    assert res.status == -1 and not res.success and "not finite" in res.message

    def other_warning(fun, t_span, y0, **kwargs):
        warnings.warn("something else", UserWarning)
        return OdeResult(t=np.array([0.0, 1.0]), y=np.array([[1.0, 2.0]]), status=0, success=True, message="ok")

    monkeypatch.setattr(step, "solve_ivp", other_warning)
    with pytest.warns(UserWarning, match="something else"):
        res = step.budgeted_solve_ivp(blows_up, (0.0, 1.0), [1.0], 10**6, method="LSODA")
    assert res.success


@pytest.mark.parametrize("variational", [False, True])
def test_integration_at_output_times_is_the_dense_output(robot, guess, variational):
    """HybridRunner.integrate_at (LSODA through odeint at fixed output times, the optimizer's
    segments) against solve_ivp's dense output of the same phase at a tight tolerance: equal to the
    loose tolerance at the output times and, through SampledSolution's integration from the last
    output time, between them; the fundamental matrix too."""
    loose, tight = make_runner(robot, guess, "peat"), make_runner(robot, guess, "peat", **TIGHT)
    z0 = start_state(loose, guess)
    duration = 0.5 * loose.step(z0).t_ssp
    times = np.linspace(0.0, duration, 41)
    Y, sol, nfev, message = loose.integrate_at(loose.ssp, z0, times, "LSODA", variational)
    assert message == "ok" and nfev > 0 and Y.shape == (42 if variational else 6, times.size)
    ref = tight.integrate_phase(tight.ssp, z0, duration, "DOP853", variational).sol
    scale = np.abs(ref(times)).max(axis=1, keepdims=True)
    assert np.abs(Y - ref(times)).max(axis=1, keepdims=True).max() / scale.max() < 1e-6
    assert np.array_equal(sol(times[7]), Y[:, 7]) and np.array_equal(sol(times), Y)
    between = 0.5 * (times[7] + times[8])  # not an output time: integrated from times[7]
    assert np.all(np.abs(sol(between) - ref(between)) <= 1e-6 * scale[:, 0])
    assert np.abs(sol(between) - Y[:, 7]).max() > 1e-6  # it did move
    backwards, none, _, _ = loose.integrate_at(loose.ssp, Y[:6, -1], [0.0, -duration], "LSODA", False)
    assert none is None and np.abs(backwards[:, -1] - z0).max() < 1e-5 * np.abs(z0).max()


def test_integration_at_output_times_fails_quietly(robot, guess):
    """budgeted_odeint: over the evaluation budget, or a state that overflows, is a failed result
    naming why, with no warning on stderr."""
    import warnings

    from hzd_pin import step

    run = make_runner(robot, guess, "peat", evaluation_budget=50 * 42)
    z0 = start_state(run, guess)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Y, sol, nfev, message = run.integrate_at(run.ssp, z0, [0.0, 0.1], "LSODA", False)
        assert Y is None and sol is None and message.startswith("gave up after 50 right-hand-side evaluations")
        Y, _, _, message = step.budgeted_odeint(lambda t, y: np.exp(1e3 * y), None, [1.0], [0.0, 1.0], 10**6,
                                                1e-8, 1e-10)
        assert Y is None and message == "the solution is not finite (the state overflowed)"


def test_no_event_at_the_phase_start(stepped):
    """Both phases start on their guard surface's far side: no zero-length phase."""
    run, z0, res = stepped
    assert res.t_ssp > 1e-3 and res.t_flight > 1e-3
    if run.kind == "compliant":
        assert run.ssp.takeoff_guard(z0) == pytest.approx(0.0, abs=1e-12)  # touchdown: zero penetration


def test_bad_options():
    with pytest.raises(ValueError, match="unknown ssp_method 'Euler'; valid: Radau"):
        StepOptions(ssp_method="Euler")


def test_step_never_raises(robot, guess):
    run = make_runner(robot, guess, "peat")
    res = run.step(np.zeros(5))
    assert not res.success and res.status == "bad_state"
    res = run.step(np.full(6, np.nan))
    assert res.status == "bad_state"
    rigid = make_runner(robot, guess, "rigid")
    res = rigid.step(np.array([5.0, 10.0]))  # far beyond the leg's reach
    assert not res.success and res.status in ("phase_out_of_range", "integration_failure")
    with pytest.raises(ValueError, match="compliant ground"):
        rigid.touchdown_state(0.1, 2.0, -0.4)


def test_swing_foot_below_ground_at_takeoff_is_not_a_landing(robot, guess):
    alpha_flight = guess.alpha_flight.copy()
    alpha_flight[1, :2] = -guess.theta  # swing thigh vertical
    alpha_flight[3, :2] = 0.0  # swing knee straight: the swing foot is as low as the stance foot
    run = HybridRunner(robot, guess.alpha_ssp, alpha_flight, guess.xi_ssp, guess.xi_flight, load_ground("peat"),
                       StepOptions())
    res = run.step(start_state(run, guess))
    assert not res.success and res.status == "landing_at_takeoff"


@pytest.mark.parametrize("theta", np.linspace(-0.1, 0.3, 11))
def test_touchdown_states_are_not_rejected_by_round_off(robot, guess, theta):
    run = make_runner(robot, guess, "peat")
    res = run.step(run.touchdown_state(theta, guess.xdot, guess.zdot))
    assert res.status != "takeoff_at_touchdown"


def test_failures_true_at_the_start_are_caught(robot, guess):
    run = make_runner(robot, guess, "peat")
    z0 = start_state(run, guess)
    deep = z0.copy()
    deep[1] -= 0.2  # 20 cm in the ground from the start
    assert run.step(deep).status == "excessive_penetration"
    far = z0.copy()
    far[0] += 10.0
    assert run.step(far).status == "phase_out_of_range"


def test_sampled_accelerations_are_the_derivative_of_the_sampled_velocities(stepped):
    """a from the full-order solve equals d v / dt of the integrated trajectory (not a
    tautology: v comes from the zero-dynamics state, a from the equations of motion)."""
    run, _, res = stepped
    n = run.ssp.dim
    for phase, sol, duration, dim in ((run.ssp, res.sol_ssp, res.t_ssp, n), (run.flight, res.sol_flight, res.t_flight, 6)):
        for t in np.linspace(0.2, 0.8, 4) * duration:
            h = 1e-6
            fs = phase.full_state(sol(t)[:dim])
            dv = (phase.full_state(sol(t + h)[:dim]).v - phase.full_state(sol(t - h)[:dim]).v) / (2 * h)
            assert np.abs(fs.a - dv).max() < 1e-4 * max(1.0, np.abs(fs.a).max())


def test_a_guard_crossing_inside_one_integrator_step_is_found():
    """Analytic toy: y = t, guard (y - 0.5)^2 - 1e-6 dips below 0 on [0.499, 0.501] only;
    RK45 steps over the dip (no event), the dense-output scan finds the first crossing."""
    from scipy.integrate import solve_ivp

    from hzd_pin.step import _first_guard_crossing

    def guard(y):
        return (y[0] - 0.5) ** 2 - 1e-6

    event = lambda t, y: guard(y)  # noqa: E731
    event.terminal, event.direction = True, -1.0
    sol = solve_ivp(lambda t, y: [1.0], (0.0, 1.0), [0.0], method="RK45", dense_output=True, events=[event],
                    max_step=0.3)
    assert not len(sol.t_events[0])  # the integrator alone misses it
    _first_guard_crossing(sol, 1, guard)
    assert sol.t_events[0][0] == pytest.approx(0.499, abs=1e-12)
    np.testing.assert_allclose(sol.y_events[0][0], [0.499], atol=1e-12)


def test_a_grazing_landing_is_a_landing(robot):
    """Regression (peat with 8x stiffness, tests/data): the swing foot dips 66 um into the ground
    for 2.3 ms at landing and lifts again.  The plain step used to step over that crossing and
    fail (the flight ran on until the phase left its range) while the variational step landed;
    both now land at the first crossing."""
    import json
    from pathlib import Path

    from hzd_pin.ground import ground_from_dict

    d = json.loads((Path(__file__).parent / "data" / "peat_k8_grazing_landing.json").read_text())
    run = HybridRunner(robot, d["alpha_ssp"], d["alpha_flight"], d["xi_ssp"], d["xi_flight"],
                       ground_from_dict(d["ground"], name="peat_k8"), StepOptions(rtol=1e-12, atol=1e-12))
    plain, variational = run.step(d["z_ssp_plus"]), run.step(d["z_ssp_plus"], variational=True)
    assert plain.success and variational.success, plain.message
    assert plain.t_flight == pytest.approx(variational.t_flight, abs=1e-9)
    np.testing.assert_allclose(plain.z_next, variational.z_next, atol=1e-8)
    assert run.flight.landing_guard(plain.z_flight_minus) == pytest.approx(0.0, abs=1e-12)


def test_vectorised_guards_equal_the_scalar_guards(robot):
    """The guard scans evaluate the phases' guards at many states in one call
    (takeoff_guard_at / landing_guard_at); each equals the scalar guard the integrator sees --
    the compliant take-off by penetration (peat) and by force (Silva), the rigid one by F_z."""
    import json
    from pathlib import Path

    data_dir = Path(__file__).parent / "data"
    for fixture, ground in (("periodic_peat.json", None), ("periodic_peat.json", "peat_silva"),
                            ("periodic_rigid.json", None)):
        data = json.loads((data_dir / fixture).read_text())
        run = HybridRunner(robot, data["alpha_ssp"], data["alpha_flight"], data["xi_ssp"], data["xi_flight"],
                           load_ground(ground or data["ground"]))
        step = run.step(np.array(data["z_ssp_plus"]))
        assert step.success
        rng = np.random.default_rng(3)
        for phase, sol, duration, scalar, vector in (
                (run.ssp, step.sol_ssp, step.t_ssp, run.ssp.takeoff_guard, run.ssp.takeoff_guard_at),
                (run.flight, step.sol_flight, step.t_flight, run.flight.landing_guard, run.flight.landing_guard_at)):
            Z = sol(np.linspace(0.0, duration, 25))[:phase.dim] + 1e-3 * rng.standard_normal((phase.dim, 25))
            expected = np.array([scalar(z) for z in Z.T])
            np.testing.assert_allclose(vector(Z), expected, rtol=0, atol=1e-13 * max(1.0, np.abs(expected).max()))


@pytest.mark.parametrize("exact", [False, True])
def test_joint_powers_equal_the_full_state_at_each_node(robot, exact):
    """phase_work's batched joint powers (joint_powers: posture and reduced quantities of all the
    nodes at once) equal u_i qdot_b,i of full_state node by node, on every phase kind -- at the
    quadrature's nodes, which are inside the phase: at the take-off instant itself the stance foot
    is on the surface to rounding (dz ~ 1e-16 of either sign, depending on the arithmetic's order),
    where Silva's tangential force switches off, so the two codes may take either side of the law."""
    import json
    from pathlib import Path

    from hzd_pin.gait_builder import gauss_legendre_nodes

    data_dir = Path(__file__).parent / "data"
    for fixture in ("periodic_peat.json", "periodic_rigid.json"):
        data = json.loads((data_dir / fixture).read_text())
        run = HybridRunner(robot, data["alpha_ssp"], data["alpha_flight"], data["xi_ssp"], data["xi_flight"],
                           load_ground(data["ground"]))
        step = run.step(np.array(data["z_ssp_plus"]))
        idx, sign = robot.qb_index(1), robot.qb_sign(1)
        for phase, sol, duration in ((run.ssp, step.sol_ssp, step.t_ssp), (run.flight, step.sol_flight, step.t_flight)):
            Z = sol(gauss_legendre_nodes(duration, 3, 3)[0])[:phase.dim]
            expected = []
            for z in Z.T:
                fs = phase.full_state(z, exact=exact)
                expected.append(fs.tau * sign * fs.v[idx])
            expected = np.array(expected)
            np.testing.assert_allclose(phase.joint_powers(Z, exact=exact), expected, rtol=0,
                                       atol=1e-10 * np.abs(expected).max())


@pytest.mark.parametrize("variational", [False, True])
@pytest.mark.parametrize("end", ["after take-off", "in contact"])
def test_batched_stance_columns_are_each_columns_integration(robot, variational, end):
    """integrate_stance_batch (one LSODA run of many finite-difference columns, then each column's
    own tail after the batch's first take-off) against each column integrated alone at rtol 1e-12:
    end state, Phi and the dense output -- with every column taking off before the end (the tails'
    crossing of the surface), and with all still in contact at the end (no tails); a column above
    the ground and not moving in is left out (None)."""
    from scipy.integrate import solve_ivp

    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import FD_RELATIVE_STEP, GaitProblem, OptimizationOptions, decision_vector_from_gait
    from hzd_pin.step import integrate_stance_batch

    prob = GaitProblem(robot, load_ground("peat"), 2.0, OptimizationOptions(max_floquet=1.0))
    x = decision_vector_from_gait(prob, load_gait(BUNDLED / "compliant_2.0.json"))
    L = prob.layout
    points = [x]
    for i in (0, 17, 30, L.z_ssp.start + 1, L.z_ssp.start + 4):  # Bezier columns, z_CM (foot above the ground), p_z
        xp = x.copy()
        xp[i] += FD_RELATIVE_STEP * max(abs(x[i]), prob.x_scale[i])
        points.append(xp)
    away = x.copy()
    away[L.z_ssp.start + 1] += 1e-3  # 1 mm above the ground ...
    away[L.z_ssp.start + 4] = prob.mass * 1.0  # ... and moving up (zdot_CM = 1 m/s)
    points.append(away)
    runs = [prob.runner(p) for p in points]
    duration = x[L.t_ssp] + 2e-4 if end == "after take-off" else 0.5 * x[L.t_ssp]
    results = integrate_stance_batch(runs, [p[L.z_ssp] for p in points], duration, variational)
    assert results[-1] is None and all(r is not None for r in results[:-1])
    times = np.linspace(0.0, duration, 40)
    for (dense, z_end, phi), run, p in zip(results[:-1], runs, points):
        ssp = run.ssp
        if variational:
            def fun(t, y):
                f, J = ssp.linearization(y[:6])
                return np.concatenate([f, (J @ y[6:].reshape(6, 6)).ravel()])
            y0 = np.concatenate([p[L.z_ssp], np.eye(6).ravel()])
        else:
            fun, y0 = ssp, p[L.z_ssp]
        ref = solve_ivp(fun, (0.0, duration), y0, method="DOP853", rtol=1e-12, atol=1e-14, dense_output=True)
        assert (ssp.contact(ref.y[:6, -1]).deformation[1] < 0.0) == (end == "after take-off")
        scale = np.maximum(np.abs(ref.y[:6, -1]), 1e-3)
        # plain: LSODA's BDF steps (rtol 1e-9) drift by ~7e-7 near take-off, as in every column
        # alike (their differences, the Jacobian's columns, are as accurate as one by one)
        z_tol = 1e-8 if variational else 3e-6
        assert np.max(np.abs(z_end - ref.y[:6, -1]) / scale) < z_tol
        assert np.max(np.abs(dense(times)[:6] - ref.sol(times)[:6]).max(axis=1) / scale) < z_tol
        if variational:
            phi_ref = ref.y[6:, -1].reshape(6, 6)
            assert np.abs(phi - phi_ref).max() < 1e-7 * np.abs(phi_ref).max()
            assert np.abs(dense(times)[6:] - ref.sol(times)[6:]).max() < 1e-5 * np.abs(phi_ref).max()
            np.testing.assert_allclose(dense(duration)[6:].reshape(6, 6), phi, rtol=1e-9, atol=1e-12)
