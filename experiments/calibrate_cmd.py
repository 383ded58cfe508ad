"""``auv calibrate``: fit the plant to a log and check it on held-out data.

Writes the parameter file, ``calibration.json`` beside it (onestep_r2 and freerun_r2 per axis, the
free-run RMSE, each segment's figures) and ``calibration.png`` (recorded vs simulated velocities).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynamics.data import SPLITS, estimate_sampling_period, load_dagon, make_split
from dynamics.io import atomic_write_json
from dynamics.metrics import r2_per_output
from dynamics.plant import calibration as cal

from .cli import CLIError, check_out_dir, check_out_file, command_settings
from .config import add_options, check_fields, ge, gt, opt

AXES = ("u", "v", "r")


@dataclass(frozen=True)
class CalibrateConfig:
    """The settings of ``auv calibrate``."""

    data: str | None = opt(None, "Dagon-format CSV (default: $AUV_DAGON_CSV)", metavar="CSV")
    out: str = opt("params.toml", "parameter file to write", run=False)
    report: str | None = opt(
        None, "folder for calibration.json and calibration.png (default: beside --out)", metavar="DIR", run=False
    )
    split: str = opt("subsampled_sequential", "fit on its train rows, report on its test rows", choices=SPLITS.names)
    segment: int = opt(2000, "rows per free-run segment", check=ge(10))
    surge_mass: float = opt(cal.SURGE_MASS, "m11 [kg], fixes the force scale", check=gt(0))
    bias: bool = opt(False, "also fit a constant force (default: none)")
    no_lift: bool = opt(False, "leave out the lift / cross-flow term")
    max_nfev: int = opt(200, "least-squares function evaluations", check=ge(1))

    def __post_init__(self) -> None:
        check_fields(self)


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="fit the physics plant to a log (constrained least squares)")
    add_options(p, CalibrateConfig)
    p.set_defaults(run=run)


def segments(rows: np.ndarray, length: int) -> list[tuple[int, int]]:
    """Contiguous windows [start, start + length) inside the sorted row indices ``rows``."""
    out = []
    runs = np.split(rows, np.where(np.diff(rows) != 1)[0] + 1)
    for r in runs:
        for s in range(0, len(r) - length + 1, length):
            out.append((int(r[s]), int(r[s] + length)))
    return out


def run(args) -> int:
    args = command_settings(CalibrateConfig, args)
    out = check_out_file(Path(args.out))
    report_dir = check_out_dir(Path(args.report) if args.report else out.parent, "--report")
    data = load_dagon(args.data)
    X, Y = data.X, data.Y
    split = make_split(args.split, len(X))
    dt = estimate_sampling_period(data).dt
    lim = np.stack([X[:, 3:].min(0), X[:, 3:].max(0)], 1)
    lim[:, 0] = np.minimum(lim[:, 0], -1e-3)
    lim[:, 1] = np.maximum(lim[:, 1], 1e-3)
    t0 = time.perf_counter()
    print(f"fitting {len(split.train)} train rows of {data.source} (dt = {dt:.3f} s) ...", file=sys.stderr)
    f = cal.fit(
        X[split.train],
        Y[split.train],
        m11=args.surge_mass,
        dt=round(dt, 4),
        n_limits=lim,
        max_nfev=args.max_nfev,
        lift=not args.no_lift,
        bias=args.bias,
    )
    fit_s = time.perf_counter() - t0
    params = f.params
    onestep = cal.onestep_r2(params, X[split.test], Y[split.test])
    onestep_train = cal.onestep_r2(params, X[split.train], Y[split.train])

    # the subsampled split interleaves its held-out rows, so its free runs cover the whole log
    held = np.concatenate([split.val, split.test]) if args.split == "sequential" else np.arange(len(X))
    segs = segments(np.sort(held), args.segment)
    if not segs:
        raise CLIError(f"--segment {args.segment}: no held-out stretch that long")
    seg_out = []
    sims = []
    batch = cal.free_run(params, X[[s for s, _ in segs], :3], np.stack([X[s:e, 3:] for s, e in segs], 1))
    for i, (s, e) in enumerate(segs):
        sim = batch[:, i]
        sims.append((s, e, sim))
        ok = bool(np.all(np.isfinite(sim)))
        r2 = r2_per_output(np.nan_to_num(sim, nan=1e3), X[s:e, :3]) if ok else np.full(3, -np.inf)
        rmse = np.sqrt(np.nanmean((sim - X[s:e, :3]) ** 2, axis=0))
        seg_out.append(
            {
                "start": s,
                "end": e,
                "bounded": ok,
                "r2": dict(zip(AXES, r2.tolist())),
                "rmse": dict(zip(AXES, rmse.tolist())),
            }
        )
    whole = cal.free_run(params, X[0, :3], X[:, 3:])
    bounded = bool(np.all(np.isfinite(whole)) and np.all(np.abs(whole).max(0) < 5 * np.abs(X[:, :3]).max(0)))
    worst = {a: min(s["r2"][a] for s in seg_out) for a in AXES}  # type: ignore[index]
    mean_rmse = {a: float(np.mean([s["rmse"][a] for s in seg_out])) for a in AXES}  # type: ignore[index]
    report = {
        "data": data.source,
        "split": args.split,
        "fit_rows": int(len(split.train)),
        "onestep_r2": dict(zip(AXES, onestep.tolist())),
        "onestep_r2_train": dict(zip(AXES, onestep_train.tolist())),
        "freerun_r2": worst,
        "freerun_rmse": mean_rmse,
        "freerun_note": "worst segment per axis; segments cover the held-out rows"
        + (" (the subsampled split interleaves them, so the whole log)" if args.split != "sequential" else ""),
        "freerun_segments": seg_out,
        "freerun_whole_log": {
            "bounded": bounded,
            "r2": dict(zip(AXES, r2_per_output(np.nan_to_num(whole, nan=1e3), X[:, :3]).tolist())),
        },
        "fit_seconds": fit_s,
        "nfev": f.nfev,
        "dt": params.dt,
        "options": {"surge_mass": args.surge_mass, "bias": args.bias, "lift": not args.no_lift},
    }
    cmd = "auv calibrate " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["calibrate"] else "auv calibrate"
    header = (
        f"Dagon plant calibrated by `{cmd}` on {Path(data.source).name} ({args.split} train split).\n"
        "Thruster lag tau is not identifiable from the log (it records actual speeds): assumed."
    )
    params.save(out, header)
    atomic_write_json(report_dir / "calibration.json", report)
    plot(X, sims, report_dir / "calibration.png", dt)
    print_report(report, out, report_dir)
    return 0


def print_report(rep: dict, out: Path, report_dir: Path) -> None:
    print(
        f"\ncalibration of {Path(rep['data']).name} on the {rep['split']} split "
        f"({rep['fit_rows']} rows, {rep['fit_seconds']:.0f} s)"
    )
    print(f"{'':28s}{'u':>8s}{'v':>8s}{'r':>8s}")
    for label, key in (
        ("one-step R2 (held out)", "onestep_r2"),
        ("one-step R2 (train)", "onestep_r2_train"),
        ("free-run R2 (worst segment)", "freerun_r2"),
        ("free-run RMSE (mean)", "freerun_rmse"),
    ):
        print(f"{label:28s}" + "".join(f"{rep[key][a]:8.3f}" for a in AXES))
    w = rep["freerun_whole_log"]
    print(
        f"{'free-run, whole log':28s}"
        + "".join(f"{w['r2'][a]:8.3f}" for a in AXES)
        + ("  bounded" if w["bounded"] else "  UNBOUNDED")
    )
    print(f"wrote {out}, {report_dir / 'calibration.json'}, {report_dir / 'calibration.png'}")


def plot(X: np.ndarray, sims: list, path: Path, dt: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dynamics.io import atomic_write_bytes

    s, e, sim = sims[0]
    t = dt * np.arange(e - s)
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for j, (ax, name, unit) in enumerate(zip(axes, AXES, ("m/s", "m/s", "rad/s"))):
        ax.plot(t, X[s:e, j], lw=1, label="recorded")
        ax.plot(t, sim[:, j], lw=1, label="simulated (free run)")
        ax.set_ylabel(f"{name} [{unit}]")
    axes[0].legend(loc="upper right")
    axes[0].set_title(f"free run from the recorded state and thruster speeds, rows {s}-{e}")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
