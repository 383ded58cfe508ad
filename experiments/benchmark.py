"""The closed-loop benchmark: cases on a tune split and a held-out test split, rows that mean what
they say, and statistics over cases.

A case is (reference, scenario, seed); a scenario is a condition of the plant (faults, current,
payload, their events at ``EVENT_TIME``) or a plant variant (the simulated vehicle differs from the
calibrated one; only oracles see it). The two splits share no reference, no seed and no scenario but
``nominal`` (the absence of one): every default of every controller is chosen on ``tune`` and
reported on ``test``.

Statistics per row (controller x strategy x settings), over the cases:
- ``ratio``: its RMSE over the case's oracle of the same planner (``ratio_best``: over the case's
  best oracle), mean with a 95% confidence interval at the level of the (reference, scenario)
  groups, since a group's seeds share its reference and conditions and are not independent cases:
  Student's t with G - 1 degrees of freedom over the G groups' means (``group_ci``; the number of
  groups is stored beside it, ``ratio_ci_groups``);
- ``beats_pid`` / ``beats_nominal``: the share of cases where its RMSE is below the PID row's / the
  nominal-model row of its planner;
- paired differences between rows of one planner (strategies, settings): the mean of the per-case
  difference of log RMSE (a ratio), with its t interval over the groups' means and the two-sided
  p-value of an exact sign-flip permutation test over the groups (``sign_flip_p``: never below
  1 / 2^(G - 1), so 4 groups of one sign give 0.125); the p-values of a summary's pairs are
  Holm-adjusted together, and a pair differs significantly when its adjusted p is below 0.05.

The cluster bootstrap used before (``bootstrap_ci``, ``bootstrap_p``, kept for comparison) is far too
confident with few groups: at G = 4 its 95% interval covers the mean about 80% of the time and 4
groups of one sign give p = 0.00025 (``tests/test_stats.py`` measures both).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import stats

from dynamics.plant.family import gen_members
from dynamics.plant.family import members as family_members
from estimation.estimators import ESTIMATORS
from mpc.base import CONTROLLERS

from .config import split_list

EVENT_TIME = 50.0  # s: when the faults and the payload of a benchmark scenario happen
TIE = 1e-3  # relative: an oracle "beaten" by less than this is a tie (the same plant, float rounding)
# an oracle that acts on an estimate is no strict bound: its filter learns from its own run's data, so a row
# on the same kind of filter may beat it by a little (the bound acts on the true state: estimator truth)
ESTIMATE_SLACK = 0.05


@dataclass(frozen=True)
class Scenario:
    """A benchmark scenario: plant conditions (``scenario``, a preset or ``a+b``) on a simulated
    vehicle (``params``: None for the calibrated one, else a variant or a file)."""

    name: str
    scenario: str = "nominal"
    params: str | None = None

    @property
    def variant(self) -> bool:
        return self.params is not None


@dataclass(frozen=True)
class Split:
    references: tuple[str, ...]
    scenarios: tuple[Scenario, ...]
    seeds: tuple[int, ...]
    # with a data file the last reference is the real log's recorded velocities
    log_reference: str | None = None


def _s(name: str, scenario: str = "nominal", params: str | None = None) -> Scenario:
    return Scenario(name, scenario, params)


SPLITS = {
    # where defaults are chosen: the references, seeds and scenarios every default so far was tuned on
    "tune": Split(
        references=("survey", "steps", "sine"),
        scenarios=(
            _s("nominal"),
            _s(f"thruster-degradation@{EVENT_TIME:g}", f"thruster-degradation@{EVENT_TIME:g}"),
            _s("current", "current"),
            _s(f"payload@{EVENT_TIME:g}", f"payload@{EVENT_TIME:g}"),
            _s("slow-lag", "nominal", "slow-lag"),
        ),
        seeds=(0, 1, 2),
    ),
    # held out: no default was chosen on these references, seeds or scenarios
    "test": Split(
        references=("random-smooth", "zigzag", "figure-eight", "sprint"),
        scenarios=(
            _s("nominal"),
            _s(f"thruster-failure@{EVENT_TIME:g}", f"thruster-failure@{EVENT_TIME:g}"),
            _s("heavy", "nominal", "heavy"),
            _s("weak-thruster", "nominal", "weak-thruster"),
        ),
        seeds=(10, 11, 12),
        log_reference="dagon",
    ),
}


# the wrong-prior family (dynamics/plant/family.py): simulated vehicles the Dagon file gets grossly wrong; the
# tune members on two of the tune split's references and seeds, the test members on two of the test split's
def _family_split(members, references: tuple[str, str], seeds: tuple[int, int]) -> Split:
    """A family's members, each its own scenario of the nominal conditions on its simulated vehicle."""
    return Split(references=references, scenarios=tuple(_s(m.name, "nominal", m.name) for m in members), seeds=seeds)


