"""The gait file: values, JSON round trip, refusals, URDF identity, and the physics verifier.

No optimizer is involved: the fixtures synthesise a *physically consistent* step by
prescribing smooth joint motions ``q_b(t)`` (sinusoids) and integrating the unactuated
coordinates ``[x, z, pitch]`` with ``solve_ivp`` from the full dynamics of the model layer
(:class:`FiveLinkRobot`, the PX -> PZ -> RY chain):

    unactuated rows of  M a + h = S^T tau + J^T F   give the root accelerations,
    actuated rows                                   give tau,

with ``F`` the compliant ground law of GAIT_FORMAT.md (implemented again here, from the
formulas, not taken from ``hzd_pin.ground``) or, on rigid ground, the constraint force of
the pinned stance foot.  The verifier rebuilds the model itself on the composite root, so
its equations-of-motion residual is a cross-check of the two models.  The synthetic step is
not periodic: periodicity is tested on copies whose first sample is set to the relabelled
last one, and with known offsets.
"""

import copy
import dataclasses
import hashlib
import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp, trapezoid

import hzd_pin
from hzd_pin import gait as gait_module
from hzd_pin.errors import GaitFormatError
from hzd_pin.gait import (
    FORMAT,
    KINEMATIC_TOLERANCE,
    MIN_SAMPLES_PER_PHASE,
    VERSION,
    Gait,
    Trajectory,
    check_urdf_matches,
    gait_from_dict,
    gait_to_dict,
    load_gait,
    resolve_urdf_path,
    robot_record,
    save_gait,
    verify_gait_physics,
)
from hzd_pin.robot import FiveLinkRobot, default_urdf_path

# ------------------------------------------------------------------ the synthetic step
G = 9.81  # m/s^2
N_PER_PHASE = MIN_SAMPLES_PER_PHASE + 1  # samples of each phase, both ends included
ODE_TOL = dict(method="DOP853", rtol=1e-11, atol=1e-12)  # dense output far below the checks
EOM_BOUND = 1e-8  # the verifier's relative EOM residual on a consistent trajectory
MAX_PHASE = 0.5  # s, integration horizon waiting for take-off / landing
T_SSP_RIGID = 0.06  # s, the rigid-ground stance is not ended by an event
T_FLIGHT_RIGID = 0.04  # s

# A springy compliant ground (little damping, so the robot rebounds into a flight phase).
COMPLIANT = {
    "kind": "compliant",
    "mu": 0.6,
    "normal": {"model": "exponential", "K": 2.0e5, "eta": 0.2, "nu": 1.2},
    "tangential": {"model": "silva", "K": 43405.0, "B": 625.0, "delta_max": 0.008},
}
RIGID = {"kind": "rigid", "mu": 0.6}

# Joint motion q_b(t) = C + A sin(W t + P), columns [hip1, hip2, knee1, knee2] (stance foot1):
# the stance thigh sweeps back, the swing thigh forward, the stance knee bends through the
# flight (lifting its foot), the swing knee extends towards the landing.
STEP_TIME = 0.2  # s, time scale of the joint motion
JOINT_C = np.array([0.0, 0.0, 0.4, 0.7])
JOINT_A = np.array([-0.2, 0.2, -0.1, 0.3])
JOINT_W = np.full(4, np.pi / STEP_TIME)
JOINT_P = np.full(4, np.pi / 2)
TOUCHDOWN_VELOCITY = (1.0, -0.8)  # m/s, root [xdot, zdot] at touchdown on compliant ground


def format_ground_force(ground, dx, dz, dx_dot, dz_dot):
    """[Fx, Fz] of GAIT_FORMAT.md's exponential normal + silva tangential laws, N."""
    if dz <= 0.0:
        return np.zeros(2)
    n, t = ground["normal"], ground["tangential"]
    fz = n["K"] * math.exp(n["eta"] * dz_dot) * dz ** n["nu"]
    fx = -(t["K"] * dx + t["B"] / t["delta_max"] * dz * dx_dot)
    return np.array([fx, fz])


def joint_motion(t):
    arg = JOINT_W * t + JOINT_P
    return JOINT_C + JOINT_A * np.sin(arg), JOINT_A * JOINT_W * np.cos(arg), -JOINT_A * JOINT_W**2 * np.sin(arg)


