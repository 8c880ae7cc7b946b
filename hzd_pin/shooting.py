"""Multiple shooting of one running step (paper Sect. 5.2.1, eqs. 18-20): the decision vector.

The residuals themselves are assembled by :class:`hzd_pin.optimization.GaitProblem`.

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

from .virtual_constraints import N_OUTPUTS

__all__ = ["ShootingLayout", "N_ALPHA"]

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
