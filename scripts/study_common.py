"""Shared by the study scripts: run (or resume) a study, then write its figures."""

import sys
import tempfile
from pathlib import Path

from hzd_pin.errors import HzdPinError
from hzd_pin.plots_study import study_figures
from hzd_pin.robot import FiveLinkRobot
from hzd_pin.study import run_study


def run_and_plot(params, out, figures, workers: int, prefix: str) -> int:
    """Run ``params`` into ``out`` and write its figures as ``figures/<prefix>_<figure>.{png,pdf}``;
    exit code 0 when every point converged, 1 when some did not, 2 on an error (one line), 130 on Ctrl-C."""
    out, figures = Path(out), Path(figures)
    out.parent.mkdir(parents=True, exist_ok=True)
    figures.mkdir(parents=True, exist_ok=True)
    try:
        records = run_study(params, out, workers=workers)
    except HzdPinError as exc:  # e.g. a worker killed by the system: the finished points are kept
        print(f"{prefix} study: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prefix} study: interrupted; the finished points are kept: re-run the same command to resume",
              file=sys.stderr)
        return 130
    with tempfile.TemporaryDirectory(dir=figures) as tmp:
        paths, notes = study_figures(records, tmp, FiveLinkRobot(params.urdf or None).mass)
        for path in paths:
            target = figures / f"{prefix}_{Path(path).name}"
            Path(path).replace(target)
            print(f"wrote {target}")
    for note in notes:
        print(f"note: {note}")
    converged = sum(r.get("status") == "converged" for r in records)
    checked = sum(bool(r.get("check_passed")) for r in records)
    print(f"{converged} of {len(records)} points converged ({checked} pass hzd-pin check); table {out / 'table.csv'}")
    return 0 if converged == len(records) else 1
