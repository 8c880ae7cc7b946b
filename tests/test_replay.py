"""meshcat replay: chained steps, the SIM.npz reader, the animation, the offline page in a real
browser, the live server on loopback only, and the ``replay`` command's exit codes."""

import base64
import dataclasses
import re
import signal
import subprocess
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import viewer_helpers as vh

from hzd_pin.cli import EXIT_USAGE
from hzd_pin.gait import load_gait
from hzd_pin.ground import load_ground
from hzd_pin.replay import (
    FOOT_FRAMES,
    GROUND_COLORS,
    ROOT,
    ReplayOptions,
    SimulationFormatError,
    build_replay,
    chain_gait,
    export_html,
    load_run,
    offline_visualizer,
    read_simulation,
    start_loopback_server,
)

# meshcat 0.3.2 imports pyzmq's deprecated zmq.eventloop.ioloop (third-party; hzd_pin.replay silences it)
pytestmark = pytest.mark.filterwarnings("ignore:zmq.eventloop.ioloop is deprecated:DeprecationWarning")

REPO = Path(__file__).resolve().parent.parent
GAIT = REPO / "gaits" / "rigid_2.0_floquet0.9.json"
STEPS = 4
SPEED_FACTOR = 0.5
PERIODICITY_TOL = 1e-6  # the gait file's periodicity (GAIT_FORMAT.md, verify_gait_physics tolerance)
KIN_TOL = 1e-9  # m: the same kinematics computed twice
BUDGET_MS = 2000  # virtual ms given to the page (<= 500 hangs chromium 156 on this page; the animation has played ~2 s)


@pytest.fixture(scope="module")
def gait_run():
    run, robot = load_run(GAIT, STEPS)
    return run, robot


def visual_links(urdf: Path) -> set:
    """URDF links that carry a <visual> (parsed independently of Pinocchio)."""
    return {link.get("name") for link in ET.parse(urdf).getroot().findall("link") if link.find("visual") is not None}


# ------------------------------------------------------------------------ chained steps
def test_chained_steps_alternate_the_legs_and_advance(gait_run):
    run, robot = gait_run
    gait = run.gait
    assert run.n_steps == STEPS
    for j in range(STEPS):
        k = np.flatnonzero(run.step_index == j)
        stance = FOOT_FRAMES[run.stance[k[0]]]
        assert stance == (gait.robot["stance_foot"] if j % 2 == 0 else gait.robot["swing_foot"])
        ssp = k[run.phase[k] == 0]
        feet = np.array([robot.foot_position(run.q[i], stance) for i in ssp])
        # the stance foot (the right physical leg) is pinned on the ground, one step length ahead
        assert np.abs(feet[:, 1]).max() < PERIODICITY_TOL
        assert np.abs(feet[:, 0] - feet[0, 0]).max() < PERIODICITY_TOL
        assert feet[0, 0] == pytest.approx(j * gait.step_length, abs=PERIODICITY_TOL)
        assert robot.com(run.q[k[0]])[0] - robot.com(run.q[0])[0] == pytest.approx(j * gait.step_length, abs=KIN_TOL)
        if j + 1 < STEPS:  # periodic: a step ends where the next, relabelled, begins
            nxt = np.flatnonzero(run.step_index == j + 1)[0]
            assert np.abs(run.q[k[-1]] - run.q[nxt]).max() < PERIODICITY_TOL
            assert run.t[k[-1]] == pytest.approx(run.t[nxt])
    # torques follow the roles: the stance hip of step 1 is hip2, with the file's stance-hip torque
    k1 = run.step_index == 1
    assert np.array_equal(run.tau[k1, run.joint_column("hip2")], gait.trajectory.tau[:, 0])
    assert np.array_equal(run.tau[k1, run.joint_column("knee1")], gait.trajectory.tau[:, 3])
    assert np.array_equal(run.force[k1, 1], gait.trajectory.force) and not run.force[k1, 0].any()


def test_chain_refuses_joint_names_of_the_wrong_leg(gait_run):
    run, robot = gait_run
    robot_record = dict(run.gait.robot, joint_names=["hip2", "hip1", "knee2", "knee1"])
    bad = dataclasses.replace(run.gait, robot=robot_record)
    with pytest.raises(Exception, match="joint_names"):
        chain_gait(bad, 2, robot)


