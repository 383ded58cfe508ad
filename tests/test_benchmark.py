"""The closed-loop benchmark: splits that keep tuning and reporting apart, rows that mean what they
say (a true oracle, a nominal-model MPC, baselines from the nominal plant), the statistics, and the
command's files."""

import csv
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from experiments import benchmark as bm
from experiments.benchmark_cmd import BenchmarkConfig, plan, row_label, track_config
from experiments.cli import main
from experiments.config import build


def test_the_splits_share_nothing_but_nominal_and_meet_their_sizes():
    tune, test = bm.SPLITS["tune"], bm.SPLITS["test"]
    refs = lambda s, data: {c.reference for c in bm.cases(s, data)}  # noqa: E731
    assert not (refs("tune", True) | refs("tune", False)) & (refs("test", True) | refs("test", False))
    assert not set(tune.seeds) & set(test.seeds)
    assert {s.name for s in tune.scenarios} & {s.name for s in test.scenarios} == {"nominal"}
    for data in (True, False):
        cs = bm.cases("test", data)
        assert len({c.reference for c in cs}) >= 4 and len({c.seed for c in cs}) >= 3
        assert len({c.scenario for c in cs}) >= 4 and sum(s.variant for s in {c.scenario for c in cs}) >= 2
        assert ("dagon" in {c.reference for c in cs}) == data  # the real log's velocities when a file is given
        assert "random-smooth" in {c.reference for c in cs}
    # every default so far was chosen on survey, nominal, seeds 0-2: the tune split
    assert "survey" in tune.references and {0, 1, 2} <= set(tune.seeds)


def test_rows_with_settings_of_their_own():
    r = bm.parse_row("linear(prior=dagon, anchor=30, max_epochs=5)")
    assert r.controller == "linear" and dict(r.settings) == {"prior": "dagon", "anchor": "30", "max_epochs": "5"}
    assert (
        r.label
        == "linear(anchor=30, max_epochs=5, prior=dagon)"
        == bm.parse_row("linear(max_epochs=5,anchor=30,prior=dagon)").label
    )
    assert bm.split_specs("mppi,linear(anchor=30, rate_weight=20),pid") == [
        "mppi",
        "linear(anchor=30, rate_weight=20)",
        "pid",
    ]
    with pytest.raises(ValueError):
        bm.parse_row("linear(anchor)")


def test_bootstrap_interval_of_the_mean():
    rng = np.random.default_rng(0)
    x = rng.normal(2.0, 1.0, 400)
    lo, hi = bm.bootstrap_ci(x)
    half = 1.96 / math.sqrt(400)
    assert lo < x.mean() < hi and abs((hi - lo) / 2 - half) < 0.02  # the normal-theory half width
    assert bm.bootstrap_ci(np.array([1.0, 1.0, 1.0])) == (1.0, 1.0)


def test_the_summary_computes_ratios_shares_and_paired_differences():
    cases = [bm.Case("test", f"ref{i}", bm.Scenario("nominal"), 10) for i in range(20)]
    rng = np.random.default_rng(1)
    rows = [
        bm.Row("oracle-linear", "oracle-linear"),
        bm.Row("nominal-linear", "nominal-linear"),
        bm.Row("pid", "pid"),
        bm.Row("linear / a", "linear"),
        bm.Row("linear / b", "linear"),
    ]
    results = {}
    for c in cases:
        o = rng.uniform(0.004, 0.006)
        vals = {
            "oracle-linear": o,
            "nominal-linear": 1.1 * o,
            "pid": 2.0 * o,
            "linear / a": 1.2 * o,
            "linear / b": 1.5 * o,
        }
        for k, v in vals.items():
            results[(c.key, k)] = {"rmse_total": v, "solve_ms_median": 1.0, "realtime_factor": 10.0}
    s = bm.summarise(results, rows, cases)
    by = {r["row"]: r for r in s["rows"]}
    assert by["linear / a"]["ratio_mean"] == pytest.approx(1.2) and by["linear / b"]["ratio_mean"] == pytest.approx(1.5)
    assert by["linear / a"]["beats_pid"] == 1.0 and by["linear / a"]["beats_nominal"] == 0.0
    assert by["linear / a"]["below_pid_mean"] == pytest.approx(0.4)
    assert by["pid"]["ratio_best_mean"] == pytest.approx(2.0)
    (pair,) = s["pairs"]
    assert pair["ratio"] == pytest.approx(0.8) and pair["significant"] and pair["a_better_share"] == 1.0
    assert not s["sanity"]["oracle_beaten"]


