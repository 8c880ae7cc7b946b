"""Orbital stability of hybrid periodic orbits: saltation, monodromy, Floquet multipliers.

Robot-independent tools for Sect. 4.3 of the paper.  Everything here is a pure function
of numpy arrays; the robot-specific parts (vector fields, their fundamental matrices,
guards and resets) are computed upstream and passed in.

The pieces
----------
* :func:`saltation_matrix` -- the linearisation of a transition "reach the guard
  ``g(z-) = 0``, then reset ``z+ = Delta(z-)``" including the change of the crossing
  time (Mueller 1995, Leine & Nijmeijer 2004; reference [58, eq. (2)] of the paper).
* :func:`monodromy_from_pieces` -- the product of eq. (15)
  ``M = dPhi_f C_TO dPhi_s C_LD``, pieces given in the order they are applied.
* :func:`project_monodromy` -- the reduced monodromy ``D = Q_perp^T M Q_perp`` of eq. (16).
* :func:`floquet_multipliers` -- the nontrivial Floquet multipliers (eigenvalues of ``D``),
  with the diagnostics ``trivial`` and ``flow_residual``, as a :class:`FloquetResult`.
* :func:`stability_margins` -- smooth inequality rows equivalent to ``max |Lambda| <= r``
  (the optimizer's form of the stability constraint (23)).
* :func:`finite_difference_jacobian` -- central differences of a step or Poincare map,
  the paper's independent check of the Floquet result.

Two facts the functions rely on
-------------------------------
1. **The flow is transported to the flow.**  A fundamental matrix maps the vector field
   at the start of a phase to the vector field at its end, ``dPhi f(z0) = f(z(t))``, and a
   saltation matrix maps the field before a transition to the field after it,
   ``C f_minus = f_plus`` (substitute into the formula).  Hence on a periodic orbit the
   monodromy at a point ``z*`` satisfies ``M f(z*) = f(z*)``: the field is the
   eigenvector of the trivial multiplier 1, and eq. (16) removes exactly that eigenvalue
   (see :func:`project_monodromy`).  The field must be evaluated at the *base point* of
   ``M``, on the same side of a reset: for eq. (15), based at ``z_f^-`` before the
   landing map, it is the flight field ``f_f(z_f^-)``, not the stance field after landing.
2. **The multipliers do not depend on the section.**  Let ``A`` be the linearised hybrid
   flow from a point ``z1`` of the orbit to a later point ``z2`` and ``B`` that from
   ``z2`` back to ``z1``.  Then ``M(z1) = B A`` and ``M(z2) = A B``, and ``AB`` and ``BA``
   have the same nonzero eigenvalues with the same multiplicities.  If the state
   dimensions differ (a 6-D flight state against a lower-dimensional stance state) the
   larger monodromy has ``|n1 - n2|`` additional multipliers equal to 0 (its rank is at
   most the smaller dimension); they are exact zeros in theory and of order rounding in
   practice, and do not change ``max_abs``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from hzd_pin.errors import HzdPinError

__all__ = [
    "FD_RELATIVE_STEP",
    "FD_SCALE_FLOOR",
    "GRAZING_TOL",
    "METHODS",
    "STABILITY_ROWS",
    "STABILITY_ROW_NAMES",
    "FloquetResult",
    "GrazingError",
    "finite_difference_jacobian",
    "floquet_multipliers",
    "monodromy_from_pieces",
    "orthogonal_complement",
    "project_monodromy",
    "saltation_matrix",
    "stability_margins",
]

_EPS = np.finfo(float).eps

# |dg . f_minus| below GRAZING_TOL * |dg| |f_minus| is a grazing crossing: the dot product
# carries an absolute rounding error ~eps |dg| |f_minus|, so below sqrt(eps) more than half
# of its digits are noise, and the saltation matrix divides by it.
GRAZING_TOL = float(np.sqrt(_EPS))

# Central differences: truncation ~ h^2, rounding ~ eps/h, balanced at h ~ eps^(1/3) (6.1e-6)
# for a map evaluated to machine precision.  For a map evaluated by an integrator with
# relative tolerance rtol pass step ~ rtol^(1/3) (1e-4 for rtol = 1e-12).
FD_RELATIVE_STEP = float(_EPS ** (1.0 / 3.0))

# Coordinates smaller than this (in their own units) get the step FD_RELATIVE_STEP * 1:
# a step relative to a coordinate at or near 0 would vanish.
FD_SCALE_FLOOR = 1.0

# Moduli equal to this many decimals (a complex-conjugate pair, computed with rounding)
# are ordered by decreasing imaginary part, so that the order is reproducible.
_SORT_DECIMALS = 12


class GrazingError(HzdPinError, ValueError):
    """The orbit crosses a guard (almost) tangentially: the saltation matrix is unbounded."""


# the rows of stability_margins: three for the dominant cluster, one for the other multipliers
STABILITY_ROW_NAMES = ("dominant pair: r^2 - det", "dominant pair: p(r)", "dominant pair: p(-r)",
                       "other multipliers: r - |Lambda|")
STABILITY_ROWS = len(STABILITY_ROW_NAMES)


# ------------------------------------------------------------------ validation helpers
def _vector(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values: {a}")
    return a


def _matrix(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values")
    return a


def _square(x, name: str) -> np.ndarray:
    a = _matrix(x, name)
    if a.shape[0] != a.shape[1]:
        raise ValueError(f"{name} must be square, got shape {a.shape}")
    return a


def _monodromy_and_flow(M, flow) -> tuple[np.ndarray, np.ndarray]:
    M = _square(M, "monodromy M")
    flow = _vector(flow, "flow")
    if flow.size != M.shape[0]:
        raise ValueError(
            f"flow has {flow.size} components but the monodromy is {M.shape}: pass the vector "
            "field at the base point of M, in the same state space"
        )
    if M.shape[0] < 2:
        raise ValueError(
            f"a {M.shape} monodromy has only the trivial multiplier; need a state of dimension >= 2"
        )
    return M, flow


# ------------------------------------------------------------------ saltation
def saltation_matrix(reset_jacobian, f_minus, f_plus, guard_gradient,
                     grazing_tol: float = GRAZING_TOL) -> np.ndarray:
    """Saltation matrix of a transition at a guard crossing ([58, eq. (2)]).

    The transition is: the trajectory of ``z' = f_minus(z)`` reaches the guard
    ``g(z-) = 0`` and is reset to ``z+ = Delta(z-)``, after which ``z' = f_plus(z)`` holds.
    A perturbation ``dz-`` of the state *at the nominal crossing time* is mapped to the
    perturbation ``dz+`` of the state after the reset at the same time by::

        C = DDelta + (f_plus - DDelta f_minus) dg^T / (dg . f_minus)

    (the second term accounts for the perturbed trajectory hitting the guard earlier or
    later).  It satisfies ``C f_minus = f_plus`` and ``C v = DDelta v`` for every ``v``
    tangent to the guard (``dg . v = 0``).  These are the matrices ``C_LD`` and ``C_TO`` of
    eq. (15).

    Parameters
    ----------
    reset_jacobian : array_like, shape (n_plus, n_minus)
        ``DDelta = dDelta/dz-`` at the crossing state ``z-``.  The reset may change the
        state dimension (e.g. a flight state reset to a lower-dimensional stance state).
    f_minus : array_like, shape (n_minus,)
        Vector field before the transition at ``z-`` (state units per s).
    f_plus : array_like, shape (n_plus,)
        Vector field after the transition at ``z+ = Delta(z-)``.
    guard_gradient : array_like, shape (n_minus,)
        ``dg/dz`` at ``z-``.
    grazing_tol : float, optional
        Smallest accepted transversality ``|dg . f_minus| / (|dg| |f_minus|)``
        (default :data:`GRAZING_TOL`).

    Returns
    -------
    C : ndarray, shape (n_plus, n_minus)

    Raises
    ------
    GrazingError
        (a ``ValueError``) if the crossing is grazing: ``|dg . f_minus|`` is below
        ``grazing_tol * |dg| |f_minus|``, including a zero field or zero gradient.
    ValueError
        If the shapes are inconsistent or an input is not finite.
    """
    DDelta = _matrix(reset_jacobian, "reset_jacobian")
    f_minus = _vector(f_minus, "f_minus")
    f_plus = _vector(f_plus, "f_plus")
    dg = _vector(guard_gradient, "guard_gradient")
    n_plus, n_minus = DDelta.shape
    if f_minus.size != n_minus:
        raise ValueError(
            f"f_minus has {f_minus.size} components but reset_jacobian {DDelta.shape} acts on "
            f"R^{n_minus}"
        )
    if f_plus.size != n_plus:
        raise ValueError(
            f"f_plus has {f_plus.size} components but reset_jacobian {DDelta.shape} maps to "
            f"R^{n_plus}"
        )
    if dg.size != n_minus:
        raise ValueError(
            f"guard_gradient has {dg.size} components but the pre-transition state has {n_minus}"
        )
    crossing = float(dg @ f_minus)
    scale = float(np.linalg.norm(dg) * np.linalg.norm(f_minus))
    if not abs(crossing) >= grazing_tol * scale or scale == 0.0:
        raise GrazingError(
            f"grazing guard crossing: |dg . f_minus| = {abs(crossing):.3e} is below "
            f"{grazing_tol:.1e} * |dg| |f_minus| = {grazing_tol * scale:.3e}; the saltation "
            "matrix is unbounded -- the orbit touches the guard tangentially (check the event "
            "or perturb the gait so that it crosses the guard transversally)"
        )
    return DDelta + np.outer(f_plus - DDelta @ f_minus, dg) / crossing


# ------------------------------------------------------------------ monodromy, eq. (15)
def monodromy_from_pieces(pieces: Sequence) -> np.ndarray:
    """Compose the monodromy matrix of eq. (15) from its factors.

    Parameters
    ----------
    pieces : sequence of array_like, each of shape (n_{i+1}, n_i)
        Fundamental matrices and saltation matrices in the order they are *applied*
        (first applied first): for eq. (15) based at the landing state ``z_f^-`` this is
        ``[C_LD, dPhi_s, C_TO, dPhi_f]``.

    Returns
    -------
    M : ndarray, shape (n, n)
        ``pieces[-1] @ ... @ pieces[0]``.

    Raises
    ------
    ValueError
        If ``pieces`` is empty, a piece is not a finite 2-D array, consecutive pieces do not
        chain (``pieces[i+1].shape[1] != pieces[i].shape[0]``) or the product is not square
        (a monodromy maps the state space at its base point to itself).
    """
    mats = [_matrix(p, f"piece {i}") for i, p in enumerate(pieces)]
    if not mats:
        raise ValueError("monodromy_from_pieces needs at least one matrix")
    M = mats[0]
    for i in range(1, len(mats)):
        if mats[i].shape[1] != M.shape[0]:
            raise ValueError(
                f"piece {i} has shape {mats[i].shape} and acts on R^{mats[i].shape[1]}, but "
                f"piece {i - 1} (shape {mats[i - 1].shape}) maps to R^{M.shape[0]}"
            )
        M = mats[i] @ M
    if M.shape[0] != M.shape[1]:
        raise ValueError(
            f"the pieces compose to a {M.shape} matrix, not a square monodromy: the chain starts "
            f"in R^{M.shape[1]} and ends in R^{M.shape[0]}"
        )
    return M


# ------------------------------------------------------------------ projection, eq. (16)
def orthogonal_complement(v) -> np.ndarray:
    """Orthonormal basis of the orthogonal complement of a vector.

    Computed from a complete Householder QR factorisation of ``v`` as an (n, 1) matrix,
    which is backward stable: the columns are orthonormal and orthogonal to ``v`` to
    rounding, whatever the direction of ``v``.

    Parameters
    ----------
    v : array_like, shape (n,)
        Nonzero finite vector.

    Returns
    -------
    Q_perp : ndarray, shape (n, n-1)
        ``Q_perp^T Q_perp = I`` and ``Q_perp^T v = 0``.

    Raises
    ------
    ValueError
        If ``v`` is not a finite nonzero 1-D array (a zero vector field is an equilibrium,
        not a point of a periodic orbit).
    """
    v = _vector(v, "v")
    scale = np.abs(v).max() if v.size else 0.0
    if scale == 0.0:
        raise ValueError(
            "cannot take the orthogonal complement of a zero vector: the vector field vanishes "
            "(an equilibrium, not a point of a periodic orbit)"
        )
    Q, _ = np.linalg.qr((v / scale)[:, None], mode="complete")
    return np.ascontiguousarray(Q[:, 1:])


def project_monodromy(M, flow) -> np.ndarray:
    """Reduced monodromy matrix ``D = Q_perp^T M Q_perp`` of eq. (16).

    ``Q_perp`` is an orthonormal basis of the orthogonal complement of the vector field
    ``flow = f(z*)`` at the base point ``z*`` of ``M``.

    Why the eigenvalues of ``D`` are the nontrivial multipliers.  Let ``u = f/|f|`` and
    ``P = [u, Q_perp]``, an orthogonal matrix.  Then::

        P^T M P = [[u^T M u,       u^T M Q_perp     ],
                   [Q_perp^T M u,  Q_perp^T M Q_perp]].

    If ``M f = f`` then ``M u = u``, so ``u^T M u = 1`` and ``Q_perp^T M u = Q_perp^T u = 0``:
    ``P^T M P`` is block upper triangular with diagonal blocks ``1`` and ``D``, and, being
    similar to ``M``, its characteristic polynomial is ``(1 - lambda) det(D - lambda I)``.
    So the eigenvalues of ``D`` are exactly those of ``M`` with one multiplier 1 (the
    trivial one, eigenvector ``f``) removed -- including a nontrivial multiplier that
    happens to equal 1.  The choice of ``Q_perp`` does not matter: another orthonormal
    basis is ``Q_perp R`` with ``R`` orthogonal, and ``R^T D R`` is similar to ``D``.
    ``D`` is also the Jacobian of the Poincare map of the hyperplane through ``z*``
    orthogonal to ``f``, in the coordinates ``Q_perp``.

    What it needs.  It is ``M f = f`` (``f`` a *right* eigenvector), not a property of
    ``Q_perp``, that makes the projection exact.  If ``M f = f + r``, the lower-left block
    ``Q_perp^T r / |f|`` no longer vanishes and an eigenvalue ``mu`` of ``D`` is off by
    about ``|r| |u^T M Q_perp| / (|f| |mu - 1|)``: first order in the periodicity residual,
    amplified by the shear of ``M`` along the flow.  :func:`floquet_multipliers` reports
    that residual.

    Parameters
    ----------
    M : array_like, shape (n, n)
        Monodromy matrix based at ``z*`` (eq. (15)).
    flow : array_like, shape (n,)
        Vector field ``f(z*)`` at the same base point, on the same side of any reset.

    Returns
    -------
    D : ndarray, shape (n-1, n-1)
    """
    M, flow = _monodromy_and_flow(M, flow)
    Q = orthogonal_complement(flow)
    return Q.T @ M @ Q


# ------------------------------------------------------------------ Floquet multipliers
def _multipliers_projection(M: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Eigenvalues of the reduced monodromy of eq. (16)."""
    return np.linalg.eigvals(project_monodromy(M, flow))


