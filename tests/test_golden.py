"""Golden-file regression tests (as do-mpc's closed-loop tests): short ``auv replay``, ``auv track`` and
``auv estimate`` runs compared with the numbers stored in tests/golden/. Two kinds of run:

- runs with no learning in the loop (PID and the oracle QP acting on the raw measurement) are
  deterministic up to the last bits of float64 kernels: PID compared to 1e-4 relative, the QP oracle
  to 1e-3 (OSQP's tolerance), with an absolute floor of 1e-5, time series included (``check_exact``);
  the physics UKF and the random walk of ``auv estimate`` learn nothing and are compared the same way;
- runs that learn (the replay, the learned filter, closed loops that learn online) decide on the last
  bits of float32 training (early stopping compares epoch losses), so on another CPU, or another
  training engine, they take other paths, as another seed would. They are run on several seeds
  (``SEEDS``) and compared as samples (``check_spread``, ``tests/stats.check_median``): each figure's
  interquartile mean over the seeds (of its logs) must lie within a factor of the golden seeds', at
  least MEDIAN_RATIO (1.15), more where the seeds spread more (the two-sided 1% bound from the pooled
  standard deviation of the logs). One 2-3x seed does not move it, as it moves a mean. On the machine that wrote the
  files the figures are equal and every figure but those in WIDE fails a 1.2x shift; on another,
  bench/golden_false_alarm.py measures the false-alarm and detection rates (docs/design.md, "Tests").

After an intended change of numbers: ``AUV_UPDATE_GOLDEN=1 python -m pytest tests/test_golden.py``,
and say in the commit why they moved.
"""

import csv
import json
import math
import os
from pathlib import Path

import pytest

from experiments.cli import main

from .stats import check_median, median_ratio, median_ratio_fails, median_tolerance

GOLDEN = Path(__file__).with_name("golden")
UPDATE = os.environ.get("AUV_UPDATE_GOLDEN") == "1"
RTOL, ATOL = 1e-4, 1e-5  # ATOL: m/s, rad/s, N near zero (the QP oracle solves to ~1e-6)
MEDIAN_RATIO = 1.15


def flatten(x, prefix=""):
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    if isinstance(x, (list, tuple)):
        out = {}
        for i, v in enumerate(x):
            out.update(flatten(v, f"{prefix}{i}."))
        return out
    return {prefix[:-1]: x}


def _stored(name: str, got: dict) -> dict:
    """The golden file ``name``; under AUV_UPDATE_GOLDEN=1 ``got``, written there first."""
    path = GOLDEN / f"{name}.json"
    if UPDATE:
        path.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        return got
    return json.loads(path.read_text())


def check_exact(name: str, got: dict, rtol: float = RTOL) -> None:
    """``got`` against the golden file ``name``, every number to ``rtol``."""
    want = _stored(name, got)
    g, w = flatten(got), flatten(want)
    assert set(g) == set(w), f"{name}: keys differ: missing {sorted(set(w) - set(g))}, new {sorted(set(g) - set(w))}"
    worst, where = 0.0, None
    for k, a in w.items():
        b = g[k]
        if isinstance(a, str) or a is None or isinstance(a, bool):
            assert b == a, f"{name}: {k} is {b!r}, golden {a!r}"
            continue
        if math.isnan(a) or math.isnan(b):
            assert math.isnan(a) and math.isnan(b), f"{name}: {k} is {b}, golden {a}"
            continue
        excess = abs(b - a) / (ATOL + rtol * abs(a))
        if excess > worst:
            worst, where = excess, (k, a, b)
    if worst > 1:
        k, a, b = where
        raise AssertionError(
            f"{name}: the largest difference is at {k}: {b!r} against the golden {a!r} "
            f"(relative {abs(b - a) / max(abs(a), 1e-300):.2e}, tolerance {rtol:g})"
        )


def check_spread(name: str, per_seed: dict[str, list[float]]) -> None:
    """Each figure's per-seed values against the golden seeds': interquartile means within check_median's bound."""
    want = _stored(name, per_seed)
    assert set(want) == set(per_seed), f"{name}: figures differ: {sorted(set(want) ^ set(per_seed))}"
    for k, values in per_seed.items():
        assert len(want[k]) == len(values), f"{name}: {k}: {len(values)} seeds, golden {len(want[k])}"
        check_median(f"{name}: {k}", want[k], values, MEDIAN_RATIO)


