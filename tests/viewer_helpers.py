"""Helpers of the replay and plot tests: the ``hzd-pin`` command line with the view commands,
headless Chromium driving a page opened offline (DevTools protocol on a pipe), listening sockets of a process tree,
and a synthetic ``SIM.npz`` (format ``hzd-pin.sim`` version 1) made from a gait's chained steps.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from hzd_pin import cli
from hzd_pin.gait import gait_to_dict

CHROMIUM_NAMES = ("chromium", "chromium-browser")  # Debian's package installs /usr/bin/chromium
CHROMIUM_TIMEOUT = 60  # s for any one answer of the browser (a page load takes ~1-3 s here)
POLL = 0.1  # s between checks of the page
STABLE_TRIES = 50  # captures before giving up on a page that keeps changing
WINDOW = (800, 600)  # px, screenshot size
# Any network access fails: names do not resolve and everything else goes to a closed loopback
# port, so a page that renders needed nothing but itself.
OFFLINE_FLAGS = ("--host-resolver-rules=MAP * ~NOTFOUND", "--proxy-server=127.0.0.1:9")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-quic", "--no-first-run", "--hide-scrollbars") + OFFLINE_FLAGS


# ------------------------------------------------------------------------------ CLI
def main(argv) -> int:
    """``hzd_pin.cli.main`` (its error handling and exit codes)."""
    return cli.main(argv)


def cli_command(*argv) -> list[str]:
    """Argument vector of a subprocess running the real console entry point."""
    import sys

    return [sys.executable, "-m", "hzd_pin", *argv]


# ------------------------------------------------------------------------- chromium
def chromium() -> str:
    """Path of headless Chromium; skip when absent, fail instead in CI (CI=true)."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    message = "chromium is not installed (Debian: apt-get install -y chromium)"
    if os.environ.get("CI", "").strip().lower() in ("true", "1", "yes"):
        pytest.fail(message + "; CI must install it")
    pytest.skip(message)


class Browser:
    """Headless Chromium driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``:
    no port is opened).  One browser, one page, navigated from page to page.

    ``--screenshot`` with ``--virtual-time-budget`` was tried first: on this page Chromium 156
    hangs for good when the budget is <= 500 ms, and sometimes at 2000 ms with three instances
    on the 2 cores.  Driving the page explicitly (wait until the scene is loaded, pause and seek
    the animation, capture) is deterministic.
    """

    def __init__(self, window=WINDOW):
        self.window = window
        self.profile = tempfile.mkdtemp(prefix="hzd-chromium-")
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()

        def child_fds():  # the protocol's fds: 3 = commands in, 4 = replies out
            import fcntl

            r = fcntl.fcntl(to_browser_r, fcntl.F_DUPFD_CLOEXEC, 10)
            w = fcntl.fcntl(from_browser_w, fcntl.F_DUPFD_CLOEXEC, 10)
            os.dup2(r, 3)
            os.dup2(w, 4)

        args = [chromium(), *CHROMIUM_FLAGS, "--remote-debugging-pipe", f"--user-data-dir={self.profile}",
                f"--window-size={window[0]},{window[1]}", "about:blank"]
        # preexec_fn: the fds must be exactly 3 and 4 in the child (tests start it from one thread);
        # close_fds=False passes them on, Python's own fds are not inheritable (PEP 446).
        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, close_fds=False, preexec_fn=child_fds)  # noqa: PLW1509
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buffer, self._next_id, self.events = b"", 0, []
        page = next(t for t in self.send("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self.session = self.send("Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]
        self.send("Page.enable", session=True)
        self.send("Runtime.enable", session=True)
        self.send("Emulation.setDeviceMetricsOverride", session=True, width=window[0], height=window[1],
                  deviceScaleFactor=1, mobile=False)

    # -- protocol
    def _read_message(self, deadline: float) -> dict:
        import select

        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_browser], [], [], left)[0]:
                raise AssertionError(f"chromium did not answer within {CHROMIUM_TIMEOUT} s")
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise AssertionError(f"chromium exited (code {self.proc.poll()})")
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def send(self, method: str, session: bool = False, **params):
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params}
        if session:
            message["sessionId"] = self.session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + CHROMIUM_TIMEOUT
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise AssertionError(f"{method}: {reply['error']}")
                return reply["result"]
            self.events.append(reply)

    def wait_event(self, method: str) -> dict:
        deadline = time.monotonic() + CHROMIUM_TIMEOUT
        while True:
            for i, event in enumerate(self.events):
                if event.get("method") == method:
                    return self.events.pop(i)
            self.events.append(self._read_message(deadline))

    # -- page
    def open(self, html: Path) -> None:
        """Navigate to ``html`` (file://) and wait for its load event."""
        self.events.clear()
        self.send("Page.navigate", session=True, url=Path(html).resolve().as_uri())
        self.wait_event("Page.loadEventFired")

    def evaluate(self, expression: str):
        result = self.send("Runtime.evaluate", session=True, expression=expression, returnByValue=True,
                           awaitPromise=True)
        if "exceptionDetails" in result:
            raise AssertionError(f"{expression}: {result['exceptionDetails'].get('exception', result)}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 30.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(POLL)
        raise AssertionError(f"page never satisfied {expression!r} within {timeout} s")

    def screenshot(self) -> np.ndarray:
        """The viewport as an (H, W, 3) uint8 array, once two consecutive captures agree (the
        scene's commands arrive asynchronously, as data: URLs)."""
        import base64
        import io

        from PIL import Image

        previous = None
        for _ in range(STABLE_TRIES):
            data = base64.b64decode(self.send("Page.captureScreenshot", session=True, format="png")["data"])
            if data == previous:
                with Image.open(io.BytesIO(data)) as image:
                    return np.asarray(image.convert("RGB"))
            previous = data
            time.sleep(POLL)
        raise AssertionError("the page never stopped changing")

    def close(self) -> None:
        try:
            self.send("Browser.close")
        except AssertionError:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._to_browser, self._from_browser):
            with contextlib.suppress(OSError):
                os.close(fd)
        shutil.rmtree(self.profile, ignore_errors=True)


