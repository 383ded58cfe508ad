"""The generalisation family (dynamics/plant/family.py): its shipped files, its split by kind, each member's
error as stated, and the thrusters' dead band it needs, the same in every implementation of the plant."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dynamics.plant import family
from dynamics.plant.equations import NOMINAL, Plant, PlantState
from dynamics.plant.params import ParamError, PlantParams, dagon, load_vehicle, variant_dir

VEHICLES = family.GEN_VEHICLES
KINDS = {"curve", "asymmetry", "hull", "rotation", "dead-zone", "lag", "lever"}


def member(name: str) -> family.Member:
    return next(m for m in family.GENERALISATION if m.name == name)


@pytest.mark.parametrize("vehicle", VEHICLES)
def test_the_shipped_files_are_what_the_module_makes(vehicle):
    """``python -m dynamics.plant.family`` wrote them; each is a variant of its vehicle by name."""
    for m in family.GENERALISATION:
        path = family.gen_path(m, vehicle)
        assert path.parent == variant_dir(vehicle) and path.is_file(), path
        made = family.make_gen(m, vehicle)
        assert path.read_text() == made.to_toml(family.gen_header(m, vehicle)), (vehicle, m.name)
        loaded = PlantParams.load(m.name, vehicle=vehicle)
        assert loaded.source == str(path)
        assert loaded.to_toml() == made.to_toml()  # the file reads back as made (the dead band included)


def test_tune_and_test_share_no_kind_of_error():
    tune, test = family.gen_members("tune"), family.gen_members("test")
    assert len(tune) == 6 and len(test) == 4 and set(tune) | set(test) == set(family.GENERALISATION)
    assert all(m.kinds and set(m.kinds) <= KINDS for m in family.GENERALISATION)
    tune_kinds = {k for m in tune for k in m.kinds}
    test_kinds = {k for m in test for k in m.kinds}
    assert not tune_kinds & test_kinds
    assert tune_kinds == {"curve", "asymmetry", "hull", "rotation"}
    assert test_kinds == {"dead-zone", "lag", "lever"}
    # none of the wrong-prior family's names, and each a variant of both vehicles
    assert not {m.name for m in family.GENERALISATION} & {m.name for m in family.FAMILY}


def test_the_benchmark_splits_run_the_members_on_seeds_of_their_own():
    from experiments import benchmark as bm

    for split in ("tune", "test"):
        cs = bm.cases(f"gen-{split}", have_data=False)
        assert {c.scenario.params for c in cs} == {m.name for m in family.gen_members(split)}
        assert all(c.scenario.scenario == "nominal" and c.scenario.variant for c in cs)
    tune, test = bm.cases("gen-tune", False), bm.cases("gen-test", False)
    assert not {c.reference for c in tune} & {c.reference for c in test}
    assert {c.reference for c in tune} <= set(bm.SPLITS["tune"].references)
    assert {c.reference for c in test} <= set(bm.SPLITS["test"].references)
    others = {s for name, sp in bm.SPLITS.items() if not name.startswith("gen-") for s in sp.seeds}
    assert not {c.seed for c in tune} & {c.seed for c in test}
    assert not ({c.seed for c in tune} | {c.seed for c in test}) & others


def _g_fwd(t, n):
    return t.k_fwd_lin * n + t.k_fwd_quad * n * n


def _full(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """Each thruster's thrust at full forward and full reverse."""
    p = plant.params
    return plant.gains(np.asarray(p.n_max, float)), plant.gains(np.asarray(p.n_min, float))


def _same_but(
    a: PlantParams, b: PlantParams, hull: bool = False, thrusters: frozenset[int] | set[int] = frozenset()
) -> None:
    """b is a except for the hull (when ``hull``) and the thrusters of ``thrusters`` (0-based)."""
    if not hull:
        np.testing.assert_array_equal(b.M, a.M)
        np.testing.assert_array_equal(b.d_lin, a.d_lin)
        np.testing.assert_array_equal(b.d_quad, a.d_quad)
    np.testing.assert_array_equal(b.lift, a.lift)
    for j, (ta, tb) in enumerate(zip(a.thrusters, b.thrusters, strict=True)):
        if j not in thrusters:
            assert ta == tb, j