SPLITS["wrong-tune"] = _family_split(family_members("tune"), ("survey", "steps"), (0, 1))
SPLITS["wrong-test"] = _family_split(family_members("test"), ("random-smooth", "zigzag"), (10, 11))
# the generalisation family (dynamics/plant/family.py): kinds of error the wrong-prior family has none of, split
# by kind; each member is shipped for Dagon and for the BlueROV2 Heavy under one name, so --vehicle picks the
# files. Tune on two of the tune split's references, test on two of the test split's, on seeds of their own
SPLITS["gen-tune"] = _family_split(gen_members("tune"), ("survey", "steps"), (20, 21))
SPLITS["gen-test"] = _family_split(gen_members("test"), ("figure-eight", "sprint"), (30, 31))


# thruster failures, one case per thruster of a four-thruster vehicle (run with --vehicle bluerov2-heavy): on two
# of the test split's references and seeds no setting was chosen on; thruster health was chosen on Dagon's
# tune split and on the BlueROV2's thruster 2 failing on survey and steps, seeds 0 and 1 (docs/health.md)
SPLITS["failure-test"] = Split(
    references=("random-smooth", "zigzag"),
    scenarios=tuple(
        _s(f"thruster-failure-n{j}@{EVENT_TIME:g}", f"thruster-failure-n{j}@{EVENT_TIME:g}") for j in (1, 2, 3, 4)
    ),
    seeds=(40, 41, 42),
)


@dataclass(frozen=True)
class Case:
    split: str
    reference: str
    scenario: Scenario
    seed: int

    @property
    def key(self) -> str:
        return f"{self.reference}/{self.scenario.name}/seed{self.seed}"


def cases(split: str, have_data: bool, quick: bool = False) -> list[Case]:
    """The cases of a split; with a data file the real log replaces the test split's last reference.
    ``quick``: two references x two scenarios (nominal and the first other) x one seed."""
    s = SPLITS[split]
    refs = list(s.references)
    if have_data and s.log_reference:
        refs[-1] = s.log_reference
    scen, seeds = list(s.scenarios), list(s.seeds)
    if quick:
        refs, scen, seeds = refs[:2], scen[:2], seeds[:1]
    return [Case(split, r, sc, seed) for r in refs for sc in scen for seed in seeds]


# -- rows ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Row:
    """A controller with settings of its own: ``linear(prior=dagon, anchor=30)``."""

    spec: str
    controller: str
    settings: tuple[tuple[str, str], ...] = ()

    @property
    def label(self) -> str:
        return self.spec

    @property
    def path(self) -> str:
        return re.sub(r"[^A-Za-z0-9_.=-]+", "_", self.spec).strip("_")


def with_setting(row: Row, key: str, value: str) -> Row:
    """``row`` with one more setting (its label in the one spelling of :func:`parse_row`)."""
    settings = dict(row.settings)
    settings[key] = value
    inner = ", ".join(f"{k}={v}" for k, v in settings.items())
    return parse_row(f"{row.controller}({inner})")


def repeat_of(label: str) -> tuple[str, int]:
    """(the label of the row a repeat row repeats, the repeat's number; 0: not a repeat)."""
    m = re.search(r"(?:, )?repeat=(\d+)", label)
    if not m:
        return label, 0
    base = (label[: m.start()] + label[m.end() :]).replace("(, ", "(").replace("()", "")
    return base, int(m.group(1))


