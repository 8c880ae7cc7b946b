"""Closed-loop simulation of the full 7-DoF model (hzd_pin.simulate, hzd-pin simulate).

What is checked, and why each can fail:

* the bundled gaits, unperturbed, stay on their orbit (distance at every landing), and one
  closed-loop step reproduces the gait file's trajectory -- the full-order loop restricted to
  the zero dynamics equals the reduced model (a wrong output derivative, drift term, impact or
  phase variable shows at >= 1e-3);
* on compliant ground (the heuristic controller, no compliant gait is bundled yet) the full
  loop's stance phase equals the compliant zero dynamics of hzd_pin.zero_dynamics;
* perturbed runs: the 20 % study of Sect. 6.1.3 (fast output gains: decays; the paper's
  K_P = K_D = 1000: documented as not decaying, a strict xfail) and the small-perturbation
  rate against the gait's Floquet multiplier;
* physics of the samples: equations of motion, energy bookkeeping per segment and at each
  impact, the PD law of the outputs (exact solution of y'' = -K_P y - K_D y'), saturation;
* the SIM.npz contract, its reader's errors, and the CLI's exit codes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

from hzd_pin import cli
from hzd_pin.cli_simulate import EXIT_FELL
from hzd_pin.errors import HzdPinError
from hzd_pin.floquet import FloquetResult
from hzd_pin.gait import load_gait
from hzd_pin.gait_builder import build_gait
from hzd_pin.ground import ground_from_dict, load_ground
from hzd_pin.simulate import (
    FORMAT,
    PHASE_FLIGHT,
    PHASE_SSP,
    ClosedLoop,
    OrbitSection,
    SimulationFormatError,
    SimulationOptions,
    initial_state,
    load_simulation,
    save_simulation,
    simulate,
)
from hzd_pin.step import HybridRunner, StepOptions
from hzd_pin.virtual_constraints import VirtualConstraint

GAITS_DIR = Path(__file__).resolve().parent.parent / "gaits"
GAITS = sorted(GAITS_DIR.glob("*.json"))
STABLE_GAITS = [p for p in GAITS if "floquet0.9" in p.name]
RIGID_STABLE = GAITS_DIR / "rigid_2.0_floquet0.9.json"  # the rigid-ground tests' gait
COMPLIANT_STABLE = GAITS_DIR / "compliant_2.0_floquet0.9.json"

ORBIT_TOL = 1e-3  # the brief: distance at each landing below 1e-3 of the state scale (measured ~1e-10)
# one closed-loop step vs the file's samples: the file is the zero dynamics at rtol 1e-12, the loop
# runs at rtol 1e-10 (measured 8e-13 m/rad, 1e-9 m/s, rad/s); a missing term of the output
# dynamics or a wrong impact shows at >= 1e-3
REPRODUCE_Q_TOL = 1e-7  # m, rad
REPRODUCE_V_TOL = 1e-6  # m/s, rad/s
# work = change of energy over a segment, relative to the segment's energy flow: the integrator's
# local error (rtol 1e-10) and Gauss quadrature of the power on the dense output, one panel per
# integrator step (measured 2.2e-9 rigid with impacts, 1.4e-9 compliant); a force or torque that is
# not the one integrated (e.g. J^T F missing) is an O(1) error
ENERGY_RTOL = 1e-7
QUADRATURE_ORDER = 5
# PD law: the outputs against the exact solution of y'' = -kp y - kd y' (integration error only;
# measured 4.6e-10 rad and 1.9e-9 rad/s from |y0| ~ 1e-2 rad, |y0'| ~ 0.2-0.5 rad/s)
PD_Y_TOL = 1e-8  # rad
PD_YDOT_TOL = 1e-7  # rad/s
PD_ANGLE_PERTURB = 0.01  # rad, joint angles of the off-manifold start
PD_RATE_PERTURB = 0.05  # fraction of the joint rates
# a kick whose rigid contact holds: with K_D = 1000 the initial output rates command ~500 rad/s^2,
# and for some directions (seeds 2, 3) the pinned foot's normal force is negative at once
# (takeoff_at_touchdown, a correct result); seed 0 gives F_z = +234 N
PD_SEED = 0
PD_MIN_PHASE = 0.05  # s: the test needs a stance phase this long (50 time constants of the fast pole)
EOM_TOL = 1e-9  # |M a + h - S^T tau - J^T F| / max(|M a|, |h|, 1) at the samples: exact by construction + round-off
FAST_GAINS = {"kp": 1.0e4, "kd": 200.0}  # both output poles at -100 1/s (critically damped)
PAPER_PERTURB = 0.2  # Sect. 6.1.3: 20 % discrepancies of the actuated joint velocities
# high-gain limit of the full-order step map vs the reduced (zero-dynamics) multiplier of the file:
# the reduced rigid landing map assumes the post-impact posture is on the stance manifold, but off
# the orbit the impact leaves a first-order output mismatch y+ that the PD then removes with the
# foot pinned (measured: ratio 0.901 vs |Lambda| 0.893 on rigid_2.0_floquet0.9, independent of the
# gains from poles at -100 to -1000 1/s).  2 % bounds that; an error in either model is >= 5 %.
FLOQUET_RATE_TOL = 0.02


def _gait_id(path):
    return path.stem


@pytest.fixture(scope="module", params=GAITS, ids=_gait_id)
def unperturbed(request):
    gait = load_gait(request.param)
    return gait, simulate(gait, 3)


@pytest.fixture(scope="module")
def stable_gait():
    return load_gait(RIGID_STABLE)


@pytest.fixture(scope="module")
def perturbed_rigid(stable_gait):
    """The paper's 20 % perturbation with the paper's gains, two steps (impact transients included)."""
    return simulate(stable_gait, 2, perturb=PAPER_PERTURB, seed=0)


@pytest.fixture(scope="module")
def heuristic_peat(robot, guess):
    """A gait-format object for the heuristic controller on peat, starting at a touchdown.

    Not a periodic gait (the heuristic controller is not hybrid invariant): it tests the
    compliant machinery (both feet, touchdown anchors, landing on compliant ground)."""
    run = HybridRunner(robot, guess.alpha_ssp, guess.alpha_flight, guess.xi_ssp, guess.xi_flight, load_ground("peat"),
                       StepOptions(rtol=1e-12, atol=1e-12))
    step = run.step(run.touchdown_state(guess.theta, guess.xdot, guess.zdot))
    assert step.success
    no_floquet = FloquetResult(np.array([0.0]), 0.0, 1.0, 0.0, "none")
    return build_gait(run, step, 2.0, no_floquet), run, step


@pytest.fixture(scope="module")
def peat_run(heuristic_peat):
    gait, _, _ = heuristic_peat
    return simulate(gait, 2)


# ------------------------------------------------------------------ on the orbit
def test_unperturbed_gait_stays_on_its_orbit(unperturbed):
    gait, sim = unperturbed
    assert sim.status == "ok" and not sim.fell
    assert sim.n_steps == 3 and sim.step_completed.all()
    assert sim.initial_distance < 1e-12
    assert np.all(sim.step_distance < ORBIT_TOL), sim.step_distance
    assert np.allclose(sim.step_length, gait.step_length, rtol=1e-6)
    assert np.allclose(sim.step_speed, gait.speed, rtol=1e-6)
    assert np.allclose(sim.step_t_end - sim.step_t_start, gait.step_duration, rtol=1e-6)
    assert not sim.step_slipped.any()  # the optimizer kept the friction cone


def test_one_closed_loop_step_reproduces_the_gait_file(unperturbed):
    """The full-order closed loop on the zero-dynamics manifold equals the reduced model."""
    gait, sim = unperturbed
    traj = gait.trajectory
    segments = {ph: [s for s in sim.segments if s.mode.step == 0 and s.mode.phase == ph] for ph in (0, 1)}
    assert len(segments[PHASE_SSP]) == len(segments[PHASE_FLIGHT]) == 1
    worst_q = worst_v = 0.0
    for k, t in enumerate(traj.t):
        seg = segments[PHASE_SSP if traj.phase[k] == "ssp" else PHASE_FLIGHT][0]
        # each phase's own dense output (the file's boundary time differs from the loop's by ~1e-11 s)
        yv = seg.sol(t)
        worst_q = max(worst_q, np.abs(yv[:7] - traj.q[k]).max())
        worst_v = max(worst_v, np.abs(yv[7:] - traj.v[k]).max())
    assert worst_q < REPRODUCE_Q_TOL and worst_v < REPRODUCE_V_TOL, (worst_q, worst_v)
    # the torques and forces of the file too (tau columns: the file's joint_names)
    order = [sim.joint_names.index(n) for n in gait.robot["joint_names"]]
    seg = segments[PHASE_SSP][0]
    for k in (10, 100, 190):
        st = sim.closed_loop.evaluate(*np.split(seg.sol(traj.t[k]), 2), seg.mode)
        assert np.allclose(st.tau[order], traj.tau[k], atol=1e-5 * np.abs(traj.tau).max())
        assert np.allclose(st.force[0], traj.force[k], atol=1e-5 * np.abs(traj.force).max())


def test_compliant_stance_equals_the_compliant_zero_dynamics(heuristic_peat, peat_run):
    """Full 7-DoF model on the Pinocchio/ground-law path vs hzd_pin.zero_dynamics.CompliantStance."""
    _, run, step = heuristic_peat
    sim = peat_run
    seg = sim.segments[0]
    assert seg.mode.phase == PHASE_SSP
    assert abs(seg.t_end - step.t_ssp) < 1e-9  # take-off at the same instant (guard: penetration 0)
    # the take-off instant itself is left out: there Silva's tangential force jumps from -K dx to 0
    # (dz -> 0+ vs dz <= 0), and the two models sit on either side of dz = 0 by ~1e-13 m
    for t in np.linspace(0.0, step.t_ssp, 23)[:-1]:
        fs = run.ssp.full_state(step.sol_ssp(t)[:6])
        yv = seg.sol(t)
        st = sim.closed_loop.evaluate(yv[:7], yv[7:], seg.mode)
        assert np.abs(yv[:7] - fs.q).max() < REPRODUCE_Q_TOL
        assert np.abs(yv[7:] - fs.v).max() < REPRODUCE_V_TOL
        assert np.abs(st.force[0] - fs.force).max() < 1e-6 * sim.closed_loop.weight  # measured 1.7e-7 N
        assert np.all(st.force[1] == 0.0)


def test_compliant_run_lands_on_compliant_ground(peat_run):
    """Two steps: touchdown points recorded per foot, the legs alternate, no foot out of
    contact below the ground."""
    sim = peat_run
    assert sim.status == "ok", sim.message
    assert list(sim.stance[np.searchsorted(sim.t, sim.step_t_start, side="right") - 1]) == [0, 1]
    robot = sim.closed_loop.robot
    for k in range(sim.n_samples):
        for i, foot in enumerate(("foot1", "foot2")):
            z = robot.foot_position(sim.q[k], foot)[1]
            if np.isnan(sim.contact_x[k, i]):
                assert z > -1e-9 or sim.force[k, i, 1] == 0.0
                assert np.all(sim.force[k, i] == 0.0)
    # the second touchdown point is where foot2 landed, one step length ahead
    k = np.flatnonzero(sim.step_index == 1)[0]
    assert sim.contact_x[k, 1] == pytest.approx(sim.step_length[0], abs=1e-12)


# ------------------------------------------------------------------ perturbed runs
def _decays(sim):
    d = sim.step_distance
    return sim.status == "ok" and np.all(np.diff(d) < 0) and d[-1] < 0.5 * d[0]


def test_20_percent_perturbation_decays_with_fast_output_gains(stable_gait):
    """Sect. 6.1.3 with both output poles at -100 1/s: the distance shrinks at every landing and
    halves (measured 0.076 -> 0.040 over 10 steps on rigid_2.0_floquet0.9, ratio ~0.93/step)."""
    sim = simulate(stable_gait, 15, perturb=PAPER_PERTURB, seed=0, options=SimulationOptions(**FAST_GAINS))
    assert _decays(sim), (sim.status, sim.step_distance)
    assert abs(sim.step_speed[-1] - stable_gait.speed) < abs(sim.step_speed[0] - stable_gait.speed)


def test_20_percent_perturbation_decays_on_compliant_ground_with_fast_output_gains():
    """The same on peat: after the first landings' transient (the perturbed touchdown; on session 19's
    compliant_2.0_floquet0.9 a period-2 wobble over landings 1-5: 0.0178, 0.0028, 0.0085, 0.0046,
    0.0055) the distance shrinks at every landing, at about the gait's max |Lambda| per step (measured
    0.894 over landings 5-10, max |Lambda| 0.892), and ends below half the first landing's (0.0032).
    (The file before session 19 shrank from landing 3 on: 0.0063 -> 0.0025, ~0.9 per step.)"""
    gait = load_gait(COMPLIANT_STABLE)
    sim = simulate(gait, 10, perturb=PAPER_PERTURB, seed=0, options=SimulationOptions(**FAST_GAINS))
    d = sim.step_distance
    assert sim.status == "ok" and np.all(np.diff(d[4:]) < 0) and d[-1] < 0.5 * d[0], (sim.status, d)
    assert (d[-1] / d[4]) ** (1 / 5) == pytest.approx(gait.floquet["max_abs"], abs=0.05), d


@pytest.mark.xfail(strict=True, reason="with the paper's literal gains K_P = K_D = 1000 the output poles are -999 and "
                                        "-1.001 1/s: position errors of the outputs decay with a 1 s time constant "
                                        "(~5 steps) and the full-order loop of the bundled rigid gaits is not stable "
                                        "(period-2 growth; 20 %: takeoff_at_touchdown after 8 steps)")
def test_20_percent_perturbation_decays_with_the_papers_gains(stable_gait):
    sim = simulate(stable_gait, 10, perturb=PAPER_PERTURB, seed=0)
    assert _decays(sim), (sim.status, sim.step_distance)


def test_small_perturbation_decays_at_the_floquet_rate(stable_gait):
    """Linear regime, high gains: the distance ratio per step is the gait's max |Lambda|."""
    sim = simulate(stable_gait, 6, perturb=1e-3, seed=0, options=SimulationOptions(**FAST_GAINS))
    assert sim.status == "ok"
    ratios = sim.step_distance[1:] / sim.step_distance[:-1]
    assert np.all(np.abs(ratios[-3:] - stable_gait.floquet["max_abs"]) < FLOQUET_RATE_TOL), ratios


