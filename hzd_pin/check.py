"""``hzd-pin check``: re-simulate a gait file from its parameters and report what holds.

:func:`check_gait` rebuilds the controller from the file's ``parameters``, re-runs the
event-located hybrid step from ``z_s+`` and reports: periodicity error, the margin of every
constraint group of eq. (24) (:mod:`hzd_pin.optimization`), the cost of transport recomputed
against the file's, step length and frequency, the Floquet multipliers by both routes
(variational, finite-difference Poincare map), and the independent Pinocchio-only physics
check of the sampled trajectory (:func:`hzd_pin.gait.verify_gait_physics`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .energy import step_energy
from .errors import GaitFormatError
from .gait import check_urdf_matches, controller_parameters, load_gait, resolve_urdf_path, verify_gait_physics
from .gait_builder import cost_of_transport
from .ground import ground_from_dict
from .optimization import (GAIT_FILE_RTOL, GaitProblem, OptimizationOptions, _constraint_names,
                           decision_vector_from_gait)
from .robot import FiveLinkRobot
from .floquet import FloquetResult
from .stability import floquet_finite_difference, floquet_variational
from .step import HybridRunner, StepOptions

__all__ = ["check_gait", "check_loaded_gait", "checked_gait", "polish_gait", "problem_of_gait", "PERIODICITY_TOL",
           "CONSTRAINT_TOL", "COT_RTOL", "ENERGY_RTOL", "FLOQUET_AGREEMENT_TOL"]

PERIODICITY_TOL = 1e-6  # |z_next - z_s+| relative to max(|z|, 1)
CONSTRAINT_TOL = 1e-5  # scaled constraint violation accepted by check (optimizer target 1e-6)
COT_RTOL = 1e-3  # recomputed CoT vs the file's
ENERGY_RTOL = 1e-6  # energy balance of the re-simulated step (hzd_pin.energy), relative to the positive work
NORMALISATION_TOL = 1e-6  # m; xi stored vs implied by z_s+, z_f+, t_f of the re-solved orbit (a micrometre)
# max |Lambda| by the variational route (fundamental matrices and saltation matrices) against the
# finite-difference Poincare map: measured on the bundled gaits 4e-9..5e-7 apart; a wrong saltation
# matrix or an orbit that is not what the file says moves them apart by far more
FLOQUET_AGREEMENT_TOL = 1e-4


def _group(name: str) -> str:
    return name.split(" (")[0].split(" [")[0]


def problem_of_gait(gait, step: StepOptions | None = None, **options) -> GaitProblem:
    """The problem of eq. (24) a gait file was optimized for (robot, ground, speed, bounds from
    the file; ``step`` the integrator settings, default the optimizer's; ``options`` more
    :class:`OptimizationOptions` fields)."""
    robot = FiveLinkRobot(resolve_urdf_path(gait))
    check_urdf_matches(gait, robot)
    ground = ground_from_dict(gait.ground, name=gait.ground.get("kind", "ground"))
    options = OptimizationOptions(max_floquet=_solver_number(gait, "max_floquet", None),
                                  swing_clearance=_solver_number(gait, "swing_clearance_m", 0.0),
                                  min_flight_time=_solver_number(gait, "min_flight_time_s", 0.0), **options)
    try:
        return GaitProblem(robot, ground, gait.speed, options if step is None else replace(options, step=step))
    except ValueError as exc:  # an out-of-range speed or bound
        raise GaitFormatError(f"the gait's optimization problem: {exc}") from None


def _solver_number(gait, key: str, default):
    """A number of the gait's ``solver`` record (``max_floquet`` may be null: no bound)."""
    value = gait.solver.get(key, default)
    if value is None and key == "max_floquet":
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise GaitFormatError(f"'solver.{key}' must be a number{' or null' if key == 'max_floquet' else ''}, "
                              f"got {value!r}")
    return float(value)


