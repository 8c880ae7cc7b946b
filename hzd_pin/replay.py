"""Replay of running steps in meshcat: a browser animation of a gait or a closed-loop simulation.

A leaf module (nothing in the library imports it).  Three layers:

* runs -- :class:`Run`, consecutive steps of the biped in world coordinates, in the layout of
  the simulator's ``SIM.npz`` (format ``hzd-pin.sim`` version 1): Pinocchio ``q``, ``v`` on
  the planar root, ``tau`` in model joint order, the ground force on each foot, the stance
  foot and phase of every sample.  :func:`chain_gait` builds one from a gait file's single
  step (each next step relabelled -- the physical leg that was swing becomes stance -- and
  shifted forward by ``step_length``); :func:`read_simulation` reads a ``SIM.npz``;
  :func:`load_run` takes either file.
* scene -- :func:`build_replay` draws, into any ``meshcat.Visualizer``: the robot from the
  URDF's visuals (Pinocchio's visual model, ``pin.buildModelsFromUrdf``; shapes converted with
  the conventions of Pinocchio's ``MeshcatVisualizer`` -- importing ``pinocchio.visualize``
  costs 2.4 s, it pulls in trimesh), the ground as a slightly transparent slab (brown:
  compliant, grey: rigid; a foot below ``z = 0`` stays visible), one ground-reaction-force
  arrow per foot (shown while it carries load), the CoM trace, and a
  ``meshcat.animation.Animation`` with one track per URDF link with visuals.
* output -- :func:`export_html` writes meshcat's own static export (``Visualizer.static_html``,
  three.js bundle inlined, scene commands as ``data:`` URLs: works offline) atomically;
  :func:`serve_replay` runs meshcat's server on 127.0.0.1 only and waits for Ctrl-C.

Camera and framing
------------------
meshcat's default camera looks along -x, edge-on to the sagittal plane.  The replay puts it on
the robot's right (-y), looking along +y with z up, so x (forward) runs left to right.  The
orbit controls of the viewer always look at the scene origin, so instead of moving the camera
the replay moves the world: the node ``/meshcat/hzd`` holding everything is animated by
``-(x_follow(t), 0, LOOK_HEIGHT)``, with ``x_follow`` the CoM's horizontal position smoothed
over one step.  The runner stays framed while the ground, its tick marks and the CoM trace
slide past.

Live server
-----------
meshcat 0.3.2's ``meshcat-server`` binds its ZeroMQ socket to 127.0.0.1 but its web server
(tornado ``Application.listen(port)`` without an address) to every interface, 0.0.0.0 and
[::].  :func:`run_loopback_server` is meshcat's own ``ZMQWebSocketBridge`` with that listener
pinned to 127.0.0.1; :func:`start_loopback_server` starts it as a subprocess.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .atomic import atomic_open
from .errors import GaitFormatError, HzdPinError, OutputError, SimulationFormatError

__all__ = [
    "SIM_FORMAT",
    "SIM_VERSION",
    "SIM_KEYS",
    "FOOT_FRAMES",
    "DEFAULT_GAIT_STEPS",
    "SimulationFormatError",
    "Run",
    "chain_gait",
    "read_simulation",
    "load_run",
    "ReplayOptions",
    "ReplayScene",
    "offline_visualizer",
    "build_replay",
    "export_html",
    "ExportResult",
    "run_loopback_server",
    "start_loopback_server",
    "serve_replay",
    "LOOPBACK",
]

# --------------------------------------------------------------------------- run layout
SIM_FORMAT = "hzd-pin.sim"  # value of the "format" key of a SIM.npz
SIM_VERSION = 1  # the one version this reader takes
SIM_KEYS = (  # every key of a version-1 SIM.npz (the simulator's contract)
    "format", "version", "gait_json", "ground_json", "urdf", "t", "q", "v", "tau", "joint_names",
    "force", "contact_x", "stance", "phase", "step_index", "step_t_start", "step_t_end",
    "step_distance", "step_speed", "step_length", "step_peak_fz", "step_slipped", "fell", "perturb",
    "seed", "kp", "kd", "ground_kind",
)
STEP_KEYS = ("step_t_start", "step_t_end", "step_distance", "step_speed", "step_length", "step_peak_fz",
             "step_slipped")  # one entry per step
FOOT_FRAMES = ("foot1", "foot2")  # foot index 0/1 of `stance` and of force[:, i]
NQ = 7  # Pinocchio nq = nv on the planar root
N_TAU = 4  # actuated joints
PHASE_SSP, PHASE_FLIGHT = 0, 1  # values of `phase`
ROOT_X = 0  # index of the root's x translation in q
DEFAULT_GAIT_STEPS = 4  # steps replayed from a gait file when --steps is not given
ZIP_MAGIC = b"PK\x03\x04"  # an .npz is a zip archive


@dataclass(frozen=True, eq=False)
class Run:
    """Consecutive steps of the biped in world coordinates (the ``SIM.npz`` layout).

    Attributes
    ----------
    source : str
        The file it was read from.
    kind : {"gait", "simulation"}
    gait : hzd_pin.gait.Gait
        The gait file (for a simulation: its reference gait, ``gait_json``).
    ground : dict
        The ground object of the gait format (for a simulation: ``ground_json``, the ground
        it ran on).
    urdf : pathlib.Path
    t : ndarray, shape (N,)
        Time, s, non-decreasing (a boundary time may repeat).
    q, v : ndarray, shape (N, 7)
        Pinocchio configuration and velocity on the planar root, world frame, legs not
        relabelled (x keeps advancing).
    tau : ndarray, shape (N, 4)
        Actuator torques, N m, columns in ``joint_names`` order.
    joint_names : tuple of str
        The 4 actuated URDF joints (Pinocchio model order).
    force : ndarray, shape (N, 2, 2)
        Ground force ``[Fx, Fz]`` on foot1 and foot2, world axes, N.
    stance : ndarray of int, shape (N,)
        Foot index (0: foot1, 1: foot2) of the stance foot of the sample's step.
    phase : ndarray of int, shape (N,)
        0: single support, 1: flight.
    step_index : ndarray of int, shape (N,)
    step_t_start, step_t_end : ndarray, shape (n_steps,)
        Time of each step's touchdown and of its end (landing), s; ``step_t_end`` may be NaN
        for a step a fall left unfinished.
    fell : bool
        The simulation ended with a fall (always False for a gait).
    leg_joints : tuple
        ``((hip, knee) of foot1's leg, (hip, knee) of foot2's leg)``, URDF joint names.
    extra : dict
        The simulation's other keys (``perturb``, ``seed``, ``kp``, ``kd``, per-step arrays...).
    """

    source: str
    kind: str
    gait: object
    ground: dict
    urdf: Path
    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    joint_names: tuple
    force: np.ndarray
    stance: np.ndarray
    phase: np.ndarray
    step_index: np.ndarray
    step_t_start: np.ndarray
    step_t_end: np.ndarray
    fell: bool = False
    leg_joints: tuple = ()
    extra: dict = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.step_t_start.shape[0])

    @property
    def mu(self) -> float:
        """Friction coefficient of the ground."""
        return float(self.ground["mu"])

    @property
    def label(self) -> str:
        """Short name for legends: file stem, ground kind, kind."""
        return f"{Path(self.source).stem} ({self.ground['kind']}, {self.kind})"

    def first_steps(self, n: int) -> Run:
        """The run cut to its first ``n`` steps (``1 <= n <= n_steps``)."""
        if not 1 <= n <= self.n_steps:
            raise HzdPinError(f"{self.source} holds {self.n_steps} step(s); cannot take {n}")
        keep = self.step_index < n
        cut = {k: getattr(self, k)[keep] for k in ("t", "q", "v", "tau", "force", "stance", "phase", "step_index")}
        return replace(self, step_t_start=self.step_t_start[:n], step_t_end=self.step_t_end[:n], **cut)

    def stance_force(self) -> np.ndarray:
        """``[Fx, Fz]`` on the stance foot of each sample, (N, 2), N."""
        return self.force[np.arange(self.n_samples), self.stance]

    def joint_column(self, name: str) -> int:
        """Column of joint ``name`` in ``tau``; its angle and rate are ``q, v[:, 3 + column]``
        (``joint_names`` is the model order)."""
        return self.joint_names.index(name)


def _frozen(arr, dtype=float) -> np.ndarray:
    out = np.array(arr, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


def _model_joint_names(robot) -> tuple:
    model = robot.model
    return tuple(model.names[j] for j in range(robot.first_joint, model.njoints))


def _leg_joints(robot) -> tuple:
    """``((hip, knee) of foot1's leg, (hip, knee) of foot2's leg)``."""
    legs = {leg.foot: (leg.hip, leg.knee) for leg in robot.legs}
    return tuple(legs[foot] for foot in FOOT_FRAMES)


def chain_gait(gait, n_steps: int, robot, source: str = "gait") -> Run:
    """``n_steps`` consecutive steps of a gait file's periodic orbit, in world coordinates.

    Step ``j`` is the file's step with, for odd ``j``, the stance and swing joints swapped
    (the physical leg that was the swing leg becomes the stance leg) and, for every ``j``,
    ``x`` shifted by ``j * step_length`` and ``t`` by ``j * (t_ssp + t_flight)``.  By the
    format's periodicity the end of step ``j`` is the start of step ``j + 1`` (up to the
    landing impact's velocity jump on rigid ground): both samples are kept, at one time.

    Parameters
    ----------
    gait : hzd_pin.gait.Gait
    n_steps : int
        >= 1.
    robot : hzd_pin.robot.FiveLinkRobot
        The gait's robot (its legs map stance/swing roles to URDF joints and feet).
    source : str, optional
        Recorded as :attr:`Run.source`.

    Returns
    -------
    Run
    """
    if n_steps < 1:
        raise HzdPinError(f"the number of steps must be >= 1, got {n_steps}")
    traj = gait.trajectory
    names = list(gait.robot["joint_names"])  # [hip stance, hip swing, knee stance, knee swing]
    stance0 = FOOT_FRAMES.index(gait.robot["stance_foot"]) if gait.robot["stance_foot"] in FOOT_FRAMES else None
    if stance0 is None or gait.robot["swing_foot"] != FOOT_FRAMES[1 - stance0]:
        raise GaitFormatError(f"{source}: 'robot.stance_foot'/'swing_foot' must be {' and '.join(FOOT_FRAMES)}")
    expected = robot.actuated_joint_names(stance0 + 1)
    if names != expected:
        raise GaitFormatError(f"{source}: 'robot.joint_names' {names} are not [hip, hip, knee, knee] of the "
                              f"stance and swing legs of {gait.robot['stance_foot']} ({expected})")
    model_names = _model_joint_names(robot)
    iq = np.array([robot.model.joints[robot.model.getJointId(n)].idx_q for n in names])
    swap = np.arange(NQ)
    swap[iq] = iq[[1, 0, 3, 2]]  # q'[hip st] = q[hip sw], ... (the gait format's relabelling)
    swapped_names = [names[i] for i in (1, 0, 3, 2)]
    n = traj.n_samples
    duration = gait.t_ssp + gait.t_flight
    parts = {k: [] for k in ("t", "q", "v", "tau", "force", "stance", "phase", "step_index")}
    for j in range(n_steps):
        odd = j % 2 == 1
        q = traj.q[:, swap] if odd else traj.q.copy()
        v = traj.v[:, swap] if odd else traj.v.copy()
        q[:, ROOT_X] += j * gait.step_length
        roles = swapped_names if odd else names
        tau = np.zeros((n, N_TAU))
        for c, name in enumerate(roles):
            tau[:, model_names.index(name)] = traj.tau[:, c]
        stance = 1 - stance0 if odd else stance0
        force = np.zeros((n, 2, 2))
        force[:, stance] = traj.force
        parts["t"].append(traj.t + j * duration)
        parts["q"].append(q)
        parts["v"].append(v)
        parts["tau"].append(tau)
        parts["force"].append(force)
        parts["stance"].append(np.full(n, stance))
        parts["phase"].append(np.where(traj.phase == "flight", PHASE_FLIGHT, PHASE_SSP))
        parts["step_index"].append(np.full(n, j))
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    starts = np.arange(n_steps) * duration
    return Run(
        source=source, kind="gait", gait=gait, ground=dict(gait.ground), urdf=Path(robot.urdf_path),
        t=_frozen(arrays["t"]), q=_frozen(arrays["q"]), v=_frozen(arrays["v"]), tau=_frozen(arrays["tau"]),
        joint_names=model_names, force=_frozen(arrays["force"]), stance=_frozen(arrays["stance"], int),
        phase=_frozen(arrays["phase"], int), step_index=_frozen(arrays["step_index"], int),
        step_t_start=_frozen(starts), step_t_end=_frozen(starts + duration), leg_joints=_leg_joints(robot),
    )


# ------------------------------------------------------------------------- SIM.npz reader
def _scalar(data, key: str, source: str):
    arr = data[key]
    if arr.shape != ():
        raise SimulationFormatError(f"{source}: '{key}' must be a scalar, got shape {arr.shape}")
    return arr.item()


def _array(data, key: str, shape: tuple, source: str, kind: str = "f") -> np.ndarray:
    arr = data[key]
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise SimulationFormatError(f"{source}: '{key}' has shape {arr.shape}; expected {want}")
    if kind == "f" and arr.dtype.kind not in "iuf":
        raise SimulationFormatError(f"{source}: '{key}' must hold numbers, got {arr.dtype}")
    if kind == "i" and arr.dtype.kind not in "iu":
        raise SimulationFormatError(f"{source}: '{key}' must hold integers, got {arr.dtype}")
    if kind == "f" and not np.isfinite(arr).all():
        raise SimulationFormatError(f"{source}: '{key}' is not finite")
    return arr


def read_simulation(path) -> Run:
    """Read a closed-loop simulation (``SIM.npz``, format ``hzd-pin.sim`` version 1).

    Keys (``np.savez``): ``format``, ``version``, ``gait_json`` (the reference gait, JSON
    text), ``ground_json`` (the ground object, JSON text), ``urdf`` (absolute path), ``t``
    (N,), ``q``, ``v`` (N, 7) world coordinates not relabelled, ``tau`` (N, 4) in model joint
    order, ``joint_names`` (4,), ``force`` (N, 2, 2) ``[Fx, Fz]`` on foot1/foot2,
    ``contact_x`` (N, 2), ``stance``, ``phase``, ``step_index`` (N,) int, the per-step
    arrays ``step_t_start``, ``step_t_end``, ``step_distance``, ``step_speed``,
    ``step_length``, ``step_peak_fz``, ``step_slipped``, and the scalars ``fell``,
    ``perturb``, ``seed``, ``kp``, ``kd``, ``ground_kind``.

    Raises
    ------
    SimulationFormatError
        One line: not a zip/npz, another format or version, missing keys (all named), a
        wrong shape, a value out of range, pickled objects.
    """
    from .gait import check_urdf_matches, gait_from_dict
    from .ground import ground_from_dict

    source = os.fspath(path)
    try:
        npz = np.load(source, allow_pickle=False)
    except OSError as exc:
        raise SimulationFormatError(f"{source}: cannot read simulation file: {exc}") from None
    except (ValueError, zipfile.BadZipFile) as exc:
        raise SimulationFormatError(f"{source}: not an {SIM_FORMAT} .npz file ({exc})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise SimulationFormatError(f"{source}: not an {SIM_FORMAT} .npz file (a single .npy array)")
    with npz:
        try:
            data = {k: npz[k] for k in npz.files}
        except ValueError as exc:  # object arrays need pickle
            raise SimulationFormatError(f"{source}: not an {SIM_FORMAT} file: {exc}") from None
    if "format" not in data:
        raise SimulationFormatError(f"{source} is not an {SIM_FORMAT} file (it has no 'format' key)")
    fmt = _scalar(data, "format", source)
    if fmt != SIM_FORMAT:
        raise SimulationFormatError(f"{source} is a {fmt!r} file, not an {SIM_FORMAT} file")
    if "version" not in data:
        raise SimulationFormatError(f"{source}: missing key 'version' (required by {SIM_FORMAT})")
    version = _scalar(data, "version", source)
    if isinstance(version, bool) or not isinstance(version, int) or version != SIM_VERSION:
        hint = "; upgrade hzd-pin to read it" if isinstance(version, int) and version > SIM_VERSION else ""
        raise SimulationFormatError(f"{source} is {SIM_FORMAT} version {version!r}; this hzd-pin reads "
                                    f"version {SIM_VERSION}{hint}")
    missing = [k for k in SIM_KEYS if k not in data]
    if missing:
        raise SimulationFormatError(f"{source}: missing key{'s' if len(missing) > 1 else ''} "
                                    f"{', '.join(repr(k) for k in missing)} (required by {SIM_FORMAT} "
                                    f"version {SIM_VERSION})")
    t = _array(data, "t", (None,), source)
    n = t.shape[0]
    if n < 2:
        raise SimulationFormatError(f"{source}: 't' has {n} sample(s); a simulation has at least 2")
    if (np.diff(t) < 0).any():
        raise SimulationFormatError(f"{source}: 't' decreases at sample {int(np.argmax(np.diff(t) < 0)) + 1}")
    q = _array(data, "q", (n, NQ), source)
    v = _array(data, "v", (n, NQ), source)
    tau = _array(data, "tau", (n, N_TAU), source)
    force = _array(data, "force", (n, 2, 2), source)
    _array(data, "contact_x", (n, 2), source, kind="any")
    stance = _array(data, "stance", (n,), source, kind="i")
    phase = _array(data, "phase", (n,), source, kind="i")
    step_index = _array(data, "step_index", (n,), source, kind="i")
    n_steps = data["step_t_start"].shape[0] if data["step_t_start"].ndim == 1 else -1
    for key in STEP_KEYS:  # only the touchdown times must be finite (a fall may leave a step unfinished)
        _array(data, key, (n_steps,), source, kind="f" if key == "step_t_start" else "any")
    if n_steps < 1:
        raise SimulationFormatError(f"{source}: the simulation holds no step")
    for key, arr, valid in (("stance", stance, (0, 1)), ("phase", phase, (PHASE_SSP, PHASE_FLIGHT))):
        if not np.isin(arr, valid).all():
            raise SimulationFormatError(f"{source}: '{key}' must hold only {valid}, got {sorted(set(arr.tolist()))}")
    if step_index.min() < 0 or step_index.max() >= n_steps or (np.diff(step_index) < 0).any():
        raise SimulationFormatError(f"{source}: 'step_index' must be non-decreasing in [0, {n_steps})")
    names = data["joint_names"]
    if names.shape != (N_TAU,) or names.dtype.kind != "U":
        raise SimulationFormatError(f"{source}: 'joint_names' must be {N_TAU} strings, got {names.dtype} {names.shape}")
    urdf = Path(str(_scalar(data, "urdf", source)))
    if not urdf.is_file():
        raise SimulationFormatError(f"{source}: the simulation's URDF {urdf} is not found")
    try:
        gait = gait_from_dict(json.loads(str(_scalar(data, "gait_json", source))), source=f"{source}: gait_json")
        ground = json.loads(str(_scalar(data, "ground_json", source)))
        ground_from_dict(ground, name="simulation")
    except json.JSONDecodeError as exc:
        raise SimulationFormatError(f"{source}: 'gait_json'/'ground_json' is not JSON: {exc}") from None
    except HzdPinError as exc:
        raise SimulationFormatError(f"{source}: {exc}") from None
    if not isinstance(ground, dict) or "mu" not in ground or "kind" not in ground:
        raise SimulationFormatError(f"{source}: 'ground_json' must be a ground object with 'kind' and 'mu'")
    try:
        check_urdf_matches(gait, urdf)
    except GaitFormatError as exc:
        raise SimulationFormatError(f"{source}: {exc}") from None
    extra = {k: data[k].item() if data[k].shape == () else data[k] for k in
             ("perturb", "seed", "kp", "kd", "ground_kind", "contact_x", "step_distance", "step_speed",
              "step_length", "step_peak_fz", "step_slipped")}
    return Run(
        source=source, kind="simulation", gait=gait, ground=ground, urdf=urdf,
        t=_frozen(t), q=_frozen(q), v=_frozen(v), tau=_frozen(tau), joint_names=tuple(str(s) for s in names),
        force=_frozen(force), stance=_frozen(stance, int), phase=_frozen(phase, int),
        step_index=_frozen(step_index, int), step_t_start=_frozen(data["step_t_start"]),
        step_t_end=_frozen(np.asarray(data["step_t_end"], float)), fell=bool(_scalar(data, "fell", source)),
        extra=extra,
    )


def load_run(path, steps: int | None = None, robot=None) -> tuple[Run, object]:
    """A gait file (chained into ``steps`` steps) or a ``SIM.npz`` (its first ``steps``).

    Parameters
    ----------
    path : path-like
        ``GAIT.json`` (``hzd-pin.gait``) or ``SIM.npz`` (``hzd-pin.sim``), told apart by
        content (an .npz is a zip archive), not by name.
    steps : int, optional
        Gait: number of steps (default :data:`DEFAULT_GAIT_STEPS`); simulation: the first
        ``steps`` steps (default: all; more than it holds is an error).
    robot : FiveLinkRobot, optional
        Reused when its URDF is the run's.

    Returns
    -------
    (Run, FiveLinkRobot)
    """
    from .gait import check_urdf_matches, load_gait, resolve_urdf_path
    from .robot import FiveLinkRobot

    if steps is not None and steps < 1:
        raise HzdPinError(f"--steps must be >= 1, got {steps}")
    source = os.fspath(path)
    try:
        with open(source, "rb") as fh:
            magic = fh.read(len(ZIP_MAGIC))
    except OSError as exc:
        raise HzdPinError(f"{source}: cannot read: {exc.strerror}") from None
    if magic == ZIP_MAGIC:
        run = read_simulation(source)
        if robot is None or Path(robot.urdf_path).resolve() != run.urdf.resolve():
            robot = FiveLinkRobot(run.urdf)
        if run.joint_names != _model_joint_names(robot):
            raise SimulationFormatError(f"{source}: 'joint_names' {list(run.joint_names)} are not the actuated "
                                        f"joints of {run.urdf.name} in model order {list(_model_joint_names(robot))}")
        run = replace(run, leg_joints=_leg_joints(robot))
        if steps is not None:
            run = run.first_steps(steps)
        return run, robot
    if source.endswith(".npz"):  # named as a simulation but not a zip archive: not the gait file it would be read as
        raise SimulationFormatError(f"{source}: not an hzd-pin.sim archive (an .npz is a zip file; this one is not)")
    gait = load_gait(source)
    urdf = resolve_urdf_path(gait)
    check_urdf_matches(gait, urdf)
    if robot is None or Path(robot.urdf_path).resolve() != urdf.resolve():
        robot = FiveLinkRobot(urdf)
    return chain_gait(gait, DEFAULT_GAIT_STEPS if steps is None else steps, robot, source=source), robot


# ------------------------------------------------------------------------------- scene
LOOPBACK = "127.0.0.1"  # the only address the live server listens on
ROOT = "hzd"  # meshcat node holding the whole replay (animated: it follows the runner)
LOOK_HEIGHT = 0.45  # m, height of the point the camera looks at (about the runner's mid-height)
CAMERA_DISTANCE = 1.15  # m, camera to the sagittal plane: the 0.83 m robot fills ~45 % of the frame height
CAMERA_ELEVATION = 0.12  # m, camera above the look point: a slight downward view shows the ground's top
KEY_INTERVAL = 0.004  # s of motion between keyframes: 31 over a 0.12 s stance, 0.06 rad at 15 rad/s
FORCE_SCALE = 1e-3  # m of arrow per N of ground force (415 N peak of the bundled gait -> 0.42 m)
FORCE_VISIBLE = 1e-6  # N; below this normal force the foot's arrow is hidden
ARROW_RADIUS = 0.008  # m, shaft of the force arrow
ARROW_HEAD = (0.04, 0.02)  # m, length and radius of the arrow's cone
ARROW_Y = -0.12  # m, arrows drawn just in front of the near leg (camera side, -y)
GROUND_COLORS = {"compliant": 0x7B5230, "rigid": 0x8C8C8C}  # brown peat, grey rigid floor
GROUND_OPACITY = 0.55  # slab see-through: a foot below z = 0 remains visible
GROUND_THICKNESS = 0.12  # m
GROUND_WIDTH = 0.6  # m, extent along y
GROUND_MARGIN = 1.5  # m of ground before the first and after the last sample
TICK_SPACING = 0.25  # m between tick marks on the ground's front edge (forward progress)
TICK_DEPTH = 0.04  # m
COM_COLOR = 0xD62728  # red CoM trace and marker
COM_MARKER_RADIUS = 0.018  # m
FORCE_COLOR = 0x2CA02C  # green force arrows
LINE_COLOR = 0x303030  # ground edges and tick marks
MIN_SCALE = 1e-6  # scale of a zero-length arrow shaft (a singular transform would not render)
BACKGROUND = ([1.0, 1.0, 1.0], [0.82, 0.86, 0.92])  # top, bottom: a light sky, the robot stands out
LOOP_REPETITIONS = 1_000_000  # the animation loops ("forever")
# rotation about x by +90 deg: three.js's y axis (cylinders, cones) onto the URDF's z axis
Y_TO_Z = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])


@dataclass(frozen=True)
class ReplayOptions:
    """What the replay draws and how fast it plays.

    Attributes
    ----------
    speed_factor : float
        Playback speed relative to real time (0.25: four times slower); > 0.
    key_interval : float
        Seconds of motion between keyframes (the viewer interpolates between them).
    force_scale : float
        Arrow length per newton, m/N.
    autoplay : bool
        Start playing when the page opens (False: show the first keyframe, press play).
    robot, ground, forces, com : bool
        Layers to draw (all by default).
    """

    speed_factor: float = 1.0
    key_interval: float = KEY_INTERVAL
    force_scale: float = FORCE_SCALE
    autoplay: bool = True
    robot: bool = True
    ground: bool = True
    forces: bool = True
    com: bool = True

    def __post_init__(self):
        for key in ("speed_factor", "key_interval", "force_scale"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise HzdPinError(f"--{key.replace('_', '-')} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class ReplayScene:
    """What :func:`build_replay` drew.

    Attributes
    ----------
    animation : meshcat.animation.Animation
    link_paths : dict
        URDF link name -> meshcat path of its animated node.
    key_times : ndarray
        Motion time of each keyframe, s (from the first sample).
    fps : float
        Keyframes per second of playback (``speed_factor / key interval``).
    duration : float
        Playback duration, s (motion duration / ``speed_factor``).
    n_steps : int
    """

    animation: object
    link_paths: dict
    key_times: np.ndarray
    fps: float
    duration: float
    n_steps: int


def _import_meshcat():
    """``import meshcat`` (lazily: the module loads without it), silencing the DeprecationWarning
    of meshcat 0.3.2's ``import zmq.eventloop.ioloop`` (pyzmq >= 17)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import meshcat
        import meshcat.servers.zmqserver
    return meshcat


