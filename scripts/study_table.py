#!/usr/bin/env python3
"""Print a study folder's table (``hzd-pin sweep --out DIR``) as a Markdown table.

    python scripts/study_table.py DIR [DIR ...]

Columns: point, status, CoT, max |Lambda|, step length, step frequency, t_ssp / t_flight, peak
F_z (body weights), per-step energy: negative actuator work, ground dissipation (damping or
impact), and the optimizer's iterations (last stage) and the point's wall time.
"""

import sys

from hzd_pin.study import load_table


def main(argv) -> int:
    print("| point | status | CoT | max abs Lambda | step m | Hz | t_ssp / t_flight s | peak Fz (bw) "
          "| W- J | dissipated J | its | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for folder in argv:
        for r in sorted(load_table(folder), key=lambda r: (r["ground"], str(r["max_floquet"]), r["stiffness"],
                                                           r["speed"])):
            if r.get("status") != "converged":
                print(f"| {r['key']} | failed: {r.get('reason', '')[:90]} |" + " |" * 10)
                continue
            print(f"| {r['key']} | ok | {r['cost_of_transport']:.4f} | {r['max_abs_floquet']:.5f} "
                  f"| {r['step_length_m']:.3f} | {r['step_frequency_hz']:.2f} | {r['t_ssp_s']:.3f} / {r['t_flight_s']:.3f} "
                  f"| {r['peak_normal_force_bw']:.2f} | {r['negative_actuator_J']:.2f} | {r['dissipated_J']:.3f} "
                  f"| {r['iterations']} | {r['point_wall_time_s']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
