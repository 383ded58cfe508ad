"""``auv simulate``: drive the plant open loop and write a log in the Dagon CSV format."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynamics import scenarios
from dynamics.plant import Plant
from dynamics.plant_params import PlantParams
from dynamics.simulate import INPUTS, make_inputs, simulate

from .cli import require


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="simulate the plant open loop; writes a Dagon-format log")
    p.add_argument("--scenario", default="nominal",
                   help=f"preset ({', '.join(scenarios.preset_names())}), a TOML file, or several joined with +")
    p.add_argument("--params", default=None, help="plant parameter file (default: the calibrated Dagon set)")
    p.add_argument("--inputs", default="sinusoid", help=f"{'|'.join(INPUTS.names())} or a CSV with th1,th2,th3")
    p.add_argument("--duration", type=float, default=600.0, help="seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="log.csv")
    p.set_defaults(run=run)


def run(args) -> int:
    require(args.duration > 0, f"--duration must be > 0 (got {args.duration})")
    scen = scenarios.load(args.scenario)
    plant = Plant(PlantParams.load(args.params))
    scen.validate(args.duration)
    T = int(round(args.duration / plant.dt)) + 1
    t = plant.dt * np.arange(T)
    if args.inputs.lower() not in INPUTS.names():
        require(Path(args.inputs).is_file(), f"--inputs: {args.inputs!r} is neither {', '.join(INPUTS.names())} nor a file")
    signal = make_inputs(args.inputs, t, plant, args.seed)
    log = simulate(plant, scen, signal.cmd, args.duration, seed=args.seed)
    log.write_csv(args.out, scen.sensors, args.seed)
    span = np.abs(log.nu).max(0)
    print(f"wrote {args.out}: {T} rows, dt = {plant.dt:.3f} s, scenario {scen.name}, inputs {signal.name}; "
          f"max |u| {span[0]:.3f} m/s, |v| {span[1]:.3f} m/s, |r| {span[2]:.3f} rad/s")
    return 0
