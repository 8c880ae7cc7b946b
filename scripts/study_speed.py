#!/usr/bin/env python3
"""The paper's speed sweeps (Figs. 10, 12, 13): optimized gaits at 1.8-3.3 m/s on rigid ground and
peat, max |Lambda| <= 1, each warm-started from its neighbour; then the figures.

    python scripts/study_speed.py [--out studies/speed] [--figures docs/figures/study] [--workers 2]

Equivalent to ``hzd-pin sweep --ground both --speeds 1.8:3.3:0.1 --out studies/speed`` followed by
``hzd-pin plot studies/speed --out docs/figures/study``; re-running resumes.
"""

import argparse
import sys

from study_common import run_and_plot

from hzd_pin.study import StudyParameters, parse_speeds

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="studies/speed")
    parser.add_argument("--figures", default="docs/figures/study")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    params = StudyParameters(grounds=("rigid", "peat"), speeds=parse_speeds("1.8:3.3:0.1"), max_floquet=(1.0,))
    sys.exit(run_and_plot(params, args.out, args.figures, args.workers, prefix="speed"))
