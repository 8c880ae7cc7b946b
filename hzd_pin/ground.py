"""Ground contact laws: rigid ground and the compliant (viscoelastic) ground of Sect. 3.1.

The compliant ground acts on the stance point foot with a force ``[Fx, Fz]`` (world axes,
x forward, z up, N) that depends on the ground deformation and its rate, with the
conventions of the gait file (``GAIT_FORMAT.md``, section ``ground``):

* penetration ``dz = -z_foot`` (m) and its rate ``dz_dot = -zdot_foot`` (m/s),
* tangential deformation ``dx = x_foot - x_touchdown`` (m), ``dx_dot = xdot_foot`` (m/s),
* every force is zero when ``dz <= 0`` (the foot is not in the ground).

Normal laws (``NORMAL_LAWS``), ``Fz(dz, dz_dot)``:

* ``silva``  -- eq. (1b), Silva et al. [49]: ``Fz = K dz + B/delta_max**0.9 dz**0.9 dz_dot``.
  It is *not* unilateral: for ``dz > 0`` and a fast enough rebound (``dz_dot < 0``) the
  damping term wins and ``Fz < 0`` (the ground pulls the foot; the paper's reason to
  replace it).  This module reproduces that; it does not clip.
* ``exponential`` -- eq. (2), [22]: ``Fz = K exp(eta dz_dot) dz**nu``, never negative.
* ``hertz`` -- static Hertz contact, ``Fz = K dz**nu`` (``nu = 3/2`` for a point on a
  half-space), the conservative reference of Fig. 1.

Tangential laws (``TANGENTIAL_LAWS``), ``Fx(dx, dz, dx_dot)``:

* ``silva`` -- eq. (1a) written as the restoring force on the foot:
  ``Fx = -(K dx + B/delta_max dz dx_dot)``.

Both laws are decoupled (the paper's simplification); ``mu`` is *not* applied inside the
force: it is the friction coefficient of the no-slip feasibility constraint
``|Fx| <= mu Fz`` that the gait optimizer imposes (Fig. 14).

The nominal depth ``delta_max``
-------------------------------
Silva et al. identify *linear* dampers ``B_x``, ``B_z``; the paper turns them into the
nonlinear dampers of (1a)-(1b) by dividing by a maximum penetration depth
``delta_z,max`` that it treats as a nominal constant but does not report.  We pick it
by a physical argument (:func:`nominal_delta_max`): the peak penetration of the
15.04 kg runner on the static spring ``K_z`` under the peak vertical force of running,
about 3 body weights::

    delta_max = 3 m g / K_z = 3 * 15.04 kg * 9.81 m/s^2 / 56840 N/m = 7.79e-3 m

and round it to the nominal ``0.008 m`` (one significant figure: it is an order of
magnitude, not a measurement).  It stays a parameter of the laws and of the TOML files.

Partial derivatives
-------------------
Every law has ``partials(...)`` returning the analytic derivatives of the force with
respect to each argument (for implicit integrators such as Radau).  They are those of
the branch the force itself is evaluated on: for ``dz > 0`` the analytic expressions,
unclamped; for ``dz <= 0`` (including ``dz == 0`` exactly) all zero, i.e. the one-sided
derivative from the no-contact side, which is always finite.  As ``dz -> 0+``:

* ``exponential``/``hertz``: ``dFz/d dz = nu K e^(eta dz_dot) dz**(nu-1)`` tends to 0 for
  ``nu > 1`` (so ``Fz`` is C1 across ``dz = 0``) and to ``K e^(eta dz_dot)`` for ``nu = 1``
  (a kink).  ``nu < 1`` is rejected by validation because this slope would be infinite.
* ``silva`` normal: ``dFz/d dz = K + 0.9 B/delta_max**0.9 dz**(-0.1) dz_dot`` diverges
  like ``dz**-0.1``, slowly (at ``dz = 1e-12 m`` the damping part is ``1e9**0.1 = 7.9``
  times its value at 1 mm); it is returned unclamped and is finite for every ``dz > 0``.
* ``silva`` tangential: ``Fx`` jumps from ``-K dx`` to 0 when ``dz`` crosses 0 with
  ``dx != 0`` (take-off with a loaded tangential spring); the derivative across that
  jump does not exist and the zero branch is returned at ``dz <= 0``.

All laws accept scalars or numpy arrays (broadcast together) and return floats or
arrays accordingly.
"""

from __future__ import annotations

import dataclasses

import math
import os
import textwrap
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from .atomic import atomic_open
from .errors import GroundModelError

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "SilvaNormal",
    "ExponentialNormal",
    "HertzNormal",
    "SilvaTangential",
    "CompliantGround",
    "RigidGround",
    "scale_stiffness",
    "toml_text",
    "NORMAL_LAWS",
    "TANGENTIAL_LAWS",
    "GROUND_KINDS",
    "ground_from_dict",
    "load_ground",
    "available_grounds",
    "save_ground_toml",
    "ground_toml_text",
    "describe_ground",
    "nominal_delta_max",
    "peat_silva",
    "GRAVITY",
    "RUNNER_MASS",
    "PEAK_FORCE_BW",
    "PEAT_K_X",
    "PEAT_K_Z",
    "PEAT_B_X",
    "PEAT_B_Z",
    "PEAT_MU",
    "PEAT_DELTA_MAX",
    "SILVA_DAMPING_EXPONENT",
    "HERTZ_NU",
    "PACKAGED_GROUNDS_DIR",
]

# ----------------------------------------------------------------------------------------
# Physical constants and literature parameters
# ----------------------------------------------------------------------------------------
GRAVITY = 9.81  # m/s^2, standard gravity used throughout the paper
RUNNER_MASS = 15.04  # kg, total mass of the paper's prototype (Sect. 6, Table 1: 7.00 + 2(2.69 + 1.33))
PEAK_FORCE_BW = 3.0  # body weights, typical peak vertical ground force in running (argument for delta_max)

