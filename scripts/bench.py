#!/usr/bin/env python3
"""Benchmarks of the hybrid-zero-dynamics machinery (issue: one step, monodromy, FD check).

    python scripts/bench.py [--repeats 7] [--json out.json]

For one compliant and one rigid periodic step (the test fixtures in tests/data) at
rtol 1e-8 it prints: RHS evaluations, wall time of one step (median of repeats), wall time
of the monodromy (variational step + saltation products), wall time of the central
finite-difference Poincare Jacobian, their ratio measured in the same run, and how far the
two multiplier sets are apart.  A second table compares integrators for the stance phase
(work-precision: error of the step map against an rtol 1e-12 reference, and time).
Medians over repeats; these machines are noisy.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from hzd_pin.floquet import floquet_multipliers
from hzd_pin.ground import load_ground
from hzd_pin.robot import FiveLinkRobot
from hzd_pin.stability import floquet_finite_difference, monodromy
from hzd_pin.step import HybridRunner, StepOptions

FIXTURES = Path(__file__).resolve().parent.parent / "tests" / "data"
CASES = {"compliant": "periodic_peat.json", "rigid": "periodic_rigid.json"}
RTOL = 1e-8  # the benchmark tolerance
ATOL = 1e-10


def load_case(name: str):
    data = json.loads((FIXTURES / CASES[name]).read_text())
    return data, load_ground(data["ground"])


def runner(robot, data, ground, **options) -> HybridRunner:
    return HybridRunner(robot, data["alpha_ssp"], data["alpha_flight"], data["xi_ssp"], data["xi_flight"],
                        ground, StepOptions(**options))


def median_time(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def bench_case(robot, name: str, repeats: int, ssp_method: str) -> dict:
    data, ground = load_case(name)
    z = np.array(data["z_ssp_plus"])
    # a fresh runner per repeat: the posture tables are part of the cost
    t_step, res = median_time(lambda: runner(robot, data, ground, rtol=RTOL, atol=ATOL, ssp_method=ssp_method).step(z),
                              repeats)
    run = runner(robot, data, ground, rtol=RTOL, atol=ATOL, ssp_method=ssp_method)

    def variational():
        fresh = runner(robot, data, ground, rtol=RTOL, atol=ATOL, ssp_method=ssp_method)
        step = fresh.step(z, variational=True)
        M, flow = monodromy(fresh, step)
        return floquet_multipliers(M, flow)

    t_mono, fl = median_time(variational, repeats)
    t_fd, fd = median_time(lambda: floquet_finite_difference(run, res.z_flight_minus), max(1, repeats // 2))
    n = min(len(fl.multipliers), len(fd.multipliers))
    lam_v = np.sort_complex(fl.multipliers[:n])
    lam_f = np.sort_complex(fd.multipliers[:n])
    return {
        "case": name, "ssp_method": run.ssp_method, "rhs_evaluations": res.nfev,
        "step_ms": 1e3 * t_step, "monodromy_ms": 1e3 * t_mono, "fd_poincare_ms": 1e3 * t_fd,
        "fd_over_monodromy": t_fd / t_mono, "max_abs_variational": fl.max_abs, "max_abs_fd": fd.max_abs,
        "multiplier_gap": float(np.abs(lam_v - lam_f).max()) if n else float("nan"),
        "trivial": complex(fl.trivial), "flow_residual": fl.flow_residual,
    }


def work_precision(robot, name: str, repeats: int) -> list[dict]:
    data, ground = load_case(name)
    z = np.array(data["z_ssp_plus"])
    ref = runner(robot, data, ground, rtol=1e-12, atol=1e-13, ssp_method="DOP853").step(z).z_next
    rows = []
    for method in ("Radau", "DOP853", "RK45", "LSODA"):
        for rtol in (1e-6, 1e-8, 1e-10):
            t, res = median_time(lambda: runner(robot, data, ground, rtol=rtol, atol=rtol * 1e-2,
                                                ssp_method=method).step(z), repeats)
            err = float(np.max(np.abs(res.z_next - ref) / np.maximum(np.abs(ref), 1.0))) if res.success else float("nan")
            rows.append({"case": name, "method": method, "rtol": rtol, "ms": 1e3 * t, "nfev": res.nfev, "error": err})
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", default=None, help="also write the numbers to this file")
    args = parser.parse_args(argv)
    robot = FiveLinkRobot()
    rows = [bench_case(robot, name, args.repeats, None) for name in CASES]
    print(f"one step and its monodromy at rtol {RTOL:g} (SSP: default integrator per ground, flight "
          f"{StepOptions().flight_method}); median of {args.repeats}")
    print(f"{'case':<10}{'SSP':>7}{'RHS evals':>10}{'step ms':>9}{'monodromy ms':>14}{'FD Jacobian ms':>16}{'FD/mono':>9}"
          f"{'max|L| var':>12}{'max|L| FD':>11}{'gap':>9}")
    for r in rows:
        print(f"{r['case']:<10}{r['ssp_method']:>7}{r['rhs_evaluations']:>10}{r['step_ms']:>9.1f}{r['monodromy_ms']:>14.1f}"
              f"{r['fd_poincare_ms']:>16.1f}{r['fd_over_monodromy']:>9.2f}{r['max_abs_variational']:>12.6f}"
              f"{r['max_abs_fd']:>11.6f}{r['multiplier_gap']:>9.1e}")
    wp = [row for name in CASES for row in work_precision(robot, name, max(3, args.repeats // 2))]
    print("\nintegrator of the stance phase (flight: DOP853): error of the step map vs rtol 1e-12, time")
    print(f"{'case':<10}{'method':<8}{'rtol':>8}{'ms':>9}{'nfev':>7}{'error':>10}")
    for r in wp:
        print(f"{r['case']:<10}{r['method']:<8}{r['rtol']:>8.0e}{r['ms']:>9.1f}{r['nfev']:>7}{r['error']:>10.1e}")
    if args.json:
        Path(args.json).write_text(json.dumps({"steps": rows, "work_precision": wp}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
