"""``auv simulate``: drive the plant open loop and write a log in this project's CSV layout (the Dagon
log's, with th1..thN for the vehicle's N thrusters: their speeds, or with --record commands the commands
they were given; the preamble says which); with --format mcap also a ROS 2 bag of what the vehicle
records, beside it (log.csv -> log/), stamped from --start-time."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

import numpy as np

from dynamics.plant import scenarios
from dynamics.plant.equations import Plant
from dynamics.plant.params import PlantParams, check_vehicle, vehicle_names
from dynamics.plant.sensors import for_vehicle
from dynamics.plant.simulate import INPUTS, RECORDS, make_inputs, simulate
from dynamics.rosio import FORMATS, bag_path, check_bag_path, simulate_topics, write_bag

from .cli import CLIError, check_out_file, command_settings, warn_weak_axes
from .closed_loop import Duration
from .config import Seed, add_options, check_fields, opt, within

# a log's clock at t = 0: seconds since the UNIX epoch, up to 2100
StartTime = Annotated[float, within(0, 4_102_444_800.0, why="seconds since the UNIX epoch")]


@dataclass(frozen=True)
class SimulateConfig:
    """The settings of ``auv simulate``."""

    scenario: str = opt(
        "nominal", f"preset ({', '.join(scenarios.preset_names())}), a TOML file, or several joined with +"
    )
    vehicle: str = opt(
        "dagon", f"the vehicle: a shipped one ({', '.join(vehicle_names())}) or a vehicle file", metavar="FILE|NAME"
    )
    params: str | None = opt(
        None, "the simulated vehicle: a variant of --vehicle or a parameter file (default: --vehicle)", metavar="FILE"
    )
    inputs: str = opt(
        "sinusoid",
        f"{'|'.join(INPUTS.names())} or a CSV with th1..thN (one per thruster); made for --vehicle (its B and "
        "limits: what a pilot knows), not for --params",
    )
    duration: Duration = opt(600.0, "seconds")
    seed: Seed = opt(0, "seed of the inputs, the sensors and the process noise")
    record: str = opt(
        "speeds",
        "what the th columns hold: the thrusters' speeds (after their lag and rate limit) or the commands they "
        "were given; the log's preamble says which (thrusters: speeds|commands), the bag's topic follows",
        choices=RECORDS,
    )
    start_time: StartTime = opt(
        0.0, "the clock at t = 0, in seconds since the epoch: the log's preamble t0 and the bag's first stamp"
    )
    out: str = opt("log.csv", "the log file to write", run=False)
    format: str = opt(
        "csv",
        "mcap: also a ROS 2 bag (MCAP) of what the vehicle records, beside the log and named by its stem "
        "(log.csv -> log/; docs/plant.md)",
        choices=FORMATS,
        run=False,
    )

    def __post_init__(self) -> None:
        check_fields(self)
        check_vehicle(self.vehicle, self.params)


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="simulate the plant open loop; writes a Dagon-format log")
    add_options(p, SimulateConfig)
    p.set_defaults(run=run)


def run(args) -> int:
    cfg = command_settings(SimulateConfig, args)
    warn_weak_axes(cfg.vehicle)
    scen = scenarios.load(cfg.scenario)
    plant = Plant(PlantParams.load(cfg.params, vehicle=cfg.vehicle))
    scen.validate(cfg.duration, plant.params.n_thrusters)
    out = check_out_file(Path(cfg.out))
    if cfg.format == "mcap":
        check_bag_path(bag_path(out))
    T = int(round(cfg.duration / plant.dt)) + 1
    t = plant.dt * np.arange(T)
    if cfg.inputs.lower() not in INPUTS.names() and not Path(cfg.inputs).is_file():
        raise CLIError(f"--inputs: {cfg.inputs!r} is neither {', '.join(INPUTS.names())} nor a file")
    # the inputs are made for the vehicle file (--vehicle: the allocation and limits a pilot knows), the plant
    # they drive is the simulated one (--params, when given)
    known = plant if cfg.params is None else Plant(PlantParams.load(None, vehicle=cfg.vehicle))
    scen = replace(scen, sensors=for_vehicle(scen.sensors, known.params))  # the vehicle file's [sensors]
    signal = make_inputs(cfg.inputs, t, known, cfg.seed)
    log = simulate(plant, scen, signal.cmd, cfg.duration, seed=cfg.seed)
    cols = log.write_csv(out, scen.sensors, cfg.seed, record=cfg.record, t0=cfg.start_time)
    bag = ""
    if cfg.format == "mcap":  # the bag carries the log's own numbers
        topics = simulate_topics(cols, cfg.record)
        bag = f" and {write_bag(bag_path(out), cols, topics, t0=cfg.start_time)}/ (MCAP)"
    span = np.abs(log.nu).max(0)
    print(
        f"wrote {out}{bag}: {T} rows, dt = {plant.dt:.3f} s, scenario {scen.name}, inputs {signal.name}; "
        f"max |u| {span[0]:.3f} m/s, |v| {span[1]:.3f} m/s, |r| {span[2]:.3f} rad/s"
    )
    return 0
