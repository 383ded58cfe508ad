"""``auv track``: MPC tracking of u, v, r on the simulated vehicle (``--vehicle``; Dagon by default)
while the model is learned online.

Writes DIR/timeseries.csv, DIR/summary.json, DIR/config.toml (the resolved settings) and DIR/track.png
(with --format mcap also DIR/timeseries/, a ROS 2 bag of the time series); prints a summary table.
"""

from __future__ import annotations

import sys
from pathlib import Path

from dynamics.io import atomic_write_csv, atomic_write_json, atomic_write_text
from dynamics.rosio import bag_path, check_bag_path, log_time_base, track_topics, write_bag

from .cli import check_engine, check_out_dir, command_settings, warn_weak_axes
from .closed_loop import TrackConfig, run_track, unreachable_share
from .config import add_options, to_toml
from .tables import render_table


def add_parser(sub) -> None:
    p = sub.add_parser(
        "track",
        help="MPC tracking of u, v, r with the online-learned model",
        description="Closed-loop tracking on the simulated vehicle (--vehicle; default Dagon) while the model is "
        "learned online.",
    )
    add_options(p, TrackConfig)
    p.set_defaults(run=run)


def run(args) -> int:
    import torch

    torch.set_num_threads(1)
    cfg = command_settings(TrackConfig, args)
    cfg = cfg.with_engine(check_engine(cfg.learner.engine))
    warn_weak_axes(cfg.vehicle)
    out = check_out_dir(Path(cfg.out), "--out")
    if cfg.format == "mcap":
        check_bag_path(bag_path(out / "timeseries.csv"))
    bar = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if cfg.no_progress:
            return
        if bar is None:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, desc=f"track {cfg.controller}", unit="step", file=sys.stderr)
        bar.n = done
        if done % 20 == 0 or done == total:
            bar.refresh()

    share = unreachable_share(cfg)
    if share > 0:
        print(
            f"warning: reference {cfg.reference!r} asks for more than the thrusters can hold in steady state "
            f"on {100 * share:.1f}% of its steps",
            file=sys.stderr,
        )
    cols, summary = run_track(cfg, progress)
    if bar is not None:
        bar.close()
    write_outputs(out, cols, summary, cfg)
    print_summary(summary)
    bag = ", timeseries/ (MCAP)" if cfg.format == "mcap" else ""
    print(f"wrote {out}/timeseries.csv{bag}, summary.json, config.toml, track.png")
    return 0


def write_outputs(out: Path, cols: dict, summary: dict, cfg: TrackConfig | None = None) -> None:
    atomic_write_csv(out / "timeseries.csv", cols)
    if cfg is not None and cfg.format == "mcap":
        # on a log's reference the bag keeps the recording's time base (its clock at the log's first row)
        on_log = cfg.reference.lower() in ("dagon", "log")
        t0 = log_time_base(cfg.data, int(summary.get("reference_start_row", 0))) if on_log and cfg.data else 0.0
        write_bag(bag_path(out / "timeseries.csv"), cols, track_topics(cols), t0=t0)
    if cfg is not None:
        atomic_write_text(out / "config.toml", to_toml(cfg, "auv track settings (auv track --config config.toml)"))
    from .track_plots import track_figure

    track_figure(cols, out / "track.png", summary)
    atomic_write_json(out / "summary.json", summary)  # last: its presence marks the run done


def vehicle(config: dict) -> str:
    """The simulated vehicle a run's config names: the vehicle (the calibrated Dagon by default), or a
    shipped variant of it or a file (--params)."""
    v = str(config.get("vehicle") or "dagon")
    name = "the calibrated Dagon" if v.lower() == "dagon" else (Path(v).stem if v.endswith(".toml") else v)
    p = config.get("params")
    return name if p is None else f"{Path(p).stem if p.endswith('.toml') else p} (--params) of {name}"


def print_summary(s: dict) -> None:
    c = s["config"]
    from mpc.base import CONTROLLERS

    learned = CONTROLLERS.get(c["controller"]).model == "learned"
    lrn = c["learner"]
    print(
        f"\n{c['controller']} on {vehicle(c)}, scenario {c['scenario']}, reference {c['reference']}, "
        f"{c['duration']:g} s, seed {c['seed']}"
        + (f", prior {c['prior']}, strategy {lrn['strategy']} ({lrn['uq']}, {lrn['engine']} engine)" if learned else "")
    )
    rows = [
        ("RMSE u [m/s]", s["rmse_u"]),
        ("RMSE v [m/s]", s["rmse_v"]),
        ("RMSE r [rad/s]", s["rmse_r"]),
        ("RMSE total", s["rmse_total"]),
        ("effort", s["effort"]),
        ("solve ms (median)", s["solve_ms_median"]),
        ("solve ms (p95)", s["solve_ms_p95"]),
        ("real-time factor", s["realtime_factor"]),
        ("dataset use", s["dataset_use"]),
        ("retrains", s["retrains"]),
        ("limit violations", s["violations"]),
        ("fallbacks", s["fallbacks"]),
        (f"estimate RMSE ({c['estimator']})", s["estimate_rmse_total"]),
        ("estimate ms (median)", s["estimate_ms_median"]),
    ]
    if s.get("prior_weight_mean") is not None:  # the evidence-weighted model (--prior auto)
        rows.append(("prior weight u, v, r (mean)", ", ".join(f"{s[f'prior_weight_{a}_mean']:.2f}" for a in "uvr")))
        rows.append(("prior weight u, v, r (final)", ", ".join(f"{s[f'prior_weight_{a}_final']:.2f}" for a in "uvr")))
    if s.get("health_final") is not None:  # the thrusters' healths (docs/health.md)
        rows.append(("thruster health (final)", ", ".join(f"{h:.2f}" for h in s["health_final"])))
        if s.get("health_detect_s") is not None:
            rows.append(
                (
                    "fault seen by the health after [s]",
                    ", ".join("-" if d is None else f"{d:.1f}" for d in s["health_detect_s"]),
                )
            )
    if "after_fault_rmse_total" in s:
        rows.append((f"RMSE total, 60 s after t={s['fault_time']:g}", s["after_fault_rmse_total"]))

    def txt(v) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4f}" if abs(v) < 10 else f"{v:.2f}"
        return str(v)

    print(render_table(None, [[name, txt(v)] for name, v in rows], style="plain", indent=2))
    print(f"  (RMSE after the first {c['warmup']:g} s)")
