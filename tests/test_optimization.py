"""The gait optimization problem (eq. 24): structure, derivatives and a short solve."""

import dataclasses

import numpy as np
import pytest

from hzd_pin.floquet import STABILITY_ROWS
from hzd_pin.ground import load_ground
from hzd_pin.optimization import (FD_RELATIVE_STEP, GaitProblem, OptimizationOptions, initial_decision_vector,
                                  restore_feasibility,
                                  violations)

BUNDLED = __import__("pathlib").Path(__file__).resolve().parent.parent / "gaits"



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
    segment gives the same columns as re-evaluating everything (with the column's posture
    tables: made from the base point's, ``PostureCache.finite_differences``; at the peat cold
    start a rounding-level change of a table moves a column by up to ~1e-3 of its size --
    measured: a step of 1e-13 in the variable -- which is the differences' noise, not the
    structure this test checks)."""
    prob, x0 = problem
    # the columns integrated one by one (each as evaluate() integrates it; the batched SSP columns
    # are checked against reference columns in test_batched_ssp_columns_are_as_accurate_as_one_by_one)
    assert not prob.options.batch_columns
    g, Je, Ji = prob.jacobians(x0)
    rng = np.random.default_rng(0)
    for i in rng.choice(prob.layout.size, 8, replace=False):
        h = FD_RELATIVE_STEP * max(abs(x0[i]), prob.x_scale[i])
        xp = x0.copy()
        xp[i] += h
        with prob._postures.finite_differences():
            full = prob.evaluate(xp)
        base = prob.evaluate(x0)
        np.testing.assert_allclose(Je[:, i], (full["eq"] - base["eq"]) / h, rtol=1e-6, atol=1e-6 * np.abs(Je[:, i]).max() + 1e-9)
        np.testing.assert_allclose(Ji[:, i], (full["ineq"] - base["ineq"]) / h, rtol=1e-6, atol=1e-6 * np.abs(Ji[:, i]).max() + 1e-9)
        assert g[i] == pytest.approx((full["cot"] - base["cot"]) / h, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("where", ["cold start", "bundled gait"])
def test_batched_ssp_columns_are_as_accurate_as_one_by_one(robot, where):
    """The SSP block's Bezier and initial-state columns from one batched integration
    (OptimizationOptions.batch_columns, GaitProblem._batched_columns) against reference columns:
    the same forward differences with both segments integrated at rtol 1e-12.  At the cold start
    (far from feasible: the batch's first take-off at 22 % of t_ssp, long tails) the batch is the
    more accurate (measured: max 1.8e-5 of the column's size, one by one 1.4e-3); at the bundled
    peat gait (tails of ~35 us) both are accurate, the batch less so in the h_Lambda rows (measured,
    session 19's file: 2.7e-5 vs 6.6e-6; the file before it 1.2e-4 vs 1.5e-5, the one before that
    1.1e-4 vs 1.0e-4), so there it is held to the accuracy the optimizer needs, not to the ratio."""
    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import decision_vector_from_gait
    from hzd_pin.step import StepOptions

    peat = load_ground("peat")
    options = OptimizationOptions(max_floquet=1.0, batch_columns=True)
    batched = GaitProblem(robot, peat, 2.0, options)
    alone = GaitProblem(robot, peat, 2.0, dataclasses.replace(options, batch_columns=False))
    tight = GaitProblem(robot, peat, 2.0, dataclasses.replace(options, step=StepOptions(rtol=1e-12, atol=1e-14)))
    x = (initial_decision_vector(batched) if where == "cold start"
         else decision_vector_from_gait(batched, load_gait(BUNDLED / "compliant_2.0.json")))
    L = batched.layout
    columns = [0, 9, 20, 27, L.z_ssp.start, L.z_ssp.start + 1, L.z_ssp.start + 3, L.z_ssp.start + 5]
    (g_b, Je_b, Ji_b), (g_a, Je_a, Ji_a) = batched.jacobians(x), alone.jacobians(x)
    assert batched.evaluations > 0
    base = tight.evaluate(x)
    errors = {"batched": [], "alone": []}
    for i in columns:
        h = FD_RELATIVE_STEP * max(abs(x[i]), tight.x_scale[i])
        xp = x.copy()
        xp[i] += h
        out = tight.evaluate(xp)
        ref = np.concatenate([[(out["cot"] - base["cot"]) / h], (out["eq"] - base["eq"]) / h,
                              (out["ineq"] - base["ineq"]) / h])
        for name, (g, Je, Ji) in (("batched", (g_b, Je_b, Ji_b)), ("alone", (g_a, Je_a, Ji_a))):
            column = np.concatenate([[g[i]], Je[:, i], Ji[:, i]])
            errors[name].append(np.abs(column - ref).max() / np.abs(ref).max())
    assert max(errors["batched"]) < 1e-3 and max(errors["alone"]) < (1e-3 if where == "bundled gait" else 1e-2)
    if where == "cold start":
        assert max(errors["batched"]) <= 2.0 * max(errors["alone"]) + 1e-6
    assert not np.array_equal(Je_b[:, columns], Je_a[:, columns])  # the batch was used


def test_floquet_rows_by_secant_updates_between_exact_ones(robot):
    """floquet_row_refresh = 2: inside the bound, every other Jacobian takes h_Lambda's rows from
    Broyden's update of the previous ones (the rows' change along the step matched exactly; close
    to the exact rows), its other rows exactly those of the problem without the bound; the next
    Jacobian is exact again.  No update outside the bound, across a step shorter than
    SECANT_MIN_STEP, or after a far-inside (reused-row) Jacobian."""
    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import SECANT_MIN_STEP, decision_vector_from_gait

    gait = load_gait(BUNDLED / "compliant_2.0.json")
    K = STABILITY_ROWS
    # the bounds relative to the gait's max |Lambda| (0.9998 in session 19's file, 0.976 before):
    # inside by 0.024 (within FLOQUET_LAZY_MARGIN), below it by 0.026, and far inside (0.124)
    lam = gait.floquet["max_abs"]
    inside, below, far_inside = lam + 0.024, lam - 0.026, lam + 0.124

    def problem(bound, refresh):
        return GaitProblem(robot, load_ground("peat"), gait.speed,
                           OptimizationOptions(max_floquet=bound, floquet_row_refresh=refresh))

    prob = problem(inside, 2)
    x1 = decision_vector_from_gait(prob, gait)
    step = np.zeros_like(x1)
    step[[3, 40, prob.layout.t_ssp]] = 1e-3 * prob.x_scale[[3, 40, prob.layout.t_ssp]]
    x2, x3, x4 = x1 + step, x1 + 2 * step, x1 + 3 * step
    exact = problem(inside, 1)
    J1 = prob.jacobians(x1)[2][-K:]
    assert np.array_equal(J1, exact.jacobians(x1)[2][-K:]) and prob.floquet_rows_updated == 0
    g2, Je2, Ji2 = prob.jacobians(x2)
    assert prob.floquet_rows_updated == 1
    rows = lambda p, x: p.evaluate(x)["ineq"][-K:]  # noqa: E731
    np.testing.assert_allclose(Ji2[-K:] @ (x2 - x1), rows(prob, x2) - rows(prob, x1), rtol=1e-9, atol=1e-12)
    J2_exact = exact.jacobians(x2)[2][-K:]
    # no farther from the exact rows at x2 than the previous ones (a rank-one correction along the
    # step; measured on the file before session 19:
    # 83.0297 vs 83.0309), and near them (0.9 % of their norm, 9142)
    assert np.linalg.norm(Ji2[-K:] - J2_exact) <= np.linalg.norm(J1 - J2_exact)
    assert np.linalg.norm(Ji2[-K:] - J2_exact) < 0.05 * np.linalg.norm(J2_exact)
    g_free, Je_free, Ji_free = problem(None, 2).jacobians(x2)
    assert np.array_equal(g2, g_free) and np.array_equal(Je2, Je_free) and np.array_equal(Ji2[:-K], Ji_free)
    assert np.array_equal(prob.jacobians(x3)[2][-K:], exact.jacobians(x3)[2][-K:])  # exact again
    prob.jacobians(x4)  # and a secant again
    assert prob.floquet_rows_updated == 2
    tiny = problem(inside, 2)  # a step shorter than SECANT_MIN_STEP: exact rows
    tiny.jacobians(x1)
    tiny.jacobians(x1 + 0.5 * SECANT_MIN_STEP * prob.x_scale * (np.arange(len(x1)) == 3))
    assert tiny.floquet_rows_updated == 0
    outside = problem(below, 2)  # |Lambda| above the bound: the rows always computed
    for x in (x1, x2):
        outside.jacobians(x)
    assert outside.floquet_rows_updated == 0 and outside._secant is None
    far = problem(far_inside, 2)  # 0.124 below the bound: the far-inside reuse, then no seed for an update
    far.jacobians(x1)
    assert far.floquet_rows_reused == 1 and far._secant is None


def test_secant_update_is_broydens(robot):
    """On an affine map r = A y + b (scaled variables y = x / x_scale) the update matches the
    step's change exactly, changes the rows (in y) only along the step (rank one: nothing across
    directions orthogonal to dy) and so moves them toward A in the Frobenius norm."""
    prob = GaitProblem(robot, load_ground("peat"), 2.0, OptimizationOptions(max_floquet=1.0))
    rng = np.random.default_rng(1)
    n, K, S = prob.layout.size, STABILITY_ROWS, prob.x_scale
    A, b = rng.normal(size=(K, n)), rng.normal(size=K)
    r = lambda x: A @ (x / S) + b  # noqa: E731
    x0, x1 = rng.normal(size=n), rng.normal(size=n)
    J0 = rng.normal(size=(K, n)) / S  # a wrong Jacobian in x (dr/dx = A / S)
    prob._secant, prob._floquet_row = (x0, r(x0)), J0
    J1 = prob._secant_row(x1, r(x1))
    np.testing.assert_allclose(J1 @ (x1 - x0), r(x1) - r(x0), rtol=1e-12, atol=1e-12)
    dy = (x1 - x0) / S
    v = rng.normal(size=n)
    v -= (v @ dy) / (dy @ dy) * dy  # orthogonal to the step in y
    np.testing.assert_allclose(((J1 - J0) * S) @ v, 0.0, atol=1e-10)
    assert np.linalg.norm(J1 * S - A) < np.linalg.norm(J0 * S - A)
    assert prob._secant[0] is not x1 and np.array_equal(prob._secant[0], x1)


@pytest.mark.skipif("fork" not in __import__("multiprocessing").get_all_start_methods(), reason="needs fork")
def test_jacobian_shared_between_processes_is_identical(robot):
    """jacobian_workers > 1 (forked copies compute shares of the columns) changes nothing, with the
    batched SSP columns (their shared integration before the fork) and with every column alone."""
    for batch in (True, False):
        serial = GaitProblem(robot, load_ground("peat"), 2.0, OptimizationOptions(max_floquet=1.0, batch_columns=batch))
        shared = GaitProblem(robot, load_ground("peat"), 2.0,
                             OptimizationOptions(max_floquet=1.0, jacobian_workers=3, batch_columns=batch))
        x0 = initial_decision_vector(serial)
        for a, b in zip(serial.jacobians(x0), shared.jacobians(x0)):
            assert np.array_equal(a, b)
        # each process differences its batched columns against the batch's base column, evaluated
        # once per process: the two children count one evaluation each on top of the serial ones
        assert shared.evaluations == serial.evaluations + (2 if batch else 0)


@pytest.mark.skipif("fork" not in __import__("multiprocessing").get_all_start_methods(), reason="needs fork")
def test_jacobian_survives_a_child_that_dies(robot, monkeypatch):
    """A forked child killed while it computes its share of the columns (the OOM killer, a signal)
    does not hang or fail the Jacobian: the parent computes that share itself, with the same result."""
    import faulthandler
    import multiprocessing
    import os

    from hzd_pin import optimization

    serial = GaitProblem(robot, load_ground("rigid"), 2.0, OptimizationOptions(max_floquet=1.0))
    shared = GaitProblem(robot, load_ground("rigid"), 2.0, OptimizationOptions(max_floquet=1.0, jacobian_workers=3))
    parent, columns, fork = os.getpid(), GaitProblem._columns, optimization._fork_columns
    forks = []

    def dies_in_a_child(self, *args, **kwargs):
        if os.getpid() != parent:
            os._exit(9)
        return columns(self, *args, **kwargs)

    def counted_fork(indices):
        forks.append(indices)
        return fork(indices)

    monkeypatch.setattr(GaitProblem, "_columns", dies_in_a_child)
    monkeypatch.setattr(optimization, "_fork_columns", counted_fork)
    x0 = initial_decision_vector(serial)
    faulthandler.dump_traceback_later(300, exit=True)  # a wait for the dead children (the old Pool) ends the run
    try:
        with pytest.warns(RuntimeWarning, match="exit code 9"):
            got = shared.jacobians(x0)
    finally:
        faulthandler.cancel_dump_traceback_later()
    for a, b in zip(serial.jacobians(x0), got):
        assert np.array_equal(a, b)
    assert len(forks) == 2 and shared.evaluations == serial.evaluations
    assert multiprocessing.active_children() == []


@pytest.mark.skipif("fork" not in __import__("multiprocessing").get_all_start_methods(), reason="needs fork")
def test_jacobian_leaves_no_child_behind_when_the_parent_fails(robot, monkeypatch):
    """An exception in the parent while children compute their shares (Ctrl-C, a bug) reaches the
    caller at once, and the children are gone: none is left computing or blocked on its pipe."""
    import multiprocessing
    import os
    import time

    shared = GaitProblem(robot, load_ground("rigid"), 2.0, OptimizationOptions(max_floquet=1.0, jacobian_workers=3))
    x0 = initial_decision_vector(shared)
    shared.evaluate(x0)
    parent = os.getpid()

    def fails_in_the_parent(self, *args, **kwargs):
        if os.getpid() != parent:
            time.sleep(60)  # a child still busy
            os._exit(0)
        raise RuntimeError("parent failed")

    monkeypatch.setattr(GaitProblem, "_columns", fails_in_the_parent)
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match="parent failed"):
        shared.jacobians(x0)
    assert time.perf_counter() - t0 < 30.0
    assert multiprocessing.active_children() == []


@pytest.mark.parametrize("name, which", [("rigid_2.0", "flight"), ("compliant_2.0", "flight"),
                                         ("rigid_2.0", "stance"), ("rigid_2.0_floquet0.9", "stance")])
def test_closed_form_segment_equals_the_integrated_one(robot, name, which, monkeypatch):
    """The optimizer's closed-form segments -- the flight (FlightArc) and the rigid stance (PinnedArc,
    by quadrature) -- against solve_ivp of the same phase (rtol 1e-9): every residual, the CoT and
    max |Lambda| agree to the ODE's tolerance."""
    from hzd_pin import zero_dynamics
    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import decision_vector_from_gait

    k, phase, closed_form = {"flight": (1, zero_dynamics.Flight, zero_dynamics.FlightArc),
                             "stance": (0, zero_dynamics.RigidStance, zero_dynamics.PinnedArc)}[which]
    gait = load_gait(BUNDLED / f"{name}.json")
    prob = GaitProblem(robot, load_ground("rigid" if name.startswith("rigid") else "peat"), gait.speed,
                       OptimizationOptions(max_floquet=1.0))
    x = decision_vector_from_gait(prob, gait)
    arc = prob.evaluate(x)
    assert isinstance(arc["segments"][k].sol, closed_form)
    monkeypatch.setattr(phase, "arc", lambda self, z0, duration: None)
    prob._cache = {}
    ode = prob.evaluate(x)
    assert not isinstance(ode["segments"][k].sol, closed_form)
    # measured, flight (rigid / peat): eq 9e-10 / 9e-9, other rows 8e-9 / 9e-9, CoT 4e-12 / 5e-11 relative,
    # |Lambda| 9e-9 / 1e-9; stance (|Lambda| <= 1 / 0.9): eq 6e-9 / 2e-8, other rows 2e-8 / 4e-8, CoT 4e-12 /
    # 3e-11, |Lambda| 3e-10 / 7e-10
    np.testing.assert_allclose(arc["eq"], ode["eq"], rtol=0, atol=1e-7)
    K = STABILITY_ROWS  # the last rows: h_Lambda
    np.testing.assert_allclose(arc["ineq"][:-K], ode["ineq"][:-K], rtol=0, atol=1e-7)
    assert arc["cot"] == pytest.approx(ode["cot"], rel=1e-9)
    assert arc["max_abs"] == pytest.approx(ode["max_abs"], abs=5e-8)


