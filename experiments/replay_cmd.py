"""``auv replay``: options, validation, the sweep, then the table, result files and figures."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from dynamics.buffers import STRATEGIES
from dynamics.data import load_dagon, resolve_path
from dynamics.models import MODELS, ModelConfig
from dynamics.online import make_stream

from . import tables
from .cli import CLIError, int_list, name_list, require
from .io import atomic_write_csv, atomic_write_text
from .paper import PAPER_STRATEGIES, STRATEGY_ORDER, default_params, model_preset
from .plots import replay_figures
from .replay import ConfigMismatch, OfflineConfig, RunSpec, file_sha256, run_dir, sweep

def add_model_options(p) -> None:
    g = p.add_argument_group("model (default: the preset of each uq and strategy, see README; "
                             "an option given here applies to every run)")
    g.add_argument("--hidden", default=None, help="hidden units per layer, e.g. 32,32")
    g.add_argument("--lr", type=float, default=None, help="Adam learning rate")
    g.add_argument("--batch-size", type=int, default=None)
    g.add_argument("--patience", type=int, default=None, help="early-stopping patience (epochs)")
    g.add_argument("--max-epochs", type=int, default=None, help="epochs per retrain at most")
    g.add_argument("--members", type=int, default=None, help="ensemble size E")
    g.add_argument("--samples", type=int, default=None, help="stochastic passes (dropout, flipout)")


def model_overrides(args) -> dict:
    """The model options the user gave explicitly, validated."""
    out: dict = {}
    if args.hidden is not None:
        hidden = int_list("--hidden", args.hidden)
        require(all(h > 0 for h in hidden), f"--hidden: units must be positive, got {args.hidden!r}")
        out["hidden"] = tuple(hidden)
    checks = {
        "lr": (args.lr, lambda v: v > 0, "--lr must be > 0"),
        "batch_size": (args.batch_size, lambda v: v >= 1, "--batch-size must be >= 1"),
        "patience": (args.patience, lambda v: v >= 1, "--patience must be >= 1"),
        "max_epochs": (args.max_epochs, lambda v: v >= 1, "--max-epochs must be >= 1"),
        "members": (args.members, lambda v: v >= 2, "--members must be >= 2"),
        "samples": (args.samples, lambda v: v >= 2, "--samples must be >= 2"),
    }
    for key, (value, ok, msg) in checks.items():
        if value is not None:
            require(ok(value), f"{msg} (got {value})")
            out[key] = value
    return out


def model_config(uq: str, strategy: str, overrides: dict) -> ModelConfig:
    return ModelConfig(**{**model_preset(uq, strategy), **overrides})


def add_parser(sub) -> None:
    p = sub.add_parser("replay", help="the paper's online-learning experiment on a logged stream",
                       description="Replay a Dagon-format log as a stream and compare selection strategies.")
    p.add_argument("--data", default=None, help="Dagon-format CSV (default: $AUV_DAGON_CSV)")
    p.add_argument("--uq", default="ensemble", help=f"uncertainty model(s): {', '.join(MODELS.names())}")
    p.add_argument("--strategy", default="paper",
                   help="comma list of strategies, 'paper' (the paper's seven) or 'all' "
                        f"({', '.join(STRATEGY_ORDER)})")
    p.add_argument("--buffer", type=int, default=100, help="rehearsal buffer size B")
    p.add_argument("--threshold", type=float, default=None, help="t of threshold and threshold-greedy (default: the paper's)")
    p.add_argument("--accept-prob", type=float, default=None, help="p of riro (default: the paper's)")
    p.add_argument("--quantile", type=float, default=0.8, help="q of adaptive-threshold")
    p.add_argument("--window", type=int, default=100, help="recent uncertainties adaptive-threshold looks at")
    p.add_argument("--adaptive-drop", default="random", choices=["random", "least-uncertain"],
                   help="which stored point adaptive-threshold drops")
    p.add_argument("--seeds", default="0", help="comma-separated seeds, e.g. 0,1,2")
    p.add_argument("--limit", type=int, default=None, help="stream only the first N points (default: all)")
    p.add_argument("--split", default="subsampled_sequential", choices=["subsampled_sequential", "sequential"])
    p.add_argument("--eval-split", default="test", choices=["test", "val"],
                   help="rows the metrics are computed on (val: for tuning presets without touching test)")
    p.add_argument("--offline-epochs", type=int, default=OfflineConfig.max_epochs)
    p.add_argument("--offline-patience", type=int, default=OfflineConfig.patience)
    p.add_argument("--offline-batch-size", type=int, default=OfflineConfig.batch_size)
    p.add_argument("--out", default="runs/replay", help="output folder")
    p.add_argument("--workers", type=int, default=None, help="parallel runs (default: CPU cores; 0 = in this process)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (tcp://host:8786): run on that cluster")
    p.add_argument("--force", action="store_true", help="redo runs that already have a summary")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_model_options(p)
    p.set_defaults(run=run)


def build_specs(args) -> tuple[list[RunSpec], list[str], list[str]]:
    uqs = name_list("--uq", args.uq, MODELS.names())
    strategies = name_list("--strategy", args.strategy, STRATEGIES.names(),
                           {"paper": PAPER_STRATEGIES, "all": STRATEGY_ORDER})
    require(args.buffer >= 1, f"--buffer must be a positive integer (got {args.buffer})")
    require(args.threshold is None or args.threshold >= 0, f"--threshold must be >= 0 (got {args.threshold})")
    require(args.accept_prob is None or 0 < args.accept_prob <= 1,
            f"--accept-prob must be in (0, 1] (got {args.accept_prob})")
    require(0 <= args.quantile < 1, f"--quantile must be in [0, 1) (got {args.quantile})")
    require(args.window >= 1, f"--window must be >= 1 (got {args.window})")
    require(args.limit is None or args.limit >= 1, f"--limit must be >= 1 (got {args.limit})")
    require(args.workers is None or args.workers >= 0, f"--workers must be >= 0 (got {args.workers})")
    require(args.offline_epochs >= 1 and args.offline_patience >= 1 and args.offline_batch_size >= 1,
            "--offline-epochs, --offline-patience and --offline-batch-size must be >= 1")
    seeds = int_list("--seeds", args.seeds)
    overrides = model_overrides(args)
    path = resolve_path(args.data)
    data = load_dagon(path)  # validates the whole file before any run starts
    try:
        make_stream(data, buffer=args.buffer, split=args.split, limit=args.limit)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    sha = file_sha256(path)
    offline = OfflineConfig(args.offline_epochs, args.offline_patience, args.offline_batch_size)
    specs = []
    for uq in uqs:
        for strategy in strategies:
            params = default_params(uq, strategy)
            if strategy in ("threshold", "threshold-greedy") and args.threshold is not None:
                params["t"] = args.threshold
            if strategy == "riro" and args.accept_prob is not None:
                params["p"] = args.accept_prob
            if strategy == "adaptive-threshold":
                params = {"q": args.quantile, "window": args.window, "drop": args.adaptive_drop}
            for seed in seeds:
                cfg = model_config(uq, strategy, overrides)
                specs.append(RunSpec(
                    uq=uq, strategy=strategy, seed=seed, params=params, model=cfg.to_dict(), buffer=args.buffer,
                    data=str(path.resolve()), data_sha256=sha, split=args.split, eval_split=args.eval_split,
                    limit=args.limit,
                    offline=vars(offline) if strategy == "offline" else {},
                ))
    return specs, uqs, strategies


def run(args) -> int:
    specs, uqs, strategies = build_specs(args)
    out = Path(args.out)
    workers = args.workers if args.workers is not None else min(len(specs), os.cpu_count() or 1)
    try:
        result = sweep(specs, out, workers=workers, scheduler=args.scheduler, force=args.force,
                       show_progress=not args.no_progress)
    except ConfigMismatch as exc:
        raise CLIError(str(exc)) from None
    if result.skipped:
        print(f"resumed: {len(result.skipped)} finished run(s) reused from {out}", file=sys.stderr)
    write_report(out, specs, uqs, result.summaries)
    return 1 if result.failed else 0


def write_report(out: Path, specs: list[RunSpec], uqs: list[str], summaries: dict) -> None:
    """table.md / table.csv (paper layout), results.csv (numbers), figures, and the terminal table."""
    wanted = {s.key for s in specs}
    mine = {k: v for k, v in summaries.items() if k in wanted}
    seeds = len({s.seed for s in specs})
    columns = [s for s in STRATEGY_ORDER if any(sp.strategy == s for sp in specs)]
    md_parts, csv_rows = [], []
    for uq in uqs:
        table = tables.aggregate(mine, uq)
        if not table:
            continue
        title = f"{uq} (buffer {specs[0].buffer}, {seeds} seed{'s' if seeds > 1 else ''})"
        md_parts.append(tables.markdown(table, title=title, seeds=seeds))
        csv_rows += [[uq, *r] for r in tables.rows(table, columns=columns)[1]]
        print(tables.terminal(table, title=f"\n{title}; the paper's figure in parentheses"))
        runs = {}
        for s in specs:
            if s.uq == uq and s.key in mine:
                runs.setdefault(s.strategy, []).append(run_dir(out, s) / "metrics.csv")
        replay_figures(runs, out / uq, title=uq)
    if md_parts:
        atomic_write_text(out / "table.md", "\n".join(md_parts))
        atomic_write_csv(out / "table.csv", header=["uq", "metric", *columns], rows=csv_rows)
        h, rows = tables.tidy_rows(mine, uqs)
        atomic_write_csv(out / "results.csv", header=h, rows=rows)
        print(f"\nwrote {out / 'table.md'}, {out / 'table.csv'}, {out / 'results.csv'} and figures under {out}/<uq>/")