class _ReplyCatcher:
    """Stands in for the bridge's ZeroMQ socket: keeps the last reply."""

    def __init__(self):
        self.reply = None

    def send(self, data: bytes):
        self.reply = data


class _OfflineWindow:
    """meshcat's server logic (``ZMQWebSocketBridge.handle_zmq``: scene tree, static export)
    run in-process without sockets, as the window of a ``meshcat.Visualizer``.

    ``Visualizer.static_html()`` then returns exactly what ``meshcat-server`` would send for
    the same commands (tested against a live server).
    """

    def __init__(self):
        _import_meshcat()
        from meshcat.servers.tree import SceneTree
        from meshcat.servers.zmqserver import ZMQWebSocketBridge

        bridge = ZMQWebSocketBridge.__new__(ZMQWebSocketBridge)  # no __init__: it binds sockets
        bridge.tree = SceneTree()
        bridge.websocket_pool = set()
        bridge.zmq_socket = _ReplyCatcher()
        self._bridge = bridge

    def _call(self, frames) -> bytes:
        self._bridge.zmq_socket.reply = None
        self._bridge.handle_zmq(frames)
        return self._bridge.zmq_socket.reply

    def send(self, command):
        import umsgpack

        data = command.lower()
        reply = self._call([data["type"].encode("utf-8"), data["path"].encode("utf-8"), umsgpack.packb(data)])
        if reply != b"ok":
            raise RuntimeError(f"meshcat rejected {data['type']} at {data['path']}: {reply!r}")

    def get_scene(self) -> str:
        return self._call([b"get_scene"]).decode("utf-8")


