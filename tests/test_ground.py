"""Tests of hzd_pin.ground: contact laws (eqs. 1a, 1b, 2, Hertz), grounds, dict and TOML I/O."""

import json
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hzd_pin.errors import GroundModelError
from hzd_pin.ground import (
    NORMAL_LAWS,
    PEAT_B_X,
    PEAT_B_Z,
    PEAT_DELTA_MAX,
    PEAT_K_X,
    PEAT_K_Z,
    PEAT_MU,
    RUNNER_MASS,
    TANGENTIAL_LAWS,
    CompliantGround,
    ExponentialNormal,
    HertzNormal,
    RigidGround,
    SilvaNormal,
    SilvaTangential,
    available_grounds,
    describe_ground,
    ground_from_dict,
    load_ground,
    nominal_delta_max,
    peat_silva,
    save_ground_toml,
)

SILVA_N = SilvaNormal(K=PEAT_K_Z, B=PEAT_B_Z, delta_max=PEAT_DELTA_MAX)
SILVA_T = SilvaTangential(K=PEAT_K_X, B=PEAT_B_X, delta_max=PEAT_DELTA_MAX)
EXP_N = ExponentialNormal(K=1.1e5, eta=1.56, nu=1.143)
HERTZ_N = HertzNormal(K=6.2e5)
NORMALS = [SILVA_N, EXP_N, HERTZ_N, ExponentialNormal(K=3e4, eta=0.0, nu=1.0), HertzNormal(K=5e4, nu=2.0)]
EXP_GROUND = CompliantGround("peat_exp", 0.6, EXP_N, SILVA_T)

PEAT_SILVA_TOML = """\
name = "peat"
kind = "compliant"
mu = 0.6

[normal]
model = "silva"
K = 56840.0
B = 715.0
delta_max = 0.008

[tangential]
model = "silva"
K = 43405.0
B = 625.0
delta_max = 0.008
"""


# ------------------------------------------------------------------------ shared FD helper
def central_fd_jacobian(f, x, rel_step=1e-6, abs_step=1e-9):
    """Central finite-difference Jacobian of ``f: R^n -> R^m`` at ``x`` (shape (m, n))."""
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        h = max(abs(x[i]) * rel_step, abs_step)
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        cols.append((np.atleast_1d(f(xp)) - np.atleast_1d(f(xm))) / (2 * h))
    return np.stack(cols, axis=-1)


def assert_jacobian_matches_fd(f, x, analytic, rtol=1e-6, atol_scale=1e-7):
    """Analytic Jacobian ``analytic`` (m, n) equals the central FD of ``f`` at ``x``.

    ``atol`` is relative to the largest entry so that structurally zero entries pass.
    """
    numeric = central_fd_jacobian(f, x)
    analytic = np.atleast_2d(np.asarray(analytic, dtype=float))
    scale = max(np.max(np.abs(numeric)), 1.0)
    np.testing.assert_allclose(analytic, numeric, rtol=rtol, atol=atol_scale * scale)


def random_contact_points(n, seed):
    """``n`` in-contact points ``(dx, dz, dx_dot, dz_dot)``: dz in [0.1, 20] mm (log-uniform)."""
    rng = np.random.default_rng(seed)
    dz = 10 ** rng.uniform(-4, math.log10(0.02), n)
    return np.column_stack([rng.uniform(-5e-3, 5e-3, n), dz, rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)])


# ------------------------------------------------------------------------ laws: values
def test_silva_normal_hand_value():
    # dz = delta_max/2, so B/delta_max**0.9 * dz**0.9 = B * 0.5**0.9 = 715 * 0.5358867313 N s/m
    # Fz = 56840 * 0.004 + 715 * 0.5358867313 * 0.3 = 227.36 + 114.9477 = 342.3077 N
    assert SILVA_N(0.004, 0.3) == pytest.approx(342.3077, abs=1e-3)
    # static: Fz = K dz = 56840 * 0.001 = 56.84 N
    assert SILVA_N(0.001, 0.0) == pytest.approx(56.84)


def test_exponential_normal_hand_value():
    # Fz = 1e5 * exp(2 * 0.5) * 0.01**1.5 = 1e5 * e * 1e-3 = 100 e = 271.828 N
    law = ExponentialNormal(K=1e5, eta=2.0, nu=1.5)
    assert law(0.01, 0.5) == pytest.approx(100 * math.e, rel=1e-12)
    # rebound: 1e5 * exp(2 * -0.5) * 1e-3 = 100 / e = 36.788 N
    assert law(0.01, -0.5) == pytest.approx(100 / math.e, rel=1e-12)