def test_initial_perturbation_is_the_documented_one(stable_gait, robot):
    q, v, u = initial_state(stable_gait, robot, 0.2, seed=7)
    q0, v0 = stable_gait.trajectory.q[0], stable_gait.trajectory.v[0]
    assert np.array_equal(u, np.random.default_rng(7).uniform(-1, 1, 4))
    assert np.allclose(v[3:], v0[3:] * (1 + 0.2 * u)) and v[2] == v0[2] and np.array_equal(q, q0)
    assert np.abs(robot.foot_velocity(q, v, "foot1")).max() < 1e-12  # rigid: still pinned
    with pytest.raises(HzdPinError, match=r"\[0, 1\]"):
        initial_state(stable_gait, robot, 1.5)


# ------------------------------------------------------------------ physics of the run
def _energy_terms(sim, seg):
    """(Delta E, actuator work, ground work) over a segment, J."""
    loop = sim.closed_loop
    robot = loop.robot
    nodes, weights = np.polynomial.legendre.leggauss(QUADRATURE_ORDER)
    # panels = the integrator's own steps: they resolve the millisecond PD transients after an impact
    edges = np.asarray(seg.sol.ts)
    half = 0.5 * np.diff(edges)
    w_act = w_ground = 0.0
    for mid, hh in zip(0.5 * (edges[:-1] + edges[1:]), half):
        for x, w in zip(nodes, weights):
            yv = seg.sol(mid + hh * x)
            q, v = yv[:7], yv[7:]
            st = loop.evaluate(q, v, seg.mode)
            w_act += hh * w * float(st.tau @ v[3:])  # model order = v[3:] for the bundled robot
            w_ground += hh * w * sum(float(st.force[i] @ robot.foot_velocity(q, v, f))
                                     for i, f in enumerate(("foot1", "foot2")))
    e0, e1 = (robot.energy(seg.sol(t)[:7], seg.sol(t)[7:]) for t in (seg.t_start, seg.t_end))
    return e1 - e0, w_act, w_ground