def split_specs(text: str | Sequence[str]) -> list[str]:
    """'a,b(x=1,y=2),c' -> ['a', 'b(x=1,y=2)', 'c'] (commas inside parentheses stay)."""
    if isinstance(text, str):
        return split_list(text)
    return [p for t in text for p in split_list(t)]


def parse_row(spec: str) -> Row:
    m = re.fullmatch(r"\s*([A-Za-z0-9_-]+)\s*(?:\((.*)\))?\s*", spec)
    if not m:
        raise ValueError(f"expected NAME or NAME(key=value, ...), got {spec!r}")
    name, inner = m.group(1).lower(), m.group(2)
    settings = []
    for item in split_specs(inner or ""):
        if "=" not in item:
            raise ValueError(f"{spec!r}: expected key=value, got {item!r}")
        k, v = (x.strip() for x in item.split("=", 1))
        settings.append((k.replace("-", "_"), v))
    settings.sort()  # one spelling per row, whatever order the settings were given in
    canon = name if not settings else f"{name}({', '.join(f'{k}={v}' for k, v in settings)})"
    return Row(canon, name, tuple(settings))


def planner(controller: str) -> str:
    return CONTROLLERS.get(controller).planner


def planner_fields(controller: str) -> frozenset[str]:
    """The settings of a controller's planner itself (the fields of its class's ``Settings``): an oracle
    or a nominal row is a row's reference only with the same values of these."""
    from dataclasses import fields

    cls = CONTROLLERS.get(controller).Settings
    return frozenset() if cls is None else frozenset(f.name for f in fields(cls))


def planner_key(row: Row) -> tuple:
    """(planner, its settings among the row's): what a row's oracle and nominal row must share."""
    pf = planner_fields(row.controller)
    return (planner(row.controller), tuple(sorted((k, v) for k, v in row.settings if k in pf)))


def reference_row(row: Row, kind_: str) -> Row | None:
    """The oracle (``truth``) or nominal row of ``row``'s planner with its planner settings."""
    names = CONTROLLERS.select(model=kind_, planner=planner(row.controller))
    if not names:
        return None
    settings = planner_key(row)[1]
    spec = names[0] if not settings else f"{names[0]}({', '.join(f'{k}={v}' for k, v in settings)})"
    return parse_row(spec)


def kind(controller: str) -> str:
    m = CONTROLLERS.get(controller).model
    return "baseline" if m is None else m


# -- statistics -------------------------------------------------------------------------------------------
def bootstrap_means(values, groups=None, seed: int = 0, n: int = 2000) -> np.ndarray:
    """``n`` bootstrap means of the finite ``values``: with ``groups`` (one label per value) a cluster
    bootstrap, the groups resampled with replacement, each with all its values; else the values."""
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    g = np.arange(len(v)) if groups is None else np.asarray(groups, dtype=object)
    v, g = v[ok], g[ok]
    labels = list(dict.fromkeys(g.tolist()))
    if len(labels) < 2:
        return np.full(n, v.mean() if len(v) else math.nan)
    index = {lab: i for i, lab in enumerate(labels)}
    gi = np.array([index[x] for x in g.tolist()])
    sums = np.bincount(gi, weights=v, minlength=len(labels))
    counts = np.bincount(gi, minlength=len(labels)).astype(float)
    draw = np.random.default_rng(seed).integers(0, len(labels), (n, len(labels)))
    return sums[draw].sum(1) / counts[draw].sum(1)  # the pooled mean of the drawn groups' values


def bootstrap_ci(values, seed: int = 0, n: int = 2000, level: float = 0.95, groups=None) -> tuple[float, float]:
    """The percentile interval of the mean of ``values`` (a cluster bootstrap with ``groups``)."""
    v = np.asarray(values, dtype=float)
    if not np.isfinite(v).any():
        return (math.nan, math.nan)
    means = bootstrap_means(v, groups, seed, n)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def bootstrap_p(values, groups=None, seed: int = 0, n: int = 4000) -> float:
    """Two-sided bootstrap p-value of mean(values) == 0: twice the smaller share of bootstrap means on
    either side of 0 (at least 1 / n)."""
    means = bootstrap_means(values, groups, seed, n)
    side = min(np.mean(means <= 0), np.mean(means >= 0))
    return float(min(1.0, max(2 * side, 1.0 / n)))


