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

from .floquet import FloquetResult, finite_difference_jacobian, floquet_multipliers, monodromy_from_pieces
from .posture import SWING_TERMS
from .step import HybridRunner, StepResult

__all__ = ["monodromy", "floquet_variational", "landing_surface_point", "poincare_map",
           "floquet_finite_difference", "FD_POINCARE_STEP"]

FD_POINCARE_STEP = 1e-5  # relative; ~ (integration error 1e-8 x 1e-2 margin)^(1/3) for central differences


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


def floquet_finite_difference(runner: HybridRunner, z_flight_minus, step: float = FD_POINCARE_STEP) -> FloquetResult:
    """Nontrivial multipliers from the central-difference Jacobian of :func:`poincare_map`."""
    y = np.asarray(z_flight_minus, dtype=float)[[0, 2, 3, 4, 5]]
    J = finite_difference_jacobian(lambda yy: poincare_map(runner, yy), y, step=step)
    lam = np.linalg.eigvals(J)
    lam = lam[np.argsort(-np.abs(lam), kind="stable")]
    residual = float(np.linalg.norm(poincare_map(runner, y) - y) / max(np.linalg.norm(y), 1.0))
    return FloquetResult(multipliers=lam, max_abs=float(np.abs(lam).max()), trivial=complex("nan"),
                         flow_residual=residual, method="finite-difference Poincare map (landing surface)")
