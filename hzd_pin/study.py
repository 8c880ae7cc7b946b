"""Parameter studies: sweeps of optimized gaits with continuation (paper Sect. 6, Figs. 9-13).

Data flow::

    StudyParameters ──► points ──► chains ──► executor (process pool | Dask) ──► solve_point
          │                                                                        │
      study.toml                         gaits/<key>.json + points/<key>.json ◄────┘
                                                     │
                                           table.csv (+ table.parquet)

* A **point** is one optimization problem (eq. 24): a ground (optionally with its stiffness
  scaled, :func:`hzd_pin.ground.scale_stiffness`), a Floquet bound and a speed.
* A **series** is the points that differ only in the continuation variable (``speed`` for
  the speed sweeps, ``stiffness`` for the stiffness continuation); it is cut into contiguous
  **chains** of at most ``chain_length`` points.  A chain starts at its point nearest to a
  seed gait (warm start from the seed) and walks outward in two branches (up, then down),
  each point warm-started from its converged neighbour in the chain (continuation); with no
  converged neighbour it starts from the seed, and when that fails from a cold start.
* The client (this process) keeps every chain's state, submits each point once its warm start
  is done and a worker is free (a chain's first point alone, then one point at a time on each
  of its two branches, upward and downward from the first point: the downward one need not wait
  for the upward one; the longest path ahead first), and writes each result as it arrives --
  the gait file first, then the point record (atomically, so a record means its gait exists),
  then the table.  Workers only compute, so a Dask cluster needs no shared file system.
  Re-running the same study resumes: points with a record are skipped (failed ones too, with
  their reason; ``retry_failed`` re-runs them).  A killed run loses only the points in flight.

The chains depend on ``chain_length`` and the seeds, never on the number of workers: the
same study gives the same table on 1 or N workers, on the pool or on Dask.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import io
import json
import math
import os
import signal
import sys
import time
import traceback
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from .atomic import atomic_open, atomic_path
from .errors import HzdPinError

__all__ = ["StudyParameters", "Point", "Chain", "run_study", "solve_point", "study_points", "study_chains",
           "load_table", "polish_failed_checks", "dominated_points", "parse_speeds", "TABLE_COLUMNS", "STUDY_FILE",
           "bundled_seeds", "DaskExecutor", "StudyError"]

STUDY_FILE = "study.toml"
BUNDLED_SEEDS = "<bundled>"  # study.toml's seeds: the gaits shipped with hzd-pin, wherever it is installed
GROUND_DEFAULT_SCALE = "<ground default>"  # study.toml's objective_scale: optimization.OBJECTIVE_SCALE per ground kind
# the objective scale of a study.toml written without one: before session 21 the default was 1 on both grounds
PRE_DEFAULT_SCALE = 1.0
TABLE_COLUMNS = (
    "key", "ground", "ground_kind", "stiffness", "max_floquet", "speed", "status", "check_passed", "check_failures",
    "reason", "start",
    "cost_of_transport", "step_length_m", "step_frequency_hz", "t_ssp_s", "t_flight_s", "max_abs_floquet",
    "peak_normal_force_bw", "positive_actuator_J", "negative_actuator_J", "ground_damping_J", "impact_loss_J",
    "dissipated_J", "energy_residual_J", "iterations", "evaluations", "wall_time_s", "iterations_total",
    "wall_time_total_s", "gait_file",
)
CONTINUATION = ("speed", "stiffness")
DOMINANCE_RTOL = 1e-3  # a donor must beat a point's CoT by this fraction to trigger the dominance pass
# a failed warm start from a chain neighbour is retried once via the point halfway to it (solve_point):
# the usual step-size control of a continuation, cheaper than the fallbacks after it (session 19's
# sweep: peat 3.0 m/s warm from 2.9 infeasible, then the 2.0 m/s seed took 588 s to a CoT 36 % above
# the chain's).  Measured, session 20's stiffness continuation at 2 m/s: factor 4 warm from factor 2
# ended infeasible (4.6e-3, take-off invariance and h_Lambda), via factor 2.83 it converged (CoT
# 0.2016, passes check)
CONTINUATION_HALVING = True
MAX_POINTS = 2000  # a study larger than this is a typo in --speeds
THREAD_LIMITS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")  # one core per worker process


class StudyError(HzdPinError):
    """A study that cannot run as asked (bad parameters, another study in the folder)."""


# ------------------------------------------------------------------ parameters
def parse_speeds(text: str) -> tuple[float, ...]:
    """``"1.8:3.3:0.1"`` (start:stop:step, stop included) or ``"2.0,2.5"`` -> speeds, m/s."""
    if not isinstance(text, str):
        raise StudyError(f"speeds must be a string like '1.8:3.3:0.1' or '2.0,2.5', got {text!r}")
    try:
        if ":" in text:
            start, stop, step = (float(v) for v in text.split(":"))
            if not step > 0 or stop < start:
                raise ValueError
            n = math.floor((stop - start) / step + 1e-9) + 1
            if n > MAX_POINTS:
                raise StudyError(f"--speeds {text}: {n} speeds; at most {MAX_POINTS}")
            values = [round(start + k * step, 10) for k in range(n)]
        else:
            values = [float(v) for v in text.split(",")]  # an empty item ("2,,3") is a typo: refused
    except ValueError:
        raise StudyError(f"--speeds must be START:STOP:STEP (STEP > 0, STOP >= START) or a comma list, got {text!r}") \
            from None
    if not values:
        raise StudyError(f"--speeds {text!r} gives no speed")
    if len({round(v, 3) for v in values}) < len(values):  # the points' keys hold mm/s
        raise StudyError(f"--speeds {text!r} repeats a speed (to 0.001 m/s)")
    return tuple(values)


@dataclass(frozen=True)
class StudyParameters:
    """Everything that defines a study (kept in the output folder as ``study.toml``).

    grounds : ground names (``hzd-pin ground show``) or TOML files; ``"rigid"`` is rigid ground
    speeds : m/s
    max_floquet : bounds on max |Lambda| (eq. 23), one series each; ``inf``: unconstrained
    stiffness : factors on the compliant laws' K and B (1: the ground as given); rigid
        grounds ignore them
    continuation : the variable a chain walks along, ``"speed"`` or ``"stiffness"``
    chain_length : points per chain (the unit of parallel work)
    seeds : folder of gait files to start chains from (default: the bundled ``gaits/``); ``""``: none
    cold_fallback : when a point's warm starts fail, try a cold start (rigid first, ~10 min on peat)
    objective_scale : SLSQP's C (``OptimizationOptions.objective_scale``); None: the ground kind's
        default (10 rigid, 1 compliant).  A ``study.toml`` without it was written before that
        default, with 1 on both grounds, and resumes only with ``objective_scale=1``
    """

    grounds: tuple = ("rigid", "peat")
    speeds: tuple = (2.0,)
    max_floquet: tuple = (1.0,)
    stiffness: tuple = (1.0,)
    continuation: str = "speed"
    chain_length: int = 16
    urdf: str = ""
    seeds: str | None = None
    cold_fallback: bool = True
    method: str = "SLSQP"
    max_iterations: int = 60
    swing_clearance: float = 0.02
    min_flight_time: float = 0.0
    objective_scale: float | None = None

    def __post_init__(self):
        from .ground import is_number
        from .optimization import METHODS

        for name in ("grounds", "speeds", "max_floquet", "stiffness"):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
                one = not hasattr(value, "__iter__") or name == "grounds"  # a value that could be the only one
                raise StudyError(f"{name} must be a sequence (e.g. a tuple), got {value!r}"
                                 + (f"; one: ({value!r},)" if one else ""))
            object.__setattr__(self, name, tuple(value))
        if not all(isinstance(g, str) for g in self.grounds):
            raise StudyError(f"grounds must be names or TOML paths (strings), got {list(self.grounds)}")
        for name in ("speeds", "max_floquet", "stiffness"):
            if not all(is_number(v) for v in getattr(self, name)):
                raise StudyError(f"{name} must be numbers, got {list(getattr(self, name))}")
        object.__setattr__(self, "max_floquet", tuple(float(b) for b in self.max_floquet))
        if not self.grounds:
            raise StudyError("a study needs at least one ground")
        if not self.speeds or not all(0.3 <= v <= 6.0 for v in self.speeds):
            raise StudyError(f"speeds must be in [0.3, 6] m/s, got {list(self.speeds)}")
        if not self.max_floquet or not all(b > 0 for b in self.max_floquet):
            raise StudyError(f"max_floquet bounds must be > 0 (inf: none), got {list(self.max_floquet)}")
        if not self.stiffness or not all(0 < k < 1e6 for k in self.stiffness):
            raise StudyError(f"stiffness factors must be in (0, 1e6), got {list(self.stiffness)}")
        if self.continuation not in CONTINUATION:
            raise StudyError(f"continuation must be one of {', '.join(CONTINUATION)}, got {self.continuation!r}")
        if not 1 <= self.chain_length <= MAX_POINTS:
            raise StudyError(f"chain_length must be in [1, {MAX_POINTS}], got {self.chain_length}")
        if self.method not in METHODS:
            raise StudyError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if not 1 <= self.max_iterations <= 10000:
            raise StudyError(f"max_iterations must be in [1, 10000], got {self.max_iterations}")
        if not 0.0 <= self.swing_clearance <= 0.2:
            raise StudyError(f"swing_clearance must be in [0, 0.2] m, got {self.swing_clearance}")
        if not 0.0 <= self.min_flight_time <= 0.5:
            raise StudyError(f"min_flight_time must be in [0, 0.5] s, got {self.min_flight_time}")
        if self.objective_scale is not None and not (is_number(self.objective_scale)
                                                     and 1e-3 <= self.objective_scale <= 1e4):
            raise StudyError(f"objective_scale must be in [1e-3, 1e4] (None: the ground's default), "
                             f"got {self.objective_scale!r}")

    # a TOML document has no null and no tuple: BUNDLED_SEEDS for the bundled seeds (not their
    # path, which moves with the checkout), "" for no seeds folder, GROUND_DEFAULT_SCALE for the
    # ground kinds' objective scales, lists for tuples
    def to_dict(self) -> dict:
        d = asdict(self)
        d["seeds"] = BUNDLED_SEEDS if self.seeds is None else self.seeds
        d["objective_scale"] = GROUND_DEFAULT_SCALE if self.objective_scale is None else self.objective_scale
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict) -> StudyParameters:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise StudyError(f"unknown study parameters: {', '.join(unknown)}")
        d = dict(d)
        if d.get("seeds") == BUNDLED_SEEDS:
            d["seeds"] = None
        if d.get("objective_scale") == GROUND_DEFAULT_SCALE:
            d["objective_scale"] = None
        return cls(**d)


def bundled_seeds() -> Path:
    """The reference gaits shipped with the repository (``gaits/``)."""
    return Path(__file__).resolve().parent.parent / "gaits"


@dataclass(frozen=True)
class Point:
    """One optimization problem of a study."""

    ground: str  # a name or TOML file, as in StudyParameters.grounds
    ground_name: str  # the loaded ground's name (file names, table)
    kind: str  # "rigid" | "compliant"
    max_floquet: float  # inf: unconstrained
    speed: float
    stiffness: float  # 1 on rigid ground

    @property
    def key(self) -> str:
        bound = "free" if math.isinf(self.max_floquet) else f"{self.max_floquet:g}"
        stiff = "" if self.kind == "rigid" else f"_k{self.stiffness:g}"
        return f"{self.ground_name}{stiff}_L{bound}_v{self.speed:.3f}"

    def value(self, variable: str) -> float:
        return self.speed if variable == "speed" else self.stiffness


@dataclass(frozen=True)
class Chain:
    """Points walked in ``order`` (indices into ``points``): from ``order[0]`` outward."""

    points: tuple
    order: tuple
    # for each position in order, the position in order of its warm-start neighbour (-1: the seed)
    parent: tuple
    variable: str  # the continuation variable the chain walks along (Point.value)


def _ground_of(spec: str, stiffness: float = 1.0):
    from .ground import load_ground, scale_stiffness

    ground = load_ground(spec)
    if ground.kind == "compliant" and stiffness != 1.0:
        ground = scale_stiffness(ground, stiffness)
    return ground


def study_points(params: StudyParameters) -> list[Point]:
    """Every point of the study, series by series."""
    points = []
    for spec in params.grounds:
        base = _ground_of(spec)
        factors = (1.0,) if base.kind == "rigid" else params.stiffness
        for bound in params.max_floquet:
            for k in factors:
                for v in params.speeds:
                    points.append(Point(spec, base.name, base.kind, bound, float(v), float(k)))
    keys = [p.key for p in points]
    if len(set(keys)) != len(keys):
        raise StudyError("the study has repeated points (a speed, bound or stiffness given twice)")
    if len(points) > MAX_POINTS:
        raise StudyError(f"the study has {len(points)} points; at most {MAX_POINTS}")
    return points


def _seed_value(params: StudyParameters, seeds: list, block) -> float:
    """Where along the continuation variable a chain of the points ``block`` starts: at the
    speed of the seed nearest to the block (of its ground kind and bound, :func:`_nearest_seed`),
    so that a chain inside a range of seeds starts from the one it covers."""
    if params.continuation == "stiffness":
        return 1.0  # the seeds are gaits on the ground as given
    nearest = [(_seed_distance(seed, p), seed[1]["speed"])
               for p in block for seed in seeds if seed[1]["kind"] == p.kind]
    return min(nearest)[1] if nearest else block[0].speed


def study_chains(params: StudyParameters, seeds: list | None = None) -> list[Chain]:
    """The chains of the study: each series (points equal but for the continuation variable),
    sorted along it and cut into contiguous blocks of ``chain_length``; a block is walked
    from its point nearest to the seed value, first upward, then downward from the start."""
    seeds = _read_seeds(params) if seeds is None else seeds
    var = params.continuation
    series: dict = {}
    for p in study_points(params):
        other = (p.ground, p.max_floquet, p.stiffness if var == "speed" else p.speed)
        series.setdefault(other, []).append(p)
    chains = []
    for members in series.values():
        members.sort(key=lambda p: p.value(var))
        scale = math.log if var == "stiffness" else (lambda v: v)
        for start in range(0, len(members), params.chain_length):
            block = tuple(members[start:start + params.chain_length])
            target = _seed_value(params, seeds, block)
            first = min(range(len(block)), key=lambda i: abs(scale(block[i].value(var)) - scale(target)))
            order = [first, *range(first + 1, len(block)), *range(first - 1, -1, -1)]
            parent = [-1] + [k - 1 for k in range(1, len(block) - first)] + \
                     [0 if j == 0 else len(block) - first + j - 1 for j in range(first)]
            chains.append(Chain(block, tuple(order), tuple(parent), var))
    return chains


# ----------------------------------------------------------------------- seeds
def _read_seeds(params: StudyParameters) -> list:
    """``[(path, summary)]`` of the seed folder's gait files (unreadable files are skipped)."""
    from .gait import load_gait

    bundled = params.seeds in (None, BUNDLED_SEEDS)
    folder = bundled_seeds() if bundled else (Path(params.seeds) if params.seeds else None)
    if params.seeds and not bundled and not folder.is_dir():
        # (checked here, in the client: Dask workers never read the seeds)
        raise StudyError(f"--seeds {params.seeds}: no such folder (give a folder of gait files, or '' for none)")
    if folder is None or not folder.is_dir():
        return []
    out = []
    for path in sorted(folder.glob("*.json")):
        try:
            gait = load_gait(path)
        except HzdPinError:
            continue
        bound = gait.solver.get("max_floquet")
        out.append((str(path), {"kind": gait.ground.get("kind"), "speed": gait.speed,
                                "max_floquet": math.inf if bound is None else float(bound)}))
    return out


