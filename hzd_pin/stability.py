"""Orbital stability of a running gait: monodromy (eq. 15) and Floquet multipliers (eq. 16).

Two independent routes to the nontrivial multipliers of a periodic orbit of the hybrid
zero dynamics:

* :func:`floquet_variational` -- the paper's method: the fundamental matrices of both
  phases from the variational equations and the saltation matrices of take-off and
  landing, composed on the landing surface,
  ``M_Run = dPhi_f C_TO dPhi_s C_LD`` (eq. 15), then projected onto the orthogonal
  complement of the flow ``f_f(z_f-)`` (eq. 16).
* :func:`floquet_finite_difference` -- the validation of the paper (Sect. 4.3): central
  differences of the Poincaré map on the landing surface.  The surface is parametrised by
  ``y = [x, theta, xdot, zdot, sigma]`` (the CoM height follows from the guard: the swing
  foot on the ground), so the Jacobian is 5 x 5 and its eigenvalues ARE the nontrivial
  multipliers -- no projection involved.
"""

from __future__ import annotations

import math

import numpy as np

from scipy.optimize import root

from .floquet import FloquetResult, finite_difference_jacobian, floquet_multipliers, monodromy_from_pieces
from .posture import SWING_TERMS
from .step import HybridRunner, StepResult

__all__ = ["monodromy", "floquet_variational", "landing_surface_point", "poincare_map",
           "floquet_finite_difference", "periodic_orbit", "FD_STEP_FACTOR"]

FD_STEP_FACTOR = 0.05  # relative FD step = 0.05 rtol^(1/3): central differences balance h^2 against rtol/h


def monodromy(runner: HybridRunner, step: StepResult):
    """``(M_Run, flow)`` on the landing surface from a variational step (eq. 15).

    ``step`` must come from ``runner.step(z, variational=True)``.  The landing saltation
    matrix is evaluated at this step's own landing state, which on a periodic orbit is the
    state the step started from.
    """
    if not step.success or step.phi_ssp is None:
        raise ValueError("monodromy needs a successful variational step (runner.step(z, variational=True))")
    M = monodromy_from_pieces([step.salt_landing, step.phi_ssp, step.salt_takeoff, step.phi_flight])
    return M, runner.flight(0.0, step.z_flight_minus)


def floquet_variational(runner: HybridRunner, z_ssp_plus) -> tuple[FloquetResult, StepResult]:
    """Nontrivial Floquet multipliers by eqs. (15)-(16) from one variational step."""
    step = runner.step(z_ssp_plus, variational=True)
    if not step.success:
        raise ValueError(f"step failed: {step.message}")
    M, flow = monodromy(runner, step)
    return floquet_multipliers(M, flow), step


def landing_surface_point(runner: HybridRunner, y) -> np.ndarray:
    """z_f- on the landing surface from ``y = [x, theta, xdot, zdot, sigma]``."""
    x, theta, xd, zd, sigma = np.asarray(y, dtype=float).tolist()
    rx, rz = runner.flight.posture.terms(runner.vc_flight.phase(x), SWING_TERMS)
    zc = math.sin(theta) * rx - math.cos(theta) * rz  # swing foot at z = 0
    return np.array([x, zc, theta, xd, zd, sigma])


def poincare_map(runner: HybridRunner, y) -> np.ndarray:
    """P(y): landing surface -> landing surface, one full step (landing map first)."""
    z_s, _ = runner.landing_map(landing_surface_point(runner, y))
    step = runner.step(z_s)
    if not step.success:
        raise ValueError(f"step failed: {step.message}")
    return step.z_flight_minus[[0, 2, 3, 4, 5]]


def floquet_finite_difference(runner: HybridRunner, z_flight_minus, step: float | None = None) -> FloquetResult:
    """Nontrivial multipliers from the central-difference Jacobian of :func:`poincare_map`.

    ``step`` is relative per coordinate; by default ``FD_STEP_FACTOR * rtol**(1/3)`` of the
    runner's integrator tolerance (measured best on the bundled orbits).
    """
    if step is None:
        step = FD_STEP_FACTOR * runner.options.rtol ** (1.0 / 3.0)
    z = np.asarray(z_flight_minus, dtype=float)
    if z.shape != (6,):
        raise ValueError(f"z_flight_minus must be the flight state at landing, 6 values "
                         f"[x, z, theta, xdot, zdot, sigma] (hzd_pin.zero_dynamics.Flight), got shape {z.shape}")
    y = z[[0, 2, 3, 4, 5]]
    J = finite_difference_jacobian(lambda yy: poincare_map(runner, yy), y, step=step)
    lam = np.linalg.eigvals(J)
    lam = lam[np.argsort(-np.abs(lam), kind="stable")]
    residual = float(np.linalg.norm(poincare_map(runner, y) - y) / max(np.linalg.norm(y), 1.0))
    return FloquetResult(multipliers=lam, max_abs=float(np.abs(lam).max()), trivial=complex("nan"),
                         flow_residual=residual, method="finite-difference Poincare map (landing surface)")


# typical sizes of the stance coordinates, to scale the fixed-point residual
STATE_SCALES = {6: np.array([0.01, 0.01, 0.01, 1.0, 1.0, 0.1]), 2: np.array([0.01, 1.0])}
FIXED_POINT_XTOL = 1e-13
FIXED_POINT_ACCEPT = 1e-8  # relative |P(z) - z| below which the orbit counts as periodic


def periodic_orbit(runner: HybridRunner, z0):
    """The limit cycle of a fixed controller: ``z_s+`` with ``P(z) = z`` for the step map P.

    Powell's hybrid method (scipy ``root``) on the scaled residual ``(P(z) - z) / scale``;
    a failed step counts as a large residual.  Returns ``(z_star, step, residual)`` where
    ``residual = max |P(z) - z|`` (unscaled) and ``step`` is the step from ``z_star``.
    """
    scale = STATE_SCALES[runner.ssp.dim]

    def F(z):
        res = runner.step(z)
        return (res.z_next - z) / scale if res.success else np.full(len(z), 1e3)

    sol = root(F, np.asarray(z0, float), method="hybr", options={"xtol": FIXED_POINT_XTOL})
    step = runner.step(sol.x)
    if not step.success:
        raise ValueError(f"no periodic orbit found: the step from the last iterate fails ({step.message})")
    residual = float(np.abs(step.z_next - sol.x).max())
    if residual > FIXED_POINT_ACCEPT * max(1.0, float(np.abs(sol.x).max())):
        raise ValueError(f"no periodic orbit found: |P(z) - z| = {residual:.2e} at the last iterate ({sol.message})")
    return sol.x, step, residual
