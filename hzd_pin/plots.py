"""The paper's figures of a gait or a closed-loop simulation: Figs. 14, 15, 11, the Floquet
multipliers, and the ground laws (Figs. 1 and 6, drawn by :mod:`hzd_pin.plots_ground`).

A leaf module (nothing in the library imports it).  Every figure function takes one or more
:class:`hzd_pin.replay.Run` (a gait file's orbit or a ``SIM.npz``; two runs are overlaid, one
colour each, named in the legend) and returns a matplotlib ``Figure`` built with the
object-oriented API on the Agg canvas (no pyplot, no global backend); :func:`write_figures`
saves them as PNG and PDF, atomically, into a directory that must already exist.

=================  ============================================================  ==========
file stem          content                                                       paper
=================  ============================================================  ==========
``forces``         stance-foot force F_1x with the friction bound +-mu F_1z, F_1z  Fig. 14
``torques``        hip and knee torques of the stance leg (1) and swing leg (2)  Fig. 15
``phase_portraits``  joint velocity over joint angle, per physical joint           Fig. 11
``floquet``        nontrivial Floquet multipliers, unit circle, the |Lambda| bound
``force_deformation``, ``drop_fit``  the compliant grounds among the inputs     Figs. 1, 6
=================  ============================================================  ==========

Time axes of Figs. 14 and 15 start at each step's touchdown; a gait file contributes its one
step, a simulation every step (thin lines).  Fig. 11 shows a gait file's periodic orbit over
two steps (one period of each physical leg) and a simulation's every step; solid lines are
the continuous phases, dotted lines join the states across a discrete transition (take-off,
landing, and on rigid ground the impact's velocity jump).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import OutputError
from .plots_ground import new_figure, save_figure
from .replay import PHASE_FLIGHT, PHASE_SSP, Run

__all__ = [
    "FIGURES",
    "figure_forces",
    "figure_torques",
    "figure_phase_portraits",
    "figure_floquet",
    "ground_figures",
    "make_figures",
    "write_figures",
    "PlotResult",
]

WIDE = (8.0, 5.5)  # inches: two-by-two panels
SQUARE = (5.5, 6.8)  # inches: the complex plane and its legend below
ROOT_DOF = 3  # q[:3] = [x, z, pitch] of the planar root; the URDF joints follow in model order
ROLES = ("hip, stance leg (1)", "hip, swing leg (2)", "knee, stance leg (1)", "knee, swing leg (2)")
STEP_ALPHA = 0.55  # later steps of a simulation are drawn lighter than the first
CIRCLE_POINTS = 361  # samples of the unit circle
FLOQUET_LIMIT = 1.25  # axis half-range of the complex plane: the unit circle with a margin




def _color(i: int) -> str:
    return f"C{i % 10}"


def _plotted_steps(run: Run) -> range:
    """A gait file's steps are copies of one: draw its first; a simulation's: all."""
    return range(1) if run.kind == "gait" else range(run.n_steps)


def _step_samples(run: Run, j: int, phase: int | None = None) -> np.ndarray:
    mask = run.step_index == j
    if phase is not None:
        mask &= run.phase == phase
    return np.flatnonzero(mask)


def _label(j: int, first_label: str) -> str:
    return first_label if j == 0 else "_nolegend_"


# ---------------------------------------------------------------------------- Fig. 14
def figure_forces(runs) -> object:
    """Stance-foot ground force over the single support phase (paper Fig. 14).

    Top: ``F_1x`` (solid) and the friction-cone bound ``+-mu F_1z`` (dotted; the lines carry
    ``gid = "friction_bound+:<run>:<step>"`` / ``"friction_bound-:..."``); bottom: ``F_1z``.
    Time from the step's touchdown, s; forces in N, world axes, on the foot.
    """
    fig = new_figure(WIDE)
    ax_x, ax_z = fig.subplots(2, 1, sharex=True)
    for i, run in enumerate(runs):
        force = run.stance_force()
        for j in _plotted_steps(run):
            k = _step_samples(run, j, PHASE_SSP)
            if k.size == 0:
                continue
            t = run.t[k] - run.step_t_start[j]
            fx, fz = force[k, 0], force[k, 1]
            alpha = 1.0 if j == 0 else STEP_ALPHA
            label = _label(j, f"{run.label}, mu = {run.mu:g}")
            ax_x.plot(t, fx, color=_color(i), alpha=alpha, lw=1.5, label=label, gid=f"fx:{i}:{j}")
            for sign, tag in ((1.0, "+"), (-1.0, "-")):
                ax_x.plot(t, sign * run.mu * fz, color=_color(i), alpha=alpha, lw=1.0, ls=":",
                          gid=f"friction_bound{tag}:{i}:{j}")
            ax_z.plot(t, fz, color=_color(i), alpha=alpha, lw=1.5, label=label, gid=f"fz:{i}:{j}")
    ax_x.set_ylabel("tangential force $F_{1x}$ (N)")
    ax_z.set_ylabel("normal force $F_{1z}$ (N)")
    ax_z.set_xlabel("time from touchdown (s)")
    ax_x.set_title("Stance-foot reaction force (cf. paper Fig. 14); dotted: friction bound $\\pm\\mu F_{1z}$",
                   fontsize="medium")
    for ax in (ax_x, ax_z):
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.grid(alpha=0.3)
    ax_z.legend(fontsize="small")
    return fig


# ---------------------------------------------------------------------------- Fig. 15
def _role_torques(run: Run) -> np.ndarray:
    """Torques by role ``[hip stance, hip swing, knee stance, knee swing]``, (N, 4), N m."""
    cols = np.array([[run.joint_column(n) for n in (run.leg_joints[st][0], run.leg_joints[1 - st][0],
                                                     run.leg_joints[st][1], run.leg_joints[1 - st][1])]
                     for st in (0, 1)])  # row: stance foot index
    return run.tau[np.arange(run.n_samples)[:, None], cols[run.stance]]


def figure_torques(runs) -> object:
    """Actuator torques of the stance leg (1) and swing leg (2) over a step (paper Fig. 15).

    Panels: hip stance, hip swing, knee stance, knee swing (lines ``gid = "tau<c>:<run>:<step>"``,
    ``c`` the panel index); a dotted vertical line at each run's take-off.  Time from the
    step's touchdown, s; torques in N m about each joint's axis.
    """
    fig = new_figure(WIDE)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    for i, run in enumerate(runs):
        tau = _role_torques(run)
        for j in _plotted_steps(run):
            k = _step_samples(run, j)
            t = run.t[k] - run.step_t_start[j]
            alpha = 1.0 if j == 0 else STEP_ALPHA
            for c, ax in enumerate(axes):
                ax.plot(t, tau[k, c], color=_color(i), alpha=alpha, lw=1.4, gid=f"tau{c}:{i}:{j}",
                        label=_label(j, run.label))
            flight = _step_samples(run, j, PHASE_FLIGHT)
            if j == 0 and flight.size:
                for ax in axes:
                    ax.axvline(run.t[flight[0]] - run.step_t_start[j], color=_color(i), lw=0.8, ls=":")
    for c, ax in enumerate(axes):
        ax.set_title(ROLES[c], fontsize="medium")
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.grid(alpha=0.3)
        if c % 2 == 0:
            ax.set_ylabel("torque (N m)")
        if c >= 2:
            ax.set_xlabel("time from touchdown (s)")
    axes[0].legend(fontsize="small")
    fig.suptitle("Actuator torques (cf. paper Fig. 15); dotted: take-off", fontsize="medium")
    return fig


# ---------------------------------------------------------------------------- Fig. 11
def _segments(run: Run) -> list[np.ndarray]:
    """Sample indices of each continuous phase (one step's SSP or flight)."""
    key = run.step_index * 2 + run.phase
    breaks = np.flatnonzero(np.diff(key) != 0) + 1
    return np.split(np.arange(run.n_samples), breaks)


def figure_phase_portraits(runs) -> object:
    """Joint velocity over joint angle of each physical joint (paper Fig. 11).

    Panels: hip and knee of leg 1 and leg 2 (the legs swap roles every step).  Continuous
    phases solid (``gid = "portrait:<joint>:<run>"``), discrete transitions dotted.  Angles in
    rad, velocities in rad/s.
    """
    fig = new_figure(WIDE)
    axes = fig.subplots(2, 2).ravel()
    for i, run in enumerate(runs):
        joints = (run.leg_joints[0][0], run.leg_joints[1][0], run.leg_joints[0][1], run.leg_joints[1][1])
        segments = _segments(run)
        for ax, name in zip(axes, joints):
            col = ROOT_DOF + run.joint_column(name)
            angle, rate = run.q[:, col], run.v[:, col]
            for s, seg in enumerate(segments):
                ax.plot(angle[seg], rate[seg], color=_color(i), lw=1.3, gid=f"portrait:{name}:{i}",
                        label=run.label if s == 0 else "_nolegend_")
                # A gait's orbit is periodic: its last state jumps back to the first (closed loop).
                if s + 1 < len(segments) or run.kind == "gait":
                    a, b = seg[-1], segments[(s + 1) % len(segments)][0]
                    ax.plot([angle[a], angle[b]], [rate[a], rate[b]], color=_color(i), lw=1.0, ls=":",
                            gid=f"transition:{name}:{i}")
            ax.set_title(name, fontsize="medium")
    for c, ax in enumerate(axes):
        ax.set_xlabel("angle (rad)")
        ax.set_ylabel("angular velocity (rad/s)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    spans = sorted({"gait: its periodic orbit over 2 steps" if run.kind == "gait"
                    else f"simulation: {run.n_steps} steps" for run in runs})
    fig.suptitle(f"Joint phase portraits (cf. paper Fig. 11); {'; '.join(spans)}; dotted: discrete transitions",
                 fontsize="medium")
    return fig