PEAT_K_X = 43405.0  # N/m, tangential stiffness of peat, Silva et al. [49] via paper Sect. 3.1
PEAT_K_Z = 56840.0  # N/m, normal stiffness of peat, Silva et al. [49] via paper Sect. 3.1
PEAT_B_X = 625.0  # N s/m, linear tangential damping of peat identified in [49]
PEAT_B_Z = 715.0  # N s/m, linear normal damping of peat identified in [49]
PEAT_MU = 0.6  # friction coefficient of the no-slip constraint (paper Fig. 14)
PEAT_DELTA_MAX = 0.008  # m, nominal delta_z,max = nominal_delta_max(RUNNER_MASS, PEAT_K_Z) = 7.79 mm, rounded

SILVA_DAMPING_EXPONENT = 0.9  # eq. (1b): power of delta_z in Silva's nonlinear normal damper
HERTZ_NU = 1.5  # Hertz exponent of a point (sphere) pressed into a flat elastic half-space

PACKAGED_GROUNDS_DIR = Path(__file__).parent / "grounds"  # the packaged *.toml ground files


SURFACE_LIMIT_DZ = 1e-300  # m; "dz -> 0+": inside the contact branch, negligible in every term
EXP_ARGUMENT_LIMIT = 700.0  # exp(700) ~ 1e304: the scalar path saturates instead of raising OverflowError


def nominal_delta_max(mass, K_z, peak_force_bw=PEAK_FORCE_BW, g=GRAVITY):
    """Nominal maximum penetration ``delta_z,max`` of eqs. (1a)-(1b).

    The paper treats ``delta_z,max`` as a nominal constant without a value.  We take the
    depth to which the runner's peak vertical force compresses the static normal spring:
    ``delta_max = peak_force_bw * mass * g / K_z``.

    Parameters
    ----------
    mass : float
        Mass of the runner, kg.
    K_z : float
        Normal stiffness of the ground, N/m.
    peak_force_bw : float, optional
        Peak vertical ground force during running in body weights (default 3).
    g : float, optional
        Gravity, m/s^2.

    Returns
    -------
    float
        ``delta_z,max`` in m (``7.79e-3`` for the 15.04 kg robot on peat).
    """
    for key, value in (("mass", mass), ("K_z", K_z), ("peak_force_bw", peak_force_bw), ("g", g)):
        if not is_number(value) or not value > 0:
            raise GroundModelError(f"nominal_delta_max: {key} must be > 0, got {value!r}")
    return float(peak_force_bw) * float(mass) * float(g) / float(K_z)


# ----------------------------------------------------------------------------------------
# Validation helpers
# ----------------------------------------------------------------------------------------
def is_number(value) -> bool:
    """A real number: int, float or their NumPy kinds, not a bool (nor a string)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def _fmt(value) -> str:
    return repr(float(value)) if is_number(value) else repr(value)


def _check_param(role, key: str, value, lower: float, inclusive: bool, reason: str = "") -> float:
    """Return ``value`` as a finite float with ``value > lower`` (or ``>=``), else raise.

    The message names ``<role>.<key>`` (just ``key`` when ``role`` is None) and the range.
    """
    op = ">=" if inclusive else ">"
    label = key if role is None else f"{role}.{key}"
    why = f" ({reason})" if reason else ""
    if not is_number(value):
        raise GroundModelError(f"{label} must be a number {op} {lower:g}{why}, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise GroundModelError(f"{label} must be finite and {op} {lower:g}{why}, got {_fmt(value)}")
    if not (value >= lower if inclusive else value > lower):
        raise GroundModelError(f"{label} must be {op} {lower:g}{why}, got {_fmt(value)}")
    return value


def _result(x):
    """Turn 0-d arrays into numpy scalars (a float subclass); leave arrays alone."""
    x = np.asarray(x)
    return x[()] if x.ndim == 0 else x


def _in_contact(dz):
    dz = np.asarray(dz, dtype=float)
    contact = dz > 0.0
    # A safe base for the powers: 1 outside contact, so no 0**negative or nan is computed.
    dz_safe = np.where(contact, dz, 1.0)
    return contact, dz_safe


def _check_silva_parameters(law) -> None:
    """Silva et al.'s laws (1a)/(1b) share their parameters: K > 0, B >= 0, delta_max > 0."""
    object.__setattr__(law, "K", _check_param(law.role, "K", law.K, 0.0, False))
    object.__setattr__(law, "B", _check_param(law.role, "B", law.B, 0.0, True))
    object.__setattr__(law, "delta_max", _check_param(law.role, "delta_max", law.delta_max, 0.0, False))


# The laws' scalar paths as plain functions of floats, ``(F, dF/d...)``: the laws' ``scalar`` methods
# call them, and hzd_pin.stance_field compiles the same source (numba) into the stance field.
def silva_normal_scalar(K: float, c: float, dz: float, dz_dot: float):
    """Eq. (1b) and its partials ``(Fz, dFz/d dz, dFz/d dz_dot)``, ``c = B / delta_max**0.9``."""
    if not dz > 0.0:
        return 0.0, 0.0, 0.0
    p = SILVA_DAMPING_EXPONENT
    dp = dz**p
    return K * dz + c * dp * dz_dot, K + p * c * dp / dz * dz_dot, c * dp


def exponential_normal_scalar(K: float, eta: float, nu: float, dz: float, dz_dot: float):
    """Eq. (2) and its partials ``(Fz, dFz/d dz, dFz/d dz_dot)`` (the exponent saturates at
    EXP_ARGUMENT_LIMIT instead of overflowing)."""
    if not dz > 0.0:
        return 0.0, 0.0, 0.0
    f = K * math.exp(min(eta * dz_dot, EXP_ARGUMENT_LIMIT)) * dz**nu
    return f, nu * f / dz, eta * f


def hertz_normal_scalar(K: float, nu: float, dz: float, dz_dot: float):
    """Hertz ``K dz**nu`` and its partials ``(Fz, dFz/d dz, dFz/d dz_dot = 0)``."""
    if not dz > 0.0:
        return 0.0, 0.0, 0.0
    f = K * dz**nu
    return f, nu * f / dz, 0.0


