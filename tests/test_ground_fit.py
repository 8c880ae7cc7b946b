"""Tests of hzd_pin.ground_fit (drop test, fit of eq. (2) to eq. (1b)) and hzd_pin.plots_ground."""

import math
from dataclasses import asdict

import numpy as np
import pytest

from hzd_pin.errors import GroundModelError
from hzd_pin.ground import ExponentialNormal, HertzNormal, load_ground
from hzd_pin.ground_fit import (
    NU_BOUNDS,
    DropTest,
    drop_trajectory,
    fit_exponential,
    ground_fit_command,
    hertz_reference,
    simulate_drop,
)
from hzd_pin.plots_ground import plot_drop_fit, plot_force_deformation

# Measured with the default DropTest (15.04 kg, 0.5 m/s): rms_relative = 0.54 %,
# rms_deformation_relative = 0.20 %.  The thresholds leave a factor ~2 for other
# scipy/numpy versions while still failing if the fit, the window or the integrator
# regresses (the initial guess alone has 3.8 %, see test_fit_improves_on_guess).
MAX_RMS_VELOCITY_RELATIVE = 0.01
MAX_RMS_DEFORMATION_RELATIVE = 0.005
PACKAGED_FIT_RTOL = 1e-6  # committed peat.toml vs a fresh fit on this machine
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def source():
    return load_ground("peat_silva")


@pytest.fixture(scope="module")
def fit(source):
    return fit_exponential(source)


# ------------------------------------------------------------------------ drop physics
def test_hertz_drop_conserves_energy():
    # A conservative law: the mass leaves at the touchdown speed, and at the deepest point
    # 1/2 m v0^2 + m g d = K d^(nu+1) / (nu+1).
    law = HertzNormal(K=6e5, nu=1.5)
    drop = DropTest()
    traj = drop_trajectory(law, drop)
    dz_end, v_end = traj(traj.t_separation)
    assert v_end[0] == pytest.approx(-drop.touchdown_speed, rel=1e-8)
    _, dz, _, _ = simulate_drop(law, drop, t=np.linspace(0, traj.t_separation, 4001))
    d = dz.max()
    kinetic = 0.5 * drop.mass * drop.touchdown_speed**2 + drop.mass * drop.g * d
    assert kinetic == pytest.approx(law.K * d**2.5 / 2.5, rel=1e-5)


def test_bouncing_ball_flight_is_ballistic():
    # Hertz contact, then flight: the mass lands again at its take-off speed after 2 |v| / g.
    law = HertzNormal(K=6e5, nu=1.5)
    drop = DropTest()
    first = drop_trajectory(law, drop).t_separation
    t_land = first + 2 * drop.touchdown_speed / drop.g
    t = np.array([first, 0.5 * (first + t_land), t_land - 1e-9, t_land + 1e-4])
    _, dz, dz_dot, fz = simulate_drop(law, drop, t=t)
    assert dz[1] == pytest.approx(-drop.touchdown_speed**2 / (2 * drop.g), rel=1e-8)  # apex height
    assert dz_dot[1] == pytest.approx(0.0, abs=1e-9)
    assert fz[1] == 0.0
    assert dz_dot[2] == pytest.approx(drop.touchdown_speed, rel=1e-6)
    assert dz[3] > 0 and fz[3] > 0  # second contact


def test_silva_drop_separates_and_dissipates(source):
    t, dz, dz_dot, fz = simulate_drop(source.normal)
    drop = DropTest()
    assert t[0] == 0.0 and dz[0] == 0.0 and dz_dot[0] == drop.touchdown_speed
    assert dz[-1] == pytest.approx(0.0, abs=1e-12)  # the window ends at separation
    assert -drop.touchdown_speed < dz_dot[-1] < 0  # rebound slower than touchdown: damping
    # the default drop is consistent with delta_max = 8 mm and ~3-4 body weights
    assert 0.007 < dz.max() < 0.010
    assert 3.0 < fz.max() / (drop.mass * drop.g) < 4.5


def test_slow_silva_drop_never_separates(source):
    # slow touchdown: the underdamped mass rings down in the ground (decay time ~0.12 s)
    drop = DropTest(touchdown_speed=0.3, t_max=1.0)
    traj = drop_trajectory(source.normal, drop)
    assert traj.t_separation is None and traj.t_end == 1.0
    dz, _ = traj(1.0)
    assert dz[0] == pytest.approx(drop.mass * drop.g / source.normal.K, rel=1e-2)  # settles at m g / K


