"""``hzd-pin sweep``: parameter studies of optimized gaits (a leaf of the CLI).

:func:`register` adds the subcommand; the work is :func:`hzd_pin.study.run_study`.  User
errors are :class:`~hzd_pin.errors.HzdPinError` (one line, exit code 2); points that fail
are data (recorded with their reason in the table): the exit code is 0 when every point
converged, 1 otherwise.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from .errors import HzdPinError

__all__ = ["register"]

GROUND_CHOICES = {"rigid": ("rigid",), "compliant": ("peat",), "both": ("rigid", "peat")}


def _floats(text: str, what: str) -> tuple:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise HzdPinError(f"{what} must be a comma-separated list of numbers, got {text!r}") from None
    if not values:
        raise HzdPinError(f"{what} is empty")
    return values


def register(subparsers) -> None:
    """Add ``sweep`` to the ``hzd-pin`` subcommands."""
    from .optimization import METHODS
    from .study import StudyParameters

    d = StudyParameters()
    p = subparsers.add_parser(
        "sweep", help="parameter study: optimized gaits over speeds (and Floquet bounds, stiffness) with continuation",
        description="Optimize one gait per point of a grid (ground x Floquet bound x stiffness x speed), each "
                    "warm-started from its converged neighbour along --continuation; chains of points run in "
                    "parallel on a local process pool (--workers) or a Dask cluster (--scheduler).  Writes "
                    "DIR/study.toml, DIR/gaits/KEY.json, DIR/points/KEY.json and DIR/table.csv (+ .parquet with "
                    "pyarrow) as points finish; re-running the same command resumes.  Exit 1 if a point failed.")
    p.add_argument("--ground", choices=sorted(GROUND_CHOICES), default=None,
                   help="rigid, compliant (peat) or both; or give --ground-file")
    p.add_argument("--ground-file", action="append", default=None, metavar="TOML",
                   help="a ground file (repeatable; instead of or besides --ground)")
    p.add_argument("--speeds", required=True, help="START:STOP:STEP (stop included) or a comma list, m/s")
    p.add_argument("--max-floquet", default="1.0", metavar="X[,X...]",
                   help="bound(s) on max |Lambda| (eq. 23), one series each; inf: none (default 1.0)")
    p.add_argument("--stiffness", default="1", metavar="F[,F...]",
                   help="factors on the compliant laws' K and B (default 1; the stiffness continuation study)")
    p.add_argument("--continuation", choices=("speed", "stiffness"), default=d.continuation,
                   help="the variable each chain walks along (default %(default)s)")
    p.add_argument("--chain-length", type=int, default=d.chain_length,
                   help="points per chain, the unit of parallel work (default %(default)s)")
    p.add_argument("--seeds", default=None, metavar="DIR",
                   help="gait files chains start from (default: the bundled gaits/; '' for none)")
    p.add_argument("--no-cold-fallback", action="store_true", help="do not try a cold start when warm starts fail")
    p.add_argument("--retry-failed", action="store_true", help="on resume, re-run the points that failed")
    p.add_argument("--dominance", action="store_true",
                   help="afterwards re-optimize each point that a same-speed gait of a tighter --max-floquet "
                        "beats (feasible for it, lower CoT), warm from that gait; kept if better")
    p.add_argument("--urdf", default=None, help="URDF of a five-link biped (default: the bundled prototype)")
    p.add_argument("--method", choices=METHODS, default=d.method)
    p.add_argument("--max-iterations", type=int, default=d.max_iterations, help="per optimizer stage (default %(default)s)")
    p.add_argument("--swing-clearance", type=float, default=d.swing_clearance, metavar="M")
    p.add_argument("--min-flight-time", type=float, default=d.min_flight_time, metavar="S")
    p.add_argument("--objective-scale", type=float, default=None, metavar="C",
                   help="SLSQP minimizes C * CoT (default: 10 on rigid ground, 1 on compliant; study folders "
                        "written before that default resume with 1)")
    p.add_argument("--out", required=True, metavar="DIR", help="study folder (created; its parent must exist)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, help="local worker processes (default: 1 per core)")
    where.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                       help="run on a Dask cluster; 'local': a LocalCluster of --dask-workers processes")
    p.add_argument("--dask-workers", type=int, default=2, help="workers of --scheduler local (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args) -> int:
    import os

    from .study import DaskExecutor, StudyParameters, parse_speeds, run_study

    grounds = list(GROUND_CHOICES.get(args.ground, ())) + list(args.ground_file or [])
    if not grounds:
        raise HzdPinError("give --ground rigid|compliant|both or --ground-file TOML")
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise HzdPinError(f"--workers must be in [1, 256], got {args.workers}")
    if not 1 <= args.dask_workers <= 256:
        raise HzdPinError(f"--dask-workers must be in [1, 256], got {args.dask_workers}")
    params = StudyParameters(
        grounds=tuple(grounds), speeds=parse_speeds(args.speeds),
        max_floquet=tuple(math.inf if v == math.inf else v for v in _floats(args.max_floquet, "--max-floquet")),
        stiffness=_floats(args.stiffness, "--stiffness"), continuation=args.continuation,
        chain_length=args.chain_length, urdf=args.urdf or "", seeds=args.seeds,
        cold_fallback=not args.no_cold_fallback, method=args.method, max_iterations=args.max_iterations,
        swing_clearance=args.swing_clearance, min_flight_time=args.min_flight_time,
        objective_scale=args.objective_scale)
    out = Path(args.out)
    if args.scheduler is not None:
        if args.scheduler.startswith(("tcp://", "tls://")) and not args.quiet:
            print(f"hzd-pin sweep: connecting to the Dask scheduler at {args.scheduler} (up to 20 s)", file=sys.stderr,
                  flush=True)
        with DaskExecutor(args.scheduler, args.dask_workers) as executor:
            records = run_study(params, out, executor=executor, progress=not args.quiet,
                                retry_failed=args.retry_failed, dominance=args.dominance)
    else:
        workers = args.workers or max(1, min(os.cpu_count() or 1, 8))
        records = run_study(params, out, workers=workers, progress=not args.quiet, retry_failed=args.retry_failed,
                            dominance=args.dominance)
    converged = [r for r in records if r.get("status") == "converged"]
    failed = [r for r in records if r.get("status") != "converged"]
    unchecked = [r for r in converged if not r.get("check_passed")]
    print(f"hzd-pin sweep: {len(converged)} of {len(records)} points converged "
          f"({len(converged) - len(unchecked)} pass hzd-pin check); table {out / 'table.csv'}")
    for r in failed:
        print(f"  failed {r['key']}: {r.get('reason', '')[:300]}", file=sys.stderr)
    for r in unchecked:
        print(f"  {r['key']}: converged, but its gait file fails hzd-pin check: {r.get('check_failures', '')[:300]}",
              file=sys.stderr)
    return 0 if not (failed or unchecked) else 1
