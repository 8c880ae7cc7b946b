#!/usr/bin/env python3
"""Optimize the bundled reference gaits (gaits/*.json) at 2.0 m/s, the paper's closed-loop speed.

    python scripts/make_bundled_gaits.py [--out gaits]

Chain (each step warm-starts from the previous gait, as `hzd-pin optimize --init` does):
rigid without the stability bound (cold start) -> rigid |Lambda| <= 1.0 -> rigid <= 0.9;
compliant (peat) from the unbounded rigid gait -> compliant <= 1.0 -> compliant <= 0.9.
Writes only gaits whose optimization converged; prints a line per gait (CoT, |Lambda|, time).
"""

import argparse
import sys
import time
from pathlib import Path

from hzd_pin.gait import save_gait
from hzd_pin.ground import load_ground
from hzd_pin.optimization import OptimizationOptions, gait_from_solution, solve
from hzd_pin.robot import FiveLinkRobot

SPEED = 2.0  # m/s
CHAIN = [  # (name, ground, max_floquet, warm start from)
    ("rigid_2.0_free", "rigid", None, None),
    ("rigid_2.0", "rigid", 1.0, "rigid_2.0_free"),
    ("rigid_2.0_floquet0.9", "rigid", 0.9, "rigid_2.0"),
    ("compliant_2.0_free", "peat", None, "rigid_2.0_free"),
    ("compliant_2.0", "peat", 1.0, "compliant_2.0_free"),
    ("compliant_2.0_floquet0.9", "peat", 0.9, "compliant_2.0"),
]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "gaits"))
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(exist_ok=True)
    robot = FiveLinkRobot()
    done = {}
    for name, ground, bound, start in CHAIN:
        if start is not None and start not in done:
            print(f"{name}: skipped (its warm start {start} did not converge)")
            continue
        t0 = time.perf_counter()
        problem, result = solve(robot, load_ground(ground), SPEED, OptimizationOptions(max_floquet=bound),
                                init=done.get(start))
        if not result.success:
            print(f"{name}: did not converge (max violation {result.max_violation:.2e}: {result.worst_constraints[:2]})")
            continue
        gait, step, floquet = gait_from_solution(problem, result.x, result)
        done[name] = gait
        if not name.endswith("_free"):
            save_gait(gait, out / f"{name}.json")
        print(f"{name}: CoT {gait.cost_of_transport:.4f}, max |Lambda| {floquet.max_abs:.4f}, step {gait.step_length:.3f} m, "
              f"t_ssp {gait.t_ssp:.3f} s, t_flight {gait.t_flight:.3f} s, {result.iterations} iterations, "
              f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
