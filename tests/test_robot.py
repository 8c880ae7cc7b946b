"""The Pinocchio model layer: Table 1, dynamics cross-checks, energy, coordinates, Jacobians."""

from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

import numpy as np
import pytest
import pinocchio as pin
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from fd import assert_jacobian


from hzd_pin.robot import Multibody, default_urdf_path, planar_composite_model
from planar_chain import PlanarTree

# Table 1 of the paper: mass (kg), inertia about the CoM (kg m^2), length (m), CoM (m).
TABLE_1 = {
    "torso": (7.00, 40.53e-3, 0.23, 0.14),
    "thigh": (2.69, 25.28e-3, 0.30, 0.16),
    "shank": (1.33, 8.78e-3, 0.30, 0.09),
}
TOTAL_MASS = 15.04  # kg
HEIGHT = 0.83  # m, standing straight
ENERGY_RTOL = 1e-8  # the bound on energy drift over 1 s of unforced flight
INTEGRATOR_TOL = 1e-12  # DOP853 tolerance for the energy tests: well below ENERGY_RTOL



def random_state(rng, n=7, spread=0.6):
    q = rng.uniform(-spread, spread, n)
    q[:2] = rng.uniform(-1.0, 1.0, 2)
    v = rng.normal(0.0, 1.5, n)
    return q, v


# ------------------------------------------------------------------ Table 1
def test_table_1_read_back_through_pinocchio(robot):
    rows = {row["link"]: row for row in robot.link_table()}
    lengths = robot.segment_lengths()
    for link, segment in [("torso", "torso"), ("thigh1", "thigh"), ("thigh2", "thigh"),
                          ("shank1", "shank"), ("shank2", "shank")]:
        mass, inertia, length, com = TABLE_1[segment]
        assert rows[link]["mass"] == pytest.approx(mass, abs=1e-12)
        assert rows[link]["inertia_y"] == pytest.approx(inertia, abs=1e-12)
        assert rows[link]["com_offset"] == pytest.approx(com, abs=1e-12)
        assert lengths[link] == pytest.approx(length, abs=1e-12)
    assert robot.total_mass == pytest.approx(TOTAL_MASS, abs=1e-12)
    assert robot.standing_height() == pytest.approx(HEIGHT, abs=1e-12)


def test_com_offsets_point_the_documented_way(robot):
    """Torso CoM 0.14 m above the hip; leg CoMs below their proximal joints."""
    q = robot.neutral()
    model = robot.model
    assert model.inertias[model.getJointId("root_pitch")].lever[2] == pytest.approx(+0.14)
    for leg in robot.legs:
        assert model.inertias[model.getJointId(leg.hip)].lever[2] == pytest.approx(-0.16)
        assert model.inertias[model.getJointId(leg.knee)].lever[2] == pytest.approx(-0.09)
    # standing straight, both feet 0.60 m below the hip
    for leg in robot.legs:
        assert robot.foot_position(q, leg.foot) == pytest.approx([0.0, -0.60])


def test_knee_limits_forbid_hyperextension(robot):
    for leg in robot.legs:
        jid = robot.model.getJointId(leg.knee)
        iq = robot.model.joints[jid].idx_q
        assert robot.model.lowerPositionLimit[iq] == 0.0
        assert robot.model.upperPositionLimit[iq] > 1.5


def test_positive_knee_angle_is_flexion(robot):
    """theta_K > 0 puts the foot behind the thigh line (knee bends forward)."""
    q = robot.neutral()
    leg = robot.legs[0]
    q[leg.iq_knee] = 0.5
    assert robot.foot_position(q, leg.foot)[0] < 0.0


# ------------------------------------------------- dynamics vs. an independent model
@pytest.fixture(scope="module")
def independent(robot):
    order = [robot.model.names[j] for j in range(robot.first_joint, robot.model.njoints)]
    return PlanarTree(default_urdf_path(), order, planar_root=True)


@pytest.mark.parametrize("seed", range(5))
def test_mass_matrix_and_nonlinear_effects_match_lagrangian(robot, independent, seed):
    q, v = random_state(np.random.default_rng(seed))
    M = robot.mass_matrix(q)
    np.testing.assert_allclose(M, independent.mass_matrix(q), rtol=0, atol=1e-12 * np.abs(M).max())
    h = robot.nonlinear_effects(q, v)
    np.testing.assert_allclose(h, independent.nonlinear_effects(q, v), rtol=0, atol=1e-7 * np.abs(h).max())
    np.testing.assert_allclose(robot.gravity(q), independent.gravity(q), atol=1e-10)