def silva_tangential_scalar(K: float, c: float, dx: float, dz: float, dx_dot: float):
    """Eq. (1a) and its partials ``(Fx, dFx/d dx, dFx/d dz, dFx/d dx_dot)``, ``c = B / delta_max``."""
    if not dz > 0.0:
        return 0.0, 0.0, 0.0, 0.0
    return -(K * dx + c * dz * dx_dot), -K, -c * dx_dot, -c * dz


class _Law:
    """Shared behaviour of the contact laws (frozen dataclasses defined below)."""

    model: ClassVar[str]
    role: ClassVar[str]

    def to_dict(self) -> dict:
        """The law as in the gait file: ``{"model": ..., <parameters in field order>}``."""
        out: dict[str, Any] = {"model": self.model}
        for f in fields(self):
            out[f.name] = float(getattr(self, f.name))
        return out


# ----------------------------------------------------------------------------------------
# Normal laws
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SilvaNormal(_Law):
    """Normal force of Silva et al., eq. (1b).

    ``Fz = K dz + B / delta_max**0.9 * dz**0.9 * dz_dot`` for ``dz > 0``, else 0.

    Parameters
    ----------
    K : float
        Normal stiffness ``K_z``, N/m (> 0).
    B : float
        Linear damping ``B_z`` identified by Silva et al., N s/m (>= 0).
    delta_max : float
        Nominal maximum penetration ``delta_z,max``, m (> 0), see :func:`nominal_delta_max`.

    Notes
    -----
    The force can be negative (adhesion) for ``dz > 0`` and
    ``dz_dot < -K delta_max**0.9 dz**0.1 / B``; that is a property of (1b), kept as is.
    """

    K: float
    B: float
    delta_max: float

    model: ClassVar[str] = "silva"
    role: ClassVar[str] = "normal"

    def __post_init__(self):
        _check_silva_parameters(self)

    @property
    def damping_coefficient(self) -> float:
        """``B / delta_max**0.9`` in N s / m**1.9: the nonlinear damper of (1b)."""
        return self.B / self.delta_max**SILVA_DAMPING_EXPONENT

    def __call__(self, dz, dz_dot=0.0):
        """Normal force ``Fz`` (N) at penetration ``dz`` (m) and rate ``dz_dot`` (m/s)."""
        contact, d = _in_contact(dz)
        v = np.asarray(dz_dot, dtype=float)
        f = self.K * d + self.damping_coefficient * d**SILVA_DAMPING_EXPONENT * v
        return _result(np.where(contact, f, 0.0))

    def partials(self, dz, dz_dot=0.0):
        """Analytic ``(dFz/d dz, dFz/d dz_dot)`` in N/m and N s/m.

        For ``dz > 0``: ``(K + 0.9 c dz**-0.1 dz_dot, c dz**0.9)`` with
        ``c = B / delta_max**0.9``; the first grows like ``dz**-0.1`` as ``dz -> 0+`` and is
        returned unclamped.  For ``dz <= 0`` both are 0 (see module docstring).
        """
        contact, d = _in_contact(dz)
        v = np.asarray(dz_dot, dtype=float)
        c = self.damping_coefficient
        p = SILVA_DAMPING_EXPONENT
        d_dz = self.K + p * c * d ** (p - 1.0) * v
        d_dv = c * d**p + 0.0 * v
        return _result(np.where(contact, d_dz, 0.0)), _result(np.where(contact, d_dv, 0.0))

    def scalar(self, dz: float, dz_dot: float):
        """Fast scalar path: ``(Fz, dFz/d dz, dFz/d dz_dot)``, same values as above."""
        return silva_normal_scalar(self.K, self.damping_coefficient, dz, dz_dot)

    def arrays(self, dz, dz_dot):
        """:meth:`scalar` at arrays (N,), ``(Fz, dFz/d dz, dFz/d dz_dot)``: the batched fields' path."""
        contact = dz > 0.0
        d = np.where(contact, dz, 1.0)
        c, p = self.damping_coefficient, SILVA_DAMPING_EXPONENT
        dp = np.where(contact, d**p, 0.0)
        return np.where(contact, self.K * d, 0.0) + c * dp * dz_dot, np.where(contact, self.K, 0.0) + p * c * dp / d * dz_dot, c * dp


@dataclass(frozen=True)
class ExponentialNormal(_Law):
    """Exponential normal force of [22], eq. (2).

    ``Fz = K exp(eta dz_dot) dz**nu`` for ``dz > 0``, else 0; never negative.

    Parameters
    ----------
    K : float
        Stiffness ``K_exp``, N / m**nu (> 0).
    eta : float
        Rate sensitivity, s/m (>= 0; a negative value would stiffen the rebound and inject
        energy).
    nu : float
        Deformation exponent (>= 1, keeps ``dFz/d dz`` finite at touchdown; paper: 1.208).
    """

    K: float
    eta: float
    nu: float

    model: ClassVar[str] = "exponential"
    role: ClassVar[str] = "normal"

    def __post_init__(self):
        object.__setattr__(self, "K", _check_param(self.role, "K", self.K, 0.0, False))
        object.__setattr__(
            self, "eta", _check_param(self.role, "eta", self.eta, 0.0, True, "eta < 0 would inject energy")
        )
        object.__setattr__(
            self, "nu", _check_param(self.role, "nu", self.nu, 1.0, True, "keeps dFz/d dz finite at touchdown")
        )

    def _gain(self, contact, dz_dot):
        """``K e^(eta dz_dot)`` in contact, ``K`` elsewhere (callers silence overflow: a blown-up
        trial state gives inf / nan, the caller's failure)."""
        v = np.where(contact, np.asarray(dz_dot, dtype=float), 0.0)
        return self.K * np.exp(self.eta * v)

    def __call__(self, dz, dz_dot=0.0):
        """Normal force ``Fz`` (N) at penetration ``dz`` (m) and rate ``dz_dot`` (m/s)."""
        contact, d = _in_contact(dz)
        with np.errstate(over="ignore", invalid="ignore"):  # (see _gain)
            f = self._gain(contact, dz_dot) * d**self.nu
        return _result(np.where(contact, f, 0.0))

    def partials(self, dz, dz_dot=0.0):
        """Analytic ``(dFz/d dz, dFz/d dz_dot)`` in N/m and N s/m.

        For ``dz > 0``: ``(nu K e^(eta dz_dot) dz**(nu-1), eta K e^(eta dz_dot) dz**nu)``;
        finite as ``dz -> 0+`` because ``nu >= 1``.  For ``dz <= 0`` both are 0.
        """
        contact, d = _in_contact(dz)
        with np.errstate(over="ignore", invalid="ignore"):  # (see _gain)
            gain = self._gain(contact, dz_dot)
            d_dz = self.nu * gain * d ** (self.nu - 1.0)
            d_dv = self.eta * gain * d**self.nu
        return _result(np.where(contact, d_dz, 0.0)), _result(np.where(contact, d_dv, 0.0))

    def scalar(self, dz: float, dz_dot: float):
        """Fast scalar path: ``(Fz, dFz/d dz, dFz/d dz_dot)``, same values as above."""
        return exponential_normal_scalar(self.K, self.eta, self.nu, dz, dz_dot)

    def arrays(self, dz, dz_dot):
        """:meth:`scalar` at arrays (N,), ``(Fz, dFz/d dz, dFz/d dz_dot)``: the batched fields' path."""
        contact = dz > 0.0
        d = np.where(contact, dz, 1.0)
        f = np.where(contact, self.K * np.exp(np.minimum(self.eta * dz_dot, EXP_ARGUMENT_LIMIT)) * d**self.nu, 0.0)
        return f, self.nu * f / d, self.eta * f