def group_means(values, groups=None) -> tuple[np.ndarray, np.ndarray]:
    """The finite ``values`` -> (each group's mean, each group's count), the groups in order of first
    appearance; without ``groups`` each value is a group of its own."""
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    g = np.arange(len(v)) if groups is None else np.asarray(groups, dtype=object)
    v, g = v[ok], g[ok]
    labels = list(dict.fromkeys(g.tolist()))
    index = {lab: i for i, lab in enumerate(labels)}
    gi = np.array([index[x] for x in g.tolist()], dtype=int)
    sums = np.bincount(gi, weights=v, minlength=len(labels))
    counts = np.bincount(gi, minlength=len(labels)).astype(float)
    return sums / np.maximum(counts, 1.0), counts


def group_ci(values, groups=None, level: float = 0.95) -> tuple[float, float]:
    """A ``level`` interval of the mean of the finite ``values`` at the level of their ``groups``: the
    pooled mean +- Student's t quantile with G - 1 degrees of freedom times its cluster-robust standard
    error, sqrt(G / (G - 1) * sum_g (n_g / N)^2 (mean_g - mean)^2). With groups of equal size it is the
    t interval over the G groups' means. NaN with fewer than two groups (no spread to measure)."""
    m, n = group_means(values, groups)
    if len(m) < 2:
        return (math.nan, math.nan)
    G, N = len(m), n.sum()
    mean = float((n * m).sum() / N)
    se = math.sqrt(G / (G - 1) * float((((n / N) * (m - mean)) ** 2).sum()))
    half = float(stats.t.ppf(0.5 + level / 2, G - 1)) * se
    return (mean - half, mean + half)


def n_groups(values, groups=None) -> int:
    """The number of groups with a finite value (what :func:`group_ci` and :func:`sign_flip_p` are over)."""
    return len(group_means(values, groups)[0])


@lru_cache(maxsize=32)
def _all_signs(g: int) -> np.ndarray:
    """The 2^g sign patterns of g groups, one per row."""
    return np.where((np.arange(2**g)[:, None] >> np.arange(g)) & 1, -1.0, 1.0)


EXACT_GROUPS = 16  # up to this many groups the sign-flip test enumerates all 2^G patterns


def sign_flip_p(values, groups=None, seed: int = 0, n: int = 20000, exact_max: int = EXACT_GROUPS) -> float:
    """Two-sided p-value of mean(values) == 0 by a sign-flip permutation test over the groups: under
    the null a group's mean is as likely negative as positive, so the statistic |sum of the values|
    is compared with the same sum with each whole group's sign flipped. Exact (all 2^G patterns) up to
    ``exact_max`` groups, so never below 1 / 2^(G - 1) (4 groups of one sign: 0.125); beyond, ``n``
    patterns drawn with ``seed`` and p = (1 + as extreme) / (1 + n). NaN without a finite value."""
    m, c = group_means(values, groups)
    if not len(m):
        return math.nan
    w = m * c  # each group's sum: the statistic is the pooled sum, its sign flipped per group
    obs = abs(float(w.sum()))
    tol = 1e-9 * float(np.abs(w).sum())  # ties (the identity's own mirror image) count as extreme
    if len(w) <= exact_max:
        return float(np.mean(np.abs(_all_signs(len(w)) @ w) >= obs - tol))
    rng, hits = np.random.default_rng(seed), 0
    for start in range(0, n, 4096):
        signs = rng.choice((-1.0, 1.0), size=(min(4096, n - start), len(w)))
        hits += int(np.sum(np.abs(signs @ w) >= obs - tol))
    return (1 + hits) / (1 + n)


