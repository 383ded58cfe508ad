"""The evidence-weighted model: the physics model and one with no prior, averaged by their predictions
of points neither had trained on."""

import numpy as np
import pytest
import torch

from dynamics.learned.evidence import EvidenceSettings, EvidenceWeighted
from dynamics.learned.models import ModelConfig
from dynamics.learned.online import LearnerSettings, build_learner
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
    """The default learner (``--prior auto``) on Dagon's file, fed points of ``truth``: P(physics) per
    output after each offered point [steps, 3]."""
    settings = LearnerSettings(buffer=40, max_epochs=5)
    learner = build_learner(settings, seed=0, prior="auto", anchor=10.0)
    X, Y = points(truth, 40 + steps, seed=1)
    learner.warm_start(X[:40], Y[:40])
    learner.model.fit(learner.buffer.X, learner.buffer.Y, max_epochs=200, patience=20)
    out = []
    for x, y in zip(X[40:], Y[40:]):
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
    # on Dagon the file is the truth: the physics model keeps the weight on every output
    assert right[-40:].mean(0).min() > 0.9
    # thruster 1 reversed: its thrust is mostly along u, where the anchored residual cannot overturn it, so
    # the u output moves to the free model
    assert wrong[-40:, 0].mean() < 0.05
    assert wrong[-40:].mean() < right[-40:].mean() - 0.3


def test_the_weight_is_one_until_the_free_model_is_fitted_and_then_starts_at_the_prior():
    m = EvidenceWeighted(6, 3, CFG, seed=0, settings=EvidenceSettings(prior_weight=0.8))
    np.testing.assert_array_equal(m.weights_now, np.ones(3))
    X, Y = points(Plant(dagon()), 60, seed=0)
    m.fit(X, Y, max_epochs=3)
    np.testing.assert_allclose(m.weights_now, 0.8)


def fitted_mixture(weights) -> EvidenceWeighted:
    m = EvidenceWeighted(6, 3, CFG, seed=0)
    X, Y = points(Plant(PlantParams.load("heavy")), 200, seed=0)
    m.fit(X, Y, max_epochs=40)
    m.log_odds = np.log(np.asarray(weights) / (1 - np.asarray(weights)))
    return m


def test_the_mixture_is_the_weighted_mean_and_its_spread_holds_the_doubt_between_the_models():
    w = np.array([0.7, 0.2, 0.95])
    m = fitted_mixture(w)
    X, _ = points(Plant(dagon()), 50, seed=3)
    mp, sp = m.physics.predict(X)
    mf, sf = m.free.predict(X)
    mean, std = m.predict(X)
    np.testing.assert_allclose(mean, w * mp + (1 - w) * mf, atol=1e-12)
    # the members' variances weighed, plus the spread between the two models' means
    np.testing.assert_allclose(std**2, w * sp**2 + (1 - w) * sf**2 + w * (1 - w) * (mp - mf) ** 2, rtol=1e-9)
    assert np.all(std**2 > w * sp**2 + (1 - w) * sf**2)  # the models disagree somewhere on every point
    np.testing.assert_allclose(m.uncertainty(X), std.mean(1))
    xt = torch.tensor(np.repeat(X[None, :9], m.copies, 0), dtype=torch.float32)
    np.testing.assert_allclose(m.torch_forward(xt).mean(0).numpy(), mean[:9], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(m.sample(X[:9]).mean(0), mean[:9], rtol=1e-4, atol=1e-5)
    f, r, s = m.predict_parts(X)  # the filter's parts: what is not the physics residual, and w times it
    np.testing.assert_allclose(f + r, mean, atol=1e-12)
    np.testing.assert_allclose(s, std)


def test_the_planners_fused_rollout_and_written_out_jacobians_are_the_mixtures():
    m = fitted_mixture([0.6, 0.3, 0.9])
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


def test_a_point_is_scored_by_the_models_as_they_were_before_the_last_fits():
    m = EvidenceWeighted(6, 3, CFG, seed=0, settings=EvidenceSettings(evidence_lead=5))
    X, Y = points(Plant(dagon()), 80, seed=0)
    m.fit(X[:40], Y[:40], max_epochs=3)
    for i in range(40, 45):  # the first `lead` points: no model `lead` points old yet
        m.weigh(X[i], Y[i])
        m.fit(X[: i + 1], Y[: i + 1], max_epochs=1)
    assert m.scored == 0
    taken = m._newer  # taken at the first of those points: it scores the next ones
    assert taken is not None
    live = m.free.predict(X[50:51])[0]
    m.weigh(X[45], Y[45])
    assert m.scored == 1 and m._older is taken
    assert not np.allclose(m.free.predict_at(taken[1], X[50:51])[0], live)  # the old weights are not the live ones
    np.testing.assert_array_equal(m.free.predict(X[50:51])[0], live)  # and scoring with them kept the live ones


@pytest.mark.parametrize(
    "bad",
    [
        dict(prior_weight=1.0),
        dict(evidence_memory=0.0),
        dict(evidence_clip=0.0),
        dict(evidence_lead=-1),
        dict(evidence_dof=0.0),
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
    first = np.argmax(np.isfinite(cols["stored"]))  # the first point offered after the buffer's first fit
    # the physics model alone until the free model's first fit, on the first half of the buffer's fill ...
    assert np.all(w[:50] == 1.0)
    # ... whose second half is held out and scored: the weight moves before the first stream point
    assert np.any(w[:first] < 1.0)
    assert (cols["status"][:first] == "open-loop").all()  # the excitation until the buffer's first fit
    assert 0 <= s["prior_weight_mean"] <= 1
    for a in "uvr":
        assert s[f"prior_weight_{a}_final"] == pytest.approx(w[-1, "uvr".index(a)])
    physics_cols, physics = run_track(TrackConfig.of(prior="physics", duration=20.0, warmup=5.0, out=str(tmp_path)))
    assert np.isnan(physics_cols["prior_weight_u"]).all() and physics["prior_weight_mean"] is None
    assert "/learner/prior_weight" not in {t.name for t in track_topics(physics_cols)}