@dataclass(frozen=True)
class HertzNormal(_Law):
    """Static Hertz contact ``Fz = K dz**nu`` for ``dz > 0``, else 0 (no dissipation).

    Parameters
    ----------
    K : float
        Stiffness, N / m**nu (> 0).
    nu : float, optional
        Exponent (>= 1), default 3/2 (point on an elastic half-space).
    """

    K: float
    nu: float = HERTZ_NU

    model: ClassVar[str] = "hertz"
    role: ClassVar[str] = "normal"

    def __post_init__(self):
        object.__setattr__(self, "K", _check_param(self.role, "K", self.K, 0.0, False))
        object.__setattr__(
            self, "nu", _check_param(self.role, "nu", self.nu, 1.0, True, "keeps dFz/d dz finite at touchdown")
        )

    def __call__(self, dz, dz_dot=0.0):
        """Normal force ``Fz`` (N) at penetration ``dz`` (m); ``dz_dot`` is ignored."""
        contact, d = _in_contact(dz)
        f = self.K * d**self.nu + 0.0 * np.asarray(dz_dot, dtype=float)
        return _result(np.where(contact, f, 0.0))

    def partials(self, dz, dz_dot=0.0):
        """Analytic ``(dFz/d dz, dFz/d dz_dot) = (nu K dz**(nu-1), 0)`` for ``dz > 0``, else 0."""
        contact, d = _in_contact(dz)
        zero_v = 0.0 * np.asarray(dz_dot, dtype=float)
        d_dz = self.nu * self.K * d ** (self.nu - 1.0) + zero_v
        return _result(np.where(contact, d_dz, 0.0)), _result(np.where(contact, zero_v, 0.0))

    def scalar(self, dz: float, dz_dot: float):
        """Fast scalar path: ``(Fz, dFz/d dz, dFz/d dz_dot)``, same values as above."""
        return hertz_normal_scalar(self.K, self.nu, dz, dz_dot)

    def arrays(self, dz, dz_dot):
        """:meth:`scalar` at arrays (N,), ``(Fz, dFz/d dz, dFz/d dz_dot)``: the batched fields' path."""
        contact = dz > 0.0
        d = np.where(contact, dz, 1.0)
        f = np.where(contact, self.K * d**self.nu, 0.0)
        return f, self.nu * f / d, np.zeros_like(f)


# ----------------------------------------------------------------------------------------
# Tangential laws
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SilvaTangential(_Law):
    """Tangential force of Silva et al., eq. (1a), as the restoring force on the foot.

    ``Fx = -(K dx + B / delta_max * dz * dx_dot)`` for ``dz > 0``, else 0.

    Parameters
    ----------
    K : float
        Tangential stiffness ``K_x``, N/m (> 0).
    B : float
        Linear damping ``B_x`` identified by Silva et al., N s/m (>= 0).
    delta_max : float
        Nominal maximum penetration ``delta_z,max``, m (> 0).
    """

    K: float
    B: float
    delta_max: float

    model: ClassVar[str] = "silva"
    role: ClassVar[str] = "tangential"

    def __post_init__(self):
        _check_silva_parameters(self)

    @property
    def damping_coefficient(self) -> float:
        """``B / delta_max`` in N s / m**2: the nonlinear damper of (1a)."""
        return self.B / self.delta_max

    def __call__(self, dx, dz, dx_dot=0.0):
        """Tangential force ``Fx`` (N) at deformation ``dx`` (m), penetration ``dz`` (m), rate ``dx_dot`` (m/s)."""
        contact, d = _in_contact(dz)
        x = np.asarray(dx, dtype=float)
        xd = np.asarray(dx_dot, dtype=float)
        f = -(self.K * x + self.damping_coefficient * d * xd)
        return _result(np.where(contact, f, 0.0))

    def partials(self, dx, dz, dx_dot=0.0):
        """Analytic ``(dFx/d dx, dFx/d dz, dFx/d dx_dot)`` in N/m, N/m, N s/m.

        For ``dz > 0``: ``(-K, -B/delta_max dx_dot, -B/delta_max dz)``; 0 for ``dz <= 0``.
        """
        contact, d = _in_contact(dz)
        x = np.asarray(dx, dtype=float)
        xd = np.asarray(dx_dot, dtype=float)
        c = self.damping_coefficient
        zero = 0.0 * (x + xd + d)
        d_dx = -self.K + zero
        d_dz = -c * xd + zero
        d_dxd = -c * d + zero
        return tuple(_result(np.where(contact, p, 0.0)) for p in (d_dx, d_dz, d_dxd))

    def scalar(self, dx: float, dz: float, dx_dot: float):
        """Fast scalar path: ``(Fx, dFx/d dx, dFx/d dz, dFx/d dx_dot)``, same values as above."""
        return silva_tangential_scalar(self.K, self.damping_coefficient, dx, dz, dx_dot)

    def arrays(self, dx, dz, dx_dot):
        """:meth:`scalar` at arrays (N,), ``(Fx, dFx/d dx, dFx/d dz, dFx/d dx_dot)``: the batched fields' path."""
        on = (dz > 0.0).astype(float)
        c = self.damping_coefficient
        return -(self.K * dx + c * dz * dx_dot) * on, -self.K * on, -c * dx_dot * on, -c * dz * on

    def in_contact(self, dx: float, dz: float, dx_dot: float):
        """The contact branch continued to every ``dz`` (no switch at ``dz = 0``): ``(Fx, dFx/d
        dx, dFx/d dz, dFx/d dx_dot)``.  Smooth through the surface, for quantities defined as
        limits from inside the contact (at touchdown and take-off)."""
        c = self.damping_coefficient
        return -(self.K * dx + c * dz * dx_dot), -self.K, -c * dx_dot, -c * dz


