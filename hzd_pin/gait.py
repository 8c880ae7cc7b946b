"""The gait file (format ``hzd-pin.gait``, version 1): values, reading, writing, checking.

A gait file is the artifact every part of hzd-pin exchanges (``GAIT_FORMAT.md`` is the
contract; this module implements it).  Three layers:

* values -- :class:`Trajectory` (one step sampled densely) and :class:`Gait` (the whole
  file), frozen dataclasses that validate themselves on construction, so that a
  :class:`Gait` in memory is always a writable, well-formed gait;
* I/O -- :func:`gait_to_dict` / :func:`gait_from_dict` (the JSON object) and
  :func:`save_gait` / :func:`load_gait` (the file: UTF-8 JSON, written atomically, floats
  written with ``repr`` so they read back bit for bit).  A file that is not a version-1
  gait file is refused with a one-line :class:`~hzd_pin.errors.GaitFormatError`;
* checks -- :func:`robot_record` / :func:`check_urdf_matches` tie a gait to its URDF by
  SHA-256, and :func:`verify_gait_physics` re-derives, from the sampled trajectory alone
  and a Pinocchio model built straight from the URDF, everything the format promises:
  equations of motion at every sample, the ground law, contact and friction margins,
  periodicity after relabelling (and impact, on rigid ground), phase timing.

The format may only be extended by adding keys: keys this version does not know, at the
top level (:attr:`Gait.extra`) or in ``trajectory`` (:attr:`Trajectory.extra`), are kept and
written back untouched; the free-form objects ``robot``, ``ground``, ``floquet``,
``parameters`` and ``solver`` are kept whole.

Sign convention of ``tau``
--------------------------
``tau[:, i]`` is the torque of the actuator of joint ``robot.joint_names[i]`` about that
URDF joint's own axis, i.e. the Pinocchio generalized force of that joint: ``S^T`` has a
``+1`` in row ``idx_v(joint_names[i])``, column ``i``.  For a URDF whose joints turn about
``-y`` this is the negative of the paper's ``u`` (see ``FiveLinkRobot.joint_signs``); for the
bundled robot (all joints about ``+y``) the two coincide.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .atomic import atomic_open
from .errors import GaitFormatError, GroundModelError
from .ground import ground_from_dict, is_number

__all__ = [
    "ControllerParameters",
    "controller_parameters",
    "FORMAT",
    "VERSION",
    "PHASES",
    "MIN_SAMPLES_PER_PHASE",
    "DEFAULT_TOLERANCE",
    "KINEMATIC_TOLERANCE",
    "COT_RTOL",
    "Trajectory",
    "Gait",
    "PhysicsReport",
    "gait_to_dict",
    "gait_from_dict",
    "save_gait",
    "load_gait",
    "robot_record",
    "urdf_sha256",
    "resolve_urdf_path",
    "check_urdf_matches",
    "verify_gait_physics",
]

FORMAT = "hzd-pin.gait"  # value of the top-level "format" key
VERSION = 1  # the one version this module reads and writes
PHASES = ("ssp", "flight")  # the values of trajectory.phase, in the order they occur
MIN_SAMPLES_PER_PHASE = 200  # GAIT_FORMAT.md: each phase sampled at >= 200 points, ends included

NQ = 7  # Pinocchio nq = nv of the five-link biped on the PX-PZ-RY root
N_TAU = 4  # actuated joints: 2 hips, 2 knees
N_FORCE = 2  # [Fx, Fz] on the stance foot
ROOT_X = 0  # index of the root x translation in q and v
SHA256_HEX_DIGITS = 64

DEFAULT_TOLERANCE = 1e-6  # verify_gait_physics: residual bound of a converged gait (see PhysicsReport)
KINEMATIC_TOLERANCE = 1e-3  # q, v, a vs quadrature of the samples: room for the kink of F at touchdown
COT_RTOL = 1e-3  # cost of transport re-integrated from the samples (trapezoid) vs the file's value
CONTACT_EPS = 1e-300  # m, a penetration "just in contact": the dz -> 0+ limit of a ground law
COT_FLOOR = 1e-12  # denominator floor of the relative cost-of-transport residual (a zero-work gait)

_TRAJECTORY_ARRAYS = {  # key -> number of columns (None: a 1-D array of N samples)
    "t": None,
    "phase": None,
    "q": NQ,
    "v": NQ,
    "a": NQ,
    "tau": N_TAU,
    "force": N_FORCE,
}
_ROBOT_KEYS = ("urdf", "urdf_sha256", "stance_foot", "swing_foot", "joint_names")
_FLOQUET_KEYS = ("multipliers", "max_abs", "method")
_GROUND_KEYS = {"rigid": ("kind", "mu"), "compliant": ("kind", "mu", "normal", "tangential")}
_SCALAR_KEYS = ("speed", "step_length", "t_ssp", "t_flight", "cost_of_transport")
_POSITIVE_KEYS = ("t_ssp", "t_flight")  # durations of phases that hold >= 200 samples each
_OBJECT_KEYS = ("robot", "ground", "floquet", "parameters", "solver")
JSON_INDENT = "  "  # two spaces per nesting level in the written file


# ----------------------------------------------------------------------------------------
# Validation helpers (messages name the key path; callers add the file name)
# ----------------------------------------------------------------------------------------
def _finite_float(value, key: str) -> float:
    if not is_number(value) or not math.isfinite(float(value)):
        raise GaitFormatError(f"'{key}' must be a finite number, got {value!r}")
    return float(value)


def _numeric_array(value, key: str, columns: int | None, n: int | None) -> np.ndarray:
    """A read-only float64 copy of ``value`` of shape (n,) or (n, columns), else raise."""
    expected = "(N,)" if columns is None else f"(N, {columns})"
    if n is not None:
        expected += f" with N = {n} samples" if columns is None else f" = ({n}, {columns})"
    try:
        raw = np.asarray(value)
    except ValueError:  # ragged nested lists
        raise GaitFormatError(f"'{key}' is not a rectangular array; expected shape {expected}") from None
    if raw.dtype.kind not in "iuf":  # not bool, str, object (None), ...
        raise GaitFormatError(f"'{key}' must hold numbers only, got {raw.dtype} values; expected shape {expected}")
    ndim = 1 if columns is None else 2
    if raw.ndim != ndim or (columns is not None and raw.shape[1] != columns) or (n is not None and raw.shape[0] != n):
        raise GaitFormatError(f"'{key}' has shape {raw.shape}; expected {expected}")
    arr = np.array(raw, dtype=np.float64, copy=True)
    bad = ~np.isfinite(arr)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise GaitFormatError(f"'{key}' is not finite at sample {row} (JSON has no NaN/inf)")
    arr.flags.writeable = False
    return arr


def _json_value(value, where: str):
    """A deep copy of ``value`` made of JSON values only: dict (str keys), list, str, int,
    finite float, bool, None.  Tuples and arrays become lists, NumPy scalars Python ones."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise GaitFormatError(f"'{where}' has key {key!r}; JSON object keys are strings")
            out[key] = _json_value(item, f"{where}.{key}" if where else key)
        return out
    if isinstance(value, (list, tuple)):
        return [_json_value(item, f"{where}[{i}]") for i, item in enumerate(value)]
    if isinstance(value, float) and not math.isfinite(value):
        raise GaitFormatError(f"'{where}' is {value!r}; JSON has no NaN/inf")
    if value is not None and not isinstance(value, (bool, int, float, str)):
        raise GaitFormatError(f"'{where}' is a {type(value).__name__}, not a JSON value")
    return value