@pytest.mark.parametrize("vehicle", VEHICLES)
def test_each_member_differs_from_its_vehicle_file_as_stated(vehicle):
    base = load_vehicle(vehicle)
    pb = Plant(base)
    fwd0, rev0 = _full(pb)
    everything = set(range(base.n_thrusters))
    made = {m.name: family.make_gen(m, vehicle) for m in family.GENERALISATION}

    # curve: all linear, the same thrust at full command either way
    curve = made["gen-curve"]
    _same_but(base, curve, thrusters=everything)
    pc = Plant(curve)
    fwd, rev = _full(pc)
    np.testing.assert_allclose(fwd, fwd0, rtol=1e-12)
    np.testing.assert_allclose(rev, rev0, rtol=1e-12)
    half = pc.gains(0.5 * np.asarray(curve.n_max, float))
    np.testing.assert_allclose(half, 0.5 * fwd, rtol=1e-12)  # linear: half the command, half the thrust
    assert np.all(pb.gains(0.5 * np.asarray(base.n_max, float)) < 0.4 * fwd0)  # the file's: a quarter to a third
    assert all(t.k_fwd_quad == 0 and t.k_rev_quad == 0 for t in curve.thrusters)

    # asymmetry: full reverse gives 0.3 of full forward, the forward curve kept
    asym = made["gen-asym"]
    _same_but(base, asym, thrusters=everything)
    fwd, rev = _full(Plant(asym))
    np.testing.assert_allclose(fwd, fwd0, rtol=0)
    np.testing.assert_allclose(rev, -family.ASYM_FRACTION * fwd, rtol=1e-12)
    assert np.all(np.abs(rev0) > 0.45 * fwd0)  # the files' reverse: nearly half or more
    for t, t0 in zip(asym.thrusters, base.thrusters, strict=True):  # the forward curve's shape
        assert (t.k_fwd_lin, t.k_fwd_quad) == (t0.k_fwd_lin, t0.k_fwd_quad)
        assert math.isclose(t.k_rev_lin * t0.k_fwd_quad, t.k_rev_quad * t0.k_fwd_lin, rel_tol=1e-9, abs_tol=1e-30)

    # hull: sway mass x2, yaw inertia x0.5, sway damping x4, yaw damping x2; surge and thrusters the file's
    hull = made["gen-hull"]
    _same_but(base, hull, hull=True)
    np.testing.assert_allclose(np.diag(hull.M), np.diag(base.M) * [1.0, 2.0, 0.5], rtol=1e-12)
    np.testing.assert_allclose(hull.d_lin, base.d_lin * [1.0, 4.0, 2.0], rtol=0)
    np.testing.assert_allclose(hull.d_quad, base.d_quad * [1.0, 4.0, 2.0], rtol=0)

    # rotation: thruster 1 turned 45 degrees in the same place
    for name, plain in (("gen-curve-rotated", curve), ("gen-asym-rotated", asym), ("gen-hull-rotated", hull)):
        rot = made[name]
        _same_but(plain, rot, hull=False, thrusters={0})
        t, t0 = rot.thrusters[0], plain.thrusters[0]
        assert math.isclose(math.remainder(t.alpha - t0.alpha, 2 * math.pi), math.pi / 4, abs_tol=1e-12)
        assert t.position == t0.position
        if t0.position is not None:  # the BlueROV2's: the arm follows from where it sits
            x, y = t0.position
            assert math.isclose(t.arm, x * math.sin(t.alpha) - y * math.cos(t.alpha), abs_tol=1e-12)
        else:
            assert t.arm == t0.arm
        assert (t.k_fwd_lin, t.k_fwd_quad, t.k_rev_lin, t.k_rev_quad, t.tau) == (
            t0.k_fwd_lin,
            t0.k_fwd_quad,
            t0.k_rev_lin,
            t0.k_rev_quad,
            t0.tau,
        )

    # dead zone: no thrust within 0.2 of the smaller limit, the file's thrust at full command
    dead = made["gen-deadzone"]
    _same_but(base, dead, thrusters=everything)
    pd = Plant(dead)
    d = np.array([t.dead_zone for t in dead.thrusters])
    np.testing.assert_allclose(d, family.DEAD_ZONE_SHARE * np.minimum(base.n_max, -base.n_min), rtol=1e-12)
    for s in (-1.0, -0.5, 0.0, 0.5, 0.999):
        assert np.all(pd.gains(s * d) == 0.0)
    assert np.all(pd.gains(1.05 * d) > 0) and np.all(pd.gains(-1.05 * d) < 0)
    fwd, rev = _full(pd)
    np.testing.assert_allclose(fwd, fwd0, rtol=1e-12)
    np.testing.assert_allclose(rev, rev0, rtol=1e-12)

    # lag x4 and a rate limit of half the command range per second
    lag = made["gen-lag4"]
    _same_but(base, lag, thrusters=everything)
    for t, t0 in zip(lag.thrusters, base.thrusters, strict=True):
        assert math.isclose(t.tau, 4 * t0.tau) and t0.rate_limit is None
        assert t.rate_limit is not None and math.isclose(t.rate_limit, (t0.n_max - t0.n_min) / 2)
        assert t == type(t)(**{**t0.__dict__, "tau": t.tau, "rate_limit": t.rate_limit})

    # lever: thruster 2's moment arm x2.5, on the dead-zone and the lag members
    for name, plain in (("gen-deadzone-lever", dead), ("gen-lag4-lever", lag)):
        lev = made[name]
        _same_but(plain, lev, thrusters={1})
        t, t0 = lev.thrusters[1], plain.thrusters[1]
        assert math.isclose(t.arm, 2.5 * t0.arm, rel_tol=1e-12) and t.alpha == t0.alpha
        assert t == type(t)(**{**t0.__dict__, "arm": t.arm, "position": t.position})