@pytest.mark.parametrize("case", ["rigid", "compliant"])
def test_energy_bookkeeping_balances(case, perturbed_rigid, peat_run):
    """Per segment: change of kinetic + potential energy = actuator work + ground work;
    at each rigid landing: the impact loss equals the impulse's work at the mean velocity."""
    sim = perturbed_rigid if case == "rigid" else peat_run
    assert sim.closed_loop.joint_names == ("hip1", "knee1", "hip2", "knee2")
    grounds = []
    for seg in sim.segments:
        dE, w_act, w_ground = _energy_terms(sim, seg)
        scale = max(abs(dE), abs(w_act), abs(w_ground), 1.0)
        assert abs(dE - w_act - w_ground) < ENERGY_RTOL * scale, (seg.mode, dE, w_act, w_ground)
        grounds.append(w_ground)
    robot = sim.closed_loop.robot
    if case == "rigid":
        assert np.abs(grounds).max() < 1e-6  # a pinned foot does no work
        for before, after in zip(sim.segments[:-1], sim.segments[1:]):
            if after.mode.step == before.mode.step:
                continue  # a take-off: continuous state
            q, v_minus = np.split(before.sol(before.t_end), 2)
            v_plus = after.sol(after.t_start)[7:]
            foot = ("foot1", "foot2")[after.mode.stance]
            loss = robot.kinetic_energy(q, v_plus) - robot.kinetic_energy(q, v_minus)
            impulse = sim.step_impulse[before.mode.step]
            assert loss < 0.0
            assert loss == pytest.approx(0.5 * impulse @ robot.foot_velocity(q, v_minus, foot), rel=1e-9)
            assert np.abs(robot.foot_velocity(q, v_plus, foot)).max() < 1e-12
    else:
        assert min(grounds) < -1.0  # the peat dissipates (several J per stance phase)


