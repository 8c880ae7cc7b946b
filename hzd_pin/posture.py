"""The robot's posture along a virtual constraint: everything the zero dynamics need from
the multibody model, as functions of the phase ``s`` alone.

On a zero-dynamics manifold the actuated joints follow ``q_b = q_r(s)``, so the body's
*shape* is a function of ``s``.  In the plane, the quantities below are then invariant
under translating the robot and rotate rigidly with the torso pitch ``theta``:

* ``rho_stance(s)``, ``rho_swing(s)`` -- position of each foot relative to the CoM with
  ``theta = 0`` (m).  With pitch, ``r_foot - r_CM = R(theta) rho(s)``;
* ``inertia(s)`` and ``beta(s)`` -- the angular momentum about the CoM (sigma_CM, the
  third of the paper's conjugate momenta p_{z,s}) is ``sigma = inertia(s) thetadot +
  beta(s) sdot``: the composite inertia about the CoM, and the momentum that the shape
  change generates (kg m^2).

:class:`PostureMap` evaluates them with one Pinocchio pass (forward kinematics with
``v = dq/ds``, ``a = d2q/ds2`` and the centroidal map and its variation along ``dq/ds``),
together with their first (and for ``rho`` second) derivatives in ``s`` -- exactly, no
finite differences.  The zero dynamics (:mod:`hzd_pin.zero_dynamics`) combine them with
the closed-form planar rotation below.

Rotation about +y restricted to (x, z): ``R(theta) = [[cos, sin], [-sin, cos]]``, so a
positive pitch turns +z towards +x; ``dR/dtheta = R(theta) @ OMEGA``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pinocchio as pin

from .robot import FiveLinkRobot
from .virtual_constraints import VirtualConstraint

__all__ = ["Posture", "PostureMap", "rotation", "OMEGA"]

OMEGA = np.array([[0.0, 1.0], [-1.0, 0.0]])  # R(theta)^T dR/dtheta, planar generator
_WORLD = pin.LOCAL_WORLD_ALIGNED
_SIGMA_ROW = 4  # row of the y angular momentum in Pinocchio's 6 x nv centroidal map


def rotation(theta: float) -> np.ndarray:
    """R(theta) acting on (x, z) vectors: rotation by ``theta`` about +y."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, s], [-s, c]])


class Posture(NamedTuple):
    """Shape quantities at one phase value (see the module docstring). Units m, kg m^2.

    ``q``, ``dq``, ``ddq`` are Pinocchio-ordered 7-vectors of the posture and its s-
    derivatives with the root at the origin (x = z = pitch = 0).
    """

    s: float
    q: np.ndarray  # (7,) rad
    dq: np.ndarray  # (7,) rad per unit s
    ddq: np.ndarray  # (7,)
    rho_stance: np.ndarray  # (2,)
    drho_stance: np.ndarray  # (2,) per unit s
    ddrho_stance: np.ndarray  # (2,)
    rho_swing: np.ndarray
    drho_swing: np.ndarray
    ddrho_swing: np.ndarray
    inertia: float
    dinertia: float  # per unit s
    beta: float
    dbeta: float


class PostureMap:
    """Evaluates :class:`Posture` for one robot, stance leg and virtual constraint.

    Owns a private Pinocchio ``Data``; cheap to build (one per phase of a step).
    """

    def __init__(self, robot: FiveLinkRobot, constraint: VirtualConstraint, stance: int = 1):
        self.robot = robot
        self.constraint = constraint
        self.stance = stance
        self._model = robot.model
        self._data = robot.model.createData()
        st, sw = robot.legs if stance == 1 else robot.legs[::-1]
        self._foot_ids = (self._model.getFrameId(st.foot), self._model.getFrameId(sw.foot))
        # q_r in Pinocchio order and signs, in the power basis: q(s) = C @ [1, s, ..., s^M]
        M = constraint.degree
        C = np.zeros((robot.nq, M + 1))
        C[robot.qb_index(stance)] = robot.qb_sign(stance)[:, None] * constraint.power_coefficients
        k = np.arange(M + 1, dtype=float)
        self._C, self._C1, self._C2 = C, C[:, 1:] * k[1:], C[:, 2:] * (k[2:] * (k[2:] - 1.0))
        self._k = k

    def configuration(self, s: float, theta: float = 0.0) -> np.ndarray:
        """Pinocchio q of the posture at ``s`` with root translation 0 and pitch ``theta``."""
        q = self._C @ np.power(s, self._k)
        q[2] = theta
        return q

    def __call__(self, s: float) -> Posture:
        model, data = self._model, self._data
        p = np.power(s, self._k)  # [1, s, ..., s^M]
        q, dq, ddq = self._C @ p, self._C1 @ p[:-1], self._C2 @ p[:-2]
        pin.forwardKinematics(model, data, q, dq, ddq)
        pin.centerOfMass(model, data, q, dq, ddq, False)
        com, vcom, acom = data.com[0][::2], data.vcom[0][::2], data.acom[0][::2]  # (x, z)
        feet = []
        for fid in self._foot_ids:
            pos = pin.updateFramePlacement(model, data, fid).translation[::2]
            vel = pin.getFrameVelocity(model, data, fid, _WORLD).linear[::2]
            acc = pin.getFrameClassicalAcceleration(model, data, fid, _WORLD).linear[::2]
            feet += (pos - com, vel - vcom, acc - acom)
        pin.computeCentroidalMapTimeVariation(model, data, q, dq)
        row, drow = data.Ag[_SIGMA_ROW], data.dAg[_SIGMA_ROW]
        # dq, ddq vanish on the root columns, so the products only see the joints
        return Posture(s, q, dq, ddq, *feet, row[2], drow[2], row @ dq, drow @ dq + row @ ddq)