def _seed_distance(seed, point: Point) -> tuple:
    """``(bound gap, speed gap)`` of a seed from a point, compared in that order."""
    b = seed[1]["max_floquet"]
    gap = 0.0 if b == point.max_floquet else (1.0 if math.isinf(b) or math.isinf(point.max_floquet)
                                              else abs(b - point.max_floquet))
    return (gap, abs(seed[1]["speed"] - point.speed))


def _nearest_seed(seeds: list, point: Point):
    """The seed of the same ground kind closest in (bound, speed), or None."""
    same = [s for s in seeds if s[1]["kind"] == point.kind]
    return min(same, key=lambda seed: _seed_distance(seed, point)) if same else None


# ------------------------------------------------------------------- one point
def _options(params: StudyParameters, point: Point):
    from .optimization import OptimizationOptions

    return OptimizationOptions(method=params.method, max_iterations=params.max_iterations,
                               max_floquet=None if math.isinf(point.max_floquet) else point.max_floquet,
                               swing_clearance=params.swing_clearance, min_flight_time=params.min_flight_time,
                               objective_scale=params.objective_scale)


def _summary(gait, mass: float) -> dict:
    """The table's figures of one gait (the energy terms from its ``energy`` record)."""
    from .robot import GRAVITY

    energy = gait.extra.get("energy", {})
    force = np.asarray(gait.trajectory.force)
    return {
        "cost_of_transport": gait.cost_of_transport, "step_length_m": gait.step_length,
        "step_frequency_hz": 1.0 / (gait.t_ssp + gait.t_flight), "t_ssp_s": gait.t_ssp, "t_flight_s": gait.t_flight,
        "max_abs_floquet": gait.floquet["max_abs"], "peak_normal_force_bw": float(force[:, 1].max()) / (mass * GRAVITY),
        **{name: energy.get(key) for name, key in (
            ("positive_actuator_J", "positive_actuator_J"), ("negative_actuator_J", "negative_actuator_J"),
            ("ground_damping_J", "ground_damping_J"), ("impact_loss_J", "impact_loss_J"),
            ("dissipated_J", "dissipated_J"), ("energy_residual_J", "residual_J"))},
        # iterations / wall_time_s: the last optimizer stage; *_total: the whole pipeline (gait files
        # from before session 7 have no totals: empty cells)
        **{key: gait.solver.get(key) for key in ("iterations", "evaluations", "wall_time_s", "iterations_total",
                                                  "wall_time_total_s")},
    }


