"""Figures of a parameter study (:mod:`hzd_pin.study`): the paper's Figs. 9, 10, 12 and 13, and
the stiffness continuation.

:func:`study_figures` reads a study folder's point records and writes, as PNG and PDF:

* speed studies -- ``study_cot`` (CoT against speed, one line per ground / bound / stiffness:
  Fig. 10's companion and, with several bounds on rigid ground, Fig. 9), ``study_floquet``
  (max |Lambda| against speed, Fig. 10), ``study_step`` (step length and frequency, Fig. 13),
  ``study_energy`` (Fig. 12: CoT solid, ground dissipation dotted, actuator deceleration loss
  dashed, each per weight and step length as eq. 17);
* stiffness studies -- ``study_stiffness`` (CoT, step frequency, max |Lambda| against the
  stiffness factor, log axis, with the rigid-ground values of the same study as lines).

Failed points are left out of the lines and listed in the returned notes.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .plots_ground import new_figure, save_figure
from .robot import GRAVITY

__all__ = ["study_figures"]

GROUND_COLORS = {"rigid": "tab:gray", "compliant": "tab:blue"}
BOUND_STYLES = ("-", "--", "-.", ":")


def _bound(record) -> float:
    b = record.get("max_floquet")
    return math.inf if b in ("inf", None) else float(b)


def _label(record, with_bound: bool, with_stiffness: bool) -> str:
    parts = [record["ground"]]
    if with_stiffness and record["ground_kind"] == "compliant":
        parts.append(f"x{record['stiffness']:g} stiffness")
    if with_bound:
        b = _bound(record)
        parts.append("no bound" if math.isinf(b) else f"|Λ| ≤ {b:g}")
    return ", ".join(parts)


def _series(records, variable: str):
    """``{series key: (label, kind, rows sorted along variable)}`` of the converged points."""
    bounds = {_bound(r) for r in records}
    stiff = {r["stiffness"] for r in records if r["ground_kind"] == "compliant"}
    out: dict = {}
    for r in records:
        if r.get("status") != "converged":
            continue
        key = (r["ground"], _bound(r), r["stiffness"] if variable == "speed" else r["speed"])
        label = _label(r, len(bounds) > 1, len(stiff) > 1 and variable == "speed")
        if variable == "stiffness" and len({x["speed"] for x in records}) > 1:
            label += f", {r['speed']:g} m/s"
        out.setdefault(key, (label, r["ground_kind"], []))[2].append(r)
    for _, _, rows in out.values():
        rows.sort(key=lambda x: x[variable])
    return out


def _style(i_bound: int, kind: str):
    return {"color": GROUND_COLORS.get(kind, "k"), "linestyle": BOUND_STYLES[i_bound % len(BOUND_STYLES)],
            "marker": "o", "markersize": 3}


def _line_figure(series, variable, quantities, ylabels, title):
    fig = new_figure((6.0, 4.2) if len(quantities) == 1 else (9.5, 3.8))
    axes = fig.subplots(1, len(quantities), squeeze=False)[0]
    bounds = sorted({k[1] for k in series})
    for key, (label, kind, rows) in series.items():
        x = [r[variable] for r in rows]
        for ax, q in zip(axes, quantities):
            ax.plot(x, [q(r) for r in rows], label=label, **_style(bounds.index(key[1]), kind))
    for ax, ylabel in zip(axes, ylabels):
        ax.set_xlabel("speed (m/s)" if variable == "speed" else "stiffness factor on K and B")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if variable == "stiffness":
            ax.set_xscale("log")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return fig, axes


def _normalised(record, key: str, mass: float) -> float:
    return abs(record[key]) / (mass * GRAVITY * record["step_length_m"])


def study_figures(records, out_dir, mass: float) -> tuple[list[Path], list[str]]:
    """Write the figures of a study's point records into ``out_dir`` (must exist); ``mass``
    (kg) normalises the energy terms.  Returns ``(paths, notes)``."""
    out_dir = Path(out_dir)
    paths, notes = [], []
    failed = [r for r in records if r.get("status") != "converged"]
    notes += [f"{r['key']} failed: {str(r.get('reason', ''))[:160]}" for r in failed]
    speed_study = len({r["speed"] for r in records}) > 1
    stiffness_study = len({r["stiffness"] for r in records if r["ground_kind"] == "compliant"}) > 1
    if speed_study:
        series = _series(records, "speed")
        fig, _ = _line_figure(series, "speed", [lambda r: r["cost_of_transport"]], ["cost of transport"],
                              "Optimized cost of transport (Figs. 9, 12)")
        paths += save_figure(fig, out_dir, "study_cot")
        fig, axes = _line_figure(series, "speed", [lambda r: r["max_abs_floquet"]], ["max |Λ|"],
                                 "Largest Floquet multiplier (Fig. 10)")
        axes[0].axhline(1.0, color="k", linewidth=0.8)
        paths += save_figure(fig, out_dir, "study_floquet")
        fig, _ = _line_figure(series, "speed", [lambda r: r["step_length_m"], lambda r: r["step_frequency_hz"]],
                              ["step length (m)", "step frequency (Hz)"], "Step length and frequency (Fig. 13)")
        paths += save_figure(fig, out_dir, "study_step")
        paths += save_figure(_energy_figure(series, mass), out_dir, "study_energy")
    if stiffness_study:
        paths += save_figure(_stiffness_figure(records), out_dir, "study_stiffness")
    if not (speed_study or stiffness_study):
        notes.append("one speed and one stiffness: nothing to plot against")
    return paths, notes


def _energy_figure(series, mass):
    """Fig. 12: CoT (solid), ground dissipation (dotted: damping on compliant, impact on rigid
    ground) and actuator deceleration loss (dashed), per weight and step length."""
    fig = new_figure()
    ax = fig.subplots()
    for label, kind, rows in series.values():
        v = [r["speed"] for r in rows]
        color = GROUND_COLORS.get(kind, "k")
        ax.plot(v, [r["cost_of_transport"] for r in rows], "-", color=color, marker="o", markersize=3,
                label=f"{label}: CoT (positive actuator work)")
        ax.plot(v, [_normalised(r, "dissipated_J", mass) for r in rows], ":", color=color,
                label=f"{label}: {'impact' if kind == 'rigid' else 'ground damping'} loss")
        ax.plot(v, [_normalised(r, "negative_actuator_J", mass) for r in rows], "--", color=color,
                label=f"{label}: actuator deceleration loss")
    ax.set_xlabel("speed (m/s)")
    ax.set_ylabel("energy / (m g step length)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    fig.suptitle("CoT and normalised energy losses (Fig. 12); balance: solid = dotted + dashed", fontsize=10)
    return fig


def _stiffness_figure(records):
    fig = new_figure((11.0, 3.8))
    axes = fig.subplots(1, 3)
    quantities = (("cost_of_transport", "cost of transport"), ("step_frequency_hz", "step frequency (Hz)"),
                  ("max_abs_floquet", "max |Λ|"))
    compliant = [r for r in records if r["ground_kind"] == "compliant"]
    series = _series(compliant, "stiffness")
    for (label, _, rows), style in zip(series.values(), BOUND_STYLES * 10):
        k = [r["stiffness"] for r in rows]
        for ax, (key, _) in zip(axes, quantities):
            ax.plot(k, [r[key] for r in rows], linestyle=style, marker="o", markersize=3, color="tab:blue", label=label)
    rigid = [r for r in records if r["ground_kind"] == "rigid" and r.get("status") == "converged"]
    for r in rigid:
        for ax, (key, _) in zip(axes, quantities):
            ax.axhline(r[key], color="tab:gray", linewidth=1.0, linestyle="--",
                       label=f"rigid, {r['speed']:g} m/s" if ax is axes[0] else None)
    tried = sorted({r["stiffness"] for r in compliant})
    for ax, (_, ylabel) in zip(axes, quantities):
        ax.set_xscale("log")
        ax.set_xlabel("stiffness factor on K and B")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        failed = [r["stiffness"] for r in compliant if r.get("status") != "converged"]
        if failed:
            ax.plot(failed, np.full(len(failed), ax.get_ylim()[0]), "rx", label="failed")
        ax.set_xlim(min(tried) / 1.5, max(tried) * 1.5)
    axes[0].legend(fontsize=7)
    fig.suptitle("Stiffness continuation from peat toward rigid ground", fontsize=10)
    return fig