def test_the_oracle_knows_the_variant_and_the_baselines_do_not():
    """With --params a variant, the oracle's plan differs from the nominal-model MPC's from the same
    state, and PID's gains are the nominal plant's."""
    from dynamics.plant.equations import Plant
    from dynamics.plant.params import PlantParams, dagon
    from mpc.base import Limits
    from mpc.build import make_controller

    nominal, heavy = Plant(dagon()), Plant(PlantParams.load("heavy"))
    limits = Limits.from_plant(nominal)
    from mpc.linear import LinearSettings

    ref = np.tile([0.2, 0.0, 0.1], (8, 1))
    plans = {}
    for name in ("oracle-linear", "nominal-linear"):
        ctrl = make_controller(name, nominal, None, limits, LinearSettings(horizon=8), truth=heavy)
        plans[name] = ctrl.act(np.array([0.05, 0.0, 0.0]), ref, 0.0)[0]
    assert np.abs(plans["oracle-linear"] - plans["nominal-linear"]).max() > 0.05
    pid = make_controller("pid", nominal, None, limits, truth=heavy)
    pid_nominal = make_controller("pid", nominal, None, limits)
    np.testing.assert_array_equal(pid.kp, pid_nominal.kp)
    assert not np.allclose(pid.kp, make_controller("pid", heavy, None, limits).kp)


def test_under_a_fault_the_oracle_recovers_better_than_the_nominal_model():
    from experiments.closed_loop import TrackConfig, run_track

    common = dict(scenario="thruster-failure@25", duration=55.0, warmup=20.0, estimator="raw", reference="zigzag")
    oracle = run_track(TrackConfig.of(controller="oracle-linear", **common))[1]
    nominal = run_track(TrackConfig.of(controller="nominal-linear", **common))[1]
    assert oracle["after_fault_rmse_total"] < 0.9 * nominal["after_fault_rmse_total"]
    # before the fault they plan on the same plant: nearly the same tracking
    before = TrackConfig.of(controller="oracle-linear", **{**common, "scenario": "nominal"})
    a, b = run_track(before)[1], run_track(replace(before, controller="nominal-linear"))[1]
    assert a["rmse_total"] == pytest.approx(b["rmse_total"], rel=0.02)


def test_benchmark_quick_writes_its_files_and_resumes(tmp_path, capsys, dagon_csv):
    out = tmp_path / "b"
    args = [
        "benchmark",
        "--quick",
        "--duration",
        "54",
        "--warmup",
        "30",
        "--controllers",
        "linear,oracle-linear,nominal-linear,pid",
        "--data",
        str(dagon_csv),
        "--out",
        str(out),
        "--workers",
        "0",
        "--no-progress",
    ]
    assert main(args) == 0, capsys.readouterr().err
    with open(out / "cases.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:14] == [
        "split",
        "controller",
        "strategy",
        "reference",
        "scenario",
        "seed",
        "rmse_total",
        "rmse_u",
        "rmse_v",
        "rmse_r",
        "after_fault_rmse_total",
        "effort",
        "solve_ms_median",
        "realtime_factor",
    ]
    # the tune split by default: CI's quick benchmark never looks at a held-out case
    assert len(rows) == 4 * 4 and {r["split"] for r in rows} == {"tune"}
    assert {r["reference"] for r in rows} == {"survey", "steps"}
    s = json.loads((out / "summary.json").read_text())
    by = {r["row"]: r for r in s["rows"]}
    assert by["oracle-linear"]["ratio_mean"] == pytest.approx(1.0)
    lo, hi = by["linear / fifo"]["ratio_ci"]
    assert lo <= by["linear / fifo"]["ratio_mean"] <= hi
    assert by["linear / fifo"]["ratio_ci_groups"] == 4  # two references x two scenarios, one seed each
    assert "] G=4 |" in (out / "summary.md").read_text()
    assert 0 <= by["linear / fifo"]["beats_pid"] <= 1
    assert by["linear / fifo"]["ratio_mean"] < 1.6  # the physics-informed default near its oracle (1.18 here)
    assert not s["sanity"]["oracle_beaten"]  # the oracle is at least as good as its nominal and learned rows
    for f in ("summary.csv", "summary.md", "ratio.png", "config.toml"):
        assert (out / f).is_file()
    summary = next(out.rglob("summary.json"))
    run = next(p for p in out.rglob("summary.json") if p != out / "summary.json")
    before = run.stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 0  # finished runs are reused
    assert run.stat().st_mtime_ns == before and summary.exists()
    assert main([*args, "--list"]) == 0 and "4 cases" in capsys.readouterr().out


