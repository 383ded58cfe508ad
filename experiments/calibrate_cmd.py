"""``auv calibrate``: fit the plant to a log and check it on held-out data.

Any vehicle: ``--vehicle FILE`` gives the number of thrusters N (checked against the log's th1..thN),
the surge mass m11 that fixes the force scale (its M[0][0], unless ``--surge-mass``), the thrusters'
limits, lag and rate limit and, with ``--start vehicle``, the starting values; the default is the
calibrated Dagon file, which reproduces Dagon's calibration. A log written by ``auv ingest`` has a
``segment`` column: free runs stay inside a segment.

What the log's thruster columns hold (``dynamics.data.thruster_kind``: its ``# thrusters:`` preamble
line, speeds without one): actual speeds are fitted as recorded (the lag cannot be identified from
them: the file keeps the vehicle's); commands pass through the thrusters' lag and rate limit first
(``--lag fit``, the default there: one tau and rate limit searched on the log; ``--lag file``: the
vehicle file's), in the fit and in the free runs. The written file keeps the vehicle's name (with
" (calibrated on LOG)"), its thrusters' names, and their positions where the fit agrees with them.

Writes the parameter file, ``calibration.json`` beside it (onestep_r2 and freerun_r2 per axis, the
free-run RMSE, each segment's figures) and ``calibration.png`` (recorded vs simulated velocities).
"""

from __future__ import annotations

import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynamics.data import (
    SPLITS,
    DataError,
    estimate_sampling_period,
    load_csv,
    load_dagon,
    make_split,
    sequential,
    thruster_kind,
)
from dynamics.io import atomic_write_json
from dynamics.metrics import r2_per_output
from dynamics.plant import calibration as cal
from dynamics.plant.params import load_vehicle

from .cli import CLIError, check_out_dir, check_out_file, command_settings
from .config import ConfigError, add_options, check_fields, ge, gt, opt, within

AXES = ("u", "v", "r")


@dataclass(frozen=True)
class CalibrateConfig:
    """The settings of ``auv calibrate``."""

    data: str | None = opt(
        None, "a log in this project's layout (from auv ingest or simulate; default: $AUV_DAGON_CSV)", metavar="CSV"
    )
    vehicle: str | None = opt(
        None,
        "the vehicle (a shipped one's name or a vehicle file): N thrusters, m11, thruster limits and lag, the "
        "start with --start vehicle (default: the calibrated Dagon set)",
        metavar="FILE|NAME",
    )
    start: str = opt(
        "data",
        "where the fit starts: data (the linear equation-error fit) or vehicle (the file's values)",
        choices=("data", "vehicle"),
    )
    out: str = opt("params.toml", "parameter file to write", run=False)
    report: str | None = opt(
        None, "folder for calibration.json and calibration.png (default: beside --out)", metavar="DIR", run=False
    )
    split: str = opt("subsampled_sequential", "fit on its train rows, report on its test rows", choices=SPLITS.names)
    train_fraction: float | None = opt(
        None,
        "sequential only: the share of the log's first rows it fits on (default 0.6; the next 20% are left out, "
        "the rest reported on)",
        check=within(0.05, 0.95),
    )
    segment: int | None = opt(
        None,
        "rows per free-run segment (default: 2000, or the longest held-out stretch of a shorter log, said in one line)",
        check=ge(10),
    )
    surge_mass: float | None = opt(
        None, "m11 [kg], fixes the force scale (default: the vehicle file's M[0][0], Dagon's 82.5)", check=gt(0)
    )
    bias: bool = opt(False, "also fit a constant force (default: none)")
    no_lift: bool = opt(False, "leave out the lift / cross-flow term")
    max_nfev: int = opt(200, "least-squares function evaluations", check=ge(1))
    lag: str = opt(
        "auto",
        "where the thrusters' lag tau and rate limit come from on a log of commands ('# thrusters: commands'): "
        "fit (one shared tau and rate limit searched on the log), file (the vehicle file's); auto: fit on "
        "commands, file on speeds (a log of actual speeds cannot show a lag: fit is refused there)",
        choices=("auto", "file", "fit"),
    )

    def __post_init__(self) -> None:
        check_fields(self)
        if self.train_fraction is not None and self.split != "sequential":
            raise ConfigError("train_fraction", f"only with --split sequential (got --split {self.split})")


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="fit the physics plant to a log (constrained least squares)")
    add_options(p, CalibrateConfig)
    p.set_defaults(run=run)


