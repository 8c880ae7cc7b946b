"""Shared finite-difference checks of analytic Jacobians (the Crocoddyl/Aligator habit)."""

import numpy as np

FD_STEP = 1e-6  # central differences: truncation ~ step^2, round-off ~ eps/step
SCALE_FLOOR = 1.0  # a row whose entries are all below this is held to atol + rtol * SCALE_FLOOR


def numerical_jacobian(f, x, step: float = FD_STEP) -> np.ndarray:
    """Central-difference Jacobian of ``f`` at ``x``: (len(f(x)), len(x))."""
    x = np.asarray(x, dtype=float)
    f0 = np.atleast_1d(np.asarray(f(x), dtype=float))
    J = np.empty((f0.size, x.size))
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = step
        J[:, i] = (np.atleast_1d(f(x + dx)) - np.atleast_1d(f(x - dx))).ravel() / (2 * step)
    return J


def assert_jacobian(f, x, J_analytic, rtol: float = 1e-6, atol: float = 1e-7, step: float = FD_STEP,
                    floor: float = SCALE_FLOOR):
    """Assert that ``J_analytic`` equals the central-difference Jacobian of ``f`` at ``x``.

    The error is measured against each row's own scale, so that a large entry elsewhere in
    the Jacobian (another output, e.g. a force row next to a velocity row) does not hide a
    wrong small one::

        |J - J_fd|_ij <= atol + rtol * max(max_k |J_fd_ik|, floor)   for every i, j.

    The floor keeps a row of (near-)zero entries from demanding an absolute accuracy below
    the finite differences' round-off.  Returns the largest entrywise error.
    """
    J_fd = numerical_jacobian(f, x, step)
    J_analytic = np.asarray(J_analytic, dtype=float).reshape(J_fd.shape)
    row_scale = np.maximum(np.abs(J_fd).max(axis=1), floor)
    err = np.abs(J_analytic - J_fd)
    excess = err - (atol + rtol * row_scale[:, None])
    i, j = np.unravel_index(np.argmax(excess), err.shape)
    assert excess[i, j] <= 0.0, (f"Jacobian mismatch at [{i}, {j}]: |J - J_fd| = {err[i, j]:.3e} > "
                                 f"{atol:g} + {rtol:g} * {row_scale[i]:.3e} (row scale); "
                                 f"J = {J_analytic[i, j]:.12g}, J_fd = {J_fd[i, j]:.12g}")
    return err.max()
