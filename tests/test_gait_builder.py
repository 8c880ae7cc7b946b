"""A periodic step of the hybrid zero dynamics written as a gait file and read back."""

import json
from pathlib import Path

import numpy as np
import pytest

from hzd_pin.gait import load_gait, save_gait, verify_gait_physics
from hzd_pin.gait_builder import build_gait, cost_of_transport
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
    assert sampled == pytest.approx(gait.cost_of_transport, rel=2e-2)