def _frozen_copy(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, copy=True)
    arr.flags.writeable = False
    return arr


def _check_extra(extra, reserved, key: str) -> dict:
    if not isinstance(extra, Mapping):
        raise GaitFormatError(f"'{key}' must be a mapping of additional keys, got {type(extra).__name__}")
    bad = [k for k in extra if not isinstance(k, str)]
    if bad:
        raise GaitFormatError(f"'{key}' keys must be strings (JSON object keys), got {bad[0]!r}")
    clash = sorted(k for k in extra if k in reserved)
    if clash:
        raise GaitFormatError(f"'{key}' repeats the format's own key '{clash[0]}'; set that field instead")
    return {k: _json_value(v, k if key == "extra" else f"trajectory.{k}") for k, v in extra.items()}


# ----------------------------------------------------------------------------------------
# Values
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Trajectory:
    """One step sampled densely: the single support phase (SSP), then the flight phase.

    Parameters
    ----------
    t : array_like, shape (N,)
        Time from the start of the SSP, s; non-decreasing (a phase-boundary time repeats).
    phase : array_like of str, shape (N,)
        ``"ssp"`` for the first samples, ``"flight"`` for the rest; at least
        :data:`MIN_SAMPLES_PER_PHASE` samples each (both ends of each phase included).
    q, v, a : array_like, shape (N, 7)
        Pinocchio configuration (m, m, rad x5), velocity and acceleration of the URDF on the
        PX-PZ-RY root: ``[x, z, pitch]`` of the URDF root link, then the URDF joints in
        Pinocchio model order.  ``a`` is the acceleration the dynamics produce at the sample.
    tau : array_like, shape (N, 4)
        Actuator torques, N m, columns in ``robot.joint_names`` order (module docstring: sign).
    force : array_like, shape (N, 2)
        Ground force ``[Fx, Fz]`` on the stance foot, world axes, N; zero in flight; for
        rigid ground the contact constraint force.
    extra : mapping, optional
        Additional ``trajectory`` keys of a newer writer, kept untouched (as JSON values).

    Raises
    ------
    GaitFormatError
        A shape, dtype, phase label, phase order or sample count is wrong, a value is not
        finite, or ``t`` decreases.  The message names the key.

    Notes
    -----
    The arrays are stored as read-only float64 copies (``phase`` as a str array).  Equality
    (``==``) is exact, element by element.
    """

    t: np.ndarray
    phase: np.ndarray
    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    tau: np.ndarray
    force: np.ndarray
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        t = _numeric_array(self.t, "trajectory.t", None, None)
        n = t.shape[0]
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "phase", self._check_phase(self.phase, n))
        for key in ("q", "v", "a", "tau", "force"):
            object.__setattr__(self, key, _numeric_array(getattr(self, key), f"trajectory.{key}",
                                                         _TRAJECTORY_ARRAYS[key], n))
        steps = np.diff(t)
        if (steps < 0).any():
            k = int(np.argmax(steps < 0))
            raise GaitFormatError(
                f"'trajectory.t' decreases at sample {k + 1} ({t[k]!r} s -> {t[k + 1]!r} s); "
                f"it must be non-decreasing"
            )
        object.__setattr__(self, "extra", _check_extra(self.extra, _TRAJECTORY_ARRAYS, "trajectory.extra"))

    @staticmethod
    def _check_phase(phase, n: int) -> np.ndarray:
        raw = np.asarray(phase, dtype=object)
        if raw.shape != (n,):
            raise GaitFormatError(f"'trajectory.phase' has shape {raw.shape}; expected (N,) with N = {n} samples")
        for k, label in enumerate(raw):
            if not isinstance(label, str) or label not in PHASES:
                raise GaitFormatError(
                    f"'trajectory.phase' has {label!r} at sample {k}; expected 'ssp' or 'flight'"
                )
        labels = np.array(raw.tolist(), dtype=str)
        is_flight = labels == "flight"
        n_ssp = int((~is_flight).sum())
        if is_flight[:n_ssp].any():
            k = int(np.argmax(is_flight))
            raise GaitFormatError(
                f"'trajectory.phase' is 'ssp' again after 'flight' (first flight sample {k}); "
                f"one step is the SSP, then the flight phase"
            )
        for name, count in (("ssp", n_ssp), ("flight", n - n_ssp)):
            if count < MIN_SAMPLES_PER_PHASE:
                raise GaitFormatError(
                    f"'trajectory' has {count} '{name}' samples; the format needs >= "
                    f"{MIN_SAMPLES_PER_PHASE} per phase (both ends included, the integrator's dense output)"
                )
        labels.flags.writeable = False
        return labels

    # --------------------------------------------------------------- helpers
    @property
    def n_samples(self) -> int:
        """N, the number of samples."""
        return int(self.t.shape[0])

    @property
    def ssp(self) -> np.ndarray:
        """Boolean mask (N,) of the single-support samples."""
        return _frozen_copy(self.phase == "ssp")

    @property
    def flight(self) -> np.ndarray:
        """Boolean mask (N,) of the flight samples."""
        return _frozen_copy(self.phase == "flight")

    def phase_slices(self) -> dict[str, slice]:
        """``{"ssp": slice(0, n_ssp), "flight": slice(n_ssp, N)}`` (phases are contiguous)."""
        n_ssp = int(np.count_nonzero(self.phase == "ssp"))
        return {"ssp": slice(0, n_ssp), "flight": slice(n_ssp, self.n_samples)}

    def __eq__(self, other):
        if not isinstance(other, Trajectory):
            return NotImplemented
        return all(np.array_equal(getattr(self, k), getattr(other, k)) for k in _TRAJECTORY_ARRAYS) and (
            self.extra == other.extra
        )