NORMAL_LAWS = {"silva": SilvaNormal, "exponential": ExponentialNormal, "hertz": HertzNormal}
TANGENTIAL_LAWS = {"silva": SilvaTangential}


# ----------------------------------------------------------------------------------------
# Grounds
# ----------------------------------------------------------------------------------------
def _check_name(name) -> str:
    if not isinstance(name, str) or not name.strip():
        raise GroundModelError(f"ground name must be a non-empty string, got {name!r}")
    return name


def _check_mu(mu, where: str) -> float:
    try:
        return _check_param(None, "mu", mu, 0.0, False)
    except GroundModelError as exc:
        raise GroundModelError(f"{where}: {exc}") from None


def _copy_provenance(provenance) -> dict[str, Any]:
    """A private deep copy (nested tables as dicts) so the ground does not share it.

    A plain dict rather than a read-only proxy keeps grounds picklable (multiprocessing).
    """
    if provenance is None:
        return {}
    if not isinstance(provenance, Mapping):
        raise GroundModelError(f"provenance must be a table/mapping, got {type(provenance).__name__}")
    return {k: _copy_provenance(v) if isinstance(v, Mapping) else v for k, v in provenance.items()}


@dataclass(frozen=True)
class CompliantGround:
    """Viscoelastic ground of Sect. 3.1: a normal and a decoupled tangential law.

    Parameters
    ----------
    name : str
        Name of the ground (e.g. ``"peat"``); not part of the gait-file object.
    mu : float
        Friction coefficient (> 0) of the no-slip constraint ``|Fx| <= mu Fz``; not applied
        inside :meth:`force`.
    normal : SilvaNormal | ExponentialNormal | HertzNormal
        Normal law ``Fz(dz, dz_dot)``.
    tangential : SilvaTangential
        Tangential law ``Fx(dx, dz, dx_dot)``.
    description : str, optional
        Free text (metadata, not compared).
    provenance : mapping, optional
        Free-form record of where the parameters come from (metadata, not compared).
    """

    name: str
    mu: float
    normal: Any
    tangential: Any
    description: str = field(default="", compare=False)
    provenance: Mapping[str, Any] = field(default=None, compare=False, repr=False)

    kind: ClassVar[str] = "compliant"

    def __post_init__(self):
        _check_name(self.name)
        where = f"ground '{self.name}'"
        object.__setattr__(self, "mu", _check_mu(self.mu, where))
        if not isinstance(self.normal, tuple(NORMAL_LAWS.values())):
            raise GroundModelError(
                f"{where}: normal must be one of {', '.join(c.__name__ for c in NORMAL_LAWS.values())}, "
                f"got {type(self.normal).__name__}"
            )
        if not isinstance(self.tangential, tuple(TANGENTIAL_LAWS.values())):
            raise GroundModelError(
                f"{where}: tangential must be one of "
                f"{', '.join(c.__name__ for c in TANGENTIAL_LAWS.values())}, got {type(self.tangential).__name__}"
            )
        object.__setattr__(self, "provenance", _copy_provenance(self.provenance))

    def force(self, dx, dz, dx_dot, dz_dot):
        """Ground force on the foot, world axes, N.

        Parameters
        ----------
        dx, dz, dx_dot, dz_dot : float or array_like
            Tangential deformation (m), penetration (m) and their rates (m/s), broadcast.

        Returns
        -------
        (Fx, Fz) : tuple of float or ndarray
            Forward and upward force, N; both zero where ``dz <= 0``.
        """
        return self.tangential(dx, dz, dx_dot), self.normal(dz, dz_dot)

    def force_jacobian(self, dx, dz, dx_dot, dz_dot):
        """``d[Fx, Fz] / d[dx, dz, dx_dot, dz_dot]``.

        Returns
        -------
        ndarray, shape (..., 2, 4)
            ``(2, 4)`` for scalar arguments; broadcast shape first for arrays.  Units N/m in
            the deformation columns, N s/m in the rate columns.  See the module docstring
            for the value at ``dz <= 0``.
        """
        fx_dx, fx_dz, fx_dxd = self.tangential.partials(dx, dz, dx_dot)
        fz_dz, fz_dzd = self.normal.partials(dz, dz_dot)
        b = np.broadcast_arrays(fx_dx, fx_dz, fx_dxd, fz_dz, fz_dzd)
        zero = np.zeros_like(b[0], dtype=float)
        rows = [
            np.stack([b[0], b[1], b[2], zero], axis=-1),
            np.stack([zero, b[3], zero, b[4]], axis=-1),
        ]
        return np.stack(rows, axis=-2)

    def contact_force(self, dx: float, dz: float, dx_dot: float, dz_dot: float):
        """Fast scalar path for integrators: ``(F, dF)`` with ``F = [Fx, Fz]`` (2,) and
        ``dF`` = :meth:`force_jacobian` (2, 4), from plain floats."""
        fx, fz, fx_dx, fx_dz, fx_dxd, fz_dz, fz_dzd = self.contact_partials(dx, dz, dx_dot, dz_dot)
        return (np.array([fx, fz]),
                np.array([[fx_dx, fx_dz, fx_dxd, 0.0], [0.0, fz_dz, 0.0, fz_dzd]]))

    def contact_partials(self, dx: float, dz: float, dx_dot: float, dz_dot: float) -> tuple:
        """The same as plain floats, ``(Fx, Fz, dFx/d dx, dFx/d dz, dFx/d dx_dot, dFz/d dz,
        dFz/d dz_dot)`` (the other entries of dF vanish): the variational equations' inner loop."""
        fx, fx_dx, fx_dz, fx_dxd = self.tangential.scalar(dx, dz, dx_dot)
        fz, fz_dz, fz_dzd = self.normal.scalar(dz, dz_dot)
        return fx, fz, fx_dx, fx_dz, fx_dxd, fz_dz, fz_dzd

    def contact_partials_at(self, dx, dz, dx_dot, dz_dot) -> tuple:
        """:meth:`contact_partials` at arrays of deformations (N,), each entry an (N,) array: the
        laws' array paths (the batched stance field of many finite-difference columns,
        :class:`hzd_pin.zero_dynamics.CompliantStanceBatch`)."""
        fx, fx_dx, fx_dz, fx_dxd = self.tangential.arrays(dx, dz, dx_dot)
        fz, fz_dz, fz_dzd = self.normal.arrays(dz, dz_dot)
        return fx, fz, fx_dx, fx_dz, fx_dxd, fz_dz, fz_dzd

    def surface_force(self, dx: float, dx_dot: float) -> np.ndarray:
        """The in-contact limit ``lim_{dz -> 0+}`` of the force, (2,), N.

        Every normal law vanishes at the surface, but Silva's tangential spring does not:
        ``Fx -> -K dx``.  This is the vector field's left limit at take-off, where
        :meth:`force` (which is 0 for ``dz <= 0``) jumps; saltation matrices need it.
        """
        return np.array([float(self.tangential(dx, SURFACE_LIMIT_DZ, dx_dot)), 0.0])

    def to_dict(self) -> dict:
        """The gait-file ``ground`` object (``GAIT_FORMAT.md``), exactly."""
        return {
            "kind": self.kind,
            "mu": float(self.mu),
            "normal": self.normal.to_dict(),
            "tangential": self.tangential.to_dict(),
        }