# ------------------------------------------------------------------------ Floquet
def figure_floquet(runs) -> object:
    """Nontrivial Floquet multipliers of each run's gait in the complex plane (eq. (16)).

    The unit circle (solid), each gait's stability bound ``max_floquet`` of the optimizer
    (dashed, when set), the multipliers (markers, ``gid = "floquet:<run>"``).
    """
    fig = new_figure(SQUARE)
    ax = fig.add_subplot()
    phi = np.linspace(0.0, 2 * np.pi, CIRCLE_POINTS)
    ax.plot(np.cos(phi), np.sin(phi), color="k", lw=1.0, label="unit circle", gid="unit_circle")
    for i, run in enumerate(runs):
        floquet = run.gait.floquet
        z = np.array([complex(re, im) for re, im in floquet["multipliers"]])
        ax.scatter(z.real, z.imag, color=_color(i), marker="x", s=60, zorder=3, gid=f"floquet:{i}",
                   label=f"{run.label}: max |$\\Lambda$| = {floquet['max_abs']:.3f}")
        bound = run.gait.solver.get("max_floquet")
        if isinstance(bound, (int, float)) and np.isfinite(bound):
            ax.plot(bound * np.cos(phi), bound * np.sin(phi), color=_color(i), lw=0.8, ls="--",
                    label=f"bound |$\\Lambda$| = {bound:g}", gid=f"bound:{i}")
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.axvline(0.0, color="0.6", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlim(-FLOQUET_LIMIT, FLOQUET_LIMIT)
    ax.set_ylim(-FLOQUET_LIMIT, FLOQUET_LIMIT)
    ax.set_xlabel("Re $\\Lambda$")
    ax.set_ylabel("Im $\\Lambda$")
    ax.set_title("Floquet multipliers of the gait (nontrivial)", fontsize="medium")
    ax.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.12))
    ax.grid(alpha=0.3)
    return fig