def offline_visualizer():
    """A ``meshcat.Visualizer`` that records the scene in-process (no server, no port)."""
    return _import_meshcat().Visualizer(window=_OfflineWindow())


def _visual_model(urdf: Path, robot):
    """Pinocchio model on the PX-PZ-RY composite root and its visual model (same q layout)."""
    import pinocchio as pin

    root = pin.JointModelComposite()
    for joint in (pin.JointModelPX(), pin.JointModelPZ(), pin.JointModelRY()):
        root.addJoint(joint)
    try:
        model, _, visual = pin.buildModelsFromUrdf(str(urdf), package_dirs=[str(urdf.parent)],
                                                   root_joint=root, root_joint_name="root")
    except (RuntimeError, ValueError) as exc:
        raise HzdPinError(f"cannot load the visuals of {urdf.name}: {str(exc).splitlines()[0]}") from None
    names = tuple(model.names[j] for j in range(2, model.njoints))
    if model.nq != robot.nq or names != _model_joint_names(robot):
        raise HzdPinError(f"visual model of {urdf.name} does not match the robot's joints {names}")
    return model, visual


def _box(geom):
    import meshcat.geometry as mg
    return mg.Box(2.0 * np.asarray(geom.halfSide, float)), False


def _sphere(geom):
    import meshcat.geometry as mg
    return mg.Sphere(float(geom.radius)), False