def column(path: Path, name: str, every: int) -> list[float]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [float(r[name]) if r[name] != "" else float("nan") for r in rows[::every]]


STRATEGIES = ("fifo", "riro", "threshold", "reservoir")
TRACK_LEARNING = [("linear", "none"), ("linear", "physics"), ("linear", "auto"), ("mppi", "none")]
# seeds per learning configuration (their interquartile mean is compared; bench/golden_false_alarm.py
# measures the false-alarm and 1.2x detection rates of each figure, docs/design.md "Tests")
SEEDS = {"replay": 20, "linear-none": 10, "mppi-none": 10, "linear-physics": 3, "linear-auto": 3, "estimate": 4}
FILTERS = ("ukf-learned-q", "ukf-physics", "random-walk")
LEARNED_FILTERS = ("ukf-learned-q",)
# figures whose spread over the test's seeds is too wide to resolve a 1.2x shift at a 1% false-alarm
# rate (bench/golden_false_alarm.py): they guard larger regressions only; what guards 20% for each is
# in docs/design.md ("Tests")
WIDE = {
    "replay: riro.dataset_use",
    "replay: threshold.dataset_use",
    "estimate: ukf-learned-q.coverage_2sigma_u",
    "estimate: ukf-learned-q.rmse_u",
    "estimate: ukf-learned-q.rmse_v",
    "track-linear-none: rmse_total",
    "track-mppi-none: rmse_total",
}


def dagon_path() -> Path:
    """The real Dagon log, as the ``dagon_csv`` fixture finds it (for bench/golden_false_alarm.py)."""
    from .conftest import DEFAULT_DAGON

    return Path(os.environ.get("AUV_DAGON_CSV") or DEFAULT_DAGON)


def replay_figures(tmp: Path, data: Path, seeds: list[int]) -> dict[str, list[float]]:
    """``auv replay`` of the four strategies on the first 60 points of the log: per-seed figures."""
    out = tmp / "r"
    argv = ["replay", "--data", str(data), "--strategy", ",".join(STRATEGIES), "--seeds", ",".join(map(str, seeds))]
    argv += ["--limit", "60", "--hidden", "16,16", "--members", "5", "--workers", "0", "--no-progress"]
    assert main([*argv, "--out", str(out)]) == 0
    got: dict[str, list[float]] = {}
    for s in STRATEGIES:
        for seed in seeds:
            summ = json.loads((out / "ensemble" / s / f"seed{seed}" / "summary.json").read_text())
            for k in ("cumulative_mse", "final_mse", "dataset_use"):
                got.setdefault(f"{s}.{k}", []).append(summ[k])
    return got