def test_mass_matrix_is_symmetric_positive_definite(robot):
    q, _ = random_state(np.random.default_rng(7))
    M = robot.mass_matrix(q)
    np.testing.assert_array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0.0


def test_aba_solves_the_equations_of_motion(robot):
    rng = np.random.default_rng(11)
    q, v = random_state(rng)
    tau = rng.normal(size=7)
    a = robot.forward_dynamics(q, v, tau)
    np.testing.assert_allclose(robot.mass_matrix(q) @ a + robot.nonlinear_effects(q, v), tau, atol=1e-10)
    np.testing.assert_allclose(robot.inverse_dynamics(q, v, a), tau, atol=1e-10)


def test_aba_derivatives_match_finite_differences(robot):
    rng = np.random.default_rng(3)
    q, v = random_state(rng)
    tau = rng.normal(size=7)
    da_dq, da_dv, da_dtau = robot.forward_dynamics_derivatives(q, v, tau)
    assert_jacobian(lambda x: robot.forward_dynamics(x, v, tau), q, da_dq)
    assert_jacobian(lambda x: robot.forward_dynamics(q, x, tau), v, da_dv)
    assert_jacobian(lambda x: robot.forward_dynamics(q, v, x), tau, da_dtau)


def test_rnea_derivatives_match_finite_differences(robot):
    rng = np.random.default_rng(4)
    q, v = random_state(rng)
    a = rng.normal(size=7)
    dq, dv, da = robot.inverse_dynamics_derivatives(q, v, a)
    assert_jacobian(lambda x: robot.inverse_dynamics(x, v, a), q, dq)
    assert_jacobian(lambda x: robot.inverse_dynamics(q, x, a), v, dv)
    np.testing.assert_allclose(da, robot.mass_matrix(q), atol=1e-12)


# ---------------------------------------------------------------- energy
def integrate_unforced(body: Multibody, q0, v0, duration=1.0):
    nq = body.nq

    def f(t, x):
        q, v = x[:nq], x[nq:]
        return np.concatenate([v, body.forward_dynamics(q, v, np.zeros(body.nv))])

    sol = solve_ivp(f, (0.0, duration), np.concatenate([q0, v0]), method="DOP853",
                    rtol=INTEGRATOR_TOL, atol=INTEGRATOR_TOL, dense_output=False)
    assert sol.success, sol.message
    return sol.y[:nq].T, sol.y[nq:].T


def assert_energy_conserved(body, q0, v0):
    qs, vs = integrate_unforced(body, q0, v0)
    energy = np.array([body.energy(q, v) for q, v in zip(qs, vs)])
    drift = np.abs(energy - energy[0]).max() / abs(energy[0])
    assert drift < ENERGY_RTOL, f"relative energy drift {drift:.2e}"
    return drift


def test_energy_conserved_in_unforced_flight(robot):
    """1 s of flight with zero torques and a tumbling, flailing robot."""
    rng = np.random.default_rng(5)
    q0, v0 = random_state(rng)
    q0[1] = 1.0
    assert_energy_conserved(robot, q0, v0)


def example_robot_urdf(relative: str) -> Path:
    try:
        dist = distribution("example-robot-data")
    except PackageNotFoundError:  # pragma: no cover - a test extra
        pytest.skip("example-robot-data is not installed (pip install -e '.[test]')")
    for f in dist.files:
        if str(f).endswith(relative):
            return Path(dist.locate_file(f))
    pytest.fail(f"example-robot-data has no {relative}")


def test_same_wrappers_conserve_energy_on_a_third_party_urdf():
    """The Multibody wrappers on example-robot-data's double pendulum (fixed base)."""
    body = Multibody(example_robot_urdf("double_pendulum_description/urdf/double_pendulum_simple.urdf"))
    assert body.nq == 2
    assert_energy_conserved(body, np.array([1.0, -0.5]), np.array([2.0, -3.0]))


