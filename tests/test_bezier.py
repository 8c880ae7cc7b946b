"""Tests of hzd_pin.bezier: the s-derivatives of the Bernstein basis and of Bezier curves against
central finite differences."""

from math import perm

import numpy as np
import pytest

from hzd_pin import bezier

S_POINTS = np.array([-0.3, 0.0, 0.37, 1.0, 1.2])  # inside [0, 1], on its ends, and extrapolated
STEP = 1e-5  # ~ the optimum (3 * roundoff / truncation)^(1/3) of the bounds below at order 3


def derivative_bound(degree, j, s):
    """An upper bound of sum_k |d^j B_k / ds^j (s)| (hence of every entry): d^j B^M_k =
    M!/(M-j)! sum_i (-1)^(j-i) C(j, i) B^(M-j)_(k-i), and sum_i |B^n_i(s)| <= (|s| + |1-s|)^n."""
    if j > degree:
        return 0.0
    return perm(degree, j) * 2.0**j * (abs(s) + abs(1.0 - s)) ** (degree - j)


def fd_tolerance(degree, r, s, h=STEP, scale=1.0):
    """Error bound of the central difference of the (r-1)-th derivative (a polynomial): truncation
    h^2/6 |f'''| + h^4/120 |f^(5)| (the series ends: f is a polynomial) plus round-off
    16 eps |f| / h (each basis derivative is a short sum of products, a few ulps of the bound)."""
    trunc = h**2 / 6 * derivative_bound(degree, r + 2, s) + h**4 / 120 * derivative_bound(degree, r + 4, s)
    return scale * (trunc + 16 * np.finfo(float).eps * derivative_bound(degree, r - 1, s) / h)


@pytest.mark.parametrize("degree", [1, 3, bezier.DEGREE])
def test_bernstein_derivatives_match_fd(degree):
    """d^r B_k / ds^r (r = 1 .. degree + 1; zero beyond the degree) equals the central difference
    of d^(r-1) B_k / ds^(r-1), entrywise within the truncation + round-off bound fd_tolerance
    (<= 1.4e-9 x derivative_bound at degree 6, measured errors <= 0.37 x it; a wrong formula errs
    by O(derivative_bound))."""
    for r in range(1, degree + 2):
        for s in S_POINTS:
            D = bezier.bernstein_derivatives(s, degree, order=r)
            assert len(D) == r + 1 and D[r].shape == (degree + 1,)
            lower = lambda t: bezier.bernstein_derivatives(t, degree, order=r - 1)[r - 1]  # noqa: E731
            fd = (lower(s + STEP) - lower(s - STEP)) / (2 * STEP)
            np.testing.assert_allclose(D[r], fd, rtol=0, atol=fd_tolerance(degree, r, s))
        # the array path: the same rows as the scalar one
        D = bezier.bernstein_derivatives(S_POINTS, degree, order=r)[r]
        np.testing.assert_allclose(D, [bezier.bernstein_derivatives(s, degree, r)[r] for s in S_POINTS],
                                   rtol=1e-14, atol=1e-14 * derivative_bound(degree, r, 1.2))


def test_evaluate_derivatives_match_fd():
    """evaluate(alpha, s, order)[r] = b^(r)(s) of a curve with random coefficients, r = 1 .. 3,
    against central differences of b^(r-1) at all S_POINTS at once; |b^(j)| <= max|alpha|
    derivative_bound, so fd_tolerance scaled by max|alpha| bounds the FD error (measured <= 0.48 x
    it, truncation-dominated, deterministic)."""
    alpha = np.random.default_rng(5).normal(size=(4, bezier.DEGREE + 1))
    for r in range(1, 4):
        b = bezier.evaluate(alpha, S_POINTS, order=r)
        assert len(b) == r + 1 and b[r].shape == (S_POINTS.size, 4)
        fd = (bezier.evaluate(alpha, S_POINTS + STEP, r - 1)[r - 1]
              - bezier.evaluate(alpha, S_POINTS - STEP, r - 1)[r - 1]) / (2 * STEP)
        for i, s in enumerate(S_POINTS):
            tol = fd_tolerance(bezier.DEGREE, r, s, scale=np.abs(alpha).max())
            np.testing.assert_allclose(b[r][i], fd[i], rtol=0, atol=tol)
    # the ends: b'(0) = M (alpha_1 - alpha_0), b'(1) = M (alpha_M - alpha_(M-1)) (module docstring)
    M = bezier.DEGREE
    np.testing.assert_allclose(bezier.evaluate(alpha, 0.0, 1)[1], M * (alpha[:, 1] - alpha[:, 0]), atol=1e-12)
    np.testing.assert_allclose(bezier.evaluate(alpha, 1.0, 1)[1], M * (alpha[:, M] - alpha[:, M - 1]), atol=1e-12)
