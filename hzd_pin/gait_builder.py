"""From a periodic step of the hybrid zero dynamics to a gait file (GAIT_FORMAT.md).

:func:`cost_of_transport` evaluates eq. (17) -- the positive mechanical work of the four
actuators over one step per weight and step length -- by composite Gauss-Legendre
quadrature of the joint powers on the integrators' dense output; :func:`build_gait`
assembles the :class:`~hzd_pin.gait.Gait` (trajectory sampled at >= 200 points per phase,
parameters that rebuild the controller, Floquet multipliers, solver record).
"""

from __future__ import annotations

import functools

import numpy as np

from . import __version__
from .floquet import FloquetResult
from .gait import Gait, Trajectory, robot_record
from .robot import GRAVITY
from .step import HybridRunner, StepResult, sample_step

__all__ = ["cost_of_transport", "phase_work", "signed_parts", "gauss_legendre_nodes", "build_gait", "gait_parameters", "Z_SSP_COORDINATES", "Z_FLIGHT_COORDINATES"]

QUADRATURE_PANELS = 200  # per phase; the positive part max(0, P) kinks where a power changes sign
QUADRATURE_ORDER = 5  # Gauss-Legendre points per panel
Z_SSP_COORDINATES = {
    "compliant": ["x_CM [m]", "z_CM [m]", "theta_HAT [rad]", "p_x = m xdot_CM [kg m/s]", "p_z = m zdot_CM [kg m/s]",
                  "sigma_CM [kg m^2/s]"],
    "rigid": ["xi = x_CM - x_foot [m]", "L_foot, angular momentum about the stance foot [kg m^2/s]"],
}
Z_FLIGHT_COORDINATES = ["x_CM [m]", "z_CM [m]", "theta_HAT [rad]", "xdot_CM [m/s]", "zdot_CM [m/s]",
                        "sigma_CM [kg m^2/s]"]


@functools.lru_cache(maxsize=8)
def _leggauss(points: int):
    """numpy's Gauss-Legendre nodes and weights on [-1, 1], once per order (1.5 % of a rigid
    Jacobian was numpy recomputing them for every segment)."""
    nodes, weights = np.polynomial.legendre.leggauss(points)
    nodes.flags.writeable = weights.flags.writeable = False
    return nodes, weights


@functools.lru_cache(maxsize=64)
def gauss_legendre_nodes(duration: float, panels: int = QUADRATURE_PANELS, points: int = QUADRATURE_ORDER):
    """Nodes and weights of composite Gauss-Legendre quadrature on ``[0, duration]``:
    ``panels`` equal panels of ``points`` nodes each; ``(times, weights)``, both flat and read-only
    (made once per duration: most of a Jacobian's columns share the base point's phase durations;
    it was ~2 % of a rigid Jacobian)."""
    nodes, weights = _leggauss(points)
    edges = np.linspace(0.0, duration, panels + 1)
    half = 0.5 * np.diff(edges)
    times = (0.5 * (edges[:-1] + edges[1:])[:, None] + half[:, None] * nodes).ravel()
    weights = (half[:, None] * weights).ravel()
    times.flags.writeable = weights.flags.writeable = False
    return times, weights


def phase_work(runner: HybridRunner, phase, sol, duration: float, panels: int = QUADRATURE_PANELS,
               points: int = QUADRATURE_ORDER, exact: bool = True) -> tuple[float, float]:
    """``(positive, negative)`` actuator work (J) of one phase: the joint powers ``u_i qdot_b,i``
    (paper signs) at the composite Gauss-Legendre nodes (``panels`` x ``points``) of the phase's
    dense solution ``sol``, positive and negative parts taken joint by joint (:func:`signed_parts`).  ``exact``: the
    postures from Pinocchio, else from the phase's Chebyshev table (equal to ~1e-13, faster)."""
    times, _ = gauss_legendre_nodes(duration, panels, points)
    P = phase.joint_powers(sol(times)[:phase.dim], exact=exact)  # one call each: the dense output, the posture
    return signed_parts(P, duration, panels, points)