def _halfway(params: StudyParameters, point: Point, neighbour_value: float) -> Point:
    """The point halfway along the continuation variable from a neighbour's value to ``point``'s
    (the geometric mean for stiffness factors, which chains space on a log scale)."""
    var, value = params.continuation, point.value(params.continuation)
    middle = math.sqrt(neighbour_value * value) if var == "stiffness" else 0.5 * (neighbour_value + value)
    return replace(point, **{var: float(middle)})


def solve_point(params_dict: dict, point_dict: dict, starts: list, jacobian_workers: int = 1) -> dict:
    """Optimize one point; the worker's task (plain dicts in and out, so any executor ships it).

    ``starts`` are the warm starts to try in order, each ``(label, gait dict)`` or, for a
    neighbour along the continuation, ``(label, gait dict, its value of the continuation
    variable)``: when that one fails, the continuation step is halved once -- the point halfway
    from the neighbour is optimized from it, and the point from that gait -- before the next
    start (CONTINUATION_HALVING); then, with ``cold_fallback``, a cold start.
    ``jacobian_workers``: processes sharing each Jacobian (OptimizationOptions; the result does
    not depend on it).  Returns the point record with the gait (as a dict) under ``"gait"`` when
    converged; a failure is a record with its reason, never an exception.
    """
    from .gait import gait_from_dict, gait_to_dict
    from .robot import FiveLinkRobot

    for name in THREAD_LIMITS:
        os.environ.setdefault(name, "1")
    params, point = StudyParameters.from_dict(params_dict), Point(**point_dict)
    t0 = time.perf_counter()
    record = {"key": point.key, "status": "failed", "reason": "", "start": ""}
    reasons = []
    try:
        robot = FiveLinkRobot(params.urdf or None)
        attempts = list(starts) + ([("cold", None)] if params.cold_fallback else [])
        for label, init, *neighbour in attempts:
            try:
                init = None if init is None else gait_from_dict(init, source=label)
            except (ValueError, HzdPinError) as exc:  # a start that is no gait: the next one
                reasons.append(f"{label}: {exc}")
                continue
            gait = _optimized(robot, params, point, jacobian_workers, label, init, reasons)
            if gait is None and neighbour and CONTINUATION_HALVING:
                middle = _halfway(params, point, float(neighbour[0]))
                halfway = _optimized(robot, params, middle, jacobian_workers, f"{label} to halfway {middle.key}",
                                     init, reasons)
                label = f"{label} via {middle.key}"
                if halfway is not None:
                    gait = _optimized(robot, params, point, jacobian_workers, label, halfway, reasons)
            if gait is None:
                continue
            # checked, and polished once more where the file fails check (as hzd-pin optimize does)
            gait, check = _checked(replace(gait, solver={**gait.solver, "study_start": label}), polish=True)
            record.update(status="converged", start=label, **_summary(gait, robot.mass), gait=gait_to_dict(gait),
                          **check)
            break
    except Exception as exc:  # noqa: BLE001 - a point's failure is data, not a crash of the study
        reasons.append(f"{type(exc).__name__}: {exc} ({traceback.format_exc(limit=-1).strip().splitlines()[-1]})")
    record["reason"] = "; ".join(reasons)[:2000]
    record["point_wall_time_s"] = time.perf_counter() - t0
    record["jacobian_workers"] = int(jacobian_workers)
    return record