def _cylinder(geom):
    import meshcat.geometry as mg
    return mg.Cylinder(2.0 * float(geom.halfLength), float(geom.radius)), True


def _cone(geom):
    import meshcat.geometry as mg
    return mg.Cylinder(2.0 * float(geom.halfLength), radiusTop=0.0, radiusBottom=float(geom.radius)), True


def _ellipsoid(geom):
    import meshcat.geometry as mg
    return mg.Ellipsoid(np.asarray(geom.radii, float)), False


# coal shape class name -> meshcat geometry and whether its axis is three.js's y (URDF: z).
SHAPES = {"Box": _box, "Sphere": _sphere, "Cylinder": _cylinder, "Cone": _cone, "Ellipsoid": _ellipsoid}
# mesh file suffix -> meshcat geometry class name (loaded from the file, drawn as is)
MESH_FILES = {".stl": "StlMeshGeometry", ".obj": "ObjMeshGeometry", ".dae": "DaeMeshGeometry"}


def _meshcat_geometry(geom):
    """meshcat geometry of a Pinocchio visual, and whether it needs the y -> z rotation
    (three.js cylinders and cones stand along y, URDF ones along z; as Pinocchio's
    ``MeshcatVisualizer`` does)."""
    import meshcat.geometry as mg

    suffix = Path(geom.meshPath).suffix.lower() if geom.meshPath else ""
    if suffix in MESH_FILES and Path(geom.meshPath).is_file():
        return getattr(mg, MESH_FILES[suffix]).from_file(geom.meshPath), False
    shape = type(geom.geometry).__name__
    if shape not in SHAPES:
        raise HzdPinError(f"cannot draw visual '{geom.name}' of the URDF: {shape} is not supported "
                          f"(shapes: {', '.join(SHAPES)}; mesh files: {', '.join(MESH_FILES)})")
    return SHAPES[shape](geom.geometry)