def _multipliers_deflation(M: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """All eigenvalues of ``M`` but the one closest to 1 (a cross-check of eq. (16))."""
    lam = np.linalg.eigvals(M)
    return np.delete(lam, np.argmin(np.abs(lam - 1.0)))


# name -> function (M, flow) -> (n-1,) nontrivial multipliers
METHODS: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "projection": _multipliers_projection,
    "deflation": _multipliers_deflation,
}


@dataclass(frozen=True)
class FloquetResult:
    """Nontrivial Floquet multipliers of a periodic orbit and their diagnostics.

    Attributes
    ----------
    multipliers : ndarray, shape (n-1,), complex
        Nontrivial multipliers, by decreasing modulus (read-only).  The orbit is
        asymptotically orbitally stable iff all are inside the unit circle.
    max_abs : float
        ``|Lambda|``, the largest modulus (the stability measure of Sect. 4.3.2).
    trivial : complex
        The eigenvalue of ``M`` closest to 1; should be 1.  It is a check, not an input:
        when a nontrivial multiplier is also close to 1, ``M`` is nearly defective and
        this eigenvalue is only accurate to about ``sqrt(eps |M|)``.
    flow_residual : float
        ``|M f - f| / |f|``: how periodic the orbit was (0 on an exact periodic orbit).
        The multipliers are trustworthy only if it is small; see :func:`project_monodromy`.
    method : str
        The key of :data:`METHODS` used.
    """

    multipliers: np.ndarray
    max_abs: float
    trivial: complex
    flow_residual: float
    method: str