def holm(p: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment of the p-values ``p`` (family-wise error rate)."""
    order = np.argsort(p)
    m, out, running = len(p), [0.0] * len(p), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * float(p[i])))
        out[int(i)] = running
    return out


def _mean(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else math.nan


def summarise(results: dict[tuple[str, str], dict], rows: Sequence[Row], case_list: Sequence[Case]) -> dict:
    """``results[(case key, row label)]`` = a run's summary -> the benchmark's summary (rows, paired
    differences, sanity checks)."""
    labels = [r.label for r in rows]
    by_row = {r.label: r for r in rows}
    keys = [c.key for c in case_list]
    groups = [f"{c.reference}/{c.scenario.name}" for c in case_list]  # a group's seeds are not independent

    def rmse(case: str, label: str) -> float:
        s = results.get((case, label))
        v = None if s is None else s.get("rmse_total")
        return math.nan if v is None else float(v)

    def after(case: str, label: str) -> float:
        s = results.get((case, label))
        v = None if s is None else s.get("after_fault_rmse_total")
        return math.nan if v is None else float(v)

    # a row's oracle and nominal row: of its planner, with its planner settings
    oracles: dict = {}
    for r in rows:
        if kind(r.controller) == "truth":
            oracles.setdefault(planner_key(r), r.label)
    nominals: dict = {}
    for r in rows:  # the first nominal row of a planner (not its ukf-physics twin) is the learned rows' reference
        if kind(r.controller) == "nominal":
            nominals.setdefault(planner_key(r), r.label)
    pid = next((r.label for r in rows if r.controller == "pid" and not r.settings), None)
    all_oracles = [r.label for r in rows if kind(r.controller) == "truth"]
    # the rows a practitioner without a learned controller runs (nominal models, PID; on either estimator): a
    # learned row is compared with the best of them per case
    practitioner = [r.label for r in rows if kind(r.controller) in ("nominal", "baseline")]
    table = []
    for label in labels:
        row = by_row[label]
        p = planner(row.controller)
        pk = planner_key(row)
        own = np.array([rmse(k, label) for k in keys])
        orc = np.array([rmse(k, oracles[pk]) if pk in oracles else math.nan for k in keys])
        best = np.array([np.nanmin([rmse(k, o) for o in all_oracles]) if all_oracles else math.nan for k in keys])
        ratio = own / orc
        ratio_best = own / best
        entry: dict = {
            "row": label,
            "oracle_row": oracles.get(pk),
            "controller": row.controller,
            "planner": p,
            "kind": kind(row.controller),
            "cases": int(np.isfinite(own).sum()),
            "rmse_mean": _mean(own),
            "ratio_mean": _mean(ratio),
            "ratio_ci": group_ci(ratio, groups),
            "ratio_ci_groups": n_groups(ratio, groups),
            "ratio_best_mean": _mean(ratio_best),
            "ratio_best_ci": group_ci(ratio_best, groups),
            "ratio_best_ci_groups": n_groups(ratio_best, groups),
        }
        if pid is not None and label != pid:
            pv = np.array([rmse(k, pid) for k in keys])
            ok = np.isfinite(own) & np.isfinite(pv)
            entry["beats_pid"] = float(np.mean(own[ok] < pv[ok])) if ok.any() else math.nan
            # a ratio of the mean RMSEs (below_pid_mean) and the mean of the per-case ratios (pid_ratio_mean)
            entry["below_pid_mean"] = 1 - _mean(own[ok]) / _mean(pv[ok]) if ok.any() else math.nan
            entry["pid_ratio_mean"] = _mean(own[ok] / pv[ok]) if ok.any() else math.nan
        if practitioner and label not in practitioner:
            bp = np.array([np.nanmin([rmse(k, q) for q in practitioner]) for k in keys])
            ok = np.isfinite(own) & np.isfinite(bp)
            entry["beats_practitioner"] = float(np.mean(own[ok] < bp[ok])) if ok.any() else math.nan
            entry["practitioner_ratio_mean"] = _mean(own[ok] / bp[ok]) if ok.any() else math.nan
        alts = prior_alternatives(row, rows)
        if alts:  # a row on the default prior beside the same row on each single prior
            bq = np.array([np.nanmin([rmse(k, q) for q in alts]) for k in keys])
            ok = np.isfinite(own) & np.isfinite(bq)
            entry["prior_rows"] = alts
            entry["prior_ratio_mean"] = _mean(own[ok] / bq[ok]) if ok.any() else math.nan
            entry["prior_ratio_max"] = float(np.max(own[ok] / bq[ok])) if ok.any() else math.nan
        if pk in nominals and nominals[pk] != label:
            entry["nominal_row"] = nominals[pk]
            nv = np.array([rmse(k, nominals[pk]) for k in keys])
            ok = np.isfinite(own) & np.isfinite(nv)
            entry["beats_nominal"] = float(np.mean(own[ok] < nv[ok])) if ok.any() else math.nan
            hard = [i for i, c in enumerate(case_list) if c.scenario.name != "nominal" and ok[i]]
            entry["beats_nominal_off_nominal"] = float(np.mean([own[i] < nv[i] for i in hard])) if hard else math.nan
        solve = [results.get((k, label), {}).get("solve_ms_median") for k in keys]
        entry["solve_ms_median"] = (
            float(np.median([s for s in solve if s is not None])) if any(s is not None for s in solve) else math.nan
        )
        rtf = [results.get((k, label), {}).get("realtime_factor") for k in keys]
        entry["realtime_factor_median"] = (
            float(np.median([s for s in rtf if s is not None])) if any(s is not None for s in rtf) else math.nan
        )
        table.append(entry)
    # paired differences between rows of one planner (strategies or settings)
    pairs: list[dict] = []
    for i, a in enumerate(labels):
        for b in labels[i + 1 :]:
            ra, rb = by_row[a], by_row[b]
            if repeat_of(a)[1] or repeat_of(b)[1]:
                continue  # a repeat is not a setting: its spread is the runs' own (``repeats`` below)
            if kind(ra.controller) != "learned" or kind(rb.controller) != "learned":
                continue
            if planner(ra.controller) != planner(rb.controller):
                continue
            d = np.log(np.array([rmse(k, a) for k in keys])) - np.log(np.array([rmse(k, b) for k in keys]))
            ok = np.isfinite(d)
            d, g = d[ok], [x for x, o in zip(groups, ok) if o]
            if not len(d):
                continue
            lo, hi = group_ci(d, g)
            pairs.append(
                {
                    "a": a,
                    "b": b,
                    "cases": len(d),
                    "log_ratio_mean": float(d.mean()),
                    "ci": (lo, hi),
                    "groups": n_groups(d, g),
                    "ratio": float(np.exp(d.mean())),
                    "a_better_share": float(np.mean(d < 0)),
                    "p": sign_flip_p(d, g),
                }
            )
    for pair, p_adj in zip(pairs, holm([q["p"] for q in pairs])):
        pair["p_holm"] = p_adj
        pair["significant"] = bool(p_adj < 0.05)
    return {
        "rows": table,
        "pairs": pairs,
        "repeats": repeat_spread(table, labels, keys, rmse),
        "sanity": sanity(results, rows, case_list, oracles, nominals),
    }


SINGLE_PRIORS = ("physics", "none")  # the single priors the default (auto) is compared with


def prior_alternatives(row: Row, rows: Sequence[Row]) -> list[str]:
    """The rows that are ``row`` (a learned row on the default prior) with ``prior`` set to each single
    prior; empty unless all of them are there."""
    if kind(row.controller) != "learned" or any(k == "prior" for k, _ in row.settings) or repeat_of(row.label)[1]:
        return []
    want = {p: tuple(sorted((*row.settings, ("prior", p)))) for p in SINGLE_PRIORS}

    def strategy(label: str) -> str:  # a learned row's label ends in " / STRATEGY" (row_label)
        return label.rpartition(" / ")[2] if " / " in label else ""

    found = {
        p: r.label
        for r in rows
        for p, st in want.items()
        if r.controller == row.controller
        and tuple(sorted(r.settings)) == st
        and strategy(r.label) == strategy(row.label)
    }
    return [found[p] for p in SINGLE_PRIORS] if len(found) == len(SINGLE_PRIORS) else []


def repeat_spread(table: list[dict], labels: Sequence[str], keys: Sequence[str], rmse) -> list[dict]:
    """Per row with repeat rows: the mean ratios of the run and its repeats, their range, and over the cases
    the median of each case's RMSE range across the runs relative to its mean (the run-to-run spread)."""
    runs: dict[str, list[str]] = {}
    for label in labels:
        base, k = repeat_of(label)
        if k:
            runs.setdefault(base, [base] if base in labels else []).append(label)
    by_label = {e["row"]: e for e in table}
    out = []
    for base, group in runs.items():
        ratios = [by_label[g]["ratio_best_mean"] for g in group]
        r = np.array([[rmse(k, g) for g in group] for k in keys])
        ok = np.isfinite(r).all(axis=1)
        rel = (r[ok].max(axis=1) - r[ok].min(axis=1)) / r[ok].mean(axis=1) if ok.any() else np.array([math.nan])
        out.append(
            {
                "row": base,
                "runs": group,
                "ratio_best": ratios,
                "ratio_best_range": float(max(ratios) - min(ratios)),
                "case_spread_median": float(np.median(rel)),
                "case_spread_p90": float(np.quantile(rel, 0.9)),
            }
        )
    return out


def estimator_of(row: Row) -> str:
    """The estimator a row acts on: its own setting, else auv track's default."""
    from .closed_loop import TrackConfig

    default = TrackConfig.__dataclass_fields__["estimator"].default
    return str(dict(row.settings).get("estimator", default)).lower()


def sanity(results, rows, case_list, oracles: dict, nominals: dict) -> dict:
    """Is the instrument right? Per (reference, scenario), averaged over seeds: each oracle at least as
    good as the nominal and learned rows of its planner that act on the same estimator (an oracle plans
    on the true plant, and acts on the estimate of the rows it bounds; one that acts on a learned filter's
    estimate may be beaten by up to ESTIMATE_SLACK, its filter being its own run's); under a fault, the oracle's RMSE
    after the event below the nominal row's."""
    by_label = {r.label: r for r in rows}
    groups: dict[tuple[str, str], list[str]] = {}
    for c in case_list:
        groups.setdefault((c.reference, c.scenario.name), []).append(c.key)
    beaten, fault = [], []
    for (ref, scen), keys in groups.items():

        def avg(label: str, field: str = "rmse_total", keys: list[str] = keys) -> float:
            v = [results.get((k, label), {}).get(field) for k in keys]
            v = [x for x in v if x is not None]
            return float(np.mean(v)) if v else math.nan

        for p, o in oracles.items():
            ov = avg(o)
            o_est = estimator_of(by_label[o])
            for r in rows:
                if r.label == o or planner_key(r) != p or kind(r.controller) not in ("learned", "nominal"):
                    continue
                if estimator_of(r) != o_est:
                    continue  # another estimator: the oracle is not its bound (the physics filter on nominal cases)
                rv = avg(r.label)
                slack = TIE if getattr(ESTIMATORS.get(o_est), "needs_truth", False) else ESTIMATE_SLACK
                if np.isfinite(ov) and np.isfinite(rv) and rv < ov * (1 - slack):
                    beaten.append(
                        {"case": f"{ref}/{scen}", "oracle": o, "row": r.label, "oracle_rmse": ov, "row_rmse": rv}
                    )
            if p in nominals:
                oa, na = avg(o, "after_fault_rmse_total"), avg(nominals[p], "after_fault_rmse_total")
                if np.isfinite(oa) and np.isfinite(na):
                    fault.append(
                        {
                            "case": f"{ref}/{scen}",
                            "oracle": o,
                            "oracle_after": oa,
                            "nominal_after": na,
                            "oracle_better": bool(oa < na),
                        }
                    )
    return {
        "oracle_beaten": beaten,
        "fault_recovery": fault,
        "fault_recovery_ok": all(f["oracle_better"] for f in fault) if fault else None,
    }