def test_hertz_normal_hand_value():
    # 0.0004**1.5 = 0.0004 * 0.02 = 8e-6 m**1.5; Fz = 2e5 * 8e-6 = 1.6 N, independent of the rate
    law = HertzNormal(K=2e5)
    assert law.nu == 1.5
    assert law(0.0004) == pytest.approx(1.6, rel=1e-12)
    assert law(0.0004, 3.0) == pytest.approx(1.6, rel=1e-12)


def test_silva_tangential_hand_value():
    # K dx = 43405 * 0.002 = 86.81 N; B/delta_max dz dx_dot = 625/0.008 * 0.004 * (-0.1) = -31.25 N
    # Fx = -(86.81 - 31.25) = -55.56 N (restoring: opposes dx > 0)
    assert SILVA_T(0.002, 0.004, -0.1) == pytest.approx(-55.56, abs=1e-9)
    assert SILVA_T(-0.002, 0.004, 0.0) == pytest.approx(86.81)


def test_compliant_ground_force_combines_laws():
    fx, fz = EXP_GROUND.force(0.002, 0.004, -0.1, 0.3)
    assert fx == pytest.approx(SILVA_T(0.002, 0.004, -0.1))
    assert fz == pytest.approx(EXP_N(0.004, 0.3))


@pytest.mark.parametrize("dz", [0.0, -1e-9, -1e-3, -1.0])
@pytest.mark.parametrize("law", NORMALS, ids=lambda law: f"{law.model}")
def test_normal_force_zero_out_of_contact(law, dz):
    for dz_dot in (-50.0, 0.0, 50.0):
        assert law(dz, dz_dot) == 0.0
        assert all(p == 0.0 for p in law.partials(dz, dz_dot))


@pytest.mark.parametrize("dz", [0.0, -1e-9, -1e-3, -1.0])
def test_tangential_force_zero_out_of_contact(dz):
    for dx, dx_dot in ((0.01, 5.0), (-0.01, -5.0), (0.0, 0.0)):
        assert SILVA_T(dx, dz, dx_dot) == 0.0
        assert all(p == 0.0 for p in SILVA_T.partials(dx, dz, dx_dot))
    assert np.all(EXP_GROUND.force(0.01, dz, 1.0, -1.0) == (0.0, 0.0))
    assert np.all(EXP_GROUND.force_jacobian(0.01, dz, 1.0, 1.0) == 0.0)


@settings(max_examples=300, deadline=None)
@given(
    dz=st.floats(-1.0, 1.0, allow_nan=False),
    dz_dot=st.floats(-100.0, 100.0, allow_nan=False),
    eta=st.floats(0.0, 5.0),
    nu=st.floats(1.0, 2.0),
)
def test_exponential_never_negative(dz, dz_dot, eta, nu):
    law = ExponentialNormal(K=1e5, eta=eta, nu=nu)
    f = law(dz, dz_dot)
    assert f >= 0.0 and not math.isnan(f)


def test_silva_normal_pulls_on_fast_rebound():
    # dz = 0.1 mm, dz_dot = -1 m/s: K dz = 56840 * 1e-4 = 5.684 N,
    # damping = 715 * (1e-4 / 0.008)**0.9 * (-1) = 715 * 0.0125**0.9 * (-1) = -13.852 N
    # Fz = 5.684 - 13.852 = -8.168 N < 0: eq. (1b) is adhesive, and the code does not clip it.
    fz = SILVA_N(1e-4, -1.0)
    assert fz == pytest.approx(5.684 - 715 * 0.0125**0.9, rel=1e-12)
    assert fz == pytest.approx(-8.168, abs=1e-3)
    # the exponential law at the same state still pushes
    assert EXP_N(1e-4, -1.0) > 0.0