def test_drop_settings_validated():
    with pytest.raises(GroundModelError, match="touchdown_speed must be finite and > 0"):
        DropTest(touchdown_speed=-1.0)
    with pytest.raises(GroundModelError, match="n_samples must be an integer >= 10"):
        DropTest(n_samples=3)


# ------------------------------------------------------------------------ the fit
def test_fit_reproduces_silva_drop(fit):
    print(
        f"\nfit: K = {fit.K:.6g} N/m^nu, eta = {fit.eta:.6g} s/m, nu = {fit.nu:.6g}; "
        f"RMS velocity {fit.rms_velocity:.3e} m/s ({100 * fit.rms_relative:.3f} % of peak), "
        f"RMS deformation {fit.rms_deformation:.3e} m ({100 * fit.rms_deformation_relative:.3f} %), "
        f"nfev {fit.nfev}"
    )
    assert fit.success
    assert fit.rms_relative < MAX_RMS_VELOCITY_RELATIVE
    assert fit.rms_deformation_relative < MAX_RMS_DEFORMATION_RELATIVE
    assert NU_BOUNDS[0] < fit.nu < NU_BOUNDS[1]  # an interior optimum: nu really fitted
    assert fit.source_separates
    assert fit.t_separation_fit == pytest.approx(fit.t_separation_source, rel=1e-2)
    assert fit.rebound_speed_fit == pytest.approx(fit.rebound_speed_source, rel=0.05)
    assert fit.ground.normal == ExponentialNormal(fit.K, fit.eta, fit.nu)
    assert fit.ground.tangential == fit.source.tangential and fit.ground.mu == fit.source.mu


def test_fit_improves_on_guess(fit, source):
    # the initial guess alone is far worse: the optimiser did the work
    K0, eta0, nu0 = fit.initial_guess
    t = np.linspace(0, fit.window, fit.drop.n_samples)
    _, _, v_ref, _ = simulate_drop(source.normal, t=t)
    _, _, v0, _ = simulate_drop(ExponentialNormal(K0, eta0, nu0), t=t)
    rms_guess = math.sqrt(np.mean((v0 - v_ref) ** 2)) / np.max(np.abs(v_ref))
    assert rms_guess > 5 * fit.rms_relative  # measured: 3.8 % vs 0.54 %


def test_fit_deterministic(fit, source):
    again = fit_exponential(source)
    for key in ("K", "eta", "nu", "rms_velocity", "rms_relative", "nfev"):
        assert getattr(again, key) == getattr(fit, key)


def test_packaged_peat_is_the_fit_output(fit):
    peat = load_ground("peat")
    for key in ("K", "eta", "nu"):
        assert getattr(peat.normal, key) == pytest.approx(getattr(fit, key), rel=PACKAGED_FIT_RTOL)
    assert peat.tangential == fit.ground.tangential and peat.mu == fit.ground.mu
    assert dict(peat.provenance["drop"]) == asdict(fit.drop)
    assert peat.provenance["rms_velocity_relative"] == pytest.approx(fit.rms_relative, rel=1e-6)


def test_hertz_reference_matches_peak_force(source):
    ref = hertz_reference(source)
    _, dz, _, _ = simulate_drop(source.normal)
    assert ref.nu == 1.5
    assert ref(dz.max()) == pytest.approx(source.normal(dz.max(), 0.0), rel=1e-12)


def test_fit_rejects_rigid_source():
    with pytest.raises(GroundModelError, match="only a compliant ground can be fitted"):
        ground_fit_command("rigid")


# ------------------------------------------------------------------------ command and plots
def _assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and len(data) > 10_000


def test_plots_write_files(fit, source, tmp_path):
    paths = plot_force_deformation([source, fit.ground], tmp_path / "a")
    paths += plot_drop_fit(fit, tmp_path / "b")
    assert [p.suffix for p in paths] == [".png", ".pdf", ".png", ".pdf"]
    for path in paths:
        assert path.stat().st_size > 0
        if path.suffix == ".png":
            _assert_png(path)
    assert not [p for p in tmp_path.rglob(".*")]  # no temporary files left


def test_ground_fit_command_writes_toml(fit, tmp_path):
    result, paths = ground_fit_command(output=tmp_path / "peat_test.toml")
    assert paths == [tmp_path / "peat_test.toml"]
    written = load_ground(paths[0])
    assert written.name == "peat_test"
    assert written.normal == fit.ground.normal
    assert result.K == fit.K
    assert paths[0].read_text().startswith("# Generated by hzd_pin.ground_fit.ground_fit_command")