def test_samples_satisfy_the_equations_of_motion(perturbed_rigid, peat_run):
    for sim in (perturbed_rigid, peat_run):
        robot = sim.closed_loop.robot
        S = np.zeros((4, 7))
        S[np.arange(4), [robot.model.joints[robot.model.getJointId(n)].idx_v for n in sim.joint_names]] = 1.0
        worst = 0.0
        for k in range(0, sim.n_samples, 7):
            q, v, a = sim.q[k], sim.v[k], sim.a[k]
            M, h = robot.mass_matrix(q), robot.nonlinear_effects(q, v)
            F = sum(robot.foot_jacobian(q, f).T @ sim.force[k, i] for i, f in enumerate(("foot1", "foot2")))
            residual = M @ a + h - S.T @ sim.tau[k] - F
            worst = max(worst, np.abs(residual).max() / max(np.abs(M @ a).max(), np.abs(h).max(), 1.0))
        assert worst < EOM_TOL


def _pd_solution(kp, kd, y0, yd0, t):
    A = np.array([[0.0, 1.0], [-kp, -kd]])
    X = expm(A * t) @ np.vstack([y0, yd0])
    return X[0], X[1]


@pytest.mark.parametrize("gains", [(1000.0, 1000.0), (400.0, 30.0)], ids=["paper", "underdamped"])
@pytest.mark.parametrize("case", ["rigid", "compliant"])
def test_controller_zeroes_the_outputs_at_the_pd_rate(case, gains, stable_gait, heuristic_peat, robot):
    """From a start off the manifold (joint angles +- 0.01 rad, rates +- 5 %), the outputs
    computed from the state alone follow the exact solution of y'' = -K_P y - K_D y' over the
    stance phase (larger kicks make the rigid foot take off within a few ms)."""
    gait = stable_gait if case == "rigid" else heuristic_peat[0]
    kp, kd = gains
    p = gait.parameters
    loop = ClosedLoop(robot, p["alpha_ssp"], p["alpha_flight"], p["xi_ssp"], p["xi_flight"],
                      ground_from_dict(gait.ground), SimulationOptions(kp=kp, kd=kd))
    q, v, _ = initial_state(gait, robot, PD_RATE_PERTURB, seed=PD_SEED)
    foot0 = robot.foot_position(q, "foot1")
    q[3:] += PD_ANGLE_PERTURB * np.random.default_rng(PD_SEED).uniform(-1, 1, 4)
    q[:2] += foot0 - robot.foot_position(q, "foot1")  # the stance foot stays at its touchdown point
    if case == "rigid":
        J = robot.foot_jacobian(q, "foot1")
        v[:2] = np.linalg.solve(J[:, :2], -J[:, 2:] @ v[2:])
    out = loop.run(q, v, 0, 1, x_touchdown=float(foot0[0]))
    assert out["segments"], out["message"]
    seg = out["segments"][0]
    assert seg.mode.phase == PHASE_SSP and seg.t_end > PD_MIN_PHASE, seg.t_end
    vc = VirtualConstraint(p["alpha_ssp"], *p["xi_ssp"])

    def outputs(t):
        yv = seg.sol(t)
        qf, qf_dot = robot.to_paper(yv[:7], yv[7:], stance=1)
        qr, dqr, _ = vc.reference(robot.com(yv[:7])[0] - foot0[0])
        return qf[3:] - qr, qf_dot[3:] - dqr * robot.com_velocity(yv[:7], yv[7:])[0]

    y0, yd0 = outputs(0.0)
    assert np.abs(y0).max() > 0.5 * PD_ANGLE_PERTURB and np.abs(yd0).max() > 0.1
    for t in np.linspace(0.0, seg.t_end, 15):
        y, yd = outputs(t)
        y_pd, yd_pd = _pd_solution(kp, kd, y0, yd0, t)
        assert np.abs(y - y_pd).max() < PD_Y_TOL and np.abs(yd - yd_pd).max() < PD_YDOT_TOL, t


