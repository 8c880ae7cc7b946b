"""Energy accounting of a step (hzd_pin.energy): the balance closes, each term has its sign."""

import numpy as np
import pytest

from hzd_pin.energy import step_energy
from hzd_pin.gait import load_gait
from hzd_pin.gait_builder import gauss_legendre_nodes
from hzd_pin.ground import ground_from_dict
from hzd_pin.step import HybridRunner, StepOptions
from hzd_pin.transitions import inelastic_impact

GAITS = ("rigid_2.0", "compliant_2.0", "rigid_2.0_floquet0.9", "compliant_2.0_floquet0.9")


def _runner(robot, name):
    gait = load_gait(f"gaits/{name}.json")
    p = gait.parameters
    run = HybridRunner(robot, p["alpha_ssp"], p["alpha_flight"], p["xi_ssp"], p["xi_flight"],
                       ground_from_dict(gait.ground), StepOptions(rtol=1e-12, atol=1e-12))
    return gait, run, np.array(p["z_ssp_plus"])


@pytest.mark.parametrize("name", GAITS)
def test_balance_closes_on_the_bundled_orbits(robot, name):
    gait, run, z = _runner(robot, name)
    e = step_energy(run, run.step(z))
    scale = e.positive_actuator_J
    assert abs(e.energy_change_J) < 1e-7 * scale  # periodic: the step ends where it started
    assert abs(e.takeoff_jump_J) < 1e-6 * scale  # hybrid invariant: the joints do not jump at take-off
    assert abs(e.residual_J) < 1e-7 * scale
    assert e.positive_actuator_J > 0 > e.negative_actuator_J
    # the gait file's CoT numerator is the same positive work
    assert e.positive_actuator_J == pytest.approx(gait.extra["work"]["positive_J"], rel=1e-9)
    if gait.ground["kind"] == "rigid":
        assert e.ground_work_J == 0.0 and e.impact_loss_J > 0.0
    else:
        assert e.impact_loss_J == 0.0 and e.ground_damping_J < 0.0
        assert abs(e.ground_elastic_J) < 1e-6 * scale  # a potential, undeformed at both ends
    assert e.dissipated_J == pytest.approx(e.positive_actuator_J + e.negative_actuator_J, rel=1e-6)


@pytest.mark.parametrize("name", ["rigid_2.0", "compliant_2.0"])
def test_balance_closes_off_the_orbit(robot, name):
    """A perturbed step is not periodic (its energy changes by ~10 % of the work) nor hybrid
    invariant (the joints jump at take-off); the balance must still close: the work-energy
    theorem, not periodicity, is what is tested."""
    gait, run, z = _runner(robot, name)
    z = z * (1.0 + 0.02 * np.sign(z)) if len(z) == 2 else z + np.array([0, 0, 0.01, 0.3, 0.0, 0.0])
    step = run.step(z)
    assert step.success
    e = step_energy(run, step)
    assert abs(e.energy_change_J) > 1e-3 and abs(e.takeoff_jump_J) > 1e-3
    assert abs(e.residual_J) < 1e-6 * e.positive_actuator_J


def test_impact_loss_is_the_kinetic_energy_the_impact_removes(robot):
    """Rigid landing: T(v-) - T(v+) from Pinocchio's kinetic energy, and Kelvin's theorem for
    a plastic impact: the loss equals the kinetic energy of the velocity jump, 1/2 dv^T M dv."""
    gait, run, z = _runner(robot, "rigid_2.0")
    step = run.step(z)
    fs = run.flight.full_state(step.z_flight_minus, exact=True)
    v_plus, _ = inelastic_impact(robot, fs.q, fs.v, run.flight.swing_foot)
    dv = fs.v - v_plus
    kelvin = 0.5 * dv @ robot.mass_matrix(fs.q) @ dv
    assert step_energy(run, step).impact_loss_J == pytest.approx(kelvin, rel=1e-9)


def test_gauss_legendre_nodes_integrate_polynomials_exactly():
    t, w = gauss_legendre_nodes(0.3, panels=3, points=4)
    assert len(t) == 12 and np.all((t > 0) & (t < 0.3))
    assert w @ t**7 == pytest.approx(0.3**8 / 8, rel=1e-13)


def test_the_gait_files_energy_record(robot, tmp_path):
    """build_gait writes the balance under 'energy', equal to the bundled file's record."""
    from hzd_pin.gait_builder import build_gait
    from hzd_pin.stability import floquet_variational

    gait, run, z = _runner(robot, "compliant_2.0")
    floquet, step = floquet_variational(run, z)
    energy = build_gait(run, step, gait.speed, floquet).extra["energy"]
    assert set(energy) >= {"positive_actuator_J", "negative_actuator_J", "ground_damping_J", "impact_loss_J",
                           "residual_J", "dissipated_J"}
    assert abs(energy["residual_J"]) < 1e-6
    for key, value in gait.extra["energy"].items():
        assert energy[key] == pytest.approx(value, rel=1e-6, abs=1e-8), key