@dataclass(frozen=True)
class Gait:
    """A gait file in memory: exactly the top-level keys of ``GAIT_FORMAT.md``.

    Parameters
    ----------
    robot : dict
        ``urdf`` (path relative to the project root), ``urdf_sha256`` (hex), ``stance_foot``,
        ``swing_foot`` (frame names), ``joint_names`` (4 actuated URDF joints in ``tau``
        column order: hip stance, hip swing, knee stance, knee swing).  See
        :func:`robot_record`.
    ground : dict
        ``{"kind": "rigid", "mu": ...}`` or ``{"kind": "compliant", "mu": ..., "normal": {...},
        "tangential": {...}}`` (validated by :func:`hzd_pin.ground.ground_from_dict`).
    speed : float
        Target average speed, m/s.
    step_length : float
        Horizontal CoM advance over the step, m.
    t_ssp, t_flight : float
        Phase durations, s (> 0).
    cost_of_transport : float
        Positive mechanical work of the 4 joints over the step / (m g step_length), eq. (17).
    floquet : dict
        ``{"multipliers": [[re, im], ...], "max_abs": float, "method": str}``.
    parameters, solver : dict
        Controller parameters and optimizer record (free-form objects, kept whole).
    trajectory : Trajectory
        The step, sampled.
    extra : dict, optional
        Additional top-level keys (a newer writer's), written back untouched.

    Raises
    ------
    GaitFormatError
        A field has the wrong type or is incomplete; the message names the key.

    Notes
    -----
    The dict fields (and ``extra``) are stored as deep copies made of JSON values (arrays and
    tuples become lists, NumPy scalars Python ones; NaN, inf and other objects are refused),
    so that a gait equals the gait read back from its file.  ``step_duration`` is
    ``t_ssp + t_flight``.
    """

    robot: dict
    ground: dict
    speed: float
    step_length: float
    t_ssp: float
    t_flight: float
    cost_of_transport: float
    floquet: dict
    parameters: dict
    solver: dict
    trajectory: Trajectory
    extra: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        """A summary (the dataclass's own repr printed every trajectory sample)."""
        return (f"Gait({self.ground.get('kind')} ground, {self.speed:g} m/s, CoT {self.cost_of_transport:.5f}, "
                f"step {self.step_length:.3f} m, t_ssp {self.t_ssp:.3f} s, t_flight {self.t_flight:.3f} s, "
                f"max |Lambda| {self.floquet.get('max_abs', float('nan')):.5f}, {len(self.trajectory.t)} samples)")

    def __post_init__(self):
        for key in _OBJECT_KEYS:
            value = getattr(self, key)
            if not isinstance(value, Mapping):
                raise GaitFormatError(f"'{key}' must be an object, got {type(value).__name__}")
            object.__setattr__(self, key, _json_value(value, key))
        for key in _SCALAR_KEYS:
            value = _finite_float(getattr(self, key), key)
            if key in _POSITIVE_KEYS and not value > 0.0:
                raise GaitFormatError(f"'{key}' must be > 0 s, got {value!r}")
            object.__setattr__(self, key, value)
        _check_robot(self.robot)
        _check_ground(self.ground)
        _check_floquet(self.floquet)
        if not isinstance(self.trajectory, Trajectory):
            raise GaitFormatError(f"'trajectory' must be a Trajectory, got {type(self.trajectory).__name__}")
        object.__setattr__(self, "extra", _check_extra(self.extra, _TOP_LEVEL_KEYS, "extra"))

    @property
    def step_duration(self) -> float:
        """``t_ssp + t_flight``, s."""
        return self.t_ssp + self.t_flight


_GAIT_FIELDS = tuple(f.name for f in fields(Gait) if f.name != "extra")
_TOP_LEVEL_KEYS = ("format", "version") + _GAIT_FIELDS  # in the order they are written


def _check_robot(robot: dict) -> None:
    missing = [f"robot.{k}" for k in _ROBOT_KEYS if k not in robot]
    if missing:
        raise GaitFormatError(_missing_message(missing))
    for key in ("urdf", "stance_foot", "swing_foot"):
        if not isinstance(robot[key], str) or not robot[key]:
            raise GaitFormatError(f"'robot.{key}' must be a non-empty string, got {robot[key]!r}")
    sha = robot["urdf_sha256"]
    if not isinstance(sha, str) or len(sha) != SHA256_HEX_DIGITS or any(c not in "0123456789abcdefABCDEF" for c in sha):
        raise GaitFormatError(f"'robot.urdf_sha256' must be {SHA256_HEX_DIGITS} hex digits, got {sha!r}")
    if robot["stance_foot"] == robot["swing_foot"]:
        raise GaitFormatError(f"'robot.stance_foot' and 'robot.swing_foot' are both {robot['stance_foot']!r}")
    names = robot["joint_names"]
    if (not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names)
            or len(names) != N_TAU or len(set(names)) != N_TAU):
        raise GaitFormatError(
            f"'robot.joint_names' must list {N_TAU} distinct joint names [hip stance, hip swing, "
            f"knee stance, knee swing], got {names!r}"
        )
    robot["joint_names"] = list(names)


def _check_ground(ground: dict) -> None:
    if "kind" not in ground:
        raise GaitFormatError(_missing_message(["ground.kind"]))
    kind = ground["kind"]
    if not isinstance(kind, str) or kind not in _GROUND_KEYS:
        raise GaitFormatError(f"'ground.kind' must be one of {', '.join(sorted(_GROUND_KEYS))}, got {kind!r}")
    missing = [f"ground.{k}" for k in _GROUND_KEYS[kind] if k not in ground]
    if missing:
        raise GaitFormatError(_missing_message(missing))
    _ground_law(ground)


def _ground_law(ground: Mapping):
    """The ground object of :mod:`hzd_pin.ground` for the format's keys of ``ground``."""
    known = {k: ground[k] for k in _GROUND_KEYS[ground["kind"]]}  # added keys are not the law's
    try:
        return ground_from_dict(known, name="gait")
    except GroundModelError as exc:
        raise GaitFormatError(f"'ground': {exc}") from None


def _check_floquet(floquet: dict) -> None:
    missing = [f"floquet.{k}" for k in _FLOQUET_KEYS if k not in floquet]
    if missing:
        raise GaitFormatError(_missing_message(missing))
    mult = floquet["multipliers"]
    if not isinstance(mult, (list, tuple)) or not all(
        isinstance(m, (list, tuple)) and len(m) == 2 and all(is_number(x) for x in m) for m in mult
    ):
        raise GaitFormatError(f"'floquet.multipliers' must be a list of [re, im] pairs, got {mult!r}")
    _finite_float(floquet["max_abs"], "floquet.max_abs")
    if not isinstance(floquet["method"], str):
        raise GaitFormatError(f"'floquet.method' must be a string, got {floquet['method']!r}")


class ControllerParameters(NamedTuple):
    """The ``parameters`` of a gait file that rebuild its controller and orbit, checked
    (:func:`controller_parameters`): Bézier coefficients (4, 7) and phase normalisation (2,) of
    each phase, the initial zero-dynamics states (SSP: 6, or 2 on rigid ground; flight: 6)."""

    alpha_ssp: np.ndarray
    alpha_flight: np.ndarray
    xi_ssp: np.ndarray
    xi_flight: np.ndarray
    z_ssp_plus: np.ndarray
    z_flight_plus: np.ndarray


BEZIER_DEGREE = 6  # of the virtual constraints: 7 coefficients per output