def test_torque_limit_saturates(stable_gait, robot):
    """Saturated torques are the ones applied (equations of motion with the clipped tau)."""
    # N m: 95 % of the gait's peak torque -- active, but mild enough that the step completes (much
    # lower limits end the step: the rigid foot cannot stay down, a result of the model)
    limit = 0.95 * np.abs(stable_gait.trajectory.tau).max()
    sim = simulate(stable_gait, 1, options=SimulationOptions(torque_limit=limit))
    assert sim.status == "ok", sim.message
    assert np.abs(sim.tau).max() <= limit + 1e-12 and np.isclose(np.abs(sim.tau).max(), limit)
    assert np.abs(stable_gait.trajectory.tau).max() > limit  # so the limit was active
    assert sim.step_distance[0] > 1e-6  # and it moved the robot off its orbit (unsaturated: ~1e-10)
    S = np.zeros((4, 7))
    S[np.arange(4), np.arange(3, 7)] = 1.0
    for k in range(0, sim.n_samples, 11):
        q, v, a = sim.q[k], sim.v[k], sim.a[k]
        F = sum(robot.foot_jacobian(q, f).T @ sim.force[k, i] for i, f in enumerate(("foot1", "foot2")))
        residual = robot.mass_matrix(q) @ a + robot.nonlinear_effects(q, v) - S.T @ sim.tau[k] - F
        assert np.abs(residual).max() < EOM_TOL * max(1.0, np.abs(robot.nonlinear_effects(q, v)).max())