def check_gait(path) -> dict:
    """The report of ``hzd-pin check`` as a dict (``passed``, ``lines`` for humans, numbers)."""
    gait = load_gait(path)
    # re-simulated at the tolerance the file was written with (the optimizer's rtol 1e-9 leaves
    # ~1e-6 of integration error in the scaled residuals, a tenth of CONSTRAINT_TOL)
    problem = problem_of_gait(gait, StepOptions(rtol=GAIT_FILE_RTOL, atol=GAIT_FILE_RTOL), floquet_backoff=0.0)
    robot, ground, max_floquet = problem.robot, problem.ground, problem.options.max_floquet
    x = decision_vector_from_gait(problem, gait)
    out = problem.evaluate(x)
    names_eq, names_in = _constraint_names(problem)
    margins: dict = {}
    if out["ok"]:
        for name, value in zip(names_eq, -np.abs(out["eq"])):
            margins[_group(name)] = min(margins.get(_group(name), np.inf), float(value))
        for name, value in zip(names_in, out["ineq"]):
            margins[_group(name)] = min(margins.get(_group(name), np.inf), float(value))
    p = controller_parameters(gait)
    run = HybridRunner(robot, p.alpha_ssp, p.alpha_flight, p.xi_ssp, p.xi_flight, ground,
                       problem.options.step)  # the controller exactly as the file stores it
    L = problem.layout
    z_s = x[L.z_ssp]
    lines, failures = [], []
    report = {"file": str(path), "ground": ground.kind, "speed": gait.speed}
    derived = np.concatenate(problem.normalisation(x))
    stored = np.concatenate([p.xi_ssp, p.xi_flight])
    if np.abs(derived - stored).max() > NORMALISATION_TOL:
        failures.append("the file's phase normalisation xi differs from the one its initial states imply "
                        f"({np.abs(derived - stored).max():.2e} m): not an optimized gait of eq. (24)")
    try:
        floquet, step = floquet_variational(run, z_s)
    except ValueError as exc:
        failures.append(f"re-simulation: {exc}")
        floquet, step = None, None
    if step is not None:
        periodicity = float(np.abs(step.z_next - z_s).max() / max(np.abs(z_s).max(), 1.0))
        try:
            fd = floquet_finite_difference(run, step.z_flight_minus)
        except ValueError as exc:  # a perturbed step fails: the orbit is at the edge of its domain
            failures.append(f"finite-difference Poincare map: {exc}")
            fd = FloquetResult(np.array([np.nan]), float("nan"), complex("nan"), float("nan"), "failed")
        cot = cost_of_transport(run, step)["cost_of_transport"]
        report.update({
            "periodicity_error": periodicity, "t_ssp": step.t_ssp, "t_flight": step.t_flight,
            "step_length": step.step_length, "step_frequency": 1.0 / step.t_step, "cost_of_transport": cot,
            "cost_of_transport_file": gait.cost_of_transport,
            "floquet_variational": [[z.real, z.imag] for z in floquet.multipliers],
            "floquet_finite_difference": [[z.real, z.imag] for z in fd.multipliers],
            "max_abs_variational": floquet.max_abs, "max_abs_finite_difference": fd.max_abs,
        })
        lines += [
            f"gait {path}: {ground.kind} ground, {gait.speed} m/s",
            f"  periodicity error     {periodicity:.2e}  (tolerance {PERIODICITY_TOL:g})",
            f"  t_ssp / t_flight      {step.t_ssp:.4f} / {step.t_flight:.4f} s   (file {gait.t_ssp:.4f} / {gait.t_flight:.4f})",
            f"  step length           {step.step_length:.4f} m, frequency {1.0 / step.t_step:.3f} Hz",
            f"  cost of transport     {cot:.5f}   (file {gait.cost_of_transport:.5f})",
            f"  max |Lambda|          {floquet.max_abs:.6f} variational, {fd.max_abs:.6f} finite differences"
            + ("" if max_floquet is None else f"  (bound {max_floquet})"),
            "  multipliers           " + ", ".join(f"{z.real:+.4f}{z.imag:+.4f}j" for z in floquet.multipliers),
        ]
        energy = step_energy(run, step)
        report["energy"] = energy.to_dict()
        loss = ("impact" if ground.kind == "rigid" else "ground damping")
        lines.append(f"  energy per step       actuators +{energy.positive_actuator_J:.4f} / "
                     f"{energy.negative_actuator_J:.4f} J, {loss} {energy.dissipated_J:.4f} J, "
                     f"balance residual {energy.residual_J:.1e} J")
        if abs(energy.residual_J) > ENERGY_RTOL * energy.positive_actuator_J:
            failures.append(f"energy balance residual {energy.residual_J:.2e} J > {ENERGY_RTOL:g} of the positive work")
        if periodicity > PERIODICITY_TOL:
            failures.append(f"periodicity error {periodicity:.2e} > {PERIODICITY_TOL:g}")
        if abs(cot - gait.cost_of_transport) > COT_RTOL * max(abs(gait.cost_of_transport), 1e-12):
            failures.append(f"cost of transport {cot:.5f} differs from the file's {gait.cost_of_transport:.5f}")
        if np.isfinite(fd.max_abs) and abs(floquet.max_abs - fd.max_abs) > FLOQUET_AGREEMENT_TOL:  # (nan: reported above)
            failures.append(f"max |Lambda| variational {floquet.max_abs:.6f} and finite-difference {fd.max_abs:.6f} "
                            f"differ by more than {FLOQUET_AGREEMENT_TOL:g}")
        if max_floquet is not None and floquet.max_abs >= max_floquet:
            failures.append(f"max |Lambda| {floquet.max_abs:.8f} >= bound {max_floquet}")
    lines.append(f"  constraint margins (scaled; >= -{CONSTRAINT_TOL:g} holds, equalities show -|residual|):")
    for name, value in margins.items():
        flag = "" if value >= -CONSTRAINT_TOL else "   <-- violated"
        lines.append(f"    {name:<40} {value:+.3e}{flag}")
        if value < -CONSTRAINT_TOL:
            failures.append(f"constraint {name} violated by {-value:.2e}")
    physics = verify_gait_physics(gait, robot)
    physics_failures = physics.failures()
    lines.append("  trajectory physics (Pinocchio only): " + ("ok" if not physics_failures else "; ".join(physics_failures)))
    failures += [f"trajectory: {f}" for f in physics_failures]
    report.update({"margins": margins, "failures": failures, "passed": not failures})
    lines.append("PASSED" if not failures else f"FAILED ({len(failures)}): " + "; ".join(failures))
    report["lines"] = lines
    return report