FIGURES = {  # file stem -> figure function
    "forces": figure_forces,
    "torques": figure_torques,
    "phase_portraits": figure_phase_portraits,
    "floquet": figure_floquet,
}


# ----------------------------------------------------------------- Figs. 1 and 6
SILVA_SOURCE = "peat_silva"  # packaged ground of Silva's law (1a)/(1b): the source of the fit


def _compliant_grounds(runs) -> list:
    """The distinct compliant grounds of the runs, as CompliantGround (named after the
    packaged ground they equal, else after the first file)."""
    from .ground import available_grounds, ground_from_dict, load_ground

    packaged = {}
    for name in available_grounds():
        ground = load_ground(name)
        if ground.kind == "compliant":
            packaged.setdefault(repr(ground.to_dict()), name)
    out, seen = [], set()
    for run in runs:
        if run.ground["kind"] != "compliant":
            continue
        ground = ground_from_dict(run.ground, name="ground")
        key = repr(ground.to_dict())
        if key in seen:
            continue
        seen.add(key)
        out.append(ground_from_dict(run.ground, name=packaged.get(key, Path(run.source).stem)))
    return out


def _drop_comparison(source, ground):
    """The drop of ``ground``'s exponential law against ``source``'s (Fig. 6), with the RMS
    errors of :func:`hzd_pin.ground_fit.fit_exponential` but without fitting."""
    from .ground_fit import DropTest, FitResult, drop_trajectory

    drop = DropTest()
    ref = drop_trajectory(source.normal, drop)
    t = np.linspace(0.0, ref.t_end, drop.n_samples)
    dz_ref, v_ref = ref(t)
    dz, v = drop_trajectory(ground.normal, drop, t_end=ref.t_end)(t)
    own = drop_trajectory(ground.normal, drop)
    rms_v = float(np.sqrt(np.mean((v - v_ref) ** 2)))
    rms_dz = float(np.sqrt(np.mean((dz - dz_ref) ** 2)))
    law = ground.normal

    def rebound(traj):
        return None if traj.t_separation is None else float(traj(traj.t_separation)[1][0])

    return FitResult(
        K=law.K, eta=law.eta, nu=law.nu, rms_velocity=rms_v, rms_relative=rms_v / float(np.max(np.abs(v_ref))),
        rms_deformation=rms_dz, rms_deformation_relative=rms_dz / float(np.max(np.abs(dz_ref))),
        nfev=0, success=True, message="evaluated, not fitted: the gait's own ground law", drop=drop,
        window=ref.t_end, source_separates=ref.t_separation is not None, t_separation_source=ref.t_separation,
        t_separation_fit=own.t_separation, rebound_speed_source=rebound(ref), rebound_speed_fit=rebound(own),
        peak_penetration=float(np.max(dz_ref)), peak_force=float(np.max(source.normal(dz_ref, v_ref))),
        initial_guess=(law.K, law.eta, law.nu), source=source, ground=ground,
    )