def _parameter_array(parameters: Mapping, key: str, shape: tuple) -> np.ndarray:
    value = parameters[key]
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise GaitFormatError(f"'parameters.{key}' must be an array of numbers of shape {shape}") from None
    if arr.shape != shape:
        raise GaitFormatError(f"'parameters.{key}' has shape {arr.shape}; expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise GaitFormatError(f"'parameters.{key}' is not finite (JSON has no NaN/inf)")
    return arr


def controller_parameters(gait: Gait) -> ControllerParameters:
    """The controller's parameters of a gait file (GAIT_FORMAT.md's ``parameters``, written by
    :func:`hzd_pin.gait_builder.gait_parameters`) as arrays of the shapes they must have, and
    each phase normalisation a valid virtual constraint's (a span of at least MIN_PHASE_SPAN); else a one-line
    :class:`GaitFormatError` naming the key.  (The :class:`Gait` container keeps ``parameters``
    whole and free-form; every command that rebuilds the controller reads it through here.)"""
    from .virtual_constraints import VirtualConstraint

    p = gait.parameters
    keys = ControllerParameters._fields
    missing = [k for k in keys if k not in p]
    if missing:
        raise GaitFormatError(f"'parameters' lacks {', '.join(missing)}: cannot rebuild the controller")
    degree = p.get("bezier_degree", BEZIER_DEGREE)
    if degree != BEZIER_DEGREE or isinstance(degree, bool):
        raise GaitFormatError(f"'parameters.bezier_degree' is {degree!r}; this hzd-pin uses degree {BEZIER_DEGREE}")
    n_ssp = 2 if gait.ground.get("kind") == "rigid" else 6
    shapes = {"alpha_ssp": (4, BEZIER_DEGREE + 1), "alpha_flight": (4, BEZIER_DEGREE + 1), "xi_ssp": (2,),
              "xi_flight": (2,), "z_ssp_plus": (n_ssp,), "z_flight_plus": (6,)}
    out = ControllerParameters(*(_parameter_array(p, k, shapes[k]) for k in keys))
    for phase in ("ssp", "flight"):
        try:
            VirtualConstraint(getattr(out, f"alpha_{phase}"), *getattr(out, f"xi_{phase}"))
        except ValueError as exc:
            raise GaitFormatError(f"'parameters.xi_{phase}': {exc}") from None
    return out


def _missing_message(keys) -> str:
    label = "key" if len(keys) == 1 else "keys"
    return f"missing {label} {', '.join(repr(k) for k in keys)} (required by {FORMAT} version {VERSION})"


# ----------------------------------------------------------------------------------------
# dict <-> Gait
# ----------------------------------------------------------------------------------------
def gait_to_dict(gait: Gait) -> dict:
    """The JSON object of a gait: plain dicts, lists, str, int and float.

    Parameters
    ----------
    gait : Gait

    Returns
    -------
    dict
        Keys in the order ``format``, ``version``, the fields of :class:`Gait`, then
        ``gait.extra``; ``trajectory`` as nested lists (``q`` is a list of N lists of 7).
    """
    if not isinstance(gait, Gait):
        raise TypeError(f"gait_to_dict: expected a Gait, got {type(gait).__name__}")
    out: dict[str, Any] = {"format": FORMAT, "version": VERSION}
    for key in _GAIT_FIELDS:
        value = getattr(gait, key)
        if key == "trajectory":
            traj = {k: getattr(value, k).tolist() for k in _TRAJECTORY_ARRAYS}
            traj.update(copy.deepcopy(value.extra))
            out[key] = traj
        else:
            out[key] = copy.deepcopy(value)
    out.update(copy.deepcopy(gait.extra))
    return out


def gait_from_dict(data: Mapping, source: str = "gait") -> Gait:
    """Build a :class:`Gait` from its JSON object, refusing anything but version 1.

    Parameters
    ----------
    data : mapping
        The parsed JSON object.
    source : str, optional
        Name used in error messages (the file name, for :func:`load_gait`).

    Returns
    -------
    Gait
        Top-level keys the format does not define go to ``extra``, ``trajectory`` keys it
        does not define to ``trajectory.extra``.

    Raises
    ------
    GaitFormatError
        One line: not an ``hzd-pin.gait`` object, another version, missing keys (all named),
        a wrong shape (key and expected shape), a phase label other than ``ssp``/``flight``,
        fewer than :data:`MIN_SAMPLES_PER_PHASE` samples in a phase, ``t`` decreasing, ...
    """
    if not isinstance(data, Mapping):
        raise GaitFormatError(
            f"{source} is not an {FORMAT} file (its top level is a JSON {_json_type(data)}, not an object)"
        )
    if "format" not in data:
        raise GaitFormatError(f"{source} is not an {FORMAT} file (it has no 'format' key)")
    if data["format"] != FORMAT:
        raise GaitFormatError(f"{source} is a {data['format']!r} file, not an {FORMAT} file")
    if "version" not in data:
        raise GaitFormatError(f"{source}: {_missing_message(['version'])}")
    version = data["version"]
    if isinstance(version, bool) or version != VERSION or not isinstance(version, int):
        shown = version if isinstance(version, int) and not isinstance(version, bool) else repr(version)
        hint = "; upgrade hzd-pin to read it" if isinstance(shown, int) and shown > VERSION else ""
        raise GaitFormatError(f"{source} is {FORMAT} version {shown}; this hzd-pin reads version {VERSION}{hint}")
    missing = [k for k in _GAIT_FIELDS if k not in data]
    traj = data.get("trajectory")
    if isinstance(traj, Mapping):
        missing += [f"trajectory.{k}" for k in _TRAJECTORY_ARRAYS if k not in traj]
    for key, required in (("robot", _ROBOT_KEYS), ("floquet", _FLOQUET_KEYS), ("ground", ("kind", "mu"))):
        if isinstance(data.get(key), Mapping):
            missing += [f"{key}.{k}" for k in required if k not in data[key]]
    if missing:
        raise GaitFormatError(f"{source}: {_missing_message(missing)}")
    try:
        if not isinstance(traj, Mapping):
            raise GaitFormatError(f"'trajectory' must be an object, got a JSON {_json_type(traj)}")
        trajectory = Trajectory(
            **{k: traj[k] for k in _TRAJECTORY_ARRAYS},
            extra={k: v for k, v in traj.items() if k not in _TRAJECTORY_ARRAYS},
        )
        kwargs = {k: data[k] for k in _GAIT_FIELDS if k != "trajectory"}
        extra = {k: v for k, v in data.items() if k not in _TOP_LEVEL_KEYS}
        return Gait(trajectory=trajectory, extra=extra, **kwargs)
    except GaitFormatError as exc:
        raise GaitFormatError(f"{source}: {exc}") from None


def _json_type(value) -> str:
    names = {dict: "object", list: "array", str: "string", bool: "boolean", type(None): "null"}
    for cls, name in names.items():
        if isinstance(value, cls):
            return name
    return "number" if is_number(value) else type(value).__name__


# ----------------------------------------------------------------------------------------
# JSON text
# ----------------------------------------------------------------------------------------
def _json_scalar(value, where: str) -> str:
    if isinstance(value, np.generic):
        value = value.item()
    if value is not None and not isinstance(value, (bool, int, float, str)):
        raise GaitFormatError(f"cannot write '{where}': {type(value).__name__} is not a JSON value")
    try:
        # json writes floats with float.__repr__: the shortest string that reads back bit for bit.
        return json.dumps(value, allow_nan=False, ensure_ascii=False)
    except ValueError:
        raise GaitFormatError(f"cannot write '{where}' = {value!r}: JSON has no NaN/inf") from None


def _is_container(value) -> bool:
    return isinstance(value, (Mapping, list, tuple, np.ndarray))


def _iter_json(value, where: str, level: int = 0):
    """Yield the JSON text of ``value``: objects one key a line, arrays of scalars on one line,
    arrays of arrays (the N x 7 matrices) one row a line."""
    pad, inner = JSON_INDENT * level, JSON_INDENT * (level + 1)
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, Mapping):
        if not value:
            yield "{}"
            return
        yield "{\n"
        for i, (key, item) in enumerate(value.items()):
            if not isinstance(key, str):
                raise GaitFormatError(f"cannot write '{where}': key {key!r} is not a string")
            path = f"{where}.{key}" if where else key
            yield f"{inner}{_json_scalar(key, path)}: "
            yield from _iter_json(item, path, level + 1)
            yield ",\n" if i < len(value) - 1 else "\n"
        yield pad + "}"
    elif isinstance(value, (list, tuple)):
        if not any(_is_container(item) for item in value):
            yield "[" + ", ".join(_json_scalar(item, f"{where}[{i}]") for i, item in enumerate(value)) + "]"
            return
        yield "[\n"
        for i, item in enumerate(value):
            yield inner
            yield from _iter_json(item, f"{where}[{i}]", level + 1)
            yield ",\n" if i < len(value) - 1 else "\n"
        yield pad + "]"
    else:
        yield _json_scalar(value, where)


