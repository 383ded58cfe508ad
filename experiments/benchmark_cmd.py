"""``auv benchmark``: the closed-loop benchmark on a tune split or the held-out test split.

Every run is one ``auv track`` closed loop (a row on a case); runs go through the same executor as
``auv compare`` and ``auv replay`` (a process pool, inline with ``--workers 0``, or Dask with
``--scheduler``), each finished run is written atomically to DIR/<split>/<case>/<row>/summary.json and
reused on the next call. Writes DIR/cases.csv (one line per run), DIR/summary.csv, DIR/summary.md and
DIR/summary.json (per row: the mean ratio to the case's oracle with its 95% interval over the
(reference, scenario) groups and their number, the
share of cases beating PID and beating the nominal-model row, the median solve time; the paired
differences between rows of one planner; the sanity checks), DIR/ratio.png and DIR/config.toml.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import typing
from dataclasses import field, fields, make_dataclass
from pathlib import Path

import numpy as np

from dynamics.io import atomic_write_csv, atomic_write_json, atomic_write_text
from dynamics.learned.buffers import online_strategies
from mpc.base import CONTROLLERS

from . import benchmark as bm
from . import sweep
from .cli import CLIError, check_engine, check_out_dir, command_settings, warn_weak_axes
from .closed_loop import SCHEMA, TrackConfig, run_cost, run_track
from .config import (
    ConfigError,
    Seed,
    add_options,
    build,
    check_fields,
    flat_fields,
    from_text,
    ge,
    gt,
    is_table,
    opt,
    run_options,
    to_toml,
    within,
)
from .executors import Reporter
from .tables import render_table

OWN = ("controller", "strategy", "scenario", "seed", "reference", "params", "duration", "warmup", "data")
# the rows a practitioner without online learning runs come twice: on the default estimator (the UKF on a model
# learned online) and on ukf-physics (the vehicle file's plant, fixed Q: nothing learned anywhere)
DEFAULT_ROWS = (
    "mppi",
    "linear",
    "oracle",
    "oracle-linear",
    "nominal",
    "nominal-linear",
    "pid",
    "nominal(estimator=ukf-physics)",
    "nominal-linear(estimator=ukf-physics)",
    "pid(estimator=ukf-physics)",
)


def _fields() -> list:
    own = [
        (
            "split",
            str,
            opt(
                "tune",
                "which cases: tune (the default: where settings are chosen) or test (held out: only to report); "
                "wrong-tune and wrong-test: the wrong-prior family's members (dynamics/plant/family.py); "
                "gen-tune and gen-test: the generalisation family's, on the --vehicle's own files (Dagon, "
                "bluerov2-heavy); failure-test: each of four thrusters failing (held out; --vehicle bluerov2-heavy)",
                choices=tuple(bm.SPLITS),
            ),
        ),
        (
            "controllers",
            tuple[str, ...],
            opt(
                DEFAULT_ROWS,
                "rows: controllers, each optionally with settings of its own, NAME(key=value, ...; a list "
                "value with ';': error_scale=0.02;0.02;0.02); learned ones are crossed with --strategies",
            ),
        ),
        (
            "strategies",
            tuple[str, ...],
            opt(("fifo",), "buffer strategies of the learned rows", choices=online_strategies),
        ),
        (
            "repeats",
            int,
            opt(
                0,
                "repeat runs of each learned row (another learner seed on the same cases: the run-to-run spread)",
                check=within(0, 5, why="repeats of every learned row"),
            ),
        ),
        ("seeds", tuple[Seed, ...] | None, opt(None, "seeds (default: the split's)")),
        ("references", tuple[str, ...] | None, opt(None, "only these of the split's references (default: all)")),
        ("scenarios", tuple[str, ...] | None, opt(None, "only these of the split's scenarios (default: all)")),
        ("duration", float, opt(100.0, "simulated seconds per run (events at 50 s)", check=gt(bm.EVENT_TIME))),
        ("warmup", float, opt(40.0, "seconds left out of the RMSE", check=ge(0))),
        (
            "data",
            str | None,
            opt(
                None,
                "the real log: its recorded velocities are a test reference, and --prior dagon "
                "reads it (default: $AUV_DAGON_CSV; without one the test split uses sprint)",
                metavar="CSV",
            ),
        ),
        ("quick", bool, opt(False, "a small subset (two references x two scenarios x one seed), for CI")),
        ("list", bool, opt(False, "print the cases and rows, run nothing", run=False)),
    ]
    th = typing.get_type_hints(TrackConfig, include_extras=True)
    track = []  # every other track setting, the parts' tables included (a row's own settings override them)
    for f in fields(TrackConfig):
        if f.name in OWN or not f.metadata.get("sweep", True):
            continue
        if is_table(f):
            track.append((f.name, th[f.name], field(default_factory=f.default_factory, metadata=dict(f.metadata))))
        else:
            track.append((f.name, th[f.name], field(default=f.default, metadata=dict(f.metadata))))
    tail = run_options("runs/benchmark")
    return own + track + tail


def _post_init(self) -> None:
    object.__setattr__(self, "controllers", tuple(bm.split_specs(self.controllers)))
    object.__setattr__(self, "strategies", tuple(s.lower() for s in self.strategies))
    check_fields(self)
    if self.warmup >= self.duration:
        raise ConfigError("warmup", f"must be below the duration {self.duration:g} s (got {self.warmup:g})")
    for spec in self.controllers:
        try:
            row = bm.parse_row(spec)
        except ValueError as exc:
            raise ConfigError("controllers", str(exc)) from None
        if row.controller not in CONTROLLERS:
            raise ConfigError(
                "controllers", f"unknown name {row.controller!r} (known: {', '.join(CONTROLLERS.names())})"
            )


BenchmarkConfig = make_dataclass("BenchmarkConfig", _fields(), frozen=True, namespace={"__post_init__": _post_init})
BenchmarkConfig.__doc__ = "The settings of ``auv benchmark``: the split, the rows, and every track setting."


def add_parser(sub) -> None:
    p = sub.add_parser(
        "benchmark",
        help="the closed-loop benchmark: tune and held-out test cases, ratios to the "
        "true oracle with confidence intervals (resumable)",
    )
    add_options(p, BenchmarkConfig, skip=("strategy",))  # the rows' strategies are --strategies
    p.set_defaults(run=run)


def data_file(cfg) -> str | None:
    """The real log, if one is given or in $AUV_DAGON_CSV (a missing given file is an error)."""
    from dynamics.data import DataError, resolve_path

    if cfg.data is None and not os.environ.get("AUV_DAGON_CSV"):
        return None
    try:
        return str(resolve_path(cfg.data))
    except DataError as exc:
        raise CLIError(f"--data: {exc}") from None


def plan(cfg) -> tuple[list[bm.Case], list[tuple[bm.Row, str | None]], str | None]:
    """(cases, rows as (row, strategy or None)) of a benchmark call."""
    data = data_file(cfg)
    case_list = bm.cases(cfg.split, data is not None, cfg.quick)
    if cfg.seeds:
        case_list = [c for c in {(c.reference, c.scenario): c for c in case_list}.values()]
        case_list = [bm.Case(c.split, c.reference, c.scenario, s) for c in case_list for s in cfg.seeds]
    for name, wanted, have in (
        ("references", cfg.references, {c.reference for c in case_list}),
        ("scenarios", cfg.scenarios, {c.scenario.name for c in case_list}),
    ):
        unknown = sorted(set(wanted or ()) - have)
        if unknown:
            raise ConfigError(
                name, f"not in the {cfg.split} split: {', '.join(unknown)} (it has: {', '.join(sorted(have))})"
            )
    # a plant variant scenario runs on the vehicle's own variant of that name (Dagon's, the BlueROV2's):
    # a vehicle file without one leaves the scenario out, saying so
    from dynamics.plant.params import variant_names

    shipped = variant_names(cfg.vehicle)
    missing = sorted({c.scenario.params for c in case_list if c.scenario.params and c.scenario.params not in shipped})
    if missing:
        print(
            f"note: --vehicle {cfg.vehicle} has no variant {', '.join(missing)}: those scenarios are left out",
            file=sys.stderr,
        )
        case_list = [c for c in case_list if c.scenario.params is None or c.scenario.params in shipped]
    if cfg.references:
        case_list = [c for c in case_list if c.reference in cfg.references]
    if cfg.scenarios:
        case_list = [c for c in case_list if c.scenario.name in cfg.scenarios]
    rows: list[tuple[bm.Row, str | None]] = []
    for spec in cfg.controllers:
        row = bm.parse_row(spec)
        if bm.kind(row.controller) == "learned" and "strategy" not in dict(row.settings):
            rows += [(row, s) for s in cfg.strategies]
        else:
            rows.append((row, None))
    for row, strategy in [(r, s) for r, s in rows if bm.kind(r.controller) == "learned"]:
        for k in range(1, cfg.repeats + 1):
            rows.append((bm.with_setting(row, "repeat", str(k)), strategy))
    # a row with planner settings of its own gets the oracle and nominal rows with the same settings,
    # when the plain ones are asked for (a ratio to an oracle that plans differently would mislead)
    labels = {r.label for r, _ in rows}
    for row, _ in list(rows):
        if not bm.planner_key(row)[1]:
            continue
        for kind_ in ("truth", "nominal"):
            ref = bm.reference_row(row, kind_)
            plain = bm.reference_row(bm.Row(row.controller, row.controller), kind_)
            if ref is not None and plain is not None and plain.label in labels and ref.label not in labels:
                rows.append((ref, None))
                labels.add(ref.label)
    return case_list, rows, data


def row_label(row: bm.Row, strategy: str | None) -> str:
    return row.label if strategy is None else f"{row.label} / {strategy}"


def track_config(cfg, case: bm.Case, row: bm.Row, strategy: str | None, data: str | None) -> TrackConfig:
    """The run of ``row`` on ``case``: the benchmark's track settings, then the row's own (by their
    option names; a list inside a row separates its items with ';', as ',' separates the settings)."""
    top = {f.name: getattr(cfg, f.name) for f in fields(TrackConfig) if hasattr(cfg, f.name) and f.name not in OWN}
    names = flat_fields(TrackConfig)
    own: dict = {}
    for k, v in row.settings:
        if k not in names or k in ("controller", "scenario", "seed", "reference", "params"):
            raise ConfigError("controllers", f"{row.spec}: {k!r} is not a setting a row can have")
        kind = names[k].kind
        try:
            text = v.replace(";", ",") if kind.tuple_ else v
            own[k] = v if (kind.base is str and not kind.tuple_) else from_text(text, kind)
        except ValueError as exc:
            raise ConfigError("controllers", f"{row.spec}: {k}: {exc}") from None
    if strategy is not None:
        own["strategy"] = strategy
    base = TrackConfig(
        controller=row.controller,
        scenario=case.scenario.scenario,
        params=case.scenario.params,
        reference=case.reference,
        seed=case.seed,
        duration=cfg.duration,
        warmup=cfg.warmup,
        data=data,
        **top,
    )
    try:
        return build(TrackConfig, own, {k: f"--controllers {row.spec}: {k}" for k in own}, base=base)
    except ConfigError as exc:
        raise ConfigError("controllers", f"{exc.message} (on {case.key})") from None


def run_path(out: Path, case: bm.Case, row: bm.Row, strategy: str | None) -> Path:
    name = row.path if strategy is None else f"{row.path}--{strategy}"
    return out / case.split / case.reference / case.scenario.name / f"seed{case.seed}" / name


def _task(tc: TrackConfig, reporter: Reporter | None) -> dict:
    import torch

    torch.set_num_threads(1)
    return run_track(tc, reporter)[1]


def _write(folder: Path, summary: dict) -> dict:
    atomic_write_json(folder / "summary.json", summary)
    return summary


def run(args) -> int:
    try:
        cfg = command_settings(BenchmarkConfig, args)
        warn_weak_axes(cfg.vehicle)
        case_list, rows, data = plan(cfg)
        runs = [(c, r, s, track_config(cfg, c, r, s, data)) for c in case_list for r, s in rows]
    except ConfigError as exc:
        from .config import flag

        msg = exc.message if exc.message.startswith("--") or exc.key is None else f"{flag(exc.key)}: {exc.message}"
        raise CLIError(msg) from None
    engines = {e: check_engine(e) for e in {tc.learner.engine for *_, tc in runs}}  # a row's own engine=... too
    runs = [(c, r, s, tc.with_engine(engines[tc.learner.engine])) for c, r, s, tc in runs]
    labels = [row_label(r, s) for r, s in rows]
    if cfg.list:
        print(
            render_table(
                ["case", "reference", "scenario", "simulated vehicle", "seed"],
                [
                    [c.key, c.reference, c.scenario.scenario, c.scenario.params or "calibrated", c.seed]
                    for c in case_list
                ],
            )
        )
        print(
            f"\n{len(case_list)} cases ({cfg.split} split) x {len(rows)} rows = {len(runs)} runs: {', '.join(labels)}"
        )
        return 0
    out = check_out_dir(Path(cfg.out), "--out")
    atomic_write_text(out / "config.toml", to_toml(cfg, "auv benchmark settings (auv benchmark --config config.toml)"))
    keys = {str(run_path(out, c, r, s).relative_to(out)): (c.key, row_label(r, s)) for c, r, s, _ in runs}
    jobs = [
        sweep.Job(str(run_path(out, c, r, s).relative_to(out)), tc.to_dict(), tc, run_cost(tc)) for c, r, s, tc in runs
    ]
    res = sweep.run(
        jobs, out, _task, _write, schema=SCHEMA, command="auv benchmark", workers=cfg.workers,
        scheduler=cfg.scheduler, force=cfg.force, progress=not cfg.no_progress,
    )  # fmt: skip
    results = {keys[k]: summary for k, summary in res.summaries.items()}
    failed = res.failed
    report(out, cfg, case_list, rows, results)
    return 1 if failed else 0


CASE_COLUMNS = (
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
    "dataset_use",
)


def report(out: Path, cfg, case_list, rows, results) -> None:
    labels = [row_label(r, s) for r, s in rows]
    lines = []
    for c in case_list:
        for (r, s), label in zip(rows, labels):
            summ = results.get((c.key, label))
            if summ is None:
                continue
            lines.append(
                [
                    c.split,
                    r.label,
                    s or "-",
                    c.reference,
                    c.scenario.name,
                    c.seed,
                    *[summ.get(k) for k in CASE_COLUMNS[6:]],
                ]
            )
    atomic_write_csv(out / "cases.csv", rows=lines, header=list(CASE_COLUMNS))
    bench_rows = [bm.Row(label, r.controller, r.settings) for (r, _), label in zip(rows, labels)]
    summary = bm.summarise(results, bench_rows, case_list)
    summary["split"] = cfg.split
    summary["cases"] = [c.key for c in case_list]
    summary["config"] = dataclasses.asdict(cfg)
    atomic_write_json(out / "summary.json", summary)
    head, body = summary_table(summary)
    atomic_write_csv(
        out / "summary.csv", rows=[[r.get(k) for k in SUMMARY_KEYS] for r in summary["rows"]], header=list(SUMMARY_KEYS)
    )
    md = render_md(summary, head, body, cfg, len(case_list))
    atomic_write_text(out / "summary.md", md)
    print(md)
    figure(out / "ratio.png", results, bench_rows, case_list)
    print(f"wrote {out}/cases.csv, summary.csv, summary.md, summary.json, ratio.png, config.toml")


SUMMARY_KEYS = (
    "row",
    "controller",
    "kind",
    "cases",
    "rmse_mean",
    "ratio_mean",
    "ratio_ci",
    "ratio_ci_groups",
    "ratio_best_mean",
    "ratio_best_ci",
    "ratio_best_ci_groups",
    "beats_pid",
    "below_pid_mean",
    "pid_ratio_mean",
    "beats_practitioner",
    "practitioner_ratio_mean",
    "beats_nominal",
    "beats_nominal_off_nominal",
    "solve_ms_median",
    "realtime_factor_median",
)


def _f(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{digits}f}"


def _interval(lo, hi, groups, fmt=lambda x: f"{x:.2f}") -> str:
    """``[lo, hi] G=groups``: an interval with the number of groups it is over (``[—]`` with fewer than two)."""
    inside = f"{fmt(lo)}, {fmt(hi)}" if math.isfinite(lo) and math.isfinite(hi) else "—"
    return f"[{inside}]" + ("" if groups is None else f" G={groups}")


def _ci(r: dict, key: str) -> str:
    m, (lo, hi) = r.get(f"{key}_mean"), r.get(f"{key}_ci", (math.nan, math.nan))
    if m is None or not math.isfinite(m):
        return "—"
    return f"{m:.2f} " + _interval(lo, hi, r.get(f"{key}_ci_groups"))


def _pct(v) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{100 * v:.0f}%"


def summary_table(summary: dict) -> tuple[list[str], list[list[str]]]:
    head = [
        "row",
        "RMSE (mean)",
        "÷ own oracle [95% CI] G",
        "÷ best oracle [95% CI] G",
        "beats PID",
        "÷ PID (per case)",
        "beats best practitioner",
        "÷ best practitioner (per case)",
        "beats nominal",
        "median solve ms",
        "real-time x",
    ]
    body = []
    for r in summary["rows"]:
        body.append(
            [
                r["row"],
                _f(r["rmse_mean"], 4),
                _ci(r, "ratio"),
                _ci(r, "ratio_best"),
                _pct(r.get("beats_pid")),
                _f(r.get("pid_ratio_mean"), 2),
                _pct(r.get("beats_practitioner")),
                _f(r.get("practitioner_ratio_mean"), 2),
                _pct(r.get("beats_nominal")),
                _f(r["solve_ms_median"], 1),
                _f(r["realtime_factor_median"], 1),
            ]
        )
    return head, body


def render_md(summary: dict, head, body, cfg, n_cases: int) -> str:
    out = [
        f"## auv benchmark, {summary['split']} split: {n_cases} cases",
        "",
        render_table(head, body, markdown=True),
        "",
        f"RMSE total after the first {cfg.warmup:g} s of {cfg.duration:g} s runs (u, v, r pooled). Ratios: mean over "
        "cases of the row's RMSE over the case's oracle of the same planner (own) or the best oracle row of the "
        "case; 95% intervals over the G (reference, scenario) groups (Student's t with G - 1 degrees of freedom "
        "over the groups' means: a group's seeds are not independent cases). "
        "'beats': share of cases with a lower RMSE; '÷ PID': the mean over cases of the row's RMSE over PID's; "
        "'best practitioner': per case the best of the rows with no learned controller (nominal models and PID, "
        "on either estimator).",
    ]
    with_priors = [r for r in summary["rows"] if r.get("prior_rows")]
    if with_priors:
        out += [
            "",
            "The default prior (auto: the physics model and one with no prior, weighed by the stream's evidence) "
            "against the better of the same row on each single prior, per case (its RMSE over the lower of the "
            "two):",
            "",
            render_table(
                ["row", "single-prior rows", "÷ better prior, mean", "÷ better prior, worst case"],
                [
                    [r["row"], ", ".join(r["prior_rows"]), _f(r["prior_ratio_mean"], 3), _f(r["prior_ratio_max"], 3)]
                    for r in with_priors
                ],
                markdown=True,
            ),
        ]
    if summary.get("repeats"):
        out += [
            "",
            "Repeat runs (another learner seed on the same cases, --repeats): the mean ratio to the best oracle of "
            "each run, and over the cases the median (90th percentile) of a case's RMSE range across the runs "
            "relative to its mean:",
            "",
            render_table(
                ["row", "÷ best oracle, each run", "range", "case spread median", "case spread p90"],
                [
                    [
                        r["row"],
                        ", ".join(f"{x:.3f}" for x in r["ratio_best"]),
                        f"{r['ratio_best_range']:.3f}",
                        _pct(r["case_spread_median"]),
                        _pct(r["case_spread_p90"]),
                    ]
                    for r in summary["repeats"]
                ],
                markdown=True,
            ),
        ]
    if summary["pairs"]:
        out += [
            "",
            "Paired differences between rows of one planner (per case, log RMSE of the first minus the second; "
            "t interval over the G groups' means; p of an exact sign-flip test over the groups, at least "
            "1 / 2^(G - 1), Holm-adjusted over the table's pairs, significant below 0.05):",
            "",
        ]
        body2 = [
            [
                p["a"],
                p["b"],
                f"{p['ratio']:.3f}",
                _interval(math.exp(p["ci"][0]), math.exp(p["ci"][1]), p.get("groups"), lambda x: f"{x:.3f}"),
                _pct(p["a_better_share"]),
                f"{p['p_holm']:.3g}",
                "yes" if p["significant"] else "no",
            ]
            for p in summary["pairs"]
        ]
        out.append(
            render_table(
                ["row a", "row b", "RMSE a / b (geometric mean)", "95% CI G", "a better on", "p (Holm)", "significant"],
                body2,
                markdown=True,
            )
        )
    s = summary["sanity"]
    if not any(r["kind"] == "truth" for r in summary["rows"]):
        return "\n".join([*out, "", "Sanity: no oracle row in this run."]) + "\n"
    out += [
        "",
        "Sanity: "
        + (
            f"{len(s['oracle_beaten'])} (reference, scenario) groups where a nominal or learned row "
            "beats its oracle on average over seeds"
            if s["oracle_beaten"]
            else "every oracle is at least as good as its nominal and learned rows on every "
            "(reference, scenario), on average over seeds"
        )
        + "; "
        + (
            "under every fault the oracle recovers better than the nominal row"
            if s["fault_recovery_ok"]
            else "no fault case"
            if s["fault_recovery_ok"] is None
            else "under some fault the nominal row recovers better than the oracle: "
            + ", ".join(f["case"] for f in s["fault_recovery"] if not f["oracle_better"])
        )
        + ".",
    ]
    for b in s["oracle_beaten"]:
        out.append(f"- {b['case']}: {b['row']} {b['row_rmse']:.4f} < {b['oracle']} {b['oracle_rmse']:.4f}")
    return "\n".join(out) + "\n"


def figure(path: Path, results, rows, case_list) -> None:
    """Per case (dots) and mean (bar), by row: the RMSE over the case's oracle of the row's planner
    (rows without one: the case's best oracle); the plain RMSE when no oracle row was run."""
    from .plots import plt, save_png

    oracles = {bm.planner_key(r): r.label for r in rows if bm.kind(r.controller) == "truth"}
    truth = [x.label for x in rows if bm.kind(x.controller) == "truth"]

    def rmse(c, label):
        return results.get((c.key, label), {}).get("rmse_total")

    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(rows)), 4.2))
    for i, r in enumerate(rows):
        vals = []
        for c in case_list:
            own = rmse(c, r.label)
            if own is None:
                continue
            if not truth:
                vals.append(own)
                continue
            o = oracles.get(bm.planner_key(r))
            scale = rmse(c, o) if o else min((v for v in (rmse(c, t) for t in truth) if v), default=None)
            if scale:
                vals.append(own / scale)
        x = i + np.random.default_rng(i).uniform(-0.2, 0.2, len(vals))
        ax.scatter(x, vals, s=10, alpha=0.6)
        if vals:
            ax.hlines(np.mean(vals), i - 0.3, i + 0.3, color="k", lw=1.5)
    if truth:
        ax.axhline(1.0, color="0.5", ls="--", lw=0.8)
    ax.set_xticks(range(len(rows)))
    ax.set_xticklabels([r.label for r in rows], rotation=45, ha="right", fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("RMSE / the case's oracle (own planner, else the best)" if truth else "RMSE total")
    ax.set_title("per case (dots) and mean (bar)")
    fig.tight_layout()
    save_png(fig, path)