@dataclass(frozen=True)
class RigidGround:
    """Rigid ground: a marker for the impact/constraint formulation, with friction ``mu``.

    Parameters
    ----------
    name : str
        Name of the ground.
    mu : float
        Friction coefficient (> 0) of the no-slip constraint.
    description, provenance : optional
        Metadata, not compared.
    """

    name: str
    mu: float
    description: str = field(default="", compare=False)
    provenance: Mapping[str, Any] = field(default=None, compare=False, repr=False)

    kind: ClassVar[str] = "rigid"

    def __post_init__(self):
        _check_name(self.name)
        object.__setattr__(self, "mu", _check_mu(self.mu, f"ground '{self.name}'"))
        object.__setattr__(self, "provenance", _copy_provenance(self.provenance))

    def to_dict(self) -> dict:
        """The gait-file ``ground`` object: ``{"kind": "rigid", "mu": mu}``."""
        return {"kind": self.kind, "mu": float(self.mu)}


GROUND_KINDS = {"compliant": CompliantGround, "rigid": RigidGround}


def scale_stiffness(ground: CompliantGround, factor: float) -> CompliantGround:
    """``ground`` with every law's stiffness ``K`` and damping ``B`` multiplied by ``factor``
    (the stiffness-continuation study toward rigid ground; paper Sect. 6.1.2).

    The exponential law's ``eta`` (s/m) is a rate sensitivity, not a damping coefficient: its
    damping force ``K (exp(eta dz_dot) - 1) dz**nu`` scales with ``K`` already, so it is kept;
    exponents and ``delta_max`` are kept.  ``factor`` 1 returns an equal ground.
    """
    if not isinstance(ground, CompliantGround):
        raise GroundModelError(f"ground '{ground.name}' is {ground.kind}: only a compliant ground has a stiffness")
    factor = _check_param("stiffness", "factor", factor, 0.0, False)

    def scaled(law):
        changes = {key: getattr(law, key) * factor for key in ("K", "B") if hasattr(law, key)}
        return dataclasses.replace(law, **changes)

    return dataclasses.replace(
        ground, name=ground.name if factor == 1.0 else f"{ground.name}_x{factor:g}",
        normal=scaled(ground.normal), tangential=scaled(ground.tangential),
        description=f"{ground.name} with K and B scaled by {factor:g}" if factor != 1.0 else ground.description)


def peat_silva(delta_max: float = PEAT_DELTA_MAX) -> CompliantGround:
    """The literature peat ground: eqs. (1a)-(1b) with Silva et al.'s parameters.

    Parameters
    ----------
    delta_max : float, optional
        Nominal maximum penetration, m (default :data:`PEAT_DELTA_MAX`).
    """
    return CompliantGround(
        name="peat_silva",
        mu=PEAT_MU,
        normal=SilvaNormal(K=PEAT_K_Z, B=PEAT_B_Z, delta_max=delta_max),
        tangential=SilvaTangential(K=PEAT_K_X, B=PEAT_B_X, delta_max=delta_max),
    )


# ----------------------------------------------------------------------------------------
# dict / TOML parsing (one strict parser for both)
# ----------------------------------------------------------------------------------------
_GAIT_KEYS = {"compliant": ("kind", "mu", "normal", "tangential"), "rigid": ("kind", "mu")}
_TOML_META_KEYS = ("name", "description", "provenance")


def _require(data: Mapping, key: str, where: str, prefix: str = ""):
    if key not in data:
        raise GroundModelError(f"{where}: missing key '{prefix}{key}'")
    return data[key]


def _reject_unknown(data: Mapping, allowed, where: str, prefix: str = ""):
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise GroundModelError(
            f"{where}: unknown key '{prefix}{unknown[0]}'; valid: {', '.join(sorted(allowed))}"
        )