# ---------------------------------------------------------------------------- SIM.npz
def test_simulation_reader_reads_the_contract(gait_run, tmp_path):
    run, robot = gait_run
    path = vh.write_simulation(tmp_path / "sim.npz", vh.synthetic_simulation(run))
    sim = read_simulation(path)
    assert sim.kind == "simulation" and sim.n_steps == STEPS and not sim.fell
    for key in ("t", "q", "v", "tau", "force", "stance", "phase", "step_index", "step_t_start"):
        assert np.array_equal(getattr(sim, key), getattr(run, key)), key
    assert sim.joint_names == run.joint_names and sim.gait.floquet == run.gait.floquet
    cut, _ = load_run(path, steps=2, robot=robot)
    assert cut.n_steps == 2 and cut.step_index.max() == 1 and cut.leg_joints == run.leg_joints


@pytest.mark.parametrize("change, message", [
    ({"format": np.array("hzd-pin.gait")}, "is a 'hzd-pin.gait' file, not an hzd-pin.sim file"),
    ({"version": np.array(2)}, "hzd-pin.sim version 2; this hzd-pin reads version 1"),
    ({"kp": None, "phase": None}, "missing keys 'phase', 'kp'"),
    ({"q": np.zeros((3, 7))}, "'q' has shape (3, 7); expected"),
    ({"stance": None}, "missing key 'stance'"),
    ({"gait_json": np.array("{")}, "not JSON"),
])
def test_simulation_reader_refuses_bad_files(gait_run, tmp_path, change, message):
    arrays = vh.synthetic_simulation(gait_run[0])
    for key, value in change.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    path = vh.write_simulation(tmp_path / "bad.npz", arrays)
    with pytest.raises(SimulationFormatError) as info:
        read_simulation(path)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_simulation_reader_refuses_pickles_and_plain_files(gait_run, tmp_path):
    arrays = vh.synthetic_simulation(gait_run[0])
    arrays["seed"] = np.array([{"a": 1}], dtype=object)
    with pytest.raises(SimulationFormatError, match="not an hzd-pin.sim file"):
        read_simulation(vh.write_simulation(tmp_path / "pickled.npz", arrays))
    text = tmp_path / "plain.npz"
    text.write_text("not a zip")
    with pytest.raises(SimulationFormatError, match="not an hzd-pin.sim"):
        read_simulation(text)


