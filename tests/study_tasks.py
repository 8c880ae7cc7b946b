"""Stand-in tasks for ``hzd_pin.study._run_parallel``, importable by its spawned worker processes."""

import os
import signal
import time

from hzd_pin.study import Point


def dies_at_2_1(params_dict, point, starts, jobs):
    """The point at 2.1 m/s kills its own worker process (as the out-of-memory killer would), after
    0.5 s so that its neighbour at 1.9 m/s (2 s) is in flight beside it; every other point returns
    at once as a failed stand-in record that names its Jacobian processes."""
    p = Point(**point)
    if p.speed == 2.1:
        time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(2.0 if p.speed == 1.9 else 0.0)
    return {"key": p.key, "status": "failed", "reason": f"stand-in, {jobs} jobs"}
