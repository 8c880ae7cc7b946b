"""Chebyshev series summed at many points, compiled (numba): the inner loop of the posture tables
(:class:`hzd_pin.posture.PostureTable`) and the closed-form arcs (:class:`hzd_pin.zero_dynamics.PinnedArc`,
:class:`~hzd_pin.zero_dynamics.FlightArc`).

A series ``sum_k c_k T_k(u)`` on ``[-1, 1]`` is summed with the three-term recurrence
``T_k = 2 u T_{k-1} - T_{k-2}`` (stable on [-1, 1]: every T_k is bounded by 1).  Written in numpy as
``C @ cos(outer(k, arccos(u)))`` it cost ~90 us for the optimizer's typical call (10 fields, 49
coefficients, 121 points), most of it the cosines of the (49, 121) basis; the recurrence, vectorised
across the points, ~10 us.  The two forms differ at round-off (~1e-15).

:func:`series_at` sums at many points (arrays), :func:`series_point` at one (the compiled stance
field of :mod:`hzd_pin.stance_field` calls it inside its kernel); both add the terms in the same
order, so a point gets the same bits from either.  Points outside [-1, 1] are clipped to it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["series_at", "series_point"]


@njit(cache=True)
def _series_into(C, u, out):
    """``out[r, j] = sum_k C[r, k] T_k(u_j)``: C (R, K), u (N,), out (R, N)."""
    R, K = C.shape
    N = u.shape[0]
    x = np.empty(N)
    for j in range(N):
        x[j] = min(max(u[j], -1.0), 1.0)
    t0, t1 = np.ones(N), x.copy()
    for r in range(R):
        c0 = C[r, 0]
        c1 = C[r, 1] if K > 1 else 0.0
        for j in range(N):
            out[r, j] = c0 + c1 * x[j]
    for k in range(2, K):
        for j in range(N):
            t = 2.0 * x[j] * t1[j] - t0[j]
            t0[j] = t1[j]
            t1[j] = t
        for r in range(R):
            c = C[r, k]
            for j in range(N):
                out[r, j] += c * t1[j]


def series_at(C, u) -> np.ndarray:
    """The series of the rows of ``C`` (R, K) at the points ``u`` (N,) of [-1, 1], (R, N)."""
    u = np.ascontiguousarray(u, dtype=float).ravel()
    out = np.empty((C.shape[0], u.size))
    _series_into(C, u, out)
    return out


@njit(cache=True)
def series_point(C, u, T):
    """The series of the rows of ``C`` (R, K) at one point ``u`` of [-1, 1] into ``T`` (R,): the same
    sums, in the same order, as :func:`series_at`."""
    x = min(max(u, -1.0), 1.0)
    R, K = C.shape
    for r in range(R):
        T[r] = C[r, 0] + (C[r, 1] * x if K > 1 else 0.0)
    t0, t1 = 1.0, x
    for k in range(2, K):
        t0, t1 = t1, 2.0 * x * t1 - t0
        for r in range(R):
            T[r] += C[r, k] * t1
