"""The benchmark's statistics with few groups: the t interval over the (reference, scenario) groups' means
covers the mean as often as it says, the sign-flip test over the groups is exact, and the cluster bootstrap
used before is too confident with few groups (the test would have caught it)."""

import math

import numpy as np
import pytest
from scipy import stats

from experiments import benchmark as bm

REPLICATES = 400  # simulated benchmarks per number of groups (intervals)
NULL_REPLICATES = 1000  # under the null (p-values): a rate of 0.05 within +-0.007 (one binomial sd)
SEEDS = 3  # per group, as in the benchmark's splits
# a procedure that covers 95% lands within 0.95 +- 2.75 binomial sd (0.011 at 400 replicates) but for 0.6%
COVER = (0.92, 0.98)


def simulate(rng, n_groups: int, mean: float) -> tuple[np.ndarray, np.ndarray]:
    """A benchmark's per-case values: ``mean`` + a group's random effect (sd 1, shared by its seeds) + a
    seed's noise (sd 0.5)."""
    effects = rng.normal(0.0, 1.0, n_groups)
    values = mean + np.repeat(effects, SEEDS) + rng.normal(0.0, 0.5, SEEDS * n_groups)
    return values, np.repeat([f"g{i}" for i in range(n_groups)], SEEDS)


def coverage(n_groups: int, interval, mean: float = 1.2, seed: int = 35) -> float:
    rng = np.random.default_rng(seed + n_groups)
    hits = 0
    for _ in range(REPLICATES):
        v, g = simulate(rng, n_groups, mean)
        lo, hi = interval(v, g)
        hits += lo <= mean <= hi
    return hits / REPLICATES


def null_p(n_groups: int, test, seed: int = 53) -> np.ndarray:
    rng = np.random.default_rng(seed + n_groups)
    return np.array([test(*simulate(rng, n_groups, 0.0)) for _ in range(NULL_REPLICATES)])


@pytest.mark.parametrize("n_groups", [4, 8, 16])
def test_the_group_t_interval_covers_the_mean_95_percent(n_groups):
    # measured: 94.5% (G = 4), 95.25% (8), 95.75% (16)
    assert COVER[0] <= coverage(n_groups, bm.group_ci) <= COVER[1]


def test_the_cluster_bootstrap_under_covers_with_few_groups():
    """The interval used before: 81.25% at G = 4 and 89.25% at G = 8 (93.75% at 16) on the same
    simulations, outside the binomial band of a 95% interval."""
    boot = lambda v, g: bm.bootstrap_ci(v, groups=g)  # noqa: E731
    assert coverage(4, boot) < 0.85
    assert coverage(8, boot) < COVER[0]
    assert coverage(4, boot) < coverage(4, bm.group_ci) - 0.1


def test_the_sign_flip_test_is_exact_and_never_below_one_over_2_to_the_g_minus_1():
    four = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    groups = [0, 0, 1, 1, 2, 2, 3, 3]
    assert bm.sign_flip_p(four, groups) == pytest.approx(0.125, abs=1e-12)  # a sign test's 2 / 2^4
    assert bm.bootstrap_p(four, groups=groups) == pytest.approx(0.00025)  # the old p: 1 / its 4000 resamples
    assert bm.sign_flip_p(-np.asarray(four), groups) == pytest.approx(0.125, abs=1e-12)
    assert bm.sign_flip_p([0.3, 0.1, 0.5, 0.2, 0.4]) == pytest.approx(1 / 16, abs=1e-12)  # 5 groups of one
    # one group of the opposite sign, the smallest: 4 of 16 patterns as extreme (+-all, +-the small one flipped)
    assert bm.sign_flip_p([-0.1, 1.0, 2.0, 3.0]) == pytest.approx(0.25, abs=1e-12)
    assert bm.sign_flip_p([0.0, 0.0, 0.0]) == 1.0
    assert math.isnan(bm.sign_flip_p([math.nan]))
    # beyond EXACT_GROUPS a seeded Monte Carlo: deterministic, and at least 1 / (1 + n)
    many = np.linspace(0.1, 2.0, 20)
    assert bm.sign_flip_p(many, n=5000) == pytest.approx(1 / 5001) == bm.sign_flip_p(many, n=5000)
    # and it agrees with the exact p of the same groups within its binomial spread
    rng = np.random.default_rng(7)
    x = rng.normal(0.4, 1.0, 12)
    exact = bm.sign_flip_p(x)
    mc = bm.sign_flip_p(x, exact_max=8, n=20000)
    assert 0.05 < exact < 0.95 and abs(mc - exact) < 4 * math.sqrt(exact * (1 - exact) / 20000)


@pytest.mark.parametrize("n_groups", [4, 8, 16])
def test_the_sign_flip_p_is_uniform_ish_under_the_null(n_groups):
    p = null_p(n_groups, bm.sign_flip_p)
    assert np.all(p >= 1 / 2 ** (n_groups - 1) - 1e-12)
    # measured false positive rates at 0.05: 0% (G = 4: p >= 0.125), 5.6% (8), 4.1% (16)
    assert np.mean(p <= 0.05) <= 0.07
    for a in (0.25, 0.5):  # P(p <= a) = a up to the lattice of 2^G patterns and the binomial spread
        assert abs(np.mean(p <= a) - a) < 0.07


def test_the_cluster_bootstrap_p_rejects_too_often_with_few_groups():
    """4 groups of one sign occur 1 time in 8 under the null; the old p called them all significant."""
    p = null_p(4, lambda v, g: bm.bootstrap_p(v, groups=g))
    assert np.mean(p <= 0.05) > 0.15  # measured 21.1% (12.2% at G = 8)


def test_the_group_interval_is_the_t_interval_over_group_means_and_the_pooled_mean_when_unequal():
    rng = np.random.default_rng(3)
    means = rng.normal(1.0, 0.3, 6)
    values = np.repeat(means, 3) + rng.normal(0.0, 0.1, 18)
    groups = np.repeat(np.arange(6), 3)
    gm = values.reshape(6, 3).mean(1)
    half = stats.t.ppf(0.975, 5) * gm.std(ddof=1) / math.sqrt(6)
    assert bm.group_ci(values, groups) == pytest.approx((gm.mean() - half, gm.mean() + half), rel=1e-12)
    assert bm.n_groups(values, groups) == 6
    # a missing case: the interval stays around the pooled mean of the finite values, over the same 6 groups
    values[4] = math.nan
    lo, hi = bm.group_ci(values, groups)
    assert (lo + hi) / 2 == pytest.approx(np.nanmean(values), rel=1e-12) and bm.n_groups(values, groups) == 6
    # fewer than two groups: no interval; without groups each value its own group
    assert all(math.isnan(x) for x in bm.group_ci([1.0, 2.0, 3.0], ["a", "a", "a"]))
    assert bm.group_ci([1.0, 1.0, 1.0]) == (1.0, 1.0)
    assert bm.n_groups([1.0, math.nan, 2.0]) == 2