def ground_figures(runs, out_dir) -> tuple[list[Path], str | None]:
    """Figs. 1 and 6 of the compliant grounds among the runs (:mod:`hzd_pin.plots_ground`).

    Fig. 1 (``force_deformation``): Silva's peat (the fit's source), each compliant ground,
    and the static Hertz reference.  Fig. 6 (``drop_fit``): the first exponential-law ground
    against Silva's drop.  Nothing when no run is on compliant ground.

    Returns
    -------
    (list of pathlib.Path, str or None)
        The files written and, when a figure is left out, why.
    """
    from .ground import load_ground
    from .plots_ground import plot_drop_fit, plot_force_deformation

    grounds = _compliant_grounds(runs)
    if not grounds:
        return [], "no run on compliant ground: Figs. 1 and 6 (force_deformation, drop_fit) not drawn"
    source = load_ground(SILVA_SOURCE)
    laws = [source] + [g for g in grounds if repr(g.to_dict()) != repr(source.to_dict())]
    paths = plot_force_deformation(laws, out_dir)
    exponential = [g for g in grounds if g.normal.model == "exponential"]
    if not exponential:
        return paths, "no exponential-law ground (eq. 2) among the inputs: Fig. 6 (drop_fit) not drawn"
    return paths + plot_drop_fit(_drop_comparison(source, exponential[0]), out_dir), None


# ------------------------------------------------------------------------- output
@dataclass(frozen=True)
class PlotResult:
    """Figures drawn by :func:`write_figures`: ``figures`` (stem -> Figure), ``paths`` (files
    written, PNG and PDF each), ``notes`` (figures left out, and why)."""

    figures: dict
    paths: list
    notes: list


def make_figures(runs) -> dict:
    """Every figure of :data:`FIGURES` for ``runs`` (stem -> matplotlib Figure)."""
    runs = list(runs)
    if not runs:
        raise ValueError("make_figures needs at least one run")
    return {stem: fn(runs) for stem, fn in FIGURES.items()}


def write_figures(runs, out_dir) -> PlotResult:
    """Draw every figure of ``runs`` and write each as PNG and PDF into ``out_dir``.

    Parameters
    ----------
    runs : sequence of Run
        One colour each, overlaid.
    out_dir : path-like
        An existing directory (it is not created: ``mkdir`` it first).

    Raises
    ------
    OutputError
        ``out_dir`` does not exist or is not a directory; nothing is written.
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise OutputError(f"cannot write figures into {out_dir}: not an existing directory (create it first)")
    figures = make_figures(runs)
    paths = []
    for stem, fig in figures.items():
        paths += save_figure(fig, out_dir, stem)
    ground_paths, note = ground_figures(runs, out_dir)
    return PlotResult(figures=figures, paths=paths + ground_paths, notes=[note] if note else [])
