"""``auv estimate``: the UKF with the learned process noise against fixed-Q, physics and no-model filters.

For each seed writes DIR/seed<k>/timeseries.csv, summary.json (last, atomically: a finished seed is
skipped on the next run unless --force) and estimate.png (with --format mcap also DIR/seed<k>/timeseries/,
a ROS 2 bag of the time series; a kept seed without one gets it from its timeseries.csv); with several
seeds DIR/table.md and DIR/table.csv give mean ± std over the seeds. Prints the table.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from dynamics.io import as_json, atomic_write_csv, atomic_write_json, atomic_write_text, read_csv_columns, read_json
from dynamics.rosio import bag_path, check_bag_path, estimate_topics, write_bag

from .cli import check_engine, check_out_dir, command_settings, warn_weak_axes
from .config import add_options, to_toml
from .estimate import SCHEMA, EstimateConfig, run_estimate, shortened_dropouts_note
from .tables import mean_std, render_table


def add_parser(sub) -> None:
    p = sub.add_parser("estimate", help="state estimation: UKF with the model's uncertainty as process noise")
    add_options(p, EstimateConfig)
    p.set_defaults(run=run)


def run(args) -> int:
    import torch

    torch.set_num_threads(1)
    cfg = command_settings(EstimateConfig, args)
    warn_weak_axes(cfg.vehicle)
    cfg = replace(cfg, learner=replace(cfg.learner, engine=check_engine(cfg.learner.engine)))
    out = check_out_dir(Path(cfg.out), "--out")
    runs = [cfg.run_config(s) for s in cfg.seed]
    folders = [out / f"seed{rc.seed}" if len(runs) > 1 else out for rc in runs]
    if cfg.format == "mcap":
        for d in folders:
            check_bag_path(bag_path(d / "timeseries.csv"))
    summaries = []
    atomic_write_text(out / "config.toml", to_toml(cfg, "auv estimate settings (auv estimate --config config.toml)"))
    for rc, d in zip(runs, folders):
        bag = bag_path(d / "timeseries.csv")
        if (d / "summary.json").exists() and not cfg.force:
            s = read_json(d / "summary.json")
            if s.get("schema") == SCHEMA and as_json(s.get("config", {})) == as_json(rc.to_dict()):
                print(f"seed {rc.seed}: finished earlier, kept ({d}/summary.json; --force to redo)", file=sys.stderr)
                if cfg.format == "mcap" and not (bag / "metadata.yaml").is_file():
                    kept = read_csv_columns(d / "timeseries.csv")
                    write_bag(bag, *on_clock(kept))
                summaries.append(s)
                continue
        bar = None

        def progress(done: int, total: int, seed=rc.seed) -> None:
            nonlocal bar
            if cfg.no_progress:
                return
            if bar is None:
                from tqdm.auto import tqdm

                bar = tqdm(total=total, desc=f"estimate seed {seed}", unit="step", file=sys.stderr)
            if done % 50 == 0 or done == total:
                bar.n = done
                bar.refresh()

        cols, summary = run_estimate(rc, progress)
        if bar is not None:
            bar.close()
        atomic_write_csv(d / "timeseries.csv", cols)
        if cfg.format == "mcap":
            write_bag(bag, *on_clock(cols))
        from .estimate_plots import estimate_figure

        estimate_figure(cols, d / "estimate.png", summary)
        atomic_write_json(d / "summary.json", summary)
        summaries.append(summary)
    rows = table_rows(summaries, list(cfg.estimator))
    text = format_table(rows, len(summaries))
    if cfg.dvl_dropouts is None:  # the default windows: say so where they are shorter than the help's
        note = shortened_dropouts_note(summaries[0].get("dvl_dropouts"))
        if note:
            print(note)
    print(text)
    if len(runs) > 1:
        atomic_write_text(out / "table.md", text + "\n")
        atomic_write_csv(out / "table.csv", header=list(rows[0]), rows=[list(r.values()) for r in rows])
    print(f"wrote {out}")
    return 0


def on_clock(cols: dict) -> tuple[dict, list, float]:
    """``write_bag``'s columns, topics and t0 for a run's time series: on a log (a ``stamp`` column, the
    recording's clock at each row, across its gaps) stamped by the recording, else from 0."""
    topics = estimate_topics(cols)
    if "stamp" not in cols or not len(cols["stamp"]):
        return cols, topics, 0.0
    stamp = np.asarray(cols["stamp"], dtype=float)
    # float64 holds the epoch's seconds to ~0.2 us: the offsets from the first row, to the microsecond
    return {**cols, "t": np.round(stamp - stamp[0], 6)}, topics, float(stamp[0])


METRICS = (
    ("rmse_u", ""),
    ("rmse_v", ""),
    ("rmse_r", ""),
    ("nees_in_bounds", ""),
    ("nis_in_bounds", ""),
    ("rmse_u", "in_dropout"),
    ("rmse_v", "in_dropout"),
    ("coverage_u", "in_dropout"),
    ("coverage_v", "in_dropout"),
)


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
            col = key if not part else f"dropout_{key}"
            m, sd = mean_std([_get(s, n, key, part) for s in summaries])
            row[col] = float("nan") if m is None else m
            row[col + "_std"] = float("nan") if sd is None else sd
        row["repairs"] = int(sum(s[n].get("repairs", 0) for s in summaries))
        rows.append(row)
    return rows


def format_table(rows: list[dict], seeds: int) -> str:
    cols = [k if not p else f"dropout_{k}" for k, p in METRICS]
    body = []
    for r in rows:
        cells = []
        for c in cols:
            v, s = r[c], r[c + "_std"]
            cells.append("-" if not np.isfinite(v) else f"{v:.4f}" + (f" ± {s:.4f}" if seeds > 1 else ""))
        body.append([r["estimator"], *cells, r["repairs"]])
    note = (
        f"mean ± std (sample std) over {seeds} seeds" if seeds > 1 else "one seed"
    ) + "; RMSE in m/s, rad/s; *_in_bounds and coverage are fractions of steps"
    return note + "\n\n" + render_table(["estimator", *cols, "repairs"], body, markdown=True)