def _optimized(robot, params: StudyParameters, point: Point, jacobian_workers: int, label: str, init, reasons: list):
    """The converged gait of ``point`` from the warm start ``init`` (a Gait; None: cold), or None
    with the reason appended to ``reasons``."""
    from .optimization import gait_from_solution, solve

    try:
        options = replace(_options(params, point), jacobian_workers=max(1, int(jacobian_workers)))
        problem, result = solve(robot, _ground_of(point.ground, point.stiffness), point.speed, options, init=init)
        if not result.success:
            worst = ", ".join(f"{n} ({v:.1e})" for n, v in result.worst_constraints[:2])
            reasons.append(f"{label}: infeasible (max violation {result.max_violation:.1e}: {worst})")
            return None
        # the event-located step of the gait file can fail where the fixed-duration shooting
        # segments did not (measured: the phase variable leaving its range): this start failed
        return gait_from_solution(problem, result.x, result)[0]
    except (ValueError, ArithmeticError, np.linalg.LinAlgError, HzdPinError) as exc:
        reasons.append(f"{label}: {exc}")
        return None


def _checked(gait, polish: bool) -> tuple:
    """``(gait, {"check_passed": bool, "check_failures": "..."})``: ``hzd-pin check`` of a gait for
    its point record (the optimizer converging is not the file passing: a point on its Floquet
    bound can fail the re-simulation).  ``polish``: a failing gait is made once more from its own
    point and returned instead if that one passes (:func:`hzd_pin.check.checked_gait`)."""
    from .check import check_loaded_gait, checked_gait

    try:
        gait, report = checked_gait(gait) if polish else (gait, check_loaded_gait(gait))
    except (ValueError, ArithmeticError, np.linalg.LinAlgError, HzdPinError) as exc:
        return gait, {"check_passed": False, "check_failures": f"check could not run: {exc}"}
    return gait, {"check_passed": bool(report["passed"]), "check_failures": "; ".join(report["failures"])[:2000]}


def _check_finished(out: Path, records: dict, progress: bool) -> None:
    """Run ``hzd-pin check`` on converged points recorded without it (studies from before the
    ``check_passed`` column); the records gain the two fields, nothing is recomputed."""
    from tqdm import tqdm

    from .gait import load_gait

    missing = [r for r in records.values() if r.get("status") == "converged" and "check_passed" not in r]
    for record in tqdm(missing, desc="hzd-pin sweep: checking finished gaits", unit="gait", disable=not progress,
                       file=sys.stderr, dynamic_ncols=True):
        try:
            result = _checked(load_gait(out / record["gait_file"]), polish=False)[1]
        except (OSError, KeyError, HzdPinError) as exc:
            result = {"check_passed": False, "check_failures": f"gait file unreadable: {exc}"}
        record.update(result)
        _write_record(out, record)


