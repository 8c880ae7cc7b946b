"""Fit the exponential normal law (2) to Silva's law (1b) by a drop test (Sect. 3.1, Fig. 6).

The paper replaces Silva's normal force (1b), which can pull, by the exponential law (2),
whose parameters ``K_exp``, ``eta``, ``nu`` are fitted so that "the contact
velocity-deformation characteristics produced by both models, starting from identical
initial conditions" agree.  This module makes that procedure concrete and reproducible.

Drop test
---------
A point mass ``m`` (default the robot's 15.04 kg) touches the ground (penetration
``dz = 0``) moving down at ``dz_dot = v0`` and obeys, with ``dz`` positive into the ground,

    m dz_ddot = m g - Fz(dz, dz_dot),

integrated with :func:`scipy.integrate.solve_ivp` (DOP853, ``rtol = 1e-10``).  The contact
phase ends at the separation event ``dz = 0`` with ``dz_dot < 0``; after it the mass flies
ballistically (solved in closed form) and may land again.  Gravity matters: with the
default settings the Silva mass does separate (it rebounds at about -0.12 m/s after
~73 ms), but for slow drops (``v0 <~ 0.37 m/s``) the damper dissipates so much that the
rebound never lifts the mass out of its static sink ``m g / K_z = 2.6 mm``: it rings down
in the ground and settles there.  The fit window is therefore

    [0, T]:  T = first separation time of the *source* (Silva) drop, or ``t_max`` if the
             source never separates.

Default touchdown speed
-----------------------
``v0 = 0.5 m/s``: the whole robot is the point mass, so ``v0`` is the vertical speed of the
centre of mass at touchdown, ``g t_flight / 2`` = 0.49 m/s for a 0.1 s flight phase.  It
also makes the drop consistent with the nominal ``delta_max = 8 mm`` of (1a)-(1b): the
Silva drop's peak penetration is 8.3 mm and its peak force 3.9 body weights (the 1 m/s
foot touchdown speed of human running, applied to the whole 15.04 kg mass, would give
12.8 mm and 7.2 body weights, far outside what the running gait meets).

Residual
--------
Time-matched samples ``t_k = k T / (N - 1)``, ``k = 0..N-1`` (``N = n_samples``) of both
drops, each component scaled by the source's peak over the window::

    r = [ (dz_exp(t_k) - dz_silva(t_k)) / max|dz_silva|,
          (dz_dot_exp(t_k) - dz_dot_silva(t_k)) / max|dz_dot_silva| ] / sqrt(2 N)

so ``sqrt(sum r**2)`` is the RMS relative error of the (dz, dz_dot) trajectory, the
curve of Fig. 6 parametrised by time.  Time matching penalises a wrong contact duration
as well as a wrong shape; if the exponential drop separates inside the window its
ballistic continuation is compared, which keeps the residual continuous in the
parameters.  Unknowns ``x = [ln(K_exp d_ref**nu), eta, nu]``, i.e. ``K_exp`` in log space
shifted by ``nu ln d_ref`` (``d_ref`` = the source's peak penetration): the static force
at ``d_ref`` is far less correlated with ``nu`` than ``K_exp`` itself (with plain ``ln K``
the valley is so flat that different starts agree to only ~1e-5; with this shift to
~1e-8).  Bounds ``eta >= 0`` and ``nu`` in ``[1, 2]`` (from a linear spring to beyond
Hertz's 3/2); solved by
:func:`scipy.optimize.least_squares` (trust-region reflective) from a fixed initial guess
derived from the source law at its peak penetration: ``nu0 = 3/2``, ``K0`` so that both
laws give the same static force there, ``eta0`` so that both give the same damping slope.
No randomness: the same inputs give bit-identical outputs.

Result with the defaults (``peat_silva``, 15.04 kg, 0.5 m/s): ``K_exp = 1.1015e5 N/m**nu``,
``eta = 1.564 s/m``, ``nu = 1.143`` (paper: 1.208), RMS velocity error 2.8e-3 m/s = 0.54 %
of the peak speed, contact time 73.02 ms vs 72.98 ms.  As the paper warns, the parameters
are not intrinsic to the ground: they depend on the drop that defines "similar" (``nu`` =
1.098, 1.143, 1.242, 1.413 for ``v0`` = 0.4, 0.5, 0.7, 1.0 m/s), so keep the drop settings
with the parameters -- the ``[provenance]`` table does.

The packaged ``hzd_pin/grounds/peat.toml`` is the output of :func:`ground_fit_command`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

from . import __version__
from .errors import GroundModelError, OutputError
from .ground import (
    GRAVITY,
    HERTZ_NU,
    PACKAGED_GROUNDS_DIR,
    RUNNER_MASS,
    CompliantGround,
    ExponentialNormal,
    HertzNormal,
    load_ground,
    save_ground_toml,
)

__all__ = [
    "DropTest",
    "DropTrajectory",
    "FitResult",
    "simulate_drop",
    "drop_trajectory",
    "fit_exponential",
    "hertz_reference",
    "ground_fit_command",
    "DEFAULT_TOUCHDOWN_SPEED",
    "NU_BOUNDS",
]

DEFAULT_TOUCHDOWN_SPEED = 0.5  # m/s, CoM vertical speed g*t_flight/2 for a ~0.1 s flight; see module doc
DROP_T_MAX = 0.5  # s, fit window if the source never separates (> 6 periods of sqrt(K_z/m))
DROP_N_SAMPLES = 400  # samples of the fit window (>= 5 per ms of a 73 ms contact)
DROP_RTOL = 1e-10  # relative tolerance of the drop integration (residual noise << fit error)
DROP_ATOL = 1e-13  # absolute tolerance, m and m/s (1e-10 of an 8 mm / 0.5 m/s drop)
DROP_METHOD = "DOP853"  # the drop is mildly stiff at most (omega ~ 60 rad/s); explicit high order
MAX_CONTACTS = 20  # bound on contact/flight alternations in one simulated drop

GENERATED_COMMENT = (
    "Generated by hzd_pin.ground_fit.ground_fit_command(source_name={source!r}): the output of\n"
    "the drop-test fit of eq. (2) (paper Sect. 3.1, Fig. 6).  Do not edit by hand: regenerate\n"
    "it{packaged}."
)  # header of fitted TOML files
PACKAGED_NOTE = " (tests/test_ground_fit.py checks that this file equals a fresh fit)"  # the packaged peat.toml only
NU_BOUNDS = (1.0, 2.0)  # nu from a linear spring to beyond Hertz's 3/2 (paper: 1.208)
ETA_BOUNDS = (0.0, np.inf)  # s/m; eta >= 0 so that (2) dissipates
NU_INITIAL = HERTZ_NU  # initial guess of nu: the Hertz exponent of a point contact
FIT_MAX_NFEV = 400  # residual evaluations allowed to least_squares (converges in far fewer)
FIT_DIFF_STEP = 1e-6  # relative FD step of the Jacobian: >> sqrt(rtol) noise, << parameter scale
FIT_TOL = 1e-12  # ftol = xtol = gtol of least_squares; the drop residual is smooth enough


@dataclass(frozen=True)
class DropTest:
    """Settings of the drop test of Fig. 6.

    Parameters
    ----------
    mass : float
        Point mass, kg (default: the robot's 15.04 kg).
    g : float
        Gravity, m/s^2.
    touchdown_speed : float
        Downward speed at touchdown ``dz_dot(0)``, m/s (> 0); ``dz(0) = 0``.
    t_max : float
        Window length, s, used when the source drop does not separate.
    n_samples : int
        Number of time-matched samples in the window.
    rtol, atol : float
        Tolerances of :func:`scipy.integrate.solve_ivp` (atol in m and m/s).
    """

    mass: float = RUNNER_MASS
    g: float = GRAVITY
    touchdown_speed: float = DEFAULT_TOUCHDOWN_SPEED
    t_max: float = DROP_T_MAX
    n_samples: int = DROP_N_SAMPLES
    rtol: float = DROP_RTOL
    atol: float = DROP_ATOL

    def __post_init__(self):
        for key in ("mass", "g", "touchdown_speed", "t_max", "rtol", "atol"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 < value < math.inf):
                raise GroundModelError(f"drop test: {key} must be finite and > 0, got {value!r}")
            object.__setattr__(self, key, float(value))
        if isinstance(self.n_samples, bool) or not isinstance(self.n_samples, int) or self.n_samples < 10:
            raise GroundModelError(f"drop test: n_samples must be an integer >= 10, got {self.n_samples!r}")


@dataclass(frozen=True)
class DropTrajectory:
    """A simulated drop: piecewise contact (dense output) and ballistic flight segments.

    Attributes
    ----------
    segments : tuple
        ``(t0, t1, kind, data)`` with kind ``"contact"`` (data: ``OdeSolution``) or
        ``"flight"`` (data: take-off speed ``dz_dot`` at ``t0``, m/s).
    t_separation : float or None
        First separation time, s (None if the mass stays in the ground until ``t_end``).
    t_end : float
        End of the simulated interval, s.
    g : float
        Gravity used, m/s^2.
    """

    segments: tuple
    t_separation: float | None
    t_end: float
    g: float

    def __call__(self, t):
        """Penetration (m) and its rate (m/s) at times ``t`` (s, within ``[0, t_end]``)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        dz = np.empty_like(t)
        v = np.empty_like(t)
        done = np.zeros(t.shape, dtype=bool)
        for t0, t1, kind, data in self.segments:
            sel = (~done) & (t <= t1)
            if not sel.any():
                continue
            if kind == "contact":
                y = data(t[sel])
                dz[sel], v[sel] = y[0], y[1]
            else:
                s = t[sel] - t0
                dz[sel] = data * s + 0.5 * self.g * s**2
                v[sel] = data + self.g * s
            done |= sel
        if not done.all():
            raise ValueError(f"drop trajectory sampled beyond t_end = {self.t_end}")
        return dz, v


def drop_trajectory(normal_law, drop: DropTest, t_end: float | None = None) -> DropTrajectory:
    """Integrate the drop test ``m dz_ddot = m g - Fz(dz, dz_dot)`` for one normal law.

    Parameters
    ----------
    normal_law : callable
        ``Fz(dz, dz_dot)`` in N (one of :data:`hzd_pin.ground.NORMAL_LAWS`).
    drop : DropTest
        Mass, gravity, touchdown speed and tolerances.
    t_end : float, optional
        End time, s.  Default: the first separation, or ``drop.t_max`` without one.

    Returns
    -------
    DropTrajectory
    """
    m, g = drop.mass, drop.g

    def rhs(t, y):
        return [y[1], g - float(normal_law(y[0], y[1])) / m]

    def separation(t, y):
        return y[0]

    separation.terminal = True
    separation.direction = -1

    horizon = drop.t_max if t_end is None else float(t_end)
    segments = []
    t, v = 0.0, drop.touchdown_speed
    t_sep = None
    for _ in range(MAX_CONTACTS):
        sol = solve_ivp(
            rhs, (t, horizon), [0.0, v], method=DROP_METHOD, rtol=drop.rtol, atol=drop.atol,
            events=separation, dense_output=True,
        )
        if sol.status < 0:
            raise GroundModelError(f"drop test integration failed: {sol.message}")
        if sol.status == 0:  # reached the horizon in contact
            segments.append((t, horizon, "contact", sol.sol))
            break
        t_off = float(sol.t_events[0][0])
        v_off = float(sol.y_events[0][0][1])  # < 0: moving out of the ground
        segments.append((t, t_off, "contact", sol.sol))
        if t_sep is None:
            t_sep = t_off
            if t_end is None:
                horizon = t_off
                break
        t_land = t_off + 2.0 * abs(v_off) / g
        if t_land >= horizon:
            segments.append((t_off, horizon, "flight", v_off))
            break
        segments.append((t_off, t_land, "flight", v_off))
        t, v = t_land, abs(v_off)
    else:
        raise GroundModelError(f"drop test: more than {MAX_CONTACTS} contacts before t = {horizon} s")
    return DropTrajectory(segments=tuple(segments), t_separation=t_sep, t_end=horizon, g=g)


def simulate_drop(normal_law, drop: DropTest | None = None, t=None):
    """Sampled drop test for plots and tests.

    Parameters
    ----------
    normal_law : callable
        ``Fz(dz, dz_dot)`` in N.
    drop : DropTest, optional
        Default ``DropTest()``.
    t : array_like, optional
        Sample times, s.  Default: ``drop.n_samples`` uniform samples of the law's own
        first contact interval ``[0, t_separation]`` (or ``[0, t_max]``).

    Returns
    -------
    t, dz, dz_dot, Fz : ndarray
        Times (s), penetration (m), its rate (m/s, positive into the ground) and the normal
        force (N, zero in flight).
    """
    drop = DropTest() if drop is None else drop
    if t is None:
        traj = drop_trajectory(normal_law, drop)
        t = np.linspace(0.0, traj.t_end, drop.n_samples)
    else:
        t = np.asarray(t, dtype=float)
        traj = drop_trajectory(normal_law, drop, t_end=float(np.max(t)))
    dz, dz_dot = traj(t)
    return t, dz, dz_dot, np.asarray(normal_law(dz, dz_dot), dtype=float)


@dataclass(frozen=True)
class FitResult:
    """Result of :func:`fit_exponential` (values of eq. (2) and the fit's quality).

    Attributes
    ----------
    K : float
        ``K_exp``, N / m**nu.
    eta : float
        s/m.
    nu : float
        Deformation exponent.
    rms_velocity : float
        RMS of ``dz_dot_exp - dz_dot_silva`` over the window samples, m/s.
    rms_relative : float
        ``rms_velocity`` / peak ``|dz_dot_silva|`` over the window.
    rms_deformation : float
        RMS of ``dz_exp - dz_silva``, m.
    rms_deformation_relative : float
        ``rms_deformation`` / peak ``dz_silva``.
    nfev : int
        Residual evaluations of ``least_squares``.
    success : bool
        ``least_squares`` success flag.
    message : str
        ``least_squares`` message.
    drop : DropTest
        Drop settings.
    window : float
        Fit window ``T``, s (first separation of the source drop, or ``t_max``).
    source_separates : bool
        Whether the source drop separates (else the window is ``t_max``).
    t_separation_source : float or None
        First separation of the source drop, s (None: it stays in the ground).
    t_separation_fit : float or None
        First separation of the fitted drop (its own, not limited to the window), s.
    rebound_speed_source, rebound_speed_fit : float or None
        ``dz_dot`` at those separations, m/s (negative: moving out of the ground).
    peak_penetration : float
        Peak ``dz`` of the source drop, m.
    peak_force : float
        Peak ``Fz`` of the source drop, N.
    initial_guess : tuple
        ``(K0, eta0, nu0)``.
    source : CompliantGround
        The ground fitted to.
    ground : CompliantGround
        Fitted ground: exponential normal law + the source's tangential law and ``mu``.
    """

    K: float
    eta: float
    nu: float
    rms_velocity: float
    rms_relative: float
    rms_deformation: float
    rms_deformation_relative: float
    nfev: int
    success: bool
    message: str
    drop: DropTest
    window: float
    source_separates: bool
    t_separation_source: float | None
    t_separation_fit: float | None
    rebound_speed_source: float | None
    rebound_speed_fit: float | None
    peak_penetration: float
    peak_force: float
    initial_guess: tuple
    source: CompliantGround = field(repr=False)
    ground: CompliantGround = field(repr=False)

    def provenance(self) -> dict[str, Any]:
        """The ``[provenance]`` table recorded in the fitted TOML file."""
        K0, eta0, nu0 = self.initial_guess
        separations = {}  # TOML has no null: keys are left out when the drop never separates
        for key, value in (
            ("t_separation_source_s", self.t_separation_source),
            ("t_separation_fit_s", self.t_separation_fit),
            ("rebound_speed_source_m_per_s", self.rebound_speed_source),
            ("rebound_speed_fit_m_per_s", self.rebound_speed_fit),
        ):
            if value is not None:
                separations[key] = value
        return {
            "method": "least-squares fit of eq. (2) to a drop test in the source normal law "
            "(paper Sect. 3.1, Fig. 6); hzd_pin.ground_fit.fit_exponential",
            "source_ground": self.source.name,
            "residual": "time-matched (dz, dz_dot) at n_samples uniform times over [0, window], "
            "each scaled by the source's peak |dz| resp. |dz_dot| over the window",
            "window": "first separation of the source drop" if self.source_separates else "t_max (no separation)",
            "window_s": self.window,
            "nu_fitted": True,
            "nu_bounds": list(NU_BOUNDS),
            "initial_guess": {"K": K0, "eta": eta0, "nu": nu0},
            "rms_velocity_m_per_s": self.rms_velocity,
            "rms_velocity_relative": self.rms_relative,
            "rms_deformation_m": self.rms_deformation,
            "rms_deformation_relative": self.rms_deformation_relative,
            "source_peak_penetration_m": self.peak_penetration,
            "source_peak_force_N": self.peak_force,
            **separations,
            "nfev": self.nfev,
            "success": self.success,
            "hzd_pin_version": __version__,
            "source_normal": self.source.normal.to_dict(),
            "drop": asdict(self.drop),
        }


def _rebound_speed(traj: DropTrajectory) -> float | None:
    if traj.t_separation is None:
        return None
    return float(traj(traj.t_separation)[1][0])


def _initial_guess(normal_law, dz_ref: float) -> tuple[float, float, float]:
    """``(K0, eta0, nu0)``: eq. (2) with ``nu0 = 3/2`` matching the static force and the
    damping slope ``dFz/d dz_dot`` of ``normal_law`` at ``dz_ref`` and ``dz_dot = 0``."""
    f_static = float(normal_law(dz_ref, 0.0))
    _, slope_v = normal_law.partials(dz_ref, 0.0)
    K0 = f_static / dz_ref**NU_INITIAL
    eta0 = max(float(slope_v) / f_static, 0.0)
    return K0, eta0, NU_INITIAL


def fit_exponential(
    source: CompliantGround,
    drop: DropTest | None = None,
    name: str | None = None,
    description: str | None = None,
) -> FitResult:
    """Fit ``K_exp``, ``eta``, ``nu`` of eq. (2) to the drop test of ``source.normal``.

    Parameters
    ----------
    source : CompliantGround
        Ground whose normal law is reproduced (typically Silva's (1b), ``peat_silva``).
    drop : DropTest, optional
        Drop settings, default ``DropTest()``.
    name : str, optional
        Name of the fitted ground; default ``source.name + "_exp"``.
    description : str, optional
        Description of the fitted ground (a default one is generated).

    Returns
    -------
    FitResult

    Notes
    -----
    See the module docstring for the drop, window and residual.
    """
    drop = DropTest() if drop is None else drop
    if not isinstance(source, CompliantGround):
        raise GroundModelError(f"fit_exponential: source must be a compliant ground, got {type(source).__name__}")
    ref = drop_trajectory(source.normal, drop)
    t = np.linspace(0.0, ref.t_end, drop.n_samples)
    dz_ref, v_ref = ref(t)
    dz_scale = float(np.max(np.abs(dz_ref)))
    v_scale = float(np.max(np.abs(v_ref)))
    norm = math.sqrt(2 * t.size)

    def law_of(x):  # x = [ln(K d_ref**nu), eta, nu], see module docstring
        return ExponentialNormal(K=math.exp(x[0] - x[2] * math.log(dz_scale)), eta=x[1], nu=x[2])

    def residual(x):
        dz, v = drop_trajectory(law_of(x), drop, t_end=ref.t_end)(t)
        return np.concatenate([(dz - dz_ref) / dz_scale, (v - v_ref) / v_scale]) / norm

    K0, eta0, nu0 = _initial_guess(source.normal, dz_scale)
    x0 = np.array([math.log(K0) + nu0 * math.log(dz_scale), eta0, nu0])
    lower = np.array([-np.inf, ETA_BOUNDS[0], NU_BOUNDS[0]])
    upper = np.array([np.inf, ETA_BOUNDS[1], NU_BOUNDS[1]])
    sol = least_squares(
        residual, x0, bounds=(lower, upper), method="trf", diff_step=FIT_DIFF_STEP,
        ftol=FIT_TOL, xtol=FIT_TOL, gtol=FIT_TOL, max_nfev=FIT_MAX_NFEV,
    )
    law = law_of(sol.x)
    dz_fit, v_fit = drop_trajectory(law, drop, t_end=ref.t_end)(t)
    own = drop_trajectory(law, drop)  # the fitted drop's own contact, for the separation time
    rms_v = float(np.sqrt(np.mean((v_fit - v_ref) ** 2)))
    rms_dz = float(np.sqrt(np.mean((dz_fit - dz_ref) ** 2)))
    name = f"{source.name}_exp" if name is None else name
    if description is None:
        description = (
            f"Exponential normal law, eq. (2), fitted by a drop test to the normal law of "
            f"'{source.name}' ({source.normal.model}); tangential law and mu of '{source.name}'. "
            f"Drop: {drop.mass:g} kg point mass, g = {drop.g:g} m/s^2, touchdown at "
            f"{drop.touchdown_speed:g} m/s; RMS velocity error {rms_v:.3g} m/s "
            f"({100 * rms_v / v_scale:.2g} % of the peak speed)."
        )
    partial = FitResult(
        K=law.K, eta=law.eta, nu=law.nu,
        rms_velocity=rms_v, rms_relative=rms_v / v_scale,
        rms_deformation=rms_dz, rms_deformation_relative=rms_dz / dz_scale,
        nfev=int(sol.nfev), success=bool(sol.success), message=str(sol.message),
        drop=drop, window=ref.t_end, source_separates=ref.t_separation is not None,
        t_separation_source=ref.t_separation,
        t_separation_fit=own.t_separation,
        rebound_speed_source=_rebound_speed(ref),
        rebound_speed_fit=_rebound_speed(own),
        peak_penetration=dz_scale,
        peak_force=float(np.max(source.normal(dz_ref, v_ref))),
        initial_guess=(K0, eta0, nu0),
        source=source, ground=None,  # set below: the ground records the provenance
    )
    ground = CompliantGround(
        name=name, mu=source.mu, normal=law, tangential=source.tangential,
        description=description, provenance=partial.provenance(),
    )
    return replace(partial, ground=ground)


def hertz_reference(source: CompliantGround, drop: DropTest | None = None) -> HertzNormal:
    """Static Hertz law (``nu = 3/2``) of Fig. 1: same elastic force as ``source.normal`` at
    the peak penetration of its drop test."""
    drop = DropTest() if drop is None else drop
    _, dz, _, _ = simulate_drop(source.normal, drop)
    d_peak = float(np.max(dz))
    return HertzNormal(K=float(source.normal(d_peak, 0.0)) / d_peak**HERTZ_NU, nu=HERTZ_NU)


DEFAULT_FIT_SOURCE = "peat_silva"  # the literature ground whose fit is the packaged default peat.toml


def ground_fit_command(source_name: str = "peat_silva", output=None, plot_dir=None, drop: DropTest | None = None):
    """``hzd-pin ground fit``: fit eq. (2) to a ground, write the TOML, optionally plot.

    Parameters
    ----------
    source_name : str
        Packaged ground name or path of a TOML file (see :func:`hzd_pin.ground.load_ground`).
    output : str or os.PathLike, optional
        TOML file to write; default the packaged ``hzd_pin/grounds/peat.toml`` (the default
        compliant ground).  The fitted ground is named after the file's stem.
    plot_dir : str or os.PathLike, optional
        If given, write Figs. 1 and 6 (PNG + PDF) there.
    drop : DropTest, optional
        Drop settings, default ``DropTest()``.

    Returns
    -------
    (FitResult, list of pathlib.Path)
        The fit and every file written (the TOML first).
    """
    source = load_ground(source_name)
    if not isinstance(source, CompliantGround):
        raise GroundModelError(f"ground '{source.name}' is {source.kind}; only a compliant ground can be fitted")
    if output is None:
        if str(source_name) != DEFAULT_FIT_SOURCE:
            raise GroundModelError(f"give -o/--output: the default output (the packaged peat.toml) is only "
                                   f"refitted from '{DEFAULT_FIT_SOURCE}'")
        output = PACKAGED_GROUNDS_DIR / "peat.toml"
    output = Path(output)
    if not output.parent.is_dir():
        raise OutputError(f"cannot write {output}: directory {output.parent} does not exist")
    if plot_dir is not None:
        plot_dir = Path(plot_dir)
        if plot_dir.exists() and not plot_dir.is_dir():
            raise OutputError(f"--plot {plot_dir}: not a directory")
        if not plot_dir.parent.is_dir():
            raise OutputError(f"--plot {plot_dir}: directory {plot_dir.parent} does not exist")
    result = fit_exponential(source, drop=drop, name=output.stem)
    paths = []
    if plot_dir is not None:  # plots first: the TOML (the result that matters) is written last
        from .plots_ground import plot_drop_fit, plot_force_deformation

        plot_dir.mkdir(exist_ok=True)
        paths += plot_force_deformation([source, result.ground], plot_dir, drop=result.drop)
        paths += plot_drop_fit(result, plot_dir)
    packaged = PACKAGED_NOTE if output.resolve() == (PACKAGED_GROUNDS_DIR / "peat.toml").resolve() else ""
    comment = GENERATED_COMMENT.format(source=source_name, packaged=packaged)
    paths.insert(0, save_ground_toml(result.ground, output, comment=comment))
    return result, paths
