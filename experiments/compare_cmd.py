"""``auv compare``: tracking RMSE by strategy x scenario x controller, mean ± std over seeds.

Every run is one ``auv track`` closed loop; runs go through the same executor as ``auv replay``
(a local process pool with one torch thread per worker, inline with ``--workers 0``, or Dask with
``--scheduler``). Each finished run is written atomically to
DIR/<scenario>/<controller>/<strategy>/seed<k>/ (summary.json last), so a killed comparison resumes;
the oracle and PID rows give the scale. Writes DIR/table.md, DIR/table.csv and DIR/compare.png.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from dynamics import scenarios
from dynamics.buffers import STRATEGIES

from .cli import CLIError, int_list, name_list, require, require_nonnegative
from .closed_loop import CONTROLLER_NAMES, DEFAULT_ERROR_SCALE, LEARNED, TrackConfig, resolved_error_scale, run_track
from .executors import Reporter, make_pool, run_jobs
from .io import atomic_write_csv, atomic_write_json, atomic_write_text
from .paper import STRATEGY_ORDER
from .progress import Bars

ONLINE = tuple(s for s in STRATEGY_ORDER if s != "offline")


def add_parser(sub) -> None:
    p = sub.add_parser("compare", help="tracking RMSE by strategy x scenario x controller (resumable)")
    p.add_argument("--strategies", default="all", help="comma list or 'all' (the online strategies)")
    p.add_argument("--controllers", default="mppi,linear", help=f"comma list of {', '.join(LEARNED)}")
    p.add_argument("--scenarios", default="nominal,thruster-degradation", help="comma list of presets or TOML files")
    p.add_argument("--baselines", default="oracle-linear,pid", help="rows for scale ('' for none)")
    p.add_argument("--reference", default="survey")
    p.add_argument("--duration", type=float, default=300.0)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--uq", default="ensemble")
    p.add_argument("--estimator", default="ukf-learned-q", help="the state every controller acts on (as auv track)")
    p.add_argument("--prior", default="none", choices=["none", "dagon"], help="the learned model's start (as auv track)")
    p.add_argument("--data", default=None, help="the real log for --prior dagon (default: $AUV_DAGON_CSV)")
    p.add_argument("--anchor", type=float, default=0.0, help="pull of the online fits toward the first model (as auv track)")
    p.add_argument("--max-epochs", type=int, default=20, help="cap on epochs per retrain (as auv track)")
    p.add_argument("--rate-weight", type=float, default=None,
                   help="weight of the command's rate of change for every MPC row (default: each controller's own)")
    p.add_argument("--out", default="runs/compare")
    p.add_argument("--workers", type=int, default=2, help="local processes (0: inline)")
    p.add_argument("--scheduler", default=None, help="a Dask scheduler address")
    p.add_argument("--force", action="store_true", help="redo finished runs")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=run)


def run_path(out: Path, cfg: TrackConfig) -> Path:
    strategy = cfg.strategy if cfg.controller in LEARNED else "-"
    scen = cfg.scenario.replace("/", "_")
    return out / scen / cfg.controller / strategy / f"seed{cfg.seed}"


def _task(cfg: TrackConfig, reporter: Reporter | None) -> tuple[dict, dict]:
    import torch

    torch.set_num_threads(1)
    return run_track(cfg, reporter)


def specs_from_args(args) -> list[TrackConfig]:
    strategies = name_list("--strategies", args.strategies, ONLINE, {"all": ONLINE})
    controllers = name_list("--controllers", args.controllers, LEARNED)
    baselines = [] if not args.baselines.strip() else name_list("--baselines", args.baselines, CONTROLLER_NAMES)
    seeds = int_list("--seeds", args.seeds)
    require(args.duration > 60, f"--duration must exceed the 60 s warm-up (got {args.duration})")
    scen_names = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    require(len(scen_names) > 0, "--scenarios: expected at least one")
    for s in scen_names:
        scenarios.load(s).validate(args.duration)
    for s in strategies:
        STRATEGIES.get(s)
    from estimation.estimators import ESTIMATORS

    ESTIMATORS.get(args.estimator.lower())
    data = None
    if args.prior == "dagon":
        from dynamics.data import resolve_path

        data = str(resolve_path(args.data))
    require_nonnegative("--anchor", args.anchor)
    require_nonnegative("--rate-weight", args.rate_weight)
    require(args.max_epochs >= 1, f"--max-epochs must be >= 1 (got {args.max_epochs})")
    common = dict(uq=args.uq, reference=args.reference, duration=args.duration, estimator=args.estimator.lower(),
                  prior=args.prior, data=data, anchor=args.anchor, max_epochs=args.max_epochs,
                  rate_weight=args.rate_weight)
    out = []
    for scen in scen_names:
        for seed in seeds:
            for c in controllers:
                for s in strategies:
                    out.append(TrackConfig(controller=c, strategy=s, scenario=scen, seed=seed, **common))
            for b in baselines:
                out.append(TrackConfig(controller=b, scenario=scen, seed=seed, **common))
    return out


def load_done(out: Path, cfg: TrackConfig) -> dict | None:
    p = run_path(out, cfg) / "summary.json"
    if not p.is_file():
        return None
    s = json.loads(p.read_text())
    have = s.get("config")
    if not isinstance(have, dict) or not same_config(have, cfg):
        raise CLIError(f"{p}: this run was made with another configuration; use --force to redo it or another --out")
    return s


def same_config(have: dict, cfg: TrackConfig) -> bool:
    """Whether a finished run's config (from its summary.json) is ``cfg``. A run written before an
    option existed was made with that option's default; before ``error_scale`` existed every
    controller ran with the scales (0.02, 0.02, 0.05), so scales are compared as resolved."""
    want = json.loads(json.dumps(cfg.to_dict()))
    defaults = json.loads(json.dumps(TrackConfig().to_dict()))
    if set(have) - set(want):
        return False
    old_scale = DEFAULT_ERROR_SCALE if "error_scale" not in have else resolved_error_scale(cfg.controller, have["error_scale"])
    if old_scale != resolved_error_scale(cfg.controller, cfg.error_scale):
        return False
    return all(have.get(k, defaults[k]) == v for k, v in want.items() if k != "error_scale")


def run(args) -> int:
    specs = specs_from_args(args)
    out = Path(args.out)
    done: dict[Path, dict] = {}
    todo = []
    for cfg in specs:
        s = None if args.force else load_done(out, cfg)
        if s is None:
            todo.append(cfg)
        else:
            done[run_path(out, cfg)] = s
    require(args.workers >= 0, f"--workers must be >= 0 (got {args.workers})")
    failed = {}
    if todo:
        bars = Bars(total_runs=len(todo), enabled=not args.no_progress)
        try:
            with make_pool(args.workers, args.scheduler) as pool:
                def finished(key, cfg, result):
                    cols, summary = result
                    d = run_path(out, cfg)
                    atomic_write_csv(d / "timeseries.csv", cols)
                    atomic_write_json(d / "summary.json", summary)
                    done[d] = summary

                jobs = [(str(run_path(out, cfg).relative_to(out)), cfg) for cfg in todo]
                failed = run_jobs(pool, jobs, _task, bars, finished)
        finally:
            bars.close()
    for key, msg in failed.items():
        print(f"auv compare: run {key} failed: {msg}", file=sys.stderr)
    rows = table_rows(specs, out, done)
    md = render(rows, specs)
    print(md)
    atomic_write_text(out / "table.md", md + "\n")
    write_csv(out / "table.csv", rows)
    bar_plot(rows, out / "compare.png")
    print(f"wrote {out}/table.md, table.csv, compare.png")
    return 1 if failed else 0


def table_rows(specs, out, done) -> dict[tuple[str, str], dict[str, dict[str, list[float]]]]:
    """(controller, strategy) -> scenario -> {"rmse": [...], "after": [...]} over seeds."""
    rows: dict = {}
    for cfg in specs:
        s = done.get(run_path(out, cfg))
        if s is None:
            continue
        key = (cfg.controller, cfg.strategy if cfg.controller in LEARNED else "-")
        cell = rows.setdefault(key, {}).setdefault(cfg.scenario, {"rmse": [], "after": []})
        cell["rmse"].append(s["rmse_total"])
        if s.get("after_fault_rmse_total") is not None:
            cell["after"].append(s["after_fault_rmse_total"])
    return rows


def _ms(v: list[float]) -> str:
    v = [x for x in v if x is not None]
    if not v:
        return "—"
    return f"{np.mean(v):.4f} ± {np.std(v):.4f}" if len(v) > 1 else f"{v[0]:.4f}"


def render(rows, specs) -> str:
    scen = list(dict.fromkeys(c.scenario for c in specs))
    faulty = [s for s in scen if scenarios.load(s).fault_times]
    head = ["controller", "strategy"] + [f"{s} RMSE" for s in scen] + [f"{s}: 60 s after the fault" for s in faulty]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    for (c, st), cells in rows.items():
        vals = [_ms(cells.get(s, {}).get("rmse", [])) for s in scen] + [_ms(cells.get(s, {}).get("after", [])) for s in faulty]
        lines.append("| " + " | ".join([c, st] + vals) + " |")
    seeds = sorted({c.seed for c in specs})
    lines.append("")
    lines.append(f"RMSE total after the first 60 s (u, v, r pooled), mean ± std over seeds {seeds}.")
    return "\n".join(lines)


def write_csv(path: Path, rows) -> None:
    out = []
    for (c, st), cells in rows.items():
        for scen, cell in cells.items():
            r = [x for x in cell["rmse"] if x is not None]
            a = [x for x in cell["after"] if x is not None]
            out.append([c, st, scen, len(r), np.mean(r) if r else None, np.std(r) if r else None,
                        np.mean(a) if a else None, np.std(a) if a else None])
    atomic_write_csv(path, rows=out, header=["controller", "strategy", "scenario", "seeds", "rmse_mean", "rmse_std",
                                             "after_fault_mean", "after_fault_std"])


def bar_plot(rows, path: Path) -> None:
    from .plots import plt, save_png

    scen = sorted({s for cells in rows.values() for s in cells})
    labels = [f"{c}\n{st}" if st != "-" else c for c, st in rows]
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(labels) * len(scen)), 4))
    width = 0.8 / max(1, len(scen))
    x = np.arange(len(labels))
    for i, s in enumerate(scen):
        means = [np.mean(cells[s]["rmse"]) if s in cells and cells[s]["rmse"] else np.nan for cells in rows.values()]
        stds = [np.std(cells[s]["rmse"]) if s in cells and cells[s]["rmse"] else 0 for cells in rows.values()]
        ax.bar(x + i * width, means, width, yerr=stds, label=s, capsize=2)
    ax.set_xticks(x + width * (len(scen) - 1) / 2)
    ax.set_xticklabels(labels, fontsize=7, rotation=60)
    ax.set_ylabel("tracking RMSE (after 60 s)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, path)