def _sorted_by_modulus(lam: np.ndarray) -> np.ndarray:
    lam = np.asarray(lam, dtype=complex)
    order = np.lexsort((-lam.imag, -np.round(np.abs(lam), _SORT_DECIMALS)))
    return lam[order]


def floquet_multipliers(M, flow, method: str = "projection") -> FloquetResult:
    """Nontrivial Floquet multipliers of a periodic orbit (Sect. 4.3.2, eq. (16)).

    Parameters
    ----------
    M : array_like, shape (n, n)
        Monodromy matrix at a point ``z*`` of the orbit (eq. (15), e.g. from
        :func:`monodromy_from_pieces`).
    flow : array_like, shape (n,)
        Vector field ``f(z*)`` at the base point of ``M``.
    method : str, optional
        ``"projection"`` (default): eigenvalues of ``Q_perp^T M Q_perp``, eq. (16), see
        :func:`project_monodromy`.  ``"deflation"``: all eigenvalues of ``M`` except the one
        closest to 1 (ambiguous when a nontrivial multiplier is near 1).

    Returns
    -------
    FloquetResult

    Raises
    ------
    ValueError
        For an unknown ``method``, inconsistent shapes, ``n < 2`` or a zero ``flow``.
    """
    try:
        multipliers_of = METHODS[method]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown Floquet method {method!r}; valid: {', '.join(sorted(METHODS))}"
        ) from None
    M, flow = _monodromy_and_flow(M, flow)
    if not np.any(flow):
        raise ValueError("flow is the zero vector: the base point is an equilibrium, not on an orbit")
    lam = _sorted_by_modulus(multipliers_of(M, flow))
    lam.setflags(write=False)
    eig_M = np.linalg.eigvals(M)
    trivial = complex(eig_M[np.argmin(np.abs(eig_M - 1.0))])
    flow_residual = float(np.linalg.norm(M @ flow - flow) / np.linalg.norm(flow))
    return FloquetResult(
        multipliers=lam,
        max_abs=float(np.abs(lam).max()),
        trivial=trivial,
        flow_residual=flow_residual,
        method=method,
    )