def test_laws_vectorised_match_scalar():
    pts = random_contact_points(50, seed=1)
    dx, dz, dxd, dzd = pts.T
    dz = dz.copy()
    dz[::5] = -dz[::5]  # some out of contact
    for law in NORMALS:
        vec = law(dz, dzd)
        assert vec.shape == dz.shape
        np.testing.assert_array_equal(vec, [law(a, b) for a, b in zip(dz, dzd)])
        d_dz, d_dv = law.partials(dz, dzd)
        np.testing.assert_array_equal(d_dz, [law.partials(a, b)[0] for a, b in zip(dz, dzd)])
    jac = EXP_GROUND.force_jacobian(dx, dz, dxd, dzd)
    assert jac.shape == (50, 2, 4)
    np.testing.assert_array_equal(jac[7], EXP_GROUND.force_jacobian(dx[7], dz[7], dxd[7], dzd[7]))
    assert np.ndim(SILVA_N(0.001, 0.1)) == 0 and isinstance(SILVA_N(0.001, 0.1), float)


# ------------------------------------------------------------------------ partials vs FD
@pytest.mark.parametrize("law", NORMALS, ids=lambda law: f"{law.model}")
def test_normal_partials_match_fd(law):
    for _, dz, _, dzd in random_contact_points(20, seed=2):
        analytic = np.array(law.partials(dz, dzd))[None, :]
        assert_jacobian_matches_fd(lambda x: law(x[0], x[1]), [dz, dzd], analytic)


def test_tangential_partials_match_fd():
    for dx, dz, dxd, _ in random_contact_points(20, seed=3):
        analytic = np.array(SILVA_T.partials(dx, dz, dxd))[None, :]
        assert_jacobian_matches_fd(lambda x: SILVA_T(x[0], x[1], x[2]), [dx, dz, dxd], analytic)


@pytest.mark.parametrize("ground", [peat_silva(), EXP_GROUND], ids=lambda g: g.name)
def test_force_jacobian_matches_fd(ground):
    for point in random_contact_points(20, seed=4):
        assert_jacobian_matches_fd(lambda x: np.array(ground.force(*x)), point, ground.force_jacobian(*point))


# The integrators' fast paths (scalar/arrays/in_contact, contact_partials[_at]) against central
# differences of the force itself, entrywise.  Steps: h = 1e-6 dz (relative: dz spans 0.1-20 mm)
# and h = 1e-6 for dx (m) and the rates (m/s).  Truncation of a central difference is
# |F'''| h^2 / 6: relative (nu-1)(nu-2)/6 (h/dz)^2 < 1e-12 for the power laws, eta^2 h^2 / 6 <
# 1e-12 for exp(eta dz_dot), zero in an argument the force is linear in.  Round-off is bounded
# entrywise by FD_NOISE eps (|F(x+h)| + |F(x-h)|) / (2h) (a few ulps per force evaluation), which
# also covers a structurally zero partial.  FD_RTOL = 1e-6 is then >= 1e4 x the truncation, and
# 1e-5 x the error of a wrong formula (a dropped factor nu, a sign: O(1) relative).
FD_RTOL = 1e-6
FD_NOISE = 8.0


def fd_partials(force, args, rel_step_arg):
    """Central differences of ``force(*args)`` in each argument (scalars or arrays, broadcast)
    and their round-off bounds, ``[(dF/d arg_j, noise_j), ...]``.  Argument ``rel_step_arg`` (the
    penetration dz > 0 or < 0) gets the relative step 1e-6 |dz|, the others the step 1e-6."""
    out = []
    for j, a in enumerate(args):
        h = 1e-6 * np.abs(a) if j == rel_step_arg else 1e-6
        up = [b + h if k == j else b for k, b in enumerate(args)]
        down = [b - h if k == j else b for k, b in enumerate(args)]
        f_up, f_down = np.asarray(force(*up), dtype=float), np.asarray(force(*down), dtype=float)
        noise = FD_NOISE * np.finfo(float).eps * (np.abs(f_up) + np.abs(f_down)) / (2 * h)
        out.append(((f_up - f_down) / (2 * h), noise))
    return out


def assert_partials_match_fd(analytic, force, args, rel_step_arg):
    """Each analytic partial (one per argument) equals the central difference of ``force``,
    entrywise, within FD_RTOL |FD| + round-off."""
    assert len(analytic) == len(args)
    for j, (value, (numeric, noise)) in enumerate(zip(analytic, fd_partials(force, args, rel_step_arg))):
        err = np.abs(np.asarray(value, dtype=float) - numeric)
        assert np.all(err <= FD_RTOL * np.abs(numeric) + noise), (
            f"d/d arg {j}: analytic {value} vs FD {numeric} (max error {np.max(err):.3e})")