@pytest.mark.parametrize("name", sorted(p.stem for p in BUNDLED.glob("*.json")))
def test_optimizer_floquet_value_equals_the_gait_files_and_finite_differences(name):
    """The optimizer's own max |Lambda| (GaitProblem._assemble: _contact_piece, _landing_piece,
    the saltation matrices) at a bundled gait against two independent routes: the file's
    multipliers (variational step at rtol 1e-12) and hzd_pin.stability's central differences
    of the Poincare map.  h_Lambda's rows (stability_margins: the dominant pair's sum and
    product, the rest's modulus) must also be those of the file's multipliers."""
    from hzd_pin.check import problem_of_gait
    from hzd_pin.floquet import stability_margins
    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import FLOQUET_SCALE, decision_vector_from_gait
    from hzd_pin.stability import floquet_finite_difference
    from hzd_pin.step import StepOptions

    gait = load_gait(BUNDLED / f"{name}.json")
    prob = problem_of_gait(gait)  # the optimizer's problem, rtol 1e-9, the file's bound
    x = decision_vector_from_gait(prob, gait)
    out = prob.evaluate(x)
    assert out["ok"], out["message"]
    # integrator rtol 1e-9 (file 1e-12): the monodromy's entries, and so a simple multiplier, to
    # ~10 rtol; measured max 4.4e-9 relative (compliant), 1.4e-9 (rigid).  The landing saltation
    # replaced by the bare reset Jacobian moves rigid_2.0's 0.99999 to 1.0018 (on compliant ground
    # the two are equal at a feasible gait: F = 0 at touchdown, the field is continuous)
    assert out["max_abs"] == pytest.approx(gait.floquet["max_abs"], rel=1e-7, abs=0)
    file_multipliers = np.array([complex(re, im) for re, im in gait.floquet["multipliers"]])
    bound = prob.options.max_floquet - prob.options.floquet_backoff
    # the rows are ~ (r - |Lambda|) / FLOQUET_SCALE: the same 1e-7 in |Lambda| (measured 2.2e-8)
    expected_rows = stability_margins(file_multipliers, bound) / FLOQUET_SCALE
    np.testing.assert_allclose(out["ineq"][-STABILITY_ROWS:], expected_rows, rtol=0, atol=1e-7 / FLOQUET_SCALE)
    run = problem_of_gait(gait, StepOptions(rtol=1e-10, atol=1e-12)).runner(x)
    step = run.step(x[prob.layout.z_ssp])
    assert step.success, step.message
    fd = floquet_finite_difference(run, step.z_flight_minus)
    # central differences at rtol 1e-10, relative step h = 0.05 rtol^(1/3) = 2.3e-5: noise
    # rtol / h = 4.3e-6 in the map's Jacobian dominates the truncation h^2 ~ 5e-10; the dominant
    # multiplier is well separated (the next |Lambda| <= 0.37).  Measured 8e-9 .. 1.0e-6
    assert out["max_abs"] == pytest.approx(fd.max_abs, rel=1e-5, abs=0)