def track(out, *args: str) -> dict:
    """``auv track`` for 75 s (RMSE after 30 s) with ``args``; its summary."""
    argv = ["track", *args, "--duration", "75", "--warmup", "30", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    return json.loads((out / "summary.json").read_text())


def track_figures(tmp: Path, controller: str, prior: str, seeds: list[int]) -> dict[str, list[float]]:
    """Closed loops that learn online, one per seed: their RMSEs."""
    extra = ["--samples", "256", "--horizon", "10"] if controller == "mppi" else []
    got: dict[str, list[float]] = {"rmse_total": [], "estimate_rmse_total": []}
    for seed in seeds:
        s = track(tmp / f"t{seed}", "--controller", controller, "--prior", prior, "--seed", str(seed), *extra)
        for k in got:
            got[k].append(s[k])
    return got


def estimate_figures(tmp: Path, seeds: list[int]) -> dict[str, dict]:
    """``auv estimate`` of the three filters on simulated runs: the learned filter's per-seed figures
    ("learned") and the others' (no learning: the same numbers on every machine) per seed ("exact")."""
    out = tmp / "e"
    argv = ["estimate", "--source", "sim", "--duration", "90", "--calibration", "90"]
    argv += ["--seed", ",".join(map(str, seeds)), "--estimator", ",".join(FILTERS)]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 0
    learned: dict[str, list[float]] = {}
    exact: dict[str, dict] = {}
    for seed in seeds:
        s = json.loads((out / f"seed{seed}" / "summary.json").read_text())
        for n in FILTERS:
            figs = {k: s[n][k] for k in ("rmse_u", "rmse_v")}
            figs.update({f"coverage_2sigma_{a}": s[n]["coverage_2sigma"][a] for a in "uv"})
            if n in LEARNED_FILTERS:
                for k, v in figs.items():
                    learned.setdefault(f"{n}.{k}", []).append(v)
            else:
                exact.setdefault(f"seed{seed}", {})[n] = figs
    return {"learned": learned, "exact": exact}


def test_replay_golden(tmp_path, dagon_csv):
    check_spread("replay", replay_figures(tmp_path, dagon_csv, list(range(SEEDS["replay"]))))


@pytest.mark.parametrize("controller", ["pid", "oracle-linear"])
def test_track_golden_deterministic(tmp_path, controller):
    """No learning in the loop: the same numbers to the last bits, the time series too."""
    out = tmp_path / "t"
    s = track(out, "--controller", controller, "--estimator", "raw", "--scenario", "thruster-failure@40")
    got = {k: s[k] for k in ("rmse_u", "rmse_v", "rmse_r", "rmse_total", "effort", "after_fault_rmse_total")}
    for c in ("u", "v", "r", "n1", "est_u"):
        got[c] = column(out / "timeseries.csv", c, 25)
    # the oracle's QP solves to OSQP's tolerance: a plant without the C periods (no compiler) moves
    # its commands by ~1e-4 relative
    check_exact(f"track-{controller}", got, rtol=RTOL if controller == "pid" else 1e-3)


@pytest.mark.parametrize("controller, prior", TRACK_LEARNING)
def test_track_golden_learning(tmp_path, controller, prior):
    """Learning in the loop: several seeds, their RMSEs as a sample."""
    name = f"{controller}-{prior}"
    check_spread(f"track-{name}", track_figures(tmp_path, controller, prior, list(range(SEEDS[name]))))


def test_estimate_golden(tmp_path):
    """The learned filter's figures as a sample; the physics UKF and the random walk learn nothing
    (calibration tunes them on a grid), so they are compared number by number."""
    got = estimate_figures(tmp_path, list(range(SEEDS["estimate"])))
    check_exact("estimate-exact", got["exact"])
    check_spread("estimate", got["learned"])


def test_the_spread_check_passes_fresh_seeds_and_fails_a_regression():
    """The check itself: other seeds of the same runs pass, one 2-3x seed among them too (a heavy
    tail), and the same runs 1.2x worse, or better, fail."""
    golden = [1.00, 1.08, 0.95, 1.03, 0.99, 1.02, 0.97, 1.05]
    fresh = [1.05, 0.97, 1.01, 1.10, 0.96, 1.04, 0.99, 1.03]
    check_median("fresh", golden, fresh, MEDIAN_RATIO)
    check_median("a 2.6x seed", golden, [*fresh[:-1], 2.6], MEDIAN_RATIO)
    for scale in (1.2, 1 / 1.2):
        with pytest.raises(AssertionError, match="beyond"):
            check_median("shifted", golden, [scale * v for v in fresh], MEDIAN_RATIO)
    # the mean moves with the 2.6x seed (by 1.2x); the interquartile mean does not
    assert median_ratio(fresh, [*fresh[:-1], 2.6]) < 1.01
    assert median_ratio([1.0, 1.0], [1.0, 1.0]) == 1 and median_ratio([0.0], [1.0]) == math.inf


def _learning_golden() -> dict[str, dict[str, list[float]]]:
    names = ["replay", "estimate", *(f"track-{c}-{p}" for c, p in TRACK_LEARNING)]
    return {n: json.loads((GOLDEN / f"{n}.json").read_text()) for n in names}


@pytest.mark.skipif(UPDATE, reason="the golden files are being written")
def test_every_stored_learning_figure_catches_a_20_percent_regression():
    """Each stored learning figure, scaled by 1.2 (or divided by it), fails the check against itself;
    unscaled it passes. On the machine that wrote the files this is what a 20% regression gives (the
    same seeds); on another, bench/golden_false_alarm.py measures the rates. The figures in WIDE
    spread too much over seeds for that: their tolerance must stay above 1.2x (else move them out)."""
    for name, figs in _learning_golden().items():
        for k, v in figs.items():
            check_median(f"{name}: {k}", v, v, MEDIAN_RATIO)
            caught = [median_ratio_fails(v, [scale * x for x in v], MEDIAN_RATIO) for scale in (1.2, 1 / 1.2)]
            if f"{name}: {k}" in WIDE:
                assert not any(caught), f"{name}: {k} now resolves 1.2x: take it out of WIDE"
            else:
                assert all(caught), (
                    f"{name}: {k}: a 1.2x shift passes (tolerance {median_tolerance(v, v, MEDIAN_RATIO):.3f}x)"
                )