# sub-intervals per panel in which signed_parts brackets the sign changes of a panel's polynomial
SIGN_SCAN = 16


@functools.lru_cache(maxsize=8)
def _panel_tables(points: int):
    """For :func:`signed_parts`: the matrix from the values at the ``points`` Gauss-Legendre nodes
    of [-1, 1] to the power coefficients of their interpolating polynomial, the scan grid, and the
    matrices from node values to the polynomial and to its antiderivative on that grid."""
    nodes, _ = _leggauss(points)
    to_coefficients = np.linalg.inv(np.vander(nodes, points, increasing=True))
    grid = np.linspace(-1.0, 1.0, SIGN_SCAN + 1)
    k = np.arange(points)
    values = (grid[:, None] ** k) @ to_coefficients
    antiderivative = (grid[:, None] ** (k + 1) / (k + 1)) @ to_coefficients
    for a in (to_coefficients, grid, values, antiderivative):
        a.flags.writeable = False
    return to_coefficients, grid, values, antiderivative


def signed_parts(P, duration: float, panels: int, points: int) -> tuple[float, float]:
    """``(int sum_i max(0, P_i) dt, int sum_i min(0, P_i) dt)`` over ``[0, duration]`` from the
    joint powers ``P`` (panels * points, joints) at the nodes of :func:`gauss_legendre_nodes`: the
    positive and negative work of eq. (17), joint by joint.

    Gauss-Legendre quadrature of ``max(0, P)`` itself loses its order at every sign change (the
    kink): on the bundled rigid gaits the optimizer's 10 x 4 nodes missed 1.0-1.7 % of the
    positive work.  Here each panel's powers are replaced by the polynomial through its nodes (its
    integral is the Gauss-Legendre sum: the net work is unchanged), whose sign changes are bracketed
    on a grid of SIGN_SCAN sub-intervals and found by Newton's method, and the positive and negative
    parts of that polynomial are integrated exactly (measured on the bundled gaits against 2000 x 5
    nodes: 10 x 4 within 2.2e-4 of the positive work, 200 x 5 within 3e-9).  Smooth in the node
    values where the roots are simple, as the optimizer's finite differences need."""
    to_coefficients, grid, on_grid, antiderivative = _panel_tables(points)
    nodal = np.asarray(P, float).reshape(panels, points, -1).transpose(0, 2, 1).reshape(-1, points)
    p = nodal @ on_grid.T  # (panel x joint, grid)
    F = nodal @ antiderivative.T
    pieces = np.abs(np.diff(F, axis=1))
    absolute = pieces.sum(axis=1)
    m, k = np.nonzero(p[:, :-1] * p[:, 1:] < 0.0)  # a sign change in that sub-interval
    if m.size:
        c = nodal[m] @ to_coefficients.T  # power coefficients, lowest first
        lo, hi = grid[k], grid[k + 1]
        r = lo - p[m, k] * (hi - lo) / (p[m, k + 1] - p[m, k])  # the secant's root, then Newton
        degree = points - 1
        for _ in range(4):
            value, slope = np.full_like(r, c[:, degree]), np.zeros_like(r)
            for j in range(degree - 1, -1, -1):  # Horner, with the derivative
                slope = slope * r + value
                value = value * r + c[:, j]
            r = np.clip(r - value / np.where(slope != 0.0, slope, 1.0), lo, hi)
        F_root = np.zeros_like(r)
        for j in range(degree, -1, -1):
            F_root = F_root * r + c[:, j] / (j + 1)
        F_root *= r
        np.add.at(absolute, m, np.abs(F_root - F[m, k]) + np.abs(F[m, k + 1] - F_root) - pieces[m, k])
    net = F[:, -1] - F[:, 0]
    half = 0.5 * duration / panels  # dt per unit of the panel's variable on [-1, 1]
    return float(0.5 * (absolute + net).sum() * half), float(0.5 * (net - absolute).sum() * half)


