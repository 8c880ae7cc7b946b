#!/usr/bin/env python3
"""Benchmark of the parameter studies (issue 6): sweep wall time and parallel efficiency.

    python scripts/bench_sweep.py [--out DIR] [--cases full,efficiency] [--repeats 1] [--json out.json]

Cases (the pipeline of ``hzd-pin sweep``, from the bundled seeds, default solver settings):

* ``full``        the 16-speed sweep 1.8:3.3:0.1 m/s on both grounds (32 points, max |Lambda| <= 1),
                  2 workers (target <= 20 min on this 2-core machine).  Its folder is the study of
                  the README's figures (``DIR/full``).
* ``efficiency``  a smaller sweep (rigid ground, 1.8, 1.9, 2.1, 2.2 m/s, chains of 1: four
                  independent points seeded from the bundled 2.0 m/s gait) on 1 and on 2 workers, each
                  in a fresh folder: parallel efficiency ``T1 / (2 T2)`` (target >= 0.8).  The same
                  points, the same chains: the two runs' tables are compared too.

* ``machine``     the ceiling this machine puts on any parallel efficiency: the same fixed work (one
                  Jacobian of the compliant problem, as in every optimizer iteration) in 1 process,
                  then in 2 processes at once; ``T1 / T2`` per process.

Each run starts from an empty folder (no resume).  Prints one row per run: wall time, points
converged, sum of the points' own solve times (the work), and the ratio to the target.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

from hzd_pin.study import StudyParameters, parse_speeds, run_study

TARGET_FULL_S = 20 * 60.0
TARGET_EFFICIENCY = 0.8
FULL = StudyParameters(grounds=("rigid", "peat"), speeds=parse_speeds("1.8:3.3:0.1"), max_floquet=(1.0,))
SMALL = StudyParameters(grounds=("rigid",), speeds=(1.8, 1.9, 2.1, 2.2), max_floquet=(1.0,), chain_length=1)
TIMING = ("wall_time_s", "wall_time_total_s", "point_wall_time_s")


def timed_run(params: StudyParameters, folder: Path, workers: int) -> dict:
    if folder.exists():
        shutil.rmtree(folder)
    t0 = time.perf_counter()
    records = run_study(params, folder, workers=workers, progress=True)
    wall = time.perf_counter() - t0
    return {"wall_time_s": wall, "points": len(records),
            "converged": sum(r.get("status") == "converged" for r in records),
            "work_s": sum(float(r.get("point_wall_time_s") or 0.0) for r in records), "workers": workers}


def _jacobian_work(_=None) -> float:
    """Wall time of one Jacobian of the compliant problem at the bundled gait (fixed work)."""
    from hzd_pin.gait import load_gait
    from hzd_pin.ground import load_ground
    from hzd_pin.optimization import GaitProblem, OptimizationOptions, decision_vector_from_gait
    from hzd_pin.robot import FiveLinkRobot

    gaits = Path(__file__).resolve().parent.parent / "gaits"
    # exact rows in every repeat (the secant rows would make every other one cheaper)
    problem = GaitProblem(FiveLinkRobot(), load_ground("peat"), 2.0,
                          OptimizationOptions(max_floquet=1.0, floquet_row_refresh=1))
    x = decision_vector_from_gait(problem, load_gait(gaits / "compliant_2.0.json"))
    problem.evaluate(x)
    t0 = time.perf_counter()
    for _ in range(3):
        problem._cache.clear()
        problem.jacobians(x)
    return time.perf_counter() - t0


def machine_ceiling() -> tuple[float, float]:
    """(t alone, t of each of two at once), s."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        alone = pool.map(_jacobian_work, [0])[0]
    with ctx.Pool(2) as pool:
        pair = pool.map(_jacobian_work, [0, 1])
    return alone, statistics.mean(pair)


def same_table(a: Path, b: Path) -> bool:
    rows = []
    for folder in (a, b):
        with open(folder / "table.csv", newline="") as fh:
            rows.append([{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(fh)])
    return rows[0] == rows[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench_sweep", help="folder for the study folders (default ./bench_sweep)")
    parser.add_argument("--cases", default="full,efficiency")
    parser.add_argument("--repeats", type=int, default=1, help="repeats of each run (median reported)")
    parser.add_argument("--json", default=None)
    parser.add_argument("--chain-length", type=int, default=FULL.chain_length,
                        help=f"points per chain of the full sweep (default {FULL.chain_length}: one chain per ground)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(exist_ok=True)
    cases = args.cases.split(",")
    rows, results = [], {}
    if "full" in cases:
        full = replace(FULL, chain_length=args.chain_length)
        runs = [timed_run(full, out / "full", 2) for _ in range(args.repeats)]
        median = statistics.median(r["wall_time_s"] for r in runs)
        results["full"] = {"runs": runs, "median_s": median}
        last = runs[-1]
        rows.append(("full 32 points, 2 workers", median, f"{last['converged']}/{last['points']}", last["work_s"],
                     f"{median / TARGET_FULL_S:.2f} x target {TARGET_FULL_S / 60:.0f} min"))
    if "efficiency" in cases:
        one = [timed_run(SMALL, out / "small_1", 1) for _ in range(args.repeats)]
        two = [timed_run(SMALL, out / "small_2", 2) for _ in range(args.repeats)]
        t1, t2 = (statistics.median(r["wall_time_s"] for r in runs) for runs in (one, two))
        efficiency = t1 / (2.0 * t2)
        same = same_table(out / "small_1", out / "small_2")
        results["efficiency"] = {"one": one, "two": two, "t1_s": t1, "t2_s": t2, "efficiency": efficiency,
                                 "same_table": same}
        rows.append(("small 4 points, 1 worker", t1, f"{one[-1]['converged']}/{one[-1]['points']}", one[-1]["work_s"], ""))
        rows.append(("small 4 points, 2 workers", t2, f"{two[-1]['converged']}/{two[-1]['points']}", two[-1]["work_s"],
                     f"efficiency {efficiency:.2f} (target >= {TARGET_EFFICIENCY}); same table: {same}"))
    if "machine" in cases:
        alone, pair = machine_ceiling()
        results["machine"] = {"alone_s": alone, "pair_s": pair, "ceiling": alone / pair}
        rows.append(("3 Jacobians, 1 process", alone, "", alone, ""))
        rows.append(("3 Jacobians, 2 at once", pair, "", 2 * pair,
                     f"per-process speed {alone / pair:.2f} of alone: the efficiency ceiling"))
    print(f"\n{'run':<28}{'wall s':>9}{'converged':>11}{'work s':>9}  vs target")
    for name, wall, conv, work, note in rows:
        print(f"{name:<28}{wall:>9.0f}{conv:>11}{work:>9.0f}  {note}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
