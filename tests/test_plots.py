"""The paper's figures: the plotted data are the gait's (friction bound, torques by role, phase
portraits, Floquet multipliers), files are valid PNG/PDF, and the ``plot`` command's exit codes."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import viewer_helpers as vh

from hzd_pin.cli import EXIT_USAGE
from hzd_pin.ground import load_ground
from hzd_pin.plots import (
    FIGURES,
    figure_floquet,
    figure_forces,
    figure_phase_portraits,
    figure_torques,
    ground_figures,
    write_figures,
)
from hzd_pin.replay import load_run

REPO = Path(__file__).resolve().parent.parent
GAIT = REPO / "gaits" / "rigid_2.0_floquet0.9.json"
GAIT_B = REPO / "gaits" / "rigid_2.0.json"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs():
    """The bundled gait's orbit (2 steps), the other bundled gait, the first as if on peat, and a
    synthetic 3-step simulation of the first."""
    run, robot = load_run(GAIT, 2)
    other, _ = load_run(GAIT_B, 2, robot=robot)
    peat = dataclasses.replace(run, source="peat_copy.json", ground=load_ground("peat").to_dict())
    sim_run, _ = load_run(GAIT, 3, robot=robot)
    return {"gait": run, "other": other, "peat": peat, "sim_arrays": vh.synthetic_simulation(sim_run)}


def lines(fig, prefix):
    return {line.get_gid(): line for ax in fig.axes for line in ax.get_lines()
            if (line.get_gid() or "").startswith(prefix)}


def test_friction_bound_is_mu_times_the_normal_force(runs):
    run = runs["gait"]
    traj, mu = run.gait.trajectory, run.gait.ground["mu"]
    ssp = traj.phase == "ssp"
    fig = figure_forces([run])
    bound_up, bound_down = lines(fig, "friction_bound+:0:0")["friction_bound+:0:0"], \
        lines(fig, "friction_bound-:0:0")["friction_bound-:0:0"]
    assert np.array_equal(bound_up.get_xdata(), traj.t[ssp])
    assert np.allclose(bound_up.get_ydata(), mu * traj.force[ssp, 1], rtol=0, atol=1e-12)
    assert np.allclose(bound_down.get_ydata(), -mu * traj.force[ssp, 1], rtol=0, atol=1e-12)
    assert np.array_equal(lines(fig, "fx:0:0")["fx:0:0"].get_ydata(), traj.force[ssp, 0])
    assert np.array_equal(lines(fig, "fz:0:0")["fz:0:0"].get_ydata(), traj.force[ssp, 1])
    assert len(lines(fig, "fx:")) == 1  # a gait's steps are copies: drawn once
    ax_x, ax_z = fig.axes
    assert "(N)" in ax_x.get_ylabel() and "(N)" in ax_z.get_ylabel() and "(s)" in ax_z.get_xlabel()


def test_torques_are_drawn_by_role(runs, tmp_path):
    gait = runs["gait"].gait
    fig = figure_torques([runs["gait"]])
    for c in range(4):  # the gait's columns are [hip stance, hip swing, knee stance, knee swing]
        assert np.array_equal(lines(fig, f"tau{c}:0:0")[f"tau{c}:0:0"].get_ydata(), gait.trajectory.tau[:, c])
    assert all("(N m)" in ax.get_ylabel() for ax in fig.axes[::2])
    # in a simulation the legs swap roles every step: step 1's stance hip (hip2) is the same curve
    sim, _ = load_run(vh.write_simulation(tmp_path / "sim.npz", runs["sim_arrays"]))
    fig = figure_torques([sim])
    assert len(lines(fig, "tau0:")) == 3
    for j in range(3):
        assert np.array_equal(lines(fig, f"tau0:0:{j}")[f"tau0:0:{j}"].get_ydata(), gait.trajectory.tau[:, 0])
        assert np.array_equal(lines(fig, f"tau3:0:{j}")[f"tau3:0:{j}"].get_ydata(), gait.trajectory.tau[:, 3])


def test_phase_portraits_are_the_joint_states_of_the_orbit(runs):
    run = runs["gait"]
    fig = figure_phase_portraits([run])
    for name in ("hip1", "knee1", "hip2", "knee2"):
        solid = [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid() == f"portrait:{name}:0"]
        col = 3 + run.joint_column(name)
        assert np.array_equal(np.concatenate([ln.get_xdata() for ln in solid]), run.q[:, col])
        assert np.array_equal(np.concatenate([ln.get_ydata() for ln in solid]), run.v[:, col])
        assert len(solid) == 4  # SSP and flight of 2 steps
        dotted = [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid() == f"transition:{name}:0"]
        assert len(dotted) == 4  # take-off, landing, take-off, and the landing that closes the orbit
        closing = dotted[-1]
        assert closing.get_xdata()[1] == run.q[0, col] and closing.get_xdata()[0] == run.q[-1, col]
    # one period of each leg closes the loop: the angles come back (the velocity jumps at the impact)
    assert np.abs(run.q[-1, 3:] - run.q[0, 3:]).max() < 1e-6


def test_floquet_markers_are_the_gait_multipliers(runs):
    fig = figure_floquet([runs["gait"], runs["other"]])
    ax = fig.axes[0]
    for i, key in enumerate(("gait", "other")):
        (points,) = [c for c in ax.collections if c.get_gid() == f"floquet:{i}"]
        expected = np.array(runs[key].gait.floquet["multipliers"])
        assert np.array_equal(points.get_offsets(), expected)
        assert np.abs(expected[:, 0] + 1j * expected[:, 1]).max() == pytest.approx(runs[key].gait.floquet["max_abs"])
    circle = lines(fig, "unit_circle")["unit_circle"]
    assert np.allclose(np.hypot(circle.get_xdata(), circle.get_ydata()), 1.0)
    bound = lines(fig, "bound:0")["bound:0"]
    assert np.allclose(np.hypot(bound.get_xdata(), bound.get_ydata()), 0.9)


def test_rigid_and_compliant_are_overlaid_with_a_legend(runs):
    both = [runs["gait"], runs["peat"]]
    for name, fn in FIGURES.items():
        fig = fn(both)
        legend = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
        assert any("rigid" in t for t in legend) and any("compliant" in t for t in legend), (name, legend)
    fig = figure_forces(both)
    assert lines(fig, "fx:0:0")["fx:0:0"].get_color() != lines(fig, "fx:1:0")["fx:1:0"].get_color()


def _valid(path: Path, kind: str):
    data = path.read_bytes()
    if kind == "png":
        from PIL import Image

        assert data.startswith(PNG_SIGNATURE)
        with Image.open(path) as image:
            image.verify()
    else:
        assert data.startswith(b"%PDF-") and data.rstrip().endswith(b"%%EOF")


def test_write_figures_writes_valid_png_and_pdf(runs, tmp_path):
    result = write_figures([runs["gait"], runs["peat"]], tmp_path)
    stems = list(FIGURES) + ["force_deformation", "drop_fit"]
    assert sorted(p.name for p in result.paths) == sorted(f"{s}.{k}" for s in stems for k in ("png", "pdf"))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in result.paths)  # no temp files
    for path in result.paths:
        _valid(path, path.suffix[1:])
    assert result.notes == []


def test_ground_laws_only_for_compliant_grounds(runs, tmp_path):
    paths, note = ground_figures([runs["gait"], runs["other"]], tmp_path)
    assert paths == [] and "no run on compliant ground" in note and not list(tmp_path.iterdir())


def test_write_figures_needs_an_existing_directory(runs, tmp_path):
    with pytest.raises(Exception, match="not an existing directory"):
        write_figures([runs["gait"]], tmp_path / "missing")
    assert not (tmp_path / "missing").exists()


def test_plot_command(runs, tmp_path, capsys):
    sim = vh.write_simulation(tmp_path / "sim.npz", runs["sim_arrays"])
    out = tmp_path / "figs"
    out.mkdir()
    assert vh.main(["plot", str(GAIT), str(sim), "--out", str(out)]) == 0
    printed = capsys.readouterr()
    assert printed.out.count("wrote ") == 8 and "note: no run on compliant ground" in printed.err
    for stem in FIGURES:
        _valid(out / f"{stem}.png", "png")
        _valid(out / f"{stem}.pdf", "pdf")


@pytest.mark.parametrize("argv, message", [
    (["plot", str(GAIT), "--out", "{tmp}/missing"], "not an existing directory"),
    (["plot", "{tmp}/missing.json", "--out", "{tmp}"], "missing.json"),
    (["plot", str(GAIT), str(REPO / "pyproject.toml"), "--out", "{tmp}"], "not a JSON file"),
    (["plot", "{tmp}/v2.npz", "--out", "{tmp}"], "version 2"),
])
def test_plot_command_bad_input_exit_code_2(argv, message, runs, tmp_path, capsys):
    arrays = dict(runs["sim_arrays"], version=np.array(2))
    vh.write_simulation(tmp_path / "v2.npz", arrays)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert vh.main(argv) == EXIT_USAGE
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v2.npz"]  # nothing written


def test_plot_command_requires_out(capsys):
    with pytest.raises(SystemExit) as info:
        vh.main(["plot", str(GAIT)])
    assert info.value.code == EXIT_USAGE and "--out" in capsys.readouterr().err


def test_drop_comparison_of_the_packaged_peat_is_its_recorded_fit():
    from hzd_pin.plots import _drop_comparison

    peat = load_ground("peat")
    result = _drop_comparison(load_ground("peat_silva"), peat)
    recorded = peat.provenance
    assert result.rms_velocity == pytest.approx(recorded["rms_velocity_m_per_s"], rel=1e-9)
    assert result.t_separation_fit == pytest.approx(recorded["t_separation_fit_s"], rel=1e-9)
    assert (result.K, result.eta, result.nu) == (peat.normal.K, peat.normal.eta, peat.normal.nu)