def test_a_row_with_planner_settings_gets_the_oracle_with_the_same_settings():
    """An oracle is a row's bound only when it plans with the same planner settings."""
    from experiments.benchmark_cmd import BenchmarkConfig, plan
    from experiments.cli import build_parser, command_settings

    args = build_parser().parse_args(
        [
            "benchmark",
            "--quick",
            "--controllers",
            "linear(prior=physics, rate_weight=20),oracle-linear,nominal-linear,pid",
        ]
    )
    _, rows, _ = plan(command_settings(BenchmarkConfig, args))
    labels = [r.label for r, _ in rows]
    assert "oracle-linear(rate_weight=20)" in labels and "nominal-linear(rate_weight=20)" in labels
    row = bm.parse_row("linear(prior=physics, rate_weight=20)")
    assert bm.planner_key(row) == ("linear", (("rate_weight", "20"),))  # prior is not a planner setting
    assert bm.reference_row(row, "truth").label == "oracle-linear(rate_weight=20)"


def test_cluster_bootstrap_resamples_groups_and_holm_adjusts():
    """Seeds of one (reference, scenario) group move together: resampling the groups gives a wider
    interval than treating their seeds as independent cases; Holm's adjustment is monotone in p and
    never below the raw p."""
    rng = np.random.default_rng(2)
    effects = rng.normal(0.0, 1.0, 8)  # 8 groups, each with its own level
    values = np.repeat(effects, 3) + rng.normal(0.0, 0.05, 24)  # 3 seeds a group, nearly equal
    groups = np.repeat([f"g{i}" for i in range(8)], 3)
    lo_c, hi_c = bm.bootstrap_ci(values, groups=groups)
    lo_i, hi_i = bm.bootstrap_ci(values)
    assert (hi_c - lo_c) > 1.4 * (hi_i - lo_i)  # sqrt(3) wider in theory
    assert lo_c < values.mean() < hi_c
    assert bm.bootstrap_p(values + 10.0, groups=groups) < 0.01 and bm.bootstrap_p(values - values.mean()) > 0.5
    p = [0.01, 0.04, 0.03, 0.5]
    adj = bm.holm(p)
    assert adj == pytest.approx([0.04, 0.09, 0.09, 0.5])  # 4 x 0.01, 3 x 0.03, max(2 x 0.04, 0.09), 0.5
    assert all(a >= q for a, q in zip(adj, p))