def test_floquet_row_is_reused_only_far_inside_the_bound(robot, monkeypatch):
    """FLOQUET_LAZY_MARGIN: slack by more than the margin, the Jacobian's h_Lambda rows are the last
    computed ones and every other row is exactly the Jacobian without the stability constraint (plain
    segments, no fundamental matrices); within the margin the row is computed afresh."""
    from hzd_pin import optimization
    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import decision_vector_from_gait

    gait = load_gait(BUNDLED / "compliant_2.0.json")  # max |Lambda| 0.976
    options = OptimizationOptions(max_floquet=1.1)
    prob = GaitProblem(robot, load_ground("peat"), gait.speed, options)
    x = decision_vector_from_gait(prob, gait)
    slack = 1.1 - prob.evaluate(x)["max_abs"]
    assert 0.1 < slack < 0.2
    monkeypatch.setattr(optimization, "FLOQUET_LAZY_MARGIN", 2 * slack)  # within the margin: computed
    g, Je, Ji = prob.jacobians(x)
    K = STABILITY_ROWS
    rows = Ji[-K:]
    assert prob.floquet_rows_reused == 0 and np.all(np.isfinite(rows)) and np.abs(rows).max() > 0
    # the row against a forward difference with a 10x smaller step (not a central one: the gait
    # sits on its take-off guard, where max |Lambda| of the fixed-duration segments has a kink --
    # measured d|Lambda|/d alpha_ssp[0, 3]: 1.453 forward, 1.740 backward, for steps 1e-4 .. 1e-6)
    i = 3
    h = 0.1 * FD_RELATIVE_STEP * max(abs(x[i]), prob.x_scale[i])
    xp = x.copy()
    xp[i] += h
    forward = (prob.evaluate(xp)["ineq"][-K:] - prob.evaluate(x)["ineq"][-K:]) / h
    assert np.abs(forward).max() > 0
    np.testing.assert_allclose(rows[:, i], forward, rtol=2e-3, atol=2e-3 * np.abs(forward).max())
    monkeypatch.setattr(optimization, "FLOQUET_LAZY_MARGIN", 0.5 * slack)  # far inside: reused
    free = GaitProblem(robot, load_ground("peat"), gait.speed, OptimizationOptions())
    g_free, Je_free, Ji_free = free.jacobians(x)
    for workers in (1, 2):
        lazy = GaitProblem(robot, load_ground("peat"), gait.speed,
                           OptimizationOptions(max_floquet=1.1, jacobian_workers=workers))
        lazy._floquet_row = rows.copy()
        g2, Je2, Ji2 = lazy.jacobians(x)
        assert lazy.floquet_rows_reused == 1
        assert np.array_equal(Ji2[-K:], rows)
        assert np.array_equal(g2, g_free) and np.array_equal(Je2, Je_free) and np.array_equal(Ji2[:-K], Ji_free)
    fresh = GaitProblem(robot, load_ground("peat"), gait.speed, options)
    assert np.array_equal(fresh.jacobians(x)[2][-K:], np.zeros((K, len(x))))  # nothing computed yet: zero
    rigid_gait = load_gait(BUNDLED / "rigid_2.0.json")  # on rigid ground the row is always computed
    rigid = GaitProblem(robot, load_ground("rigid"), rigid_gait.speed, options)
    x = decision_vector_from_gait(rigid, rigid_gait)
    assert 1.1 - rigid.evaluate(x)["max_abs"] > 0.5 * slack
    assert np.abs(rigid.jacobians(x)[2][-K:]).max() > 0 and rigid.floquet_rows_reused == 0