# --------------------------------------------------------------------------- animation
def test_animation_has_one_track_per_link_and_the_duration_of_the_steps(gait_run):
    run, robot = gait_run
    scene = build_replay(offline_visualizer(), run, robot, ReplayOptions(speed_factor=SPEED_FACTOR))
    links = visual_links(run.urdf)
    assert set(scene.link_paths) == links and len(links) == 8
    clips = {path.lower(): clip for path, clip in scene.animation.clips.items()}
    link_clips = {p: c for p, c in clips.items() if p.startswith(f"/meshcat/{ROOT}/robot/")}
    assert set(link_clips) == {f"/meshcat/{p}" for p in scene.link_paths.values()}  # one per link
    expected = STEPS * run.gait.step_duration / SPEED_FACTOR
    assert scene.duration == pytest.approx(expected, rel=1e-12)
    n_keys = len(scene.key_times)
    for clip in link_clips.values():
        assert set(clip.tracks) == {"position", "quaternion"}
        for track in clip.tracks.values():
            assert len(track.frames) == n_keys
            assert track.frames[-1] / clip.fps == pytest.approx(expected, rel=1e-12)
    # the foot links' tracks are the feet of the model at the key times (world frame)
    foot = link_clips[f"/meshcat/{ROOT}/robot/foot2"].tracks["position"]
    for k in (0, n_keys // 3, n_keys - 1):
        q = np.array([np.interp(scene.key_times[k], run.t, run.q[:, i]) for i in range(7)])
        assert np.array(foot.values[k])[[0, 2]] == pytest.approx(robot.foot_position(q, "foot2"), abs=KIN_TOL)


def test_camera_follows_the_runner(gait_run):
    run, robot = gait_run
    scene = build_replay(offline_visualizer(), run, robot, ReplayOptions())
    world = scene.animation.clips[next(p for p in scene.animation.clips if p.lower() == f"/meshcat/{ROOT}")]
    offset = np.array(world.tracks["position"].values)[:, 0]  # the world slides back by x_follow
    com_x = np.array([robot.com(np.array([np.interp(t, run.t, run.q[:, i]) for i in range(7)]))[0]
                      for t in scene.key_times])
    assert com_x[-1] - com_x[0] == pytest.approx(STEPS * run.gait.step_length, abs=1e-6)
    framed = com_x + offset  # CoM position seen by the (fixed) camera: 4.7 cm at most
    assert np.abs(framed).max() < 0.25 * run.gait.step_length


def _decoded_commands(html: str) -> list:
    import umsgpack

    blobs = re.findall(r'fetch\("data:application/octet-binary;base64,([A-Za-z0-9+/=]+)"\)', html)
    return [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]


def test_exported_page_is_self_contained_with_the_animation(gait_run, tmp_path):
    import meshcat

    run, robot = gait_run
    result = export_html(run, robot, tmp_path / "replay.html", ReplayOptions(speed_factor=SPEED_FACTOR))
    html = result.path.read_text(encoding="utf-8")
    bundle = (Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text()
    assert bundle in html  # three.js + meshcat viewer inlined
    scene = html.replace(bundle, "")  # the page around the bundle: scene commands only
    assert not re.search(r"<script[^>]+src=|<link[^>]+href=|<iframe|<img|https?://", scene)
    assert len(re.findall(r"fetch\(", scene)) == len(re.findall(r'fetch\("data:', scene)) > 10
    assert result.n_bytes == len(html.encode()) and not list(tmp_path.glob(".*.tmp"))
    commands = _decoded_commands(html)
    (anim,) = [c for c in commands if c["type"] == "set_animation"]
    assert anim["options"]["play"] is True
    clips = {a["path"]: a["clip"] for a in anim["animations"]}
    for link in visual_links(run.urdf):
        clip = clips[f"/meshcat/{ROOT}/robot/{link}"]
        names = sorted(track["name"] for track in clip["tracks"])
        assert names == [".position", ".quaternion"]
        last = max(key["time"] for track in clip["tracks"] for key in track["keys"])
        assert last / clip["fps"] == pytest.approx(STEPS * run.gait.step_duration / SPEED_FACTOR, rel=1e-12)
    ground = [c for c in commands if c["type"] == "set_object" and c["path"].endswith("/ground/slab")]
    assert ground[0]["object"]["materials"][0]["color"] == GROUND_COLORS["rigid"]


def test_ground_colour_tells_compliant_from_rigid(gait_run):
    run, robot = gait_run
    peat = dataclasses.replace(run, ground=load_ground("peat").to_dict())
    for r, kind in ((run, "rigid"), (peat, "compliant")):
        vis = offline_visualizer()
        build_replay(vis, r, robot, ReplayOptions(robot=False, forces=False, com=False))
        (slab,) = [c for c in _decoded_commands(vis.static_html())
                   if c["type"] == "set_object" and c["path"].endswith("/ground/slab")]
        material = slab["object"]["materials"][0]
        assert material["color"] == GROUND_COLORS[kind] and material["transparent"] and material["opacity"] < 1


# ---------------------------------------------------------------------- in a browser
SEEK_FRACTIONS = (0.0, 0.5, 0.98)  # of the animation: touchdown of step 1, mid-run, the last landing
ACTIONS_JS = ("viewer.animator.actions.map(a => { let p = []; "  # [scene path, track names, duration]
              "for (let o = a.getRoot(); o && o.parent; o = o.parent) p.unshift(o.name); "
              "return ['/' + p.join('/'), a.getClip().tracks.map(t => t.name), a.getClip().duration]; })")


@pytest.fixture(scope="module")
def browser_view(gait_run, tmp_path_factory):
    """The replay page and the same page without the robot, paused at SEEK_FRACTIONS of the
    animation, captured in headless Chromium (offline); the animation as three.js holds it; the
    autoplaying page's clock."""
    vh.chromium()
    run, robot = gait_run
    tmp = tmp_path_factory.mktemp("pages")
    pages = {"robot": ReplayOptions(speed_factor=SPEED_FACTOR, autoplay=False),
             "empty": ReplayOptions(speed_factor=SPEED_FACTOR, autoplay=False, robot=False),
             "playing": ReplayOptions(speed_factor=SPEED_FACTOR)}
    for name, options in pages.items():
        export_html(run, robot, tmp / f"{name}.html", options)
    view = {}
    browser = vh.Browser()
    try:
        for name in ("robot", "empty"):
            browser.open(tmp / f"{name}.html")
            duration = browser.wait_for("typeof viewer !== 'undefined' && viewer.animator.duration")
            view[name, "actions"] = browser.evaluate(ACTIONS_JS)
            browser.evaluate("viewer.animator.play(); viewer.animator.pause(); true")  # activate, then hold
            for fraction in SEEK_FRACTIONS:
                browser.evaluate(f"viewer.animator.seek({fraction * duration}); true")
                view[name, fraction] = browser.screenshot()
        browser.open(tmp / "playing.html")
        browser.wait_for("typeof viewer !== 'undefined' && viewer.animator.duration")
        clock = [browser.evaluate("[viewer.animator.playing, viewer.animator.time]")]
        time.sleep(0.5)
        clock.append(browser.evaluate("[viewer.animator.playing, viewer.animator.time]"))
        view["clock"] = clock
    finally:
        browser.close()
    return view


def _changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a.astype(int) - b.astype(int)).sum(axis=2) > 30


def _robot_box(view, fraction):
    """Rows and columns of the pixels the robot changes at that moment of the animation."""
    mask = _changed(view["robot", fraction], view["empty", fraction])
    return mask, np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))