def _write_record(out: Path, record: dict) -> None:
    with atomic_open(out / "points" / f"{record['key']}.json") as fh:
        json.dump(record, fh, indent=1, sort_keys=True)
        fh.write("\n")


def polish_failed_checks(out, progress: bool = True) -> list[dict]:
    """Make the gait files of converged points that fail ``hzd-pin check`` again from their own
    optimized point (:func:`hzd_pin.check.polish_gait`); a polished file replaces the old one
    only if it passes.  The records get the new figures and ``polished: true``; nothing is
    re-optimized.  Returns ``[{"key", "before", "after", "cot_before", "cot_after"}]``."""
    from tqdm import tqdm

    from .check import polish_gait
    from .gait import load_gait, save_gait

    out = Path(out)
    records = {r["key"]: r for r in load_table(out)}
    _check_finished(out, records, progress)
    failing = [r for r in records.values() if r.get("status") == "converged" and not r.get("check_passed")]
    changes = []
    for record in tqdm(failing, desc="hzd-pin: polishing gaits that fail check", unit="gait", disable=not progress,
                       file=sys.stderr, dynamic_ncols=True):
        path = out / record["gait_file"]
        try:
            old = load_gait(path)
            gait = polish_gait(old)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, HzdPinError) as exc:
            changes.append({"key": record["key"], "before": record.get("check_failures"), "after": f"polish: {exc}",
                            "cot_before": record.get("cost_of_transport"), "cot_after": None})
            continue
        check = _checked(gait, polish=False)[1]
        changes.append({"key": record["key"], "before": record.get("check_failures"),
                        "after": check["check_failures"] if not check["check_passed"] else "passes",
                        "cot_before": old.cost_of_transport, "cot_after": gait.cost_of_transport})
        if check["check_passed"]:
            save_gait(gait, path)
            record.update(_summary(gait, _mass_of(gait)), polished=True, **check)
            _write_record(out, record)
    _write_table(out, list(records.values()), list(records))  # load_table's order
    return changes


def _mass_of(gait) -> float:
    """The robot mass of a gait file (the sum of its links' masses)."""
    from .gait import resolve_urdf_path
    from .robot import FiveLinkRobot

    return FiveLinkRobot(resolve_urdf_path(gait)).mass


# ---------------------------------------------------------------- the client
def _study_file_check(params: StudyParameters, out: Path) -> None:
    """Write ``study.toml``, or make sure the one there is this study (resume)."""
    from .ground import toml_text

    path = out / STUDY_FILE
    mine = params.to_dict()
    if path.exists():
        import tomllib

        try:
            theirs = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise StudyError(f"{path}: not a readable study file ({exc})") from None
        if theirs.get("seeds") == str(bundled_seeds()):
            theirs["seeds"] = BUNDLED_SEEDS  # a folder written before BUNDLED_SEEDS, by this checkout
        theirs.setdefault("objective_scale", PRE_DEFAULT_SCALE)  # a folder written before the per-ground default
        differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        if differ:
            raise StudyError(f"{out} holds another study ({STUDY_FILE} differs in {', '.join(differ)}); "
                             "use another --out or the same parameters to resume")
        return
    with atomic_open(path) as fh:
        fh.write(toml_text(mine, "hzd-pin study parameters (hzd_pin.study.StudyParameters); re-run the same "
                                 "command to resume"))


def load_table(out) -> list[dict]:
    """The point records of a study folder (``points/*.json``), in study order where known."""
    folder = Path(out) / "points"
    records = []
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            records.append(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError):
            continue  # not a record of ours (a record is written atomically: never partial)
    return records


def _row(record: dict) -> list:
    def cell(value):
        if value is None:
            return ""
        if isinstance(value, float):
            return repr(value)
        return str(value)

    return [cell(record.get(c)) for c in TABLE_COLUMNS]


def _write_table(out: Path, records: list[dict], order: list[str]) -> list[Path]:
    """``table.csv`` (and ``table.parquet`` with pyarrow) from the records, in study order."""
    rank = {key: i for i, key in enumerate(order)}
    records = sorted(records, key=lambda r: rank.get(r["key"], len(rank)))
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(TABLE_COLUMNS)
    for record in records:
        writer.writerow(_row(record))
    written = [out / "table.csv"]
    with atomic_open(written[0]) as fh:
        fh.write(buffer.getvalue())
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    columns = {c: [r.get(c) for r in records] for c in TABLE_COLUMNS}
    with atomic_path(out / "table.parquet") as tmp:
        pq.write_table(pa.table(columns), tmp)
    written.append(out / "table.parquet")
    return written


def _save_result(out: Path, point: Point, record: dict) -> dict:
    """The gait file first, then the record (both atomic): a record means its gait is there."""
    from .gait import gait_from_dict, save_gait

    record = {**record, "ground": point.ground_name, "ground_kind": point.kind, "stiffness": point.stiffness,
              "max_floquet": point.max_floquet, "speed": point.speed}
    gait = record.pop("gait", None)
    if gait is not None:
        name = f"gaits/{point.key}.json"
        save_gait(gait_from_dict(gait, source=point.key), out / name)
        record["gait_file"] = name
    if math.isinf(record["max_floquet"]):
        record["max_floquet"] = "inf"  # JSON has no infinity
    with atomic_open(out / "points" / f"{point.key}.json") as fh:
        json.dump(record, fh, indent=1, sort_keys=True)
        fh.write("\n")
    return record


def _to_compute(record: dict | None, retry_failed: bool) -> bool:
    """A point with this record (None: none yet) is computed by this run."""
    return record is None or (retry_failed and record.get("status") != "converged")