def test_a_segment_over_its_evaluation_budget_ends_the_run_as_a_failure(stable_gait):
    """SimulationOptions.evaluation_budget: a segment needing more right-hand sides ends the run with
    integration_failure naming the budget (not an unbounded integration); a budget that is not a
    positive integer is refused."""
    sim = simulate(stable_gait, 1, options=SimulationOptions(evaluation_budget=50 * 42))  # 14 values count as 42
    assert sim.status == "integration_failure"
    assert "gave up after 50 right-hand-side evaluations of 14 values (SimulationOptions.evaluation_budget)" in sim.message
    for bad in (0, float("inf"), 1e6, True):
        with pytest.raises(ValueError, match="evaluation_budget must be an integer >= 1"):
            SimulationOptions(evaluation_budget=bad)


# ------------------------------------------------------------------ SIM.npz
CONTRACT_KEYS = {"format", "version", "gait_json", "ground_json", "urdf", "t", "q", "v", "tau", "joint_names",
                 "force", "contact_x", "stance", "phase", "step_index", "step_t_start", "step_t_end",
                 "step_distance", "step_speed", "step_length", "step_peak_fz", "step_slipped", "fell", "perturb",
                 "seed", "kp", "kd", "ground_kind"}


def test_sim_npz_follows_the_contract_and_round_trips(perturbed_rigid, stable_gait, tmp_path):
    sim = perturbed_rigid
    path = save_simulation(sim, tmp_path / "run.npz")
    with np.load(path, allow_pickle=False) as raw:
        assert CONTRACT_KEYS <= set(raw.files)
        assert str(raw["format"]) == FORMAT and int(raw["version"]) == 1
        n = raw["t"].shape[0]
        assert raw["q"].shape == raw["v"].shape == (n, 7) and raw["tau"].shape == (n, 4)
        assert raw["force"].shape == (n, 2, 2) and raw["contact_x"].shape == (n, 2)
        assert raw["stance"].dtype.kind == raw["phase"].dtype.kind == raw["step_index"].dtype.kind == "i"
        assert raw["step_slipped"].dtype == bool and raw["fell"].dtype == bool
        assert json.loads(str(raw["gait_json"]))["format"] == "hzd-pin.gait"
        assert json.loads(str(raw["ground_json"])) == stable_gait.ground
        assert Path(str(raw["urdf"])).is_absolute() and Path(str(raw["urdf"])).is_file()
        assert list(raw["joint_names"]) == ["hip1", "knee1", "hip2", "knee2"]
        assert str(raw["ground_kind"]) == "rigid"
    back = load_simulation(path)
    for key in CONTRACT_KEYS - {"format", "version"} | {"a", "y", "ydot", "step_impulse", "step_completed"}:
        a, b = getattr(sim, key), getattr(back, key)
        if isinstance(a, np.ndarray):
            assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), key
        else:
            assert a == b, key
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was moved, not left behind