def _law_from_mapping(data, registry: Mapping[str, type], role: str, where: str):
    if not isinstance(data, Mapping):
        raise GroundModelError(f"{where}: '{role}' must be a table/object, got {type(data).__name__}")
    model = _require(data, "model", where, f"{role}.")
    if not isinstance(model, str) or model not in registry:
        raise GroundModelError(f"{where}: unknown {role} model {model!r}; valid: {', '.join(sorted(registry))}")
    cls = registry[model]
    params = [f for f in fields(cls)]
    _reject_unknown(data, ["model"] + [f.name for f in params], where, f"{role}.")
    kwargs = {}
    for f in params:
        if f.name in data:
            value = data[f.name]
            if not is_number(value):
                raise GroundModelError(f"{where}: {role}.{f.name} must be a number, got {value!r}")
            kwargs[f.name] = value
        elif f.default is MISSING:
            raise GroundModelError(f"{where}: missing key '{role}.{f.name}'")
    try:
        return cls(**kwargs)
    except GroundModelError as exc:
        raise GroundModelError(f"{where}: {exc}") from None


def _ground_from_mapping(data, name: str, where: str, description: str = "", provenance=None):
    if not isinstance(data, Mapping):
        raise GroundModelError(f"{where}: ground must be a table/object, got {type(data).__name__}")
    kind = _require(data, "kind", where)
    if not isinstance(kind, str) or kind not in GROUND_KINDS:
        raise GroundModelError(f"{where}: unknown ground kind {kind!r}; valid: {', '.join(sorted(GROUND_KINDS))}")
    allowed = _GAIT_KEYS[kind]
    _reject_unknown(data, allowed, where)
    for key in allowed:
        _require(data, key, where)
    mu = _check_mu(data["mu"], where)
    meta = {"description": description, "provenance": provenance}
    if kind == "rigid":
        return RigidGround(name=name, mu=mu, **meta)
    normal = _law_from_mapping(data["normal"], NORMAL_LAWS, "normal", where)
    tangential = _law_from_mapping(data["tangential"], TANGENTIAL_LAWS, "tangential", where)
    return CompliantGround(name=name, mu=mu, normal=normal, tangential=tangential, **meta)


def ground_from_dict(d: Mapping, name: str = "unnamed"):
    """Build a ground from its gait-file object (inverse of ``to_dict``).

    Parameters
    ----------
    d : mapping
        ``{"kind": "rigid", "mu": ...}`` or ``{"kind": "compliant", "mu": ..., "normal": {...},
        "tangential": {...}}`` exactly as in ``GAIT_FORMAT.md``; unknown keys are errors.
    name : str, optional
        Name to give the ground (the gait-file object carries none).

    Returns
    -------
    CompliantGround or RigidGround

    Raises
    ------
    GroundModelError
        Missing/unknown key, unknown model, or parameter out of range.
    """
    return _ground_from_mapping(d, name=_check_name(name), where=f"ground '{name}'")


def available_grounds() -> list[str]:
    """Names of the packaged grounds (``hzd_pin/grounds/<name>.toml``), sorted."""
    return sorted(p.stem for p in PACKAGED_GROUNDS_DIR.glob("*.toml"))


def _resolve_ground_path(name_or_path) -> Path:
    text = os.fspath(name_or_path)
    looks_like_path = isinstance(name_or_path, Path) or text.endswith(".toml") or os.sep in text or "/" in text
    if not looks_like_path:
        path = PACKAGED_GROUNDS_DIR / f"{text}.toml"
        if not path.is_file():
            raise GroundModelError(
                f"unknown ground {text!r}; available: {', '.join(available_grounds())} "
                f"(or give the path of a .toml file)"
            )
        return path
    path = Path(text)
    if not path.is_file():
        raise GroundModelError(f"{path}: ground file not found")
    return path


def load_ground(name_or_path):
    """Load a ground from a TOML file.

    Parameters
    ----------
    name_or_path : str or os.PathLike
        A bare name (``"peat"``) loads the packaged ``hzd_pin/grounds/<name>.toml``; a path
        (anything with a separator or a ``.toml`` suffix) loads that file.

    Returns
    -------
    CompliantGround or RigidGround
        With ``description`` and ``provenance`` kept as metadata.

    Notes
    -----
    Schema: top-level ``name`` (str), ``kind`` (``"compliant"`` | ``"rigid"``), ``mu``,
    optional ``description`` (str); for compliant ground the tables ``[normal]`` and
    ``[tangential]`` (``model`` + that law's parameters); optional free-form
    ``[provenance]``.  Every missing or unknown key is a :class:`GroundModelError` naming the
    key and the file.
    """
    path = _resolve_ground_path(name_or_path)
    where = path.name
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise GroundModelError(f"{where}: malformed TOML: {' '.join(str(exc).split())}") from None
    except OSError as exc:
        raise GroundModelError(f"{where}: cannot read ground file: {exc.strerror}") from None
    name = _require(data, "name", where)
    if not isinstance(name, str) or not name.strip():
        raise GroundModelError(f"{where}: name must be a non-empty string, got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise GroundModelError(f"{where}: description must be a string, got {description!r}")
    provenance = data.get("provenance", {})
    if not isinstance(provenance, Mapping):
        raise GroundModelError(f"{where}: provenance must be a table, got {provenance!r}")
    kind = _require(data, "kind", where)
    if isinstance(kind, str) and kind in _GAIT_KEYS:
        _reject_unknown(data, set(_GAIT_KEYS[kind]) | set(_TOML_META_KEYS), where)
    body = {k: v for k, v in data.items() if k not in _TOML_META_KEYS}
    return _ground_from_mapping(body, name=name, where=where, description=description, provenance=provenance)


# ----------------------------------------------------------------------------------------
# TOML writing (tomllib cannot write; the schema is flat enough for a small writer)
# ----------------------------------------------------------------------------------------
_BARE_KEY_CHARS = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


def _toml_key(key: str) -> str:
    if key and set(key) <= _BARE_KEY_CHARS:
        return key
    return _toml_string(key)


def _toml_string(text: str) -> str:
    escapes = {'"': '\\"', "\\": "\\\\", "\n": "\\n", "\t": "\\t", "\r": "\\r", "\b": "\\b", "\f": "\\f"}
    out = []
    for ch in text:
        if ch in escapes:
            out.append(escapes[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))  # repr round-trips exactly; 'inf'/'nan' are valid TOML
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise GroundModelError(f"cannot write {type(value).__name__} value {value!r} to TOML")


def _toml_table(lines: list[str], header: str | None, table: Mapping) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, Mapping)}
    subtables = {k: v for k, v in table.items() if isinstance(v, Mapping)}
    if header is not None:
        lines.append("")
        lines.append(f"[{header}]")
    for key, value in scalars.items():
        lines.append(f"{_toml_key(str(key))} = {_toml_value(value)}")
    for key, value in subtables.items():
        sub = _toml_key(str(key)) if header is None else f"{header}.{_toml_key(str(key))}"
        _toml_table(lines, sub, value)


