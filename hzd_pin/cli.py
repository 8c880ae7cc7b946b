"""The ``hzd-pin`` command line.

Every subcommand is a thin layer over the library: parse arguments, call, print.  User
errors (:class:`~hzd_pin.errors.HzdPinError`) become one line on stderr and exit code 2;
an unexpected exception becomes one line naming it and exit code 3 (set
``HZD_PIN_DEBUG=1`` to see the traceback).  Nothing here is imported by the library.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from . import __version__
from .atomic import check_output_path
from .errors import HzdPinError

EXIT_USAGE = 2  # bad input: file, parameter, format
EXIT_INTERNAL = 3  # a bug: please report
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, as a shell reports a command whose output pipe closed


# ----------------------------------------------------------------------- info
def _cmd_info(args) -> int:
    from .robot import FiveLinkRobot

    robot = FiveLinkRobot(args.urdf)
    height = robot.standing_height()
    lengths = robot.segment_lengths()
    summary = {
        "urdf": str(robot.urdf_path),
        "links": [dict(row, length=lengths.get(row["link"])) for row in robot.link_table()],
        "total_mass": robot.total_mass,
        "standing_height": height,
        "joints": [
            {"name": name, "axis_sign": robot.joint_signs[name],
             "lower": float(robot.model.lowerPositionLimit[robot.model.joints[robot.model.getJointId(name)].idx_q]),
             "upper": float(robot.model.upperPositionLimit[robot.model.joints[robot.model.getJointId(name)].idx_q])}
            for name in robot.actuated_joint_names(1)
        ],
        "feet": [leg.foot for leg in robot.legs],
        "nq": robot.nq,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"robot: {robot.name}  ({summary['urdf']})")
    print(f"{'link':<10}{'joint':<15}{'mass kg':>9}{'I_yy kg m^2':>13}{'CoM m':>8}{'length m':>10}")
    for row in summary["links"]:
        length = "" if row["length"] is None else f"{row['length']:.3f}"
        print(f"{row['link']:<10}{row['joint']:<15}{row['mass']:>9.3f}{row['inertia_y']:>13.5f}"
              f"{row['com_offset']:>8.3f}{length:>10}")
    print(f"total mass: {robot.total_mass:.2f} kg")
    print(f"standing height: {height:.3f} m" if height is not None else "standing height: (no torso_top frame)")
    print("actuated joints (revolute about y; paper order for stance leg 1):")
    for joint in summary["joints"]:
        print(f"  {joint['name']:<8} range [{joint['lower']:+.2f}, {joint['upper']:+.2f}] rad"
              f"{'' if joint['axis_sign'] > 0 else '  (axis -y: sign flipped)'}")
    print(f"feet: {', '.join(summary['feet'])}")
    print("configuration: q = [x, z, pitch] of the torso frame (planar root PX-PZ-RY) + "
          + ", ".join(robot.model.names[j] for j in range(robot.first_joint, robot.model.njoints)))
    return 0


# --------------------------------------------------------------------- ground
def _cmd_ground_show(args) -> int:
    from .ground import available_grounds, describe_ground, load_ground

    if args.name is None:
        print("packaged grounds: " + ", ".join(available_grounds()))
        print("show one with: hzd-pin ground show NAME|FILE.toml")
        return 0
    ground = load_ground(args.name)
    if args.json:
        print(json.dumps(ground.to_dict(), indent=2))
    else:
        print(describe_ground(ground))
    return 0


def _cmd_ground_fit(args) -> int:
    from .ground_fit import ground_fit_command

    result, paths = ground_fit_command(source_name=args.source, output=args.output, plot_dir=args.plot)
    print(f"fitted exponential normal law (eq. 2) to the {args.source} drop:")
    print(f"  K_exp = {result.K:.6g}  eta = {result.eta:.6g} s/m  nu = {result.nu:.6g}")
    print(f"  RMS velocity error {result.rms_velocity:.3e} m/s ({100 * result.rms_relative:.2f} % of peak), "
          f"{result.nfev} evaluations")
    for path in paths:
        print(f"wrote {path}")
    return 0


# ------------------------------------------------------------------ optimize
def _ground_for(args):
    from .ground import load_ground

    if args.ground_file:
        ground = load_ground(args.ground_file)
        if ground.kind != args.ground:
            raise HzdPinError(f"--ground {args.ground} but {args.ground_file} is a {ground.kind} ground")
        return ground
    return load_ground("peat" if args.ground == "compliant" else "rigid")


def _cmd_optimize(args) -> int:

    from .gait import load_gait, save_gait
    from .optimization import OptimizationOptions, gait_from_solution, solve
    from .robot import FiveLinkRobot

    if not 0.3 <= args.speed <= 6.0:
        raise HzdPinError(f"--speed must be in [0.3, 6] m/s, got {args.speed}")
    if not args.max_floquet > 0:
        raise HzdPinError(f"--max-floquet must be > 0 (inf: no stability constraint), got {args.max_floquet}")
    max_floquet = None if args.max_floquet == float("inf") else args.max_floquet
    out = check_output_path(args.output)
    if not 1 <= args.max_iterations <= 10000:
        raise HzdPinError(f"--max-iterations must be in [1, 10000], got {args.max_iterations}")
    robot = FiveLinkRobot(args.urdf)

    def progress(info):
        if "message" in info:
            print(f"  {info['message']}", file=sys.stderr, flush=True)
            return
        stage = info.get("stage", "optimize")
        floquet = info.get("max_abs", float("nan"))
        print(f"  [{stage}] iter {info['iteration']:4d}  CoT {info['cot']:.4f}  max violation {info['violation']:.2e}"
              + (f"  max |Lambda| {floquet:.4f}" if floquet == floquet else ""), file=sys.stderr, flush=True)

    if not 0.0 <= args.min_flight_time <= 0.5:
        raise HzdPinError(f"--min-flight-time must be in [0, 0.5] s, got {args.min_flight_time}")
    if not 0.0 <= args.swing_clearance <= 0.2:
        raise HzdPinError(f"--swing-clearance must be in [0, 0.2] m, got {args.swing_clearance}")
    if args.objective_scale is not None and not 1e-3 <= args.objective_scale <= 1e4:
        raise HzdPinError(f"--objective-scale must be in [1e-3, 1e4], got {args.objective_scale}")
    if not 1 <= args.jobs <= 64:
        raise HzdPinError(f"--jobs must be in [1, 64], got {args.jobs}")
    options = OptimizationOptions(method=args.method, max_iterations=args.max_iterations, max_floquet=max_floquet,
                                  swing_clearance=args.swing_clearance, min_flight_time=args.min_flight_time,
                                  jacobian_workers=args.jobs, objective_scale=args.objective_scale)
    ground = _ground_for(args)
    print(f"hzd-pin optimize: {ground.kind} ground, {args.speed} m/s, {args.method}"
          f"{'' if max_floquet is None else f', max |Lambda| <= {max_floquet}'}", file=sys.stderr)
    problem, result = solve(robot, ground, args.speed, options, init=load_gait(args.init) if args.init else None,
                            progress=progress)
    if not result.success and not args.keep_best:
        worst = "; ".join(f"{name} ({v:.2e})" for name, v in result.worst_constraints)
        print(f"hzd-pin: error: no feasible gait (max violation {result.max_violation:.2e}): {worst}", file=sys.stderr)
        return 1
    gait = gait_from_solution(problem, result.x, result)[0]
    if result.success:
        from .check import checked_gait

        gait, report = checked_gait(gait)  # polished once more where the file fails check
        if not report["passed"]:
            print(f"hzd-pin: warning: the gait file fails hzd-pin check: {'; '.join(report['failures'])[:300]}",
                  file=sys.stderr)
    save_gait(gait, out)
    print(f"{'wrote' if result.success else 'wrote INFEASIBLE (--keep-best)'} {out}: CoT {gait.cost_of_transport:.4f}, "
          f"step {gait.step_length:.3f} m, t_ssp {gait.t_ssp:.3f} s, t_flight {gait.t_flight:.3f} s, "
          f"max |Lambda| {gait.floquet['max_abs']:.4f}, {result.total_iterations} iterations "
          f"in {len(result.stages)} stage(s), {result.total_wall_time:.0f} s")
    return 0 if result.success else 1


def _cmd_check(args) -> int:
    from .check import check_gait

    report = check_gait(args.gait)
    if args.json:
        print(json.dumps(report, indent=2, default=float))
    else:
        for line in report["lines"]:
            print(line)
    return 0 if report["passed"] else 1


def _cmd_polish(args) -> int:
    from .check import check_loaded_gait, polish_gait
    from .gait import load_gait, save_gait

    out = check_output_path(args.output)
    gait = polish_gait(load_gait(args.gait))
    report = check_loaded_gait(gait)
    if not report["passed"]:
        print(f"hzd-pin: error: the polished gait still fails check: {'; '.join(report['failures'])}",
              file=sys.stderr)
        return 1
    save_gait(gait, out)  # atomic
    print(f"wrote {out}: passes hzd-pin check (CoT {gait.cost_of_transport:.5f}, "
          f"max |Lambda| {gait.floquet['max_abs']:.5f})")
    return 0


# ---------------------------------------------------------------------- parser
def _default_jobs() -> int:
    from .optimization import available_cores

    return max(1, min(4, available_cores()))


class _Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from .optimization import METHODS, OptimizationOptions

    parser = _Parser(
        prog="hzd-pin",
        description="HZD running gaits for a planar five-link biped on compliant and rigid ground.",
    )
    parser.add_argument("--version", action="version", version=f"hzd-pin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    info = sub.add_parser("info", help="summary of the robot model (links, masses, joints, feet)")
    info.add_argument("--urdf", default=None, help="URDF of a five-link biped (default: the bundled prototype)")
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.set_defaults(func=_cmd_info)

    ground = sub.add_parser("ground", help="ground contact laws: show, fit")
    gsub = ground.add_subparsers(dest="ground_command", metavar="ACTION", parser_class=_Parser)
    gsub.required = True
    show = gsub.add_parser("show", help="list packaged grounds, or describe one")
    show.add_argument("name", nargs="?", default=None, help="packaged ground name or a TOML file")
    show.add_argument("--json", action="store_true", help="print the gait-file 'ground' object")
    show.set_defaults(func=_cmd_ground_show)
    fit = gsub.add_parser(
        "fit", help="fit the exponential normal law (eq. 2) to a Silva drop (paper Sect. 3.1, Fig. 6)")
    fit.add_argument("--source", default="peat_silva", help="ground with the Silva normal law to imitate")
    fit.add_argument("-o", "--output", default=None,
                     help="TOML file to write (default, only for --source peat_silva: the packaged default ground peat.toml)")
    fit.add_argument("--plot", metavar="DIR", default=None, help="also write Figs. 1 and 6 (PNG, PDF) into DIR")
    fit.set_defaults(func=_cmd_ground_fit)
    opt = sub.add_parser("optimize", help="optimize a stable, energy-efficient running gait (eq. 24)")
    opt.add_argument("--ground", choices=("rigid", "compliant"), required=True)
    opt.add_argument("--speed", type=float, required=True, help="average speed, m/s")
    opt.add_argument("--urdf", default=None, help="URDF of a five-link biped (default: the bundled prototype)")
    opt.add_argument("--ground-file", default=None, help="TOML ground (default: peat for compliant, rigid)")
    opt.add_argument("--max-floquet", type=float, default=1.0,
                     help="bound on max |Lambda| (eq. 23); default 1.0; inf: no stability constraint")
    opt.add_argument("--init", default=None, help="warm start from a gait file (another speed or ground)")
    opt.add_argument("--swing-clearance", type=float, default=OptimizationOptions.swing_clearance, metavar="M",
                     help="h4: least height of the swing foot in the stance phase, m (default %(default)s; paper: 0)")
    opt.add_argument("--min-flight-time", type=float, default=OptimizationOptions.min_flight_time, metavar="S",
                     help="lower bound on the flight duration, s (default %(default)s, as the paper)")
    opt.add_argument("--method", choices=METHODS, default=OptimizationOptions.method,
                     help="scipy optimizer (default SLSQP; see the README for the measured comparison)")
    opt.add_argument("--max-iterations", type=int, default=OptimizationOptions.max_iterations,
                     help="per optimizer stage (default %(default)s)")
    opt.add_argument("--objective-scale", type=float, default=None, metavar="C",
                     help="SLSQP minimizes C * CoT (default 10 on rigid ground, 1 on compliant ground); the result "
                          "depends on C (measured in the README)")
    opt.add_argument("--jobs", type=int, default=_default_jobs(), metavar="N",
                     help="processes sharing each finite-difference Jacobian (default %(default)s: this machine's "
                          "cores, at most 4; same result for any N)")
    opt.add_argument("--keep-best", action="store_true", help="on failure, write the best point, marked infeasible")
    opt.add_argument("-o", "--output", required=True, help="gait file to write (only on success)")
    opt.set_defaults(func=_cmd_optimize)

    pol = sub.add_parser("polish", help="make a gait file again from its own optimized point (for files that fail "
                                         "check by a re-solve drift); writes only a file that passes check")
    pol.add_argument("gait", help="gait file (hzd-pin.gait version 1)")
    pol.add_argument("-o", "--output", required=True, help="gait file to write (may be the input)")
    pol.set_defaults(func=_cmd_polish)

    chk = sub.add_parser("check", help="re-simulate a gait file and report periodicity, margins, CoT, multipliers")
    chk.add_argument("gait", help="gait file (hzd-pin.gait version 1)")
    chk.add_argument("--json", action="store_true", help="machine-readable report (the same checks and figures)")
    chk.set_defaults(func=_cmd_check)

    from .cli_simulate import register as register_simulate
    from .cli_study import register as register_study
    from .cli_view import register as register_view

    register_simulate(sub)
    register_view(sub)
    register_study(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args, extras = parser.parse_known_args(argv)
    if extras:  # named with the subcommand whose --help lists its options
        prog = " ".join(["hzd-pin", *(c for c in (args.command, getattr(args, "ground_command", None)) if c)])
        parser.exit(EXIT_USAGE, f"{prog}: error: unrecognized arguments: {' '.join(extras)} (see {prog} --help)\n")
    try:
        code = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's last flush
        return code
    except HzdPinError as exc:
        print(f"hzd-pin: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # the reader of stdout went away (`hzd-pin info | head -1`): not an error of ours
        try:  # no second BrokenPipeError when Python flushes stdout at exit
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError, AttributeError):  # stdout is not a file descriptor (captured)
            pass
        return EXIT_BROKEN_PIPE
    except OSError as exc:  # a file the user named cannot be read or written
        print(f"hzd-pin: error: {exc.strerror or exc}: {exc.filename or ''}".rstrip(": "), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("hzd-pin: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the CLI never shows a traceback
        if os.environ.get("HZD_PIN_DEBUG"):
            raise
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        print(f"hzd-pin: internal error ({type(exc).__name__}: {message}); "
              "rerun with HZD_PIN_DEBUG=1 for the traceback", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