def test_third_party_urdf_matches_independent_lagrangian():
    """The double pendulum swings about x: the hand-built tree handles any single axis."""
    path = example_robot_urdf("double_pendulum_description/urdf/double_pendulum_simple.urdf")
    body = Multibody(path)
    order = [body.model.names[j] for j in range(1, body.model.njoints)]
    tree = PlanarTree(path, order, planar_root=False, axis=(1.0, 0.0, 0.0))
    q, v = np.array([0.7, -1.2]), np.array([1.5, 0.4])
    M = body.mass_matrix(q)
    np.testing.assert_allclose(M, tree.mass_matrix(q), rtol=0, atol=1e-12 * np.abs(M).max())
    h = body.nonlinear_effects(q, v)
    np.testing.assert_allclose(h, tree.nonlinear_effects(q, v), rtol=0, atol=1e-7 * np.abs(h).max())


# ------------------------------------------------ paper <-> Pinocchio coordinates
angles = st.floats(-1.2, 1.2, allow_nan=False)
speeds = st.floats(-5.0, 5.0, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(q=st.lists(angles, min_size=7, max_size=7), v=st.lists(speeds, min_size=7, max_size=7),
       stance=st.sampled_from([1, 2]))
def test_paper_coordinates_round_trip(robot, q, v, stance):
    q, v = np.array(q), np.array(v)
    qf, qf_dot = robot.to_paper(q, v, stance=stance)
    q2, v2 = robot.from_paper(qf, qf_dot, stance=stance)
    np.testing.assert_allclose(q2, q, atol=1e-12)
    np.testing.assert_allclose(v2, v, atol=1e-12)
    np.testing.assert_allclose(robot.to_paper(q2, stance=stance), qf, atol=1e-12)


def test_paper_coordinates_meaning(robot):
    rng = np.random.default_rng(8)
    q, v = random_state(rng)
    qf, qf_dot = robot.to_paper(q, v, stance=2)
    np.testing.assert_allclose(qf[:2], robot.com(q))
    np.testing.assert_allclose(qf_dot[:2], robot.com_velocity(q, v), atol=1e-12)
    assert qf[2] == q[2]  # torso pitch
    leg1, leg2 = robot.legs
    np.testing.assert_allclose(qf[3:], q[[leg2.iq_hip, leg1.iq_hip, leg2.iq_knee, leg1.iq_knee]])
    assert robot.actuated_joint_names(2) == ["hip2", "hip1", "knee2", "knee1"]


@pytest.mark.parametrize("stance", [1, 2])
def test_paper_jacobian_matches_finite_differences(robot, stance):
    q, _ = random_state(np.random.default_rng(9))
    T = robot.paper_jacobian(q, stance)
    assert_jacobian(lambda x: robot.to_paper(x, stance=stance), q, T)
    qf = robot.to_paper(q, stance=stance)
    assert_jacobian(lambda x: robot.from_paper(x, stance=stance), qf, np.linalg.inv(T))


def test_paper_momenta_are_centroidal(robot):
    """p_{z,s} = [m xdot_CM, m zdot_CM, sigma_CM]; sigma from Pinocchio's centroidal map."""
    q, v = random_state(np.random.default_rng(10))
    p = robot.paper_momenta(q, v)
    np.testing.assert_allclose(p[:2], robot.mass * robot.com_velocity(q, v), atol=1e-12)
    np.testing.assert_allclose(p[:3], robot.centroidal_momentum(q, v), atol=1e-12)
    np.testing.assert_allclose(robot.centroidal_map(q) @ v, robot.centroidal_momentum(q, v), atol=1e-12)
    # kinetic energy is the same in both coordinate systems
    _, qf_dot = robot.to_paper(q, v)
    Mf = robot.paper_mass_matrix(q)
    assert 0.5 * qf_dot @ Mf @ qf_dot == pytest.approx(robot.kinetic_energy(q, v), rel=1e-12)
    # the CoM block of M_f decouples (CoM coordinates): M_f[:2, :2] = m I, M_f[:2, 2:] = 0
    np.testing.assert_allclose(Mf[:2, :2], robot.mass * np.eye(2), atol=1e-10)
    np.testing.assert_allclose(Mf[:2, 2:], 0.0, atol=1e-10)


def test_angular_momentum_about_com_independent_computation(robot):
    """sigma_CM = sum_b I_b omega_b + m_b (r_b - r_CM) x (v_b - v_CM), by hand."""
    q, v = random_state(np.random.default_rng(12))
    order = [robot.model.names[j] for j in range(robot.first_joint, robot.model.njoints)]
    tree = PlanarTree(default_urdf_path(), order, planar_root=True)
    rcm, vcm = robot.com(q), robot.com_velocity(q, v)
    sigma = 0.0
    for body in tree.bodies(q):
        Jv, Jw = tree.jacobians(q, body)
        d, dv = body[2][[0, 2]] - rcm, (Jv @ v)[[0, 2]] - vcm
        sigma += body[1] * (Jw @ v) + body[0] * (d[1] * dv[0] - d[0] * dv[1])  # (d x dv)_y
    assert robot.centroidal_momentum(q, v)[2] == pytest.approx(sigma, rel=1e-12)


# ------------------------------------------------------------ feet, CoM
@pytest.mark.parametrize("foot", ["foot1", "foot2"])
def test_foot_kinematics_match_finite_differences(robot, foot):
    q, v = random_state(np.random.default_rng(13))
    J = robot.foot_jacobian(q, foot)
    assert_jacobian(lambda x: robot.foot_position(x, foot), q, J)
    np.testing.assert_allclose(robot.foot_velocity(q, v, foot), J @ v, atol=1e-12)
    drift_fd = (robot.foot_jacobian(q + 1e-6 * v, foot) - robot.foot_jacobian(q - 1e-6 * v, foot)) @ v / 2e-6
    np.testing.assert_allclose(robot.foot_drift(q, v, foot), drift_fd, atol=1e-6)


def test_com_jacobian_matches_finite_differences(robot):
    q, _ = random_state(np.random.default_rng(14))
    assert_jacobian(robot.com, q, robot.com_jacobian(q))


def test_batched_dynamics_are_the_scalar_methods(robot):
    """dynamics_at / com_and_jacobian_at at many states equal the one-state methods (which the
    Lagrangian and finite-difference tests above check; com_and_jacobian is com_and_jacobian_at of
    one state, so the CoM is held to com / com_jacobian); a state between two others sees no
    left-over of the previous pass (the CoM is read through a view of Pinocchio's storage)."""
    rng = np.random.default_rng(15)
    Q, V = map(np.array, zip(*(random_state(rng) for _ in range(4))))
    M, h, J = robot.dynamics_at(Q, V, "foot2")
    com, Jc = robot.com_and_jacobian_at(Q)
    for k, (q, v) in enumerate(zip(Q, V)):
        np.testing.assert_array_equal(M[k], robot.mass_matrix(q))
        np.testing.assert_array_equal(h[k], robot.nonlinear_effects(q, v))
        np.testing.assert_array_equal(J[k], robot.foot_jacobian(q, "foot2"))
        np.testing.assert_allclose(com[k], robot.com(q), rtol=0, atol=1e-15)
        np.testing.assert_allclose(Jc[k], robot.com_jacobian(q), rtol=0, atol=1e-15)
    assert robot.dynamics_at(Q, V)[2] is None


def test_actuation_matrix_places_torques_on_the_right_joints(robot):
    B = robot.actuation_matrix(stance=2)
    names = robot.actuated_joint_names(2)
    for col, name in enumerate(names):
        iv = robot.model.joints[robot.model.getJointId(name)].idx_v
        assert B[iv, col] == 1.0
    assert B[:3].sum() == 0.0


def test_planar_chain_root_equals_the_gait_format_composite_root(robot):
    """GAIT_FORMAT.md names a JointModelComposite root; our chain root is the same model."""
    composite = planar_composite_model(default_urdf_path())
    data = composite.createData()
    rng = np.random.default_rng(15)
    q, v = random_state(rng)
    tau = rng.normal(size=7)
    assert composite.nq == robot.nq == 7
    np.testing.assert_allclose(np.triu(pin.crba(composite, data, q)), np.triu(robot.mass_matrix(q)), atol=1e-12)
    np.testing.assert_allclose(pin.nonLinearEffects(composite, data, q, v), robot.nonlinear_effects(q, v), atol=1e-11)
    np.testing.assert_allclose(pin.aba(composite, data, q, v, tau), robot.forward_dynamics(q, v, tau), atol=1e-10)
    pin.framesForwardKinematics(composite, data, q)
    for foot in ("foot1", "foot2"):
        np.testing.assert_allclose(data.oMf[composite.getFrameId(foot)].translation[[0, 2]],
                                   robot.foot_position(q, foot), atol=1e-14)