@pytest.mark.parametrize("law", NORMALS, ids=lambda law: f"{law.model}")
def test_normal_scalar_and_arrays_match_fd_of_the_force(law):
    """``scalar`` and ``arrays`` (the integrators' paths) return Fz and dFz/d dz, dFz/d dz_dot:
    against central differences of ``law(dz, dz_dot)`` (tolerance: see FD_RTOL)."""
    pts = random_contact_points(20, seed=2)
    for _, dz, _, dzd in pts:
        fz, *partials = law.scalar(float(dz), float(dzd))
        assert fz == pytest.approx(law(dz, dzd), rel=1e-14)
        assert_partials_match_fd(partials, law, (dz, dzd), rel_step_arg=0)
    dz, dzd = pts[:, 1].copy(), pts[:, 3]
    dz[::5] *= -1.0  # some out of contact: force and partials 0 on both sides
    fz, *partials = law.arrays(dz, dzd)
    np.testing.assert_allclose(fz, law(dz, dzd), rtol=1e-14, atol=0)
    assert_partials_match_fd(partials, law, (dz, dzd), rel_step_arg=0)


def test_tangential_fast_paths_match_fd_of_the_force():
    """SilvaTangential ``scalar``, ``arrays`` and ``in_contact`` return Fx and dFx/d(dx, dz,
    dx_dot): against central differences of ``SILVA_T(dx, dz, dx_dot)`` in contact; out of the
    ground ``in_contact`` (the contact branch continued) against differences of its own force
    (tolerance: see FD_RTOL)."""
    def continued(dx, dz, dxd):
        return SILVA_T.in_contact(dx, dz, dxd)[0]

    pts = random_contact_points(20, seed=3)
    for dx, dz, dxd, _ in pts:
        for path in (SILVA_T.scalar, SILVA_T.in_contact):
            fx, *partials = path(float(dx), float(dz), float(dxd))
            assert fx == pytest.approx(SILVA_T(dx, dz, dxd), rel=1e-14)
            assert_partials_match_fd(partials, SILVA_T, (dx, dz, dxd), rel_step_arg=1)
        assert_partials_match_fd(SILVA_T.in_contact(dx, -dz, dxd)[1:], continued, (dx, -dz, dxd), rel_step_arg=1)
    dx, dz, dxd = pts[:, 0], pts[:, 1].copy(), pts[:, 2]
    dz[::5] *= -1.0
    fx, *partials = SILVA_T.arrays(dx, dz, dxd)
    np.testing.assert_allclose(fx, SILVA_T(dx, dz, dxd), rtol=1e-14, atol=0)
    assert_partials_match_fd(partials, SILVA_T, (dx, dz, dxd), rel_step_arg=1)


@pytest.mark.parametrize("ground", [peat_silva(), load_ground("peat"), CompliantGround("hertz", 0.6, HERTZ_N, SILVA_T)],
                         ids=lambda g: g.name)
def test_contact_partials_match_fd_of_the_ground_force(ground):
    """CompliantGround.contact_partials (scalar), contact_partials_at (arrays) -- the stance
    fields' inputs -- and contact_force: [Fx, Fz] and d[Fx, Fz]/d(dx, dz, dx_dot, dz_dot) against
    central differences of ``ground.force`` (tolerance: see FD_RTOL)."""
    def check(F, dF, point):
        np.testing.assert_allclose(F, ground.force(*point), rtol=1e-14, atol=0)
        for row in (0, 1):
            assert_partials_match_fd(dF[row], lambda *a: ground.force(*a)[row], point, rel_step_arg=1)

    def from_partials(fx, fz, fx_dx, fx_dz, fx_dxd, fz_dz, fz_dzd):
        zero = 0.0 * fz
        return [fx, fz], [[fx_dx, fx_dz, fx_dxd, zero], [zero, fz_dz, zero, fz_dzd]]

    pts = random_contact_points(20, seed=4)
    for point in pts:
        check(*from_partials(*ground.contact_partials(*map(float, point))), tuple(point))
        check(*ground.contact_force(*map(float, point)), tuple(point))
    pts[::5, 1] *= -1.0  # some out of contact
    check(*from_partials(*ground.contact_partials_at(*pts.T)), tuple(pts.T))