def _rgb(color) -> int:
    r, g, b = (round(255 * float(c)) for c in color[:3])
    return (r << 16) + (g << 8) + b


def _pose(rotation_y: float = 0.0, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Homogeneous 4 x 4: rotation about +y by ``rotation_y`` (rad), then translation."""
    c, s = math.cos(rotation_y), math.sin(rotation_y)
    T = np.array([[c, 0.0, s, 0.0], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.0], [0.0, 0.0, 0.0, 1.0]])
    T[:3, 3] = translation
    return T



def _interp(t_keys, t, values) -> np.ndarray:
    """Piecewise-linear samples of ``values`` (N, ...) at ``t_keys``."""
    flat = values.reshape(values.shape[0], -1)
    out = np.column_stack([np.interp(t_keys, t, flat[:, i]) for i in range(flat.shape[1])])
    return out.reshape((len(t_keys),) + values.shape[1:])


def _smoothed(x: np.ndarray, window: int) -> np.ndarray:
    """Moving average over ``window`` samples, edges padded with the end values."""
    if window < 2:
        return x.copy()
    pad = np.concatenate([np.full(window, x[0]), x, np.full(window, x[-1])])
    kernel = np.ones(window) / window
    return np.convolve(pad, kernel, mode="same")[window:-window]


def _key_times(run: Run, interval: float) -> np.ndarray:
    t0, t1 = float(run.t[0]), float(run.t[-1])
    n = max(math.ceil((t1 - t0) / interval) + 1, 2)  # keys at most `interval` apart, both ends
    return np.linspace(t0, t1, n)


@dataclass(frozen=True)
class _Keys:
    """The run sampled at the keyframes (world frame, before the follow offset)."""

    t: np.ndarray  # (K,) s
    q: np.ndarray  # (K, 7)
    force: np.ndarray  # (K, 2, 2) [Fx, Fz] on foot1, foot2, N
    com: np.ndarray  # (K, 2) [x, z] of the CoM, m
    feet: np.ndarray  # (K, 2, 2) [x, z] of foot1, foot2, m
    x_follow: np.ndarray  # (K,) m, where the camera looks


def _keys(run: Run, robot, interval: float) -> _Keys:
    t = _key_times(run, interval)
    q = _interp(t, run.t, run.q)
    com = np.array([robot.com(qk) for qk in q])
    feet = np.array([[robot.foot_position(qk, foot) for foot in FOOT_FRAMES] for qk in q])
    finished = np.isfinite(run.step_t_end)
    step_time = float(np.mean(run.step_t_end[finished] - run.step_t_start[finished])) if finished.any() \
        else float(run.t[-1] - run.t[0])
    window = round(step_time / float(t[1] - t[0]))  # smooth the CoM's bounce over one step
    return _Keys(t=t, q=q, force=_interp(t, run.t, run.force), com=com, feet=feet,
                 x_follow=_smoothed(com[:, 0], window))


def _draw_scene_settings(vis) -> None:
    """Camera on the robot's right (-y) looking along +y, z up; no grid and axes (the world
    moves); a light background.  Camera-local coordinates are three.js's y-up world, i.e.
    ``(x, z, -y)`` of ours."""
    vis["/Cameras/default/rotated/<object>"].set_property("position", [0.0, CAMERA_ELEVATION, CAMERA_DISTANCE])
    vis["/Grid"].set_property("visible", False)
    vis["/Axes"].set_property("visible", False)
    vis["/Background"].set_property("top_color", BACKGROUND[0])
    vis["/Background"].set_property("bottom_color", BACKGROUND[1])


def _draw_ground(world, kind: str, keys: _Keys) -> None:
    """A see-through slab with its top at z = 0, the contact line (y = 0) and tick marks on
    the front edge every TICK_SPACING."""
    import meshcat.geometry as mg

    x_lo, x_hi = float(keys.feet[..., 0].min()) - GROUND_MARGIN, float(keys.feet[..., 0].max()) + GROUND_MARGIN
    slab = world["ground/slab"]
    slab.set_object(mg.Box([x_hi - x_lo, GROUND_WIDTH, GROUND_THICKNESS]),
                    mg.MeshLambertMaterial(color=GROUND_COLORS.get(kind, GROUND_COLORS["rigid"]),
                                           opacity=GROUND_OPACITY, transparent=True))
    slab.set_transform(_pose(0.0, ((x_lo + x_hi) / 2, 0.0, -GROUND_THICKNESS / 2)))
    front = -GROUND_WIDTH / 2
    segments = [[x_lo, front, 0.0], [x_hi, front, 0.0], [x_lo, 0.0, 0.0], [x_hi, 0.0, 0.0]]
    for x in np.arange(math.ceil(x_lo / TICK_SPACING), math.floor(x_hi / TICK_SPACING) + 1) * TICK_SPACING:
        segments += [[x, front, 0.0], [x, front, -TICK_DEPTH]]
    world["ground/lines"].set_object(mg.LineSegments(
        mg.PointsGeometry(np.array(segments, dtype=np.float32).T), mg.LineBasicMaterial(color=LINE_COLOR)))


def _draw_com(world, keys: _Keys) -> None:
    """The CoM's path over the whole run (a line in the sagittal plane) and a marker."""
    import meshcat.geometry as mg

    trace = np.column_stack([keys.com[:, 0], np.zeros(len(keys.com)), keys.com[:, 1]]).astype(np.float32).T
    world["com/trace"].set_object(mg.Line(mg.PointsGeometry(trace), mg.LineBasicMaterial(color=COM_COLOR)))
    world["com/marker/body"].set_object(mg.Sphere(COM_MARKER_RADIUS), mg.MeshPhongMaterial(color=COM_COLOR))