DEFAULT_SEGMENT = 2000  # rows per free run unless --segment says (a shorter log: its longest held-out stretch)


def longest_stretch(rows: np.ndarray, log_segment: np.ndarray | None = None) -> int:
    """The length of the longest run of consecutive rows in the sorted ``rows`` inside one log segment."""
    if not len(rows):
        return 0
    breaks = np.diff(rows) != 1
    if log_segment is not None:
        breaks |= np.diff(log_segment[rows]) != 0
    return max(len(r) for r in np.split(rows, np.where(breaks)[0] + 1))


def segments(rows: np.ndarray, length: int, log_segment: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Contiguous windows [start, start + length) inside the sorted row indices ``rows``, none across a
    change of ``log_segment`` (an ingested log's gaps)."""
    out = []
    breaks = np.diff(rows) != 1
    if log_segment is not None:
        breaks |= np.diff(log_segment[rows]) != 0
    runs = np.split(rows, np.where(breaks)[0] + 1)
    for r in runs:
        for s in range(0, len(r) - length + 1, length):
            out.append((int(r[s]), int(r[s] + length)))
    return out


def optional_columns(path: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The log's ``segment`` and ``t`` columns, each None where the log has none."""
    out: list[np.ndarray | None] = []
    for name in ("segment", "t"):
        try:
            out.append(load_csv(path, (name,))[name])
        except DataError:
            out.append(None)
    return out[0], out[1]


def longest_segment(log_segment: np.ndarray | None, n: int) -> tuple[int, int]:
    """Rows [a, b) of the log's longest segment (the whole log when it has none)."""
    if log_segment is None:
        return 0, n
    edges = np.concatenate([[0], np.nonzero(np.diff(log_segment))[0] + 1, [n]])
    i = int(np.argmax(np.diff(edges)))
    return int(edges[i]), int(edges[i + 1])


def period(t: np.ndarray, log_segment: np.ndarray | None) -> float:
    """The median step of the time column inside the segments."""
    d = np.diff(t)
    if log_segment is not None:
        d = d[np.diff(log_segment) == 0]
    return float(np.median(d))


def run(args) -> int:
    args = command_settings(CalibrateConfig, args)
    out = check_out_file(Path(args.out))
    report_dir = check_out_dir(Path(args.report) if args.report else out.parent, "--report")
    vehicle = load_vehicle(args.vehicle)
    data = load_dagon(args.data, n_thrusters=vehicle.n_thrusters)
    kind = thruster_kind(data.source)
    if kind == "speeds" and args.lag == "fit":
        raise CLIError(
            f"--lag fit: {data.source} records actual thruster speeds (no '# thrusters: commands' line): "
            "a lag cannot be fitted on it"
        )
    lag_mode = ("fit" if kind == "commands" else "file") if args.lag == "auto" else args.lag
    X, Y = data.X, data.Y
    if args.train_fraction is not None:
        f = args.train_fraction
        split = sequential(len(X), (f, min(0.2, (1 - f) / 2)))
    else:
        split = make_split(args.split, len(X))
    log_segment, t = optional_columns(data.source)
    dt = period(t, log_segment) if t is not None else estimate_sampling_period(data).dt
    lim = np.stack([vehicle.n_min, vehicle.n_max], 1)
    m11 = float(vehicle.M[0, 0]) if args.surge_mass is None else args.surge_mass
    theta0 = cal.theta_from_params(vehicle) if args.start == "vehicle" else None
    dt = round(dt, 4)
    t0 = time.perf_counter()
    template, window, sub, lag = vehicle, None, None, lag_info(kind, lag_mode, vehicle)
    if kind == "commands":  # the speeds the thrust map sees: each command through the thrusters' lag
        starts = segment_starts(log_segment)
        if lag_mode == "fit":
            print(f"fitting the thrusters' lag on {data.source} ...", file=sys.stderr)
            lf = cal.fit_lag(vehicle, X[:, 3:], X[:, :3], Y[split.train], split.train, dt, m11=m11, starts=starts)
            template = cal.with_lag(vehicle, lf.tau, lf.rate_limit)
            lag = lag_info(kind, lag_mode, template, lf)
        sub = cal.lagged_speeds(template, X[:, 3:], dt, starts=starts)
        window = cal.make_window(X[:, :3], sub, starts)
        X = np.concatenate([X[:, :3], cal.row_speeds(sub, starts)], 1)
    print(f"fitting {len(split.train)} train rows of {data.source} (dt = {dt:.3f} s) ...", file=sys.stderr)
    f = cal.fit(
        X[split.train],
        Y[split.train],
        m11=m11,
        dt=dt,
        n_limits=lim,
        max_nfev=args.max_nfev,
        lift=not args.no_lift,
        bias=args.bias,
        theta0=theta0,
        template=template,
        window=None if window is None else window.take(split.train),
    )
    fit_s = time.perf_counter() - t0
    params = f.params
    # keep the vehicle's name (a calibrated file's earlier suffix replaced) and say where the numbers come from
    base = re.sub(r" \(calibrated on [^)]*\)$", "", vehicle.name) or Path(vehicle.source).stem
    params = params.with_(
        name=f"{base} (calibrated on {Path(data.source).name})",
        reference=f"auv calibrate on {Path(data.source).name}, from {Path(vehicle.source).name}"
        + (f" ({vehicle.reference})" if vehicle.reference else ""),
    )

    def onestep_r2(rows: np.ndarray) -> np.ndarray:
        if window is None:
            return cal.onestep_r2(params, X[rows], Y[rows])
        return r2_per_output(cal.accel_window(params, X[rows, :3], window.take(rows)), Y[rows])

    onestep = onestep_r2(split.test)
    onestep_train = onestep_r2(split.train)

    def run_free(starts_: list[int], ends_: list[int]) -> np.ndarray:
        """Free runs [T, S, 3] from the recorded state at each start under the recorded speeds, or the
        commands through the fitted thrusters' lag (the speeds from the whole log's pass)."""
        nu0 = X[starts_, :3]
        if sub is None:
            return cal.free_run(params, nu0, np.stack([X[s:e, 3:] for s, e in zip(starts_, ends_)], 1))
        return cal.free_run(params, nu0, np.stack([sub[s:e] for s, e in zip(starts_, ends_)], 1), substeps=True)

    # the subsampled split interleaves its held-out rows, so its free runs cover the whole log
    held = np.concatenate([split.val, split.test]) if args.split == "sequential" else np.arange(len(X))
    length = DEFAULT_SEGMENT if args.segment is None else args.segment
    segs = segments(np.sort(held), length, log_segment)
    if not segs and args.segment is None:  # a short log: its longest held-out stretch, said
        length = longest_stretch(np.sort(held), log_segment)
        segs = segments(np.sort(held), length, log_segment) if length >= 10 else []
        if segs:
            print(f"free runs of {length} rows: the log has no held-out stretch of {DEFAULT_SEGMENT} (--segment)")
    if not segs:
        raise CLIError(f"--segment {length}: no held-out stretch that long")
    seg_out = []
    sims = []
    batch = run_free([s for s, _ in segs], [e for _, e in segs])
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
    a, b = longest_segment(log_segment, len(X))  # the whole log, where it has no gaps
    Xw = X[a:b]
    whole = run_free([a], [b])[:, 0]
    bounded = bool(np.all(np.isfinite(whole)) and np.all(np.abs(whole).max(0) < 5 * np.abs(Xw[:, :3]).max(0)))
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
            "rows": [a, b],
            "longest_segment": b - a < len(X),
            "r2": dict(zip(AXES, r2_per_output(np.nan_to_num(whole, nan=1e3), Xw[:, :3]).tolist())),
        },
        "fit_seconds": fit_s,
        "nfev": f.nfev,
        "dt": params.dt,
        "thrusters": kind,
        "lag": lag,
        "accel_per_command": {
            "note": "column j: thruster j's acceleration per unit command, M^-1 b_j (g(n_max) - g(n_min)) / "
            "(n_max - n_min), rows u, v, r",
            "value": cal.accel_per_command(params).tolist(),
        },
        "options": {
            "vehicle": vehicle.source,
            "start": args.start,
            "surge_mass": m11,
            "bias": args.bias,
            "lift": not args.no_lift,
            "lag": args.lag,
        },
    }
    cmd = "auv calibrate " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["calibrate"] else "auv calibrate"
    name = "Dagon plant" if args.vehicle is None else f"Plant of {Path(args.vehicle).name}"
    header = (
        f"{name} calibrated by `{cmd}` on {Path(data.source).name} ({args.split} train split).\n"
        + lag["text"]
        + "".join(f"\n{line}" for line in position_notes(vehicle, params))
    )
    params.save(out, header)
    atomic_write_json(report_dir / "calibration.json", report)
    plot(X, sims, report_dir / "calibration.png", dt, kind)
    print_report(report, out, report_dir)
    return 0


def segment_starts(log_segment: np.ndarray | None) -> np.ndarray | None:
    """The first row of each of an ingested log's segments after the first (None: no segments)."""
    return None if log_segment is None else np.nonzero(np.diff(log_segment))[0] + 1


def lag_info(kind: str, mode: str, v, lf: cal.LagFit | None = None) -> dict:
    """What the log records and where the thrusters' tau and rate limit come from, for the report
    (``text``: the line for the written file and the printout)."""
    taus = [t.tau for t in v.thrusters]
    rates = [t.rate_limit for t in v.thrusters]

    def fmt(vals, unit):
        vals = ["none" if x is None else f"{x:.3g}{unit}" for x in vals]
        return vals[0] if len(set(vals)) == 1 else "[" + ", ".join(vals) + "]"

    where = Path(v.source).name or "the vehicle file"
    if kind == "speeds":
        text = (
            "The log records actual thruster speeds: the thrust map sees them as recorded; tau and "
            f"rate_limit cannot be identified from it and are kept from {where} (tau {fmt(taus, ' s')}, "
            f"rate limit {fmt(rates, '/s')})."
        )
        source = "file (not applied: the log records actual speeds)"
    elif lf is None:
        text = (
            "The log records thruster commands: each passes through its thruster's lag tau "
            f"{fmt(taus, ' s')} and rate limit {fmt(rates, '/s')} (from {where}) to the speed the thrust map sees."
        )
        source = "file"
    else:
        text = (
            f"The log records thruster commands: each passes through a lag tau {lf.tau:.3g} s and rate limit "
            f"{fmt([lf.rate_limit], '/s')} (one for every thruster, fitted on the log: equation-error RMS "
            f"{lf.score_lag_free:.3f} taking the commands as speeds, {lf.score_no_rate:.3f} with the best lag "
            f"and no rate limit, {lf.score:.3f} at the fit) to the speed the thrust map sees."
        )
        source = "fit"
    out: dict = {"source": source, "tau": taus, "rate_limit": rates, "text": text}
    if lf is not None:
        out["search"] = {
            "score": lf.score,
            "score_no_rate": lf.score_no_rate,
            "score_lag_free": lf.score_lag_free,
            "rate_gain": lf.rate_gain,
            "rate_min_gain": cal.RATE_MIN_GAIN,
            "evaluated": lf.evaluated,
        }
    return out


def position_notes(vehicle, params) -> list[str]:
    """A line for each thruster whose file position was dropped (its fitted line of action is off it)."""
    out = []
    for j, (a, b) in enumerate(zip(vehicle.thrusters, params.thrusters)):
        if a.position is not None and b.position is None:
            d = cal.position_offset(a.position, b.alpha, b.arm)
            label = f" ({a.name})" if a.name else ""
            out.append(
                f"Thruster {j + 1}{label}: arm written, not position: the fitted line of action passes "
                f"{abs(d):.3f} m from the file's position {list(a.position)} (a position is kept within "
                f"{cal.POSITION_TOL} m or 10% of its distance from the origin)."
            )
    return out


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
    label = "free-run, longest segment" if w.get("longest_segment") else "free-run, whole log"
    print(
        f"{label:28s}" + "".join(f"{w['r2'][a]:8.3f}" for a in AXES) + ("  bounded" if w["bounded"] else "  UNBOUNDED")
    )
    print(rep["lag"]["text"])
    print(f"wrote {out}, {report_dir / 'calibration.json'}, {report_dir / 'calibration.png'}")


def plot(X: np.ndarray, sims: list, path: Path, dt: float, kind: str = "speeds") -> None:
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
    drive = "thruster speeds" if kind == "speeds" else "thruster commands through the lag"
    axes[0].set_title(f"free run from the recorded state and {drive}, rows {s}-{e}")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