# ------------------------------------------------------------------ the stability constraint
def stability_margins(multipliers, bound: float) -> np.ndarray:
    """Four inequality rows, all ``>= 0`` iff ``max |Lambda| <= bound``: constraint (23) in a
    form that is smooth where the dominant multipliers are (nearly) a double root.

    ``max |Lambda|`` itself is not: the optimum of a stability-constrained gait tends to sit
    where the two largest multipliers meet (measured on peat at 2 m/s: a pair 0.990 +- 0.039j,
    and two reals 1.042 / 1.028 about to meet), and there each one's modulus has a
    square-root branch point -- its finite-difference gradient is huge and changes with the
    step, and SLSQP's iterates bounced across the bound (|Lambda| 0.98 <-> 1.2).  The sum
    ``T`` and the product ``D`` of the two (a conjugate pair, or the two largest reals) are
    smooth there, and the Jury (Schur-Cohn) conditions of the quadratic
    ``z^2 - T z + D`` with radius ``r`` -- both roots inside ``|z| < r`` iff
    ``D < r^2`` and ``r^2 -+ r T + D > 0`` -- are linear in ``(T, D)``::

        [(r^2 - D) / 2r,  (r^2 - r T + D) / 2r,  (r^2 + r T + D) / 2r,  r - max |rest|]

    (divided by ``2 r``: near the bound a pair of modulus ``rho`` gives ``r - rho`` to first
    order).  When the largest multiplier is real and the next two are a conjugate pair, the
    cluster is ``(Lambda_1, 0)``: the rows are ``r/2, (r - Lambda_1)/2, (r + Lambda_1)/2``.
    The last row, the other multipliers' largest modulus, is redundant (the largest multiplier
    is always in the cluster, so the first three already imply max |Lambda| <= r); it is kept
    because the measured optimizations (session 11) ran with it, and it is slack by at least
    ``|Lambda_1| - |Lambda_rest|`` wherever the bound holds.

    Scale: the binding row is ``r - rho`` to first order for a dominant conjugate pair of
    modulus ``rho``, ``(r - Lambda_1) / 2`` for a real one followed by a pair, and
    ``(r - Lambda_1)(r - Lambda_2) / 2r`` for two reals -- small where the second is close to
    ``r`` too, but there the first row, ``(r^2 - Lambda_1 Lambda_2) / 2r``, binds with slope
    ~1/2.  The rows jump (staying >= 0 exactly when the bound holds) where the cluster changes:
    a real multiplier overtaking a pair, or the pair behind a dominant real splitting into two
    reals -- by O(r - |Lambda_1|), so not on the bound itself.

    Parameters
    ----------
    multipliers : array_like, complex
        The nontrivial multipliers of a real monodromy (conjugate pairs complete, real ones
        with zero imaginary part, as ``numpy.linalg.eigvals`` returns them), any order.
    bound : float
        ``r > 0``.

    Returns
    -------
    ndarray, shape (STABILITY_ROWS,)
    """
    r = float(bound)
    if not r > 0.0:
        raise ValueError(f"bound must be > 0, got {bound!r}")
    lam = _sorted_by_modulus(np.atleast_1d(np.asarray(multipliers, dtype=complex)))
    if lam.size == 0:
        raise ValueError("no multipliers")
    if lam[0].imag != 0.0:  # a conjugate pair dominates (sorted: +imag first)
        pair, rest = (lam[0], np.conj(lam[0])), np.delete(lam, [0, int(np.argmin(np.abs(lam - np.conj(lam[0]))))])
    elif lam.size > 1 and lam[1].imag == 0.0:
        pair, rest = (lam[0], lam[1]), lam[2:]
    else:
        pair, rest = (lam[0], 0.0), lam[1:]
    T, D = float((pair[0] + pair[1]).real), float((pair[0] * pair[1]).real)
    return np.array([(r * r - D) / (2.0 * r), (r * r - r * T + D) / (2.0 * r), (r * r + r * T + D) / (2.0 * r),
                     r - (float(np.abs(rest).max()) if rest.size else 0.0)])


