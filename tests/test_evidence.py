"""The default prior's model (--prior auto): the physics model whose thruster map is weighed between the
vehicle file's and the buffer's by their predictions of points no fit had seen."""

import numpy as np
import pytest
import torch

from dynamics.learned.evidence import EvidenceSettings, EvidenceWeighted, InputMapHypotheses
from dynamics.learned.models import ModelConfig
from dynamics.learned.online import LearnerSettings, build_learner
from dynamics.learned.physics import PhysicsResidual
from dynamics.plant.equations import Plant
from dynamics.plant.params import PlantParams, dagon
from dynamics.settings import ConfigError
from mpc.predictors import LearnedPredictor, dense_jacobians, fused_rollout, jacobians, rollout

CFG = ModelConfig(hidden=(16, 16), members=4, samples=4)


def points(truth: Plant, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random velocities and thruster levels (an excited vehicle), accelerations of ``truth`` with noise."""
    rng = np.random.default_rng(seed)
    p = truth.params
    X = np.concatenate([rng.normal(0, [0.1, 0.05, 0.15], (n, 3)), rng.uniform(p.n_min, p.n_max, (n, p.n_thrusters))], 1)
    Y = truth.accel_batch(X[:, :3], X[:, 3:]) + rng.normal(0, 0.004, (n, 3))
    return X, Y


def stream_weights(truth: Plant, steps: int = 160) -> np.ndarray:
    """The default learner (``--prior auto``) on Dagon's file, fed points of ``truth``: the weight of the
    file's input map per output after each offered point [steps, 3]."""
    learner = build_learner(LearnerSettings(buffer=40, max_epochs=5), seed=0, prior="auto", anchor=10.0)
    X, Y = points(truth, steps, seed=1)
    out = []
    for x, y in zip(X, Y):
        learner.observe(x, y)
        out.append(learner.model.weights_now.copy())
    return np.array(out)


@pytest.fixture(scope="module")
def weights_on() -> dict[str, np.ndarray]:
    return {
        "dagon": stream_weights(Plant(dagon())),
        "wrong-reversed-1": stream_weights(Plant(PlantParams.load("wrong-reversed-1"))),
    }


def test_the_prior_weight_stays_high_on_dagon_and_falls_where_a_thruster_is_reversed(weights_on):
    right, wrong = weights_on["dagon"], weights_on["wrong-reversed-1"]
    # on Dagon the file is the truth: its input map keeps the weight on every output
    assert right[-40:].mean(0).min() > 0.9
    # thruster 1 reversed: it drives u and r the other way, and the file's map loses both; v (thruster 3's,
    # drawn right) keeps most of it
    assert wrong[-40:, 0].mean() < 0.05 and wrong[-40:, 2].mean() < 0.05
    assert wrong[-40:].mean() < right[-40:].mean() - 0.5


def test_the_data_hypothesis_finds_a_reversed_thrusters_map_and_the_files_gain_stays_positive():
    truth = Plant(PlantParams.load("wrong-reversed-1"))
    maps = InputMapHypotheses(Plant(dagon()), inertia=5.0)
    X, Y = points(truth, 100, seed=2)
    for _ in range(40):  # the fits of one buffer: each a proximal step from the last
        maps.fit(X, Y)
    G = truth.thrust_map()
    np.testing.assert_allclose(maps.G_data, G, atol=0.1 * np.abs(G).max())
    assert np.sign(maps.G_data[0, 0]) == np.sign(G[0, 0]) == -np.sign(maps.G_file[0, 0])
    gain = maps.a_file[-1] / maps.h_scale
    assert np.all(gain >= 0.1 - 1e-12)  # the file's map flipped is not the file's hypothesis
    mf, md = maps.predict(X)
    assert np.mean((md - Y) ** 2) < 0.3 * np.mean((mf - Y) ** 2)  # the data's map predicts far better


def test_with_thrust_map_replaces_only_the_thrust_map():
    plant = Plant(dagon())
    plant.allocation()  # caches the file's pseudo-inverse: the new plant must not keep it
    X, _ = points(plant, 30, seed=0)
    np.testing.assert_allclose(
        plant.with_thrust_map(plant.thrust_map()).accel_batch(X[:, :3], X[:, 3:]),
        plant.accel_batch(X[:, :3], X[:, 3:]),
        atol=1e-14,
    )
    G = np.random.default_rng(0).normal(0, 0.02, plant.thrust_map().shape)
    other = plant.with_thrust_map(G)
    np.testing.assert_allclose(other.allocation(), np.linalg.pinv(plant._np["M"] @ G.T), atol=1e-12)
    n = X[:, 3:]
    gains = other.accel_batch(np.zeros((30, 3)), n) - other.accel_batch(np.zeros((30, 3)), np.zeros_like(n))
    np.testing.assert_allclose(gains, plant.gains(n) @ G, atol=1e-14)
    np.testing.assert_allclose(  # damping, Coriolis and lift as before
        other.accel_batch(X[:, :3], np.zeros_like(n)), plant.accel_batch(X[:, :3], np.zeros_like(n)), atol=1e-14
    )


def fitted(weights) -> EvidenceWeighted:
    m = EvidenceWeighted(6, 3, CFG, seed=0)
    X, Y = points(Plant(PlantParams.load("wrong-reversed-1")), 200, seed=0)
    m.log_odds = np.log(np.asarray(weights) / (1 - np.asarray(weights)))
    m.fit(X, Y, max_epochs=40)
    return m


def test_the_nominal_plant_mixes_the_two_maps_and_the_spread_holds_the_doubt_between_them():
    w = np.array([0.7, 0.2, 0.95])
    m = fitted(w)
    G = w * m.maps.G_file + (1 - w) * m.maps.G_data
    np.testing.assert_allclose(m.plant.thrust_map(), G, atol=1e-12)  # the fit's nominal plant
    X, _ = points(Plant(dagon()), 50, seed=3)
    f, r, s = m.predict_parts(X)
    np.testing.assert_allclose(f, m.plant.accel_batch(X[:, :3], X[:, 3:]), atol=1e-12)
    _, sr = m.base.predict(X)
    mf, md = m.maps.predict(X)
    np.testing.assert_allclose(s**2, sr**2 + w * (1 - w) * (mf - md) ** 2, rtol=1e-9)
    assert np.all(s > sr)  # the maps disagree on every point of a reversed thruster
    mean, std = m.predict(X)
    np.testing.assert_allclose(mean, f + r, atol=1e-12)
    np.testing.assert_allclose(m.uncertainty(X), std.mean(1))
    # at weight 1 the model's nominal plant is the file's: --prior physics's
    one = fitted([1 - 1e-12] * 3)
    dagon_accel = Plant(dagon()).accel_batch(X[:, :3], X[:, 3:])
    np.testing.assert_allclose(one.plant.accel_batch(X[:, :3], X[:, 3:]), dagon_accel, atol=1e-12)


def test_the_planners_fused_rollout_and_written_out_jacobians_are_the_models():
    m = fitted([0.6, 0.3, 0.9])
    pred = LearnedPredictor(m, 0.25)
    rng = np.random.default_rng(4)
    U = torch.tensor(rng.uniform(-8, 8, (5, 6, 3)), dtype=torch.float32)
    x0 = np.array([0.2, -0.05, 0.1])
    fused = fused_rollout(m.dense_params(), pred.dt, x0, U)
    generic = rollout(pred, x0, U, copies=m.copies)  # through torch_forward
    torch.testing.assert_close(fused, generic, rtol=1e-4, atol=1e-5)
    Xr = torch.tensor(rng.normal(0, 0.1, (4, 3)), dtype=torch.float32)
    Ur = torch.tensor(rng.uniform(-8, 8, (4, 3)), dtype=torch.float32)
    for a, b in zip(dense_jacobians(m.dense_params(), Xr, Ur), jacobians(pred, Xr, Ur)):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)


