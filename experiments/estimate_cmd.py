"""``auv estimate``: the UKF with the learned process noise against fixed-Q, physics and no-model filters.

For each seed writes DIR/seed<k>/timeseries.csv, summary.json (last, atomically: a finished seed is
skipped on the next run unless --force) and estimate.png; with several seeds DIR/table.md and
DIR/table.csv give mean ± std over the seeds. Prints the table.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from dynamics import scenarios
from dynamics.buffers import STRATEGIES
from estimation.estimators import ESTIMATORS

from .cli import CLIError, int_list, name_list, require
from .estimate import MODES, SOURCES, EstimateConfig, run_estimate
from .io import atomic_write_csv, atomic_write_json, atomic_write_text, read_json

DEFAULT_ESTIMATORS = "ukf-learned-q,ukf-fixed-q,ukf-physics,random-walk"


def add_parser(sub) -> None:
    p = sub.add_parser("estimate", help="state estimation: UKF with the model's uncertainty as process noise")
    p.add_argument("--source", default="sim", choices=list(SOURCES))
    p.add_argument("--scenario", default="nominal", help="preset or TOML (sim: plant faults; both: sensor settings)")
    p.add_argument("--estimator", default=DEFAULT_ESTIMATORS, help=f"comma list of {', '.join(ESTIMATORS.names())}")
    p.add_argument("--strategy", default="reservoir", help="buffer strategy of the online-learned model")
    p.add_argument("--uq", default="ensemble")
    p.add_argument("--model", default="online", choices=list(MODES),
                   help="online: learned along the record; pretrained: on the real log's first 60%% (dagon: tested on the rest)")
    p.add_argument("--dvl-dropout", default=None,
                   help="START:LENGTH[,...] in s (default: the scenario's, else 20 s at 30%%, 55%%, 80%% of the run; 'none')")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: sim 600, dagon the whole log)")
    p.add_argument("--calibration", type=float, default=600.0, help="seconds of the calibration record (the Q grid and the dropout scale)")
    p.add_argument("--q-mode", default="estimate", choices=["estimate", "sigma"],
                   help="learned Q from the std at the estimate, or the spread through the sigma points")
    p.add_argument("--ut-mean", action="store_true",
                   help="the UKF's predicted mean as the weighted mean of the images (default: the central image)")
    p.add_argument("--seed", default="0", help="one seed or a comma list")
    p.add_argument("--data", default=None, help="the real log (default: $AUV_DAGON_CSV)")
    p.add_argument("--params", default=None, help="plant parameter file (default: the calibrated Dagon set)")
    p.add_argument("--out", default="runs/estimate")
    p.add_argument("--force", action="store_true", help="redo finished seeds")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=run)


def parse_dropouts(text: str | None) -> tuple[tuple[float, float], ...] | None:
    if text is None:
        return None
    if text.strip().lower() == "none":
        return ()
    out = []
    for item in text.split(","):
        try:
            a, b = (float(x) for x in item.split(":"))
        except ValueError:
            raise CLIError(f"--dvl-dropout: expected START:LENGTH[,...] in seconds, got {item!r}") from None
        require(a >= 0 and b > 0, f"--dvl-dropout: need START >= 0 and LENGTH > 0, got {item!r}")
        out.append((a, b))
    return tuple(out)


def configs_from_args(args) -> list[EstimateConfig]:
    require(args.duration is None or (math.isfinite(args.duration) and args.duration > 0),
            f"--duration must be a finite number > 0 (got {args.duration})")
    require(math.isfinite(args.calibration) and args.calibration > 0,
            f"--calibration must be a finite number > 0 (got {args.calibration})")
    seeds = int_list("--seed", args.seed)
    require(all(s >= 0 for s in seeds), f"--seed: seeds must be >= 0 (got {args.seed})")
    names = name_list("--estimator", args.estimator, ESTIMATORS.names())
    STRATEGIES.get(args.strategy)
    require(not STRATEGIES.get(args.strategy).offline, "--strategy offline has no online loop; pick an online strategy")
    scen = scenarios.load(args.scenario)
    if args.duration:
        scen.validate(args.duration)
    data = args.data
    if args.source == "dagon" or args.model == "pretrained":
        from dynamics.data import resolve_path

        data = str(resolve_path(args.data))
    drop = parse_dropouts(args.dvl_dropout)
    if drop is None and scen.sensors.dvl_dropouts:
        drop = tuple(scen.sensors.dvl_dropouts)  # the scenario's own windows
    horizon = args.duration or (600.0 if args.source == "sim" else None)
    if drop and horizon:
        for s, _ in drop:
            require(s < horizon, f"--dvl-dropout: a window starts at {s:g} s, beyond the run's {horizon:g} s (--duration)")
    return [EstimateConfig(source=args.source, scenario=args.scenario, estimators=tuple(names), strategy=args.strategy.lower(),
                           uq=args.uq, model=args.model, dvl_dropouts=drop, duration=args.duration, seed=s, data=data,
                           params=args.params, calibration=args.calibration, q_mode=args.q_mode,
                           central_mean=not args.ut_mean)
            for s in seeds]


def run(args) -> int:
    import torch

    torch.set_num_threads(1)
    cfgs = configs_from_args(args)
    out = Path(args.out)
    summaries = []
    for cfg in cfgs:
        d = out / f"seed{cfg.seed}" if len(cfgs) > 1 else out
        if (d / "summary.json").exists() and not args.force:
            s = read_json(d / "summary.json")
            if s.get("config", {}) == _jsonable_config(cfg):
                print(f"seed {cfg.seed}: finished earlier, kept ({d}/summary.json; --force to redo)", file=sys.stderr)
                summaries.append(s)
                continue
        bar = None

        def progress(done: int, total: int, seed=cfg.seed) -> None:
            nonlocal bar
            if args.no_progress:
                return
            if bar is None:
                from tqdm.auto import tqdm

                bar = tqdm(total=total, desc=f"estimate seed {seed}", unit="step", file=sys.stderr)
            if done % 50 == 0 or done == total:
                bar.n = done
                bar.refresh()

        cols, summary = run_estimate(cfg, progress)
        if bar is not None:
            bar.close()
        atomic_write_csv(d / "timeseries.csv", cols)
        from .estimate_plots import estimate_figure

        estimate_figure(cols, d / "estimate.png", summary)
        atomic_write_json(d / "summary.json", summary)
        summaries.append(summary)
    rows = table_rows(summaries, list(cfgs[0].estimators))
    text = format_table(rows, len(summaries))
    print(text)
    if len(cfgs) > 1:
        atomic_write_text(out / "table.md", text + "\n")
        atomic_write_csv(out / "table.csv", header=list(rows[0]), rows=[list(r.values()) for r in rows])
    print(f"wrote {out}")
    return 0


def _jsonable_config(cfg: EstimateConfig) -> dict:
    import json

    from .io import _jsonable

    return json.loads(json.dumps(_jsonable(cfg.to_dict())))


METRICS = (("rmse_u", ""), ("rmse_v", ""), ("rmse_r", ""), ("nees_in_bounds", ""), ("nis_in_bounds", ""),
           ("rmse_u", "in_dropout"), ("rmse_v", "in_dropout"), ("coverage_u", "in_dropout"), ("coverage_v", "in_dropout"))


def _get(s: dict, name: str, key: str, part: str):
    m = s[name] if not part else s[name].get(part, {})
    if key.startswith("coverage_"):
        return m.get("coverage_2sigma", {}).get(key[-1])
    return m.get(key)


def table_rows(summaries: list[dict], names: list[str]) -> list[dict]:
    rows = []
    for n in names:
        row: dict = {"estimator": n}
        for key, part in METRICS:
            v = np.array([_get(s, n, key, part) for s in summaries], dtype=float)
            col = key if not part else f"dropout_{key}"
            row[col] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
            row[col + "_std"] = float(np.nanstd(v)) if np.isfinite(v).any() else float("nan")
        row["repairs"] = int(sum(s[n].get("repairs", 0) for s in summaries))
        rows.append(row)
    return rows


def format_table(rows: list[dict], seeds: int) -> str:
    cols = [k if not p else f"dropout_{k}" for k, p in METRICS]
    head = "| estimator | " + " | ".join(cols) + " | repairs |"
    lines = [f"mean ± std over {seeds} seed(s); RMSE in m/s, rad/s; *_in_bounds and coverage are fractions of steps", "",
             head, "|" + "---|" * (len(cols) + 2)]
    for r in rows:
        cells = []
        for c in cols:
            v, s = r[c], r[c + "_std"]
            cells.append("-" if not np.isfinite(v) else f"{v:.4f}" + (f" ± {s:.4f}" if seeds > 1 else ""))
        lines.append(f"| {r['estimator']} | " + " | ".join(cells) + f" | {r['repairs']} |")
    return "\n".join(lines)