def test_browser_shows_the_robot_from_the_side(browser_view):
    mask, rows, cols = _robot_box(browser_view, 0.0)
    h, w = mask.shape
    assert (w, h) == vh.WINDOW
    assert mask.mean() > 0.01, "the robot is (almost) not drawn"
    height, width = rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1
    assert height > 0.3 * h, f"robot only {height} px high of {h}"
    # side view at touchdown: the stride shows (edge-on, the legs overlap in a narrow column: 0.17)
    assert width > 0.3 * height, f"robot {width} px wide, {height} px high: not a side view"


@pytest.mark.parametrize("fraction", SEEK_FRACTIONS)
def test_browser_keeps_the_runner_framed(browser_view, fraction):
    # without the follow the runner would be 4 step lengths (1.5 m) right of the start at the end,
    # out of the ~2.4 m wide view
    mask, rows, cols = _robot_box(browser_view, fraction)
    h, w = mask.shape
    assert mask.mean() > 0.01, f"no robot at {fraction} of the animation"
    assert cols[0] > 0.1 * w and cols[-1] < 0.9 * w and rows[0] > 0.1 * h, "the robot leaves the frame"


def test_browser_holds_one_track_per_link_and_the_duration(browser_view, gait_run):
    run = gait_run[0]
    actions = browser_view["robot", "actions"]
    expected = STEPS * run.gait.step_duration / SPEED_FACTOR
    paths = {f"/meshcat/{ROOT}/robot/{link}" for link in visual_links(run.urdf)}
    per_link = [a for a in actions if a[0] in paths]
    assert sorted(a[0] for a in per_link) == sorted(paths)  # exactly one action per link
    for _, tracks, duration in per_link:
        assert tracks == [".position", ".quaternion"]
        assert duration == pytest.approx(expected, rel=1e-6)  # three.js keeps key times in float32


def test_browser_plays_the_animation(browser_view):
    (playing0, t0), (playing1, t1) = browser_view["clock"]
    assert playing0 and playing1 and t1 > t0, browser_view["clock"]


def test_browser_shows_a_grey_rigid_ground(browser_view):
    empty = browser_view["empty", 0.0].astype(int)
    h, w = empty.shape[:2]
    band = empty[int(0.78 * h):int(0.88 * h), int(0.3 * w):int(0.7 * w)].reshape(-1, 3)  # the slab's front face
    spread = band.max(axis=1) - band.min(axis=1)
    assert np.median(spread) < 12 and 60 < np.median(band) < 200, "ground not grey"


# ------------------------------------------------------------------------- live server
class _Tee:
    """One window sending every command to two (the live server, the offline recorder)."""

    def __init__(self, *windows):
        self.windows = windows

    def send(self, command):
        for w in self.windows:
            w.send(command)


def test_live_server_listens_on_loopback_only_and_exports_what_offline_does(gait_run):
    import contextlib
    import io
    import urllib.request

    import meshcat

    run, robot = gait_run
    proc, zmq_url, web_url = start_loopback_server()
    try:
        addresses = vh.listening_addresses(vh.descendants(proc.pid))
        assert len(addresses) >= 2 and all(a.startswith("127.0.0.1:") for a in addresses), addresses
        assert web_url.startswith("http://127.0.0.1:") and zmq_url.startswith("tcp://127.0.0.1:")
        with contextlib.redirect_stdout(io.StringIO()):
            live = meshcat.Visualizer(zmq_url=zmq_url)
        offline = offline_visualizer()
        both = meshcat.Visualizer(window=_Tee(live.window, offline.window))
        build_replay(both, run.first_steps(1), robot, ReplayOptions())
        assert live.static_html() == offline.static_html()
        with urllib.request.urlopen(web_url, timeout=10) as page:
            assert page.status == 200 and b"MeshCat" in page.read()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.parametrize("stop", ["SIGINT", "SIGTERM", "SIGHUP", "SIGKILL"])