# -------------------------------------------------------------------------- sockets
def descendants(pid: int) -> list[int]:
    """``pid`` and all its descendants (from /proc/<pid>/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                todo += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                pass
    return out


def listening_addresses(pids) -> list[str]:
    """Local addresses of the TCP sockets in LISTEN state owned by ``pids`` (``ss -ltnpH``)."""
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    wanted = {str(p) for p in pids}
    addresses = []
    for line in out.splitlines():
        owners = set(re.findall(r"pid=(\d+)", line))
        if owners & wanted:
            addresses.append(line.split()[3])
    return addresses


# ---------------------------------------------------------------------- SIM.npz
def synthetic_simulation(run, perturb: float = 0.2) -> dict:
    """The arrays of a ``SIM.npz`` holding ``run`` (a gait's chained steps) as if simulated."""
    n_steps = run.n_steps
    stance_x = np.array([run.q[run.step_index == j][0, 0] for j in range(n_steps)])
    contact_x = np.full((run.n_samples, 2), np.nan)
    ssp = run.phase == 0
    contact_x[ssp, run.stance[ssp]] = stance_x[run.step_index[ssp]]  # not read by the viewer
    peak = np.array([run.force[run.step_index == j][:, :, 1].max() for j in range(n_steps)])
    return {
        "format": np.array("hzd-pin.sim"), "version": np.array(1),
        "gait_json": np.array(json.dumps(gait_to_dict(run.gait))), "ground_json": np.array(json.dumps(run.ground)),
        "urdf": np.array(str(Path(run.urdf).resolve())), "t": np.asarray(run.t), "q": np.asarray(run.q),
        "v": np.asarray(run.v), "tau": np.asarray(run.tau), "joint_names": np.array(run.joint_names),
        "force": np.asarray(run.force), "contact_x": contact_x, "stance": np.asarray(run.stance),
        "phase": np.asarray(run.phase), "step_index": np.asarray(run.step_index),
        "step_t_start": np.asarray(run.step_t_start), "step_t_end": np.asarray(run.step_t_end),
        "step_distance": np.full(n_steps, run.gait.step_length), "step_speed": np.full(n_steps, run.gait.speed),
        "step_length": np.full(n_steps, run.gait.step_length), "step_peak_fz": peak,
        "step_slipped": np.zeros(n_steps, bool), "fell": np.array(False), "perturb": np.array(perturb),
        "seed": np.array(0), "kp": np.array(1000.0), "kd": np.array(1000.0),
        "ground_kind": np.array(run.ground["kind"]),
    }


def write_simulation(path: Path, arrays: dict) -> Path:
    np.savez(path, **arrays)
    return Path(path)