@pytest.mark.parametrize("which", ["alpha_ssp[0, 3]", "z_ssp[0]", "t_ssp", "z_flight[2]", "t_flight"])
def test_floquet_constraint_is_smooth_at_the_contact_ends(robot, which):
    """max |Lambda| of the shooting segments on compliant ground is differentiable at a feasible
    point: forward and backward differences agree.  The segments' ends lie on the contact guards
    only at feasibility; before GaitProblem._contact_piece / _landing_piece (and the field with the
    foot on the surface in the landing saltation) the monodromy used the ends themselves and had
    kinks there --
    measured forward / backward: alpha_ssp[0, 3] 1.45 / 1.74, z_ssp[0] 13.7 / 8.0, t_ssp -13.1 /
    -8.5, z_flight[2] 3.12 / 3.26, t_flight 1.88 / 2.48 (the sign was wrong too: now -2.47)."""
    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import decision_vector_from_gait

    gait = load_gait(BUNDLED / "compliant_2.0.json")
    prob = GaitProblem(robot, load_ground("peat"), gait.speed, OptimizationOptions(max_floquet=1.1))
    L = prob.layout
    i = {"alpha_ssp[0, 3]": 3, "z_ssp[0]": L.z_ssp.start, "t_ssp": L.t_ssp, "z_flight[2]": L.z_flight.start + 2,
         "t_flight": L.t_flight}[which]
    x = decision_vector_from_gait(prob, gait)
    h = 1e-5 * max(abs(x[i]), prob.x_scale[i])
    xp, xm = x.copy(), x.copy()
    xp[i] += h
    xm[i] -= h
    base, plus, minus = (prob.evaluate(y)["max_abs"] for y in (x, xp, xm))
    forward, backward = (plus - base) / h, (base - minus) / h
    # measured now (h 3e-5): 2.2630 / 2.2611, 7.0628 / 7.0654, 4e-5 / 1.4e-3 (t_ssp moves only the
    # part of the stance segment beyond the guard), 2.4144 / 2.4123 (scaled row -241), -2.4727 / -2.4791
    assert abs(forward - backward) <= 0.02 * max(abs(forward), abs(backward)) + 0.01, (forward, backward)


def test_evaluation_is_cached_by_x_only_when_evaluate_integrated_it(robot):
    """The optimizer asks for the CoT, the equalities and the inequalities of one point separately
    (and its callback once more): the second evaluate(x) is the cached one (no integration), a new x
    replaces it, and what a caller's own runner made is not cached."""
    prob = GaitProblem(robot, load_ground("rigid"), 2.0)
    x0 = initial_decision_vector(prob)
    first = prob.evaluate(x0)
    before = prob.evaluations
    assert prob.evaluate(x0.copy()) is first and prob.evaluations == before
    prob.evaluate(x0 + 1e-3)
    assert prob.evaluations == before + 1
    again = prob.evaluate(x0)  # the one-entry cache held the other point
    assert prob.evaluations == before + 2 and np.array_equal(again["eq"], first["eq"])
    x1 = x0 + 2e-3
    prob.evaluate(x1, run=prob.runner(x1))  # a caller's runner: not cached
    prob.evaluate(x1)
    assert prob.evaluations == before + 4


def test_jacobian_from_the_callers_base_evaluation_is_the_same(robot):
    """jacobians(x, base=evaluate(x)) skips the base re-evaluation (the one-entry cache may hold
    another point) and changes nothing."""
    prob = GaitProblem(robot, load_ground("rigid"), 2.0)
    x0 = initial_decision_vector(prob)
    base = prob.evaluate(x0)
    prob.evaluate(x0 + 1e-3)  # the cache now holds another point
    before = prob.evaluations
    with_base = prob.jacobians(x0, base=base)
    used = prob.evaluations - before
    prob.evaluate(x0 + 1e-3)
    before = prob.evaluations
    without = prob.jacobians(x0)
    assert prob.evaluations - before == used + 1
    for a, b in zip(with_base, without):
        assert np.array_equal(a, b)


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


def test_feasibility_step_is_the_minimum_norm_newton_step_where_the_linearisation_is_consistent():
    from hzd_pin.optimization import _feasibility_steps

    # d0 + d1 = 2 (one equality), d0 >= 0 (inactive): the minimum-norm solution is (1, 1), alone
    (d,) = _feasibility_steps(np.array([-2.0]), np.array([1.0]), np.array([[1.0, 1.0]]), np.array([[1.0, 0.0]]),
                              np.full(2, -10.0), np.full(2, 10.0))
    np.testing.assert_allclose(d, [1.0, 1.0], atol=1e-8)


def test_minimax_step_minimises_the_max_violation_where_the_linearisation_is_inconsistent():
    """d0 = 0, d0 = 0, d0 = 3: least squares gives d0 = 1 (max violation 2), the minimax LP 1.5
    (the max scaled violation is what the restoration's line search judges)."""
    from hzd_pin.optimization import _feasibility_steps, _linear_violation, _minimax_step

    eq, Je = np.array([0.0, 0.0, -3.0]), np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    ineq, Ji = np.array([-0.5, 1e30]), np.array([[0.0, 1.0], [1e31, 1.0]])  # d1 >= 0.5; a far row
    d = _minimax_step(eq, ineq, Je, Ji, np.full(2, -10.0), np.full(2, 10.0))
    assert abs(d[0] - 1.5) < 1e-9 and abs(_linear_violation(eq, ineq, Je, Ji, d) - 1.5) < 1e-9
    # the restoration is offered it, unless the QP's compromise is as good
    steps = _feasibility_steps(eq, ineq, Je, Ji, np.full(2, -10.0), np.full(2, 10.0))
    assert min(_linear_violation(eq, ineq, Je, Ji, s) for s in steps) < 1.5 + 1e-9
    # inside a box that cannot reach the compromise, the best point of the box
    d = _minimax_step(eq, ineq, Je, Ji, np.full(2, -1.0), np.full(2, 1.0))
    assert abs(d[0] - 1.0) < 1e-9 and abs(_linear_violation(eq, ineq, Je, Ji, d) - 2.0) < 1e-9
    # ... also a box that does not contain d = 0
    d = _minimax_step(eq, ineq, Je, Ji, np.array([2.0, 0.0]), np.full(2, 10.0))
    assert abs(d[0] - 2.0) < 1e-9 and d[1] >= 0.0