def _draw_robot(vis, run: Run, robot, keys: _Keys) -> dict:
    """The URDF's visuals, one node per link (its frame), each visual at its fixed placement in
    the link frame.  Returns ``link -> (path, world poses at the keys (K, 4, 4))``."""
    import meshcat.geometry as mg
    import pinocchio as pin

    model, visual = _visual_model(run.urdf, robot)
    links = {}
    for geom in visual.geometryObjects:
        link = model.frames[geom.parentFrame].name
        path = f"{ROOT}/robot/{link}"
        links.setdefault(link, (path, geom.parentFrame))
        color = geom.meshColor
        shape, along_y = _meshcat_geometry(geom)
        node = vis[f"{path}/{geom.name}"]
        node.set_object(shape, mg.MeshPhongMaterial(color=_rgb(color), opacity=float(color[3])))
        static = (model.frames[geom.parentFrame].placement.inverse() * geom.placement).homogeneous
        static = static @ np.diag(np.append(np.asarray(geom.meshScale, float), 1.0))
        node.set_transform(static @ Y_TO_Z if along_y else static)
    data = model.createData()
    poses = {link: np.empty((len(keys.t), 4, 4)) for link in links}
    for k, q in enumerate(keys.q):
        pin.framesForwardKinematics(model, data, q)
        for link, (_, frame) in links.items():
            poses[link][k] = data.oMf[frame].homogeneous
    return {link: (path, poses[link]) for link, (path, _) in links.items()}