class _ChainWalk:
    """The state of one chain in this run: which points are done, in flight or next, and where each
    warm-starts from.  A chain is walked from its first point in two branches (upward, then downward
    from the first point, :func:`study_chains`); once the first point is done the branches depend on
    nothing but themselves, so both may be in flight at once, each one point at a time in its order."""

    def __init__(self, chain: Chain, seed, done: dict, out: Path, retry_failed: bool = False):
        self.chain, self.seed, self.done, self.out, self.retry_failed = chain, seed, done, out, retry_failed
        self.computed, self.flying = set(), set()  # positions (in chain.order) finished by / in flight in this run
        # the branches: positions in walk order, each starting at a child of the first point
        self.branches = []
        for position in range(1, len(chain.order)):
            if chain.parent[position] == 0:
                self.branches.append([])
            self.branches[-1].append(position)

    def _point(self, position: int) -> Point:
        return self.chain.points[self.chain.order[position]]

    def _gait_of(self, point: Point):
        record = self.done.get(point.key)
        if not record or record.get("status") != "converged":
            return None
        return json.loads((self.out / record["gait_file"]).read_text(encoding="utf-8"))

    def _open(self, position: int) -> bool:
        """The point at ``position`` is still to be computed by this run (it may be in flight)."""
        return position not in self.computed and _to_compute(self.done.get(self._point(position).key),
                                                             self.retry_failed)

    def ready(self) -> list:
        """``[(open points on its path ahead, position)]`` of the points that can start now: the
        first point (its path: itself and its longer branch), or once it is done the next open
        point of each branch with none in flight (the branch's open points)."""
        lefts = [[position for position in branch if self._open(position)] for branch in self.branches]
        if self._open(0):  # its path ahead: itself, then its longer branch
            return [] if 0 in self.flying else [(1 + max(map(len, lefts), default=0), 0)]
        return [(len(left), left[0]) for left in lefts if left and left[0] not in self.flying]

    def take(self, position: int):
        """``(point, starts)`` of a ready point, now in flight."""
        self.flying.add(position)
        return self._point(position), self._starts(position)

    def _starts(self, position: int) -> list:
        """Warm starts of the point at ``position``: its nearest converged point back along the walk,
        then the seed."""
        starts, parent = [], self.chain.parent[position]
        while parent >= 0:
            neighbour = self._point(parent)
            gait = self._gait_of(neighbour)
            if gait is not None:
                starts.append((f"warm from {neighbour.key}", gait, neighbour.value(self.chain.variable)))
                break
            parent = self.chain.parent[parent]
        if self.seed is not None:
            from .gait import gait_to_dict, load_gait

            starts.append((f"seed {Path(self.seed[0]).name}", gait_to_dict(load_gait(self.seed[0]))))
        return starts

    def finished(self, position: int, record: dict) -> None:
        self.done[record["key"]] = record
        self.computed.add(position)
        self.flying.discard(position)


def dominated_points(records) -> list[tuple[str, str]]:
    """``[(key, donor key)]``: converged points for which the study holds a better gait that is
    feasible for them -- the same ground, stiffness and speed under a *tighter* Floquet bound
    (every constraint the same, max|Lambda| below the smaller bound) with a lower CoT.  A local
    optimizer walking one bound's chain can settle on a worse family than its neighbour series
    (measured: rigid 2.7-3.3 m/s, |Lambda| <= 1.0 above the <= 0.9 optimum); the donor with the
    lowest CoT is named."""
    def bound(r):
        return math.inf if r["max_floquet"] == "inf" else float(r["max_floquet"])

    converged = [r for r in records if r.get("status") == "converged"]
    out = []
    for r in converged:
        donors = [d for d in converged
                  if (d["ground"], d["stiffness"], d["speed"]) == (r["ground"], r["stiffness"], r["speed"])
                  and bound(d) < bound(r) and d["max_abs_floquet"] <= bound(r)
                  and d["cost_of_transport"] < r["cost_of_transport"] * (1.0 - DOMINANCE_RTOL)]
        if donors:
            out.append((r["key"], min(donors, key=lambda d: d["cost_of_transport"])["key"]))
    return out


def _split_lost(executor, active: dict, finished) -> tuple[list, list]:
    """``(finished normally, lost)`` futures: after a worker death on the study's own pool (a future
    ended with BrokenProcessPool) every future in flight ends with it, so all are waited for and
    those that did not finish normally are lost."""
    broken = hasattr(executor, "renew") and any(isinstance(f.exception(), BrokenProcessPool) for f in finished)
    if not broken:
        return list(finished), []
    cf.wait(list(active))
    lost = [f for f in active if isinstance(f.exception(), BrokenProcessPool)]
    return [f for f in active if f not in lost], lost


def _submit_or_hold(executor, submit, entry, active: dict, held: list) -> None:
    """``active[submit()] = (entry, start time)``; when the study's own pool refuses the submit
    because a worker died since the last wait (BrokenProcessPool), ``entry`` is held to run again
    alone, and the pool is renewed here if nothing in flight is left to report the death."""
    try:
        future = submit()
    except BrokenProcessPool:
        if not hasattr(executor, "renew"):
            raise
        held.append(entry)
        if not active:
            executor.renew()
        return
    active[future] = (entry, time.perf_counter())


def _settle_lost(executor, active: dict, lost, held: list, key_of, record_death) -> None:
    """The futures ``lost`` with a broken pool (:func:`_split_lost`), taken out of ``active``: the
    pool is renewed; one alone in flight is its worker's death, ``record_death(entry, how,
    seconds)``; several are held to run again one at a time.  A worker that exited by an error of
    its own (it would kill every point alike) is a :class:`StudyError` instead."""
    entries = [active.pop(future) for future in lost]
    how, by_signal = executor.renew()
    if not by_signal:
        raise StudyError(f"a worker process exited ({how}) while computing "
                         f"{', '.join(key_of(entry) for entry, _ in entries)}; the finished points are kept: "
                         "re-run the same command to resume (from a Python script: the workers import the "
                         "script again, so run_study must be called under if __name__ == \"__main__\":)")
    if len(entries) == 1:
        (entry, started), = entries
        record_death(entry, how, time.perf_counter() - started)
    else:
        held.extend(entry for entry, _ in entries)


