"""Fixtures shared by the test modules: the bundled robot and the heuristic controller."""

import pytest

from hzd_pin.ground import load_ground
from hzd_pin.initial_guess import heuristic_gait
from hzd_pin.robot import FiveLinkRobot
from hzd_pin.step import HybridRunner, StepOptions


@pytest.fixture(scope="session")
def robot():
    return FiveLinkRobot()


@pytest.fixture(scope="session")
def guess():
    return heuristic_gait(2.0)


def make_runner(robot, guess, ground_name, **options) -> HybridRunner:
    """The heuristic controller on a packaged ground."""
    return HybridRunner(robot, guess.alpha_ssp, guess.alpha_flight, guess.xi_ssp, guess.xi_flight,
                        load_ground(ground_name), StepOptions(**options))