def test_a_point_is_scored_by_the_fits_as_they_were_lead_points_before():
    m = EvidenceWeighted(6, 3, CFG, seed=0, settings=EvidenceSettings(evidence_lead=5))
    X, Y = points(Plant(PlantParams.load("wrong-reversed-1")), 80, seed=0)
    m.fit(X[:40], Y[:40], max_epochs=1)
    for i in range(40, 45):  # the first `lead` points: no fit `lead` points old yet
        m.weigh(X[i], Y[i])
        m.fit(X[: i + 1], Y[: i + 1], max_epochs=1)
    assert m.scored == 0
    taken = m._newer  # taken at the first of those points: it scores the next ones
    assert taken is not None
    live = m.maps.params()
    m.weigh(X[45], Y[45])
    assert m.scored == 1 and m._older is taken
    assert not np.allclose(taken[1], live[1])  # the scoring fit is not the live one
    np.testing.assert_array_equal(m.maps.params()[1], live[1])  # and scoring kept the live one
    assert np.all(m.log_odds[[0, 2]] < m.log_odds0)  # thruster 1 reversed: evidence against the file on u, r


def test_physics_is_the_same_model_with_the_files_map():
    """--prior physics and --prior auto share the residual (the same class, seed and training)."""
    X, Y = points(Plant(dagon()), 100, seed=5)
    a, b = PhysicsResidual(6, 3, CFG, seed=3), EvidenceWeighted(6, 3, CFG, seed=3)
    b.log_odds = np.full(3, 50.0)  # the file's map for certain
    a.fit(X, Y, max_epochs=5)
    b.fit(X, Y, max_epochs=5)
    np.testing.assert_allclose(a.predict(X)[0], b.predict(X)[0], atol=1e-6)


