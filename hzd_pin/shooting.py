"""Multiple shooting of one running step (paper Sect. 5.2.1, eqs. 18-20).

The decision vector (eq. 18) is ``x_opt = [alpha_s, alpha_f, z_s+, z_f+, t_s, t_f]``:
Bézier coefficients of both phases (4 x 7 each, row-major), the initial zero-dynamics state
of each phase (6-D, or 2-D for the rigid SSP) and the phase durations (s).  Each phase is
integrated from its own initial state for its own duration -- no event location -- and the
transitions become equality constraints:

* ``g1`` -- continuity through take-off, ``Delta_TO(Phi_s(z_s+, t_s)) - z_f+``, and through
  landing, ``Delta_LD(Phi_f(z_f+, t_f)) - z_s+`` (periodicity);
* ``g2`` -- average speed, ``v - l_step / (t_s + t_f)`` (eq. 19);
* ``g3`` -- the take-off guard at the end of the SSP, ``F_1z- = 0`` (eq. 20a; on compliant
  ground with the exponential law: the penetration);
* ``g4`` -- the landing guard at the end of the flight, ``z_2- = 0`` (eq. 20b).

The phase normalisation follows from the decision variables, so that ``s`` runs from 0 to
1 over each phase of the nominal orbit: ``xi_s = (x(z_s+), x(z_f+))`` and ``xi_f = (x(z_f+),
x(z_f+) + xdot t_f)`` (the flight CoM is ballistic, so its landing position is exact).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .step import HybridRunner, StepOptions
from .virtual_constraints import N_OUTPUTS

__all__ = ["ShootingLayout", "ShootingProblem", "ShootingPoint", "N_ALPHA"]

N_ALPHA = N_OUTPUTS * 7  # coefficients per phase


@dataclass(frozen=True)
class ShootingLayout:
    """Slices of the decision vector for a stance state of dimension ``n_ssp``."""

    n_ssp: int

    @property
    def size(self) -> int:
        return 2 * N_ALPHA + self.n_ssp + 6 + 2

    @property
    def alpha_ssp(self) -> slice:
        return slice(0, N_ALPHA)

    @property
    def alpha_flight(self) -> slice:
        return slice(N_ALPHA, 2 * N_ALPHA)

    @property
    def z_ssp(self) -> slice:
        return slice(2 * N_ALPHA, 2 * N_ALPHA + self.n_ssp)

    @property
    def z_flight(self) -> slice:
        start = 2 * N_ALPHA + self.n_ssp
        return slice(start, start + 6)

    @property
    def t_ssp(self) -> int:
        return self.size - 2

    @property
    def t_flight(self) -> int:
        return self.size - 1

    def pack(self, alpha_ssp, alpha_flight, z_ssp, z_flight, t_ssp, t_flight) -> np.ndarray:
        return np.concatenate([np.ravel(alpha_ssp), np.ravel(alpha_flight), np.ravel(z_ssp),
                               np.ravel(z_flight), [t_ssp, t_flight]]).astype(float)


@dataclass
class ShootingPoint:
    """Everything one evaluation of the decision vector produced."""

    x: np.ndarray
    runner: HybridRunner
    sol_ssp: object
    sol_flight: object
    z_ssp_minus: np.ndarray
    z_flight_minus: np.ndarray
    step_length: float
    constraints: dict  # name -> residual array
    success: bool
    message: str


class ShootingProblem:
    """The shooting residuals of one step for a robot, ground and target speed.

    Parameters
    ----------
    robot : FiveLinkRobot
    ground : CompliantGround | RigidGround
    speed : float
        Target average speed v, m/s (g2).
    options : StepOptions
        Integrator settings of both phases.
    """

    def __init__(self, robot, ground, speed: float, options: StepOptions = StepOptions()):
        self.robot = robot
        self.ground = ground
        self.speed = float(speed)
        self.options = options
        self.layout = ShootingLayout(2 if ground.kind == "rigid" else 6)

    def normalisation(self, x):
        """``(xi_ssp, xi_flight)`` implied by the decision vector (see module docstring)."""
        L = self.layout
        z_s, z_f = x[L.z_ssp], x[L.z_flight]
        x_to = z_f[0]
        return (float(z_s[0]), float(x_to)), (float(x_to), float(x_to + z_f[3] * x[L.t_flight]))

    def runner(self, x) -> HybridRunner:
        L = self.layout
        xi_s, xi_f = self.normalisation(x)
        return HybridRunner(self.robot, x[L.alpha_ssp].reshape(4, 7), x[L.alpha_flight].reshape(4, 7),
                            xi_s, xi_f, self.ground, self.options)

    def evaluate(self, x) -> ShootingPoint:
        """Integrate both phases for their durations; residuals of g1..g4."""
        x = np.asarray(x, dtype=float)
        L = self.layout
        z_s, z_f = x[L.z_ssp], x[L.z_flight]
        t_s, t_f = x[L.t_ssp], x[L.t_flight]
        try:
            run = self.runner(x)
        except ValueError as exc:
            return ShootingPoint(x, None, None, None, None, None, np.nan, {}, False, str(exc))
        opts = self.options
        try:
            sol_s = run.integrate_phase(run.ssp, z_s, t_s, opts.ssp_method, False)
            sol_f = run.integrate_phase(run.flight, z_f, t_f, opts.flight_method, False)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            return ShootingPoint(x, run, None, None, None, None, np.nan, {}, False, f"integration failed: {exc}")
        if sol_s.status != 0 or sol_f.status != 0:
            return ShootingPoint(x, run, sol_s, sol_f, None, None, np.nan, {}, False,
                                 f"integration failed: {sol_s.message if sol_s.status else sol_f.message}")
        zs_end, zf_end = sol_s.y[:, -1], sol_f.y[:, -1]
        z_next, step_length = run.landing_map(zf_end)
        constraints = {
            "g1_takeoff": run.takeoff_map(zs_end) - z_f,
            "g1_landing": z_next - z_s,
            "g2_speed": np.array([self.speed - step_length / (t_s + t_f)]),
            "g3_takeoff_force": np.array([run.ssp.takeoff_guard(zs_end)]),
            "g4_landing_height": np.array([run.flight.landing_guard(zf_end)]),
        }
        return ShootingPoint(x, run, sol_s, sol_f, zs_end, zf_end, step_length, constraints, True, "ok")
