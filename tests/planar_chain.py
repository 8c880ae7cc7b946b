"""An independent planar-tree Lagrangian model, for cross-checking Pinocchio.

It reads the URDF with yourdfpy (not Pinocchio's parser) and builds, by hand, the
kinematics of every body of a tree whose revolute joints all turn about one world axis
(+-e_y for the five-link robot, +-e_x for example-robot-data's double pendulum), the mass
matrix M(q) = sum_b m_b Jv_b^T Jv_b + I_b Jw_b^T Jw_b, gravity g(q) = dV/dq (gravity
along -z), and the Coriolis vector from the Christoffel symbols of M (derivatives of M by
central differences).  Joint frames must not be rotated (rpy = 0), which holds for both.
Coordinates: an optional planar root [x, z, pitch about y], then the joints in the order
given.
"""

import numpy as np
import yourdfpy

GRAVITY = 9.81
CHRISTOFFEL_STEP = 1e-5


def _rotation(axis, phi):
    """Rodrigues rotation about a unit axis."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(phi) * K + (1 - np.cos(phi)) * K @ K


class PlanarTree:
    def __init__(self, urdf_path, joint_order, planar_root: bool, axis=(0.0, 1.0, 0.0)):
        robot = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=False, load_meshes=False).robot
        self.links = {link.name: link for link in robot.links}
        self.joints = {j.child: j for j in robot.joints}  # child link -> joint
        self.root = next(name for name in self.links if name not in self.joints)
        self.axis = np.asarray(axis, dtype=float)
        self.planar_root = planar_root
        offset = 3 if planar_root else 0
        self.index = {name: offset + i for i, name in enumerate(joint_order)}
        self.n = offset + len(joint_order)

    def _pose(self, q, link):
        """(origin (3,), rotation angle about axis, ancestors [(q index, sign, pivot)])."""
        if link == self.root:
            if self.planar_root:
                origin = np.array([q[0], 0.0, q[1]])
                return origin, q[2], [(2, 1.0, origin)]
            return np.zeros(3), 0.0, []
        joint = self.joints[link]
        origin, phi, chain = self._pose(q, joint.parent)
        pos = origin + _rotation(self.axis, phi) @ joint.origin[:3, 3]
        if joint.type in ("revolute", "continuous"):
            sign = float(np.sign(joint.axis @ self.axis))
            k = self.index[joint.name]
            phi = phi + sign * q[k]
            chain = chain + [(k, sign, pos)]
        return pos, phi, chain

    def bodies(self, q):
        """Per massive link: (mass, inertia about the axis, CoM (3,), angle, ancestor chain)."""
        out = []
        for name, link in self.links.items():
            if link.inertial is None or link.inertial.mass == 0.0:
                continue
            origin, phi, chain = self._pose(q, name)
            com = origin + _rotation(self.axis, phi) @ link.inertial.origin[:3, 3]
            inertia = self.axis @ link.inertial.inertia @ self.axis
            out.append((link.inertial.mass, inertia, com, phi, chain))
        return out

    def jacobians(self, q, body):
        """CoM velocity Jacobian (3, n) and angular-rate row (n,) of one body."""
        _, _, com, _, chain = body
        Jv = np.zeros((3, self.n))
        Jw = np.zeros(self.n)
        if self.planar_root:
            Jv[0, 0] = Jv[2, 1] = 1.0
        for k, sign, pivot in chain:
            Jv[:, k] += sign * np.cross(self.axis, com - pivot)
            Jw[k] += sign
        return Jv, Jw

    def mass_matrix(self, q):
        M = np.zeros((self.n, self.n))
        for body in self.bodies(q):
            Jv, Jw = self.jacobians(q, body)
            M += body[0] * Jv.T @ Jv + body[1] * np.outer(Jw, Jw)
        return M

    def gravity(self, q):
        g = np.zeros(self.n)
        for body in self.bodies(q):
            Jv, _ = self.jacobians(q, body)
            g += body[0] * GRAVITY * Jv[2]
        return g

    def nonlinear_effects(self, q, v):
        """C(q, v) v + g(q) from the Christoffel symbols of M."""
        dM = np.empty((self.n, self.n, self.n))  # dM[:, :, k] = dM/dq_k
        for k in range(self.n):
            e = np.zeros(self.n)
            e[k] = CHRISTOFFEL_STEP
            dM[:, :, k] = (self.mass_matrix(q + e) - self.mass_matrix(q - e)) / (2 * CHRISTOFFEL_STEP)
        c = np.einsum("ijk,j,k->i", dM, v, v) - 0.5 * np.einsum("jki,j,k->i", dM, v, v)
        return c + self.gravity(q)