@pytest.mark.parametrize(
    "bad",
    [
        dict(prior_weight=1.0),
        dict(evidence_memory=0.0),
        dict(evidence_clip=0.0),
        dict(evidence_lead=-1),
        dict(evidence_dof=0.0),
        dict(map_inertia=0.0),
    ],
)
def test_bad_settings_are_refused(bad):
    with pytest.raises(ConfigError) as exc:
        EvidenceSettings(**bad)
    assert exc.value.key == next(iter(bad))


def test_auv_track_records_the_prior_weight_per_output(tmp_path):
    """--prior auto: the time series, summary.json and the MCAP topics hold its prior's weight per output."""
    from dynamics.rosio import track_topics
    from experiments.closed_loop import TrackConfig, run_track

    cols, s = run_track(TrackConfig.of(prior="auto", duration=45.0, warmup=10.0, out=str(tmp_path)))
    assert "/learner/prior_weight" in {t.name for t in track_topics(cols)}
    w = np.stack([cols[f"prior_weight_{a}"] for a in "uvr"], 1)
    assert np.all(np.isfinite(w)) and np.all((w >= 0) & (w <= 1))
    assert np.all(w[:5] == pytest.approx(0.999))  # the prior's weight until the first scored point
    assert not (cols["status"] == "open-loop").any()  # no excitation: the loop is closed from the start
    assert 0 <= s["prior_weight_mean"] <= 1
    for a in "uvr":
        assert s[f"prior_weight_{a}_final"] == pytest.approx(w[-1, "uvr".index(a)])
    physics_cols, physics = run_track(TrackConfig.of(prior="physics", duration=20.0, warmup=5.0, out=str(tmp_path)))
    assert np.isnan(physics_cols["prior_weight_u"]).all() and physics["prior_weight_mean"] is None
    assert "/learner/prior_weight" not in {t.name for t in track_topics(physics_cols)}


def test_the_residual_counts_as_far_as_it_predicts_points_no_fit_had_seen():
    """The residual's out-of-sample gain (residual_gain = evidence; not the default): on Dagon's own points the
    residual learns only noise and its gain falls to (near) 0 on every output, so the model is the file's;
    on a vehicle with three times the damping the residual predicts what the file misses and keeps its
    gain at 1; with residual_gain = one it is 1 throughout."""
    from dynamics.learned.health import HealthSettings

    def gains(truth: Plant, **ev) -> np.ndarray:
        learner = build_learner(
            LearnerSettings(buffer=40, max_epochs=5),
            seed=0,
            prior="auto",
            anchor=10.0,
            health=HealthSettings(health="off"),
            evidence=EvidenceSettings(**{"residual_gain": "evidence", **ev}),
        )
        X, Y = points(truth, 300, seed=1)
        for x, y in zip(X, Y):
            learner.observe(x, y)
        return learner.model.gain

    right = gains(Plant(dagon()))
    assert right.max() < 0.3
    wrong = gains(Plant(PlantParams.load("wrong-damping-x3")))
    assert wrong.min() > 0.9
    assert np.all(gains(Plant(dagon()), residual_gain="one") == 1.0)
