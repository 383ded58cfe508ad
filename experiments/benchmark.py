"""The closed-loop benchmark: cases on a tune split and a held-out test split, rows that mean what
they say, and statistics over cases.

A case is (reference, scenario, seed); a scenario is a condition of the plant (faults, current,
payload, their events at ``EVENT_TIME``) or a plant variant (the simulated vehicle differs from the
calibrated one; only oracles see it). The two splits share no reference, no seed and no scenario but
``nominal`` (the absence of one): every default of every controller is chosen on ``tune`` and
reported on ``test``.

Statistics per row (controller x strategy x settings), over the cases:
- ``ratio``: its RMSE over the case's oracle of the same planner (``ratio_best``: over the case's
  best oracle), mean with a 95% bootstrap confidence interval (cases resampled);
- ``beats_pid`` / ``beats_nominal``: the share of cases where its RMSE is below the PID row's / the
  nominal-model row of its planner;
- paired differences between rows of one planner (strategies, settings): the mean of the per-case
  difference of log RMSE (a ratio), with its bootstrap interval; it differs significantly when the
  interval excludes 0.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpc.base import CONTROLLERS

from .config import split_list

EVENT_TIME = 50.0  # s: when the faults and the payload of a benchmark scenario happen
TIE = 1e-3  # relative: an oracle "beaten" by less than this is a tie (the same plant, float rounding)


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
def bootstrap_ci(values: np.ndarray, seed: int = 0, n: int = 2000, level: float = 0.95) -> tuple[float, float]:
    """The percentile interval of the mean of ``values`` (resampled with replacement)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if len(v) < 2:
        return (float(v.mean()), float(v.mean())) if len(v) else (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), (n, len(v)))].mean(1)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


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

    def rmse(case: str, label: str) -> float:
        s = results.get((case, label))
        v = None if s is None else s.get("rmse_total")
        return math.nan if v is None else float(v)

    def after(case: str, label: str) -> float:
        s = results.get((case, label))
        v = None if s is None else s.get("after_fault_rmse_total")
        return math.nan if v is None else float(v)

    # a row's oracle and nominal row: of its planner, with its planner settings
    oracles = {planner_key(r): r.label for r in rows if kind(r.controller) == "truth"}
    nominals = {planner_key(r): r.label for r in rows if kind(r.controller) == "nominal"}
    pid = next((r.label for r in rows if r.controller == "pid" and not r.settings), None)
    all_oracles = [r.label for r in rows if kind(r.controller) == "truth"]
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
            "ratio_ci": bootstrap_ci(ratio),
            "ratio_best_mean": _mean(ratio_best),
            "ratio_best_ci": bootstrap_ci(ratio_best),
        }
        if pid is not None and label != pid:
            pv = np.array([rmse(k, pid) for k in keys])
            ok = np.isfinite(own) & np.isfinite(pv)
            entry["beats_pid"] = float(np.mean(own[ok] < pv[ok])) if ok.any() else math.nan
            entry["below_pid_mean"] = 1 - _mean(own[ok]) / _mean(pv[ok]) if ok.any() else math.nan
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
    pairs = []
    for i, a in enumerate(labels):
        for b in labels[i + 1 :]:
            ra, rb = by_row[a], by_row[b]
            if kind(ra.controller) != "learned" or kind(rb.controller) != "learned":
                continue
            if planner(ra.controller) != planner(rb.controller):
                continue
            d = np.log(np.array([rmse(k, a) for k in keys])) - np.log(np.array([rmse(k, b) for k in keys]))
            d = d[np.isfinite(d)]
            if not len(d):
                continue
            lo, hi = bootstrap_ci(d)
            pairs.append(
                {
                    "a": a,
                    "b": b,
                    "cases": len(d),
                    "log_ratio_mean": float(d.mean()),
                    "ci": (lo, hi),
                    "ratio": float(np.exp(d.mean())),
                    "a_better_share": float(np.mean(d < 0)),
                    "significant": bool(lo > 0 or hi < 0),
                }
            )
    return {"rows": table, "pairs": pairs, "sanity": sanity(results, rows, case_list, oracles, nominals)}


def sanity(results, rows, case_list, oracles: dict, nominals: dict) -> dict:
    """Is the instrument right? Per (reference, scenario), averaged over seeds: each oracle at least as
    good as the nominal and learned rows of its planner; under a fault, the oracle's RMSE after the
    event below the nominal row's."""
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
            for r in rows:
                if r.label == o or planner_key(r) != p or kind(r.controller) not in ("learned", "nominal"):
                    continue
                rv = avg(r.label)
                if np.isfinite(ov) and np.isfinite(rv) and rv < ov * (1 - TIE):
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