def ground_toml_text(ground, provenance=None, description=None, comment=None) -> str:
    """The TOML text :func:`save_ground_toml` writes (see :func:`load_ground` for the schema)."""
    description = ground.description if description is None else description
    provenance = ground.provenance if provenance is None else provenance
    top: dict[str, Any] = {"name": ground.name, "kind": ground.kind, "mu": float(ground.mu)}
    if description:
        top["description"] = description
    if isinstance(ground, CompliantGround):
        top["normal"] = ground.normal.to_dict()
        top["tangential"] = ground.tangential.to_dict()
    if provenance:
        top["provenance"] = dict(provenance)
    return toml_text(top, comment)


def toml_text(table: Mapping, comment: str | None = None) -> str:
    """A TOML document of ``table`` (scalars, lists of scalars, nested tables; floats written
    to round-trip exactly), after ``comment`` as ``#`` lines."""
    lines: list[str] = [f"# {line}".rstrip() for line in (comment or "").splitlines()]
    _toml_table(lines, None, table)
    return "\n".join(lines) + "\n"


def _atomic_write_text(path, text: str) -> Path:
    with atomic_open(path) as fh:
        fh.write(text)
    return Path(path)


def save_ground_toml(ground, path, provenance=None, description=None, comment=None) -> Path:
    """Write ``ground`` as a TOML ground file, atomically (temp file + ``os.replace``).

    Parameters
    ----------
    ground : CompliantGround or RigidGround
    path : str or os.PathLike
        Destination ``.toml`` file.
    provenance : mapping, optional
        ``[provenance]`` table (scalars, lists of scalars, nested tables); default: the
        ground's own ``provenance``.
    description : str, optional
        Default: the ground's own ``description``.
    comment : str, optional
        Written as ``#`` comment lines at the top of the file.

    Returns
    -------
    pathlib.Path
        The written path.  ``load_ground(path)`` returns an equal ground.
    """
    if not isinstance(ground, tuple(GROUND_KINDS.values())):
        raise GroundModelError(f"save_ground_toml: expected a ground, got {type(ground).__name__}")
    text = ground_toml_text(ground, provenance=provenance, description=description, comment=comment)
    return _atomic_write_text(path, text)


# ----------------------------------------------------------------------------------------
# Human-readable summary
# ----------------------------------------------------------------------------------------
DESCRIBE_WIDTH = 88  # characters per line of describe_ground (a terminal)
_LAW_FORMULAS = {
    ("normal", "silva"): "Fz = K dz + B/delta_max^0.9 dz^0.9 dz_dot   (eq. 1b; may pull)",
    ("normal", "exponential"): "Fz = K exp(eta dz_dot) dz^nu   (eq. 2; never negative)",
    ("normal", "hertz"): "Fz = K dz^nu   (static Hertz)",
    ("tangential", "silva"): "Fx = -(K dx + B/delta_max dz dx_dot)   (eq. 1a)",
}
_PARAM_UNITS = {"K": "", "B": "N s/m", "delta_max": "m", "eta": "s/m", "nu": ""}


def _describe_law(law) -> list[str]:
    units = dict(_PARAM_UNITS)
    if law.model in ("exponential", "hertz"):
        units["K"] = f"N/m^{law.nu:g}"
    else:
        units["K"] = "N/m"
    params = ", ".join(f"{f.name} = {getattr(law, f.name):.6g} {units[f.name]}".rstrip() for f in fields(law))
    return [f"  {law.role:<10}: {law.model}: {_LAW_FORMULAS[(law.role, law.model)]}", f"{'':14}{params}"]


def _describe_provenance(table: Mapping, indent: str) -> list[str]:
    lines = []
    for key, value in table.items():
        if isinstance(value, Mapping):
            lines.append(f"{indent}{key}:")
            lines.extend(_describe_provenance(value, indent + "  "))
        else:
            lines += textwrap.wrap(f"{key} = {value}", DESCRIBE_WIDTH, initial_indent=indent,
                                   subsequent_indent=indent + "    ")
    return lines


def describe_ground(ground) -> str:
    """Multi-line human-readable summary of a ground (for ``hzd-pin ground show NAME``)."""
    lines = [f"ground '{ground.name}' ({ground.kind})"]
    if ground.description:
        lines += textwrap.wrap(" ".join(ground.description.split()), DESCRIBE_WIDTH,
                               initial_indent="  ", subsequent_indent="  ")
    lines.append(f"  mu        : {ground.mu:g}  (no-slip constraint |Fx| <= mu Fz)")
    if isinstance(ground, CompliantGround):
        lines += _describe_law(ground.normal)
        lines += _describe_law(ground.tangential)
        lines += textwrap.wrap(
            "conventions: dz = -z_foot, dz_dot = -zdot_foot, dx = x_foot - x_touchdown, dx_dot = xdot_foot; "
            "force on the foot in world axes (x forward, z up), N; zero for dz <= 0",
            DESCRIBE_WIDTH, initial_indent="  ", subsequent_indent="    ",
        )
    if ground.provenance:
        lines.append("  provenance:")
        lines += _describe_provenance(ground.provenance, "    ")
    return "\n".join(lines)