def test_sim_samples_layout(perturbed_rigid):
    sim = perturbed_rigid
    assert np.all(np.diff(sim.t) >= 0.0)
    for k in range(sim.n_steps):
        for ph in (PHASE_SSP, PHASE_FLIGHT):
            assert np.sum((sim.step_index == k) & (sim.phase == ph)) >= 100
    assert list(sim.stance[np.searchsorted(sim.step_index, [0, 1])]) == [0, 1]  # physical legs alternate
    flight = sim.phase == PHASE_FLIGHT
    assert np.all(np.isnan(sim.contact_x[flight])) and np.all(sim.force[flight] == 0.0)
    # x keeps advancing: the second step's stance foot is ahead of the first
    assert sim.contact_x[sim.step_index == 1, 1][0] > sim.contact_x[0, 0] + 0.2
    # the landing: pre- and post-impact samples at the same time
    t_land = sim.step_t_end[0]
    at = np.flatnonzero(sim.t == t_land)
    assert len(at) == 2 and sim.phase[at[0]] == PHASE_FLIGHT and sim.phase[at[1]] == PHASE_SSP


@pytest.mark.parametrize("fmt, version, message", [("hzd-pin.gait", 1, "not an hzd-pin.sim file"),
                                                    ("hzd-pin.sim", 2, "version 2")])
def test_sim_reader_refuses_other_formats(tmp_path, fmt, version, message):
    path = tmp_path / "other.npz"
    np.savez(path, format=np.array(fmt), version=np.array(version), t=np.zeros(3))
    with pytest.raises(SimulationFormatError, match=message) as info:
        load_simulation(path)
    assert len(str(info.value).splitlines()) == 1


