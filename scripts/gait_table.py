#!/usr/bin/env python3
"""Print the results table of gait files (default: the bundled gaits/*.json) as Markdown.

    python scripts/gait_table.py [GAIT.json ...]
"""

import sys
from pathlib import Path

import numpy as np

from hzd_pin.gait import load_gait

GAITS = Path(__file__).resolve().parent.parent / "gaits"
WEIGHT = 15.04 * 9.81  # N, the bundled robot


def main(argv=None) -> int:
    paths = [Path(p) for p in (argv or sys.argv[1:])] or sorted(GAITS.glob("*.json"))
    print("| gait | ground | max abs Lambda bound | CoT | step length m | step frequency Hz | t_ssp / t_flight s "
          "| max abs Lambda | peak Fz (body weights) | iterations | wall time s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for path in paths:
        g = load_gait(path)
        bound = g.solver.get("max_floquet")
        peak = float(np.max(g.trajectory.force[:, 1])) / WEIGHT
        print(f"| {path.stem} | {g.ground['kind']} | {'none' if bound is None else bound} | {g.cost_of_transport:.4f} "
              f"| {g.step_length:.3f} | {1.0 / (g.t_ssp + g.t_flight):.2f} | {g.t_ssp:.3f} / {g.t_flight:.3f} "
              f"| {g.floquet['max_abs']:.5f} | {peak:.2f} | {g.solver.get('iterations', '-')} "
              f"| {g.solver.get('wall_time_s', float('nan')):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
