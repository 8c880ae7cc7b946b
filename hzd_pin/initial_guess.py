"""Heuristic running gaits to start from: postures by hand, not by optimization.

:func:`heuristic_gait` builds Bézier coefficients by linear interpolation between four
hand-chosen postures of a running stride (touchdown, take-off, landing), scaled by the
requested speed, and the matching initial zero-dynamics state (stance foot exactly at the
touchdown point).  The result is a physically sensible, *non-periodic* step: what the
optimizer (and the tests of the hybrid machinery) start from.

Posture angles (rad) follow the package conventions: thigh absolute angle
``theta_HAT + theta_H`` > 0 points the thigh backward, knee flexion > 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["HeuristicGait", "heuristic_gait"]

TORSO_PITCH = 0.1  # rad, slight forward lean of running
STANCE_THIGH = (-0.35, 0.35)  # absolute stance-thigh angle at touchdown / take-off
SWING_THIGH = (0.40, -0.10, -0.45)  # swing thigh at touchdown, take-off, landing
STANCE_KNEE = (0.15, 0.35, 0.60)  # stance knee at touchdown, take-off, end of flight
SWING_KNEE = (0.80, 1.30, 0.20)  # swing knee at touchdown, take-off, landing
MID_STANCE_FLEXION = 0.25  # extra stance-knee flexion in mid stance (the leg spring)
SSP_SPAN = (-0.12, 0.14)  # m, x_CM relative to the stance foot at touchdown / take-off
FLIGHT_END = 0.40  # m, x_CM relative to the old stance foot at landing
TOUCHDOWN_SINK = 0.2  # downward CoM speed at touchdown per m/s of running speed
REFERENCE_SPEED = 2.0  # m/s, the speed the postures above were drawn for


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


def _line(a, b, n=7):
    return np.linspace(a, b, n)


def heuristic_gait(speed: float = REFERENCE_SPEED) -> HeuristicGait:
    """A hand-made running step at ``speed`` (m/s); stride lengths scale with speed."""
    if not 0.5 <= speed <= 5.0:
        raise ValueError(f"speed must be in [0.5, 5] m/s, got {speed}")
    th = TORSO_PITCH
    k = speed / REFERENCE_SPEED
    alpha_ssp = np.array([
        _line(STANCE_THIGH[0] - th, STANCE_THIGH[1] - th),
        _line(SWING_THIGH[0] - th, SWING_THIGH[1] - th),
        _line(STANCE_KNEE[0], STANCE_KNEE[1]),
        _line(SWING_KNEE[0], SWING_KNEE[1]),
    ])
    alpha_ssp[2, 2:5] += MID_STANCE_FLEXION
    alpha_flight = np.array([
        _line(STANCE_THIGH[1] - th, STANCE_THIGH[1] + 0.1 - th),
        _line(SWING_THIGH[1] - th, SWING_THIGH[2] - th),
        _line(STANCE_KNEE[1], STANCE_KNEE[2]),
        _line(SWING_KNEE[1], SWING_KNEE[2]),
    ])
    xi_ssp = (SSP_SPAN[0], SSP_SPAN[1])
    xi_flight = (SSP_SPAN[1], SSP_SPAN[1] + k * (FLIGHT_END - SSP_SPAN[1]))
    return HeuristicGait(alpha_ssp, alpha_flight, xi_ssp, xi_flight, th, speed, -TOUCHDOWN_SINK * speed)
