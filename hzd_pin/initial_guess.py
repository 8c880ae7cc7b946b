"""Heuristic running gaits to start from: postures by hand, not by optimization.

:func:`heuristic_gait` builds the Bézier coefficients of both phases from three
hand-chosen boundary postures of a running stride -- touchdown (TD), take-off (TO) and
landing (LD, which is the touchdown posture with the legs relabelled, eq. 10) -- by linear
interpolation plus a mid-phase knee bend, so that the joint angles are continuous through
both transitions (the position part of hybrid invariance holds by construction; the rates
do not).  The result is a physically sensible, *non-periodic* step: what the optimizer's
cold start (and the tests of the hybrid machinery) begin from.

Posture angles (rad) follow the package conventions: thigh absolute angle
``theta_HAT + theta_H`` > 0 points the thigh backward, knee flexion > 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ParameterError

__all__ = ["HeuristicGait", "heuristic_gait", "REFERENCE_SPEED"]

TORSO_PITCH = 0.1  # rad, slight forward lean of running
# absolute thigh angles and knee angles, [stance, swing], at touchdown and take-off
THIGH_TD, KNEE_TD = (-0.35, 0.40), (0.15, 0.80)
THIGH_TO, KNEE_TO = (0.35, -0.10), (0.35, 1.30)
STANCE_FLEXION = 0.25  # extra stance-knee flexion in mid stance (the leg spring)
SWING_FOLD = 0.3  # extra knee flexion of the old stance leg as it starts to swing in flight
SSP_SPAN = (-0.12, 0.14)  # m, x_CM relative to the stance foot at touchdown / take-off
FLIGHT_END = 0.40  # m, x_CM relative to the old stance foot at landing (at REFERENCE_SPEED)
TOUCHDOWN_SINK = 0.2  # downward CoM speed at touchdown per m/s of running speed
REFERENCE_SPEED = 2.0  # m/s, the speed the postures above were drawn for
SWAP = [1, 0, 3, 2]  # relabelling R of eq. (10) on q_b = [H_st, H_sw, K_st, K_sw]


@dataclass(frozen=True)
class HeuristicGait:
    """Parameters of a heuristic step (see :func:`heuristic_gait`)."""

    alpha_ssp: np.ndarray  # (4, 7)
    alpha_flight: np.ndarray  # (4, 7)
    xi_ssp: tuple  # (2,) m
    xi_flight: tuple  # (2,) m
    theta: float  # torso pitch at touchdown, rad
    xdot: float  # m/s
    zdot: float  # m/s


def _posture(thighs, knees, theta: float) -> np.ndarray:
    """q_b = [H_st, H_sw, K_st, K_sw] from absolute thigh angles and knees."""
    return np.array([thighs[0] - theta, thighs[1] - theta, knees[0], knees[1]])


def _bump(n: int = 7) -> np.ndarray:
    """Bezier coefficients of a bump that is 0 at both ends and ~1 in the middle."""
    return np.sin(np.linspace(0.0, np.pi, n)) * 1.3


def heuristic_gait(speed: float = REFERENCE_SPEED) -> HeuristicGait:
    """A hand-made running step at ``speed`` (m/s); the flight length scales with speed."""
    if not 0.5 <= speed <= 5.0:
        raise ParameterError(f"a cold start (the hand-made initial gait) needs a speed in [0.5, 5] m/s, got {speed}; "
                             "warm-start from a gait file for other speeds (--init GAIT.json)")
    th = TORSO_PITCH
    td = _posture(THIGH_TD, KNEE_TD, th)
    to = _posture(THIGH_TO, KNEE_TO, th)
    ld = td[SWAP]  # landing posture of the flight's legs: the touchdown posture relabelled
    alpha_ssp = np.linspace(td, to, 7).T
    alpha_ssp[2] += STANCE_FLEXION * _bump()
    alpha_flight = np.linspace(to, ld, 7).T
    alpha_flight[2] += SWING_FOLD * _bump()  # the old stance leg folds as it starts to swing
    k = speed / REFERENCE_SPEED
    xi_ssp = (SSP_SPAN[0], SSP_SPAN[1])
    xi_flight = (SSP_SPAN[1], SSP_SPAN[1] + k * (FLIGHT_END - SSP_SPAN[1]))
    return HeuristicGait(alpha_ssp, alpha_flight, xi_ssp, xi_flight, th, speed, -TOUCHDOWN_SINK * speed)