def cost_of_transport(runner: HybridRunner, step: StepResult) -> dict:
    """Eq. (17) and the work bookkeeping of one step.

    Returns ``{"cost_of_transport", "positive_work", "negative_work"}`` (dimensionless, J,
    J): positive work summed joint by joint (``sum_i int max(0, u_i qdot_i) dt``), so a
    joint that brakes while another drives is not netted out.
    """
    ssp = phase_work(runner, runner.ssp, step.sol_ssp, step.t_ssp)
    flight = phase_work(runner, runner.flight, step.sol_flight, step.t_flight)
    positive, negative = ssp[0] + flight[0], ssp[1] + flight[1]
    weight = runner.robot.mass * GRAVITY
    return {"cost_of_transport": positive / (weight * step.step_length),
            "positive_work": positive, "negative_work": negative}


def gait_parameters(runner: HybridRunner, step: StepResult) -> dict:
    """The ``parameters`` object: everything that rebuilds the controller and the orbit."""
    return {
        "bezier_degree": runner.vc_ssp.degree,
        "q_b": ["theta_H stance", "theta_H swing", "theta_K stance", "theta_K swing"],
        "phase_variable": "s = (x - xi[0]) / (xi[1] - xi[0]), x = CoM horizontal position relative to the "
                          "stance foot's touchdown point (m); alpha[:, 0] is q_b at s = 0, alpha[:, 6] at s = 1",
        "alpha_ssp": runner.vc_ssp.alpha.tolist(),
        "alpha_flight": runner.vc_flight.alpha.tolist(),
        "xi_ssp": [runner.vc_ssp.xi_start, runner.vc_ssp.xi_end],
        "xi_flight": [runner.vc_flight.xi_start, runner.vc_flight.xi_end],
        "z_ssp_plus": np.asarray(step.z_ssp_plus, float).tolist(),
        "z_ssp_coordinates": Z_SSP_COORDINATES[runner.kind],
        "z_flight_plus": np.asarray(step.z_flight_plus, float).tolist(),
        "z_flight_coordinates": Z_FLIGHT_COORDINATES,
    }


def build_gait(runner: HybridRunner, step: StepResult, speed: float, floquet: FloquetResult,
               solver: dict | None = None) -> Gait:
    """The gait file of a (periodic) step, with its energy balance (:mod:`hzd_pin.energy`)
    under the extra key ``energy``."""
    from .energy import step_energy  # energy builds on phase_work above

    robot = runner.robot
    samples = sample_step(runner, step)
    # tau in the file is about each URDF joint's own axis (GAIT_FORMAT.md / hzd_pin.gait)
    samples["tau"] = samples["tau"] * robot.qb_sign(1)
    work = cost_of_transport(runner, step)
    solver = dict(solver or {})
    solver.setdefault("package_version", __version__)
    return Gait(
        robot=robot_record(robot, stance_foot=runner.ssp.stance_foot),
        ground=runner.ground.to_dict(),
        speed=float(speed),
        step_length=float(step.step_length),
        t_ssp=float(step.t_ssp),
        t_flight=float(step.t_flight),
        cost_of_transport=work["cost_of_transport"],
        floquet={"multipliers": [[float(z.real), float(z.imag)] for z in floquet.multipliers],
                 "max_abs": float(floquet.max_abs), "method": floquet.method},
        parameters=gait_parameters(runner, step),
        solver=solver,
        trajectory=Trajectory(**samples),
        extra={"work": {"positive_J": work["positive_work"], "negative_J": work["negative_work"]},
               "energy": step_energy(runner, step, actuator_work=(work["positive_work"],
                                                                  work["negative_work"])).to_dict()},
    )