def polish_gait(gait):
    """A gait file made again from its own optimized point: the decision vector read back from
    the file is polished at the file's tolerance (projected Newton on the constraints, the
    Floquet bound kept) and the orbit rebuilt as :func:`~hzd_pin.optimization.gait_from_solution`
    does now -- for files whose orbit re-solve drifted off the optimized point (files from before
    the guard of ``_file_violation``: on the bound |Lambda| = 1 they fail check by ~1e-4).  The
    solver record is kept, with ``polished_by`` added."""
    from . import __version__
    from .optimization import OptimizationResult, gait_from_solution

    problem = problem_of_gait(gait)
    x = decision_vector_from_gait(problem, gait)
    record = gait.solver
    result = OptimizationResult(True, "polished", x, float("nan"), float(record.get("constraint_violation", np.nan)),
                                int(record.get("iterations", 0)), int(record.get("evaluations", 0)),
                                float(record.get("wall_time_s", 0.0)), [])
    polished = gait_from_solution(problem, x, result)[0]
    return replace(polished, solver={**record, "polished_by": f"hzd-pin polish {__version__}"})


def check_loaded_gait(gait) -> dict:
    """:func:`check_gait` of an in-memory gait (written to a temporary file, as check reads files)."""
    import tempfile
    from pathlib import Path

    from .gait import save_gait

    with tempfile.TemporaryDirectory(prefix="hzd-pin-check-") as tmp:
        return check_gait(save_gait(gait, Path(tmp) / "gait.json"))


def checked_gait(gait) -> tuple[object, dict]:
    """``(gait, report)``: the check of a freshly built gait file, and when it fails, of the file
    :func:`polish_gait` makes from it -- the polished one is returned if it passes.  On the bound
    max|Lambda| = 1 the file builder's orbit re-solve can leave 1e-5 residuals (measured: a warm
    start 2.0 -> 2.1 m/s on peat, hybrid invariance 3.7e-5 and periodicity 6.8e-6 over
    tolerance; polished: passes, CoT equal to 1e-5)."""
    report = check_loaded_gait(gait)
    if report["passed"]:
        return gait, report
    try:
        polished = polish_gait(gait)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return gait, report
    second = check_loaded_gait(polished)
    return (polished, second) if second["passed"] else (gait, report)