# -- the dead band in every implementation of the plant ----------------------------------------------------
def dead_plant(rate_limit: float | None = None) -> Plant:
    p = dagon()
    th = [t.__class__(**{**t.__dict__, "dead_zone": d}) for t, d in zip(p.thrusters, (2.0, 0.0, 3.5), strict=True)]
    return Plant(p.with_(thrusters=tuple(th)).with_thrusters(tau=0.4, rate_limit=rate_limit))


def test_the_dead_band_gives_no_thrust_and_then_the_curve_from_zero():
    pl = dead_plant()
    plain = Plant(dagon())
    n = np.linspace(-10, 10, 401)[:, None].repeat(3, 1)
    g, g0 = pl.gains(n), plain.gains(n)
    d = np.array([2.0, 0.0, 3.5])
    inside = np.abs(n) <= d
    assert np.all(g[inside] == 0.0) and np.all(g[~inside] != 0.0)
    shifted = np.sign(n) * np.maximum(np.abs(n) - d, 0.0)
    np.testing.assert_allclose(g, plain.gains(shifted), rtol=0, atol=0)
    np.testing.assert_array_equal(g[:, 1], g0[:, 1])  # no band: the curve as before
    assert np.all(np.diff(g, axis=0) >= 0)  # still monotone
    # torch the same, and the inverse map gives speeds past the band
    np.testing.assert_allclose(pl.gains(torch.tensor(n)).numpy(), g, rtol=0, atol=1e-15)
    out = ~inside
    np.testing.assert_allclose(pl.thrust_inverse(g)[out], n[out], atol=1e-9)
    assert np.all(pl.thrust_inverse(np.zeros((1, 3))) == 0.0)


