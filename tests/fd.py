"""Shared finite-difference checks of analytic Jacobians (the Crocoddyl/Aligator habit)."""

import numpy as np

FD_STEP = 1e-6  # central differences: truncation ~ step^2, round-off ~ eps/step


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


def assert_jacobian(f, x, J_analytic, rtol: float = 1e-6, atol: float = 1e-7, step: float = FD_STEP):
    """Assert that ``J_analytic`` equals the central-difference Jacobian of ``f`` at ``x``.

    The error is measured against the Jacobian's own scale so that a large entry does not
    hide a wrong small one: |J - J_fd| <= atol + rtol * max|J_fd|, entrywise.
    """
    J_fd = numerical_jacobian(f, x, step)
    J_analytic = np.asarray(J_analytic, dtype=float).reshape(J_fd.shape)
    scale = max(np.abs(J_fd).max(), 1.0)
    err = np.abs(J_analytic - J_fd).max()
    assert err <= atol + rtol * scale, f"Jacobian mismatch: max |J - J_fd| = {err:.3e} (scale {scale:.3e})"
    return err