# ------------------------------------------------------------------ finite differences
def finite_difference_jacobian(step_map: Callable[[np.ndarray], np.ndarray], z,
                               step=FD_RELATIVE_STEP) -> np.ndarray:
    """Central-difference Jacobian of a map ``R^n -> R^m`` (e.g. a Poincare map).

    Coordinate ``i`` is perturbed by ``h_i = step_i * max(|z_i|, FD_SCALE_FLOOR)`` to both
    sides; the difference quotient divides by the perturbation actually represented in
    floating point, ``(z_i + h_i) - (z_i - h_i)``.  Truncation error is ``O(h^2)``.

    This is the independent check of Sect. 4.3: the Jacobian of the Poincare map of a
    section, in section coordinates, has the nontrivial Floquet multipliers as its
    eigenvalues.  Evaluate it at a point off the guards, where the map is smooth.

    Parameters
    ----------
    step_map : callable
        ``step_map(z) -> array_like of shape (m,)`` (a scalar counts as ``m = 1``).
    z : array_like, shape (n,)
        Point of evaluation.
    step : float or array_like of shape (n,), optional
        Relative step per coordinate (default :data:`FD_RELATIVE_STEP`, right for a map
        evaluated to machine precision; use about ``rtol**(1/3)`` for a map computed by an
        integrator with relative tolerance ``rtol``).

    Returns
    -------
    J : ndarray, shape (m, n)

    Raises
    ------
    ValueError
        If ``z`` is not a finite 1-D array, ``step`` is not positive, or the map returns
        arrays of inconsistent shape or non-finite values.
    """
    z = _vector(z, "z")
    rel = np.broadcast_to(np.asarray(step, dtype=float), z.shape)
    if not np.all(np.isfinite(rel) & (rel > 0.0)):
        raise ValueError(f"step must be positive and finite, got {step!r}")

    def evaluate(x: np.ndarray, i: int, side: str) -> np.ndarray:
        out = np.atleast_1d(np.asarray(step_map(x), dtype=float))
        if out.ndim != 1 or not np.all(np.isfinite(out)):
            raise ValueError(
                f"step_map returned {out!r} (shape {out.shape}) at z {side} h e_{i}; it must return "
                "a finite 1-D array (is the perturbed trajectory still reaching its guards?)"
            )
        return out

    columns = []
    for i in range(z.size):
        h = rel[i] * max(abs(z[i]), FD_SCALE_FLOOR)
        z_plus, z_minus = z.copy(), z.copy()
        z_plus[i] += h
        z_minus[i] -= h
        d_plus = evaluate(z_plus, i, "+")
        d_minus = evaluate(z_minus, i, "-")
        if d_plus.shape != d_minus.shape or (columns and d_plus.shape != columns[0].shape):
            raise ValueError("step_map returned arrays of different lengths for different inputs")
        columns.append((d_plus - d_minus) / (z_plus[i] - z_minus[i]))
    if not columns:
        raise ValueError("z is empty")
    return np.column_stack(columns)