def test_slsqp_is_restarted_after_a_breakdown_with_the_iterations_left(robot, monkeypatch):
    """optimize_gait's restart bookkeeping, with scipy's runs replaced by a script: a breakdown
    (status 6, singular LSQ subproblem) after 2 iterations is restarted from the polished point
    with 58 iterations left; the restart's better point is returned with the total count; a
    restart that ends worse is dropped."""
    import hzd_pin.optimization as opt

    runs = []

    def scripted(cots, statuses, iterations):
        def fake(problem, x0, progress, max_iterations, first_iteration):
            k = len(runs)
            runs.append((np.array(x0, float), max_iterations, first_iteration))
            return opt.OptimizationResult(True, "scripted", np.full(3, float(k + 1)), cots[k], 0.0,
                                          first_iteration + iterations[k], 0, 1.0, [], statuses[k])
        return fake

    problem = GaitProblem(robot, load_ground("rigid"), 2.0, OptimizationOptions(max_iterations=60))
    monkeypatch.setattr(opt, "_optimize_once", scripted([0.9, 0.2], [6, 0], [2, 30]))
    result = opt.optimize_gait(problem, np.zeros(3))
    assert [(m, f) for _, m, f in runs] == [(60, 0), (58, 2)]
    np.testing.assert_array_equal(runs[1][0], np.full(3, 1.0))  # from the first run's point
    assert result.cot == 0.2 and result.iterations == 32 and result.wall_time == 2.0

    runs.clear()
    monkeypatch.setattr(opt, "_optimize_once", scripted([0.5, 0.7], [-1, 0], [10, 5]))  # divergence stop
    result = opt.optimize_gait(problem, np.zeros(3))
    assert len(runs) == 2 and result.cot == 0.5 and result.iterations == 15
    np.testing.assert_array_equal(result.x, np.full(3, 1.0))

    runs.clear()
    monkeypatch.setattr(opt, "_optimize_once", scripted([0.5], [9], [60]))  # iteration limit: no restart
    assert opt.optimize_gait(problem, np.zeros(3)).cot == 0.5 and len(runs) == 1


def test_objective_scale_multiplies_what_slsqp_sees_and_nothing_else(robot, monkeypatch):
    """SLSQP gets c * CoT and c * dCoT/dy (consistent: its line search would fail otherwise);
    the constraints, the reported CoT and the chosen point are the unscaled problem's."""
    import hzd_pin.optimization as optimization

    seen = {}

    def fake_minimize(fun, y0, method, jac, constraints, **kwargs):
        seen[method] = (fun(y0), jac(y0), constraints[0]["fun"](y0))
        from scipy.optimize import OptimizeResult

        return OptimizeResult(x=y0, message="fake", status=0, success=True)

    from hzd_pin.gait import load_gait

    monkeypatch.setattr(optimization, "minimize", fake_minimize)
    runs = {}
    for c in (1.0, 100.0):
        problem = GaitProblem(robot, load_ground("rigid"), 2.0, OptimizationOptions(objective_scale=c))
        x0 = optimization.decision_vector_from_gait(problem, load_gait(BUNDLED / "rigid_2.0.json"))  # feasible
        result = optimization._optimize_once(problem, x0, None, 1, 0)
        runs[c] = seen["SLSQP"], result.cot
    (f1, g1, e1), cot1 = runs[1.0]
    (f100, g100, e100), cot100 = runs[100.0]
    assert f100 == pytest.approx(100.0 * f1, rel=1e-12)
    np.testing.assert_allclose(g100, 100.0 * g1, rtol=1e-12)
    np.testing.assert_array_equal(e100, e1)
    assert cot100 == cot1 == pytest.approx(f1, rel=1e-12)
    # the default (None) is the ground kind's: 10 on rigid ground, 1 on compliant ground
    assert optimization.OBJECTIVE_SCALE == {"rigid": 10.0, "compliant": 1.0}
    assert GaitProblem(robot, load_ground("rigid"), 2.0).objective_scale == 10.0
    assert GaitProblem(robot, load_ground("peat"), 2.0).objective_scale == 1.0
    assert GaitProblem(robot, load_ground("peat"), 2.0, OptimizationOptions(objective_scale=3.0)).objective_scale == 3.0


def test_slsqp_progress_reports_accepted_iterates_not_trial_points(robot, monkeypatch):
    """scipy's SLSQP calls its callback at the first trial point of each iteration (the full QP
    step, which its line search may then cut back) and asks for derivatives only at the point it
    accepted: the progress lines are the accepted iterates (measured: trial points at violation ~8
    printed while the accepted point stayed at 6e-4)."""
    import hzd_pin.optimization as optimization
    from hzd_pin.gait import load_gait
    from scipy.optimize import OptimizeResult

    problem = GaitProblem(robot, load_ground("rigid"), 2.0, OptimizationOptions())
    x0 = optimization.decision_vector_from_gait(problem, load_gait(BUNDLED / "rigid_2.0.json"))  # feasible
    S = problem.x_scale
    start, accepted, trial = x0 / S + 1e-9, x0 / S, x0 / S + 0.3
    n_eq, n_in = problem.sizes
    monkeypatch.setattr(problem, "jacobians", lambda x, base=None: (np.zeros(x.size), np.zeros((n_eq, x.size)),
                                                                    np.zeros((n_in, x.size))))

    def fake_minimize(fun, y0, method, jac, constraints, callback, **kwargs):
        jac(start)  # SLSQP's start
        fun(trial), constraints[0]["fun"](trial), constraints[1]["fun"](trial)
        callback(trial)  # iteration 1: its full step
        fun(accepted), constraints[1]["fun"](accepted)  # the line search's shorter step, accepted
        jac(accepted)
        return OptimizeResult(x=accepted, message="fake", status=0, success=True)

    monkeypatch.setattr(optimization, "minimize", fake_minimize)
    infos = []
    optimization._optimize_once(problem, x0, infos.append, 1, 0)
    lines = [info for info in infos if "iteration" in info]
    assert [info["iteration"] for info in lines] == [1]
    good, bad = problem.evaluate(accepted * S), problem.evaluate(trial * S)
    assert lines[0]["cot"] == good["cot"] != bad["cot"]
    assert lines[0]["violation"] == optimization._max_violation(good) < 1e-4 < optimization._max_violation(bad)