def test_sim_reader_refuses_non_npz_and_incomplete_files(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    with pytest.raises(SimulationFormatError, match="not an npz file"):
        load_simulation(junk)
    with pytest.raises(SimulationFormatError, match="cannot read"):
        load_simulation(tmp_path / "missing.npz")
    partial = tmp_path / "partial.npz"
    np.savez(partial, format=np.array(FORMAT), version=np.array(1), t=np.zeros(3))
    with pytest.raises(SimulationFormatError, match="missing key"):
        load_simulation(partial)


def test_orbit_distance_is_relabel_and_shift_invariant(stable_gait, robot):
    """The gait's own landing state (after the impact, relabelled, shifted) is at distance ~0."""
    sec = OrbitSection.from_gait(stable_gait, robot)
    traj = stable_gait.trajectory
    from hzd_pin.transitions import inelastic_impact

    v_plus, _ = inelastic_impact(robot, traj.q[-1], traj.v[-1], "foot2")
    x_foot = robot.foot_position(traj.q[-1], "foot2")[0]
    assert sec.distance(robot, traj.q[-1], v_plus, 1, x_foot) < 1e-8
    assert sec.distance(robot, traj.q[-1], v_plus, 0, x_foot) > 0.1  # without the relabelling: far


# ------------------------------------------------------------------ CLI
def _main(argv, monkeypatch):
    """hzd-pin's real main (its error handling and exit codes)."""
    return cli.main(argv)


def test_cli_runs_and_writes_the_sim_file(tmp_path, monkeypatch, capsys):
    out = tmp_path / "sim.npz"
    code = _main(["simulate", str(STABLE_GAITS[0] if STABLE_GAITS else GAITS[0]), "--steps", "1", "--json",
                  "-o", str(out)], monkeypatch)
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["steps_completed"] == 1 and not report["fell"] and report["steps"][0]["distance"] < ORBIT_TOL
    assert load_simulation(out).n_steps == 1


def test_cli_table(monkeypatch, capsys):
    assert _main(["simulate", str(GAITS[0]), "--steps", "1"], monkeypatch) == 0
    text = capsys.readouterr().out
    assert "distance" in text and "1 of 1 steps completed: ok" in text


def test_cli_exit_1_on_a_fall(tmp_path, monkeypatch, capsys):
    out = tmp_path / "fall.npz"
    # the paper gains on a 0.9 gait fall already at 20 % (see README); 100 % certainly
    code = _main(["simulate", str(RIGID_STABLE), "--steps", "10", "--perturb", "1.0", "-o", str(out)], monkeypatch)
    assert code == EXIT_FELL == 1
    assert "FELL" in capsys.readouterr().out
    assert load_simulation(out).fell  # the run is still written


@pytest.mark.parametrize("argv, message", [
    (["simulate", "no_such_gait.json"], "cannot read gait file"),
    (["simulate", "GAIT", "--steps", "-2"], "--steps must be >= 1"),
    (["simulate", "GAIT", "--steps", "0"], "--steps must be >= 1"),
    (["simulate", "GAIT", "--perturb", "1.5"], "--perturb must be a fraction in [0, 1]"),
    (["simulate", "GAIT", "--perturb", "-0.1"], "--perturb must be a fraction in [0, 1]"),
    (["simulate", "GAIT", "--kp", "0"], "--kp must be"),
    (["simulate", "GAIT", "-o", "MISSING/sim.npz"], "does not exist"),
    (["simulate", "GAIT", "--steps", "two"], "invalid int value"),  # argparse: exits itself
])
def test_cli_bad_input_is_one_line_and_exit_2(argv, message, tmp_path, monkeypatch, capsys):
    argv = [str(GAITS[0]) if a == "GAIT" else a.replace("MISSING", str(tmp_path / "missing")) for a in argv]
    try:
        code = _main(argv, monkeypatch)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == cli.EXIT_USAGE
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "missing").exists()


def test_an_event_the_integrator_stepped_over_ends_the_segment():
    """simulate._stepped_over: solve_ivp sees an event only as a sign change between the ends of
    a step; a foot that dips below the ground and comes back within one step must still end the
    segment, at the dip's first crossing -- and an event the integrator did find is kept."""
    from types import SimpleNamespace

    from hzd_pin.simulate import _stepped_over

    def height(t, y):  # a foot 1 mm below the ground for 0.300 < t < 0.302 only
        return (t - 0.300) * (t - 0.302)

    def far(t, y):  # another event function, never crossing
        return 1.0 + t

    for f in (height, far):
        f.terminal, f.direction = True, -1.0
    dense = lambda t: np.vstack([np.atleast_1d(t), np.atleast_1d(t)])  # noqa: E731  y = (t, t)
    missed = SimpleNamespace(t=np.array([0.0, 1.0]), t_events=[np.empty(0), np.empty(0)], sol=dense)
    t, k, y = _stepped_over(missed, [far, height], 0.0)
    assert k == 1 and t == pytest.approx(0.300, abs=1e-12) and y[0] == pytest.approx(t)
    # the same dip before an event the integrator found at 0.8: the dip wins
    found_later = SimpleNamespace(t=np.array([0.0, 0.8]), t_events=[np.array([0.8]), np.empty(0)], sol=dense)
    assert _stepped_over(found_later, [far, height], 0.0)[0] == pytest.approx(0.300, abs=1e-12)
    # found by the integrator itself (the dip is the detected event): nothing to correct
    found = SimpleNamespace(t=np.array([0.0, 0.300]), t_events=[np.empty(0), np.array([0.300])], sol=dense)
    assert _stepped_over(found, [far, height], 0.0) is None
    # no crossing at all
    assert _stepped_over(SimpleNamespace(t=np.array([0.0, 0.2]), t_events=[np.empty(0), np.empty(0)], sol=dense),
                         [far, height], 0.0) is None
