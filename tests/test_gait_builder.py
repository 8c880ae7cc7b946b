"""A periodic step of the hybrid zero dynamics written as a gait file and read back."""

import json
from pathlib import Path

import numpy as np
import pytest

from hzd_pin.gait import load_gait, save_gait, verify_gait_physics
from hzd_pin.gait_builder import build_gait, cost_of_transport, gauss_legendre_nodes, signed_parts
from hzd_pin.ground import load_ground
from hzd_pin.robot import FiveLinkRobot
from hzd_pin.stability import floquet_variational
from hzd_pin.step import HybridRunner, StepOptions

DATA = Path(__file__).resolve().parent / "data"


@pytest.fixture(scope="module", params=["peat", "rigid"])
def built(request):
    robot = FiveLinkRobot()
    data = json.loads((DATA / f"periodic_{request.param}.json").read_text())
    run = HybridRunner(robot, data["alpha_ssp"], data["alpha_flight"], data["xi_ssp"], data["xi_flight"],
                       load_ground(data["ground"]), StepOptions(rtol=1e-10, atol=1e-12))
    fl, step = floquet_variational(run, np.array(data["z_ssp_plus"]))
    gait = build_gait(run, step, step.step_length / step.t_step, fl, {"optimizer": "none (test orbit)"})
    return run, step, gait


def test_gait_file_round_trip(built, tmp_path):
    run, step, gait = built
    path = save_gait(gait, tmp_path / "g.json")
    assert load_gait(path) == gait
    text = json.loads(path.read_text())
    assert text["format"] == "hzd-pin.gait" and text["version"] == 1
    assert np.allclose(text["parameters"]["alpha_ssp"], run.vc_ssp.alpha)
    assert text["floquet"]["max_abs"] == pytest.approx(abs(complex(*text["floquet"]["multipliers"][0])))


def test_gait_file_physics_from_pinocchio_alone(built):
    """The independent verifier (URDF + Pinocchio only) accepts the equations of motion,
    and flags what this non-optimized controller really violates: it is not hybrid
    invariant, so the full state jumps at the transitions and the orbit is periodic only
    in the zero-dynamics coordinates."""
    run, step, gait = built
    report = verify_gait_physics(gait)
    failures = report.failures()
    assert not any(f.startswith("equations of motion") for f in failures)
    assert any(f.startswith("periodicity of q") for f in failures)


def test_cost_of_transport_is_positive_work_per_weight_and_distance(built):
    run, step, gait = built
    work = cost_of_transport(run, step)
    assert work["positive_work"] > 0.0 > work["negative_work"]
    weight = run.robot.mass * 9.81
    assert gait.cost_of_transport == pytest.approx(work["positive_work"] / (weight * step.step_length))
    # the trapezoid on the 400 samples agrees to the sampling accuracy
    T = gait.trajectory
    idx = [run.robot.model.joints[run.robot.model.getJointId(n)].idx_v for n in gait.robot["joint_names"]]
    P = np.maximum(T.tau * T.v[:, idx], 0.0).sum(axis=1)
    sampled = np.trapezoid(P, T.t) / (weight * step.step_length)
    # (step.SAMPLES_PER_PHASE: the trapezoid on the samples is good to ~3e-4; measured 2e-4 peat, 2e-6 rigid)
    assert sampled == pytest.approx(gait.cost_of_transport, rel=1e-3)


def test_positive_and_negative_work_of_powers_that_change_sign():
    """signed_parts on an analytic case: P = (sin(w t + phi), a cos(c w t)) over a duration with
    several sign changes per joint; int max(0, .) and int min(0, .) in closed form.  The Gauss-
    Legendre sum of max(0, P) itself loses its order at the kinks (measured: 4e-4 relative), the
    kink-aware parts keep it (the panels' cubic interpolants), and their sum is the plain
    Gauss-Legendre integral of P (the net work) to rounding."""
    w, phi, a, c, T = 2 * np.pi * 1.3, 0.4, 0.5, 2.5, 1.0  # 1.3 and 3.25 periods over 10 panels
    panels, points = 10, 4

    def powers(t):
        return np.column_stack([np.sin(w * t + phi), a * np.cos(c * w * t)])

    t, weights = gauss_legendre_nodes(T, panels, points)
    P = powers(t)

    def exact_parts(f, F, roots):
        edges = np.concatenate([[0.0], np.sort(roots[(roots > 0) & (roots < T)]), [T]])
        pieces = F(edges[1:]) - F(edges[:-1])
        signs = np.sign(f(0.5 * (edges[1:] + edges[:-1])))
        return pieces[signs > 0].sum(), pieces[signs < 0].sum()

    k = np.arange(-5, 60)
    first = exact_parts(lambda x: np.sin(w * x + phi), lambda x: -np.cos(w * x + phi) / w, (k * np.pi - phi) / w)
    second = exact_parts(lambda x: a * np.cos(c * w * x), lambda x: a * np.sin(c * w * x) / (c * w),
                         (np.pi / 2 + k * np.pi) / (c * w))
    positive, negative = first[0] + second[0], first[1] + second[1]
    got = signed_parts(P, T, panels, points)
    # (measured: 5e-6 relative; the plain sum 4e-4)
    assert got[0] == pytest.approx(positive, rel=2e-5) and got[1] == pytest.approx(negative, rel=2e-5)
    assert got[0] + got[1] == pytest.approx(float(weights @ P.sum(axis=1)), abs=1e-14)
    plain = float(weights @ np.maximum(P, 0.0).sum(axis=1))
    assert abs(plain - positive) > 10 * abs(got[0] - positive)  # what the kinks cost the plain sum
    finer = signed_parts(powers(gauss_legendre_nodes(T, 40, points)[0]), T, 40, points)
    assert abs(finer[0] - positive) < abs(got[0] - positive) / 20  # 4x the panels: measured 3700x closer
