"""The compiled Chebyshev sums (hzd_pin.chebyshev) against numpy's chebval."""

import numpy as np
import pytest
from numpy.polynomial import chebyshev

from hzd_pin.chebyshev import series_at, series_point


@pytest.mark.parametrize("K", [1, 2, 3, 49])
def test_series_are_numpys_chebval(K):
    """Rows of decaying coefficients at points inside [-1, 1] (the ends included): the recurrence's
    sums equal chebval's (Clenshaw) to round-off; outside [-1, 1] the points are clipped to its ends."""
    rng = np.random.default_rng(K)
    C = rng.standard_normal((5, K)) / (1.0 + np.arange(K)) ** 2
    u = np.concatenate([[-1.0, 1.0, 0.0], rng.uniform(-1.0, 1.0, 60)])
    reference = chebyshev.chebval(u, C.T)  # (5, N): one row per series
    values = series_at(C, u)
    assert values.shape == (5, u.size)
    assert np.max(np.abs(values - reference)) <= 1e-14 * np.abs(C).sum()
    outside = np.array([-1.5, 1.0 + 1e-9, 3.0])
    assert np.array_equal(series_at(C, outside), series_at(C, np.clip(outside, -1.0, 1.0)))
    assert not np.allclose(chebyshev.chebval(outside, C.T), series_at(C, outside)) or K == 1


def test_one_point_is_the_same_sum_as_many():
    """series_point adds the same terms in the same order as series_at: the same bits (the compiled
    stance field uses one, the posture tables' array paths the other)."""
    rng = np.random.default_rng(7)
    C = rng.standard_normal((10, 33))
    u = rng.uniform(-1.0, 1.0, 25)
    many = series_at(C, u)
    for j, x in enumerate(u):
        T = np.empty(10)
        series_point(C, x, T)
        assert np.array_equal(T, many[:, j])


def test_row_selections_and_layouts():
    """A slice of rows, a non-contiguous view and a 0-d point give the values of the plain call."""
    rng = np.random.default_rng(3)
    C = rng.standard_normal((6, 20))
    u = rng.uniform(-1.0, 1.0, 9)
    full = series_at(C, u)
    assert np.array_equal(series_at(C[2:4], u), full[2:4])
    assert np.array_equal(series_at(C[::2], u), full[::2])
    assert np.array_equal(series_at(C, u[3]), full[:, 3:4])