def _dominance_pass(params: StudyParameters, out: Path, points, executor, bar_progress: bool, order) -> None:
    """Re-optimize each dominated point warm from its donor; the new gait replaces the old one
    only if it converged, passes check and has the lower CoT (else the record notes the try)."""
    from tqdm import tqdm

    by_key = {p.key: p for p in points}
    records = {r["key"]: r for r in load_table(out)}
    pairs = [(k, d) for k, d in dominated_points(records.values())
             if k in by_key and not {"dominance_try", "replaced_cost_of_transport"} & set(records[k])]  # tried once
    active, alone = {}, []  # alone: pairs lost with a broken pool, run again one at a time

    def submit(pair):
        key, donor = pair
        gait = json.loads((out / records[donor]["gait_file"]).read_text(encoding="utf-8"))
        _submit_or_hold(executor, lambda: executor.submit(solve_point, asdict(params), asdict(by_key[key]),
                                                          [(f"dominance from {donor}", gait)]), pair, active, alone)

    def settle(key, new):
        old = records[key]
        better = (new.get("status") == "converged" and new.get("check_passed")
                  and new["cost_of_transport"] < old["cost_of_transport"])
        if better:
            record = _save_result(out, by_key[key], {**new, "replaced_cost_of_transport": old["cost_of_transport"]})
        else:
            record = {**old, "dominance_try": (f"from {new.get('start') or 'donor'}: "
                                               f"{new.get('status')}, CoT {new.get('cost_of_transport')}, "
                                               f"{new.get('reason', '')}")[:500]}
            _write_record(out, record)
        records[key] = record
        bar.update(1)

    def record_death(pair, how, seconds):
        settle(pair[0], _died_record(by_key[pair[0]], how, 1, seconds))

    bar = tqdm(total=len(pairs), desc="hzd-pin sweep: dominance pass", unit="point", disable=not bar_progress,
               file=sys.stderr, dynamic_ncols=True)
    try:
        for pair in pairs:
            submit(pair)
        while True:
            while alone and not active:  # (a renewed pool has no process yet: it cannot be broken)
                submit(alone.pop(0))
            if not active:
                break
            finished, _ = cf.wait(list(active), return_when=cf.FIRST_COMPLETED)
            done, lost = _split_lost(executor, active, finished)
            for future in done:
                (key, _), _ = active.pop(future)
                settle(key, _result(future, key))
            if lost:
                _settle_lost(executor, active, lost, alone, lambda pair: pair[0], record_death)
    finally:
        bar.close()
    _write_table(out, list(records.values()), order)


def run_study(params: StudyParameters, out, workers: int = 1, executor: cf.Executor | None = None,
              progress: bool = True, retry_failed: bool = False, dominance: bool = False) -> list[dict]:
    """Run (or resume) a study into the folder ``out``; returns the point records.

    ``executor``: any ``concurrent.futures.Executor`` (e.g. ``dask.distributed.Client(...).
    get_executor()``); default a local process pool of ``workers`` single-threaded processes.
    Every finished point is on disk before the next is submitted; the table is rewritten after
    each.  Ctrl-C stops the run keeping the finished points.
    """
    from tqdm import tqdm

    out = Path(out)
    if not out.parent.is_dir():
        raise StudyError(f"cannot write {out}: directory {out.parent} does not exist")
    seeds = _read_seeds(params)
    points = study_points(params)
    chains = study_chains(params, seeds)
    out.mkdir(exist_ok=True)
    (out / "points").mkdir(exist_ok=True)
    (out / "gaits").mkdir(exist_ok=True)
    _study_file_check(params, out)
    done = {r["key"]: r for r in load_table(out)}
    _check_finished(out, done, progress)
    order = [p.key for p in points]
    walks = [_ChainWalk(c, _nearest_seed(seeds, c.points[c.order[0]]), done, out, retry_failed) for c in chains]
    params_dict = asdict(params)
    finished = sum(not _to_compute(done.get(k), retry_failed) for k in order)
    bar = tqdm(total=len(points), initial=finished, desc="hzd-pin sweep", unit="point", disable=not progress,
               file=sys.stderr, dynamic_ncols=True)
    # always worker processes, also for 1 worker: in this process BLAS may run multi-threaded, which
    # changes the rounding and so the optimizer's path (measured: 1e-3 differences in the CoT
    # between an in-process run and a 1-thread worker)
    own = executor is None
    if own:
        executor = _LocalPool(workers)
    try:
        # the local pool's cores that the points in flight leave idle go to the Jacobians of the
        # points submitted next (a remote executor's cores are unknown: 1)
        from .optimization import available_cores

        cores = min(workers, available_cores())
        _run_parallel(walks, params_dict, out, bar, order, executor, cores if own else 1, workers if own else None)
        if dominance:
            _dominance_pass(params, out, points, executor, progress, order)
    finally:
        bar.close()
        if own:
            executor.close()  # points in flight are lost by design; finished ones are on disk
    records = load_table(out)
    _write_table(out, records, order)
    return records


def _finish(walk: _ChainWalk, position: int, point: Point, record: dict, out: Path, bar, order) -> None:
    record = _save_result(out, point, record)
    walk.finished(position, record)
    _write_table(out, list(walk.done.values()), order)
    bar.set_postfix_str(f"{point.key}: {record['status']}", refresh=False)
    bar.update(1)


class _LocalPool:
    """The study's own pool of ``workers`` single-threaded ``spawn`` processes, as an executor that
    :func:`_run_parallel` can renew: when one of its processes dies (the system's out-of-memory
    killer, a signal) the pool is broken and every point in flight on it is lost."""

    def __init__(self, workers: int):
        import multiprocessing

        for name in THREAD_LIMITS:  # the workers inherit it: one core each
            os.environ.setdefault(name, "1")
        self._context = multiprocessing.get_context("spawn")
        self.workers = workers
        self.executor = self._new()

    def _new(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=self._context)

    def submit(self, fn, *args):
        return self.executor.submit(fn, *args)

    def _processes(self) -> list:
        return list((getattr(self.executor, "_processes", None) or {}).values())

    def renew(self) -> tuple[str, bool]:
        """A new pool for the broken one; returns how its processes died, e.g. ``exit code -9
        (SIGKILL: the out-of-memory killer?)``, and whether by a signal (not by an error of their own:
        exit code > 0, e.g. a worker that cannot import hzd-pin -- every point would die alike)."""
        processes = self._processes()
        # the pool's own thread reaps them too: a poll that loses that race sees no exit code until
        # the thread (waiting for the GIL) has stored it -- so poll, releasing the GIL, for up to 2 s
        deadline = time.monotonic() + 2.0
        while any(p.exitcode is None for p in processes) and time.monotonic() < deadline:
            time.sleep(0.01)
        codes = sorted({p.exitcode for p in processes if p.exitcode not in (None, 0)})
        # the broken pool SIGTERMs the survivors: those are not the death
        deaths = [c for c in codes if c != -signal.SIGTERM] or codes
        self.close()
        self.executor = self._new()
        return "; ".join(_exit_text(c) for c in deaths) or "exit code unknown", any(c < 0 for c in deaths)

    def close(self) -> None:
        processes = self._processes()
        self.executor.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()


