"""Stand-in tasks for ``hzd_pin.study._run_parallel``, importable by its spawned worker processes."""

import os
import signal
import time

from hzd_pin.study import Point

LOG = "HZD_PIN_TEST_TASK_LOG"  # environment variable: the file the stand-ins log their runs to


def _log(text: str) -> None:
    with open(os.environ[LOG], "a", encoding="utf-8") as fh:
        fh.write(f"{text} {time.monotonic()}\n")


def _started(ground: str) -> bool:
    with open(os.environ[LOG], encoding="utf-8") as fh:
        return any(line.startswith(f"{ground} start") for line in fh)


def rigid_dies(params_dict, point, starts, jobs):
    """The rigid point SIGKILLs its own worker (as the out-of-memory killer would) once the peat
    point is running beside it (waiting up to 20 s for that); the peat point takes 3 s and returns a
    failed stand-in record.  Each run logs its start and end (``$HZD_PIN_TEST_TASK_LOG``)."""
    p = Point(**point)
    _log(f"{p.ground} start")
    if p.ground == "rigid":
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not _started("peat"):
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(3.0)
    _log(f"{p.ground} end")
    return {"key": p.key, "status": "failed", "reason": f"stand-in, {jobs} jobs"}