def test_solve_records_every_stage_of_a_cold_compliant_start(robot, monkeypatch):
    """The pipeline's record: the rigid homotopy's stage, stage 1 (free), stage 2 (bounded), in
    order, with their own iteration counts; the total wall time covers them all.  The optimizer
    and the restoration are stubbed (the pipeline's logic is what is tested)."""
    import hzd_pin.optimization as optimization
    from hzd_pin.optimization import OptimizationResult, solve

    counts = iter([11, 22, 33])
    scales = []  # (ground kind, SLSQP's objective scale) of each stage

    def fake_optimize(problem, x0, progress=None):
        scales.append((problem.kind, problem.objective_scale))
        return OptimizationResult(True, "fake", np.array(x0, float), 0.2, 0.0, next(counts), 1, 0.01, [])

    monkeypatch.setattr(optimization, "optimize_gait", fake_optimize)
    monkeypatch.setattr(optimization, "restore_feasibility", lambda problem, x0, **kw: np.array(x0, float))
    monkeypatch.setattr(optimization.GaitProblem, "evaluate", lambda self, x, segments=None: {"ok": True, "max_abs": 5.0})
    _, result = solve(robot, load_ground("peat"), 2.0, OptimizationOptions(max_floquet=1.0))
    assert [(st["stage"], st["iterations"]) for st in result.stages] == [
        ("rigid ground first: optimize", 11), ("stage 1: without the stability bound", 22),
        ("stage 2: with max |Lambda| <= 1.0", 33)]
    assert result.iterations == 33 and result.total_wall_time >= 0.0
    # the rigid stage of the homotopy runs with the compliant problem's objective scale, not rigid ground's 10
    assert scales == [("rigid", 1.0), ("compliant", 1.0), ("compliant", 1.0)]


def test_bad_speed_options_and_ground_are_one_line_errors(robot):
    """Out-of-range or mistyped settings fail at construction, before any computation, with a
    ParameterError (a ValueError too) naming the setting."""
    from hzd_pin.errors import ParameterError

    with pytest.raises(ParameterError, match=r"speed must be in \[0.3, 6\] m/s, got 12.0"):
        GaitProblem(robot, load_ground("rigid"), 12.0)
    with pytest.raises(ParameterError, match="options must be an OptimizationOptions, got dict"):
        GaitProblem(robot, load_ground("rigid"), 2.0, {"max_floquet": 1.0})
    with pytest.raises(ParameterError, match="ground must be a ground model"):
        GaitProblem(robot, "rigid", 2.0)
    bad = [(dict(method="slsqp"), "method must be one of SLSQP, trust-constr, got 'slsqp'"),
           (dict(max_floquet="1.0"), "max_floquet must be a number > 0"), (dict(max_floquet=-1.0), "got -1.0"),
           (dict(max_floquet=float("inf")), "None: no stability constraint"),
           (dict(max_iterations=0), "max_iterations must be an integer >= 1, got 0"),
           (dict(jacobian_workers=2.0), "jacobian_workers must be an integer >= 1, got 2.0"),
           (dict(tolerance=-1), "tolerance must be a number > 0"), (dict(stall_window=-1), "stall_window must be"),
           (dict(min_flight_time=float("nan")), "min_flight_time must be a number >= 0"),
           (dict(step={"rtol": 1e-9}), "step must be a StepOptions, got dict")]
    for kwargs, message in bad:
        with pytest.raises(ParameterError, match=message.replace("[", r"\[").replace(".", r"\.")):
            OptimizationOptions(**kwargs)
    with pytest.raises(ParameterError, match=r"a cold start .* needs a speed in \[0.5, 5\] m/s, got 0.4; warm-start"):
        initial_decision_vector(GaitProblem(robot, load_ground("rigid"), 0.4))


def test_solve_takes_a_gait_file_path_as_its_warm_start(robot, monkeypatch):
    """``solve(init=...)``: a path (str or Path) is read as a gait file, a Gait passes through, anything
    else is a one-line ParameterError before any computation (it was a TypeError deep in the warm start)."""
    from hzd_pin import optimization
    from hzd_pin.errors import ParameterError
    from hzd_pin.gait import Gait
    from hzd_pin.optimization import OptimizationResult, solve

    seen = []

    def fake_solve(robot, ground, speed, options, init, progress):
        seen.append(init)
        return None, OptimizationResult(True, "fake", np.zeros(1), 0.2, 0.0, 1, 1, 0.01, [])

    monkeypatch.setattr(optimization, "_solve", fake_solve)
    for init in (str(BUNDLED / "rigid_2.0.json"), BUNDLED / "rigid_2.0.json"):
        solve(robot, load_ground("rigid"), 2.0, init=init)
        assert isinstance(seen[-1], Gait) and seen[-1].speed == 2.0
    solve(robot, load_ground("rigid"), 2.0, init=seen[-1])
    assert seen[-1] is seen[-2]
    with pytest.raises(ParameterError, match="init must be a Gait, a gait file's path or None .*, got dict"):
        solve(robot, load_ground("rigid"), 2.0, init={"speed": 2.0})
    assert len(seen) == 3


@pytest.mark.parametrize("name", ["rigid_2.0", "compliant_2.0"])
def test_sizes_count_the_stability_rows(robot, name):
    """With the bound, a failed evaluation's residuals (what a failed Jacobian column is differenced
    against) have the shape of a successful one and of the names: the STABILITY_ROWS rows of h_Lambda."""
    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import _constraint_names, decision_vector_from_gait

    gait = load_gait(BUNDLED / f"{name}.json")
    prob = GaitProblem(robot, load_ground("rigid" if name.startswith("rigid") else "peat"), gait.speed,
                       OptimizationOptions(max_floquet=1.0))
    out = prob.evaluate(decision_vector_from_gait(prob, gait))
    failed = prob._failed("a failed integration")
    names_eq, names_in = _constraint_names(prob)
    assert out["ok"] and not failed["ok"]
    free = GaitProblem(robot, prob.ground, gait.speed, OptimizationOptions())
    assert prob.sizes == (free.sizes[0], free.sizes[1] + STABILITY_ROWS)
    assert out["eq"].shape == failed["eq"].shape == (len(names_eq),) == (prob.sizes[0],)
    assert out["ineq"].shape == failed["ineq"].shape == (len(names_in),) == (prob.sizes[1],)


@pytest.mark.parametrize("batch", [False, True])
def test_a_segment_over_its_evaluation_budget_is_an_infeasible_point(robot, batch):
    """A trial point whose stance integration exceeds StepOptions.evaluation_budget (session 16: a
    creeping stiff integration grew a study worker to 24 GB) evaluates as a failed point, and its
    Jacobian (batched SSP columns too) is finite: the optimizer backs off instead of waiting."""
    from dataclasses import replace

    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import decision_vector_from_gait

    gait = load_gait(BUNDLED / "compliant_2.0.json")
    options = OptimizationOptions(max_floquet=1.0, batch_columns=batch)
    tight = replace(options, step=replace(options.step, evaluation_budget=300 * 42))
    prob = GaitProblem(robot, load_ground("peat"), gait.speed, tight)
    x = decision_vector_from_gait(prob, gait)
    out = prob.evaluate(x)
    assert not out["ok"] and "gave up after 300 right-hand-side evaluations of 42" in out["message"]
    assert all(np.all(np.isfinite(part)) for part in prob.jacobians(x))
    assert GaitProblem(robot, load_ground("peat"), gait.speed, options).evaluate(x)["ok"]


def test_constraint_names_match_the_residuals(problem):
    from hzd_pin.optimization import _constraint_names

    prob, x0 = problem
    names_eq, names_in = _constraint_names(prob)
    assert (len(names_eq), len(names_in)) == prob.sizes
    # the friction cone is two smooth rows per cell; at the contact ends where F_z = 0 is forced
    # (take-off; compliant touchdown) the rows would be 0 >= 0 and are replaced by F_x = 0 and
    # the cone on the force rates
    assert sum("friction cone" in name and "SSP cell" in name for name in names_in) == 2 * 30
    assert "take-off tangential force F_1x = 0" in names_eq
    if prob.kind == "rigid":
        assert sum("take-off friction cone on rates" in name for name in names_in) == 2
    else:  # exponential law, nu > 1: F_z starts with zero slope, so the cone needs dF_x/dt = 0
        assert {"touchdown tangential force rate dF_1x/dt = 0", "take-off tangential force rate dF_1x/dt = 0"} <= set(names_eq)


