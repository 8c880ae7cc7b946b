"""Monodromy (eq. 15) and Floquet multipliers (eq. 16) on periodic orbits of the biped's
hybrid zero dynamics, against finite differences of the Poincare map."""

import json
from pathlib import Path

import numpy as np
import pytest

from hzd_pin.floquet import finite_difference_jacobian, floquet_multipliers, monodromy_from_pieces
from hzd_pin.ground import load_ground
from hzd_pin.stability import floquet_finite_difference, floquet_variational, monodromy, periodic_orbit
from hzd_pin.step import HybridRunner, StepOptions

DATA = Path(__file__).resolve().parent / "data"
TIGHT = StepOptions(rtol=1e-12, atol=1e-12, ssp_method="DOP853")
TRIVIAL_TOL = 1e-8  # |Lambda_0 - 1| on a periodic orbit at rtol 1e-12
SECTION_TOL = 1e-8  # multipliers at different sections (same products, permuted)
FD_TOL = 1e-6  # variational vs finite-difference Poincare map, relative to max |Lambda|



@pytest.fixture(scope="module", params=["peat", "rigid"])
def orbit(request, robot):
    data = json.loads((DATA / f"periodic_{request.param}.json").read_text())
    run = HybridRunner(robot, data["alpha_ssp"], data["alpha_flight"], data["xi_ssp"], data["xi_flight"],
                       load_ground(data["ground"]), TIGHT)
    z = np.array(data["z_ssp_plus"])
    fl, step = floquet_variational(run, z)
    return run, z, step, fl


def test_fixture_is_a_periodic_orbit(orbit):
    run, z, step, _ = orbit
    assert np.abs(step.z_next - z).max() < 1e-9


def test_trivial_multiplier_is_one(orbit):
    run, z, step, fl = orbit
    assert abs(fl.trivial - 1.0) < TRIVIAL_TOL
    assert fl.flow_residual < TRIVIAL_TOL
    M, flow = monodromy(run, step)
    np.testing.assert_allclose(M @ flow, flow, atol=TRIVIAL_TOL * np.abs(flow).max())


def _nontrivial(fl, k):
    return np.sort_complex(fl.multipliers[:k])


def test_multipliers_do_not_depend_on_the_section(orbit):
    """Landing surface (eq. 15), take-off surface, and SSP start give the same multipliers."""
    run, z, step, fl = orbit
    at_takeoff = floquet_multipliers(
        monodromy_from_pieces([step.phi_flight, step.salt_landing, step.phi_ssp, step.salt_takeoff]),
        run.flight(0.0, step.z_flight_plus))
    at_touchdown = floquet_multipliers(
        monodromy_from_pieces([step.phi_ssp, step.salt_takeoff, step.phi_flight, step.salt_landing]),
        run.ssp(0.0, step.z_ssp_plus))
    k = run.ssp.dim - 1  # the nonzero ones: the stance section has n_ssp - 1 of them
    for other in (at_takeoff, at_touchdown):
        np.testing.assert_allclose(_nontrivial(other, k), _nontrivial(fl, k), atol=SECTION_TOL * fl.max_abs)
    assert at_touchdown.multipliers.size == k
    if run.kind == "rigid":  # one degree of underactuation: one nontrivial multiplier
        assert k == 1 and np.all(np.abs(fl.multipliers[1:]) < 1e-9)


def test_variational_multipliers_equal_finite_difference_poincare_map(orbit):
    run, z, step, fl = orbit
    fd = floquet_finite_difference(run, step.z_flight_minus)
    assert fd.flow_residual < 1e-9
    np.testing.assert_allclose(np.sort_complex(fd.multipliers), np.sort_complex(fl.multipliers),
                               atol=FD_TOL * max(fl.max_abs, 1.0))
    assert fd.max_abs == pytest.approx(fl.max_abs, rel=FD_TOL)


def test_monodromy_equals_finite_differences_of_the_period_map(orbit):
    """From mid-flight, the hybrid flow over one period: its Jacobian is the monodromy."""
    run, z, step, fl = orbit
    t_mid = 0.5 * step.t_flight
    z_mid = step.sol_flight(t_mid)[:6]
    period = step.t_step

    def period_map(zf):
        ev = lambda t, y: run.flight.landing_guard(y)  # noqa: E731
        ev.terminal, ev.direction = True, -1.0
        sol = run.integrate_phase(run.flight, zf, 1.0, "DOP853", False, events=[ev])
        t1, zs = sol.t_events[0][0], run.landing_map(sol.y_events[0][0])[0]
        ev2 = lambda t, y: run.ssp.takeoff_guard(y) if t > 1e-7 else 1.0  # noqa: E731
        ev2.terminal, ev2.direction = True, -1.0
        sol = run.integrate_phase(run.ssp, zs, 1.0, "DOP853", False, events=[ev2])
        t2, zf2 = sol.t_events[0][0], run.takeoff_map(sol.y_events[0][0])
        return run.integrate_phase(run.flight, zf2, period - t1 - t2, "DOP853", False).y[:, -1]

    assert np.abs(period_map(z_mid) - z_mid).max() < 1e-8  # periodic from here too
    fd = finite_difference_jacobian(period_map, z_mid, step=3e-6)
    phi_1 = run.integrate_phase(run.flight, z_mid, step.t_flight - t_mid, "DOP853", True).y[6:, -1].reshape(6, 6)
    phi_0 = run.integrate_phase(run.flight, step.z_flight_plus, t_mid, "DOP853", True).y[6:, -1].reshape(6, 6)
    M_mid = monodromy_from_pieces([phi_1, step.salt_landing, step.phi_ssp, step.salt_takeoff, phi_0])
    assert np.abs(M_mid - fd).max() < FD_TOL * np.abs(fd).max()


def test_periodic_orbit_finds_the_fixture_again(orbit):
    run, z, _, _ = orbit
    z_star, step, residual = periodic_orbit(run, z * (1 + 1e-4))
    assert residual < 1e-10
    np.testing.assert_allclose(z_star, z, atol=1e-8 * max(1.0, np.abs(z).max()))


def test_finite_difference_multipliers_refuse_a_state_of_the_wrong_size(orbit):
    """A stance state (or any state but the 6-D flight state) is a one-line ValueError, not an IndexError."""
    run, z, _, _ = orbit
    with pytest.raises(ValueError, match="6 values"):
        floquet_finite_difference(run, z[:2])