def test_the_summary_tests_over_groups_and_prints_their_number():
    """Four (reference, scenario) groups of three seeds, one strategy better on every case: the pair's p is
    the sign-flip test's exact 2 / 2^4 (not significant, whatever the seeds say), the intervals are the t
    intervals over the four groups' means, and the tables print G=4 beside each interval."""
    from types import SimpleNamespace

    from experiments.benchmark_cmd import _ci, render_md, summary_table

    cases = [bm.Case("test", f"ref{i}", bm.Scenario("nominal"), s) for i in range(4) for s in (10, 11, 12)]
    rows = [
        bm.Row("oracle-linear", "oracle-linear"),
        bm.Row("linear / fifo", "linear"),
        bm.Row("linear / riro", "linear"),
    ]
    rng = np.random.default_rng(5)
    results = {}
    for c in cases:
        level = 1.1 + 0.1 * int(c.reference[-1])  # a group's level, shared by its seeds
        a = level + rng.normal(0.0, 0.01)
        for label, v in (("oracle-linear", 1.0), ("linear / fifo", a), ("linear / riro", 1.05 * a)):
            results[(c.key, label)] = {"rmse_total": 0.01 * v}
    s = bm.summarise(results, rows, cases)
    (pair,) = s["pairs"]
    assert pair["a_better_share"] == 1.0 and pair["groups"] == 4
    assert pair["p"] == pytest.approx(0.125) and not pair["significant"]  # the old bootstrap said 0.00025
    fifo = next(r for r in s["rows"] if r["row"] == "linear / fifo")
    assert fifo["ratio_ci_groups"] == fifo["ratio_best_ci_groups"] == 4
    gm = np.array(
        [
            np.mean([results[(c.key, "linear / fifo")]["rmse_total"] / 0.01 for c in cases[3 * i : 3 * i + 3]])
            for i in range(4)
        ]
    )
    half = 3.182446 * gm.std(ddof=1) / 2  # t(0.975, 3) * sd / sqrt(4)
    assert fifo["ratio_ci"] == pytest.approx((gm.mean() - half, gm.mean() + half), rel=1e-5)
    head, body = summary_table(s)
    md = render_md({**s, "split": "test"}, head, body, SimpleNamespace(warmup=20.0, duration=100.0), len(cases))
    line = next(x for x in md.splitlines() if x.startswith("| linear / fifo |"))
    assert line.count(" G=4") == 2  # both ratio intervals
    assert "[0.952, 0.952] G=4" in md  # the pair's interval: riro is 5% above fifo on every case
    one = {"ratio_mean": 1.2, "ratio_ci": bm.group_ci([1.1, 1.3], ["a", "a"]), "ratio_ci_groups": 1}
    assert _ci(one, "ratio") == "1.20 [—] G=1"  # one group: no interval


def test_practitioner_rows_and_repeats_in_the_summary():
    """The learned row is compared per case with the best row that learns nothing (nominal models and PID on
    ukf-physics too); a repeat row is summarised as the run-to-run spread, not as a paired setting."""
    cases = [bm.Case("test", f"ref{i}", bm.Scenario("nominal"), 10) for i in range(12)]
    rows = [
        bm.Row("oracle-linear", "oracle-linear"),
        bm.Row("nominal-linear", "nominal-linear"),
        bm.Row("nominal-linear(estimator=ukf-physics)", "nominal-linear", (("estimator", "ukf-physics"),)),
        bm.Row("pid", "pid"),
        bm.Row("linear / fifo", "linear"),
        bm.Row("linear(repeat=1) / fifo", "linear", (("repeat", "1"),)),
    ]
    results = {}
    for i, c in enumerate(cases):
        o = 0.005
        vals = {
            "oracle-linear": o,
            "nominal-linear": 1.5 * o,
            "nominal-linear(estimator=ukf-physics)": (1.1 if i % 2 else 1.3) * o,  # better than the learned on half
            "pid": 2.0 * o,
            "linear / fifo": 1.2 * o,
            "linear(repeat=1) / fifo": (1.2 if i % 3 else 1.32) * o,
        }
        for k, v in vals.items():
            results[(c.key, k)] = {"rmse_total": v, "solve_ms_median": 1.0, "realtime_factor": 10.0}
    s = bm.summarise(results, rows, cases)
    by = {r["row"]: r for r in s["rows"]}
    lin = by["linear / fifo"]
    assert lin["nominal_row"] == "nominal-linear"  # the first nominal row, not its ukf-physics twin
    assert lin["beats_practitioner"] == pytest.approx(0.5)
    assert lin["practitioner_ratio_mean"] == pytest.approx(np.mean([1.2 / 1.1, 1.2 / 1.3]))
    assert lin["pid_ratio_mean"] == pytest.approx(0.6) and lin["below_pid_mean"] == pytest.approx(0.4)
    assert "beats_practitioner" not in by["pid"]
    assert s["pairs"] == []  # a repeat is not paired with its run
    (rep,) = s["repeats"]
    assert rep["row"] == "linear / fifo" and rep["runs"] == ["linear / fifo", "linear(repeat=1) / fifo"]
    assert rep["ratio_best"][0] == pytest.approx(1.2) and rep["ratio_best"][1] == pytest.approx(1.24)
    assert rep["case_spread_median"] == pytest.approx(0.0)
    assert rep["case_spread_p90"] == pytest.approx(0.12 / 1.26, rel=1e-6)