@pytest.mark.parametrize("name", sorted(p.stem for p in BUNDLED.glob("*.json")))
def test_path_rows_hold_between_the_grid_points(robot, name):
    """A cell's row is the constraint's minimum over the cell, refined between grid points:
    never above the minimum over a 10x finer grid (so the constraint holds between samples) --
    exactly so where the row is near active, to the refinement's documented error elsewhere.
    On the bundled gaits: where the path constraints are smooth (a cold start can lose the
    contact mid-phase, a kink no interpolant follows)."""
    from hzd_pin.check import CONSTRAINT_TOL
    from hzd_pin.gait import load_gait
    from hzd_pin.ground import ground_from_dict
    from hzd_pin.optimization import (CELL_POINTS, CONSTRAINT_CELLS, FLIGHT_CONSTRAINTS, SSP_CONSTRAINTS,
                                      decision_vector_from_gait)

    gait = load_gait(BUNDLED / f"{name}.json")
    prob = GaitProblem(robot, ground_from_dict(gait.ground, name=name), gait.speed,
                       OptimizationOptions(swing_clearance=gait.solver.get("swing_clearance_m", 0.0)))
    x0 = decision_vector_from_gait(prob, gait)
    L = prob.layout
    run = prob.runner(x0)
    out = prob.evaluate(x0)
    for which, seg, names, offset in (("ssp", out["segments"][0], SSP_CONSTRAINTS, 0),
                                       ("flight", out["segments"][1], FLIGHT_CONSTRAINTS,
                                        CONSTRAINT_CELLS * len(SSP_CONSTRAINTS))):
        n = len(names)
        rows = out["ineq"][offset:offset + CONSTRAINT_CELLS * n].reshape(CONSTRAINT_CELLS, n)
        duration = x0[L.t_ssp] if which == "ssp" else x0[L.t_flight]
        fine = np.linspace(0.0, duration, 10 * CONSTRAINT_CELLS * CELL_POINTS + 1)
        values = prob._path_constraints(run, which, seg.sol(fine)[:run.ssp.dim if which == "ssp" else 6])
        for k, dropped in prob._dropped[which].items():
            values[k, dropped] = np.inf
        cells = values[:-1].reshape(CONSTRAINT_CELLS, -1, n).min(axis=1)
        # next to a contact end a dropped row tends to its forced 0 at the end (the rate rows
        # hold it there), so those two cells are not compared for those rows
        compared = np.ones_like(cells, dtype=bool)
        compared[0, prob._dropped[which][0]] = compared[-1, prob._dropped[which][-1]] = False
        # near-active rows (fine-grid minimum < 0.05): the refined minimum overshoots the true one
        # only on an active arc (the dips between grid points of the PATH_BACKOFF comment), which the
        # 5e-6 back-off is meant to cover, so row <= fine-grid minimum -- to within the 1e-5 that
        # `hzd-pin check` allows a constraint's margin (check.CONSTRAINT_TOL): on session 19's
        # rigid_2.0_floquet0.9 the swing foot's active clearance arc (h4) dips 6.2e-6 below the row
        # (62 nm), more than the back-off covers.  Measured: worst row - fine minimum +6.2e-6 there,
        # <= 1.2e-6 on the other bundled gaits (-2.4e-6 on the files before); with the refinement
        # disabled (parabolic vertex ignored) +3.1e-5 .. +2.0e-4 on h1, h2, h4
        near = compared & (cells < 0.05)
        assert np.all(rows[near] <= cells[near] + CONSTRAINT_TOL), (rows - cells)[near].max()
        # far-inactive rows: the vertex's error is third order in the grid spacing, documented
        # 1.4e-5 m g (CONSTRAINT_CELLS) per unit of the row's size; bound 2e-5 per unit (measured
        # worst 7.3e-6 on rows up to 10.6, bound 2.3e-4)
        far = compared & ~near
        scale = np.abs(rows).max(axis=0) + 1.0
        assert np.all((rows <= cells + 2e-5 * scale)[far]), (rows - cells - 2e-5 * scale)[far].max()


def test_contact_end_rates_match_finite_differences_along_the_flow(problem):
    """The force rates of the contact-end rows are d/dt of the stance force along the phase's
    flow: compare with finite differences of the force over the integrated motion."""
    prob, x0 = problem
    L = prob.layout
    run = prob.runner(x0)
    z0 = x0[L.z_ssp]
    sol = run.integrate_phase(run.ssp, z0, 1e-3, run.ssp_method, False)
    dt = 1e-6
    z1 = sol.sol(dt)
    force_of = (lambda z: run.ssp.contact_force(z)) if prob.kind == "rigid" else (lambda z: run.ssp.contact(z).force)
    _, rate = prob._force_and_rate(run, z0)
    fd = (force_of(z1) - force_of(z0)) / dt
    np.testing.assert_allclose(rate[0], fd[0], rtol=1e-3, atol=1e-3 * np.abs(fd).max() + 1e-6)


def _hertz_peat():
    """Peat with a static Hertz normal law (nu = 3/2), equal to peat's exponential law at rest at 5 mm."""
    from hzd_pin.ground import HertzNormal

    peat = load_ground("peat")
    K = float(peat.normal.K) * 0.005 ** (float(peat.normal.nu) - 1.5)
    return dataclasses.replace(peat, name="hertz_peat", normal=HertzNormal(K=K, nu=1.5))


@pytest.mark.parametrize("ground_name", ["peat", "peat_silva", "hertz"])
def test_force_rates_match_central_differences_along_the_stance(robot, ground_name):
    """Both components of GaitProblem._force_and_rate's force rate (dF_x/dt, dF_z/dt) are the
    time derivative of the stance force along the flow: central differences (h = 1e-7 s) of
    contact(z).force over the dense output of the bundled peat gait's stance, re-run on each
    ground at rtol 1e-12, near touchdown, at mid-stance and near take-off (dz -> 0).

    The normal laws start as dz**nu (nu 1.14, 0.9 for Silva's damper, 1.5): not differentiable
    at the ends themselves, so the stencil sits tau = 1e-4 s inside.  Error estimate relative to
    the rate: truncation h^2 |(nu-1)(nu-2)| / (6 tau^2) <= 4e-8; rounding eps |F| / h ~ 1e-6 N/s;
    the interpolant at rtol 1e-12.  Tolerance rtol 1e-6, atol 1e-6 of the endpoint rows' rate
    unit (m g per 10 ms, 1.5e4 N/s).  Measured: <= 4e-8 of the unit, <= 8e-8 relative (4.6e-7
    on peat's small dF_x/dt, -11 N/s, near take-off)."""
    from scipy.optimize import brentq

    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import FORCE_RATE_SCALE, decision_vector_from_gait
    from hzd_pin.robot import GRAVITY
    from hzd_pin.step import StepOptions

    gait = load_gait(BUNDLED / "compliant_2.0.json")
    ground = _hertz_peat() if ground_name == "hertz" else load_ground(ground_name)
    prob = GaitProblem(robot, ground, gait.speed, OptimizationOptions(step=StepOptions(rtol=1e-12, atol=1e-14)))
    x = decision_vector_from_gait(prob, gait)
    L, run = prob.layout, prob.runner(x)
    t_s = x[L.t_ssp]
    sol = run.integrate_phase(run.ssp, x[L.z_ssp], 1.5 * t_s, run.ssp_method, False).sol  # from touchdown (dz = 0)
    depth = lambda t: run.ssp.contact(sol(t)).deformation[1]  # noqa: E731
    grid = np.linspace(0.3 * t_s, 1.5 * t_s, 121)
    k = np.flatnonzero(np.array([depth(t) for t in grid]) <= 0.0)[0]
    t_off = brentq(depth, grid[k - 1], grid[k], xtol=1e-14)  # the foot leaves the ground
    force = lambda t: np.array(run.ssp.contact(sol(t)).force)  # noqa: E731
    h, tau = 1e-7, 1e-4
    unit = prob.mass * GRAVITY / FORCE_RATE_SCALE
    for t in (tau, 0.5 * t_off, t_off - tau):
        assert force(t - h)[1] > 0.0 and force(t + h)[1] > 0.0  # the stencil is in contact
        _, rate = prob._force_and_rate(run, sol(t))
        central = (force(t + h) - force(t - h)) / (2.0 * h)
        np.testing.assert_allclose(rate, central, rtol=1e-6, atol=1e-6 * unit, err_msg=f"t = {t:.6f} s")


