"""``auv replay``: options, validation, the sweep, then the table, result files and figures."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, replace
from pathlib import Path

from dynamics.data import DataError, load_dagon, resolve_path
from dynamics.io import atomic_write_csv, atomic_write_text
from dynamics.learned.buffers import STRATEGIES
from dynamics.learned.engine import ENGINES
from dynamics.learned.models import MODELS, ModelConfig, for_model
from dynamics.learned.online import SCALINGS, make_stream
from dynamics.learned.presets import default_params, model_preset, preset_file, preset_names
from dynamics.plant.params import check_vehicle, load_vehicle

from . import tables
from .cli import CLIError, check_engine, check_out_dir, command_settings
from .config import ConfigError, Seed, add_options, check_fields, each, ge, gt, opt, to_toml, within
from .paper import PAPER_STRATEGIES, STRATEGY_ORDER, is_paper_case
from .plots import replay_figures
from .replay import OfflineConfig, RunSpec, file_sha256, run_dir, run_sweep

GROUPS = {"paper": PAPER_STRATEGIES, "all": STRATEGY_ORDER}


def _strategy_choices() -> tuple[str, ...]:
    return STRATEGIES.names() + tuple(GROUPS)


@dataclass(frozen=True)
class ReplayConfig:
    """The settings of ``auv replay``."""

    data: str | None = opt(None, "Dagon-format CSV (default: $AUV_DAGON_CSV)", metavar="CSV")
    vehicle: str = opt(
        "dagon",
        "the vehicle the log is of (a shipped one's name or a vehicle file): its N thrusters are checked against the "
        "log's th1..thN columns, and --uq physics starts from its plant",
        metavar="FILE|NAME",
    )
    uq: tuple[str, ...] = opt(("ensemble",), "uncertainty model(s)", choices=MODELS.names)
    strategy: tuple[str, ...] = opt(
        ("paper",), "strategies: a comma list, 'paper' (the paper's seven) or 'all'", choices=_strategy_choices
    )
    buffer: int = opt(100, "rehearsal buffer size B", check=ge(1))
    threshold: float | None = opt(None, "t of threshold and threshold-greedy (default: the paper's)", check=ge(0))
    accept_prob: float | None = opt(None, "p of riro (default: the paper's)", check=within(0, 1, lo_open=True))
    quantile: float = opt(0.8, "q of adaptive-threshold", check=within(0, 1, hi_open=True))
    window: int = opt(100, "recent uncertainties adaptive-threshold looks at", check=ge(1))
    adaptive_drop: str = opt(
        "random", "which stored point adaptive-threshold drops", choices=("random", "least-uncertain")
    )
    seeds: tuple[Seed, ...] = opt((0,), "comma-separated seeds, e.g. 0,1,2")
    limit: int | None = opt(None, "stream only the first N points (default: all)", check=ge(1))
    split: str = opt("subsampled_sequential", "train/val/test split", choices=("subsampled_sequential", "sequential"))
    eval_split: str = opt(
        "test",
        "rows the metrics are computed on (val: for tuning presets without touching test)",
        choices=("test", "val"),
    )
    scaling: str = opt(
        "none",
        "units of the columns: none (raw: m/s, m/s^2, rad/s^2) or minmax (every column, targets "
        "too, min-max scaled to [0, 1] over the whole file: the paper's flipout runs)",
        choices=SCALINGS,
    )
    units: str = opt(
        "standardised",
        "what the networks learn in: standardised inputs and targets (statistics of the first fit), "
        "or raw (the data's own units, as the paper's code did)",
        choices=("standardised", "raw"),
    )
    engine: str = opt(
        "auto",
        "training engine: auto (c where a C compiler builds it, else torch), c (one compiled call per fit) or "
        "torch (the reference; dropout and flipout always train on it)",
        choices=ENGINES,
    )
    offline_epochs: int = opt(OfflineConfig.max_epochs, "Offline: epochs at most", check=ge(1))
    offline_patience: int = opt(OfflineConfig.patience, "Offline: early-stopping patience", check=ge(1))
    offline_batch_size: int = opt(OfflineConfig.batch_size, "Offline: batch size", check=ge(1))
    hidden: tuple[int, ...] | None = opt(
        None,
        "model: hidden units per layer, e.g. 32,32 (default: the preset of each "
        "uq and strategy; a model option given applies to every run)",
        check=each(gt(0)),
    )
    lr: float | None = opt(None, "model: Adam learning rate", check=gt(0))
    batch_size: int | None = opt(None, "model: batch size", check=ge(1))
    patience: int | None = opt(None, "model: early-stopping patience (epochs)", check=ge(1))
    max_epochs: int | None = opt(None, "model: epochs per retrain at most", check=ge(1))
    members: int | None = opt(None, "model: ensemble size E", check=ge(2))
    samples: int | None = opt(None, "model: stochastic passes (dropout, flipout)", check=ge(2))
    presets: str | None = opt(
        None,
        "presets per [uq.strategy] table (model hyperparameters and the strategy's p / t / q): a TOML file "
        "(e.g. auv tune's best.toml) or a shipped one's name: 'paper' (the paper's code's per-strategy "
        "settings for the ensemble; its row is --presets paper --units raw); the model options given "
        "here still win",
        metavar="TOML|NAME",
    )
    out: str = opt("runs/replay", "output folder", run=False)
    workers: int | None = opt(None, "parallel runs (default: CPU cores; 0 = in this process)", check=ge(0), run=False)
    scheduler: str | None = opt(None, "Dask scheduler address (tcp://host:8786): run on that cluster", run=False)
    force: bool = opt(False, "redo runs that already have a summary", run=False)
    no_progress: bool = opt(False, "no progress bars", run=False)

    def __post_init__(self) -> None:
        names: list[str] = []
        for s in (x.lower() for x in self.strategy):
            names += [n for n in GROUPS.get(s, (s,)) if n not in names]
        object.__setattr__(self, "strategy", tuple(names))
        object.__setattr__(self, "uq", tuple(dict.fromkeys(u.lower() for u in self.uq)))
        check_fields(self)
        for name in ("uq", "strategy", "seeds"):
            if not getattr(self, name):
                raise ConfigError(name, "expected at least one value")
        check_vehicle(self.vehicle, None)

    def model_overrides(self) -> dict:
        """The model options given explicitly (they apply to every run)."""
        keys = ("hidden", "lr", "batch_size", "patience", "max_epochs", "members", "samples")
        out = {k: getattr(self, k) for k in keys if getattr(self, k) is not None}
        if self.units == "raw":
            out["standardise"] = False
        out["engine"] = self.engine
        return out


def add_parser(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="the paper's online-learning experiment on a logged stream",
        description="Replay a Dagon-format log as a stream and compare selection strategies.",
    )
    add_options(p, ReplayConfig)
    p.set_defaults(run=run)


PRESET_MODEL_KEYS = (
    "hidden",
    "lr",
    "batch_size",
    "patience",
    "max_epochs",
    "members",
    "samples",
    "dropout",
    "standardise",
    "engine",
)
PRESET_PARAM_KEYS = ("p", "t", "q")


def load_presets(spec: str) -> dict[tuple[str, str], tuple[dict, dict]]:
    """{(uq, strategy): (model keyword arguments, strategy parameters)} from a presets file (a path or a
    shipped one's name): tables [uq.strategy] of ModelConfig fields and p / t / q. A wrong name, key or
    value is a one-line error."""
    import tomllib

    path = str(preset_file(spec))
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except OSError as exc:
        shipped = ", ".join(preset_names())
        raise CLIError(f"--presets: cannot read {path!r}: {exc.strerror} (shipped presets: {shipped})") from None
    except tomllib.TOMLDecodeError as exc:
        raise CLIError(f"{path}: {exc}") from None
    out: dict[tuple[str, str], tuple[dict, dict]] = {}
    for uq, table in doc.items():
        if uq not in MODELS.names() or not isinstance(table, dict):
            raise CLIError(f"{path}: [{uq}] is not an uncertainty model ({', '.join(MODELS.names())})")
        for strategy, keys in table.items():
            if strategy not in STRATEGIES.names() or not isinstance(keys, dict):
                raise CLIError(f"{path}: [{uq}.{strategy}] is not a strategy")
            model = {k: v for k, v in keys.items() if k in PRESET_MODEL_KEYS}
            params = {k: v for k, v in keys.items() if k in PRESET_PARAM_KEYS}
            unknown = sorted(set(keys) - set(model) - set(params))
            if unknown:
                raise CLIError(f"{path}: [{uq}.{strategy}] unknown key {unknown[0]!r}")
            try:
                ModelConfig(**{**model_preset(uq, strategy), **model})
            except (TypeError, ValueError) as exc:
                raise CLIError(f"{path}: [{uq}.{strategy}] {exc}") from None
            out[(uq, strategy)] = (model, params)
    return out


def model_config(uq: str, strategy: str, overrides: dict) -> ModelConfig:
    return for_model(uq, ModelConfig(**{**model_preset(uq, strategy), **overrides}))


def build_specs(cfg: ReplayConfig) -> list[RunSpec]:
    overrides = cfg.model_overrides()
    try:
        path = resolve_path(cfg.data)
        # validates the whole file before any run starts, its thruster columns against the vehicle's
        data = load_dagon(path, n_thrusters=load_vehicle(cfg.vehicle).n_thrusters)
    except DataError as exc:
        raise CLIError(str(exc)) from None
    try:
        make_stream(data, buffer=cfg.buffer, split=cfg.split, limit=cfg.limit)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    sha = file_sha256(path)
    offline = OfflineConfig(cfg.offline_epochs, cfg.offline_patience, cfg.offline_batch_size)
    specs = []
    presets = load_presets(cfg.presets) if cfg.presets else {}
    for uq in cfg.uq:
        for strategy in cfg.strategy:
            params = default_params(uq, strategy)
            preset_model, preset_params = presets.get((uq, strategy), ({}, {}))
            params.update(preset_params)
            if strategy in ("threshold", "threshold-greedy") and cfg.threshold is not None:
                params["t"] = cfg.threshold
            if strategy == "riro" and cfg.accept_prob is not None:
                params["p"] = cfg.accept_prob
            if strategy == "adaptive-threshold":
                params = {"q": cfg.quantile, "window": cfg.window, "drop": cfg.adaptive_drop, **preset_params}
            for seed in cfg.seeds:
                mc = model_config(uq, strategy, {**preset_model, **overrides})
                specs.append(
                    RunSpec(
                        uq=uq,
                        strategy=strategy,
                        seed=seed,
                        params=params,
                        model=mc.to_dict(),
                        buffer=cfg.buffer,
                        data=str(path.resolve()),
                        data_sha256=sha,
                        split=cfg.split,
                        eval_split=cfg.eval_split,
                        limit=cfg.limit,
                        scaling=cfg.scaling,
                        offline=vars(offline) if strategy == "offline" else {},
                        vehicle=cfg.vehicle,
                    )
                )
    return specs


def run(args) -> int:
    cfg = command_settings(ReplayConfig, args)
    cfg = replace(cfg, engine=check_engine(cfg.engine))
    out = check_out_dir(Path(cfg.out), "--out")
    specs = build_specs(cfg)
    workers = cfg.workers if cfg.workers is not None else min(len(specs), os.cpu_count() or 1)
    atomic_write_text(out / "config.toml", to_toml(cfg, "auv replay settings (auv replay --config config.toml)"))
    result = run_sweep(
        specs, out, workers=workers, scheduler=cfg.scheduler, force=cfg.force, progress=not cfg.no_progress
    )
    if result.skipped:
        print(f"resumed: {len(result.skipped)} finished run(s) reused from {out}", file=sys.stderr)
    paper = is_paper_case(specs[0].data_sha256, cfg.vehicle)
    write_report(out, specs, list(cfg.uq), result.summaries, paper=paper)
    return 1 if result.failed else 0


def _without_paper(table: dict) -> dict:
    return {s: {m: replace(c, paper=None) for m, c in row.items()} for s, row in table.items()}


def write_report(out: Path, specs: list[RunSpec], uqs: list[str], summaries: dict, paper: bool = True) -> None:
    """table.md / table.csv (paper layout), results.csv (numbers), figures, and the terminal table. The
    paper's figures stand beside ours (in parentheses, and results.csv's paper column) only with ``paper``:
    the paper's log on the Dagon vehicle (:func:`experiments.paper.is_paper_case`)."""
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
        if paper:
            md_parts.append(tables.markdown(table, title=title, seeds=seeds))
        else:
            table = _without_paper(table)
            note = "cells: mean ± std (sample std) over seeds" if seeds > 1 else "cells: one seed"
            body = tables.render_table(*tables.rows(table), markdown=True)
            md_parts.append(
                f"### {title}\n\n{body}\n\n{note}; not the paper's log and vehicle (Dagon's), so not its figures.\n"
            )
        csv_rows += [[uq, *r] for r in tables.rows(table, columns=columns)[1]]
        where = "the paper's figure in parentheses" if paper else "not the paper's log and vehicle: no paper figures"
        print(tables.terminal(table, title=f"\n{title}; {where}"))
        runs: dict[str, list[Path]] = {}
        for s in specs:
            if s.uq == uq and s.key in mine:
                runs.setdefault(s.strategy, []).append(run_dir(out, s) / "metrics.csv")
        replay_figures(runs, out / uq, title=uq)
    if md_parts:
        atomic_write_text(out / "table.md", "\n".join(md_parts))
        atomic_write_csv(out / "table.csv", header=["uq", "metric", *columns], rows=csv_rows)
        h, rows = tables.tidy_rows(mine, uqs)
        if not paper:
            rows = [[*r[:-1], None] for r in rows]
        atomic_write_csv(out / "results.csv", header=h, rows=rows)
        print(f"\nwrote {out / 'table.md'}, {out / 'table.csv'}, {out / 'results.csv'} and figures under {out}/<uq>/")