def test_replay_command_serves_until_ctrl_c(stop):
    """Ctrl-C (SIGINT), ``kill``/``timeout`` (SIGTERM) and a closed terminal (SIGHUP) stop the
    command and its server; after a SIGKILL of the command its server notices it is orphaned and
    exits within a few seconds (measured: an orphan server kept listening before)."""
    proc = subprocess.Popen(vh.cli_command("replay", str(GAIT), "--steps", "2"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline, lines = time.monotonic() + 60, []
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if line.startswith("open ") or not line:
                break
        assert lines[-1].startswith("open http://127.0.0.1:"), (lines, proc.stderr.read() if proc.poll() else "")
        pids = vh.descendants(proc.pid)
        assert len(pids) >= 2  # the command and its server
        addresses = vh.listening_addresses(pids)
        assert addresses and all(a.startswith("127.0.0.1:") for a in addresses), addresses
        proc.send_signal(getattr(signal, stop))
        assert proc.wait(timeout=20) == (-signal.SIGKILL if stop == "SIGKILL" else 0)
        deadline = time.monotonic() + (10.0 if stop == "SIGKILL" else 0.2)
        while vh.listening_addresses(pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not vh.listening_addresses(pids), "the server outlived the command"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_an_ignored_sighup_stays_ignored():
    """``nohup hzd-pin replay``: SIGHUP ignored by the parent stays ignored (the replay goes on), and
    Ctrl-C still stops it and its server."""
    proc = subprocess.Popen(vh.cli_command("replay", str(GAIT), "--steps", "2"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line.startswith("open ") or not line:
                break
        assert line.startswith("open http://127.0.0.1:"), line
        pids = vh.descendants(proc.pid)
        proc.send_signal(signal.SIGHUP)
        time.sleep(1.0)
        assert proc.poll() is None and vh.listening_addresses(pids)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ------------------------------------------------------------------------ command line
def test_replay_command_writes_the_page(tmp_path, capsys):
    out = tmp_path / "replay.html"
    assert vh.main(["replay", str(GAIT), "--steps", "2", "--html", str(out), "--speed-factor", "0.25"]) == 0
    assert "wrote" in capsys.readouterr().out and out.stat().st_size > 800_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["replay.html"]


def test_replay_command_reads_a_simulation(gait_run, tmp_path):
    sim = vh.write_simulation(tmp_path / "sim.npz", vh.synthetic_simulation(gait_run[0]))
    assert vh.main(["replay", str(sim), "--steps", "3", "--html", str(tmp_path / "sim.html")]) == 0
    assert vh.main(["replay", str(sim), "--steps", "9", "--html", str(tmp_path / "x.html")]) == EXIT_USAGE
    assert not (tmp_path / "x.html").exists()


@pytest.mark.parametrize("argv, message", [
    (["replay", "missing.json", "--html", "{tmp}/a.html"], "missing.json"),
    (["replay", str(REPO / "robot" / "five_link.urdf"), "--html", "{tmp}/a.html"], "not a JSON file"),
    (["replay", str(GAIT), "--steps", "-1", "--html", "{tmp}/a.html"], "--steps must be in [1, 200]"),
    (["replay", str(GAIT), "--steps", "0", "--html", "{tmp}/a.html"], "--steps must be in [1, 200]"),
    (["replay", str(GAIT), "--speed-factor", "0", "--html", "{tmp}/a.html"], "speed-factor must be"),
    (["replay", str(GAIT), "--html", "{tmp}/no/such/dir/a.html"], "does not exist"),
    (["replay", "{tmp}/v2.npz", "--html", "{tmp}/a.html"], "version 2"),
])
def test_replay_command_bad_input_exit_code_2(argv, message, gait_run, tmp_path, capsys):
    arrays = vh.synthetic_simulation(gait_run[0].first_steps(1))
    arrays["version"] = np.array(2)
    vh.write_simulation(tmp_path / "v2.npz", arrays)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert vh.main(argv) == EXIT_USAGE
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "a.html").exists()


def test_replay_command_refuses_a_non_integer_step_count(capsys):
    with pytest.raises(SystemExit) as info:
        vh.main(["replay", str(GAIT), "--steps", "two"])
    assert info.value.code == EXIT_USAGE and "invalid int value" in capsys.readouterr().err


def test_replay_loads_the_gait_it_was_given():
    gait = load_gait(GAIT)
    run, _ = load_run(GAIT)
    assert run.gait.floquet == gait.floquet and run.n_steps == 4
