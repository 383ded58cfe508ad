"""``auv track``: MPC tracking of u, v, r on the simulated Dagon while the model is learned online.

Writes DIR/timeseries.csv, DIR/summary.json and DIR/track.png; prints a summary table.
"""

from __future__ import annotations

import sys
from pathlib import Path


from dynamics import scenarios
from dynamics.buffers import STRATEGIES
from dynamics.models import MODELS
from estimation.estimators import ESTIMATORS

from .cli import error_scale, require, require_nonnegative
from .closed_loop import CONTROLLER_NAMES, TrackConfig, run_track
from .io import atomic_write_csv, atomic_write_json

DEFAULT_STRATEGY = "reservoir"  # the lowest cumulative MSE of the replay (README results)


def add_parser(sub) -> None:
    from mpc.references import REFERENCES

    p = sub.add_parser("track", help="MPC tracking of u, v, r with the online-learned model")
    p.add_argument("--controller", default="mppi", choices=list(CONTROLLER_NAMES))
    p.add_argument("--strategy", default=DEFAULT_STRATEGY, help=f"buffer strategy ({', '.join(STRATEGIES.names())})")
    p.add_argument("--uq", default="ensemble", choices=list(MODELS.names()))
    p.add_argument("--scenario", default="nominal", help=f"preset ({', '.join(scenarios.preset_names())}), TOML file, or a+b")
    p.add_argument("--params", default=None, help="plant parameter file (default: the calibrated Dagon set)")
    p.add_argument("--reference", default="survey", help=f"{'|'.join(REFERENCES.names())} or a CSV with u,v,r")
    p.add_argument("--duration", type=float, default=300.0, help="simulated seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/track")
    p.add_argument("--horizon", type=int, default=20, help="MPC horizon H (steps)")
    p.add_argument("--samples", type=int, default=1024, help="MPPI/CEM samples K")
    p.add_argument("--beta", type=float, default=1.0, help="weight of the predicted uncertainty in the cost")
    p.add_argument("--rate-weight", type=float, default=None,
                   help="weight of the command's rate of change (default: linear 50, mppi/cem 0.5)")
    p.add_argument("--error-scale", default=None, metavar="U,V,R",
                   help="error scales of u, v, r in the tracking cost, weight 1/scale^2 (default: linear "
                        "0.02,0.02,0.02, mppi/cem 0.02,0.02,0.05)")
    p.add_argument("--propagation", default="all", choices=["all", "ts1"], help="every member per sample, or one (TS1)")
    p.add_argument("--prior", default="none", choices=["none", "dagon"],
                   help="none: random weights and an excitation phase; dagon: pretrained on the real log")
    p.add_argument("--data", default=None, help="the real log for --prior dagon (default: $AUV_DAGON_CSV)")
    p.add_argument("--buffer", type=int, default=100)
    p.add_argument("--max-epochs", type=int, default=20, help="cap on epochs per retrain (real-time budget)")
    p.add_argument("--anchor", type=float, default=0.0,
                   help="pull of each online fit's weight matrices back toward the first model's (L2-SP, biases free; 0: none)")
    p.add_argument("--warmup", type=float, default=60.0, help="seconds left out of the RMSE")
    p.add_argument("--excitation", type=float, default=0.0,
                   help="seconds of open-loop random thruster levels first (always until the first fit with --prior none)")
    p.add_argument("--estimator", default="ukf-learned-q",
                   help=f"state the controller acts on ({', '.join(ESTIMATORS.names())})")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=run)


