"""The command line: summaries, --help everywhere, one-line errors and exit codes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hzd_pin.cli import EXIT_USAGE, main

GAITS = Path(__file__).resolve().parent.parent / "gaits"


def run(*argv):
    """The real console entry point, as a user types it."""
    return subprocess.run([sys.executable, "-m", "hzd_pin", *argv], capture_output=True, text=True, timeout=120)


def test_info_prints_the_robot_summary():
    out = run("info")
    assert out.returncode == 0, out.stderr
    for text in ("torso", "thigh1", "shank2", "total mass: 15.04 kg", "standing height: 0.830 m",
                 "hip1", "knee2", "feet: foot1, foot2"):
        assert text in out.stdout


def test_info_json(capsys):
    assert main(["info", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["total_mass"] == pytest.approx(15.04)
    assert [row["link"] for row in summary["links"]] == ["torso", "thigh1", "shank1", "thigh2", "shank2"]


@pytest.mark.parametrize("argv", [["--help"], ["info", "--help"], ["ground", "--help"],
                                  ["ground", "show", "--help"], ["ground", "fit", "--help"]])
def test_every_command_has_help(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 0
    assert "usage:" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["info", "--urdf", "missing.urdf"], "URDF not found: missing.urdf"),
        (["bogus"], "invalid choice: 'bogus'"),
        (["info", "--foo"], "hzd-pin info: error: unrecognized arguments: --foo (see hzd-pin info --help)"),
        (["ground", "show", "peat", "--foo"], "(see hzd-pin ground show --help)"),
        (["ground", "show", "no_such_ground"], "no_such_ground"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(argv, message):
    out = run(*argv)
    assert out.returncode == EXIT_USAGE
    assert message in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "Traceback" not in out.stderr


def test_truncated_urdf_from_the_cli(tmp_path):
    bad = tmp_path / "cut.urdf"
    bad.write_text("<robot name='x'><link name='torso'>")
    out = run("info", "--urdf", str(bad))
    assert out.returncode == EXIT_USAGE
    assert out.stderr.startswith("hzd-pin: error: malformed URDF cut.urdf")
    assert len(out.stderr.strip().splitlines()) == 1


def test_ground_fit_refuses_bad_outputs_before_writing_anything(tmp_path):
    blocker = tmp_path / "afile"
    blocker.write_text("")
    out = run("ground", "fit", "-o", str(tmp_path / "y.toml"), "--plot", str(blocker))
    assert out.returncode == EXIT_USAGE and "not a directory" in out.stderr
    assert not (tmp_path / "y.toml").exists()
    out = run("ground", "fit", "-o", str(tmp_path / "missing" / "x.toml"))
    assert out.returncode == EXIT_USAGE and "does not exist" in out.stderr
    assert not (tmp_path / "missing").exists()
    out = run("ground", "fit", "--source", "rigid", "-o", str(tmp_path / "r.toml"))
    assert out.returncode == EXIT_USAGE and "only a compliant ground" in out.stderr


def test_ground_fit_default_output_is_only_for_the_packaged_source(tmp_path):
    other = tmp_path / "soil.toml"
    from hzd_pin.ground import load_ground, save_ground_toml

    save_ground_toml(load_ground("peat_silva"), other)
    out = run("ground", "fit", "--source", str(other))
    assert out.returncode == EXIT_USAGE and "give -o/--output" in out.stderr


def test_ground_fit_writes_readable_files(tmp_path):
    out = run("ground", "fit", "-o", str(tmp_path / "fit.toml"), "--plot", str(tmp_path / "plots"))
    assert out.returncode == 0, out.stderr
    toml = tmp_path / "fit.toml"
    assert toml.stat().st_mode & 0o044  # group/other readable (subject to the umask)
    assert (tmp_path / "plots" / "drop_fit.png").stat().st_size > 1000
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp files left


@pytest.mark.parametrize(
    "argv, message",
    [
        (["optimize", "--ground", "rigid", "--speed", "12", "-o", "g.json"], "--speed must be in [0.3, 6] m/s"),
        (["optimize", "--ground", "rigid", "--speed", "2", "--max-floquet", "-1", "-o", "g.json"], "--max-floquet must be > 0"),
        (["optimize", "--ground", "rigid", "--speed", "2", "-o", "/nonexistent/g.json"], "does not exist"),
        (["optimize", "--ground", "compliant", "--speed", "2", "--ground-file", "rigid", "-o", "g.json"],
         "--ground compliant but rigid is a rigid ground"),
        (["optimize", "--ground", "soft", "--speed", "2", "-o", "g.json"], "invalid choice: 'soft'"),
        (["check", "missing.json"], "missing.json"),
        (["polish", "missing.json", "-o", "g.json"], "missing.json"),
        (["optimize", "--ground", "rigid", "--speed", "2", "--jobs", "0", "-o", "g.json"], "--jobs must be in [1, 64]"),
        (["optimize", "--ground", "rigid", "--speed", "2", "--objective-scale", "0", "-o", "g.json"],
         "--objective-scale must be in [1e-3, 1e4]"),
        (["optimize", "--ground", "rigid", "--speed", "2", "--max-iterations", "0", "-o", "g.json"],
         "--max-iterations must be in [1, 10000]"),
        (["optimize", "--ground", "rigid", "--speed", "2", "-o", "."], "it is a directory"),
        (["polish", str(GAITS / "rigid_2.0.json"), "-o", "."], "it is a directory"),
        (["simulate", str(GAITS / "rigid_2.0.json"), "--seed", "-1"], "--seed must be an integer >= 0"),
        (["replay", str(GAITS / "rigid_2.0.json"), "--steps", "201", "--html", "g.html"], "--steps must be in [1, 200]"),
        (["check", "bad_alpha.json"], "'parameters.alpha_ssp' has shape (2, 7); expected (4, 7)"),
        (["info", "--urdf", "."], "URDF . is a directory, not a file"),
        (["plot", "junk.npz", "--out", "."], "junk.npz: not an hzd-pin.sim archive"),
        (["replay", "junk.npz", "--html", "g.html"], "junk.npz: not an hzd-pin.sim archive"),
    ],
)
def test_optimize_and_check_refuse_bad_input(argv, message, tmp_path):
    gait = json.loads((GAITS / "rigid_2.0.json").read_text())
    gait["parameters"]["alpha_ssp"] = gait["parameters"]["alpha_ssp"][:2]
    (tmp_path / "bad_alpha.json").write_text(json.dumps(gait))
    (tmp_path / "junk.npz").write_text("junk")
    out = subprocess.run([sys.executable, "-m", "hzd_pin", *argv], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert out.returncode == EXIT_USAGE, out.stderr
    assert message in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "g.json").exists()


def test_check_reports_a_gait_that_is_not_optimized(tmp_path):
    """The rigid test orbit as a gait file: periodic and stable in the zero dynamics, but not
    hybrid invariant -- check says so and exits 1."""
    import json as _json
    from pathlib import Path

    import numpy as np

    from hzd_pin.gait import save_gait
    from hzd_pin.gait_builder import build_gait
    from hzd_pin.ground import load_ground
    from hzd_pin.robot import FiveLinkRobot
    from hzd_pin.stability import floquet_variational
    from hzd_pin.step import HybridRunner, StepOptions

    data = _json.loads((Path(__file__).parent / "data" / "periodic_rigid.json").read_text())
    run = HybridRunner(FiveLinkRobot(), data["alpha_ssp"], data["alpha_flight"], data["xi_ssp"], data["xi_flight"],
                       load_ground("rigid"), StepOptions(rtol=1e-9, atol=1e-11))
    fl, step = floquet_variational(run, np.array(data["z_ssp_plus"]))
    path = save_gait(build_gait(run, step, step.step_length / step.t_step, fl, {"max_floquet": 1.0}), tmp_path / "g.json")
    out = run_cli = subprocess.run([sys.executable, "-m", "hzd_pin", "check", str(path), "--json"],
                                   capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, run_cli.stderr
    report = _json.loads(out.stdout)
    assert report["periodicity_error"] < 1e-6
    assert report["max_abs_variational"] < 1.0  # this rigid limit cycle is stable
    assert report["max_abs_finite_difference"] == pytest.approx(report["max_abs_variational"], abs=1e-5)
    assert any("hybrid invariance" in f for f in report["failures"])


def test_optimize_end_to_end_then_check(tmp_path):
    """The main job, short: warm start from a bundled rigid gait at a neighbouring speed (a few
    SLSQP iterations, the polish, the tight re-solve), the file written, and `check` passes.  From
    the |Lambda| <= 0.9 gait, so that 4 iterations stay inside the default bound 1.0 (the polish
    restores g = 0, h >= 0 but not the Floquet bound, which a gait on its bound may leave)."""
    from pathlib import Path

    init = Path(__file__).resolve().parent.parent / "gaits" / "rigid_2.0_floquet0.9.json"
    out = subprocess.run([sys.executable, "-m", "hzd_pin", "optimize", "--ground", "rigid", "--speed", "2.05",
                          "--init", str(init), "--max-iterations", "4", "-o", str(tmp_path / "g.json")],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "wrote" in out.stdout and "[optimize] iter" in out.stderr  # progress on stderr
    chk = subprocess.run([sys.executable, "-m", "hzd_pin", "check", str(tmp_path / "g.json"), "--json"],
                         capture_output=True, text=True, timeout=600)
    report = json.loads(chk.stdout)
    assert chk.returncode == 0, report["failures"]
    assert report["speed"] == 2.05 and report["max_abs_variational"] < 1.0
    solver = json.loads((tmp_path / "g.json").read_text())["solver"]  # the pipeline's record
    assert [st["stage"] for st in solver["stages"]] == ["with max |Lambda| <= 1.0"]  # a warm start near its bound
    assert solver["iterations_total"] == solver["stages"][-1]["iterations"] == solver["iterations"] <= 4
    assert solver["wall_time_total_s"] >= solver["wall_time_s"] > 0.0