def test_partials_near_touchdown_are_finite_and_documented():
    # dz -> 0+: exponential/hertz slopes vanish (slowly, like dz**(nu-1)) for nu > 1;
    # Silva's grows like dz**-0.1, returned unclamped
    tiny = 1e-12
    d_dz, _ = EXP_N.partials(tiny, 0.5)
    assert d_dz == pytest.approx(1.143 * 1.1e5 * math.exp(1.56 * 0.5) * tiny**0.143, rel=1e-12)
    assert 0.0 < EXP_N.partials(1e-60, 0.5)[0] < 1e-3 < d_dz
    d_dz, d_dv = SILVA_N.partials(tiny, 0.5)
    c = PEAT_B_Z / PEAT_DELTA_MAX**0.9
    assert d_dz == pytest.approx(PEAT_K_Z + 0.9 * c * tiny**-0.1 * 0.5, rel=1e-12)
    assert math.isfinite(d_dz) and d_dz > PEAT_K_Z
    # nu = 1: one-sided slope K exp(eta dz_dot), finite
    lin = ExponentialNormal(K=3e4, eta=1.0, nu=1.0)
    assert lin.partials(tiny, 0.2)[0] == pytest.approx(3e4 * math.exp(0.2))
    # exactly at dz = 0 the no-contact branch: all partials 0 (finite), for every law
    for law in NORMALS:
        assert law.partials(0.0, 1.0) == (0.0, 0.0)


# ------------------------------------------------------------------------ dict round trip
def test_to_dict_exact_layout():
    assert RigidGround("rigid", 0.6).to_dict() == {"kind": "rigid", "mu": 0.6}
    d = EXP_GROUND.to_dict()
    assert list(d) == ["kind", "mu", "normal", "tangential"]
    assert d["kind"] == "compliant" and d["mu"] == 0.6
    assert list(d["normal"]) == ["model", "K", "eta", "nu"] and d["normal"]["model"] == "exponential"
    assert list(d["tangential"]) == ["model", "K", "B", "delta_max"] and d["tangential"]["model"] == "silva"
    assert list(SILVA_N.to_dict()) == ["model", "K", "B", "delta_max"]
    assert HERTZ_N.to_dict() == {"model": "hertz", "K": 6.2e5, "nu": 1.5}
    assert json.loads(json.dumps(d)) == d  # plain JSON types
    assert all(type(v) is float for v in d["normal"].values() if not isinstance(v, str))


@pytest.mark.parametrize(
    "ground",
    [RigidGround("rigid", 0.6), peat_silva(), EXP_GROUND, CompliantGround("h", 0.8, HERTZ_N, SILVA_T)],
    ids=lambda g: g.name,
)
def test_dict_round_trip(ground):
    back = ground_from_dict(json.loads(json.dumps(ground.to_dict())), name=ground.name)
    assert back == ground
    assert back.to_dict() == ground.to_dict()


def test_grounds_pickle_and_hash():
    for name in available_grounds():
        ground = load_ground(name)
        back = pickle.loads(pickle.dumps(ground))
        assert back == ground and dict(back.provenance) == dict(ground.provenance)
        assert hash(back) == hash(ground)


def test_hertz_nu_optional_in_dict():
    g = ground_from_dict({"kind": "compliant", "mu": 0.6, "normal": {"model": "hertz", "K": 1e5},
                          "tangential": SILVA_T.to_dict()})
    assert g.normal == HertzNormal(K=1e5, nu=1.5)


# ------------------------------------------------------------------------ packaged grounds
def test_packaged_grounds_listed():
    assert {"peat", "peat_silva", "rigid"} <= set(available_grounds())


@pytest.mark.parametrize("name", available_grounds())
def test_every_packaged_ground_loads(name):
    ground = load_ground(name)
    assert ground.name == name
    assert ground.mu > 0
    assert ground_from_dict(ground.to_dict(), name=name) == ground
    text = describe_ground(ground)
    assert name in text and ground.kind in text


def test_packaged_literature_values():
    assert load_ground("peat_silva") == peat_silva()
    assert load_ground("rigid") == RigidGround("rigid", PEAT_MU)
    peat = load_ground("peat")
    assert peat.kind == "compliant" and peat.normal.model == "exponential"
    assert peat.tangential == peat_silva().tangential and peat.mu == PEAT_MU
    assert peat.provenance["source_ground"] == "peat_silva"
    assert peat.provenance["nu_fitted"] is True


