"""``auv ingest LOG --map map.toml --out log.csv``: a ROS 1 / ROS 2 bag, or a CSV with other column
names, as a log in this project's layout (``t, segment, u, v, r, th1..thN, udot, vdot, rdot``), which
every command that reads a log reads, with a preamble saying what its thruster columns hold and its
clock at t = 0. The steps are in ``dynamics/ingest.py``; the map format (the DVL's mount from the map or
the bag's /tf_static, and its checks) and the differentiator's check on the Dagon log in docs/ingest.md.
``auv ingest --list BAG`` prints a bag's topics, types, message counts and rates (no map needed).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from dynamics import ingest
from dynamics.plant.params import load_vehicle

from .cli import CLIError, check_out_file, command_settings
from .config import ConfigError, add_options, check_fields, gt, opt, within


@dataclass(frozen=True)
class IngestConfig:
    """The settings of ``auv ingest``."""

    log: str | None = opt(
        None, "the log: a ROS 2 bag (folder, .mcap, .db3), a ROS 1 .bag, or a CSV", metavar="LOG", cli=False
    )
    map: str | None = opt(
        None, "the map (TOML): topic and field, or column, of u, v, r and each thruster", metavar="FILE"
    )
    vehicle: str | None = opt(
        None,
        "the vehicle (a shipped one's name or a vehicle file): its N thrusters, limits and period dt (default: Dagon)",
        metavar="FILE|NAME",
    )
    dt: float | None = opt(None, "resampling period [s] (default: the vehicle file's dt)", check=gt(0))
    time: str = opt(
        "header",
        "message times: header (the header stamp where the message has one, else the receive time) or receive",
        choices=ingest.TIME_SOURCES,
    )
    window: int = opt(ingest.DEFAULT_WINDOW, "Savitzky-Golay window [rows], odd", check=within(3, 1001, integer=True))
    order: int = opt(ingest.DEFAULT_ORDER, "Savitzky-Golay polynomial order", check=within(1, 6, integer=True))
    gap: float = opt(
        ingest.DEFAULT_GAP, "a state stream silent for more than this many median periods is a gap", check=gt(1)
    )
    out: str = opt("log.csv", "the log file to write", run=False)
    list: bool = opt(False, "print the bag's topics, types, message counts and rates, and exit (needs no map)")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.window % 2 == 0:
            raise ConfigError("window", f"must be odd (got {self.window})")
        if self.window <= self.order:
            raise ConfigError("window", f"must be larger than --order {self.order} (got {self.window})")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "ingest",
        help="a ROS bag (MCAP, sqlite3, ROS 1) or a CSV as a log in this project's layout",
        description="Read a bag or a CSV through a map, resample it onto the vehicle's period and derive "
        "the accelerations (Savitzky-Golay). See docs/ingest.md.",
    )
    p.add_argument(
        "log",
        nargs="?",
        default=argparse.SUPPRESS,
        metavar="LOG",
        help="a ROS 2 bag (folder, .mcap, .db3), a ROS 1 .bag, or a CSV",
    )
    add_options(p, IngestConfig)
    p.set_defaults(run=run)


def list_topics(log: str) -> int:
    """``auv ingest --list BAG``: one line per topic (type, message count, rate from receive times)."""
    rows = ingest.list_bag(log)
    width = max([len(r[0]) for r in rows] + [5])
    twidth = max([len(r[1]) for r in rows] + [4])
    print(f"{'topic':{width}s}  {'type':{twidth}s}  {'messages':>8s}  {'rate':>10s}")
    for topic, typ, n, rate in rows:
        hz = f"{rate:7.2f} Hz" if rate > 0 else f"{'-':>7s}   "  # one message (a latched /tf_static): no rate
        print(f"{topic:{width}s}  {typ:{twidth}s}  {n:8d}  {hz}")
    print(f"{log}: {len(rows)} topic{'s' if len(rows) != 1 else ''}, {sum(r[2] for r in rows)} messages")
    return 0


def run(args) -> int:
    cfg = command_settings(IngestConfig, args)
    if cfg.log is None:
        raise CLIError("auv ingest: error: LOG: missing (a bag or a CSV to read)")
    if cfg.list:
        return list_topics(cfg.log)
    if cfg.map is None:
        raise CLIError("auv ingest: error: --map: missing (the TOML file naming each column's topic and field)")
    out = check_out_file(Path(cfg.out))
    vehicle = load_vehicle(cfg.vehicle)
    log = ingest.ingest(cfg.log, cfg.map, vehicle, cfg.dt, cfg.time, cfg.window, cfg.order, cfg.gap)
    if log.dropped:
        print(
            f"dropped {len(log.dropped)} segment{'s' if len(log.dropped) > 1 else ''} shorter than the "
            f"{cfg.window}-row window ({sum(log.dropped)} rows)",
            file=sys.stderr,
        )
    for w in log.warnings:
        print(w, file=sys.stderr)
    log.write(out)
    if log.mount is not None:
        print(f"  {log.mount.describe()}")
    print(f"  thrusters: {log.recorded} ({log.recorded_why})")
    for key, s in log.streams.items():
        rate = (len(s.t) - 1) / max(float(s.t[-1] - s.t[0]), 1e-12)
        print(f"  {key:5s} {s.source:40s} {len(s.t):7d} samples, {rate:7.2f} Hz, time: {s.time_source}")
    t0 = log.t0 or 0.0
    for key, a, b in log.gaps:
        print(f"  gap in {key} ({log.streams[key].source}): silent {b - a:.3f} s from t = {a - t0:.3f} s")
    rows = len(log.columns["t"])
    print(
        f"wrote {out}: {rows} rows at dt = {log.dt:g} s in {log.n_segments} "
        f"segment{'s' if log.n_segments > 1 else ''}, "
        f"{len(log.streams) - 3} thrusters; accelerations by Savitzky-Golay (window {log.window}, order {log.order})"
        + (f"; t = 0 at {log.t0:.6f} s (t0 in its preamble)" if log.t0 is not None else "")
    )
    return 0
