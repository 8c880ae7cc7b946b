#!/usr/bin/env python3
"""Kinks of the optimizer's residuals at a gait: forward vs backward differences of every row.

    python scripts/one_sided_differences.py [--gait gaits/compliant_2.0.json] [--max-floquet 1.1]
                                            [--variables all|3,56,68] [--threshold 0.01]

At a gait's decision vector (``decision_vector_from_gait``) each variable is stepped by
``h = step * max(|x_i|, x_scale_i)`` up and down, for two steps (``1e-5`` and ``1e-6``); a row
whose forward and backward differences differ by more than ``threshold`` (relative to
``max(|forward|, |backward|) + 1``) at the larger step is printed with both pairs.  A smooth row's
gap shrinks ~10x with the step (truncation); a kink's does not -- the finite-difference Jacobian
is then a one-sided derivative.  Session 8 found the h_Lambda row's kinks on compliant ground
with this (README, Derivatives).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from hzd_pin.gait import load_gait
from hzd_pin.ground import ground_from_dict
from hzd_pin.optimization import GaitProblem, OptimizationOptions, _constraint_names, decision_vector_from_gait
from hzd_pin.robot import FiveLinkRobot

STEPS = (1e-5, 1e-6)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gait", default="gaits/compliant_2.0.json")
    parser.add_argument("--max-floquet", type=float, default=1.1, help="the problem's bound (its row is h_Lambda)")
    parser.add_argument("--variables", default="all", help="comma-separated indices of x_opt, or all")
    parser.add_argument("--threshold", type=float, default=0.01)
    args = parser.parse_args(argv)
    gait = load_gait(args.gait)
    ground = ground_from_dict(gait.ground)
    problem = GaitProblem(FiveLinkRobot(), ground, gait.speed, OptimizationOptions(max_floquet=args.max_floquet))
    x = decision_vector_from_gait(problem, gait)
    names_eq, names_in = _constraint_names(problem)
    names = ["CoT"] + names_eq + names_in

    def rows(y):
        out = problem.evaluate(y)
        return np.concatenate([[out["cot"]], out["eq"], out["ineq"]])

    base = rows(x)
    variables = range(problem.layout.size) if args.variables == "all" else [int(v) for v in args.variables.split(",")]
    print(f"{args.gait}: {len(base)} rows, variables {args.variables}, threshold {args.threshold}")
    print("| variable | row | forward (1e-5) | backward (1e-5) | forward (1e-6) | backward (1e-6) |")
    print("|---|---|---|---|---|---|")
    found = 0
    for i in variables:
        pairs = []
        for step in STEPS:
            h = step * max(abs(x[i]), problem.x_scale[i])
            up, down = x.copy(), x.copy()
            up[i] += h
            down[i] -= h
            pairs.append(((rows(up) - base) / h, (base - rows(down)) / h))
        (f1, b1), (f2, b2) = pairs
        gap = np.abs(f1 - b1) / (np.maximum(np.abs(f1), np.abs(b1)) + 1.0)
        for j in np.flatnonzero(gap > args.threshold):
            found += 1
            print(f"| {i} | {names[j]} | {f1[j]:.5g} | {b1[j]:.5g} | {f2[j]:.5g} | {b2[j]:.5g} |", flush=True)
    print(f"{found} row(s) above the threshold")
    return 0


if __name__ == "__main__":
    sys.exit(main())
