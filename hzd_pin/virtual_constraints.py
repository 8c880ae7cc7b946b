"""Virtual constraints y = q_b - q_r(x_CM, alpha) of one phase (eq. 11a/11b).

The reference q_r is a sixth-order Bézier polynomial (:mod:`hzd_pin.bezier`) of the
normalised phase

    s = (x - xi_start) / (xi_end - xi_start),

where ``x`` is the CoM's horizontal position **measured from the stance foot's touchdown
point** (the foot that is or was last in contact), and ``xi_start``/``xi_end`` are fixed
constants of the controller: on the nominal orbit, the values of that ``x`` at the start
and at the end of the phase.  Because the phase variable is a function of the state only
(not of time, nor of where the nominal orbit happens to be), the controller -- and so the
step map -- is defined for perturbed states too: a perturbed step simply reaches its
guard at some ``s`` != 1 (the polynomial extrapolates).

Coefficient semantics (``alpha`` is 4 x 7, rows in the paper's q_b order
``[theta_H(stance), theta_H(swing), theta_K(stance), theta_K(swing)]``, rad):

* ``alpha[:, 0]`` -- joint angles at ``s = 0``: the start of the phase (SSP: touchdown;
  flight: take-off);
* ``alpha[:, 6]`` -- joint angles at ``s = 1``: the end of the phase (SSP: take-off;
  flight: landing);
* ``6 (alpha[:, 1] - alpha[:, 0])`` and ``6 (alpha[:, 6] - alpha[:, 5])`` -- the slopes
  dq_b/ds at those boundaries (divide by ``xi_end - xi_start`` for dq_b/dx).

Legs are labelled by role, not by name: during a step, "stance" is the leg that touched
down at its start.  The landing map relabels (eq. 10).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import bezier

__all__ = ["VirtualConstraint", "N_OUTPUTS"]

N_OUTPUTS = 4  # the four actuated joints
MIN_PHASE_SPAN = 1e-6  # m; |xi_end - xi_start| below this cannot normalise a phase


def _power_tables(max_degree: int = 12):
    """Exponents and factors of the power basis and its derivatives, per degree."""
    e, e1, e2, d1, d2 = {}, {}, {}, {}, {}
    for M in range(1, max_degree + 1):
        k = np.arange(M + 1, dtype=float)
        e[M] = k
        e1[M], d1[M] = np.maximum(k - 1.0, 0.0), k
        e2[M], d2[M] = np.maximum(k - 2.0, 0.0), k * (k - 1.0)
    return e, e1, e2, d1, d2


_EXPONENTS, _EXPONENTS_D1, _EXPONENTS_D2, _D1, _D2 = _power_tables()


@dataclass(frozen=True)
class VirtualConstraint:
    """q_r(x) for one phase: Bézier coefficients and the phase normalisation.

    Parameters
    ----------
    alpha : array_like, (4, M+1)
        Bézier coefficients, rad (see the module docstring).
    xi_start, xi_end : float
        CoM horizontal positions (m, relative to the stance touchdown point) where the
        phase variable is 0 and 1.
    """

    alpha: np.ndarray
    xi_start: float
    xi_end: float
    _power: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        alpha = np.array(self.alpha, dtype=float)
        if alpha.ndim != 2 or alpha.shape[0] != N_OUTPUTS or alpha.shape[1] < 2:
            raise ValueError(f"alpha must be {N_OUTPUTS} x (degree+1), got shape {alpha.shape}")
        if not np.all(np.isfinite(alpha)):
            raise ValueError("alpha has non-finite entries")
        if abs(self.xi_end - self.xi_start) < MIN_PHASE_SPAN:
            raise ValueError(f"phase span xi_end - xi_start = {self.xi_end - self.xi_start:g} m is too small")
        alpha.setflags(write=False)
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "xi_start", float(self.xi_start))
        object.__setattr__(self, "xi_end", float(self.xi_end))
        power = alpha @ bezier.monomial_matrix(alpha.shape[1] - 1)  # (4, M+1) power-basis coefficients
        object.__setattr__(self, "_power", power)

    @property
    def power_coefficients(self) -> np.ndarray:
        """C (4, M+1) with ``q_r(s) = C @ [1, s, ..., s^M]`` (read-only view)."""
        return self._power

    @property
    def degree(self) -> int:
        return self.alpha.shape[1] - 1

    @property
    def span(self) -> float:
        """xi_end - xi_start, m."""
        return self.xi_end - self.xi_start

    def phase(self, x: float) -> float:
        """Normalised phase s(x)."""
        return (x - self.xi_start) / self.span

    def reference_s(self, s: float):
        """``(q_r, dq_r/ds, d2q_r/ds2)`` at phase ``s``; each (4,), rad per unit s^k."""
        M = self.degree
        powers = np.power(s, _EXPONENTS[M])  # [1, s, ..., s^M]
        d1 = _D1[M] * np.power(s, _EXPONENTS_D1[M])
        d2 = _D2[M] * np.power(s, _EXPONENTS_D2[M])
        C = self._power
        return C @ powers, C @ d1, C @ d2

    def positions(self, x) -> np.ndarray:
        """``q_r`` at many CoM positions ``x`` (N,) at once, (4, N), rad."""
        s = self.phase(np.asarray(x, dtype=float))
        return self._power @ np.power(s[None, :], _EXPONENTS[self.degree][:, None])

    def reference(self, x: float):
        """``(q_r, dq_r/dx, d2q_r/dx2)`` at CoM position ``x`` (m); rad, rad/m, rad/m^2."""
        q, dq, ddq = self.reference_s(self.phase(x))
        return q, dq / self.span, ddq / self.span**2

    def output(self, q_b, x: float) -> np.ndarray:
        """y = q_b - q_r(x) (eq. 11), (4,)."""
        return np.asarray(q_b, float) - self.reference(x)[0]

    def reference_alpha_jacobian(self, x: float) -> np.ndarray:
        """d q_r / d alpha.ravel() at ``x``: (4, 4 (M+1)), row-major ravel of alpha."""
        B = bezier.bernstein(self.phase(x), self.degree)
        return np.kron(np.eye(N_OUTPUTS), B)
