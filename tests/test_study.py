"""Parameter studies (hzd_pin.study, ``hzd-pin sweep``): chains, resume after a kill, the
process pool and Dask giving the same table, gait files that pass ``hzd-pin check``."""

import contextlib
import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hzd_pin.check import check_gait
from hzd_pin.errors import HzdPinError
from hzd_pin.ground import load_ground, scale_stiffness
from hzd_pin.study import DaskExecutor, dominated_points, StudyError, StudyParameters, parse_speeds, run_study, study_chains, study_points

# three rigid points near the bundled |Lambda| <= 0.9 gait, few iterations: the pipeline, not the optimum
SPEEDS = "2.0,2.02,2.04"
SWEEP = ["sweep", "--ground", "rigid", "--speeds", SPEEDS, "--max-floquet", "0.9", "--max-iterations", "5",
         "--chain-length", "2", "--no-cold-fallback"]
PARAMS = StudyParameters(grounds=("rigid",), speeds=(2.0, 2.02, 2.04), max_floquet=(0.9,), max_iterations=5,
                         chain_length=2, cold_fallback=False)
TIMING = {"wall_time_s", "wall_time_total_s", "point_wall_time_s"}


def _cli(*argv, **kw):
    return subprocess.Popen([sys.executable, "-m", "hzd_pin", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, **kw)


def _table(folder):
    with open(Path(folder) / "table.csv", newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def killed_and_resumed(tmp_path_factory):
    """Run the CLI sweep on 2 workers, SIGKILL it (and its workers) once the first point is on
    disk, then re-run the same command to the end."""
    out = tmp_path_factory.mktemp("sweep") / "study"
    proc = _cli(*SWEEP, "--workers", "2", "--out", str(out))
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not list((out / "points").glob("*.json")):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    first = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in (out / "points").glob("*.json")}
    assert first, "no point finished in 300 s"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {p.name for p in (out / "points").glob("*.json")}
    resumed = _cli(*SWEEP, "--workers", "2", "--out", str(out))
    stdout, stderr = resumed.communicate(timeout=600)
    return out, first, before, resumed.returncode, stdout, stderr


def test_killed_sweep_resumes_without_recomputing(killed_and_resumed):
    out, first, _, code, stdout, stderr = killed_and_resumed
    assert code == 0, stderr
    assert "3 of 3 points converged" in stdout
    for name, (data, mtime) in first.items():  # finished before the kill: neither recomputed nor rewritten
        path = out / "points" / name
        assert path.read_bytes() == data and path.stat().st_mtime_ns == mtime
    assert not list(out.rglob("*.tmp")), "a killed run left a temporary file"
    rows = _table(out)
    assert [r["key"] for r in rows] == ["rigid_L0.9_v2.000", "rigid_L0.9_v2.020", "rigid_L0.9_v2.040"]
    assert all(r["status"] == "converged" for r in rows)
    assert (out / "study.toml").is_file()


def test_sweep_gaits_pass_check(killed_and_resumed):
    out = killed_and_resumed[0]
    for row in _table(out):
        report = check_gait(out / row["gait_file"])
        assert report["passed"], report["lines"]
        assert row["check_passed"] == "True" and row["check_failures"] == ""  # the worker's own check
        assert float(row["max_abs_floquet"]) <= 0.9 + 1e-6
        assert float(row["speed"]) == pytest.approx(report["speed"])
        # the energy balance is in the table and closes
        assert abs(float(row["energy_residual_J"])) < 1e-6
        assert float(row["dissipated_J"]) == pytest.approx(
            float(row["positive_actuator_J"]) + float(row["negative_actuator_J"]), rel=1e-5)
        # the point's whole pipeline next to its last stage
        assert int(row["iterations_total"]) >= int(row["iterations"]) >= 0
        assert float(row["wall_time_total_s"]) >= float(row["wall_time_s"]) > 0.0


def test_dask_gives_the_same_table_as_the_process_pool(killed_and_resumed, tmp_path):
    with DaskExecutor("local", 2) as executor:
        run_study(PARAMS, tmp_path / "dask", executor=executor, progress=False)
    pool, dask = _table(killed_and_resumed[0]), _table(tmp_path / "dask")
    assert len(pool) == len(dask) == 3
    for a, b in zip(pool, dask):
        assert {k: v for k, v in a.items() if k not in TIMING} == {k: v for k, v in b.items() if k not in TIMING}


def test_rerun_of_a_finished_study_computes_nothing(killed_and_resumed):
    out = killed_and_resumed[0]
    t0 = time.perf_counter()
    records = run_study(PARAMS, out, progress=False)
    assert len(records) == 3 and time.perf_counter() - t0 < 10.0


def test_resume_checks_points_recorded_without_a_check(killed_and_resumed, tmp_path):
    """A study from before the check_passed column: the re-run checks its gaits, recomputes nothing."""
    out = tmp_path / "old"
    shutil.copytree(killed_and_resumed[0], out)
    record_path = out / "points" / "rigid_L0.9_v2.020.json"
    record = json.loads(record_path.read_text())
    for key in ("check_passed", "check_failures"):
        record.pop(key)
    record_path.write_text(json.dumps(record))
    gait_bytes = (out / record["gait_file"]).read_bytes()
    t0 = time.perf_counter()
    run_study(PARAMS, out, progress=False)
    assert time.perf_counter() - t0 < 60.0  # a check, not an optimization
    assert json.loads(record_path.read_text())["check_passed"] is True
    assert (out / record["gait_file"]).read_bytes() == gait_bytes
    assert {r["key"]: r["check_passed"] for r in _table(out)}["rigid_L0.9_v2.020"] == "True"


def test_dominance_pass_replaces_a_dominated_point_once(tmp_path):
    """End to end: a study at 2 m/s with the bounds 1.0 and 0.9 (both warm from the bundled gaits),
    the 1.0 point's record made dominated (its CoT raised above the 0.9 point's); the re-run with
    the dominance pass re-optimizes it from the 0.9 gait, keeps the better gait with the old CoT
    on record, and a further re-run tries nothing again."""
    params = StudyParameters(grounds=("rigid",), speeds=(2.0,), max_floquet=(1.0, 0.9), max_iterations=5,
                             chain_length=1, cold_fallback=False)
    out = tmp_path / "study"
    run_study(params, out, workers=2, progress=False)
    path = out / "points" / "rigid_L1_v2.000.json"
    record = json.loads(path.read_text())
    donor = json.loads((out / "points" / "rigid_L0.9_v2.000.json").read_text())
    assert record["status"] == donor["status"] == "converged"
    inflated = 2.0 * max(record["cost_of_transport"], donor["cost_of_transport"])
    path.write_text(json.dumps({**record, "cost_of_transport": inflated}))

    run_study(params, out, workers=1, progress=False, dominance=True)
    new = json.loads(path.read_text())
    assert new["replaced_cost_of_transport"] == inflated and "dominance_try" not in new
    assert new["status"] == "converged" and new["check_passed"] is True
    assert new["start"] == "dominance from rigid_L0.9_v2.000"
    assert new["cost_of_transport"] < inflated and new["max_abs_floquet"] <= 1.0
    gait = json.loads((out / new["gait_file"]).read_text())
    assert gait["cost_of_transport"] == pytest.approx(new["cost_of_transport"], rel=1e-12)
    row = {r["key"]: r for r in _table(out)}["rigid_L1_v2.000"]
    assert float(row["cost_of_transport"]) == new["cost_of_transport"]

    data = path.read_bytes()
    t0 = time.perf_counter()
    run_study(params, out, workers=1, progress=False, dominance=True)
    assert path.read_bytes() == data and time.perf_counter() - t0 < 30.0  # tried once: nothing again


def test_study_file_names_the_bundled_seeds_not_their_path(tmp_path):
    """study.toml says "<bundled>" for the bundled seeds, so that a folder resumes after the checkout
    moves; a folder written with their absolute path (before) still resumes here, another path is
    another study."""
    import tomllib

    from hzd_pin.study import BUNDLED_SEEDS, _study_file_check, bundled_seeds

    params = StudyParameters(grounds=("rigid",), speeds=(2.0,))
    assert params.to_dict()["seeds"] == BUNDLED_SEEDS
    assert StudyParameters.from_dict(params.to_dict()) == params  # seeds None again
    _study_file_check(params, tmp_path)
    assert tomllib.loads((tmp_path / "study.toml").read_text())["seeds"] == BUNDLED_SEEDS
    old = (tmp_path / "study.toml").read_text().replace(f'"{BUNDLED_SEEDS}"', f'"{bundled_seeds()}"')
    (tmp_path / "study.toml").write_text(old)
    _study_file_check(params, tmp_path)  # resumes
    (tmp_path / "study.toml").write_text(old.replace(f'"{bundled_seeds()}"', '"/elsewhere/gaits"'))
    with pytest.raises(StudyError, match="differs in seeds"):
        _study_file_check(params, tmp_path)


def test_study_file_records_the_objective_scale(tmp_path):
    """study.toml says "<ground default>" for the ground kinds' objective scales (None) and the number
    for a given one; the workers' options get it.  A study.toml written before the per-ground
    default (no objective_scale: made with 1 on both grounds) resumes with objective_scale=1 only."""
    import tomllib

    from hzd_pin.study import GROUND_DEFAULT_SCALE, Point, _options, _study_file_check

    params = StudyParameters(grounds=("rigid",), speeds=(2.0,))
    assert params.to_dict()["objective_scale"] == GROUND_DEFAULT_SCALE
    assert StudyParameters.from_dict(params.to_dict()) == params  # None again
    three = StudyParameters(grounds=("rigid",), speeds=(2.0,), objective_scale=3.0)
    assert StudyParameters.from_dict(three.to_dict()) == three
    point = Point("rigid", "rigid", "rigid", 1.0, 2.0, 1.0)
    assert _options(params, point).objective_scale is None and _options(three, point).objective_scale == 3.0
    _study_file_check(params, tmp_path)
    text = (tmp_path / "study.toml").read_text()
    assert tomllib.loads(text)["objective_scale"] == GROUND_DEFAULT_SCALE
    (tmp_path / "study.toml").write_text("".join(line for line in text.splitlines(keepends=True)
                                                 if not line.startswith("objective_scale")))
    with pytest.raises(StudyError, match="differs in objective_scale"):
        _study_file_check(params, tmp_path)
    _study_file_check(StudyParameters(grounds=("rigid",), speeds=(2.0,), objective_scale=1.0), tmp_path)  # resumes


def test_another_study_in_the_same_folder_is_refused(killed_and_resumed):
    with pytest.raises(StudyError, match="holds another study"):
        run_study(StudyParameters(grounds=("rigid",), speeds=(2.5,)), killed_and_resumed[0], progress=False)


# ----------------------------------------------------------------- structure
def test_dominated_points_need_a_feasible_better_gait():
    def rec(bound, speed, cot, max_abs, status="converged", ground="rigid"):
        key = f"{ground}_L{bound}_v{speed}"
        return {"key": key, "ground": ground, "stiffness": 1.0, "speed": speed, "max_floquet": bound,
                "cost_of_transport": cot, "max_abs_floquet": max_abs, "status": status}

    records = [rec(1.0, 3.0, 0.33, 1.0), rec(0.9, 3.0, 0.24, 0.9), rec(0.8, 3.0, 0.26, 0.8),  # 1.0 beaten by 0.9
               rec(1.0, 2.0, 0.15, 1.0), rec(0.9, 2.0, 0.17, 0.9),  # the trade-off as expected: nothing
               rec("inf", 2.5, 0.30, 1.3), rec(1.0, 2.5, 0.20, 0.99),  # unconstrained beaten too
               rec(0.9, 2.7, 0.30, 0.9), rec(0.8, 2.7, 0.20, 0.8, status="failed"),  # failed donors don't count
               rec(1.0, 3.3, 0.30, 1.0), rec(0.9, 3.3, 0.20, 0.9, ground="peat")]  # other ground: no
    assert sorted(dominated_points(records)) == [("rigid_L1.0_v3.0", "rigid_L0.9_v3.0"),  # 0.8 costs more
                                                 ("rigid_Linf_v2.5", "rigid_L1.0_v2.5")]



def test_parse_speeds():
    assert parse_speeds("1.8:3.3:0.1") == tuple(round(1.8 + 0.1 * k, 10) for k in range(16))
    assert parse_speeds("2.0, 2.5") == (2.0, 2.5)
    for bad in ("3:2:0.1", "1:2:0", "a:b:c", "", "2,,3", "2.0,", "2,2.0", "2.0001,2.0004"):
        with pytest.raises(StudyError):
            parse_speeds(bad)


def test_chains_walk_outward_from_the_seed_and_cover_every_point_once():
    params = StudyParameters(grounds=("rigid", "peat"), speeds=parse_speeds("1.8:3.3:0.1"), chain_length=8)
    chains = study_chains(params)
    assert len(chains) == 4
    keys = [c.points[i].key for c in chains for i in c.order]
    assert sorted(keys) == sorted(p.key for p in study_points(params))
    first = chains[0]
    speeds = [first.points[i].speed for i in first.order]
    assert speeds[0] == 2.0  # the bundled seeds are at 2.0 m/s
    assert speeds == [2.0, 2.1, 2.2, 2.3, 2.4, 2.5, 1.9, 1.8]
    # every point warm-starts from its neighbour along the walk (1.9 from 2.0, 1.8 from 1.9)
    assert [speeds[p] if p >= 0 else None for p in first.parent] == [None, 2.0, 2.1, 2.2, 2.3, 2.4, 2.0, 1.9]


def test_a_chain_walks_its_two_branches_at_once_each_in_order(tmp_path):
    """_ChainWalk: the first point alone; once it is done, the next point of each branch (up 2.1,
    down 1.9) warm-started from it, both ready at once, each with the open points on its path ahead
    (the scheduler's priority); a branch's next point waits for its own predecessor only; a
    point that failed in this run (retry_failed) is not handed out again, and its successor
    warm-starts from the point before it; resumed points are skipped."""
    from hzd_pin.study import _ChainWalk

    params = StudyParameters(grounds=("rigid",), speeds=parse_speeds("1.8:2.2:0.1"))
    (chain,) = study_chains(params)
    (tmp_path / "gaits").mkdir()

    def record(position, status="converged"):
        key = chain.points[chain.order[position]].key
        (tmp_path / "gaits" / f"{key}.json").write_text(json.dumps({"of": key}))
        return {"key": key, "status": status, "gait_file": f"gaits/{key}.json"}

    def take_all(walk):
        return [(left, *walk.take(position), position) for left, position in walk.ready()]

    def speeds(tasks):
        return [(left, point.speed, [start[0] for start in starts]) for left, point, starts, _ in tasks]

    walk = _ChainWalk(chain, None, {}, tmp_path, retry_failed=True)
    assert speeds(take_all(walk)) == [(3, 2.0, [])]  # its path ahead: 2.0, 2.1, 2.2
    assert walk.ready() == []  # in flight
    walk.finished(0, record(0))
    tasks = take_all(walk)
    assert speeds(tasks) == [(2, 2.1, ["warm from rigid_L1_v2.000"]), (2, 1.9, ["warm from rigid_L1_v2.000"])]
    assert walk.ready() == []
    up, down = tasks[0][-1], tasks[1][-1]
    walk.finished(down, record(down, "failed"))
    assert speeds(take_all(walk)) == [(1, 1.8, ["warm from rigid_L1_v2.000"])]  # 1.9 failed: from 2.0
    walk.finished(up, record(up))
    assert speeds(take_all(walk)) == [(1, 2.2, ["warm from rigid_L1_v2.100"])]
    # resumed: 2.0 and 2.1 done before this run, so both branches start at once
    done = {r["key"]: r for r in (record(0), record(1))}
    resumed = _ChainWalk(chain, None, done, tmp_path)
    assert speeds(take_all(resumed)) == [(1, 2.2, ["warm from rigid_L1_v2.100"]), (2, 1.9, ["warm from rigid_L1_v2.000"])]
    # uneven branches (up 2.1, 2.2; down 1.9): a first point's path is itself and its longer branch
    (uneven,) = study_chains(StudyParameters(grounds=("rigid",), speeds=parse_speeds("1.9:2.2:0.1")))
    assert _ChainWalk(uneven, None, {}, tmp_path).ready() == [(3, 0)]


class _NoBar:
    """A progress bar that shows nothing (the tqdm calls _run_parallel makes)."""

    def set_postfix_str(self, *args, **kwargs):
        pass

    def update(self, n):
        pass


def _schedule(params, folder, cores: int, capacity):
    """_run_parallel on a stand-in executor that finishes the oldest point first (each as failed):
    ``[(ground, speed, points in flight before it, its Jacobian processes)]`` in submission order."""
    import concurrent.futures as cf
    from dataclasses import asdict

    from hzd_pin.study import Point, _ChainWalk, _run_parallel

    walks = [_ChainWalk(c, None, {}, folder) for c in study_chains(params)]
    for name in ("points", "gaits"):
        (folder / name).mkdir(parents=True)
    log, pending = [], []

    class Executor:
        def submit(self, fn, params_dict, point, starts, jobs):
            future = cf.Future()
            log.append((point["ground"], point["speed"], len(pending), jobs))
            pending.append((future, point))
            return future


    real_wait = cf.wait

    def finish_oldest(futures, return_when):
        future, point = pending.pop(0)
        future.set_result({"key": Point(**point).key, "status": "failed", "reason": "stand-in"})
        return real_wait(futures, return_when=return_when)

    cf.wait = finish_oldest
    try:
        _run_parallel(walks, asdict(params), folder, _NoBar(), [p.key for p in study_points(params)], Executor(),
                      cores=cores, capacity=capacity)
    finally:
        cf.wait = real_wait
    return log


def test_the_scheduler_keeps_its_capacity_and_runs_the_longest_path_first(tmp_path):
    """Never more than `capacity` points in flight, every point once, a point only after its warm
    start, of the ready points the one with the longest path ahead first; the cores the points in
    flight leave idle go to the next point's Jacobians."""
    params = StudyParameters(grounds=("rigid", "peat"), speeds=parse_speeds("1.9:2.5:0.1"))
    log = _schedule(params, tmp_path / "two", cores=2, capacity=2)
    assert sorted((g, v) for g, v, _, _ in log) == sorted((p.ground, p.speed) for p in study_points(params))
    assert max(n for _, _, n, _ in log) == 1 and {jobs for *_, jobs in log} == {1}  # two chains: 1 core each
    # each chain's up branch (5 points) before its down branch (1): 1.9 only when 2.5 is as far;
    # the chains alternate as the oldest point finishes first
    assert [(g, v) for g, v, _, _ in log] == [
        ("rigid", 2.0), ("peat", 2.0), ("rigid", 2.1), ("peat", 2.1), ("rigid", 2.2), ("peat", 2.2), ("rigid", 2.3),
        ("peat", 2.3), ("rigid", 2.4), ("peat", 2.4), ("rigid", 2.5), ("rigid", 1.9), ("peat", 2.5), ("peat", 1.9)]
    # one chain: its first point alone on both cores, then its two branches on one core each (2.1
    # finishes first: 2.2 starts beside 1.9)
    log = _schedule(StudyParameters(grounds=("rigid",), speeds=parse_speeds("1.9:2.2:0.1")), tmp_path / "one",
                    cores=2, capacity=2)
    assert [(v, n, jobs) for _, v, n, jobs in log] == [(2.0, 0, 2), (2.1, 0, 1), (1.9, 1, 1), (2.2, 1, 1)]
    # no capacity (a Dask cluster): every ready point at once, one core each
    log = _schedule(params, tmp_path / "dask", cores=1, capacity=None)
    assert max(n for _, _, n, _ in log) == 3 and {jobs for *_, jobs in log} == {1}
    assert [(g, v, n) for g, v, n, _ in log[:4]] == [("rigid", 2.0, 0), ("peat", 2.0, 1), ("rigid", 2.1, 1),
                                                     ("rigid", 1.9, 2)]


def test_a_dead_worker_is_recorded_against_its_point_and_the_study_goes_on(tmp_path, monkeypatch):
    """The study's own pool, a real worker death: the rigid point SIGKILLs its worker while the peat
    point runs beside it (two one-point chains).  Both are lost with the broken pool; the pool is
    renewed and both run again, one at a time: the rigid one dies alone and is recorded as failed
    with the death as its reason, the peat one finishes; no exception reaches the caller."""
    from dataclasses import asdict

    from hzd_pin.study import _ChainWalk, _LocalPool, _run_parallel, load_table
    from study_tasks import LOG, rigid_dies

    log = tmp_path / "runs.log"
    log.write_text("")
    monkeypatch.setenv(LOG, str(log))  # inherited by the pool's workers, spawned below
    params = StudyParameters(grounds=("rigid", "peat"), speeds=(2.0,), seeds="")
    walks = [_ChainWalk(c, None, {}, tmp_path) for c in study_chains(params)]
    assert len(walks) == 2
    for name in ("points", "gaits"):
        (tmp_path / name).mkdir()


    pool = _LocalPool(2)
    try:
        _run_parallel(walks, asdict(params), tmp_path, _NoBar(), [p.key for p in study_points(params)], pool, cores=2,
                      capacity=2, task=rigid_dies)
    finally:
        pool.close()
    runs = [line.split() for line in log.read_text().splitlines()]
    times = {(g, what): [float(t) for g2, w2, t in runs if (g2, w2) == (g, what)] for g in ("rigid", "peat")
             for what in ("start", "end")}
    records = {r["ground"]: r for r in load_table(tmp_path)}
    assert records["rigid"]["status"] == "failed" and times["rigid", "end"] == []
    assert records["rigid"]["reason"].startswith("the worker process computing it died (exit code -9 (SIGKILL")
    assert records["peat"]["reason"] == "stand-in, 1 jobs" and len(times["peat", "end"]) == 1
    # CPython's pool notices a death at once, or (a worker spawned after its manager thread began to
    # wait) only with the next result: then the peat point has finished, and the rigid one died
    # alone.  Else both were lost and ran again, one at a time
    if len(times["rigid", "start"]) == 2:
        assert len(times["peat", "start"]) == 2
        rigid_again, peat_again, peat_end = times["rigid", "start"][1], times["peat", "start"][1], times["peat", "end"][0]
        assert not peat_again <= rigid_again <= peat_end
    else:
        assert len(times["rigid", "start"]) == len(times["peat", "start"]) == 1


@contextlib.contextmanager
def _pool_breaks_when(pending, dies):
    """``cf.wait`` replaced for stand-in pools: at each wait every future in ``pending`` (``(future,
    Point)``) ends -- all with BrokenProcessPool if ``dies(point)`` for one of them (its worker is
    killed and the pool breaks), else each with a failed stand-in record."""
    import concurrent.futures as cf
    from concurrent.futures.process import BrokenProcessPool

    real_wait = cf.wait

    def outcome(futures, return_when=cf.ALL_COMPLETED):
        dying = any(dies(point) for _, point in pending)
        for future, point in pending:
            if dying:
                future.set_exception(BrokenProcessPool("a process terminated abruptly"))
            else:
                future.set_result({"key": point.key, "status": "failed", "reason": "stand-in"})
        pending.clear()
        return real_wait(futures, return_when=return_when)

    cf.wait = outcome
    try:
        yield
    finally:
        cf.wait = real_wait


def test_points_lost_with_a_broken_pool_run_again_one_at_a_time(tmp_path):
    """_run_parallel's rule on a stand-in pool (deterministic): two points lost with the broken pool
    run again alone, each with its own Jacobian processes; the one that breaks it again alone is
    recorded as failed with the death, the other finishes; a worker that exits by an error of its
    own (exit code > 0) stops the study instead."""
    import concurrent.futures as cf
    from dataclasses import asdict

    from hzd_pin.study import Point, _ChainWalk, _run_parallel, load_table

    params = StudyParameters(grounds=("rigid", "peat"), speeds=(2.0,), seeds="")


    def run(folder, by_signal):
        walks = [_ChainWalk(c, None, {}, folder) for c in study_chains(params)]
        for name in ("points", "gaits"):
            (folder / name).mkdir(parents=True)
        pending, log = [], []

        class Pool:
            renewed = 0

            def submit(self, fn, params_dict, point, starts, jobs):
                future = cf.Future()
                pending.append((future, Point(**point)))
                log.append((point["ground"], len(pending), jobs, self.renewed))
                return future

            def renew(self):
                self.renewed += 1
                return "exit code -9 (SIGKILL: the out-of-memory killer?)" if by_signal else "exit code 1", by_signal

        with _pool_breaks_when(pending, lambda point: point.ground == "rigid"):  # the rigid point kills its worker
            _run_parallel(walks, asdict(params), folder, _NoBar(), [p.key for p in study_points(params)], Pool(),
                          cores=2, capacity=2)
        return log, {r["ground"]: r for r in load_table(folder)}

    log, records = run(tmp_path / "signal", True)
    # both at once (1 Jacobian process each), then, after the renewal, one at a time with theirs
    assert log == [("rigid", 1, 1, 0), ("peat", 2, 1, 0), ("rigid", 1, 1, 1), ("peat", 1, 1, 2)]
    assert records["rigid"]["reason"] == ("the worker process computing it died (exit code -9 (SIGKILL: the "
                                          "out-of-memory killer?)); --retry-failed recomputes it")
    assert records["peat"]["reason"] == "stand-in"
    with pytest.raises(StudyError, match=r"a worker process exited \(exit code 1\) while computing "
                                         r"rigid_L1_v2.000, peat_k1_L1_v2.000"):
        run(tmp_path / "error", False)


def test_a_pool_broken_at_a_submit_is_renewed_and_keeps_the_point(tmp_path):
    """Two points lost with a broken pool; the renewed pool's first worker dies before the first of
    them is submitted alone, so that submit is refused: the pool is renewed again and both points
    still run (none left behind with nothing in flight)."""
    import concurrent.futures as cf
    from concurrent.futures.process import BrokenProcessPool
    from dataclasses import asdict

    from hzd_pin.study import Point, _ChainWalk, _run_parallel, load_table

    params = StudyParameters(grounds=("rigid", "peat"), speeds=(2.0,), seeds="")
    walks = [_ChainWalk(c, None, {}, tmp_path) for c in study_chains(params)]
    for name in ("points", "gaits"):
        (tmp_path / name).mkdir()
    pending, log = [], []

    class Pool:
        renewed = 0

        def submit(self, fn, params_dict, point, starts, jobs):
            log.append((point["ground"], self.renewed))
            if self.renewed == 1:
                raise BrokenProcessPool("a process terminated abruptly")
            future = cf.Future()
            pending.append((future, Point(**point)))
            return future

        def renew(self):
            self.renewed += 1
            return "exit code -9 (SIGKILL: the out-of-memory killer?)", True


    pool = Pool()
    with _pool_breaks_when(pending, lambda point: pool.renewed == 0):  # the first wait only
        _run_parallel(walks, asdict(params), tmp_path, _NoBar(), [p.key for p in study_points(params)], pool,
                      cores=2, capacity=2)
    assert log == [("rigid", 0), ("peat", 0), ("rigid", 1), ("peat", 2), ("rigid", 2)]
    assert sorted(r["reason"] for r in load_table(tmp_path)) == ["stand-in", "stand-in"]


def test_a_dead_worker_in_the_dominance_pass_is_a_tried_pair(tmp_path):
    """The dominance pass under the same rule (stand-in pool): two dominated points lost with the
    broken pool run again one at a time; the one whose worker dies again alone gets the death as
    its dominance_try (so a re-run does not try it again), the other one's try is recorded too."""
    import concurrent.futures as cf

    from hzd_pin.study import Point, _dominance_pass

    params = StudyParameters(grounds=("rigid",), speeds=(2.0, 2.1), max_floquet=(1.0, 0.9), seeds="")
    points = study_points(params)
    for name in ("points", "gaits"):
        (tmp_path / name).mkdir()
    shutil.copy(Path(__file__).resolve().parent.parent / "gaits" / "rigid_2.0_floquet0.9.json", tmp_path / "gaits" / "donor.json")
    for p in points:  # each |Lambda| <= 1.0 point dominated by the 0.9 point of its speed
        record = {"key": p.key, "status": "converged", "ground": p.ground_name, "stiffness": 1.0, "speed": p.speed,
                  "max_floquet": p.max_floquet, "max_abs_floquet": 0.89, "check_passed": True,
                  "cost_of_transport": 0.3 if p.max_floquet == 1.0 else 0.2, "gait_file": "gaits/donor.json"}
        (tmp_path / "points" / f"{p.key}.json").write_text(json.dumps(record))
    pending, log = [], []

    class Pool:
        def submit(self, fn, params_dict, point, starts):
            future = cf.Future()
            pending.append((future, Point(**point)))
            log.append((point["speed"], len(pending)))
            return future

        def renew(self):
            return "exit code -9 (SIGKILL: the out-of-memory killer?)", True

    with _pool_breaks_when(pending, lambda point: point.speed == 2.0):  # the 2.0 m/s point kills its worker
        _dominance_pass(params, tmp_path, points, Pool(), False, [p.key for p in points])
    assert log == [(2.0, 1), (2.1, 2), (2.0, 1), (2.1, 1)]  # both at once, then one at a time
    tries = {r["speed"]: r.get("dominance_try", "") for r in (json.loads(f.read_text())
                                                              for f in (tmp_path / "points").glob("*L1_*.json"))}
    assert "the worker process computing it died (exit code -9" in tries[2.0]
    assert tries[2.1].endswith("failed, CoT None, stand-in")


def test_a_point_whose_dask_workers_died_is_recorded_as_failed():
    """Dask's KilledWorker (it ran the task on other workers and they died too) is the point's
    failure, recorded; any other executor failure is a one-line StudyError (nothing recorded)."""
    import concurrent.futures as cf
    from types import SimpleNamespace

    from distributed import KilledWorker

    from hzd_pin.study import _result

    future = cf.Future()
    future.set_exception(KilledWorker("solve_point-abc", SimpleNamespace(address="tcp://127.0.0.1:8786"), 3))
    record = _result(future, "rigid_L1_v2.000")
    assert record["status"] == "failed" and record["key"] == "rigid_L1_v2.000"
    assert record["reason"].startswith("its Dask workers died while computing it (KilledWorker")
    future = cf.Future()
    future.set_exception(OSError("connection lost\nmore"))
    with pytest.raises(StudyError, match=r"computing rigid_L1_v2.000 \(OSError: connection lost\)"):
        _result(future, "rigid_L1_v2.000")


def test_chains_do_not_depend_on_the_workers():
    """The table of a study must not depend on where it ran: chains come from the parameters."""
    params = StudyParameters(grounds=("rigid",), speeds=parse_speeds("1.8:2.4:0.1"), chain_length=3)
    assert study_chains(params) == study_chains(params)
    assert [len(c.points) for c in study_chains(params)] == [3, 3, 1]


def test_stiffness_series_start_at_the_ground_as_given():
    params = StudyParameters(grounds=("peat",), speeds=(2.0,), stiffness=(0.5, 1.0, 4.0, 16.0), continuation="stiffness")
    (chain,) = study_chains(params)
    assert [chain.points[i].stiffness for i in chain.order] == [1.0, 4.0, 16.0, 0.5]


@pytest.mark.parametrize("kwargs", [dict(speeds=(0.1,)), dict(max_floquet=(0.0,)), dict(stiffness=(-1.0,)),
                                    dict(continuation="mass"), dict(chain_length=0), dict(method="nelder-mead"),
                                    dict(grounds="peat"), dict(speeds=2.0), dict(max_floquet=1.0), dict(speeds=("2.0",)),
                                    dict(grounds=(1,)), dict(objective_scale=0.0), dict(objective_scale="10")])
def test_bad_parameters_are_one_line_errors(kwargs):
    """Out-of-range values, and the API's type slips (a string for a tuple of grounds -- it would
    iterate its letters --, a number for a tuple, strings for numbers), are one-line StudyErrors."""
    with pytest.raises(HzdPinError):
        StudyParameters(**kwargs)
    with pytest.raises(StudyError, match="speeds must be a string like '1.8:3.3:0.1'"):
        parse_speeds(2.0)


def test_scale_stiffness_scales_K_and_B_only():
    peat = load_ground("peat")
    stiff = scale_stiffness(peat, 8.0)
    assert stiff.normal.K == 8.0 * peat.normal.K and stiff.normal.eta == peat.normal.eta
    assert stiff.normal.nu == peat.normal.nu
    assert stiff.tangential.K == 8.0 * peat.tangential.K and stiff.tangential.B == 8.0 * peat.tangential.B
    assert stiff.tangential.delta_max == peat.tangential.delta_max
    # the force at the same deformation scales by the factor (a homogeneous law)
    fx, fz = peat.force(1e-3, 2e-3, 0.1, -0.2)
    sx, sz = stiff.force(1e-3, 2e-3, 0.1, -0.2)
    assert (sx, sz) == pytest.approx((8.0 * fx, 8.0 * fz), rel=1e-12)
    assert scale_stiffness(peat, 1.0) == peat
    with pytest.raises(HzdPinError):
        scale_stiffness(load_ground("rigid"), 2.0)


@pytest.mark.parametrize("argv, message", [
    (["--speeds", "2.0", "--out", "x"], "give --ground"),
    (["--ground", "rigid", "--speeds", "3:2:1", "--out", "x"], "--speeds must be"),
    (["--ground", "rigid", "--speeds", "2.0", "--max-floquet", "a", "--out", "x"], "--max-floquet must be"),
    (["--ground", "rigid", "--speeds", "2.0", "--out", "/no/such/dir/x"], "does not exist"),
    (["--ground", "rigid", "--speeds", "2.0", "--scheduler", "udp://x", "--out", "x"], "--scheduler must be"),
    (["--ground", "rigid", "--speeds", "2.0", "--seeds", "no_such_folder", "--out", "x"], "--seeds no_such_folder: no such"),
])
def test_sweep_cli_errors_are_one_line(argv, message, tmp_path):
    proc = _cli("sweep", *argv, cwd=tmp_path)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2 and message in stderr and len(stderr.strip().splitlines()) == 1, stderr


def test_plot_of_a_study_folder_writes_the_study_figures(killed_and_resumed, tmp_path):
    proc = _cli("plot", str(killed_and_resumed[0]), "--out", str(tmp_path))
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    for stem in ("study_cot", "study_floquet", "study_step", "study_energy"):
        for ext in ("png", "pdf"):
            assert (tmp_path / f"{stem}.{ext}").stat().st_size > 1000


def test_stiffness_figure_from_records(tmp_path):
    """The stiffness-continuation figure from synthetic records (a failed point included)."""
    from hzd_pin.plots_study import study_figures

    def record(kind, k, status="converged"):
        return {"key": f"{kind}{k}", "ground": "peat" if kind == "compliant" else "rigid", "ground_kind": kind,
                "stiffness": k, "max_floquet": 1.0, "speed": 2.0, "status": status, "reason": "x",
                "cost_of_transport": 0.2 - 0.01 * math.log2(k), "step_frequency_hz": 5.0, "max_abs_floquet": 0.99,
                "step_length_m": 0.4}

    records = [record("compliant", k) for k in (1.0, 2.0, 4.0)] + [record("compliant", 8.0, "failed"),
                                                                    record("rigid", 1.0)]
    paths, notes = study_figures(records, tmp_path, 15.04)
    assert [p.name for p in paths] == ["study_stiffness.png", "study_stiffness.pdf"]
    assert any("compliant8.0 failed" in n for n in notes)


def test_a_script_without_the_main_guard_is_told_why_its_workers_die(tmp_path):
    """The study's workers are spawned processes that import the calling script again: a script that
    calls run_study at module level makes each worker start a study of its own, which fails while the
    worker bootstraps (exit code 1).  The error says so instead of only "exited (exit code 1)"."""
    script = tmp_path / "unguarded.py"
    script.write_text("from hzd_pin.study import StudyParameters, run_study\n"
                      f"run_study(StudyParameters(grounds=('rigid',), speeds=(2.1,)), {str(tmp_path / 'out')!r}, "
                      "workers=1, progress=False)\n")
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode != 0
    assert "StudyError: a worker process exited (exit code 1) while computing rigid_L1_v2.100" in out.stderr
    assert 'run_study must be called under if __name__ == "__main__":' in out.stderr


def test_a_failed_warm_start_is_retried_via_the_halfway_point(monkeypatch):
    """solve_point: a warm start from a chain neighbour (a start with the neighbour's value of the
    continuation variable) that fails is followed by the point halfway to the neighbour from the
    same gait and then the point itself from the halfway gait, before the next start; a start
    without a neighbour value (the seed) is not halved.  _optimized stands in for the optimizer."""
    from dataclasses import asdict, replace

    from hzd_pin import study
    from hzd_pin.gait import gait_to_dict, load_gait

    gait = load_gait(Path(study.bundled_seeds()) / "rigid_2.0.json")
    (point,) = [p for p in study_points(PARAMS) if p.speed == 2.04]
    calls = []

    def optimized(robot, params, pt, jobs, label, init, reasons):
        calls.append((pt.speed, label))
        if label.endswith("via rigid_L0.9_v2.030") or "to halfway" in label:
            return gait
        reasons.append(f"{label}: infeasible (stand-in)")
        return None

    monkeypatch.setattr(study, "_optimized", optimized)
    monkeypatch.setattr(study, "_checked", lambda g, polish: (g, {"check_passed": True, "check_failures": ""}))
    seed = ("seed rigid_2.0.json", gait_to_dict(gait))
    warm = ("warm from rigid_L0.9_v2.020", gait_to_dict(gait), 2.02)
    record = study.solve_point(asdict(PARAMS), asdict(point), [warm, seed])
    assert [(round(v, 6), label) for v, label in calls] == [
        (2.04, "warm from rigid_L0.9_v2.020"),
        (2.03, "warm from rigid_L0.9_v2.020 to halfway rigid_L0.9_v2.030"),
        (2.04, "warm from rigid_L0.9_v2.020 via rigid_L0.9_v2.030")]
    assert record["status"] == "converged" and record["start"] == "warm from rigid_L0.9_v2.020 via rigid_L0.9_v2.030"
    assert "warm from rigid_L0.9_v2.020: infeasible" in record["reason"]
    # the seed (no neighbour value) is not halved; a failed halfway point goes on to the next start
    calls.clear()
    monkeypatch.setattr(study, "_optimized", lambda *a: calls.append((a[2].speed, a[4])) or a[6].append("x") or None)
    record = study.solve_point(asdict(PARAMS), asdict(point), [warm, seed])
    assert [label for _, label in calls] == ["warm from rigid_L0.9_v2.020",
                                             "warm from rigid_L0.9_v2.020 to halfway rigid_L0.9_v2.030",
                                             "seed rigid_2.0.json"]
    assert record["status"] == "failed"
    # stiffness chains halve on a log scale
    stiff = replace(point, kind="compliant", stiffness=4.0)
    assert study._halfway(replace(PARAMS, continuation="stiffness"), stiff, 1.0).stiffness == pytest.approx(2.0)


def test_warm_starts_from_a_neighbour_carry_its_continuation_value(tmp_path):
    """_ChainWalk._starts: the neighbour's start has its speed (solve_point halves the step from it)."""
    from hzd_pin.study import _ChainWalk

    (chain,) = study_chains(StudyParameters(grounds=("rigid",), speeds=parse_speeds("2.0:2.1:0.1")))
    (tmp_path / "gaits").mkdir()
    key = chain.points[chain.order[0]].key
    (tmp_path / "gaits" / f"{key}.json").write_text("{}")
    walk = _ChainWalk(chain, None, {key: {"key": key, "status": "converged", "gait_file": f"gaits/{key}.json"}},
                      tmp_path)
    (_, position), = walk.ready()
    _, starts = walk.take(position)
    assert [(s[0], s[2]) for s in starts] == [(f"warm from {key}", 2.0)]


def test_each_chain_starts_at_the_seed_nearest_to_it():
    """With seeds at 2.0 and 2.8 m/s and chains of 8, the fast chain starts at 2.8 (its own seed),
    the slow one at 2.0; a seed of another bound counts only after those of the point's bound."""
    params = StudyParameters(grounds=("rigid",), speeds=parse_speeds("1.8:3.3:0.1"), chain_length=8)
    seeds = [("a.json", {"kind": "rigid", "speed": 2.0, "max_floquet": 1.0}),
             ("b.json", {"kind": "rigid", "speed": 2.8, "max_floquet": 1.0}),
             ("c.json", {"kind": "rigid", "speed": 3.3, "max_floquet": 0.9}),
             ("d.json", {"kind": "compliant", "speed": 3.3, "max_floquet": 1.0})]
    slow, fast = study_chains(params, seeds)
    assert [slow.points[i].speed for i in slow.order] == [2.0, 2.1, 2.2, 2.3, 2.4, 2.5, 1.9, 1.8]
    assert [fast.points[i].speed for i in fast.order] == [2.8, 2.9, 3.0, 3.1, 3.2, 3.3, 2.7, 2.6]


def test_a_start_that_is_no_gait_file_is_skipped_with_its_reason(monkeypatch):
    """solve_point: a warm start whose dict is not a gait file is a failed start, and the next one runs."""
    from dataclasses import asdict

    from hzd_pin import study
    from hzd_pin.gait import gait_to_dict, load_gait

    gait = load_gait(Path(study.bundled_seeds()) / "rigid_2.0.json")
    calls = []
    monkeypatch.setattr(study, "_optimized", lambda robot, params, pt, jobs, label, init, reasons:
                        calls.append(label) or gait)
    monkeypatch.setattr(study, "_checked", lambda g, polish: (g, {"check_passed": True, "check_failures": ""}))
    (point,) = [p for p in study_points(PARAMS) if p.speed == 2.04]
    record = study.solve_point(asdict(PARAMS), asdict(point),
                               [("warm from broken", {"format": "something else"}, 2.02),
                                ("seed rigid_2.0.json", gait_to_dict(gait))])
    assert calls == ["seed rigid_2.0.json"]
    assert record["status"] == "converged" and record["reason"].startswith("warm from broken: ")
