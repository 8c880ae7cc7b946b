"""The gait optimization problem (eq. 24): structure, derivatives and a short solve."""

import numpy as np
import pytest

from hzd_pin.ground import load_ground
from hzd_pin.optimization import (FD_RELATIVE_STEP, GaitProblem, OptimizationOptions, initial_decision_vector,
                                  restore_feasibility,
                                  violations)



@pytest.fixture(scope="module", params=["rigid", "peat"])
def problem(request, robot):
    prob = GaitProblem(robot, load_ground(request.param), 2.0)
    return prob, initial_decision_vector(prob)


def test_cold_start_is_a_complete_evaluation(problem):
    prob, x0 = problem
    out = prob.evaluate(x0)
    assert out["ok"], out["message"]
    n_eq, n_in = prob.sizes
    assert out["eq"].shape == (n_eq,) and out["ineq"].shape == (n_in,)
    assert 0.0 < out["cot"] < 10.0
    # joint angles are continuous through both transitions by construction of the heuristic
    names_eq = violations(prob, x0, top=len(out["eq"]))[1]
    assert not any(name.startswith("hybrid invariance") and " q_b" in name and v > 1e-6 for name, v in names_eq)


def test_block_jacobian_equals_full_finite_differences(problem):
    """The shooting structure is exploited correctly: re-integrating only the affected
    segment gives the same columns as re-evaluating everything."""
    prob, x0 = problem
    g, Je, Ji = prob.jacobians(x0)
    rng = np.random.default_rng(0)
    for i in rng.choice(prob.layout.size, 8, replace=False):
        h = FD_RELATIVE_STEP * max(abs(x0[i]), prob.x_scale[i])
        xp = x0.copy()
        xp[i] += h
        full, base = prob.evaluate(xp), prob.evaluate(x0)
        np.testing.assert_allclose(Je[:, i], (full["eq"] - base["eq"]) / h, rtol=1e-6, atol=1e-6 * np.abs(Je[:, i]).max() + 1e-9)
        np.testing.assert_allclose(Ji[:, i], (full["ineq"] - base["ineq"]) / h, rtol=1e-6, atol=1e-6 * np.abs(Ji[:, i]).max() + 1e-9)
        assert g[i] == pytest.approx((full["cot"] - base["cot"]) / h, rel=1e-6, abs=1e-9)


def test_jacobians_match_central_differences(problem):
    """Forward-difference derivatives vs central differences (truncation O(h) vs O(h^2))."""
    prob, x0 = problem
    g, Je, _ = prob.jacobians(x0)
    for i in (0, prob.layout.t_ssp, prob.layout.size - 1):
        h = 1e-5 * max(abs(x0[i]), prob.x_scale[i])
        xp, xm = x0.copy(), x0.copy()
        xp[i] += h
        xm[i] -= h
        central = (prob.evaluate(xp)["eq"] - prob.evaluate(xm)["eq"]) / (2 * h)
        assert np.abs(Je[:, i] - central).max() < 1e-3 * max(np.abs(central).max(), 1.0)


def test_feasibility_restoration_reduces_the_violation(robot):
    prob = GaitProblem(robot, load_ground("rigid"), 2.0)
    x0 = initial_decision_vector(prob)
    before = violations(prob, x0)[0]
    x1 = restore_feasibility(prob, x0, max_iterations=8)
    after = violations(prob, x1)[0]
    assert after < 0.1 * before


def test_bad_speed(robot):
    with pytest.raises(ValueError, match="speed must be in"):
        GaitProblem(robot, load_ground("rigid"), 12.0)
    with pytest.raises(ValueError, match="unknown method"):
        from hzd_pin.optimization import optimize_gait

        optimize_gait(GaitProblem(robot, load_ground("rigid"), 2.0, OptimizationOptions(method="Nelder")),
                      np.zeros(66))


def test_constraint_names_match_the_residuals(problem):
    from hzd_pin.optimization import _constraint_names

    prob, x0 = problem
    names_eq, names_in = _constraint_names(prob)
    assert (len(names_eq), len(names_in)) == prob.sizes
    # the friction cone is two smooth rows (no |F_x| kink at take-off, where F_z = 0 forces F_x = 0)
    assert sum("friction cone" in name and "SSP sample" in name for name in names_in) == 2 * 30


def test_feasibility_restoration_converges_from_the_cold_start(robot):
    """Projected Newton on the smooth constraints: quadratic convergence, a few Jacobians."""
    prob = GaitProblem(robot, load_ground("rigid"), 2.0)
    x1 = restore_feasibility(prob, initial_decision_vector(prob), max_iterations=10)
    assert violations(prob, x1)[0] < 1e-8


BUNDLED = __import__("pathlib").Path(__file__).resolve().parent.parent / "gaits"


@pytest.mark.parametrize("name", ["rigid_2.0"])
def test_optimizing_from_a_bundled_gait_returns_it(robot, name):
    """Fixed point: the bundled gait's own decision vector is a converged solution."""
    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import decision_vector_from_gait, optimize_gait

    path = BUNDLED / f"{name}.json"
    if not path.exists():
        pytest.skip(f"{path.name} is not bundled")
    gait = load_gait(path)
    from hzd_pin.ground import ground_from_dict

    problem = GaitProblem(robot, ground_from_dict(gait.ground, name=name), gait.speed,
                          OptimizationOptions(max_floquet=gait.solver["max_floquet"], max_iterations=15))
    x = decision_vector_from_gait(problem, gait)
    result = optimize_gait(problem, x)
    assert result.success, result.worst_constraints
    assert result.iterations <= 15
    assert result.cot == pytest.approx(gait.cost_of_transport, rel=2e-2)