def test_load_by_path(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(PEAT_SILVA_TOML)
    assert load_ground(path) == CompliantGround("peat", 0.6, SILVA_N, SILVA_T)
    assert load_ground(str(path)).normal == SILVA_N


def test_nominal_delta_max_argument():
    # 3 * 15.04 kg * 9.81 m/s^2 / 56840 N/m = 442.6272 N / 56840 N/m = 7.787e-3 m
    assert nominal_delta_max(RUNNER_MASS, PEAT_K_Z) == pytest.approx(442.6272 / 56840, rel=1e-12)
    assert nominal_delta_max(RUNNER_MASS, PEAT_K_Z) == pytest.approx(PEAT_DELTA_MAX, rel=0.05)
    with pytest.raises(GroundModelError, match="K_z must be > 0"):
        nominal_delta_max(15.0, -1.0)


# ------------------------------------------------------------------------ bad input
def _write(tmp_path, text, name="peat.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "edit, message",
    [
        (('model = "silva"\nK = 56840.0', 'model = "foo"\nK = 56840.0'),
         "peat.toml: unknown normal model 'foo'; valid: exponential, hertz, silva"),
        (("K = 56840.0\n", ""), "peat.toml: missing key 'normal.K'"),
        (("K = 56840.0", "K = -3.0"), "peat.toml: normal.K must be > 0, got -3.0"),
        (("K = 43405.0", "K = 0.0"), "peat.toml: tangential.K must be > 0, got 0.0"),
        (("B = 715.0", "B = -1.0"), "peat.toml: normal.B must be >= 0"),
        (("mu = 0.6", "mu = 0.0"), "peat.toml: mu must be > 0"),
        (("mu = 0.6", "mu = -0.6"), "peat.toml: mu must be > 0, got -0.6"),
        (("mu = 0.6\n", ""), "peat.toml: missing key 'mu'"),
        (('name = "peat"\n', ""), "peat.toml: missing key 'name'"),
        (("delta_max = 0.008\n\n[tangential]", "delta_max = 0.008\ncolour = 1\n\n[tangential]"),
         "peat.toml: unknown key 'normal.colour'"),
        (("mu = 0.6", "mu = 0.6\nfriction = 2"), "peat.toml: unknown key 'friction'"),
        (('kind = "compliant"', 'kind = "jelly"'), "peat.toml: unknown ground kind 'jelly'; valid: compliant, rigid"),
        (("K = 56840.0", 'K = "stiff"'), "peat.toml: normal.K must be a number"),
        (('model = "silva"\nK = 43405.0', 'model = "coulomb"\nK = 43405.0'),
         "peat.toml: unknown tangential model 'coulomb'; valid: silva"),
        (("[normal]\nmodel", "[normal\nmodel"), "peat.toml: malformed TOML"),
    ],
)
def test_bad_toml_messages(tmp_path, edit, message):
    old, new = edit
    assert old in PEAT_SILVA_TOML
    path = _write(tmp_path, PEAT_SILVA_TOML.replace(old, new, 1))
    with pytest.raises(GroundModelError) as info:
        load_ground(path)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_bad_exponential_parameters():
    with pytest.raises(GroundModelError, match=r"normal\.nu must be >= 1 .*got 0\.5"):
        ExponentialNormal(K=1e5, eta=1.0, nu=0.5)
    with pytest.raises(GroundModelError, match=r"normal\.eta must be >= 0 .*got -1\.0"):
        ExponentialNormal(K=1e5, eta=-1.0, nu=1.2)
    with pytest.raises(GroundModelError, match=r"normal\.K must be finite"):
        ExponentialNormal(K=math.inf, eta=1.0, nu=1.2)
    with pytest.raises(GroundModelError, match=r"normal\.K must be a number"):
        ExponentialNormal(K=True, eta=1.0, nu=1.2)


def test_bad_dict_messages():
    good = EXP_GROUND.to_dict()
    bad = json.loads(json.dumps(good))
    bad["normal"]["K"] = -3.0
    with pytest.raises(GroundModelError, match=r"^ground 'peat': normal\.K must be > 0, got -3\.0$"):
        ground_from_dict(bad, name="peat")
    bad = json.loads(json.dumps(good))
    bad["normal"]["model"] = "foo"
    with pytest.raises(GroundModelError, match="unknown normal model 'foo'; valid: exponential, hertz, silva"):
        ground_from_dict(bad)
    with pytest.raises(GroundModelError, match="ground 'x': mu must be > 0, got 0.0"):
        ground_from_dict({"kind": "rigid", "mu": 0.0}, name="x")
    with pytest.raises(GroundModelError, match="unknown key 'normal'"):
        ground_from_dict({"kind": "rigid", "mu": 0.6, "normal": {}})
    with pytest.raises(GroundModelError, match="missing key 'tangential'"):
        ground_from_dict({"kind": "compliant", "mu": 0.6, "normal": EXP_N.to_dict()})
    with pytest.raises(GroundModelError, match="ground 'g': mu must be > 0, got -1.0"):
        RigidGround("g", -1.0)
    with pytest.raises(GroundModelError, match="ground 'g': mu must be > 0"):
        CompliantGround("g", 0.0, EXP_N, SILVA_T)
    with pytest.raises(GroundModelError, match="ground 'g': tangential must be one of SilvaTangential"):
        CompliantGround("g", 0.6, EXP_N, EXP_N)


def test_unknown_packaged_ground():
    with pytest.raises(GroundModelError, match="unknown ground 'mud'; available: .*peat.*rigid"):
        load_ground("mud")
    with pytest.raises(GroundModelError, match="ground file not found"):
        load_ground("/nonexistent/dir/x.toml")


def test_registries():
    assert NORMAL_LAWS == {"silva": SilvaNormal, "exponential": ExponentialNormal, "hertz": HertzNormal}
    assert TANGENTIAL_LAWS == {"silva": SilvaTangential}
    assert all(cls.model == name for name, cls in {**NORMAL_LAWS, **TANGENTIAL_LAWS}.items())


# ------------------------------------------------------------------------ save/load TOML
@pytest.mark.parametrize(
    "ground",
    [RigidGround("rigid", 0.6, description="hard floor"), peat_silva(), EXP_GROUND,
     CompliantGround("h", 0.8, HertzNormal(K=1.2345678901234567e5, nu=1.75), SILVA_T)],
    ids=lambda g: g.name,
)
def test_save_load_round_trip(tmp_path, ground):
    provenance = {
        "source": 'a "quoted"\nmulti-line\tstring \\ with backslash',
        "rms": 0.1 + 0.2,  # not exactly representable in short decimal: repr must round-trip
        "nfev": 12,
        "ok": True,
        "bounds": [1.0, 2.0],
        "drop": {"mass": 15.04, "note": "nested table"},
    }
    (tmp_path / "sub").mkdir()  # the directory must exist: nothing is created behind the user's back
    path = save_ground_toml(ground, tmp_path / "sub" / f"{ground.name}.toml", provenance=provenance,
                            comment="written by a test\nsecond line")
    back = load_ground(path)
    assert back == ground
    assert back.description == ground.description
    assert dict(back.provenance) == provenance
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temp file left behind
    assert path.read_text().startswith("# written by a test\n# second line\n")


def test_saved_file_replaced_atomically(tmp_path):
    path = tmp_path / "g.toml"
    save_ground_toml(RigidGround("g", 0.5), path)
    save_ground_toml(RigidGround("g", 0.7), path)
    assert load_ground(path).mu == 0.7
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.toml"]


@pytest.mark.parametrize("name", ["peat", "peat_silva"])
def test_array_contact_partials_equal_the_scalar_path(name):
    """contact_partials_at (the batched fields' path) equals contact_partials entry by entry, in
    contact, at the surface and out of it; a Hertz normal law as well."""
    from hzd_pin.ground import CompliantGround, HertzNormal

    grounds = [load_ground(name)]
    grounds.append(CompliantGround(name="hertz", normal=HertzNormal(K=2e5), tangential=grounds[0].tangential, mu=0.6))
    rng = np.random.default_rng(3)
    dx, dx_dot, dz_dot = 0.003 * rng.standard_normal(9), 0.3 * rng.standard_normal(9), 0.4 * rng.standard_normal(9)
    dz = np.array([0.004, 0.001, 1e-9, 0.0, -1e-9, -0.002, 0.008, 2e-3, 5e-4])
    for ground in grounds:
        arrays = ground.contact_partials_at(dx, dz, dx_dot, dz_dot)
        for k in range(dz.size):
            expected = ground.contact_partials(dx[k], dz[k], dx_dot[k], dz_dot[k])
            np.testing.assert_allclose([a[k] for a in arrays], expected, rtol=1e-13, atol=1e-300)