def save_gait(gait: Gait, path) -> Path:
    """Write a gait file: UTF-8 JSON, atomically.

    Parameters
    ----------
    gait : Gait
    path : str or os.PathLike
        Destination file; its directory must exist.

    Returns
    -------
    pathlib.Path
        ``path``.  ``load_gait(path) == gait``, floats bit for bit.

    Raises
    ------
    GaitFormatError
        A dict field was changed after construction to hold something JSON cannot represent
        (NaN, inf, a non-string key, an arbitrary object); nothing is written.

    Notes
    -----
    The text is written to a temporary file in the same directory, flushed to disk, then
    moved onto ``path`` with ``os.replace``: a reader sees the old file or the new one,
    never a partial file, and an exception (or interrupt) during writing leaves ``path``
    as it was and no temporary file behind.  ``format`` and ``version`` come first.
    """
    text_chunks = _iter_json(gait_to_dict(gait), "")
    path = Path(path)
    with atomic_open(path) as fh:
        for chunk in text_chunks:
            fh.write(chunk)
        fh.write("\n")
    return path


class _NonFiniteConstant(ValueError):
    pass


def _refuse_constant(name: str):
    raise _NonFiniteConstant(name)


def load_gait(path) -> Gait:
    """Read a gait file written by :func:`save_gait` (or anyone following GAIT_FORMAT.md).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    Gait

    Raises
    ------
    GaitFormatError
        One line, starting with the path: unreadable, not UTF-8, not JSON (with the line of
        the error), not an ``hzd-pin.gait`` file, another version, or malformed (see
        :func:`gait_from_dict`).
    """
    source = os.fspath(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise GaitFormatError(f"{source}: cannot read gait file: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise GaitFormatError(
            f"{source}: not a UTF-8 text file (byte {exc.start}); a gait file is UTF-8 JSON"
        ) from None
    try:
        data = json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as exc:
        raise GaitFormatError(f"{source}: not a JSON file (line {exc.lineno}: {exc.msg})") from None
    except _NonFiniteConstant as exc:
        raise GaitFormatError(f"{source}: not a JSON file ({exc} is not a JSON number)") from None
    return gait_from_dict(data, source=source)


# ----------------------------------------------------------------------------------------
# Robot record
# ----------------------------------------------------------------------------------------
def _default_project_root() -> Path:
    """The directory holding the ``hzd_pin`` package (the repository root in a checkout)."""
    return Path(__file__).resolve().parent.parent


def urdf_sha256(path) -> str:
    """Hex SHA-256 of a file's bytes (64 lower-case hex digits)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _urdf_path_of(robot) -> Path:
    if isinstance(robot, (str, os.PathLike)):
        return Path(robot)
    path = getattr(robot, "urdf_path", None)
    if path is None:
        raise TypeError(f"expected a robot with a urdf_path or a URDF path, got {type(robot).__name__}")
    return Path(path)


def robot_record(robot, stance_foot: str = "foot1", project_root=None) -> dict:
    """The gait file's ``robot`` object for a step on ``stance_foot``.

    Parameters
    ----------
    robot : FiveLinkRobot
    stance_foot : str, optional
        Frame name of the foot in contact during the SSP (``"foot1"`` or ``"foot2"``).
    project_root : path-like, optional
        The URDF path is written relative to this directory when the URDF lies inside it,
        absolute otherwise.  Default: the directory holding the ``hzd_pin`` package.

    Returns
    -------
    dict
        ``{"urdf", "urdf_sha256", "stance_foot", "swing_foot", "joint_names"}`` with
        ``joint_names = robot.actuated_joint_names(stance)``.

    Raises
    ------
    ValueError
        ``stance_foot`` is not one of the robot's feet.
    """
    feet = [leg.foot for leg in robot.legs]
    if stance_foot not in feet:
        raise ValueError(f"unknown stance foot {stance_foot!r}; valid: {', '.join(feet)}")
    stance = feet.index(stance_foot) + 1
    swing_foot = feet[2 - stance]
    urdf = Path(robot.urdf_path).resolve()
    root = Path(_default_project_root() if project_root is None else project_root).resolve()
    try:
        shown = urdf.relative_to(root).as_posix()
    except ValueError:  # outside the project: keep it absolute
        shown = urdf.as_posix()
    return {
        "urdf": shown,
        "urdf_sha256": urdf_sha256(urdf),
        "stance_foot": stance_foot,
        "swing_foot": swing_foot,
        "joint_names": list(robot.actuated_joint_names(stance)),
    }


def resolve_urdf_path(gait: Gait, project_root=None) -> Path:
    """Where the gait's URDF is: ``robot.urdf`` if absolute, else joined to ``project_root``
    (default: the repository root of a checkout) -- or, when not there, to the installed package
    (which ships the bundled robot as ``hzd_pin/robot/``: a non-editable install has no
    repository root).  :func:`check_urdf_matches` then compares the file's SHA-256.

    Raises
    ------
    GaitFormatError
        The file does not exist.
    """
    path = Path(gait.robot["urdf"])
    root = Path(_default_project_root() if project_root is None else project_root)
    candidates = [path] if path.is_absolute() else [root / path, Path(__file__).resolve().parent / path]
    existing = [full for full in candidates if full.is_file()]
    if existing:  # the one the gait was made with, if both are there
        return next((full for full in existing if urdf_sha256(full) == gait.robot.get("urdf_sha256")), existing[0])
    raise GaitFormatError(
        f"the gait's URDF {gait.robot['urdf']} is not found (looked for {' and '.join(map(str, candidates))}); "
        "put that file there, or write its absolute path into the gait file's robot.urdf")


def check_urdf_matches(gait: Gait, robot) -> None:
    """Refuse a robot whose URDF is not the one the gait was made for.

    Parameters
    ----------
    gait : Gait
    robot : FiveLinkRobot or path-like
        The robot (its ``urdf_path``) or the URDF file.

    Raises
    ------
    GaitFormatError
        The SHA-256 of the URDF's bytes differs from ``gait.robot["urdf_sha256"]``.
    """
    path = _urdf_path_of(robot)
    try:
        actual = urdf_sha256(path)
    except OSError as exc:
        raise GaitFormatError(f"cannot read URDF {path}: {exc.strerror}") from None
    expected = gait.robot["urdf_sha256"].lower()
    if actual != expected:
        raise GaitFormatError(
            f"URDF {path} does not match the gait: the gait was made for another robot "
            f"({gait.robot['urdf']}, sha256 {expected[:12]}...; this file has {actual[:12]}...); "
            f"use the URDF the gait was optimized for, or re-optimize"
        )


# ----------------------------------------------------------------------------------------
# Physics verification
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PhysicsReport:
    """What :func:`verify_gait_physics` measured; every residual is a maximum over samples.

    Attributes
    ----------
    ground_kind : str
        ``"compliant"`` or ``"rigid"``.
    n_samples : int
    weight : float
        m g of the URDF, N: the scale of the force tolerances in :meth:`failures`.
    eom_residual : float
        ``|M a + h - S^T tau - J^T force|_inf / max(|M a|_inf, |h|_inf, 1)`` (dimensionless).
    eom_worst_sample : int
        Sample of ``eom_residual``.
    ground_law_residual : float or None
        Compliant ground: ``|force - F_law(dx, dz, dx_dot, dz_dot)|_inf`` over the SSP, N.
    stance_foot_speed : float or None
        Rigid ground: ``|[xdot, zdot]|_inf`` of the stance foot over the SSP, m/s.
    flight_force : float
        ``|force|_inf`` over the flight phase (must be zero), N.
    ground_penetration : float
        Deepest penetration ``max(0, -z)`` of a foot out of contact (swing foot over the
        step, stance foot in flight), m.
    event_height : float
        ``|z|`` of the feet at the contact events: the stance foot at touchdown (first
        sample) and take-off (last SSP sample), the landing foot at the last sample, m.
    min_normal_force : float
        ``min Fz`` over the SSP (unilateral contact: >= 0), N.
    friction_margin : float
        ``max(|Fx| - mu Fz)`` over the SSP (friction cone: <= 0), N.
    periodicity_q, periodicity_v : float
        ``|P(x_end) - x_0|_inf`` of positions (m, rad) and velocities (m/s, rad/s), P the
        relabelling and shift by ``-step_length`` in x, after the impact on rigid ground.
    timing_residual : float
        Largest of ``|t_0|``, ``|t - t_ssp|`` at both phase-boundary samples and
        ``|t_N - t_ssp - t_flight|``, s.
    speed_residual : float
        ``|step_length / (t_ssp + t_flight) - speed|``, m/s.
    step_length_residual : float
        ``|x_CM(t_N) - x_CM(t_0) - step_length|``, m.
    kinematic_residual : float
        Defect of ``q, v, a`` as one sampled solution within each phase (Hermite quadrature
        for ``q``, Simpson's rule for ``v``), relative to ``h max|v|`` resp. ``h max|a|``, and
        the jump of ``q``, ``v`` at the phase boundary (dimensionless; see
        :func:`_kinematic_residual`).
    cost_of_transport_sampled : float
        eq. (17) re-integrated (trapezoid) from ``tau`` and the joint velocities: the sum over
        the 4 joints of their positive work, over ``m g step_length`` (inf if that is 0).
    cost_of_transport_residual : float
        ``|sampled - gait.cost_of_transport| / max(|gait.cost_of_transport|, COT_FLOOR)``.
    """

    ground_kind: str
    n_samples: int
    weight: float
    eom_residual: float
    eom_worst_sample: int
    ground_law_residual: float | None
    stance_foot_speed: float | None
    flight_force: float
    ground_penetration: float
    event_height: float
    min_normal_force: float
    friction_margin: float
    periodicity_q: float
    periodicity_v: float
    timing_residual: float
    speed_residual: float
    step_length_residual: float
    kinematic_residual: float
    cost_of_transport_sampled: float
    cost_of_transport_residual: float

    def failures(self, tol: float = DEFAULT_TOLERANCE, kinematic_tol: float = KINEMATIC_TOLERANCE,
                 cot_rtol: float = COT_RTOL) -> list[str]:
        """The checks that fail, one line each (empty when the gait passes).

        Parameters
        ----------
        tol : float, optional
            Bound on ``eom_residual`` (dimensionless), on the kinematic residuals in their SI
            units (m, rad, m/s, rad/s, s), and, times :attr:`weight`, on the force checks.
        kinematic_tol : float, optional
            Bound on ``kinematic_residual``.
        cot_rtol : float, optional
            Bound on ``cost_of_transport_residual``.
        """
        force_tol = tol * self.weight
        checks = [
            ("equations of motion", self.eom_residual, tol, f"(worst sample {self.eom_worst_sample})"),
            ("ground law", self.ground_law_residual, force_tol, "N"),
            ("stance foot speed (rigid)", self.stance_foot_speed, tol, "m/s"),
            ("force in flight", self.flight_force, force_tol, "N"),
            ("ground penetration", self.ground_penetration, tol, "m"),
            ("foot height at touchdown, take-off, landing", self.event_height, tol, "m"),
            ("unilateral contact (-min Fz)", -self.min_normal_force, force_tol, "N"),
            ("friction cone (|Fx| - mu Fz)", self.friction_margin, force_tol, "N"),
            ("periodicity of q", self.periodicity_q, tol, "m, rad"),
            ("periodicity of v", self.periodicity_v, tol, "m/s, rad/s"),
            ("phase timing", self.timing_residual, tol, "s"),
            ("speed", self.speed_residual, tol, "m/s"),
            ("step length", self.step_length_residual, tol, "m"),
            ("sampled kinematics", self.kinematic_residual, kinematic_tol, ""),
            ("cost of transport", self.cost_of_transport_residual, cot_rtol, "relative"),
        ]
        return [
            f"{name}: {value:.3e} > {bound:.3e} {unit}".rstrip()
            for name, value, bound, unit in checks
            if value is not None and not value <= bound  # a NaN fails too
        ]

    def passed(self, tol: float = DEFAULT_TOLERANCE, kinematic_tol: float = KINEMATIC_TOLERANCE,
               cot_rtol: float = COT_RTOL) -> bool:
        """True when no check fails (see :meth:`failures`)."""
        return not self.failures(tol, kinematic_tol, cot_rtol)


@dataclass
class _Kinematics:
    """Per-sample quantities of the verifier (private scratch)."""

    eom: np.ndarray  # (N,) relative EOM residual
    stance_pos: np.ndarray  # (N, 2) world [x, z] of the stance foot, m
    stance_vel: np.ndarray  # (N, 2) m/s
    swing_pos: np.ndarray  # (N, 2)


def _model_for(gait: Gait, robot, project_root):
    """The Pinocchio model of the gait's URDF on the format's composite root (checked)."""
    # Imported here so that reading and writing gait files does not load Pinocchio.
    import pinocchio as pin

    from .robot import planar_composite_model

    path = resolve_urdf_path(gait, project_root) if robot is None else _urdf_path_of(robot)
    check_urdf_matches(gait, path)
    model = planar_composite_model(path)
    if model.nq != NQ or model.nv != NQ:
        raise GaitFormatError(f"URDF {path.name} gives nq = {model.nq}, nv = {model.nv} on the planar root; "
                              f"the format needs {NQ}")
    for key in ("stance_foot", "swing_foot"):
        if not model.existFrame(gait.robot[key]):
            raise GaitFormatError(f"'robot.{key}' {gait.robot[key]!r} is not a frame of URDF {path.name}")
    joints = []
    for name in gait.robot["joint_names"]:
        if not model.existJointName(name) or model.joints[model.getJointId(name)].nv != 1:
            raise GaitFormatError(f"'robot.joint_names': {name!r} is not a 1-DoF joint of URDF {path.name}")
        joints.append(model.joints[model.getJointId(name)])
    return pin, model, np.array([j.idx_q for j in joints]), np.array([j.idx_v for j in joints])


def _sample_kinematics(pin, model, gait: Gait, S: np.ndarray) -> _Kinematics:
    data = model.createData()
    traj = gait.trajectory
    stance = model.getFrameId(gait.robot["stance_foot"])
    swing = model.getFrameId(gait.robot["swing_foot"])
    n = traj.n_samples
    out = _Kinematics(np.empty(n), np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2)))
    rows = [0, 2]  # world x and z of a 3-D vector
    for k in range(n):
        q, v, a = traj.q[k], traj.v[k], traj.a[k]
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T  # Pinocchio fills the upper triangle
        h = pin.nonLinearEffects(model, data, q, v)
        J = pin.computeFrameJacobian(model, data, q, stance, pin.LOCAL_WORLD_ALIGNED)[rows]
        Ma = M @ a
        residual = Ma + h - S.T @ traj.tau[k] - J.T @ traj.force[k]
        scale = max(np.abs(Ma).max(), np.abs(h).max(), 1.0)
        out.eom[k] = np.abs(residual).max() / scale
        pin.forwardKinematics(model, data, q, v)
        pin.updateFramePlacements(model, data)
        out.stance_pos[k] = data.oMf[stance].translation[rows]
        out.swing_pos[k] = data.oMf[swing].translation[rows]
        out.stance_vel[k] = pin.getFrameVelocity(model, data, stance, pin.LOCAL_WORLD_ALIGNED).linear[rows]
    return out


def _impact(pin, model, q: np.ndarray, v: np.ndarray, foot: str) -> np.ndarray:
    """Inelastic impact of a point foot: ``v+ = v- - M^-1 J^T (J M^-1 J^T)^-1 J v-`` (J: x, z rows)."""
    data = model.createData()
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    J = pin.computeFrameJacobian(model, data, q, model.getFrameId(foot), pin.LOCAL_WORLD_ALIGNED)[[0, 2]]
    Minv_Jt = np.linalg.solve(M, J.T)
    return v - Minv_Jt @ np.linalg.solve(J @ Minv_Jt, J @ v)


def _relabel(x: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Swap the stance and swing joints: entries idx[0] <-> idx[1], idx[2] <-> idx[3]."""
    y = x.copy()
    y[idx[[0, 1, 2, 3]]] = x[idx[[1, 0, 3, 2]]]
    return y


def _kinematic_residual(traj: Trajectory) -> float:
    """How far ``q, v, a`` are from being one solution sampled, within each phase.

    ``q`` against the cubic-Hermite quadrature of ``v, a`` over each interval (error
    O(h^5)), relative to ``h max|v|``; ``v`` against Simpson's rule for uneven spacing over
    each pair of intervals (error O(h^4)), relative to ``h max|a|``; a repeated time inside a
    phase must repeat the state; and ``q, v`` must not jump at the phase boundary.  The
    take-off sample (last of the SSP) is left out of the quadratures: ``a`` may jump there
    (a law discontinuous at ``dz = 0``, see :func:`_ground_law_residual`).
    """
    vscale = max(np.abs(traj.v).max(), 1.0)
    ascale = max(np.abs(traj.a).max(), 1.0)
    worst = 0.0
    slices = traj.phase_slices()
    for name, sl in slices.items():
        stop = sl.stop - 1 if name == "ssp" else sl.stop
        t, q, v, a = (x[sl.start:stop] for x in (traj.t, traj.q, traj.v, traj.a))
        h = np.diff(t)[:, None]
        repeated = h[:, 0] == 0.0
        if repeated.any():  # the state must not move
            worst = max(worst, np.abs(np.diff(q, axis=0)[repeated]).max(), np.abs(np.diff(v, axis=0)[repeated]).max())
        ok = ~repeated
        dq = q[1:] - q[:-1] - h / 2 * (v[1:] + v[:-1]) - h**2 / 12 * (a[:-1] - a[1:])
        if ok.any():
            worst = max(worst, (np.abs(dq[ok]) / (h[ok] * vscale)).max())
        h0, h1 = h[:-1], h[1:]
        pair = ok[:-1] & ok[1:]
        if pair.any():
            h0, h1 = h0[pair], h1[pair]
            a0, a1, a2 = a[:-2][pair], a[1:-1][pair], a[2:][pair]
            simpson = (h0 + h1) / 6 * ((2 - h1 / h0) * a0 + (h0 + h1) ** 2 / (h0 * h1) * a1 + (2 - h0 / h1) * a2)
            dv = v[2:][pair] - v[:-2][pair] - simpson
            worst = max(worst, (np.abs(dv) / ((h0 + h1) * ascale)).max())
    last, first = slices["ssp"].stop - 1, slices["flight"].start
    jump = max(np.abs(traj.q[first] - traj.q[last]).max(), np.abs(traj.v[first] - traj.v[last]).max())
    return float(max(worst, jump))


def _ground_law_residual(ground, pos: np.ndarray, vel: np.ndarray, force: np.ndarray) -> float:
    """``max |force - F_law|_inf`` over the SSP (N), ``pos``/``vel`` the stance foot's (n, 2).

    At the two event samples (touchdown, take-off) ``dz`` is zero up to round-off, where a
    law may jump (Silva's tangential spring: ``Fx = -K dx`` for ``dz -> 0+``, 0 for ``dz <=
    0``); there the force may equal either one-sided limit.
    """
    def law(dz):
        fx, fz = ground.force(pos[:, 0] - pos[0, 0], dz, vel[:, 0], -vel[:, 1])
        return np.column_stack([np.broadcast_to(fx, np.shape(fz)), fz])

    dz = -pos[:, 1]
    err = np.abs(force - law(dz)).max(axis=1)
    for side in (np.minimum(dz, 0.0), np.maximum(dz, CONTACT_EPS)):  # no contact / in contact
        err[[0, -1]] = np.minimum(err[[0, -1]], np.abs(force - law(side)).max(axis=1)[[0, -1]])
    return float(err.max())


def _sampled_cost_of_transport(traj: Trajectory, iv: np.ndarray, weight: float, step_length: float) -> float:
    power = np.maximum(traj.tau * traj.v[:, iv], 0.0)  # positive mechanical power of each joint, W
    work = 0.0
    for sl in traj.phase_slices().values():
        t, p = traj.t[sl], power[sl]
        work += float(np.sum((t[1:] - t[:-1])[:, None] * (p[1:] + p[:-1]) / 2))
    return work / (weight * step_length) if step_length != 0.0 else math.inf


def verify_gait_physics(gait: Gait, robot=None, project_root=None) -> PhysicsReport:
    """Check the physics of a gait from its samples and the URDF alone (GAIT_FORMAT.md).

    The model is built with Pinocchio straight from the URDF on the format's
    ``JointModelComposite`` (PX, PZ, RY) root (:func:`hzd_pin.robot.planar_composite_model`),
    not through the dynamics of :class:`hzd_pin.robot.FiveLinkRobot`: an independent
    cross-check of the model layer that wrote the gait.

    Parameters
    ----------
    gait : Gait
    robot : FiveLinkRobot or path-like, optional
        The robot (its URDF is used) or the URDF; default: ``gait.robot["urdf"]`` relative
        to ``project_root``.  Either way its SHA-256 must match the gait's.
    project_root : path-like, optional
        See :func:`resolve_urdf_path`.

    Returns
    -------
    PhysicsReport
        Checks, with ``S^T`` the +1 map of ``tau`` onto the velocity indices of
        ``robot.joint_names`` and ``J`` the world-aligned x, z rows of the stance foot frame:

        * equations of motion ``M(q) a + h(q, v) = S^T tau + J(q)^T force`` at every sample;
        * compliant ground: ``force`` equals the ground law at the stance foot's
          ``dz = -z``, ``dz_dot = -zdot``, ``dx = x - x_touchdown`` (x at the first SSP
          sample), ``dx_dot = xdot`` over the SSP; rigid ground: stance foot at rest in the
          SSP; both: zero force in flight, no foot out of contact below the ground,
          touchdown, take-off and landing at ``z = 0``;
        * unilateral contact (``min Fz``) and friction cone (``max |Fx| - mu Fz``) in the SSP;
        * periodicity: the last sample (after the landing impact on rigid ground, see
          :func:`_impact`), legs relabelled and shifted by ``-step_length`` in x, equals the
          first;
        * timing and averages: boundary times vs ``t_ssp``, ``t_ssp + t_flight``;
          ``step_length / step duration`` vs ``speed``; CoM advance vs ``step_length``;
          ``cost_of_transport`` re-integrated;
        * the samples as a solution: ``v`` integrates to ``q``, ``a`` to ``v`` (quadrature).

    Raises
    ------
    GaitFormatError
        The URDF is missing or is not the gait's (SHA-256), or a frame or joint named in
        ``robot`` is not in it.
    """
    pin, model, iq, iv = _model_for(gait, robot, project_root)
    traj = gait.trajectory
    S = np.zeros((N_TAU, model.nv))
    S[np.arange(N_TAU), iv] = 1.0
    kin = _sample_kinematics(pin, model, gait, S)
    data = model.createData()
    weight = float(pin.computeTotalMass(model) * np.linalg.norm(model.gravity.linear))

    slices = traj.phase_slices()
    ssp, flight = slices["ssp"], slices["flight"]
    force_ssp = traj.force[ssp]
    ground = _ground_law(gait.ground)
    ground_law_residual = stance_foot_speed = None
    if gait.ground["kind"] == "compliant":
        ground_law_residual = _ground_law_residual(ground, kin.stance_pos[ssp], kin.stance_vel[ssp], force_ssp)
    else:
        stance_foot_speed = float(np.abs(kin.stance_vel[ssp]).max())
    flight_force = float(np.abs(traj.force[flight]).max())
    penetration = max(float(-kin.swing_pos[:, 1].min()), float(-kin.stance_pos[flight, 1].min()), 0.0)
    events = max(abs(float(kin.stance_pos[0, 1])), abs(float(kin.stance_pos[ssp.stop - 1, 1])),
                 abs(float(kin.swing_pos[-1, 1])))
    mu = float(gait.ground["mu"])

    q_end, v_end = traj.q[-1], traj.v[-1]
    if gait.ground["kind"] == "rigid":
        v_end = _impact(pin, model, q_end, v_end, gait.robot["swing_foot"])
    q_next, v_next = _relabel(q_end, iq), _relabel(v_end, iv)
    q_next[ROOT_X] -= gait.step_length

    t = traj.t
    timing = max(abs(t[0]), abs(t[ssp.stop - 1] - gait.t_ssp), abs(t[flight.start] - gait.t_ssp),
                 abs(t[-1] - gait.step_duration))
    x_com = [float(pin.centerOfMass(model, data, traj.q[k])[0]) for k in (0, -1)]
    cot = _sampled_cost_of_transport(traj, iv, weight, gait.step_length)
    return PhysicsReport(
        ground_kind=gait.ground["kind"],
        n_samples=traj.n_samples,
        weight=weight,
        eom_residual=float(kin.eom.max()),
        eom_worst_sample=int(kin.eom.argmax()),
        ground_law_residual=ground_law_residual,
        stance_foot_speed=stance_foot_speed,
        flight_force=flight_force,
        ground_penetration=penetration,
        event_height=events,
        min_normal_force=float(force_ssp[:, 1].min()),
        friction_margin=float((np.abs(force_ssp[:, 0]) - mu * force_ssp[:, 1]).max()),
        periodicity_q=float(np.abs(q_next - traj.q[0]).max()),
        periodicity_v=float(np.abs(v_next - traj.v[0]).max()),
        timing_residual=float(timing),
        speed_residual=abs(gait.step_length / gait.step_duration - gait.speed),
        step_length_residual=abs(x_com[1] - x_com[0] - gait.step_length),
        kinematic_residual=_kinematic_residual(traj),
        cost_of_transport_sampled=cot,
        cost_of_transport_residual=abs(cot - gait.cost_of_transport) / max(abs(gait.cost_of_transport), COT_FLOOR),
    )