def test_the_default_prior_is_compared_per_case_with_the_better_single_prior():
    cases = [bm.Case("wrong-test", "zigzag", bm.Scenario(f"m{i}", "nominal", f"m{i}"), 10) for i in range(4)]
    rows = [
        bm.Row("linear / fifo", "linear"),
        bm.Row("linear(prior=physics) / fifo", "linear", (("prior", "physics"),)),
        bm.Row("linear(prior=none) / fifo", "linear", (("prior", "none"),)),
        bm.Row("linear(prior=none) / riro", "linear", (("prior", "none"),)),
    ]
    rmse = {  # per case: default, physics, none (riro: never the better)
        0: (0.010, 0.008, 0.020),
        1: (0.012, 0.200, 0.010),
        2: (0.009, 0.010, 0.011),
        3: (0.010, 0.500, 0.008),
    }
    results = {}
    for i, c in enumerate(cases):
        for row, v in zip(rows, (*rmse[i], 1.0)):
            results[(c.key, row.label)] = {"rmse_total": v}
    by = {r["row"]: r for r in bm.summarise(results, rows, cases)["rows"]}
    lin = by["linear / fifo"]
    assert lin["prior_rows"] == ["linear(prior=physics) / fifo", "linear(prior=none) / fifo"]
    ratios = [0.010 / 0.008, 0.012 / 0.010, 0.009 / 0.010, 0.010 / 0.008]
    assert lin["prior_ratio_mean"] == pytest.approx(np.mean(ratios))
    assert lin["prior_ratio_max"] == pytest.approx(max(ratios))
    assert "prior_rows" not in by["linear(prior=none) / fifo"]  # a single-prior row is not compared


def test_the_wrong_prior_splits_are_the_familys_members():
    from dynamics.plant.family import members

    for split in ("tune", "test"):
        cs = bm.cases(f"wrong-{split}", have_data=False)
        assert {c.scenario.params for c in cs} == {m.name for m in members(split)}
        assert all(c.scenario.scenario == "nominal" and c.scenario.variant for c in cs)
    tune, test = bm.cases("wrong-tune", False), bm.cases("wrong-test", False)
    assert not {c.reference for c in tune} & {c.reference for c in test}
    assert not {c.seed for c in tune} & {c.seed for c in test}
    assert {c.reference for c in tune} <= set(bm.SPLITS["tune"].references)
    assert {c.reference for c in test} <= set(bm.SPLITS["test"].references)


def test_repeats_add_rows_with_another_learner_seed():
    assert bm.repeat_of("linear(anchor=3, repeat=2) / fifo") == ("linear(anchor=3) / fifo", 2)
    assert bm.repeat_of("linear(repeat=1) / fifo") == ("linear / fifo", 1)
    assert bm.repeat_of("linear / fifo") == ("linear / fifo", 0)
    cfg = build(BenchmarkConfig, {"controllers": ("linear", "oracle-linear", "pid"), "repeats": 2})
    _, rows, _ = plan(cfg)
    labels = [row_label(r, s) for r, s in rows]
    assert labels == [
        "linear / fifo",
        "oracle-linear",
        "pid",
        "linear(repeat=1) / fifo",
        "linear(repeat=2) / fifo",
    ]
    case = bm.cases("tune", False, True)[0]
    a = track_config(cfg, case, rows[0][0], "fifo", None)
    b = track_config(cfg, case, rows[3][0], "fifo", None)
    assert (a.learner.repeat, b.learner.repeat) == (0, 1) and a.seed == b.seed


def test_a_repeat_draws_another_learner_on_the_same_case():
    from dynamics.learned.online import LearnerSettings, build_learner

    X = np.random.default_rng(0).normal(size=(40, 6))
    Y = X[:, :3] * 0.1
    preds = []
    for repeat in (0, 0, 1):
        learner = build_learner(LearnerSettings(repeat=repeat), seed=3)
        learner.model.fit(X, Y, max_epochs=2)
        preds.append(learner.model.predict(X[:5])[0])
    np.testing.assert_array_equal(preds[0], preds[1])  # the same run twice: the same numbers
    assert np.abs(preds[0] - preds[2]).max() > 1e-6  # a repeat: another draw


def test_a_row_on_the_default_estimator_spelt_out_is_on_the_oracles_estimator():
    assert bm.estimator_of(bm.parse_row("nominal(estimator=ukf-learned-q)")) == bm.estimator_of(bm.parse_row("oracle"))
    assert bm.estimator_of(bm.parse_row("nominal(estimator=ukf-physics)")) == "ukf-physics"
