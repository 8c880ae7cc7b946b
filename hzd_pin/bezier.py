"""Bézier polynomials of the virtual constraints (Westervelt et al. [53], Sect. 6.2).

A Bézier polynomial of degree M with coefficient matrix ``alpha`` (n x (M+1)) is

    b(s) = sum_{k=0}^{M} alpha[:, k] * C(M, k) * s**k * (1 - s)**(M - k),

for the normalised phase ``s`` (0 at the start of a phase, 1 at its end).  Its properties
that make it the standard HZD parametrisation:

* ``b(0) = alpha[:, 0]`` and ``b(1) = alpha[:, M]`` -- the first and last columns ARE the
  joint angles at the phase boundaries;
* ``b'(0) = M (alpha[:, 1] - alpha[:, 0])`` and ``b'(1) = M (alpha[:, M] - alpha[:, M-1])``
  -- the second and second-to-last columns set the boundary slopes (per unit ``s``);
* ``b`` is linear in ``alpha``: ``d b / d alpha[:, k]`` is the k-th Bernstein basis value.

Outside [0, 1] the polynomial extrapolates (used for perturbed states that reach the
guard early or late); nothing is clipped.
"""

from __future__ import annotations

from math import comb

import numpy as np

__all__ = ["bernstein", "bernstein_derivatives", "evaluate", "DEGREE"]

DEGREE = 6  # sixth-order polynomials, as the paper (Sect. 4.1)


def bernstein(s, degree: int = DEGREE) -> np.ndarray:
    """Bernstein basis B_k(s), k = 0..degree; shape (degree+1,) or (len(s), degree+1)."""
    return bernstein_derivatives(s, degree, order=0)[0]


def bernstein_derivatives(s, degree: int = DEGREE, order: int = 2):
    """The basis and its first ``order`` derivatives with respect to ``s``.

    Returns a list ``[B, dB/ds, d2B/ds2, ...]`` of ``order + 1`` arrays, each of shape
    ``(degree+1,)`` for scalar ``s`` or ``(len(s), degree+1)`` for an array.
    """
    s = np.asarray(s, dtype=float)
    scalar = s.ndim == 0
    s = np.atleast_1d(s)
    out = []
    for r in range(order + 1):
        if r > degree:
            out.append(np.zeros((s.size, degree + 1)))
            continue
        # d^r/ds^r of the degree-M basis = M!/(M-r)! * sum_j (-1)^(r-j) C(r, j) B^{M-r}_{k-j}
        n = degree - r
        low = _basis(s, n)  # (len(s), n+1)
        D = np.zeros((s.size, degree + 1))
        for j in range(r + 1):
            D[:, j:j + n + 1] += (-1) ** (r - j) * comb(r, j) * low
        D *= _falling(degree, r)
        out.append(D)
    return [o[0] for o in out] if scalar else out


def _basis(s: np.ndarray, n: int) -> np.ndarray:
    k = np.arange(n + 1)
    binom = np.array([comb(n, i) for i in k], dtype=float)
    return binom * s[:, None] ** k * (1.0 - s[:, None]) ** (n - k)


def _falling(m: int, r: int) -> float:
    out = 1.0
    for i in range(r):
        out *= m - i
    return out


def evaluate(alpha, s, order: int = 2):
    """``[b(s), b'(s), b''(s)]`` (up to ``order``) for coefficients ``alpha`` (n, M+1).

    Each returned array has shape (n,) for scalar ``s`` or (len(s), n) for an array.
    """
    alpha = np.asarray(alpha, dtype=float)
    bases = bernstein_derivatives(s, alpha.shape[1] - 1, order)
    return [B @ alpha.T for B in bases]


def monomial_matrix(degree: int = DEGREE) -> np.ndarray:
    """P with ``bernstein(s) = P @ [1, s, ..., s**degree]``: Bernstein -> power basis."""
    P = np.zeros((degree + 1, degree + 1))
    for k in range(degree + 1):
        for j in range(k, degree + 1):
            # C(M,k) s^k (1-s)^(M-k) = sum_j C(M,k) C(M-k, j-k) (-1)^(j-k) s^j
            P[k, j] = comb(degree, k) * comb(degree - k, j - k) * (-1) ** (j - k)
    return P