class Step:
    """The dynamics of the synthetic step on one robot and ground."""

    def __init__(self, robot, ground):
        self.robot = robot
        self.ground = ground
        legs = robot.legs
        self.iq = np.array([legs[0].iq_hip, legs[1].iq_hip, legs[0].iq_knee, legs[1].iq_knee])
        self.iu = np.array([0, 1, 2])

    def state(self, t, y):
        """Pinocchio q, v, and the prescribed part of a, from the root state y = [q_u, v_u]."""
        qb, vb, ab = joint_motion(t)
        q, v, a = np.zeros(7), np.zeros(7), np.zeros(7)
        q[self.iu], v[self.iu] = y[:3], y[3:]
        q[self.iq], v[self.iq], a[self.iq] = qb, vb, ab
        return q, v, a

    def sample(self, t, y, phase):
        """(q, v, a, tau, force) at a sample: root accelerations and tau from the EOM rows."""
        r, iu, iq = self.robot, self.iu, self.iq
        q, v, a = self.state(t, y)
        M, h = r.mass_matrix(q), r.nonlinear_effects(q, v)
        J = r.foot_jacobian(q, "foot1")
        if phase == "flight":
            F = np.zeros(2)
            a[iu] = np.linalg.solve(M[np.ix_(iu, iu)], -h[iu] - M[np.ix_(iu, iq)] @ a[iq])
        elif self.ground["kind"] == "compliant":
            p, pv = r.foot_position(q, "foot1"), r.foot_velocity(q, v, "foot1")
            F = format_ground_force(self.ground, p[0] - 0.0, -p[1], pv[0], -pv[1])  # touchdown at x = 0
            a[iu] = np.linalg.solve(M[np.ix_(iu, iu)], J[:, iu].T @ F - h[iu] - M[np.ix_(iu, iq)] @ a[iq])
        else:  # rigid: the foot is pinned, J a + Jdot v = 0, F the constraint force
            kkt = np.block([[M[np.ix_(iu, iu)], -J[:, iu].T], [J[:, iu], np.zeros((2, 2))]])
            rhs = np.concatenate([-h[iu] - M[np.ix_(iu, iq)] @ a[iq],
                                  -J[:, iq] @ a[iq] - r.foot_drift(q, v, "foot1")])
            sol = np.linalg.solve(kkt, rhs)
            a[iu], F = sol[:3], sol[3:]
        tau = (M @ a + h - J.T @ F)[iq]
        return q, v, a, tau, F

    def rhs(self, phase):
        def f(t, y):
            return np.concatenate([y[3:], self.sample(t, y, phase)[2][self.iu]])
        return f

    def foot_height(self, foot):
        def g(t, y):
            return self.robot.foot_position(self.state(t, y)[0], foot)[1]
        return g

    def initial_state(self):
        q, v, _ = self.state(0.0, np.zeros(6))
        q[:2] = -self.robot.foot_position(q, "foot1")  # stance foot at the origin
        if self.ground["kind"] == "compliant":
            v[:2] = TOUCHDOWN_VELOCITY
        else:
            v[:2] = -self.robot.foot_velocity(q, v, "foot1")  # stance foot at rest (v[:2] was 0)
        return np.concatenate([q[self.iu], v[self.iu]])


def synthesise_gait(robot, ground) -> Gait:
    step = Step(robot, ground)
    y0 = step.initial_state()
    if ground["kind"] == "compliant":
        take_off = step.foot_height("foot1")
        take_off.terminal, take_off.direction = True, 1
        ssp = solve_ivp(step.rhs("ssp"), (0.0, MAX_PHASE), y0, events=take_off, dense_output=True, **ODE_TOL)
        assert ssp.status == 1, "no take-off"
    else:
        ssp = solve_ivp(step.rhs("ssp"), (0.0, T_SSP_RIGID), y0, dense_output=True, **ODE_TOL)
    t_ssp = ssp.t[-1]
    landing = step.foot_height("foot2")
    landing.terminal, landing.direction = True, -1
    horizon = MAX_PHASE if ground["kind"] == "compliant" else T_FLIGHT_RIGID
    flight = solve_ivp(step.rhs("flight"), (t_ssp, t_ssp + horizon), ssp.y[:, -1], events=landing,
                       dense_output=True, **ODE_TOL)
    t_end = flight.t[-1]
    rows = []
    for phase, sol, times in (("ssp", ssp, np.linspace(0.0, t_ssp, N_PER_PHASE)),
                              ("flight", flight, np.linspace(t_ssp, t_end, N_PER_PHASE))):
        for t in times:
            rows.append((t, phase) + step.sample(t, sol.sol(t), phase))
    t, phase, q, v, a, tau, force = (np.array(col) for col in zip(*rows))
    step_length = float(robot.com(q[-1])[0] - robot.com(q[0])[0])
    trajectory = Trajectory(t=t, phase=phase, q=q, v=v, a=a, tau=tau, force=force)
    return Gait(
        robot=robot_record(robot, "foot1"),
        ground=ground,
        speed=step_length / t_end,
        step_length=step_length,
        t_ssp=float(t_ssp),
        t_flight=float(t_end - t_ssp),
        cost_of_transport=cost_of_transport(trajectory, step.iq, robot.total_mass, step_length),
        floquet={"multipliers": [[0.5, 0.25], [0.5, -0.25], [-0.1, 0.0]], "max_abs": math.hypot(0.5, 0.25),
                 "method": "synthetic test fixture"},
        parameters={"alpha_ssp": np.zeros((4, 7)).tolist(), "alpha_flight": np.ones((4, 7)).tolist(),
                    "note": "synthetic: not a controller"},
        solver={"optimizer": "none", "max_floquet": 0.9, "iterations": 0, "wall_time": 0.0,
                "constraint_violation": 0.0, "package_version": hzd_pin.__version__},
        trajectory=trajectory,
    )


def cost_of_transport(traj, iv, mass, step_length):
    """eq. (17) by the trapezoid rule: positive work of each joint, summed, / (m g L)."""
    power = np.maximum(traj.tau * traj.v[:, iv], 0.0)
    work = sum(trapezoid(power[sl], traj.t[sl], axis=0).sum() for sl in traj.phase_slices().values())
    return float(work / (mass * G * step_length))


