"""The robot model layer: a URDF loaded by Pinocchio, and the paper's coordinates.

Two classes, both thin owners of a Pinocchio ``Model`` (the description) and a private
``Data`` (scratch space), exposing the algorithms the rest of hzd-pin needs as methods
of ``(q, v, ...)`` that return fresh NumPy arrays:

* :class:`Multibody` -- any URDF, fixed base or on a planar root.  Mass matrix (CRBA),
  nonlinear effects (RNEA), forward dynamics (ABA) and their analytical derivatives,
  energies, frame kinematics.  The third-party robots of the tests use it directly.
* :class:`FiveLinkRobot` -- a :class:`Multibody` that has been checked to be a planar
  five-link biped (torso + two legs of thigh and shank, four revolute joints about y,
  point-foot frames ``foot1``/``foot2``), with its CoM, centroidal momentum, feet, and the
  exact map between Pinocchio's ``(q, v)`` and the paper's coordinates
  ``q_f = [x_CM, z_CM, theta_HAT, theta_H1, theta_H2, theta_K1, theta_K2]`` (Sect. 3.2).

Planar root
-----------
The floating base is three 1-DoF joints: translation along world x (``PX``), along world
z (``PZ``), rotation about y (``RY``), attached to the URDF root link, so ``q[:3] = [x, z,
pitch]`` of the root-link frame, ``v[:3] = dq[:3]/dt``, followed by the URDF joints in
Pinocchio's model order.  (``JointModelPlanar`` is not used: it lives in the x-y plane
with ``nq = 4``.)

The gait file (GAIT_FORMAT.md) names this root a ``JointModelComposite`` of PX, PZ, RY.
We build it as the equivalent chain of three joints joined by massless bodies
(:func:`planar_root_model`): same ``q``, ``v``, kinematics and dynamics to round-off
(tested against :func:`planar_composite_model`), but Pinocchio's *analytical derivatives*
(RNEA/ABA derivatives) are only correct on the chain -- they assume a joint's motion
subspace is constant in its own frame, which fails for a composite joint whose rotation
follows its translations (measured: d(ABA)/dq off by O(10) in the pitch column).

Sign conventions (x forward, y to the robot's left, z up; every angle is a rotation about
+y, right-handed, so a positive angle turns +z towards +x):

* ``theta_HAT`` -- absolute pitch of the torso; > 0 leans the torso forward.
* ``theta_H`` -- thigh relative to torso; > 0 swings the thigh backward.
* ``theta_K`` -- shank relative to thigh; > 0 is knee flexion (foot behind the thigh
  line), so the no-hyperextension constraints h5..h8 read ``theta_K >= 0``.

A URDF whose joints turn about -y is accepted: its joint angles are negated into the
paper's convention (:attr:`FiveLinkRobot.joint_signs`).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from .errors import TopologyError, UrdfError

__all__ = [
    "Multibody",
    "FiveLinkRobot",
    "LegIndices",
    "default_urdf_path",
    "planar_root_model",
    "planar_composite_model",
    "GRAVITY",
    "N_LINKS",
    "N_ACTUATED",
]

GRAVITY = 9.81  # m/s^2, Pinocchio's default |g|, along -z
N_LINKS = 5  # torso, 2 thighs, 2 shanks
N_ACTUATED = 4  # 2 hips, 2 knees
FOOT_FRAMES = ("foot1", "foot2")
TOP_FRAME = "torso_top"  # optional frame at the torso's upper end (height, drawing)
AXIS_TOLERANCE = 1e-9  # |axis x e_y| below this counts as "about the y axis"
IN_PLANE = np.array([0, 2])  # rows x and z of a 3-D vector (the sagittal plane)


def default_urdf_path() -> Path:
    """Path of the bundled 15.04 kg prototype (``robot/five_link.urdf``)."""
    repo = Path(__file__).resolve().parent.parent / "robot" / "five_link.urdf"
    if repo.is_file():
        return repo
    return Path(__file__).resolve().parent / "robot" / "five_link.urdf"


def _load_urdf_model(path: Path, root_joint=None, root_name: str = "root") -> pin.Model:
    try:
        if root_joint is None:
            return pin.buildModelFromUrdf(str(path))
        return pin.buildModelFromUrdf(str(path), root_joint, root_name)
    except (RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UrdfError(f"Pinocchio cannot load URDF {path.name}: {first}") from None


def planar_root_model(path: Path) -> pin.Model:
    """The URDF on a planar root built as a chain PX -> PZ -> RY (massless links between).

    Joint names ``root_x``, ``root_z``, ``root_pitch``; ``q[:3] = [x, z, pitch]``.
    """
    base = pin.Model()
    jx = base.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "root_x")
    jz = base.addJoint(jx, pin.JointModelPZ(), pin.SE3.Identity(), "root_z")
    frame = base.addFrame(pin.Frame("root_z_frame", jz, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    body = _load_urdf_model(path, pin.JointModelRY(), "root_pitch")
    return pin.appendModel(base, body, frame, pin.SE3.Identity())


def planar_composite_model(path: Path) -> pin.Model:
    """The URDF on the ``JointModelComposite`` (PX, PZ, RY) root of GAIT_FORMAT.md.

    Same ``q``/``v`` layout as :func:`planar_root_model`; use that one for derivatives.
    """
    root = pin.JointModelComposite()
    root.addJoint(pin.JointModelPX())
    root.addJoint(pin.JointModelPZ())
    root.addJoint(pin.JointModelRY())
    return _load_urdf_model(path, root, "root")


def _parse_urdf_xml(path: Path) -> ET.Element:
    """Check the file exists and is well-formed URDF XML; one-line errors otherwise."""
    if path.is_dir():
        raise UrdfError(f"URDF {path} is a directory, not a file")
    if not path.is_file():
        raise UrdfError(f"URDF not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise UrdfError(f"malformed URDF {path.name}: {exc}") from None
    if root.tag != "robot":
        raise UrdfError(f"malformed URDF {path.name}: root element is <{root.tag}>, expected <robot>")
    return root


class Multibody:
    """A URDF loaded by Pinocchio: rigid-body algorithms of ``(q, v)``.

    Parameters
    ----------
    urdf : path-like
        The URDF file.
    root : {"fixed", "planar"}
        ``"fixed"``: the URDF root link is welded to the world.  ``"planar"``: it sits on
        the planar root (see the module docstring), ``nq = nv = 3 + n_joints``.

    Notes
    -----
    Every method is a pure function of its arguments: it runs the Pinocchio algorithm it
    needs on the private ``Data`` and returns copies.  Units: SI throughout; generalized
    forces in N (prismatic) and N m (revolute).
    """

    ROOTS = {"fixed": lambda path: _load_urdf_model(path), "planar": planar_root_model}
    ROOT_JOINTS = {"fixed": 0, "planar": 3}  # joints before the URDF's own

    def __init__(self, urdf: str | os.PathLike, root: str = "fixed"):
        if root not in self.ROOTS:
            raise ValueError(f"unknown root {root!r}; valid: {', '.join(sorted(self.ROOTS))}")
        self.urdf_path = Path(urdf)
        self._xml = _parse_urdf_xml(self.urdf_path)
        self.model = self.ROOTS[root](self.urdf_path)
        self.name = self._xml.get("name", self.urdf_path.stem)
        self.root = root
        self.first_joint = 1 + self.ROOT_JOINTS[root]  # index of the first URDF joint
        self._data = self.model.createData()
        self._lower = np.tril_indices(self.model.nv, -1)  # strictly lower triangle (CRBA fills the upper)

    # ----------------------------------------------------------------- sizes
    @property
    def nq(self) -> int:
        return self.model.nq

    @property
    def nv(self) -> int:
        return self.model.nv

    @property
    def total_mass(self) -> float:
        """kg."""
        return float(pin.computeTotalMass(self.model))

    def neutral(self) -> np.ndarray:
        return pin.neutral(self.model)

    # ------------------------------------------------------------- dynamics
    def mass_matrix(self, q) -> np.ndarray:
        """M(q), (nv, nv), by CRBA (symmetrised: Pinocchio fills the upper triangle)."""
        M = pin.crba(self.model, self._data, np.asarray(q, float)).copy()
        lower = self._lower
        M[lower] = M.T[lower]  # 4x faster than triu(M) + triu(M, 1).T, which dominated this call
        return M

    def nonlinear_effects(self, q, v) -> np.ndarray:
        """h(q, v) = C(q, v) v + g(q), (nv,), by RNEA with zero acceleration."""
        return pin.nonLinearEffects(self.model, self._data, np.asarray(q, float), np.asarray(v, float)).copy()

    def dynamics_at(self, Q, V, foot: str | None = None):
        """``(M (N, nv, nv), h (N, nv), J (N, 2, nv) or None)`` at the states ``Q``, ``V`` (N, nq),
        (N, nv): :meth:`mass_matrix`, :meth:`nonlinear_effects` and, with ``foot``,
        :meth:`foot_jacobian` of each, one Pinocchio pass per state with the per-call overhead of
        the scalar methods (copies, the foot's look-up) paid once; the same numbers."""
        model, data = self.model, self._data
        Q, V = np.asarray(Q, dtype=float), np.asarray(V, dtype=float)
        M = np.empty((len(Q), self.nv, self.nv))
        h = np.empty((len(Q), self.nv))
        J = None if foot is None else np.empty((len(Q), 2, self.nv))
        fid = None if foot is None else self._foot_id(foot)
        for k, (q, v) in enumerate(zip(Q, V)):
            M[k] = pin.crba(model, data, q)
            h[k] = pin.nonLinearEffects(model, data, q, v)
            if fid is not None:
                J[k] = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[IN_PLANE]
        lower = self._lower
        M[:, lower[0], lower[1]] = M[:, lower[1], lower[0]]  # CRBA fills the upper triangle
        return M, h, J

    def gravity(self, q) -> np.ndarray:
        """g(q) = dV/dq, (nv,)."""
        return pin.computeGeneralizedGravity(self.model, self._data, np.asarray(q, float)).copy()

    def inverse_dynamics(self, q, v, a) -> np.ndarray:
        """RNEA: generalized force M a + h, (nv,)."""
        return pin.rnea(self.model, self._data, np.asarray(q, float), np.asarray(v, float), np.asarray(a, float)).copy()

    def inverse_dynamics_derivatives(self, q, v, a):
        """Analytical d(RNEA)/dq, d(RNEA)/dv, d(RNEA)/da = M, each (nv, nv)."""
        dq, dv, da = pin.computeRNEADerivatives(
            self.model, self._data, np.asarray(q, float), np.asarray(v, float), np.asarray(a, float)
        )
        da = np.triu(da) + np.triu(da, 1).T
        return dq.copy(), dv.copy(), da

    def forward_dynamics(self, q, v, tau) -> np.ndarray:
        """ABA: the acceleration a solving M a + h = tau, (nv,); ``tau`` is generalized (nv,)."""
        return pin.aba(self.model, self._data, np.asarray(q, float), np.asarray(v, float), np.asarray(tau, float)).copy()

    def forward_dynamics_derivatives(self, q, v, tau):
        """Analytical da/dq, da/dv, da/dtau = M^-1 of ABA, each (nv, nv)."""
        dq, dv, dtau = pin.computeABADerivatives(
            self.model, self._data, np.asarray(q, float), np.asarray(v, float), np.asarray(tau, float)
        )
        dtau = np.triu(dtau) + np.triu(dtau, 1).T
        return dq.copy(), dv.copy(), dtau

    # -------------------------------------------------------------- energy
    def kinetic_energy(self, q, v) -> float:
        """J."""
        return float(pin.computeKineticEnergy(self.model, self._data, np.asarray(q, float), np.asarray(v, float)))

    def potential_energy(self, q) -> float:
        """Gravitational, J, zero at z = 0 of the world."""
        return float(pin.computePotentialEnergy(self.model, self._data, np.asarray(q, float)))

    def energy(self, q, v) -> float:
        """Total mechanical energy, J."""
        return self.kinetic_energy(q, v) + self.potential_energy(q)

    # ----------------------------------------------------------- kinematics
    def frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise TopologyError(f"URDF {self.urdf_path.name} has no frame '{name}'")
        return self.model.getFrameId(name)

    def frame_position(self, q, frame: str) -> np.ndarray:
        """World position of a frame, (3,), m."""
        fid = self.frame_id(frame)
        pin.framesForwardKinematics(self.model, self._data, np.asarray(q, float))
        return self._data.oMf[fid].translation.copy()

    def frame_jacobian(self, q, frame: str) -> np.ndarray:
        """World-aligned 6 x nv Jacobian [linear; angular] of a frame's origin."""
        fid = self.frame_id(frame)
        return pin.computeFrameJacobian(
            self.model, self._data, np.asarray(q, float), fid, pin.LOCAL_WORLD_ALIGNED
        ).copy()


@dataclass(frozen=True)
class LegIndices:
    """Where one leg lives in the Pinocchio model.

    Attributes
    ----------
    hip, knee : str
        URDF joint names.
    foot : str
        Point-foot frame name.
    iq_hip, iq_knee : int
        Indices of the joint angles in ``q`` (= in ``v``).
    """

    hip: str
    knee: str
    foot: str
    iq_hip: int
    iq_knee: int


class FiveLinkRobot(Multibody):
    """A planar five-link biped on the planar root, checked on load.

    Parameters
    ----------
    urdf : path-like, optional
        Defaults to the bundled prototype (:func:`default_urdf_path`).

    Raises
    ------
    UrdfError
        The file is missing or malformed.
    TopologyError
        It is not a five-link biped: not exactly five links with mass, not four revolute
        joints about one (the y) axis, a foot frame missing, legs not hanging from the
        root link, or a non-positive mass or inertia.

    Notes
    -----
    Legs are physical: leg ``i`` carries frame ``foot{i}``.  Which leg is the stance leg
    is an argument (``stance=1`` or ``2``) of every method that orders the actuated
    joints the paper's way, ``q_b = [theta_H(stance), theta_H(swing), theta_K(stance),
    theta_K(swing)]``, which is also the column order of ``tau`` in the gait file.
    """

    def __init__(self, urdf: str | os.PathLike | None = None):
        urdf = Path(default_urdf_path() if urdf is None else urdf)
        self._check_links(urdf, _parse_urdf_xml(urdf))  # before Pinocchio sees bad inertias
        super().__init__(urdf, root="planar")
        self.legs, self.joint_signs = self._check_joints_and_feet()
        self.mass = self.total_mass
        self._foot_ids = {leg.foot: self.model.getFrameId(leg.foot) for leg in self.legs}

    # ------------------------------------------------------------ validation
    @staticmethod
    def _check_links(path: Path, xml: ET.Element) -> None:
        """Five links with positive mass and inertia, every other link massless."""
        name = path.name
        massive = []
        for link in xml.findall("link"):
            inertial = link.find("inertial")
            if inertial is None:
                continue
            mass_el = inertial.find("mass")
            inertia_el = inertial.find("inertia")
            try:
                mass = float(mass_el.get("value", "0")) if mass_el is not None else 0.0
                iyy = float(inertia_el.get("iyy", "0")) if inertia_el is not None else 0.0
            except ValueError as exc:
                raise UrdfError(f"malformed URDF {name}: link '{link.get('name')}': {exc}") from None
            if mass == 0.0 and iyy == 0.0:
                continue
            label = link.get("name")
            if not mass > 0.0:
                raise TopologyError(f"URDF {name}: link '{label}' has non-positive mass {mass}")
            if not iyy > 0.0:
                raise TopologyError(f"URDF {name}: link '{label}' has non-positive inertia iyy {iyy}")
            massive.append(label)
        if len(massive) != N_LINKS:
            raise TopologyError(
                f"URDF {name}: a five-link biped needs exactly {N_LINKS} links with mass "
                f"(torso, 2 thighs, 2 shanks), found {len(massive)}{': ' + ', '.join(massive) if massive else ''}"
            )

    def _check_joints_and_feet(self):
        """Four revolute joints about +-y, two chains root -> hip -> knee -> foot."""
        name = self.urdf_path.name
        model = self.model
        urdf_joints = range(self.first_joint, model.njoints)
        moving = [model.names[j] for j in urdf_joints]
        if len(moving) != N_ACTUATED or any(model.joints[j].nq != 1 for j in urdf_joints):
            raise TopologyError(
                f"URDF {name}: a five-link biped needs exactly {N_ACTUATED} revolute (1-DoF) joints, "
                f"found {len(moving)} moving joints{': ' + ', '.join(moving) if moving else ''}"
            )
        for foot in FOOT_FRAMES:
            if not model.existFrame(foot):
                raise TopologyError(f"URDF {name}: missing point-foot frame '{foot}' (need {', '.join(FOOT_FRAMES)})")
        q0 = self.neutral()
        pin.computeJointJacobians(model, self._data, q0)
        pin.updateFramePlacements(model, self._data)
        signs = {}
        for j in urdf_joints:
            col = model.joints[j].idx_v
            J = pin.getJointJacobian(model, self._data, j, pin.LOCAL_WORLD_ALIGNED)
            ang = J[3:, col]  # world axis of the joint (zero for a prismatic joint)
            if np.linalg.norm(ang) < 0.5 or np.linalg.norm(ang[[0, 2]]) > AXIS_TOLERANCE:
                raise TopologyError(
                    f"URDF {name}: joint '{model.names[j]}' is not revolute about the y axis "
                    f"(axis {np.round(ang, 6).tolist()} in world at q = 0); all four must turn about y"
                )
            signs[model.names[j]] = float(np.sign(ang[1]))
        legs = []
        for foot in FOOT_FRAMES:
            chain = []
            j = model.frames[model.getFrameId(foot)].parentJoint
            while j >= self.first_joint:
                chain.append(j)
                j = model.parents[j]
            if len(chain) != 2:
                raise TopologyError(
                    f"URDF {name}: frame '{foot}' must hang from the root link through exactly a hip "
                    f"and a knee joint, found {len(chain)} joints"
                )
            knee, hip = chain
            legs.append(LegIndices(
                hip=model.names[hip], knee=model.names[knee], foot=foot,
                iq_hip=model.joints[hip].idx_q, iq_knee=model.joints[knee].idx_q,
            ))
        if {legs[0].hip, legs[0].knee} & {legs[1].hip, legs[1].knee}:
            raise TopologyError(f"URDF {name}: the two feet must be on separate legs")
        return tuple(legs), signs

    # -------------------------------------------------------------- summary
    def _stance_legs(self, stance: int):
        if stance not in (1, 2):
            raise ValueError(f"stance leg must be 1 or 2, got {stance!r}")
        return (self.legs[0], self.legs[1]) if stance == 1 else (self.legs[1], self.legs[0])

    def actuated_joint_names(self, stance: int = 1) -> list[str]:
        """``[hip(stance), hip(swing), knee(stance), knee(swing)]`` (paper's q_b order)."""
        st, sw = self._stance_legs(stance)
        return [st.hip, sw.hip, st.knee, sw.knee]

    def qb_index(self, stance: int) -> np.ndarray:
        """Indices in ``q`` (= in ``v``) of the paper's q_b for this stance leg, (4,)."""
        st, sw = self._stance_legs(stance)
        return np.array([st.iq_hip, sw.iq_hip, st.iq_knee, sw.iq_knee])

    def qb_sign(self, stance: int) -> np.ndarray:
        """+-1 per q_b entry: paper angle = sign * Pinocchio joint angle, (4,)."""
        return np.array([self.joint_signs[n] for n in self.actuated_joint_names(stance)])

    def link_table(self) -> list[dict]:
        """Per moving body: name, mass (kg), inertia about CoM and y (kg m^2), CoM offset (m)."""
        rows = []
        for j in range(self.first_joint - 1, self.model.njoints):
            inertia = self.model.inertias[j]
            body = next(f.name for f in self.model.frames if f.parentJoint == j and f.type == pin.FrameType.BODY)
            rows.append({
                "link": body,
                "joint": "(planar root)" if j < self.first_joint else self.model.names[j],
                "mass": float(inertia.mass),
                "inertia_y": float(inertia.inertia[1, 1]),
                "com_offset": float(np.linalg.norm(inertia.lever)),
            })
        return rows

    def segment_lengths(self) -> dict:
        """Lengths (m): thigh/shank per leg from the joint and foot placements; torso if
        the ``torso_top`` frame exists."""
        model = self.model
        out = {}
        for i, leg in enumerate(self.legs, start=1):
            knee_id = model.getJointId(leg.knee)
            out[f"thigh{i}"] = float(np.linalg.norm(model.jointPlacements[knee_id].translation))
            out[f"shank{i}"] = float(np.linalg.norm(model.frames[model.getFrameId(leg.foot)].placement.translation))
        if model.existFrame(TOP_FRAME):
            out["torso"] = float(np.linalg.norm(model.frames[model.getFrameId(TOP_FRAME)].placement.translation))
        return out

    def standing_height(self) -> float | None:
        """Foot to torso top with all joint angles zero (standing straight), m; None when
        the URDF has no ``torso_top`` frame."""
        if not self.model.existFrame(TOP_FRAME):
            return None
        q0 = self.neutral()
        top = self.frame_position(q0, TOP_FRAME)[2]
        foot = min(self.frame_position(q0, f)[2] for f in FOOT_FRAMES)
        return float(top - foot)

    # ---------------------------------------------------------- CoM, momentum
    def com(self, q) -> np.ndarray:
        """CoM position r_CM = [x_CM, z_CM], (2,), m."""
        return pin.centerOfMass(self.model, self._data, np.asarray(q, float), False)[IN_PLANE].copy()

    def com_velocity(self, q, v) -> np.ndarray:
        """CoM velocity, (2,), m/s."""
        pin.centerOfMass(self.model, self._data, np.asarray(q, float), np.asarray(v, float), False)
        return self._data.vcom[0][IN_PLANE].copy()

    def com_jacobian(self, q) -> np.ndarray:
        """d r_CM / dq, (2, 7)."""
        return pin.jacobianCenterOfMass(self.model, self._data, np.asarray(q, float), False)[IN_PLANE].copy()

    def com_and_jacobian(self, q):
        """``(r_CM (2,), d r_CM / dq (2, 7))``: :meth:`com_and_jacobian_at` of one configuration."""
        com, J = self.com_and_jacobian_at(np.asarray(q, float)[None])
        return com[0], J[0]

    def com_and_jacobian_at(self, Q):
        """``(r_CM (N, 2), d r_CM / dq (N, 2, nv))`` at the configurations ``Q`` (N, nq), one Pinocchio
        pass each (jacobianCenterOfMass leaves the CoM in ``data.com[0]``)."""
        model, data = self.model, self._data
        Q = np.asarray(Q, dtype=float)
        com, J = np.empty((len(Q), 2)), np.empty((len(Q), 2, self.nv))
        stored = data.com[0]  # a view of the Data's storage, which Pinocchio overwrites in place
        for k, q in enumerate(Q):
            J[k] = pin.jacobianCenterOfMass(model, data, q, False)[IN_PLANE]
            com[k] = stored[IN_PLANE]
        return com, J

    def centroidal_map(self, q) -> np.ndarray:
        """Rows x, z of the linear and y of the angular part of the centroidal momentum
        matrix A_G(q), (3, 7): ``A_G v = [m xdot_CM, m zdot_CM, sigma_CM]``."""
        A = pin.computeCentroidalMap(self.model, self._data, np.asarray(q, float))
        return A[[0, 2, 4]].copy()

    def centroidal_momentum(self, q, v) -> np.ndarray:
        """``[p_x, p_z, sigma_CM]``: linear momentum (N s) and the angular momentum about
        the CoM (the paper's sigma_CM, kg m^2/s, about +y)."""
        h = pin.computeCentroidalMomentum(self.model, self._data, np.asarray(q, float), np.asarray(v, float))
        return np.array([h.linear[0], h.linear[2], h.angular[1]])

    # ------------------------------------------------------------------ feet
    def _foot_id(self, foot: str) -> int:
        if foot not in self._foot_ids:
            raise ValueError(f"unknown foot {foot!r}; valid: {', '.join(self._foot_ids)}")
        return self._foot_ids[foot]

    def foot_position(self, q, foot: str) -> np.ndarray:
        """World [x, z] of a point foot, (2,), m."""
        fid = self._foot_id(foot)
        pin.framesForwardKinematics(self.model, self._data, np.asarray(q, float))
        return self._data.oMf[fid].translation[IN_PLANE].copy()

    def foot_velocity(self, q, v, foot: str) -> np.ndarray:
        """World [xdot, zdot] of a point foot, (2,), m/s."""
        fid = self._foot_id(foot)
        pin.forwardKinematics(self.model, self._data, np.asarray(q, float), np.asarray(v, float))
        vel = pin.getFrameVelocity(self.model, self._data, fid, pin.LOCAL_WORLD_ALIGNED)
        return vel.linear[IN_PLANE].copy()

    def foot_jacobian(self, q, foot: str) -> np.ndarray:
        """Contact Jacobian J (world-aligned x and z rows of the foot frame), (2, 7)."""
        fid = self._foot_id(foot)
        J = pin.computeFrameJacobian(self.model, self._data, np.asarray(q, float), fid, pin.LOCAL_WORLD_ALIGNED)
        return J[IN_PLANE].copy()

    def foot_drift(self, q, v, foot: str) -> np.ndarray:
        """Jdot(q, v) v of a point foot: its classical acceleration at a = 0, (2,), m/s^2."""
        fid = self._foot_id(foot)
        q, v = np.asarray(q, float), np.asarray(v, float)
        pin.forwardKinematics(self.model, self._data, q, v, np.zeros(self.nv))
        acc = pin.getFrameClassicalAcceleration(self.model, self._data, fid, pin.LOCAL_WORLD_ALIGNED)
        return acc.linear[IN_PLANE].copy()

    # ------------------------------------------------------------ actuation
    def actuation_matrix(self, stance: int = 1) -> np.ndarray:
        """B (7, 4): generalized force of the actuator torques u (paper's q_b order and
        signs), ``M a + h = B u + J^T F`` -- the paper's B_f = [0; I_4] in its own
        coordinates (eq. 3)."""
        B = np.zeros((self.nv, N_ACTUATED))
        B[self.qb_index(stance), np.arange(N_ACTUATED)] = self.qb_sign(stance)
        return B

    # ----------------------------------------------- paper <-> Pinocchio coordinates
    def paper_jacobian(self, q, stance: int = 1) -> np.ndarray:
        """T(q) = d q_f / d q, (7, 7); also maps velocities: ``qdot_f = T(q) v``.

        Rows: the CoM Jacobian (x, z), the root pitch, the actuated joints (paper order
        and signs).  Invertible: its upper-left block is the identity (the CoM moves with
        the root's translation).
        """
        T = np.zeros((7, self.nv))
        T[:2] = self.com_jacobian(q)
        T[2, 2] = 1.0
        T[3 + np.arange(N_ACTUATED), self.qb_index(stance)] = self.qb_sign(stance)
        return T

    def to_paper(self, q, v=None, stance: int = 1):
        """Pinocchio ``(q, v)`` -> paper ``q_f`` (and ``qdot_f``), each (7,).

        ``q_f = [x_CM, z_CM, theta_HAT, theta_H(stance), theta_H(swing), theta_K(stance),
        theta_K(swing)]`` (m, m, rad x5).  Returns ``q_f`` alone when ``v`` is None.
        """
        q = np.asarray(q, float)
        qf = np.empty(7)
        qf[:2] = self.com(q)
        qf[2] = q[2]
        qf[3:] = self.qb_sign(stance) * q[self.qb_index(stance)]
        if v is None:
            return qf
        return qf, self.paper_jacobian(q, stance) @ np.asarray(v, float)

    def from_paper(self, qf, qf_dot=None, stance: int = 1):
        """Paper ``q_f`` (and ``qdot_f``) -> Pinocchio ``q`` (and ``v``); exact inverse of
        :meth:`to_paper`."""
        qf = np.asarray(qf, float)
        q = np.zeros(self.nq)
        q[2] = qf[2]
        q[self.qb_index(stance)] = self.qb_sign(stance) * qf[3:]
        # The CoM is affine in the root translation: r_CM(q) = [x, z] + c(pitch, joints).
        q[:2] = qf[:2] - self.com(q)
        if qf_dot is None:
            return q
        qf_dot = np.asarray(qf_dot, float)
        v = np.zeros(self.nv)
        v[2] = qf_dot[2]
        v[self.qb_index(stance)] = self.qb_sign(stance) * qf_dot[3:]
        v[:2] = qf_dot[:2] - self.com_jacobian(q) @ v
        return q, v

    def paper_momenta(self, q, v, stance: int = 1) -> np.ndarray:
        """Generalized momenta conjugate to q_f: ``p_f = M_f qdot_f = T^-T M v``, (7,).

        The first three are the paper's p_{z,s} (Sect. 4.1): ``[m xdot_CM, m zdot_CM,
        sigma_CM]``; the last four are conjugate to q_b.
        """
        T = self.paper_jacobian(q, stance)
        return np.linalg.solve(T.T, self.mass_matrix(q) @ np.asarray(v, float))

    def paper_mass_matrix(self, q, stance: int = 1) -> np.ndarray:
        """M_f(q_f) = T^-T M T^-1, (7, 7): the mass matrix in the paper's coordinates (eq. 3)."""
        T_inv = np.linalg.inv(self.paper_jacobian(q, stance))
        return T_inv.T @ self.mass_matrix(q) @ T_inv
