#!/usr/bin/env python3
"""Write the periodic orbits the tests and benchmarks use (tests/data/periodic_*.json).

    python scripts/make_test_orbits.py

The controller is the heuristic gait at 2.0 m/s (hzd_pin.initial_guess); for each ground
the limit cycle of that fixed controller is found by Newton on the step map
(hzd_pin.stability.periodic_orbit) at rtol 1e-12.  These are periodic orbits of the hybrid
zero dynamics, not optimized gaits (no constraints, no hybrid invariance): the right thing
to test monodromy and Floquet multipliers on.
"""

import json
import sys
from pathlib import Path

import numpy as np

from hzd_pin.ground import load_ground
from hzd_pin.initial_guess import heuristic_gait
from hzd_pin.robot import FiveLinkRobot
from hzd_pin.stability import periodic_orbit
from hzd_pin.step import HybridRunner, StepOptions

OUT = Path(__file__).resolve().parent.parent / "tests" / "data"
RIGID_TOUCHDOWN_XI = -0.05  # m, where the heuristic rigid stance starts pushing on the ground


def main() -> int:
    robot = FiveLinkRobot()
    guess = heuristic_gait(2.0)
    OUT.mkdir(parents=True, exist_ok=True)
    for ground_name in ("peat", "rigid"):
        run = HybridRunner(robot, guess.alpha_ssp, guess.alpha_flight, guess.xi_ssp, guess.xi_flight,
                           load_ground(ground_name), StepOptions(rtol=1e-12, atol=1e-12, ssp_method="DOP853"))
        if run.kind == "compliant":
            z0 = run.step(run.touchdown_state(guess.theta, guess.xdot, guess.zdot)).z_next
        else:
            z0 = np.array([RIGID_TOUCHDOWN_XI, run.ssp.kappa(RIGID_TOUCHDOWN_XI) * guess.xdot])
        z, step, residual = periodic_orbit(run, z0)
        data = {
            "ground": ground_name,
            "alpha_ssp": guess.alpha_ssp.tolist(), "alpha_flight": guess.alpha_flight.tolist(),
            "xi_ssp": list(guess.xi_ssp), "xi_flight": list(guess.xi_flight),
            "z_ssp_plus": z.tolist(), "t_ssp": step.t_ssp, "t_flight": step.t_flight,
            "step_length": step.step_length, "fixed_point_residual": residual,
            "note": "limit cycle of the fixed heuristic controller (scripts/make_test_orbits.py)",
        }
        path = OUT / f"periodic_{ground_name}.json"
        path.write_text(json.dumps(data, indent=1) + "\n")
        print(f"{path}: residual {residual:.1e}, t_ssp {step.t_ssp:.4f} s, t_flight {step.t_flight:.4f} s, "
              f"speed {step.step_length / step.t_step:.3f} m/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
