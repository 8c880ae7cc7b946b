#!/usr/bin/env python3
"""Benchmark of the gait optimization (issue 4): cold- and warm-start times to a converged gait.

    python scripts/bench_optimize.py [--repeats 3] [--cases rigid_cold,compliant_cold,compliant_warm]
                                     [--json out.json]   (JSON: {"jacobian": [...], "optimization": [...]})

Cases, each at 2.0 m/s with max |Lambda| <= 1.0, exactly the pipeline of ``hzd-pin optimize``:

* ``rigid_cold``      rigid ground from the heuristic cold start (target <= 30 s);
* ``compliant_cold``  peat from the cold start (rigid first, then continuation; target <= 120 s);
* ``compliant_warm``  peat warm-started from the neighbouring 2.1 m/s compliant gait (target <= 20 s).
  The 2.1 m/s gait is made first (untimed) by a warm start from ``gaits/compliant_2.0.json``.

``--lazy-margin M`` sets ``hzd_pin.optimization.FLOQUET_LAZY_MARGIN`` (default 0.05; ``inf``: the
h_Lambda row is computed in every Jacobian, as before session 8) for paired comparisons.

``--floquet-row-refresh K`` sets ``OptimizationOptions.floquet_row_refresh`` (default: the library's, 1 =
exact h_Lambda rows; K > 1: Broyden secant rows in between, compliant ground inside the bound).

``--batch-columns`` integrates the compliant SSP's finite-difference columns as one batch
(``OptimizationOptions.batch_columns = True``, session 13, opt-in; the 2.1 m/s neighbour is made with
the library's default either way, so both runs warm-start from the same gait).  The Jacobian table
times both.

``--jobs N`` runs every optimization with N processes sharing each Jacobian (``hzd-pin optimize
--jobs``; default 1).  ``--jacobian`` first prints the per-Jacobian table: one finite-difference
Jacobian at the bundled 2.0 m/s gait of each ground (with the Floquet row), 1 process vs N vs N
with OpenBLAS's threads not limited to one per process (the code before session 15), the three
interleaved repeat by repeat; medians of the repeats and the ratios measured in the same run.

Prints one row per case: median / min / max wall time over the repeats, whether every repeat
converged, CoT, max |Lambda| and iterations of the last repeat, and the target.  Wall times are
medians because these machines are noisy; the ratio to the target is measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

from hzd_pin.gait import load_gait
from hzd_pin.ground import load_ground
from hzd_pin.optimization import OptimizationOptions, gait_from_solution, solve
from hzd_pin.robot import FiveLinkRobot

GAITS = Path(__file__).resolve().parent.parent / "gaits"
SPEED, NEIGHBOUR_SPEED = 2.0, 2.1  # m/s
BOUND = 1.0  # max |Lambda|
TARGETS = {"rigid_cold": 30.0, "compliant_cold": 120.0, "compliant_warm": 20.0}  # s, the targets


def _neighbour(robot, jobs: int = 1) -> object:
    """The 2.1 m/s compliant gait (warm start from the bundled 2.0 m/s one), untimed."""
    problem, result = solve(robot, load_ground("peat"), NEIGHBOUR_SPEED,
                            OptimizationOptions(max_floquet=BOUND, jacobian_workers=jobs),
                            init=load_gait(GAITS / "compliant_2.0.json"))
    if not result.success:
        raise SystemExit(f"bench_optimize: the {NEIGHBOUR_SPEED} m/s neighbour did not converge: "
                         f"{result.worst_constraints[:2]}")
    return gait_from_solution(problem, result.x, result)[0]


def jacobian_table(robot, jobs: int, repeats: int) -> list[dict]:
    """Median wall time of one Jacobian per ground: 1 process, ``jobs`` processes, and ``jobs``
    processes with OpenBLAS's own threads left on in each (the limit of
    ``GaitProblem.jacobians`` patched out: the baseline before it).  The configurations are
    interleaved repeat by repeat in a rotating order, so that a noisy machine's drifts hit all of them
    alike."""
    import contextlib

    from hzd_pin import optimization
    from hzd_pin.optimization import GaitProblem, decision_vector_from_gait

    limited = optimization.threadpool_limits
    configs = (("serial", 1, limited), ("shared", jobs, limited),
               ("shared_unlimited", jobs, lambda **kwargs: contextlib.nullcontext()))
    rows = []
    for kind, ground, gait, batch in (("rigid", "rigid", "rigid_2.0", False), ("compliant", "peat", "compliant_2.0", False),
                                      ("compliant, SSP columns batched (--batch-columns)", "peat", "compliant_2.0", True)):
        problems = {}
        for name, workers, _ in configs:
            # exact rows in every repeat (the secant rows would make every other repeat cheaper)
            problems[name] = GaitProblem(robot, load_ground(ground), SPEED,
                                         OptimizationOptions(max_floquet=BOUND, jacobian_workers=workers,
                                                             floquet_row_refresh=1, batch_columns=batch))
        x = decision_vector_from_gait(problems["serial"], load_gait(GAITS / f"{gait}.json"))
        runs = {name: [] for name, _, _ in configs}
        try:
            for k in range(repeats):
                for name, _, limit in configs[k % len(configs):] + configs[:k % len(configs)]:  # the order rotates
                    optimization.threadpool_limits = limit
                    problems[name].evaluate(x)
                    t0 = time.perf_counter()
                    problems[name].jacobians(x)
                    runs[name].append(time.perf_counter() - t0)
        finally:
            optimization.threadpool_limits = limited
        times = {name: statistics.median(r) for name, r in runs.items()}
        rows.append({"ground": kind, "serial_s": times["serial"], "shared_s": times["shared"],
                     "shared_unlimited_s": times["shared_unlimited"], "jobs": jobs,
                     "speedup": times["serial"] / times["shared"],
                     "limit_gain": times["shared_unlimited"] / times["shared"]})
    return rows


def run_case(robot, case: str, init=None, jobs: int = 1, refresh: int | None = None, overrides=None):
    ground = load_ground("rigid" if case.startswith("rigid") else "peat")
    options = replace(OptimizationOptions(max_floquet=BOUND, jacobian_workers=jobs), **(overrides or {}))
    if refresh is not None:
        options = replace(options, floquet_row_refresh=refresh)
    t0 = time.perf_counter()
    problem, result = solve(robot, ground, SPEED, options, init=init)
    wall = time.perf_counter() - t0
    return {"wall_time_s": wall, "success": bool(result.success), "cot": float(result.cot),
            "max_abs": float(problem.evaluate(result.x)["max_abs"]), "iterations": int(result.iterations)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cases", default=",".join(TARGETS))
    parser.add_argument("--json", default=None, help='also write {"jacobian": [...], "optimization": [...]} as JSON (each case with its "runs")')
    parser.add_argument("--jobs", type=int, default=1, help="processes sharing each Jacobian (default 1)")
    parser.add_argument("--jacobian", action="store_true", help="first the per-Jacobian table (1 vs --jobs)")
    parser.add_argument("--floquet-row-refresh", type=int, default=None,
                        help="OptimizationOptions.floquet_row_refresh (default: the library's; 1: h_Lambda's rows "
                             "exact in every Jacobian)")
    parser.add_argument("--batch-columns", action="store_true",
                        help="OptimizationOptions.batch_columns = True: the compliant SSP's finite-difference "
                             "columns integrated as one batch (session 13, opt-in)")
    parser.add_argument("--lazy-margin", type=float, default=None,
                        help="FLOQUET_LAZY_MARGIN for this run (inf: the h_Lambda row in every Jacobian)")
    args = parser.parse_args(argv)
    if args.lazy_margin is not None:
        from hzd_pin import optimization

        optimization.FLOQUET_LAZY_MARGIN = args.lazy_margin
    cases = [c for c in args.cases.split(",") if c]
    unknown = set(cases) - set(TARGETS)
    if unknown:
        parser.error(f"unknown case(s) {', '.join(sorted(unknown))}; valid: {', '.join(TARGETS)}")
    robot = FiveLinkRobot()
    jacobian_rows = []
    if args.jacobian:
        jobs = max(args.jobs, 2)
        print(f"one finite-difference Jacobian (bundled 2.0 m/s gait, with the Floquet row), median of {args.repeats}")
        print(f"| ground | 1 process s | {jobs} processes s | speed-up | {jobs} processes, BLAS threads "
              f"not limited (before) s | gain of the limit |")
        print("|---|---|---|---|---|---|")
        jacobian_rows = jacobian_table(robot, jobs, args.repeats)
        for r in jacobian_rows:
            print(f"| {r['ground']} | {r['serial_s']:.2f} | {r['shared_s']:.2f} | {r['speedup']:.2f} | "
                  f"{r['shared_unlimited_s']:.2f} | {r['limit_gain']:.2f} |", flush=True)
    init = _neighbour(robot, args.jobs) if "compliant_warm" in cases else None
    rows = []
    for case in cases:
        runs = []
        for k in range(args.repeats):
            runs.append(run_case(robot, case, init if case == "compliant_warm" else None, args.jobs,
                                 args.floquet_row_refresh, {"batch_columns": True} if args.batch_columns else None))
            print(f"  {case} repeat {k + 1}: {runs[-1]['wall_time_s']:.1f} s, converged {runs[-1]['success']}, "
                  f"CoT {runs[-1]['cot']:.4f}, {runs[-1]['iterations']} iterations", file=sys.stderr, flush=True)
        times = [r["wall_time_s"] for r in runs]
        rows.append({"case": case, "median_s": statistics.median(times), "min_s": min(times), "max_s": max(times),
                     "all_converged": all(r["success"] for r in runs), "target_s": TARGETS[case], "runs": runs})
    from hzd_pin.optimization import FLOQUET_LAZY_MARGIN

    print(f"gait optimization at {SPEED} m/s, max |Lambda| <= {BOUND}, median of {args.repeats}, "
          f"FLOQUET_LAZY_MARGIN {FLOQUET_LAZY_MARGIN}")
    print("(CoT, max abs Lambda and iterations of the last repeat; every repeat's on stderr and in --json)")
    print("| case | median s | min s | max s | converged | CoT | max abs Lambda | iterations | target s | median / target |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        last = r["runs"][-1]
        print(f"| {r['case']} | {r['median_s']:.1f} | {r['min_s']:.1f} | {r['max_s']:.1f} | "
              f"{'yes' if r['all_converged'] else 'NO'} | {last['cot']:.4f} | {last['max_abs']:.4f} | {last['iterations']} | "
              f"{r['target_s']:.0f} | {r['median_s'] / r['target_s']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"jacobian": jacobian_rows, "optimization": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
