"""``hzd-pin simulate``: closed-loop simulation of a gait file (a leaf of the CLI).

:func:`register` adds the subcommand to the ``hzd-pin`` parser (``hzd_pin.cli`` wires it);
the work is :func:`hzd_pin.simulate.simulate`.  User errors are
:class:`~hzd_pin.errors.HzdPinError` (the CLI's main turns them into one line and exit
code 2); a fall (or any early end of the run) is exit code 1, after printing the table and
writing the output file.
"""

from __future__ import annotations

import json
import math
import time

from .atomic import check_output_path
from .errors import HzdPinError

__all__ = ["EXIT_FELL", "register"]

EXIT_OK = 0
EXIT_FELL = 1  # the robot fell (or the run otherwise ended before the requested steps)
DEFAULT_STEPS = 10  # the paper's Fig. 11: ten sequential steps
DEFAULT_SEED = 0


def register(subparsers) -> None:
    """Add ``simulate`` to the ``hzd-pin`` subcommands (an argparse ``_SubParsersAction``)."""
    from .simulate import SimulationOptions

    defaults = SimulationOptions()
    p = subparsers.add_parser(
        "simulate",
        help="closed-loop simulation of the full 7-DoF model under the gait's HZD controller (Sect. 6.1.3)",
        description="Simulate the full planar model under the HZD controller rebuilt from the gait file's "
                    "parameters (input-output linearization, PD y'' = -kp y - kd y'), on the gait's ground, "
                    "from its first trajectory sample with each actuated joint velocity multiplied by "
                    "1 + perturb*u, u ~ U[-1, 1] from --seed.  Prints one row per step (distance to the "
                    "periodic orbit at the landing section, speed, step length, duration, peak forces, slip); "
                    "exit code 1 if the robot falls.",
    )
    p.add_argument("gait", help="gait file (hzd-pin.gait version 1)")
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS, help=f"steps to run (default {DEFAULT_STEPS})")
    p.add_argument("--perturb", type=float, default=0.0,
                   help="fraction in [0, 1] of the actuated joint velocities to perturb (paper: 0.2; default 0)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"seed of the perturbation (default {DEFAULT_SEED})")
    p.add_argument("--kp", type=float, default=defaults.kp, help=f"output PD gain K_P, 1/s^2 (default {defaults.kp:g})")
    p.add_argument("--kd", type=float, default=defaults.kd, help=f"output PD gain K_D, 1/s (default {defaults.kd:g})")
    p.add_argument("--torque-limit", type=float, default=None, metavar="NM",
                   help="saturate every actuator at +-NM N m (default: no limit)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("-o", "--output", default=None, metavar="SIM.npz", help="write the run (hzd-pin.sim format)")
    p.set_defaults(func=_cmd_simulate)


def _check_args(args) -> None:
    """Refuse bad arguments before any work (and before anything is written)."""
    if args.steps < 1:
        raise HzdPinError(f"--steps must be >= 1, got {args.steps}")
    if not (0.0 <= args.perturb <= 1.0):
        raise HzdPinError(f"--perturb must be a fraction in [0, 1], got {args.perturb}")
    for name in ("kp", "kd"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise HzdPinError(f"--{name} must be a finite number > 0, got {value}")
    if args.torque_limit is not None and not (math.isfinite(args.torque_limit) and args.torque_limit > 0):
        raise HzdPinError(f"--torque-limit must be a finite number > 0 N m, got {args.torque_limit}")
    if args.seed < 0:
        raise HzdPinError(f"--seed must be an integer >= 0, got {args.seed}")
    if args.output is not None:
        check_output_path(args.output)


def _json_number(x):
    return None if isinstance(x, float) and not math.isfinite(x) else x


def _rows(sim) -> list[dict]:
    rows = []
    for k in range(sim.n_steps):
        rows.append({
            "step": k,
            "stance": ("foot1", "foot2")[int(sim.stance[sim.step_index == k][0])] if (sim.step_index == k).any() else None,
            "t_start": float(sim.step_t_start[k]), "t_end": float(sim.step_t_end[k]),
            "duration": float(sim.step_t_end[k] - sim.step_t_start[k]),
            "t_takeoff": float(sim.step_t_takeoff[k]),
            "step_length": float(sim.step_length[k]), "speed": float(sim.step_speed[k]),
            "distance": float(sim.step_distance[k]), "peak_fz": float(sim.step_peak_fz[k]),
            "peak_fx": float(sim.step_peak_fx[k]), "slipped": bool(sim.step_slipped[k]),
            "completed": bool(sim.step_completed[k]),
        })
    return rows


def _cmd_simulate(args) -> int:
    from .gait import load_gait
    from .simulate import SimulationOptions, save_simulation, simulate

    _check_args(args)
    gait = load_gait(args.gait)
    options = SimulationOptions(kp=args.kp, kd=args.kd, torque_limit=args.torque_limit)
    start = time.perf_counter()
    sim = simulate(gait, args.steps, perturb=args.perturb, seed=args.seed, options=options)
    wall = time.perf_counter() - start
    if args.output is not None:
        save_simulation(sim, args.output)
    rows = _rows(sim)
    completed = sum(r["completed"] for r in rows)
    if args.json:
        report = {
            "gait": str(args.gait), "ground": sim.ground_kind, "steps_requested": args.steps,
            "steps_completed": completed, "fell": bool(sim.fell), "status": sim.status, "message": sim.message,
            "perturb": sim.perturb, "seed": sim.seed, "kp": sim.kp, "kd": sim.kd,
            "torque_limit": args.torque_limit, "initial_distance": _json_number(sim.initial_distance),
            "wall_time_s": wall, "output": args.output,
            "steps": [{k: _json_number(v) for k, v in r.items()} for r in rows],
        }
        print(json.dumps(report, indent=2))
    else:
        print(f"hzd-pin simulate {args.gait}: {sim.ground_kind} ground, {args.steps} steps, perturb {args.perturb:g} "
              f"(seed {args.seed}), K_P {args.kp:g}, K_D {args.kd:g}"
              + ("" if args.torque_limit is None else f", |tau| <= {args.torque_limit:g} N m"))
        print(f"  initial distance to the orbit {sim.initial_distance:.3e}  (weighted RMS, see hzd_pin.simulate)")
        print(f"{'step':>4} {'stance':>6} {'t0 s':>8} {'T s':>7} {'length m':>9} {'speed m/s':>9} "
              f"{'distance':>10} {'peak Fz N':>10} {'peak|Fx| N':>10} {'slip':>5}")
        for r in rows:
            print(f"{r['step']:>4} {r['stance'] or '-':>6} {r['t_start']:>8.4f} {r['duration']:>7.4f} "
                  f"{r['step_length']:>9.4f} {r['speed']:>9.4f} {r['distance']:>10.3e} {r['peak_fz']:>10.1f} "
                  f"{r['peak_fx']:>10.1f} {'yes' if r['slipped'] else 'no':>5}"
                  + ("" if r["completed"] else "   <-- did not land"))
        verdict = "ok" if not sim.fell else f"FELL ({sim.status}: {sim.message})"
        print(f"{completed} of {args.steps} steps completed: {verdict}; {wall:.1f} s"
              + (f"; wrote {args.output}" if args.output else ""))
    return EXIT_FELL if sim.fell else EXIT_OK