def _exit_text(code: int) -> str:
    """A worker process's exit code in words."""
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"exit code {code} ({name}{': the out-of-memory killer?' if name == 'SIGKILL' else ''})"
    return f"exit code {code}"


def _died_record(point: Point, how: str, jobs: int, seconds: float) -> dict:
    """The record of a point whose worker process died while computing it."""
    return {"key": point.key, "status": "failed", "start": "", "jacobian_workers": int(jobs),
            "point_wall_time_s": seconds,
            "reason": f"the worker process computing it died ({how}); --retry-failed recomputes it"}


def _run_parallel(walks, params_dict, out, bar, order, executor, cores: int = 1, capacity: int | None = None,
                  task=solve_point) -> None:
    """Compute the walks' points on ``executor``: each point once its warm start is done, at most
    ``capacity`` at a time (None: every ready point, the executor queues them), the points with the
    longest path still ahead first (:meth:`_ChainWalk.ready`; the critical path of the study).

    On the study's own pool (:class:`_LocalPool`) a worker process that dies breaks the pool and
    every point in flight with it, and which one killed it is unknown: the pool is renewed, a point
    that was alone in flight is recorded as failed (its reason: the death), and several are run
    again one at a time (each with its Jacobian processes as before: a point that ran out of memory
    gets no more) until each has finished or died alone.  A worker that exits by an error of its
    own (exit code > 0, not a signal) would kill every point alike: that stops the study
    (:class:`StudyError`).  ``task`` computes one point (:func:`solve_point`; tests give a stand-in)."""
    active = {}
    suspects = []  # (walk, position, point, starts, jobs) in flight when a worker process died

    def submit(walk, position, point, starts, jobs):
        _submit_or_hold(executor, lambda: executor.submit(task, params_dict, asdict(point), starts, jobs),
                        (walk, position, point, starts, jobs), active, suspects)

    def record_death(entry, how, seconds):
        walk, position, point, _, jobs = entry
        _finish(walk, position, point, _died_record(point, how, jobs, seconds), out, bar, order)

    def submit_ready():
        if suspects:
            while suspects and not active:  # (a renewed pool has no process yet: it cannot be broken)
                submit(*suspects.pop(0))
            return
        ready = sorted((-left, k, position) for k, walk in enumerate(walks) for left, position in walk.ready())
        n_new = len(ready) if capacity is None else max(0, min(len(ready), capacity - len(active)))
        # the local pool's cores that the points in flight do not use go to the new points' Jacobians
        # (jacobian_workers; the result does not depend on it)
        jobs = max(1, (cores - sum(entry[4] for entry, _ in active.values())) // max(1, n_new))
        for _, k, position in ready[:n_new]:
            point, starts = walks[k].take(position)
            submit(walks[k], position, point, starts, jobs)
        while suspects and not active:  # the pool broke at a submit above, with nothing in flight
            submit(*suspects.pop(0))

    submit_ready()
    while active:
        finished, _ = cf.wait(list(active), return_when=cf.FIRST_COMPLETED)
        done, lost = _split_lost(executor, active, finished)
        for future in done:
            (walk, position, point, *_), _ = active.pop(future)
            _finish(walk, position, point, _result(future, point.key), out, bar, order)
        if lost:
            _settle_lost(executor, active, lost, suspects, lambda entry: entry[2].key, record_death)
        submit_ready()


def _result(future, key: str) -> dict:
    """A finished point's record; a failure of the executor (not of the point: solve_point returns
    those) is a StudyError, and nothing is recorded, so that a re-run computes the point -- except a
    point whose Dask workers died (``KilledWorker``: Dask ran it on other workers and they died
    too), which is recorded as failed."""
    try:
        return future.result()
    except Exception as exc:  # noqa: BLE001 - a dead worker process, a lost Dask worker, ...
        text = str(exc).strip()
        first = text.splitlines()[0] if text else ""
        if type(exc).__name__ == "KilledWorker":
            return {"key": key, "status": "failed", "start": "",
                    "reason": f"its Dask workers died while computing it (KilledWorker: {first[:300]}); "
                              "--retry-failed recomputes it"}
        raise StudyError(f"the workers failed while computing {key} ({type(exc).__name__}: "
                         f"{first}); the finished points are kept: re-run the "
                         "same command to resume") from None


# ------------------------------------------------------------------------ Dask
class DaskExecutor:
    """A ``concurrent.futures`` executor on a Dask cluster (context manager).

    ``scheduler``: ``"tcp://HOST:PORT"`` of a running ``dask scheduler`` (its workers need
    hzd-pin installed, and any ``--urdf``/ground file at the same path), or ``"local"``: a
    ``LocalCluster`` of ``workers`` single-threaded processes on 127.0.0.1 (no dashboard).
    """

    def __init__(self, scheduler: str, workers: int = 1):
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise StudyError("--scheduler needs dask.distributed: pip install 'dask[distributed]'") from None
        self.cluster = None
        if scheduler == "local":
            for name in THREAD_LIMITS:
                os.environ.setdefault(name, "1")
            self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                        dashboard_address=None)
            self.client = Client(self.cluster)
        elif scheduler.startswith(("tcp://", "tls://")):
            try:
                self.client = Client(scheduler, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise StudyError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        else:
            raise StudyError(f"--scheduler must be tcp://HOST:PORT or 'local', got {scheduler!r}")
        self.executor = self.client.get_executor(pure=False)

    def __enter__(self):
        return self.executor

    def __exit__(self, *exc):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        return False