def _draw_arrows(world) -> None:
    """One force arrow per foot along its local +z: a unit shaft (scaled to length) and a cone."""
    import meshcat.geometry as mg

    length, radius = ARROW_HEAD
    for foot in FOOT_FRAMES:
        arrow = world[f"grf/{foot}"]
        arrow["shaft/body"].set_object(mg.Cylinder(1.0, ARROW_RADIUS), mg.MeshPhongMaterial(color=FORCE_COLOR))
        arrow["shaft/body"].set_transform(_pose(0.0, (0.0, 0.0, 0.5)) @ Y_TO_Z)
        arrow["head/body"].set_object(mg.Cylinder(length, radiusTop=0.0, radiusBottom=radius),
                                      mg.MeshPhongMaterial(color=FORCE_COLOR))
        arrow["head/body"].set_transform(_pose(0.0, (0.0, 0.0, length / 2)) @ Y_TO_Z)


def _arrow_state(keys: _Keys, k: int, i: int, force_scale: float):
    """(shown, pose, length) of foot i's arrow at key k: at the foot, along the force."""
    fx, fz = keys.force[k, i]
    if not fz > FORCE_VISIBLE:
        return False, _pose(0.0, (keys.feet[k, i, 0], ARROW_Y, keys.feet[k, i, 1])), 0.0
    return True, _pose(math.atan2(fx, fz), (keys.feet[k, i, 0], ARROW_Y, keys.feet[k, i, 1])), \
        force_scale * math.hypot(fx, fz)


def _set_keyframe(target, k: int, keys: _Keys, links: dict, options: ReplayOptions, animated: bool) -> None:
    """Pose of every animated node at key k, into an animation frame (``animated``) or, for the
    pose shown before playing, into the visualizer itself."""
    def prop(node, key, jstype, value):
        node.set_property(key, jstype, value) if animated else node.set_property(key, value)

    target[ROOT].set_transform(_pose(0.0, (-keys.x_follow[k], 0.0, -LOOK_HEIGHT)))
    for path, poses in links.values():
        target[path].set_transform(poses[k])
    if options.com:
        target[f"{ROOT}/com/marker"].set_transform(_pose(0.0, (keys.com[k, 0], 0.0, keys.com[k, 1])))
    if options.forces:
        for i, foot in enumerate(FOOT_FRAMES):
            shown, pose, length = _arrow_state(keys, k, i, options.force_scale)
            node = target[f"{ROOT}/grf/{foot}"]
            node.set_transform(pose)
            prop(node, "visible", "boolean", shown)
            prop(node["shaft"], "scale", "vector3", [1.0, 1.0, max(length, MIN_SCALE)])
            prop(node["head"], "position", "vector3", [0.0, 0.0, length])


def build_replay(vis, run: Run, robot, options: ReplayOptions = ReplayOptions()) -> ReplayScene:
    """Draw ``run`` into the meshcat visualizer ``vis`` and set its animation.

    Parameters
    ----------
    vis : meshcat.Visualizer
        Live (:func:`serve_replay`) or offline (:func:`offline_visualizer`).
    run : Run
    robot : FiveLinkRobot
        Its URDF's visuals are drawn; CoM and feet from its model.
    options : ReplayOptions, optional

    Returns
    -------
    ReplayScene
        The animation (one track of position + quaternion keys per URDF link with visuals,
        plus the world-follow node, the CoM marker and the force arrows), and its timing.
    """
    _import_meshcat()
    from meshcat.animation import Animation

    keys = _keys(run, robot, options.key_interval)
    fps = options.speed_factor / float(keys.t[1] - keys.t[0])  # key k plays at k / fps = (t_k - t_0) / speed
    _draw_scene_settings(vis)
    world = vis[ROOT]
    world.delete()
    if options.ground:
        _draw_ground(world, run.ground["kind"], keys)
    if options.com:
        _draw_com(world, keys)
    links = _draw_robot(vis, run, robot, keys) if options.robot else {}
    if options.forces:
        _draw_arrows(world)
    # The pose before playing (a static transform, so a paused page shows key 0) ...
    _set_keyframe(vis, 0, keys, links, options, animated=False)
    # ... and the animation: one clip per animated node, keys at frames 0..K-1.
    anim = Animation(default_framerate=fps)
    for k in range(len(keys.t)):
        with anim.at_frame(vis, k) as frame:
            _set_keyframe(frame, k, keys, links, options, animated=True)
    vis.set_animation(anim, play=options.autoplay, repetitions=LOOP_REPETITIONS)
    return ReplayScene(animation=anim, link_paths={link: path for link, (path, _) in links.items()},
                       key_times=keys.t, fps=fps, duration=float(keys.t[-1] - keys.t[0]) / options.speed_factor,
                       n_steps=run.n_steps)


# ------------------------------------------------------------------------------ output


@dataclass(frozen=True)
class ExportResult:
    path: Path
    n_bytes: int
    scene: ReplayScene


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_open(path, binary=True) as fh:
        fh.write(data)