@pytest.mark.parametrize("rate_limit", [None, 20.0])
def test_the_plants_implementations_agree_on_a_dead_band(rate_limit):
    """Plant.step on one state (plain floats), on a batch (numpy), Plant.period (numpy and torch) and the
    compiled periods (fast.py, _plant.c) under commands that cross the dead bands."""
    from dynamics.plant import fast

    pl = dead_plant(rate_limit)
    rng = np.random.default_rng(4)
    U = rng.uniform(-6, 6, (8, 16, 3))  # much of it within the bands (2 and 3.5)
    nu0, n0, psi0 = np.array([0.05, 0.01, -0.02]), np.array([1.0, -1.0, 3.0]), 0.3
    # one state against a batch of it
    one = PlantState(nu0[None].copy(), n0[None].copy(), np.array([[0.0, 0.0, psi0]]))
    batch = PlantState(np.repeat(one.nu, 2, 0), np.repeat(one.n, 2, 0), np.repeat(one.pose, 2, 0))
    for k in range(16):
        one = pl.step(one, U[0, k][None])
        batch = pl.step(batch, np.repeat(U[0, k][None], 2, 0))
    np.testing.assert_allclose(one.nu[0], batch.nu[0], rtol=1e-10, atol=1e-13)
    # the periods in numpy, torch and C
    nu, n, psi = np.repeat(nu0[None], 8, 0), np.repeat(n0[None], 8, 0), np.full(8, psi0)
    nt, ntn, pt = (torch.tensor(x) for x in (nu, n, psi))
    want = [nu]
    for k in range(16):
        nu, n, psi = pl.period(nu, n, psi, U[:, k], NOMINAL)
        nt, ntn, pt = pl.period(nt, ntn, pt, torch.tensor(U[:, k]), NOMINAL)
        want.append(nu)
    np.testing.assert_allclose(nt.numpy(), nu, rtol=0, atol=1e-12)
    # the batched step agrees with the period on the first sequence
    np.testing.assert_allclose(batch.nu[0], want[-1][0], rtol=1e-9, atol=1e-12)
    # a dead band changes the motion (the comparison is not of a plant without one)
    plain = Plant(dagon().with_thrusters(tau=0.4, rate_limit=rate_limit))
    nu_p = np.repeat(nu0[None], 8, 0)
    n_p, psi_p = np.repeat(n0[None], 8, 0), np.full(8, psi0)
    for k in range(16):
        nu_p, n_p, psi_p = plain.period(nu_p, n_p, psi_p, U[:, k], NOMINAL)
    assert np.abs(nu_p - nu).max() > 1e-3
    if not fast.available():
        pytest.skip("no C compiler")
    got, n_got, psi_got = fast.periods(pl, nu0, n0, np.asarray(psi0), U, [NOMINAL] * 16)
    np.testing.assert_allclose(got, np.stack(want, 1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(n_got, n, rtol=0, atol=1e-12)


def test_the_dead_band_in_the_vehicle_file(tmp_path):
    """dead_zone = d in a [[thruster]] table; none (0) is not written; a band is >= 0 and inside the limits."""
    p = dead_plant().params
    text = p.to_toml()
    assert text.count("dead_zone = ") == 2  # thruster 2 has none
    assert "dead_zone" not in dagon().to_toml()
    path = tmp_path / "dead.toml"
    path.write_text(text)
    back = PlantParams.load(path)
    assert [t.dead_zone for t in back.thrusters] == [2.0, 0.0, 3.5]
    for bad in ("-1.0", "10.95", "1e400"):
        (tmp_path / "bad.toml").write_text(text.replace("dead_zone = 3.5", f"dead_zone = {bad}"))
        with pytest.raises(ParamError, match=r"\[\[thruster\]\] 3: dead_zone"):
            PlantParams.load(tmp_path / "bad.toml")
