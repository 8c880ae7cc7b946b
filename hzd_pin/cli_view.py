"""The ``replay`` and ``plot`` subcommands of ``hzd-pin`` (wired in by :mod:`hzd_pin.cli`).

:func:`register` adds both to the subparsers action of ``hzd_pin.cli.build_parser()``; the
commands are thin layers over :mod:`hzd_pin.replay` and :mod:`hzd_pin.plots` and follow the
CLI's conventions: bad input raises :class:`~hzd_pin.errors.HzdPinError` (one line on stderr,
exit code 2, from ``hzd_pin.cli.main``), outputs are written atomically into directories that
must already exist, and nothing is written when an argument is bad.

.. code-block:: text

    hzd-pin replay GAIT.json|SIM.npz [--steps N] [--html FILE] [--speed-factor F]
    hzd-pin plot GAIT.json|SIM.npz|STUDY_DIR [MORE ...] --out DIR
"""

from __future__ import annotations

import sys
from pathlib import Path

from .atomic import check_output_path
from .errors import HzdPinError, OutputError

__all__ = ["register", "PLOT_GAIT_STEPS"]

MAX_REPLAY_STEPS = 200  # steps of one replay scene (~1.1 MB of memory each)
PLOT_GAIT_STEPS = 2  # a gait's orbit in the phase portraits: one period of each physical leg


def _cmd_replay(args) -> int:
    from .replay import ReplayOptions, export_html, load_run, serve_replay

    if args.steps is not None and not 1 <= args.steps <= MAX_REPLAY_STEPS:
        # (memory: ~1.1 MB per step in the scene, measured 1.1 GB for 1000 steps)
        raise HzdPinError(f"--steps must be in [1, {MAX_REPLAY_STEPS}], got {args.steps}")
    options = ReplayOptions(speed_factor=args.speed_factor)  # validates the factor (> 0, finite)
    if args.html is not None:
        check_output_path(args.html)
    run, robot = load_run(args.input, args.steps)
    if args.html is None:
        serve_replay(run, robot, options)  # until Ctrl-C
        return 0
    result = export_html(run, robot, args.html, options)
    print(f"wrote {result.path}: {result.scene.n_steps} steps, {result.scene.duration:.2f} s per loop "
          f"(speed factor {options.speed_factor:g}), {result.n_bytes / 1e6:.2f} MB, self-contained (opens offline)")
    return 0


def _cmd_plot(args) -> int:
    from .plots import write_figures
    from .replay import load_run

    out = Path(args.out)
    if not out.is_dir():
        raise OutputError(f"--out {out}: not an existing directory (create it first)")
    studies = [Path(p) for p in args.inputs if Path(p).is_dir()]
    runs, robot = [], None
    for path in args.inputs:
        if Path(path) in studies:
            continue
        run, robot = load_run(path, robot=robot)
        runs.append(run.first_steps(PLOT_GAIT_STEPS) if run.kind == "gait" else run)
    paths, notes = [], []
    for folder in studies:
        found = _plot_study(folder, out)
        paths += found[0]
        notes += found[1]
    if runs:
        result = write_figures(runs, out)
        paths, notes = paths + result.paths, notes + result.notes
    for path in paths:
        print(f"wrote {path}")
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    return 0


def _plot_study(folder: Path, out: Path):
    """The figures of a study folder (``hzd-pin sweep --out FOLDER``)."""
    import tomllib

    from .plots_study import study_figures
    from .robot import FiveLinkRobot
    from .study import STUDY_FILE, load_table

    if not (folder / STUDY_FILE).is_file():
        raise HzdPinError(f"{folder}: a directory but not a study folder (no {STUDY_FILE}; made by hzd-pin sweep)")
    try:
        urdf = tomllib.loads((folder / STUDY_FILE).read_text(encoding="utf-8")).get("urdf") or None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise HzdPinError(f"{folder / STUDY_FILE}: not a readable study file ({exc})") from None
    records = load_table(folder)
    if not records:
        raise HzdPinError(f"{folder}: no finished points yet")
    return study_figures(records, out, FiveLinkRobot(urdf).mass)


def register(subparsers) -> None:
    """Add ``replay`` and ``plot`` to ``subparsers`` (the action of
    ``ArgumentParser.add_subparsers`` in :func:`hzd_pin.cli.build_parser`)."""
    rep = subparsers.add_parser(
        "replay", help="meshcat replay of a gait (chained steps) or a simulation, in the browser",
        description="Animate the robot (URDF visuals), the ground (brown: compliant, grey: rigid; "
                    "see-through), the ground force arrow and the CoM trace.  Without --html: start "
                    "meshcat's server on 127.0.0.1, print the URL and serve until Ctrl-C.")
    rep.add_argument("input", help="gait file (hzd-pin.gait JSON) or simulation (hzd-pin.sim .npz)")
    rep.add_argument("--steps", type=int, default=None,
                     help="steps to replay (gait: chained copies, default 4; simulation: the first N, default all)")
    rep.add_argument("--html", metavar="FILE", default=None,
                     help="write one self-contained HTML page (works offline) instead of serving")
    rep.add_argument("--speed-factor", type=float, default=1.0,
                     help="playback speed relative to real time (default 1; 0.25: four times slower)")
    rep.set_defaults(func=_cmd_replay)

    plot = subparsers.add_parser(
        "plot", help="the paper's figures (forces, torques, phase portraits, Floquet, ground laws)",
        description="Write PNG and PDF of: stance-foot forces with the friction bound (Fig. 14), actuator "
                    "torques (Fig. 15), joint phase portraits (Fig. 11), Floquet multipliers, and for "
                    "compliant grounds the ground laws (Figs. 1, 6).  Several inputs are overlaid.")
    plot.add_argument("inputs", nargs="+", metavar="INPUT",
                      help="gait files and/or simulations (.json, .npz), or study folders (hzd-pin sweep --out)")
    plot.add_argument("--out", metavar="DIR", required=True, help="existing directory for the figures")
    plot.set_defaults(func=_cmd_plot)