def relabel(robot, x):
    """Swap the two legs' joint entries of q or v (independent of hzd_pin.gait)."""
    legs = robot.legs
    y = np.array(x, dtype=float)
    for a, b in ((legs[0].iq_hip, legs[1].iq_hip), (legs[0].iq_knee, legs[1].iq_knee)):
        y[a], y[b] = x[b], x[a]
    return y


def replace_samples(gait, **changes):
    """A copy of ``gait`` with trajectory arrays edited: changes = {key: (index, new_value)}."""
    arrays = {}
    for key, (index, value) in changes.items():
        arr = np.array(getattr(gait.trajectory, key))
        arr[index] = value
        arrays[key] = arr
    return dataclasses.replace(gait, trajectory=dataclasses.replace(gait.trajectory, **arrays))


@pytest.fixture(scope="module")
def robot():
    return FiveLinkRobot()


@pytest.fixture(scope="module")
def compliant_gait(robot):
    return synthesise_gait(robot, COMPLIANT)


@pytest.fixture(scope="module")
def rigid_gait(robot):
    return synthesise_gait(robot, RIGID)


@pytest.fixture(scope="module")
def compliant_report(compliant_gait):
    return verify_gait_physics(compliant_gait)


# --------------------------------------------------------------------- values
def test_trajectory_masks_slices_and_read_only_arrays(compliant_gait):
    traj = compliant_gait.trajectory
    n = traj.n_samples
    assert n == 2 * N_PER_PHASE
    assert traj.ssp.sum() == traj.flight.sum() == N_PER_PHASE
    assert not (traj.ssp & traj.flight).any() and (traj.ssp | traj.flight).all()
    slices = traj.phase_slices()
    assert slices == {"ssp": slice(0, N_PER_PHASE), "flight": slice(N_PER_PHASE, n)}
    assert (traj.phase[slices["flight"]] == "flight").all()
    for key in ("t", "q", "v", "a", "tau", "force"):
        arr = getattr(traj, key)
        assert arr.dtype == np.float64 and not arr.flags.writeable
    assert traj.q.shape == (n, 7) and traj.tau.shape == (n, 4) and traj.force.shape == (n, 2)
    with pytest.raises(ValueError):
        traj.q[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        traj.t = traj.t


def test_trajectory_refuses_ssp_after_flight(compliant_gait):
    traj = compliant_gait.trajectory
    phase = np.array(traj.phase)
    phase[-1] = "ssp"
    with pytest.raises(GaitFormatError, match=r"'ssp' again after 'flight'"):
        dataclasses.replace(traj, phase=phase)


def test_gait_refuses_extra_key_that_shadows_a_field(compliant_gait):
    with pytest.raises(GaitFormatError, match=r"repeats the format's own key 'speed'"):
        dataclasses.replace(compliant_gait, extra={"speed": 3.0})


# ------------------------------------------------------------------ round trip
def test_save_load_round_trip_is_bitwise(tmp_path, compliant_gait):
    special = [0.1 + 0.2, -0.0, 5e-324, 1e-310, 1.7976931348623157e308, 2.0**-1074, 1 / 3]
    gait = dataclasses.replace(compliant_gait, parameters={**compliant_gait.parameters, "special": special})
    gait = replace_samples(gait, q=((3, 6), -0.0), v=((5, 2), 1 / 3))
    path = save_gait(gait, tmp_path / "gait.json")
    loaded = load_gait(path)
    assert loaded == gait
    for key in ("t", "q", "v", "a", "tau", "force"):
        assert getattr(loaded.trajectory, key).tobytes() == getattr(gait.trajectory, key).tobytes(), key
    assert np.array(loaded.parameters["special"]).tobytes() == np.array(special).tobytes()
    assert math.copysign(1.0, loaded.trajectory.q[3, 6]) == -1.0
    # Writing what was read gives the same bytes.
    again = save_gait(loaded, tmp_path / "again.json")
    assert again.read_bytes() == path.read_bytes()


def test_file_is_utf8_json_with_format_and_version_first(tmp_path, compliant_gait):
    gait = dataclasses.replace(compliant_gait, solver={**compliant_gait.solver, "optimizer": "IPOPT – µ-strategy"})
    path = save_gait(gait, tmp_path / "gait.json")
    text = path.read_bytes().decode("utf-8")
    assert text.startswith('{\n  "format": "hzd-pin.gait",\n  "version": 1,\n')
    assert text.endswith("}\n")
    data = json.loads(text)
    assert list(data)[:2] == ["format", "version"]
    assert list(data) == ["format", "version", "robot", "ground", "speed", "step_length", "t_ssp", "t_flight",
                          "cost_of_transport", "floquet", "parameters", "solver", "trajectory"]
    assert list(data["trajectory"]) == ["t", "phase", "q", "v", "a", "tau", "force"]
    assert data["solver"]["optimizer"] == "IPOPT – µ-strategy"
    assert len(data["trajectory"]["q"]) == gait.trajectory.n_samples and len(data["trajectory"]["q"][0]) == 7
    assert data == gait_to_dict(gait)
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask  # like open(): readable by others


def test_dict_round_trip(compliant_gait):
    d = gait_to_dict(compliant_gait)
    assert d["format"] == FORMAT and d["version"] == VERSION
    assert gait_from_dict(d) == compliant_gait
    assert gait_from_dict(json.loads(json.dumps(d))) == compliant_gait


def test_unknown_keys_round_trip_untouched(tmp_path, compliant_gait):
    d = gait_to_dict(compliant_gait)
    d["provenance"] = {"machine": "lab-3", "seeds": [1, 2, 3], "nested": {"x": None, "ok": True}}
    d["zzz_note"] = "added by a newer writer"
    d["trajectory"]["com"] = [[0.1, 0.7]] * compliant_gait.trajectory.n_samples
    d["robot"]["mass_kg"] = 15.04
    d["ground"]["name"] = "springy"
    d["floquet"]["trivial"] = [1.0, 0.0]
    path = tmp_path / "newer.json"
    path.write_text(json.dumps(d), encoding="utf-8")
    loaded = load_gait(path)
    assert loaded.extra == {"provenance": d["provenance"], "zzz_note": d["zzz_note"]}
    assert loaded.trajectory.extra == {"com": d["trajectory"]["com"]}
    out = save_gait(loaded, tmp_path / "rewritten.json")
    assert json.loads(out.read_text(encoding="utf-8")) == d


# ------------------------------------------------------------------ atomicity
@pytest.mark.parametrize("exc_type", [RuntimeError, KeyboardInterrupt])
def test_failing_write_leaves_no_file_and_no_temp_file(tmp_path, monkeypatch, compliant_gait, exc_type):
    target = tmp_path / "gait.json"
    real_dumps = json.dumps
    calls = {"n": 0, "temp_files_at_failure": None}

    def failing_dumps(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5000:  # mid-way through the trajectory
            calls["temp_files_at_failure"] = [p.name for p in tmp_path.iterdir()]
            raise exc_type("disk full (simulated)")
        return real_dumps(*args, **kwargs)

    monkeypatch.setattr(gait_module.json, "dumps", failing_dumps)
    with pytest.raises(exc_type):
        save_gait(compliant_gait, target)
    assert calls["temp_files_at_failure"] and calls["temp_files_at_failure"][0].endswith(".tmp")
    assert list(tmp_path.iterdir()) == []


def test_failing_write_keeps_the_existing_file(tmp_path, monkeypatch, compliant_gait):
    target = save_gait(compliant_gait, tmp_path / "gait.json")
    before = target.read_bytes()
    other = dataclasses.replace(compliant_gait, speed=2.0 * compliant_gait.speed)
    monkeypatch.setattr(gait_module.json, "dumps", lambda *a, **k: (_ for _ in ()).throw(OSError("no space")))
    with pytest.raises(OSError):
        save_gait(other, target)
    monkeypatch.undo()
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["gait.json"]

    monkeypatch.setattr(gait_module.os, "replace", lambda *a: (_ for _ in ()).throw(OSError("cross-device")))
    with pytest.raises(OSError, match="cross-device"):
        save_gait(other, target)
    monkeypatch.undo()
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["gait.json"]


def test_gait_holds_json_values_only(compliant_gait):
    gait = dataclasses.replace(compliant_gait, parameters={"alpha": np.eye(2), "n": np.int64(3), "pair": (1, 2.5)})
    assert gait.parameters == {"alpha": [[1.0, 0.0], [0.0, 1.0]], "n": 3, "pair": [1, 2.5]}
    assert type(gait.parameters["n"]) is int
    with pytest.raises(GaitFormatError, match=r"'parameters.alpha\[0\]\[1\]' is nan; JSON has no NaN/inf"):
        dataclasses.replace(compliant_gait, parameters={"alpha": [[1.0, float("nan")]]})
    with pytest.raises(GaitFormatError, match=r"'solver.callback' is a function, not a JSON value"):
        dataclasses.replace(compliant_gait, solver={"callback": lambda: None})
    with pytest.raises(GaitFormatError, match=r"'extra' keys must be strings \(JSON object keys\), got 1"):
        dataclasses.replace(compliant_gait, extra={1: "one"})


def test_save_refuses_nan_put_in_after_construction_and_writes_nothing(tmp_path, compliant_gait):
    gait = dataclasses.replace(compliant_gait, parameters={"alpha": [[1.0, 2.0]]})
    gait.parameters["alpha"][0][1] = float("inf")  # the dict fields stay mutable
    with pytest.raises(GaitFormatError, match=r"cannot write 'parameters.alpha\[0\]\[1\]' = inf: JSON has no NaN"):
        save_gait(gait, tmp_path / "gait.json")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ refusals
def _drop_flight_samples(d, keep):
    n_ssp = d["trajectory"]["phase"].count("ssp")
    for key in ("t", "phase", "q", "v", "a", "tau", "force"):
        d["trajectory"][key] = d["trajectory"][key][: n_ssp + keep]


def _swap_times(d):
    t = d["trajectory"]["t"]
    t[10], t[11] = t[11], t[10]


def _delete(*paths):
    def mutate(d):
        for path in paths:
            obj = d
            *parents, last = path.split(".")
            for p in parents:
                obj = obj[p]
            del obj[last]
    return mutate


def _set(path, value):
    def mutate(d):
        obj = d
        *parents, last = path.split(".")
        for p in parents:
            obj = obj[p]
        obj[last] = value(obj[last]) if callable(value) else value
    return mutate


REFUSALS = [
    (_set("format", "foo"), r"{path} is a 'foo' file, not an hzd-pin.gait file$"),
    (_delete("format"), r"{path} is not an hzd-pin.gait file \(it has no 'format' key\)$"),
    (_set("version", 2), r"{path} is hzd-pin.gait version 2; this hzd-pin reads version 1; upgrade hzd-pin"),
    (_set("version", 0), r"{path} is hzd-pin.gait version 0; this hzd-pin reads version 1$"),
    (_set("version", True), r"{path} is hzd-pin.gait version True; this hzd-pin reads version 1$"),
    (_delete("speed"), r"{path}: missing key 'speed' \(required by hzd-pin.gait version 1\)$"),
    (_delete("t_flight", "trajectory.tau", "robot.urdf_sha256"),
     r"{path}: missing keys 't_flight', 'trajectory.tau', 'robot.urdf_sha256'"),
    (_delete("floquet.method", "ground.mu"), r"{path}: missing keys 'floquet.method', 'ground.mu'"),
    (_set("trajectory.q", lambda q: [row[:6] for row in q]),
     r"{path}: 'trajectory.q' has shape \(402, 6\); expected \(N, 7\) = \(402, 7\)$"),
    (_set("trajectory.force", lambda f: [row + [0.0] for row in f]),
     r"{path}: 'trajectory.force' has shape \(402, 3\); expected \(N, 2\) = \(402, 2\)$"),
    (_set("trajectory.tau", lambda tau: tau[:-1]),
     r"{path}: 'trajectory.tau' has shape \(401, 4\); expected \(N, 4\) = \(402, 4\)$"),
    (_set("trajectory.v", lambda v: [v[0][:3]] + v[1:]), r"{path}: 'trajectory.v' is not a rectangular array"),
    (_set("trajectory.a", lambda a: [[str(x) for x in a[0]]] + a[1:]), r"{path}: 'trajectory.a' must hold numbers"),
    (_set("trajectory.phase", lambda p: p[:5] + ["stance"] + p[6:]),
     r"{path}: 'trajectory.phase' has 'stance' at sample 5; expected 'ssp' or 'flight'$"),
    (lambda d: _drop_flight_samples(d, MIN_SAMPLES_PER_PHASE - 1),
     r"{path}: 'trajectory' has 199 'flight' samples; the format needs >= 200 per phase"),
    (_swap_times, r"{path}: 'trajectory.t' decreases at sample 11 \(.* s -> .* s\); it must be non-decreasing$"),
    (_set("ground.kind", "sand"), r"{path}: 'ground.kind' must be one of compliant, rigid, got 'sand'$"),
    (_set("ground.normal", lambda n: {**n, "K": -1.0}), r"{path}: 'ground': .*normal.K must be > 0"),
    (_set("robot.joint_names", ["hip1", "hip2", "knee1"]), r"{path}: 'robot.joint_names' must list 4 distinct"),
    (_set("speed", "fast"), r"{path}: 'speed' must be a finite number, got 'fast'$"),
    (_set("t_ssp", 0.0), r"{path}: 't_ssp' must be > 0 s, got 0.0$"),
    (_set("floquet.multipliers", [[1.0]]), r"{path}: 'floquet.multipliers' must be a list of \[re, im\] pairs"),
]


@pytest.mark.parametrize("mutate, message", REFUSALS, ids=[m for _, m in REFUSALS])
def test_load_refuses_malformed_gait_in_one_line(tmp_path, compliant_gait, mutate, message):
    d = copy.deepcopy(gait_to_dict(compliant_gait))
    mutate(d)
    path = tmp_path / "gait.json"
    path.write_text(json.dumps(d), encoding="utf-8")
    with pytest.raises(GaitFormatError) as info:
        load_gait(path)
    text = str(info.value)
    assert "\n" not in text
    assert re.match(message.format(path=re.escape(str(path))), text), text


@pytest.mark.parametrize("content, message", [
    (b'{\n  "format": "hzd-pin.gait",\n  "version": 1\n  "robot": {}\n}\n',
     r"{path}: not a JSON file \(line 4: Expecting ',' delimiter\)$"),
    (b"", r"{path}: not a JSON file \(line 1: Expecting value\)$"),
    (b'{"format": "hzd-pin.gait", "version": 1, "speed": NaN}',
     r"{path}: not a JSON file \(NaN is not a JSON number\)$"),
    (b'{"format": "hzd-pin.gait"}\xff', r"{path}: not a UTF-8 text file \(byte 26\)"),
    (b"[1, 2, 3]", r"{path} is not an hzd-pin.gait file \(its top level is a JSON array, not an object\)$"),
])
def test_load_refuses_non_json(tmp_path, content, message):
    path = tmp_path / "gait.json"
    path.write_bytes(content)
    with pytest.raises(GaitFormatError) as info:
        load_gait(path)
    assert "\n" not in str(info.value)
    assert re.match(message.format(path=re.escape(str(path))), str(info.value)), str(info.value)


def test_load_refuses_missing_file(tmp_path):
    with pytest.raises(GaitFormatError, match=r"nope.json: cannot read gait file: No such file"):
        load_gait(tmp_path / "nope.json")


# ------------------------------------------------------------------ robot record / URDF identity
def test_robot_record(robot, tmp_path):
    record = robot_record(robot, "foot1")
    assert record == {
        "urdf": "robot/five_link.urdf",
        "urdf_sha256": hashlib.sha256(default_urdf_path().read_bytes()).hexdigest(),
        "stance_foot": "foot1",
        "swing_foot": "foot2",
        "joint_names": ["hip1", "hip2", "knee1", "knee2"],
    }
    other = robot_record(robot, "foot2")
    assert (other["stance_foot"], other["swing_foot"]) == ("foot2", "foot1")
    assert other["joint_names"] == ["hip2", "hip1", "knee2", "knee1"]
    outside = robot_record(robot, project_root=tmp_path)
    assert outside["urdf"] == default_urdf_path().resolve().as_posix()
    with pytest.raises(ValueError, match=r"unknown stance foot 'foot3'; valid: foot1, foot2"):
        robot_record(robot, "foot3")


def test_urdf_sha256_check(compliant_gait, robot, tmp_path):
    check_urdf_matches(compliant_gait, robot)
    check_urdf_matches(compliant_gait, default_urdf_path())
    edited = tmp_path / "five_link.urdf"
    edited.write_bytes(default_urdf_path().read_bytes().replace(b"7.0", b"7.5", 1))
    with pytest.raises(GaitFormatError, match=r"five_link.urdf does not match the gait: the gait was made for "
                                              r"another robot") as info:
        check_urdf_matches(compliant_gait, edited)
    assert str(tmp_path) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(GaitFormatError, match="another robot"):
        verify_gait_physics(compliant_gait, robot=FiveLinkRobot(edited))


def test_verifier_refuses_a_gait_it_cannot_check(compliant_gait, tmp_path):
    moved = dataclasses.replace(compliant_gait, robot={**compliant_gait.robot, "urdf": "robot/moved.urdf"})
    with pytest.raises(GaitFormatError, match=r"the gait's URDF robot/moved.urdf is not found"):
        verify_gait_physics(moved)
    assert verify_gait_physics(compliant_gait, project_root=default_urdf_path().parent.parent).eom_residual < EOM_BOUND
    names = ["hip1", "hip2", "knee1", "ankle1"]
    wrong = dataclasses.replace(compliant_gait, robot={**compliant_gait.robot, "joint_names": names})
    with pytest.raises(GaitFormatError, match=r"'robot.joint_names': 'ankle1' is not a 1-DoF joint of URDF"):
        verify_gait_physics(wrong)


# ------------------------------------------------------------------ physics verifier
def test_verifier_passes_consistent_compliant_trajectory(compliant_gait, compliant_report):
    rep = compliant_report
    assert rep.ground_kind == "compliant" and rep.n_samples == 2 * N_PER_PHASE
    assert rep.weight == pytest.approx(15.04 * G)
    assert rep.eom_residual < EOM_BOUND
    assert rep.ground_law_residual < 1e-6  # N
    assert rep.stance_foot_speed is None
    assert rep.flight_force == 0.0
    assert rep.ground_penetration < 1e-12 and rep.event_height < 1e-12
    assert rep.min_normal_force >= 0.0
    assert rep.timing_residual == 0.0 and rep.speed_residual < 1e-15 and rep.step_length_residual < 1e-12
    assert rep.kinematic_residual < KINEMATIC_TOLERANCE
    assert rep.cost_of_transport_residual < 1e-12
    # The synthetic step is not periodic, and its foot slips at take-off (Silva's tangential
    # spring still pulls when Fz -> 0): exactly these checks fail.
    failing = {line.split(":")[0] for line in rep.failures()}
    assert failing == {"friction cone (|Fx| - mu Fz)", "periodicity of q", "periodicity of v"}
    assert not rep.passed()


def test_verifier_margins_equal_hand_computation(compliant_gait, compliant_report):
    F = compliant_gait.trajectory.force[compliant_gait.trajectory.ssp]
    assert compliant_report.min_normal_force == F[:, 1].min()
    assert compliant_report.friction_margin == pytest.approx((np.abs(F[:, 0]) - 0.6 * F[:, 1]).max(), rel=1e-14)
    assert F[:, 1].max() > 500.0  # a real stance: peak force above 3 body weights


def test_verifier_uses_own_model_with_robot_or_path(compliant_gait, compliant_report, robot):
    by_robot = verify_gait_physics(compliant_gait, robot=robot)
    by_path = verify_gait_physics(compliant_gait, robot=default_urdf_path())
    assert by_robot == by_path == compliant_report


def test_verifier_detects_torque_perturbation(compliant_gait, robot):
    k = 150
    tau = compliant_gait.trajectory.tau[k] + np.array([0.0, 1e-3, 0.0, 0.0])  # 1e-3 N m on the swing hip
    rep = verify_gait_physics(replace_samples(compliant_gait, tau=(k, tau)))
    q, v, a = (getattr(compliant_gait.trajectory, key)[k] for key in "qva")
    scale = max(np.abs(robot.mass_matrix(q) @ a).max(), np.abs(robot.nonlinear_effects(q, v)).max(), 1.0)
    assert rep.eom_worst_sample == k
    assert rep.eom_residual == pytest.approx(1e-3 / scale, rel=1e-4)
    assert rep.eom_residual > 100 * EOM_BOUND
    assert "equations of motion" in rep.failures()[0]


def test_verifier_detects_altered_force(compliant_gait, compliant_report):
    k = 60  # mid-stance
    force = compliant_gait.trajectory.force[k] + np.array([1.0, 0.0])
    rep = verify_gait_physics(replace_samples(compliant_gait, force=(k, force)))
    assert rep.eom_worst_sample == k and rep.eom_residual > 100 * EOM_BOUND
    assert rep.ground_law_residual == pytest.approx(1.0, abs=1e-6)
    flight_k = compliant_gait.trajectory.n_samples - 10
    rep = verify_gait_physics(replace_samples(compliant_gait, force=(flight_k, [0.0, 2.0])))
    assert rep.flight_force == 2.0 and rep.eom_worst_sample == flight_k


def test_ground_law_check_flags_force_of_another_law(compliant_gait):
    """A consistent trajectory (EOM holds) whose forces are not the declared ground's."""
    stiffer = copy.deepcopy(COMPLIANT)
    stiffer["normal"]["K"] *= 1.01
    rep = verify_gait_physics(dataclasses.replace(compliant_gait, ground=stiffer))
    assert rep.eom_residual < EOM_BOUND
    peak = compliant_gait.trajectory.force[:, 1].max()
    assert rep.ground_law_residual == pytest.approx(0.01 * peak, rel=1e-6)
    assert any(line.startswith("ground law") for line in rep.failures())
    # Declared rigid, the same trajectory moves its stance foot: caught too.
    rep = verify_gait_physics(dataclasses.replace(compliant_gait, ground=RIGID))
    assert rep.ground_law_residual is None and rep.stance_foot_speed > 0.5


def _made_periodic(gait, robot, impact):
    """``gait`` with its first sample set to the relabelled (post-impact) last sample."""
    q_end, v_end = gait.trajectory.q[-1], gait.trajectory.v[-1]
    if impact:  # v+ = v- - M^-1 J^T (J M^-1 J^T)^-1 J v-, landing foot2 (the chain model)
        M, J = robot.mass_matrix(q_end), robot.foot_jacobian(q_end, "foot2")
        MJ = np.linalg.solve(M, J.T)
        v_end = v_end - MJ @ np.linalg.solve(J @ MJ, J @ v_end)
        assert np.abs(robot.foot_velocity(q_end, v_end, "foot2")).max() < 1e-12
    q0 = relabel(robot, q_end)
    q0[0] -= gait.step_length
    return replace_samples(gait, q=(0, q0), v=(0, relabel(robot, v_end)))


def test_periodicity_zero_and_known_offsets_compliant(compliant_gait, robot):
    periodic = _made_periodic(compliant_gait, robot, impact=False)
    rep = verify_gait_physics(periodic)
    assert rep.periodicity_q == 0.0 and rep.periodicity_v == 0.0
    shifted = replace_samples(periodic, q=((0, 2), periodic.trajectory.q[0, 2] + 1e-4),
                              v=((0, 4), periodic.trajectory.v[0, 4] - 2e-3))
    rep = verify_gait_physics(shifted)
    assert rep.periodicity_q == pytest.approx(1e-4, rel=1e-9)
    assert rep.periodicity_v == pytest.approx(2e-3, rel=1e-9)
    # The legs' joint angles differ at the end of the step: the check really swaps them.
    q_end = compliant_gait.trajectory.q[-1]
    assert np.abs(q_end[[3, 4]] - q_end[[5, 6]]).max() > 0.1


def test_rigid_ground_stance_and_impact(rigid_gait, robot):
    rep = verify_gait_physics(rigid_gait)
    assert rep.ground_kind == "rigid" and rep.ground_law_residual is None
    assert rep.eom_residual < EOM_BOUND
    assert rep.stance_foot_speed < 1e-8
    assert rep.min_normal_force > 0.0
    periodic = _made_periodic(rigid_gait, robot, impact=True)
    rep = verify_gait_physics(periodic)
    assert rep.periodicity_q == 0.0 and rep.periodicity_v < 1e-10  # the composite model's impact
    # The same samples on compliant ground get no impact: the residual is the velocity jump.
    as_compliant = dataclasses.replace(periodic, ground=COMPLIANT)
    jump = np.abs(periodic.trajectory.v[0] - relabel(robot, rigid_gait.trajectory.v[-1])).max()
    assert jump > 0.1
    assert verify_gait_physics(as_compliant).periodicity_v == pytest.approx(jump, rel=1e-12)


def test_timing_speed_and_cost_of_transport_checks(compliant_gait):
    rep = verify_gait_physics(dataclasses.replace(compliant_gait, t_ssp=compliant_gait.t_ssp + 1e-3))
    assert rep.timing_residual == pytest.approx(1e-3, rel=1e-9)
    assert rep.speed_residual > 1e-3
    rep = verify_gait_physics(dataclasses.replace(compliant_gait, speed=compliant_gait.speed + 0.01))
    assert rep.speed_residual == pytest.approx(0.01, rel=1e-9)
    rep = verify_gait_physics(dataclasses.replace(compliant_gait, step_length=compliant_gait.step_length * 1.1))
    assert rep.step_length_residual == pytest.approx(0.1 * compliant_gait.step_length, rel=1e-9)
    cot = compliant_gait.cost_of_transport
    rep = verify_gait_physics(dataclasses.replace(compliant_gait, cost_of_transport=1.1 * cot))
    assert rep.cost_of_transport_residual == pytest.approx(0.1 / 1.1, rel=1e-9)
    assert any(line.startswith("cost of transport") for line in rep.failures())


def test_kinematic_check_detects_velocities_that_do_not_integrate(compliant_gait):
    flight = compliant_gait.trajectory.flight
    v = np.array(compliant_gait.trajectory.v)
    v[flight] *= 1.01
    traj = dataclasses.replace(compliant_gait.trajectory, v=v)
    rep = verify_gait_physics(dataclasses.replace(compliant_gait, trajectory=traj))
    assert rep.kinematic_residual > 10 * KINEMATIC_TOLERANCE


# ------------------------------------------------------------------ controller parameters
BUNDLED_GAITS = default_urdf_path().parent.parent / "gaits"


@pytest.mark.parametrize("edit, message", [
    (lambda p: p.update(alpha_ssp=p["alpha_ssp"][:2]), r"'parameters.alpha_ssp' has shape \(2, 7\); expected \(4, 7\)"),
    (lambda p: p.update(alpha_flight=[[0.0, 1.0, 2.0]] * 4), r"'parameters.alpha_flight' has shape \(4, 3\)"),
    (lambda p: p.update(alpha_ssp=[["a"] * 7] * 4), r"'parameters.alpha_ssp' must be an array of numbers"),
    (lambda p: p.update(xi_ssp=[1.0]), r"'parameters.xi_ssp' has shape \(1,\); expected \(2,\)"),
    (lambda p: p.update(xi_flight=[p["xi_flight"][0]] * 2), r"'parameters.xi_flight': phase span .* is too small"),
    (lambda p: p.update(z_ssp_plus=p["z_ssp_plus"][:3]), r"'parameters.z_ssp_plus' has shape \(3,\); expected \(6,\)"),
    (lambda p: p.pop("z_flight_plus"), r"'parameters' lacks z_flight_plus: cannot rebuild the controller"),
    (lambda p: p.update(bezier_degree=5), r"'parameters.bezier_degree' is 5; this hzd-pin uses degree 6"),
])
def test_controller_parameters_refuse_a_malformed_controller(edit, message):
    """Every command that rebuilds the controller (check, polish, simulate, optimize --init)
    reads it through controller_parameters: a wrong shape, a non-number, a phase
    normalisation of no length, a missing key or another Bezier degree is one GaitFormatError naming the key."""
    from hzd_pin.gait import controller_parameters

    gait = load_gait(BUNDLED_GAITS / "compliant_2.0.json")
    good = controller_parameters(gait)
    assert good.alpha_ssp.shape == (4, 7) and good.z_ssp_plus.shape == (6,) and good.z_flight_plus.shape == (6,)
    assert controller_parameters(load_gait(BUNDLED_GAITS / "rigid_2.0.json")).z_ssp_plus.shape == (2,)
    parameters = copy.deepcopy(gait.parameters)
    edit(parameters)
    with pytest.raises(GaitFormatError, match=message) as info:
        controller_parameters(dataclasses.replace(gait, parameters=parameters))
    assert "\n" not in str(info.value)


def test_a_gait_problem_from_a_bad_solver_record_or_speed_is_a_format_error():
    from hzd_pin.check import problem_of_gait

    gait = load_gait(BUNDLED_GAITS / "rigid_2.0.json")
    with pytest.raises(GaitFormatError, match=r"'solver.max_floquet' must be a number or null, got 'x'"):
        problem_of_gait(dataclasses.replace(gait, solver={**gait.solver, "max_floquet": "x"}))
    with pytest.raises(GaitFormatError, match=r"speed must be in \[0.3, 6\] m/s, got -2.0"):
        problem_of_gait(dataclasses.replace(gait, speed=-2.0))


def test_the_bundled_urdf_is_found_without_a_checkout(tmp_path):
    """A non-editable install has no repository root: a gait's relative robot.urdf is then looked
    for in the installed package, which ships the bundled robot (its SHA-256 is still checked)."""
    gait = load_gait(BUNDLED_GAITS / "rigid_2.0.json")
    found = resolve_urdf_path(gait, project_root=tmp_path)  # no robot/ folder there
    assert found == Path(hzd_pin.__file__).resolve().parent / "robot" / "five_link.urdf"
    check_urdf_matches(gait, found)


def test_a_gait_prints_as_a_summary():
    """repr(gait) is one line (the dataclass's own printed all 800 trajectory samples)."""
    text = repr(load_gait(BUNDLED_GAITS / "compliant_2.0.json"))
    assert text.startswith("Gait(compliant ground, 2 m/s, CoT 0.17") and text.endswith("800 samples)")
    assert "\n" not in text and len(text) < 200