def config_from_args(args) -> TrackConfig:
    require(args.duration > 0, f"--duration must be > 0 (got {args.duration})")
    require(args.horizon >= 1, f"--horizon must be >= 1 (got {args.horizon})")
    require(args.samples >= 2, f"--samples must be >= 2 (got {args.samples})")
    require(args.buffer >= 2, f"--buffer must be >= 2 (got {args.buffer})")
    require(args.beta >= 0, f"--beta must be >= 0 (got {args.beta})")
    require_nonnegative("--rate-weight", args.rate_weight)
    require(args.max_epochs >= 1, f"--max-epochs must be >= 1 (got {args.max_epochs})")
    require_nonnegative("--anchor", args.anchor)
    require(0 <= args.warmup < args.duration, f"--warmup must be in [0, --duration) (got {args.warmup})")
    require(0 <= args.excitation < args.duration, f"--excitation must be in [0, --duration) (got {args.excitation})")
    STRATEGIES.get(args.strategy)
    ESTIMATORS.get(args.estimator.lower())
    require(not STRATEGIES.get(args.strategy).offline, "--strategy offline has no online loop; pick an online strategy")
    scen = scenarios.load(args.scenario)
    scen.validate(args.duration)
    if args.prior == "dagon":
        from dynamics.data import resolve_path

        args.data = str(resolve_path(args.data))
    return TrackConfig(controller=args.controller, strategy=args.strategy.lower(), uq=args.uq, scenario=args.scenario,
                       params=args.params, reference=args.reference, duration=args.duration, seed=args.seed,
                       horizon=args.horizon, samples=args.samples, beta=args.beta, rate_weight=args.rate_weight, propagation=args.propagation,
                       prior=args.prior, data=args.data, buffer=args.buffer, max_epochs=args.max_epochs,
                       warmup=args.warmup, estimator=args.estimator.lower(),
                       excitation=args.excitation, anchor=args.anchor,
                       error_scale=error_scale("--error-scale", args.error_scale))


def run(args) -> int:
    import torch

    torch.set_num_threads(1)
    cfg = config_from_args(args)
    from mpc.references import make_reference

    make_reference(cfg.reference, 1.0)  # refuse a bad reference before the run starts
    out = Path(args.out)
    bar = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if args.no_progress:
            return
        if bar is None:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, desc=f"track {cfg.controller}", unit="step", file=sys.stderr)
        bar.n = done
        if done % 20 == 0 or done == total:
            bar.refresh()

    cols, summary = run_track(cfg, progress)
    if bar is not None:
        bar.close()
    write_outputs(out, cols, summary)
    print_summary(summary)
    print(f"wrote {out}/timeseries.csv, summary.json, track.png")
    return 0


def write_outputs(out: Path, cols: dict, summary: dict) -> None:
    atomic_write_csv(out / "timeseries.csv", cols)
    atomic_write_json(out / "summary.json", summary)
    from .track_plots import track_figure

    track_figure(cols, out / "track.png", summary)


def print_summary(s: dict) -> None:
    c = s["config"]
    print(f"\n{c['controller']} on {c['scenario']}, reference {c['reference']}, {c['duration']:g} s, seed {c['seed']}"
          + (f", strategy {c['strategy']} ({c['uq']})" if c["controller"] in ("mppi", "cem", "linear") else ""))
    rows = [("RMSE u [m/s]", s["rmse_u"]), ("RMSE v [m/s]", s["rmse_v"]), ("RMSE r [rad/s]", s["rmse_r"]),
            ("RMSE total", s["rmse_total"]), ("effort", s["effort"]), ("solve ms (median)", s["solve_ms_median"]),
            ("solve ms (p95)", s["solve_ms_p95"]), ("real-time factor", s["realtime_factor"]),
            ("dataset use", s["dataset_use"]), ("retrains", s["retrains"]), ("limit violations", s["violations"]),
            ("fallbacks", s["fallbacks"]), (f"estimate RMSE ({c['estimator']})", s["estimate_rmse_total"]),
            ("estimate ms (median)", s["estimate_ms_median"])]
    if "after_fault_rmse_total" in s:
        rows.append((f"RMSE total, 60 s after t={s['fault_time']:g}", s["after_fault_rmse_total"]))
    w = max(len(r[0]) for r in rows)
    for name, v in rows:
        txt = "-" if v is None else (f"{v:.4f}" if isinstance(v, float) and abs(v) < 10 else f"{v:.4g}" if isinstance(v, float) else str(v))
        print(f"  {name:<{w}}  {txt}")
    print(f"  (RMSE after the first {c['warmup']:g} s)")


