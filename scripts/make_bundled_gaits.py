#!/usr/bin/env python3
"""Optimize the bundled reference gaits (gaits/*.json) at 2.0 m/s, the paper's closed-loop speed.

    python scripts/make_bundled_gaits.py [--out gaits] [--max-iterations 50]

Chain (each step warm-starts from the previous gait, as `hzd-pin optimize --init` does), with
the defaults of `hzd-pin optimize` (SLSQP, 2 cm swing-foot clearance):
rigid without the stability bound (cold start) -> rigid |Lambda| <= 1.0 -> rigid <= 0.9;
compliant (peat) from the unbounded rigid gait -> compliant <= 1.0; compliant <= 0.9 from the
unbounded compliant gait.  The |Lambda| <= 0.9 gaits (the closed-loop study gaits) also bound the
flight to >= 0.05 s (`--min-flight-time`): the optimizer otherwise shortens it to ~0.02 s, and
perturbed closed-loop steps then fail to take off in time.  Writes only gaits whose
optimization converged; prints a line per gait (CoT, |Lambda|, time).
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
MIN_FLIGHT_09 = 0.05  # s, for the closed-loop study gaits (see the docstring)
CHAIN = [  # (name, ground, max_floquet, min_flight_time, warm start from)
    ("rigid_2.0_free", "rigid", None, 0.0, None),
    ("rigid_2.0", "rigid", 1.0, 0.0, "rigid_2.0_free"),
    ("rigid_2.0_floquet0.9", "rigid", 0.9, MIN_FLIGHT_09, "rigid_2.0"),
    ("compliant_2.0_free", "peat", None, 0.0, "rigid_2.0_free"),
    ("compliant_2.0", "peat", 1.0, 0.0, "compliant_2.0_free"),
    ("compliant_2.0_floquet0.9", "peat", 0.9, MIN_FLIGHT_09, "compliant_2.0_free"),
]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "gaits"))
    parser.add_argument("--max-iterations", type=int, default=OptimizationOptions.max_iterations,
                        help="per optimizer stage")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if not out.is_dir():
        parser.error(f"--out {out} is not a directory")
    robot = FiveLinkRobot()
    done = {}
    for name, ground, bound, min_flight, start in CHAIN:
        if start is not None and start not in done:
            print(f"{name}: skipped (its warm start {start} did not converge)")
            continue
        t0 = time.perf_counter()
        options = OptimizationOptions(max_floquet=bound, min_flight_time=min_flight, max_iterations=args.max_iterations)
        problem, result = solve(robot, load_ground(ground), SPEED, options, init=done.get(start))
        if not result.success:
            print(f"{name}: did not converge (max violation {result.max_violation:.2e}: {result.worst_constraints[:2]})")
            continue
        gait, step, floquet = gait_from_solution(problem, result.x, result)
        done[name] = gait
        if not name.endswith("_free"):
            save_gait(gait, out / f"{name}.json")
        print(f"{name}: CoT {gait.cost_of_transport:.4f}, max |Lambda| {floquet.max_abs:.4f}, step {gait.step_length:.3f} m, "
              f"t_ssp {gait.t_ssp:.3f} s, t_flight {gait.t_flight:.3f} s, {result.iterations} iterations, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
