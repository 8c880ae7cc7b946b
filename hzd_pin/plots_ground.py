"""Figures of the ground model: force-deformation (paper Fig. 1) and the drop fit (Fig. 6).

A leaf module: nothing in the library imports it at module level.  matplotlib is imported
inside the functions and used through the object-oriented API with the Agg canvas (no
pyplot, no global backend switch).  Every figure is written as PNG and PDF, atomically.
"""

from __future__ import annotations

from pathlib import Path

from .atomic import atomic_path
from .ground import CompliantGround
from .ground_fit import DropTest, FitResult, hertz_reference, simulate_drop

__all__ = ["plot_force_deformation", "plot_drop_fit", "FIGURE_FORMATS"]

FIGURE_FORMATS = ("png", "pdf")  # raster for quick looks, vector for papers
FIGURE_SIZE = (6.0, 4.2)  # inches, one journal column at readable font size
FIGURE_DPI = 150  # PNG resolution
M_TO_MM = 1e3  # deformation axes in mm
# Colours of the paper's figures: Silva red, exponential blue, Hertz light blue.
LAW_COLORS = {"silva": "tab:red", "exponential": "tab:blue", "hertz": "lightskyblue"}
LAW_EQUATIONS = {"silva": "eq. (1b)", "exponential": "eq. (2)", "hertz": "static"}


def new_figure(size=FIGURE_SIZE):
    """A matplotlib Figure on the Agg canvas (no pyplot state), constrained layout."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - matplotlib is a dependency
        raise ImportError("plotting needs matplotlib: pip install matplotlib") from exc
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, out_dir: Path, stem: str) -> list[Path]:
    """Write ``fig`` as ``out_dir/stem.{png,pdf}`` (FIGURE_FORMATS), each atomically; the
    directory must exist."""
    paths = []
    for fmt in FIGURE_FORMATS:
        path = out_dir / f"{stem}.{fmt}"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=fmt, dpi=FIGURE_DPI)
        paths.append(path)
    return paths


def _save(fig, out_dir, stem: str) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)  # ground fit --plot DIR creates its directory
    return save_figure(fig, out_dir, stem)


def plot_force_deformation(grounds, out_dir, drop: DropTest | None = None, hertz: bool = True) -> list[Path]:
    """Normal force over deformation along the drop test of each ground (paper Fig. 1).

    Parameters
    ----------
    grounds : sequence of CompliantGround
        E.g. ``[load_ground("peat_silva"), load_ground("peat")]``.
    out_dir : str or os.PathLike
        Directory of ``force_deformation.png`` / ``.pdf`` (created if needed).
    drop : DropTest, optional
        Drop settings, default ``DropTest()``.
    hertz : bool, optional
        Also draw the static Hertz law (``nu = 3/2``, same force as the first ground at
        its peak penetration, :func:`hzd_pin.ground_fit.hertz_reference`).

    Returns
    -------
    list of pathlib.Path
        The PNG and PDF written.
    """
    drop = DropTest() if drop is None else drop
    grounds = list(grounds)
    if not grounds or not all(isinstance(g, CompliantGround) for g in grounds):
        raise TypeError("plot_force_deformation needs a non-empty sequence of CompliantGround")
    fig = new_figure()
    ax = fig.add_subplot()
    for ground in grounds:
        law = ground.normal
        _, dz, _, fz = simulate_drop(law, drop)
        ax.plot(dz * M_TO_MM, fz, color=LAW_COLORS.get(law.model), lw=1.8,
                label=f"{ground.name}: {law.model} {LAW_EQUATIONS[law.model]}")
    if hertz:
        ref = hertz_reference(grounds[0], drop)
        _, dz, _, fz = simulate_drop(ref, drop)
        ax.plot(dz * M_TO_MM, fz, color=LAW_COLORS["hertz"], lw=1.8, ls="--",
                label=f"Hertz, static, nu = {ref.nu:g}")
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set_xlabel("deformation $\\delta_z$ (mm)")
    ax.set_ylabel("normal force $F_z$ (N)")
    ax.set_title(f"Drop test: {drop.mass:g} kg at {drop.touchdown_speed:g} m/s (cf. paper Fig. 1)")
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, out_dir, "force_deformation")


def plot_drop_fit(fit_result: FitResult, out_dir) -> list[Path]:
    """Velocity over deformation of the source and the fitted drop (paper Fig. 6).

    Parameters
    ----------
    fit_result : FitResult
        Output of :func:`hzd_pin.ground_fit.fit_exponential`.
    out_dir : str or os.PathLike
        Directory of ``drop_fit.png`` / ``.pdf`` (created if needed).

    Returns
    -------
    list of pathlib.Path
        The PNG and PDF written.
    """
    r = fit_result
    fig = new_figure()
    ax = fig.add_subplot()
    for ground, label in (
        (r.source, f"{r.source.name}: {r.source.normal.model} {LAW_EQUATIONS[r.source.normal.model]}"),
        (r.ground, f"{r.ground.name}: exponential eq. (2), K = {r.K:.4g}, eta = {r.eta:.4g} s/m, "
                   f"nu = {r.nu:.4g}"),
    ):
        _, dz, dz_dot, _ = simulate_drop(ground.normal, r.drop)  # each law's own contact phase
        ax.plot(dz * M_TO_MM, dz_dot, color=LAW_COLORS.get(ground.normal.model), lw=1.8, label=label)
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set_xlabel("deformation $\\delta_z$ (mm)")
    ax.set_ylabel("deformation rate $\\dot\\delta_z$ (m/s)")
    ax.set_title(f"Drop fit (cf. paper Fig. 6): RMS {r.rms_velocity:.2g} m/s = "
                 f"{100 * r.rms_relative:.2g} % of peak speed", fontsize="medium")
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    return _save(fig, out_dir, "drop_fit")