def test_feasibility_restoration_converges_from_the_cold_start(robot):
    """Projected Newton on the smooth constraints: quadratic convergence, a few Jacobians."""
    prob = GaitProblem(robot, load_ground("rigid"), 2.0)
    x1 = restore_feasibility(prob, initial_decision_vector(prob), max_iterations=10)
    assert violations(prob, x1)[0] < 1e-8


@pytest.mark.parametrize("name", ["rigid_2.0", "compliant_2.0"])
def test_optimizing_from_a_bundled_gait_returns_it(robot, name):
    """Fixed point: the bundled gait's own decision vector is a converged solution."""
    from hzd_pin.gait import load_gait
    from hzd_pin.optimization import decision_vector_from_gait, optimize_gait

    gait = load_gait(BUNDLED / f"{name}.json")
    from hzd_pin.ground import ground_from_dict

    problem = GaitProblem(robot, ground_from_dict(gait.ground, name=name), gait.speed,
                          OptimizationOptions(max_floquet=gait.solver["max_floquet"], max_iterations=15,
                                              swing_clearance=gait.solver.get("swing_clearance_m", 0.0),
                                              min_flight_time=gait.solver.get("min_flight_time_s", 0.0)))
    x = decision_vector_from_gait(problem, gait)
    result = optimize_gait(problem, x)
    assert result.success, result.worst_constraints
    assert result.iterations <= 15
    assert result.cot == pytest.approx(gait.cost_of_transport, rel=2e-2)


def test_gait_file_of_a_point_on_the_floquet_bound_passes_check(robot, tmp_path):
    """Regression: an optimized rigid 3.0 m/s point on max|Lambda| = 1 (warm start from the sweep's
    2.9 m/s gait; x saved in tests/data) -- the file's orbit re-solve drifted along the
    multiplier-1 direction and broke g2/hybrid invariance by 2e-4; the builder keeps the
    polished orbit when the re-solved one is worse."""
    from hzd_pin.check import check_gait
    from hzd_pin.gait import save_gait
    from hzd_pin.ground import load_ground
    from hzd_pin.optimization import OptimizationResult, gait_from_solution

    x = np.load(BUNDLED.parent / "tests" / "data" / "rigid_3.0_on_floquet_bound_x.npy")
    problem = GaitProblem(robot, load_ground("rigid"), 3.0, OptimizationOptions(max_floquet=1.0))
    gait, _, floquet = gait_from_solution(problem, x, OptimizationResult(True, "", x, 0.0, 0.0, 0, 0, 0.0, []))
    assert floquet.max_abs > 0.9999  # on the bound
    report = check_gait(save_gait(gait, tmp_path / "g.json"))
    assert report["passed"], report["lines"][-1]


def test_check_fails_when_the_two_floquet_routes_disagree(monkeypatch):
    """check compares max |Lambda| by the variational route with the finite-difference Poincare map:
    the bundled gait passes (the two agree to ~1e-8); the same file with the finite-difference route
    shifted by 1e-3 (what a wrong saltation matrix would do) fails, naming the disagreement."""
    import dataclasses

    from hzd_pin import check

    report = check.check_gait(BUNDLED / "rigid_2.0.json")
    assert report["passed"], report["lines"][-1]
    assert abs(report["max_abs_variational"] - report["max_abs_finite_difference"]) < 1e-2 * check.FLOQUET_AGREEMENT_TOL
    real = check.floquet_finite_difference

    def shifted(run, z):
        fd = real(run, z)
        return dataclasses.replace(fd, max_abs=fd.max_abs + 1e-3)

    monkeypatch.setattr(check, "floquet_finite_difference", shifted)
    report = check.check_gait(BUNDLED / "rigid_2.0.json")
    assert not report["passed"]
    assert report["failures"] == [f"max |Lambda| variational {report['max_abs_variational']:.6f} and finite-difference "
                                  f"{report['max_abs_finite_difference']:.6f} differ by more than 0.0001"]


def test_polish_repairs_a_gait_file_whose_orbit_drifted(robot, tmp_path, monkeypatch):
    """The file of the same point built as before the re-solve guard (the drifted orbit kept)
    fails check; hzd-pin polish makes it again from its own point and it passes, CoT unchanged."""
    import hzd_pin.optimization as optimization
    from hzd_pin.check import check_gait, polish_gait
    from hzd_pin.gait import load_gait, save_gait
    from hzd_pin.ground import load_ground
    from hzd_pin.optimization import OptimizationResult, gait_from_solution

    x = np.load(BUNDLED.parent / "tests" / "data" / "rigid_3.0_on_floquet_bound_x.npy")
    problem = GaitProblem(robot, load_ground("rigid"), 3.0, OptimizationOptions(max_floquet=1.0))
    calls = iter([0.0, 1.0])  # (candidate, polished point): the guard then prefers the re-solved orbit
    monkeypatch.setattr(optimization, "_file_violation", lambda *args: next(calls))
    drifted = gait_from_solution(problem, x, OptimizationResult(True, "", x, 0.0, 0.0, 7, 0, 0.0, []))[0]
    monkeypatch.undo()
    before = check_gait(save_gait(drifted, tmp_path / "drifted.json"))
    assert not before["passed"]
    polished = polish_gait(load_gait(tmp_path / "drifted.json"))
    after = check_gait(save_gait(polished, tmp_path / "polished.json"))
    assert after["passed"], after["lines"][-1]
    assert polished.cost_of_transport == pytest.approx(drifted.cost_of_transport, rel=1e-4)
    assert polished.solver["iterations"] == 7 and polished.solver["polished_by"].startswith("hzd-pin polish")
    # what hzd-pin optimize and the study workers do with a fresh file: check, polish once if it fails
    from hzd_pin.check import checked_gait

    repaired, report = checked_gait(drifted)
    assert report["passed"] and "polished_by" in repaired.solver
