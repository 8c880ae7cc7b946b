#!/usr/bin/env python3
"""The paper's stability-efficiency trade-off on rigid ground (Fig. 9): the optimized CoT for a grid
of bounds on max |Lambda| over speed; then the figures.

    python scripts/study_floquet_tradeoff.py [--out studies/floquet] [--figures docs/figures/study]
                                             [--speeds 1.8:3.3:0.3] [--bounds 1.0,0.95,0.9,0.85,0.8]

Equivalent to ``hzd-pin sweep --ground rigid --speeds 1.8:3.3:0.3 --max-floquet 1.0,0.95,0.9,0.85,0.8
--out studies/floquet``; one series (chains) per bound, each seeded from the bundled gait with the
nearest bound.
"""

import argparse
import sys

from study_common import run_and_plot

from hzd_pin.study import StudyParameters, parse_speeds

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="studies/floquet")
    parser.add_argument("--figures", default="docs/figures/study")
    parser.add_argument("--speeds", default="1.8:3.3:0.3")
    parser.add_argument("--bounds", default="1.0,0.95,0.9,0.85,0.8")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    params = StudyParameters(grounds=("rigid",), speeds=parse_speeds(args.speeds),
                             max_floquet=tuple(float(b) for b in args.bounds.split(",")))
    sys.exit(run_and_plot(params, args.out, args.figures, args.workers, prefix="floquet"))