def export_html(run: Run, robot, path, options: ReplayOptions = ReplayOptions()) -> ExportResult:
    """Write the replay as ONE self-contained HTML page (meshcat's static export), atomically.

    The page inlines meshcat's viewer bundle (three.js included) and carries every scene
    command as a ``data:`` URL: it opens offline, from ``file://``.
    """
    path = Path(path)
    if not path.parent.is_dir():  # before the (slower) scene building: nothing is written on bad input
        raise OutputError(f"cannot write {path}: directory {path.parent} does not exist")
    vis = offline_visualizer()
    scene = build_replay(vis, run, robot, options)
    data = vis.static_html().encode("utf-8")
    _atomic_write_bytes(path, data)
    return ExportResult(path=path, n_bytes=len(data), scene=scene)


SERVER_START_TIMEOUT = 30.0  # s to wait for the server's URLs
SERVER_STOP_TIMEOUT = 5.0  # s to wait for the server to exit after SIGTERM
POLL_INTERVAL = 0.5  # s between liveness checks of the server while serving
PARENT_PID_VARIABLE = "HZD_PIN_REPLAY_PARENT"  # the replay command's pid, for its server's orphan check
ORPHAN_POLL_INTERVAL = 1.0  # s between the server's checks that its parent (the replay command) is alive


def run_loopback_server() -> None:
    """meshcat's ``meshcat-server`` with its web server bound to 127.0.0.1 only -- the entry point of
    the server subprocess of :func:`start_loopback_server` (it ends its own process when orphaned).

    Prints ``zmq_url=...`` and ``web_url=...`` (one line each, as ``meshcat-server`` does) and
    serves until interrupted, or until its parent (the ``replay`` command) is gone: a parent
    ended by SIGKILL cannot stop it, so it watches for that itself.  Stock meshcat 0.3.2 binds the
    ZeroMQ socket to the host it is given but calls tornado's ``listen(port)`` without an address
    (all interfaces).
    """
    import functools
    import threading

    # the parent's pid as the parent gave it (one read here could already be a reaper's, if the
    # parent died before this line)
    parent = int(os.environ.get(PARENT_PID_VARIABLE) or os.getppid())

    def exit_when_orphaned():
        while os.getppid() == parent:
            time.sleep(ORPHAN_POLL_INTERVAL)
        os._exit(0)

    threading.Thread(target=exit_when_orphaned, daemon=True).start()
    _import_meshcat()
    from meshcat.servers import zmqserver

    class LoopbackBridge(zmqserver.ZMQWebSocketBridge):
        def make_app(self):
            app = super().make_app()
            app.listen = functools.partial(app.listen, address=LOOPBACK)
            return app

    bridge = LoopbackBridge(host=LOOPBACK)
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        bridge.run()


def start_loopback_server():
    """Start :func:`run_loopback_server` in a subprocess (its own session: Ctrl-C in the
    terminal reaches only the caller, which stops it).

    Returns
    -------
    (subprocess.Popen, str, str)
        The process, its ZeroMQ URL and its web URL.
    """
    import selectors

    code = "from hzd_pin.replay import run_loopback_server; run_loopback_server()"
    with tempfile.TemporaryFile() as log:  # the server's stderr: its last line explains a failed start
        # Unbuffered pipe: a line read leaves nothing hidden in a Python buffer that select cannot see.
        proc = subprocess.Popen([sys.executable, "-u", "-c", code], stdout=subprocess.PIPE, stderr=log,
                                stdin=subprocess.DEVNULL, start_new_session=True, bufsize=0,
                                env={**os.environ, PARENT_PID_VARIABLE: str(os.getpid())})
        urls = {}
        deadline = time.monotonic() + SERVER_START_TIMEOUT
        with selectors.DefaultSelector() as selector:
            selector.register(proc.stdout, selectors.EVENT_READ)
            while len(urls) < 2 and selector.select(max(deadline - time.monotonic(), 0.0)):
                line = proc.stdout.readline().decode("utf-8", "replace").strip()
                if not line:  # end of output: the server exited
                    break
                key, _, value = line.partition("=")
                if key in ("zmq_url", "web_url"):
                    urls[key] = value
        if len(urls) < 2:
            _stop(proc)
            proc.stdout.close()
            log.seek(0)
            lines = [ln for ln in log.read().decode("utf-8", "replace").splitlines() if ln.strip()]
            raise HzdPinError(f"the meshcat server did not start within {SERVER_START_TIMEOUT:g} s: "
                              f"{lines[-1] if lines else 'no output'}")
    proc.stdout.close()
    return proc, urls["zmq_url"], urls["web_url"]


def _stop(proc) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=SERVER_STOP_TIMEOUT)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def serve_replay(run: Run, robot, options: ReplayOptions = ReplayOptions(), out=None) -> None:
    """Live replay: start meshcat's server on 127.0.0.1, draw ``run``, print the URL and serve
    until Ctrl-C (KeyboardInterrupt), then stop the server.

    Raises
    ------
    HzdPinError
        The server did not start or died while serving.
    """
    meshcat = _import_meshcat()
    out = sys.stdout if out is None else out
    proc, zmq_url, web_url = start_loopback_server()
    previous = _stop_on_termination()
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints the URL its own way
            vis = meshcat.Visualizer(zmq_url=zmq_url)
        scene = build_replay(vis, run, robot, options)
        print(f"meshcat replay of {run.source}: {scene.n_steps} steps, {scene.duration:.2f} s per loop "
              f"(speed factor {options.speed_factor:g})", file=out)
        print(f"open {web_url}  (serving on {LOOPBACK} only; Ctrl-C to stop)", file=out, flush=True)
        while proc.poll() is None:
            time.sleep(POLL_INTERVAL)
        raise HzdPinError(f"the meshcat server exited (code {proc.returncode})")
    except KeyboardInterrupt:
        pass
    finally:
        try:
            _stop(proc)
        finally:  # (also after a second SIGTERM while stopping)
            for sig, handler in previous.items():
                signal.signal(sig, signal.SIG_DFL if handler is None else handler)


def _stop_on_termination() -> dict:
    """SIGTERM and SIGHUP (``kill``, ``timeout``, a closed terminal) end the live replay as Ctrl-C
    does, so that it stops its server (their default action would end this process at once and
    leave the server running); returns the handlers it replaced (main thread only, else none)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    signals = [getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name)]
    # an ignored signal stays ignored (``nohup hzd-pin replay``)
    return {sig: signal.signal(sig, interrupt) for sig in signals if signal.getsignal(sig) is not signal.SIG_IGN}
