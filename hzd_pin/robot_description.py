"""Parameter table -> URDF of a planar five-link biped (paper Table 1, Fig. 7).

The robot is described by a small TOML table (``robot/five_link.toml``): mass, moment of
inertia about the CoM (y axis), length and CoM offset of torso, thigh and shank.  This
module turns that table into a URDF with yourdfpy, so that variants (other masses, the
RABBIT-like robots other groups use) are one command away::

    python scripts/make_urdf.py robot/five_link.toml -o robot/five_link.urdf

Geometry of the generated URDF (x forward, y to the robot's left, z up):

* ``torso`` is the root link; its frame sits at the hip, its CoM ``torso.com`` above it,
  its top (frame ``torso_top``) ``torso.length`` above it.
* ``hip1``/``hip2`` (torso -> ``thigh1``/``thigh2``) and ``knee1``/``knee2`` (thigh ->
  ``shank1``/``shank2``, ``thigh.length`` down the thigh) are revolute about +y; all
  segments hang along -z at zero joint angles (standing straight).
* The point feet are the massless links ``foot1``/``foot2`` on fixed joints at the shank ends.
* Knees have ``lower = 0``: positive knee angle is flexion, negative would be hyperextension.

Only the (x, z) positions and the y-axis inertia enter the planar dynamics; the visuals'
lateral offsets and the x/z inertia components exist so a 3-D viewer can draw the robot.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import MISSING, dataclass, fields
from pathlib import Path

import numpy as np

from .errors import UrdfError

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "SegmentParameters",
    "LimitParameters",
    "VisualParameters",
    "FiveLinkParameters",
    "load_parameters",
    "build_urdf",
    "write_urdf",
    "LINK_NAMES",
    "JOINT_NAMES",
    "FOOT_FRAMES",
    "TOP_FRAME",
]

LINK_NAMES = ("torso", "thigh1", "shank1", "thigh2", "shank2")
JOINT_NAMES = ("hip1", "knee1", "hip2", "knee2")
FOOT_FRAMES = ("foot1", "foot2")
TOP_FRAME = "torso_top"

# Off-axis inertia of a segment: that of a solid cylinder of the drawing radius about its
# own long axis.  It never enters the planar dynamics but keeps the 3-D inertia physical.
_AXIAL_INERTIA_FACTOR = 0.5


@dataclass(frozen=True)
class SegmentParameters:
    """One rigid segment of Table 1.

    Attributes
    ----------
    mass : float
        kg, > 0.
    inertia : float
        Moment of inertia about the segment's CoM and the pitch (y) axis, kg m^2, > 0.
    length : float
        Proximal joint to distal joint (or foot / torso top), m, > 0.
    com : float
        Distance of the CoM from the proximal joint along the segment, m, in [0, length].
    """

    mass: float
    inertia: float
    length: float
    com: float

    def validate(self, name: str) -> None:
        for key in ("mass", "inertia", "length"):
            value = getattr(self, key)
            if not value > 0.0:
                raise UrdfError(f"robot parameter {name}.{key} must be > 0, got {value!r}")
        if not 0.0 <= self.com <= self.length:
            raise UrdfError(
                f"robot parameter {name}.com must lie in [0, {name}.length={self.length}], got {self.com!r}"
            )


@dataclass(frozen=True)
class LimitParameters:
    """Joint ranges (rad) and nominal actuator limits (N m, rad/s)."""

    hip_lower: float
    hip_upper: float
    knee_lower: float
    knee_upper: float
    effort: float
    velocity: float

    def validate(self) -> None:
        if not self.hip_lower < self.hip_upper:
            raise UrdfError("robot parameter limits: need hip_lower < hip_upper")
        if not self.knee_lower < self.knee_upper:
            raise UrdfError("robot parameter limits: need knee_lower < knee_upper")
        if self.knee_lower < 0.0:
            raise UrdfError(
                f"robot parameter limits.knee_lower must be >= 0 (no knee hyperextension), got {self.knee_lower}"
            )
        if not (self.effort > 0.0 and self.velocity > 0.0):
            raise UrdfError("robot parameter limits: effort and velocity must be > 0")


@dataclass(frozen=True)
class VisualParameters:
    """Drawing-only dimensions (m) and colours (RGBA in [0, 1])."""

    torso_width: float = 0.10
    segment_radius: float = 0.02
    leg_offset_y: float = 0.05
    torso_rgba: tuple = (0.55, 0.55, 0.60, 1.0)
    leg1_rgba: tuple = (0.85, 0.33, 0.10, 1.0)
    leg2_rgba: tuple = (0.00, 0.45, 0.74, 1.0)


@dataclass(frozen=True)
class FiveLinkParameters:
    """The whole parameter table of a five-link biped."""

    name: str
    torso: SegmentParameters
    thigh: SegmentParameters
    shank: SegmentParameters
    limits: LimitParameters
    visual: VisualParameters = VisualParameters()
    description: str = ""

    def __post_init__(self):
        for seg in ("torso", "thigh", "shank"):
            getattr(self, seg).validate(seg)
        self.limits.validate()

    @property
    def total_mass(self) -> float:
        """kg."""
        return self.torso.mass + 2.0 * (self.thigh.mass + self.shank.mass)

    @property
    def height(self) -> float:
        """Standing-straight height, foot to torso top, m."""
        return self.torso.length + self.thigh.length + self.shank.length


def _section(table: dict, key: str, cls, source: str):
    if key not in table:
        raise UrdfError(f"{source}: missing table [{key}]")
    sub = table[key]
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(sub) - names)
    if unknown:
        raise UrdfError(f"{source}: unknown key {key}.{unknown[0]}; valid: {', '.join(sorted(names))}")
    required = [f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING]
    for name in required:
        if name not in sub:
            raise UrdfError(f"{source}: missing key {key}.{name}")
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in sub.items()}
    return cls(**values)


def load_parameters(path: str | os.PathLike) -> FiveLinkParameters:
    """Read a parameter table (TOML) such as ``robot/five_link.toml``."""
    path = Path(path)
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UrdfError(f"robot parameter file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UrdfError(f"{path.name}: malformed TOML ({exc})") from None
    source = path.name
    visual = _section(table, "visual", VisualParameters, source) if "visual" in table else VisualParameters()
    return FiveLinkParameters(
        name=str(table.get("name", path.stem)),
        description=str(table.get("description", "")),
        torso=_section(table, "torso", SegmentParameters, source),
        thigh=_section(table, "thigh", SegmentParameters, source),
        shank=_section(table, "shank", SegmentParameters, source),
        limits=_section(table, "limits", LimitParameters, source),
        visual=visual,
    )


def build_urdf(params: FiveLinkParameters):
    """Build the yourdfpy ``URDF`` object of a five-link biped (see the module docstring)."""
    from yourdfpy import urdf as u

    vis = params.visual
    r = vis.segment_radius

    def pose(xyz) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = xyz
        return T

    def inertial(seg: SegmentParameters, com_z: float) -> "u.Inertial":
        axial = _AXIAL_INERTIA_FACTOR * seg.mass * r**2
        return u.Inertial(
            origin=pose([0.0, 0.0, com_z]),
            mass=float(seg.mass),
            inertia=np.diag([seg.inertia, seg.inertia, round(axial, 12)]),
        )

    def material(name: str, rgba) -> "u.Material":
        return u.Material(name=name, color=u.Color(rgba=np.asarray(rgba, dtype=float)))

    def leg_link(name: str, seg: SegmentParameters, y: float, mat: "u.Material") -> "u.Link":
        geom = u.Geometry(cylinder=u.Cylinder(radius=r, length=seg.length))
        return u.Link(
            name=name,
            inertial=inertial(seg, -seg.com),
            visuals=[u.Visual(name=f"{name}_visual", origin=pose([0.0, y, -seg.length / 2]), geometry=geom, material=mat)],
            collisions=[],
        )

    def revolute(name, parent, child, z, lower, upper) -> "u.Joint":
        return u.Joint(
            name=name,
            type="revolute",
            parent=parent,
            child=child,
            origin=pose([0.0, 0.0, z]),
            axis=np.array([0.0, 1.0, 0.0]),
            limit=u.Limit(effort=params.limits.effort, velocity=params.limits.velocity, lower=lower, upper=upper),
        )

    def frame_link(name: str, parent: str, z: float, y: float, mat) -> tuple:
        link = u.Link(
            name=name,
            inertial=None,
            visuals=[u.Visual(name=f"{name}_visual", origin=pose([0.0, y, 0.0]),
                              geometry=u.Geometry(sphere=u.Sphere(radius=1.25 * r)), material=mat)],
            collisions=[],
        )
        joint = u.Joint(name=f"{name}_joint", type="fixed", parent=parent, child=name, origin=pose([0.0, 0.0, z]))
        return link, joint

    torso_mat = material("torso", vis.torso_rgba)
    leg_mats = (material("leg1", vis.leg1_rgba), material("leg2", vis.leg2_rgba))
    torso = u.Link(
        name="torso",
        inertial=inertial(params.torso, params.torso.com),
        visuals=[u.Visual(
            name="torso_visual",
            origin=pose([0.0, 0.0, params.torso.length / 2]),
            geometry=u.Geometry(box=u.Box(size=np.array([vis.torso_width, 2 * vis.leg_offset_y, params.torso.length]))),
            material=torso_mat,
        )],
        collisions=[],
    )
    links, joints = [torso], []
    top_link, top_joint = frame_link(TOP_FRAME, "torso", params.torso.length, 0.0, torso_mat)
    links.append(top_link)
    joints.append(top_joint)
    lim = params.limits
    for leg, y, mat in ((1, vis.leg_offset_y, leg_mats[0]), (2, -vis.leg_offset_y, leg_mats[1])):
        thigh, shank = f"thigh{leg}", f"shank{leg}"
        links += [leg_link(thigh, params.thigh, y, mat), leg_link(shank, params.shank, y, mat)]
        joints += [
            revolute(f"hip{leg}", "torso", thigh, 0.0, lim.hip_lower, lim.hip_upper),
            revolute(f"knee{leg}", thigh, shank, -params.thigh.length, lim.knee_lower, lim.knee_upper),
        ]
        foot_link, foot_joint = frame_link(f"foot{leg}", shank, -params.shank.length, y, mat)
        links.append(foot_link)
        joints.append(foot_joint)
    robot = u.Robot(name=params.name, links=links, joints=joints, materials=[torso_mat, *leg_mats])
    urdf = u.URDF(robot=robot, build_scene_graph=False, load_meshes=False)
    if not urdf.validate():
        raise UrdfError(f"generated URDF failed yourdfpy validation: {urdf.errors}")
    return urdf


def write_urdf(params: FiveLinkParameters, path: str | os.PathLike) -> Path:
    """Write the URDF of ``params`` to ``path`` atomically (temp file + rename)."""
    path = Path(path)
    urdf = build_urdf(params)
    from lxml import etree

    root = urdf.write_xml().getroot()
    root.insert(0, etree.Comment(
        f" Generated by scripts/make_urdf.py from the parameter table of '{params.name}': "
        f"{params.description}. Do not edit by hand. "
    ))
    body = etree.tostring(root, pretty_print=True, encoding="unicode")
    text = '<?xml version="1.0" encoding="utf-8"?>\n' + body
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
