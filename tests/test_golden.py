"""Golden-file regression tests (as do-mpc's closed-loop tests): short ``auv replay``, ``auv track`` and
``auv estimate`` runs compared with the numbers stored in tests/golden/. Two kinds of run:

- runs with no learning in the loop (PID and the oracle QP acting on the raw measurement) are
  deterministic up to the last bits of float64 kernels: PID compared to 1e-4 relative, the QP oracle
  to 1e-3 (OSQP's tolerance), with an absolute floor of 1e-5, time series included (``check_exact``);
- runs that learn (the replay, the learned filter, closed loops that learn online) decide on the last
  bits of float32 training (early stopping compares epoch losses), so on another CPU, or another
  training engine, they take other paths, as another seed would. They are run on several seeds and
  compared as samples (``check_spread``): each figure's mean over the seeds must agree with the golden
  seeds' mean by Welch's test at level 0.001 per test (Bonferroni-divided over its figures; the false
  alarm rate if a machine's runs are like fresh seeds), and their means must lie within a factor
  ``MEAN_RATIO`` of each other (with 3-5 seeds Welch's test alone lets a wide spread hide a shift; the
  seeds' own means move by well under 1.3x here). On the machine and engine that wrote the files the
  figures are equal; a 1.5x regression fails anywhere.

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

from .stats import check_same

GOLDEN = Path(__file__).with_name("golden")
UPDATE = os.environ.get("AUV_UPDATE_GOLDEN") == "1"
RTOL, ATOL = 1e-4, 1e-5  # ATOL: m/s, rad/s, N near zero (the QP oracle solves to ~1e-6)
ALPHA = 0.001
MEAN_RATIO = 1.5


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


def _stored(name: str, got: dict) -> dict | None:
    path = GOLDEN / f"{name}.json"
    if UPDATE:
        path.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        pytest.skip(f"wrote {path}")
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
    """Each figure's per-seed values against the golden seeds' (Welch, level ALPHA over the figures)."""
    want = _stored(name, per_seed)
    assert set(want) == set(per_seed), f"{name}: figures differ: {sorted(set(want) ^ set(per_seed))}"
    for k, values in per_seed.items():
        check_same(f"{name}: {k}", want[k], values, ALPHA / len(per_seed))
        check_ratio(f"{name}: {k}", want[k], values)


def check_ratio(name: str, want: list[float], got: list[float]) -> None:
    """The means of ``got`` and ``want`` (positive figures) within a factor MEAN_RATIO."""
    a, b = sum(want) / len(want), sum(got) / len(got)
    if a > 0 and b > 0:
        assert max(a, b) / min(a, b) <= MEAN_RATIO, f"{name}: mean {b:.6g} against {a:.6g}, beyond {MEAN_RATIO}x"


def column(path: Path, name: str, every: int) -> list[float]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [float(r[name]) if r[name] != "" else float("nan") for r in rows[::every]]


STRATEGIES = ("fifo", "riro", "threshold", "reservoir")


def test_replay_golden(tmp_path, dagon_csv):
    out = tmp_path / "r"
    argv = ["replay", "--data", str(dagon_csv), "--strategy", ",".join(STRATEGIES), "--seeds", "0,1,2,3,4"]
    argv += ["--limit", "60", "--hidden", "16,16", "--members", "5", "--workers", "0", "--no-progress"]
    assert main([*argv, "--out", str(out)]) == 0
    got: dict[str, list[float]] = {}
    for s in STRATEGIES:
        for seed in range(5):
            summ = json.loads((out / "ensemble" / s / f"seed{seed}" / "summary.json").read_text())
            for k in ("cumulative_mse", "final_mse", "dataset_use"):
                got.setdefault(f"{s}.{k}", []).append(summ[k])
    check_spread("replay", got)


def track(out, *args: str) -> dict:
    """``auv track`` for 75 s (RMSE after 30 s) with ``args``; its summary."""
    argv = ["track", *args, "--duration", "75", "--warmup", "30", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    return json.loads((out / "summary.json").read_text())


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


@pytest.mark.parametrize(
    "controller, prior", [("linear", "none"), ("linear", "physics"), ("linear", "auto"), ("mppi", "none")]
)
def test_track_golden_learning(tmp_path, controller, prior):
    """Learning in the loop: three seeds, their RMSEs as a sample."""
    extra = ["--samples", "256", "--horizon", "10"] if controller == "mppi" else []
    got: dict[str, list[float]] = {"rmse_total": [], "estimate_rmse_total": []}
    for seed in range(3):
        s = track(tmp_path / f"t{seed}", "--controller", controller, "--prior", prior, "--seed", str(seed), *extra)
        for k in got:
            got[k].append(s[k])
    check_spread(f"track-{controller}-{prior}", got)


def test_estimate_golden(tmp_path):
    out = tmp_path / "e"
    filters = ("ukf-learned-q", "ukf-physics", "random-walk")
    argv = ["estimate", "--source", "sim", "--duration", "90", "--calibration", "90", "--seed", "0,1,2,3"]
    assert main([*argv, "--estimator", ",".join(filters), "--out", str(out), "--no-progress"]) == 0
    got: dict[str, list[float]] = {}
    for seed in range(4):
        s = json.loads((out / f"seed{seed}" / "summary.json").read_text())
        for n in filters:
            for k in ("rmse_u", "rmse_v"):
                got.setdefault(f"{n}.{k}", []).append(s[n][k])
            for a in "uv":
                got.setdefault(f"{n}.coverage_2sigma_{a}", []).append(s[n]["coverage_2sigma"][a])
    check_spread("estimate", got)


def test_the_spread_check_passes_fresh_seeds_and_fails_a_regression():
    """The check itself: other seeds of the same runs pass, the same runs 2x worse fail."""
    from .stats import welch

    golden = {"cum": [1.00, 1.08, 0.95, 1.03, 0.99]}
    fresh = {"cum": [1.05, 0.97, 1.01, 1.10, 0.96]}
    worse = {"cum": [2 * v for v in fresh["cum"]]}
    for k in golden:
        check_same(k, golden[k], fresh[k], ALPHA)
        with pytest.raises(AssertionError, match="Welch"):
            check_same(k, golden[k], worse[k], ALPHA)
    assert welch([1.0, 1.0], [1.0, 1.0])[0] == 0 and welch([1.0, 1.0], [2.0, 2.0])[0] == math.inf
    # a wide spread hides a 1.6x shift from Welch's test on three seeds; the ratio bound catches it
    wide, shifted = [0.5, 1.0, 1.5], [0.8, 1.6, 2.4]
    check_same("wide", wide, shifted, ALPHA)
    check_ratio("wide", wide, [1.1 * v for v in wide])
    with pytest.raises(AssertionError, match="beyond"):
        check_ratio("wide", wide, shifted)
