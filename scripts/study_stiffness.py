#!/usr/bin/env python3
"""Beyond the paper (Sect. 6.1.2): stiffness continuation from peat toward rigid ground at 2.0 m/s.
The compliant laws' K and B are scaled by factors 1, 8, 64, 512 (hzd_pin.ground.scale_stiffness),
each gait warm-started from the previous factor's; the rigid-ground gait of the same speed is the
limit drawn in the figure.

    python scripts/study_stiffness.py [--out studies/stiffness] [--figures docs/figures/study]
                                      [--factors 1,8,64,512] [--speed 2.0] [--workers 2]

Equivalent to ``hzd-pin sweep --ground both --speeds 2.0 --stiffness 1,8,64,512 --continuation stiffness
--no-cold-fallback --out studies/stiffness``: a point that the continuation cannot reach is recorded as
failed (a cold start on a stiffened ground is not the question here, and costs ~10 min a try).
"""

import argparse
import sys

from study_common import run_and_plot

from hzd_pin.study import StudyParameters

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="studies/stiffness")
    parser.add_argument("--figures", default="docs/figures/study")
    parser.add_argument("--factors", default="1,8,64,512")
    parser.add_argument("--speed", type=float, default=2.0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    params = StudyParameters(grounds=("rigid", "peat"), speeds=(args.speed,), max_floquet=(1.0,),
                             stiffness=tuple(float(k) for k in args.factors.split(",")), continuation="stiffness",
                             chain_length=1000, cold_fallback=False)
    sys.exit(run_and_plot(params, args.out, args.figures, args.workers, prefix="stiffness"))
