"""``auv simulate``: the inputs are made for the vehicle file (``--vehicle``), the plant they drive is the
simulated one (``--params``); ``--record commands`` writes the commands the thrusters were given (before
their lag and rate limit) and says so in the log's preamble, and its bag carries them."""

from __future__ import annotations

from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

from dynamics.data import load_csv, read_metadata, thruster_kind, time_origin
from dynamics.plant import scenarios
from dynamics.plant.equations import Plant
from dynamics.plant.params import PlantParams, dagon
from dynamics.plant.simulate import make_inputs, simulate
from experiments.cli import main

DURATION, SEED = 30.0, 4
TH = ("th1", "th2", "th3")


def sim(tmp_path, name: str, *extra: str) -> dict[str, np.ndarray]:
    out = tmp_path / f"{name}.csv"
    argv = ["simulate", "--inputs", "pilot", "--duration", str(DURATION), "--seed", str(SEED), *extra]
    assert main([*argv, "--out", str(out)]) == 0
    return load_csv(out, ("t", *TH))


def pilot_for(params: PlantParams, t: np.ndarray) -> np.ndarray:
    return make_inputs("pilot", t, Plant(params), SEED).cmd


def test_pilot_inputs_are_allocated_on_the_vehicle_file_not_on_the_simulated_plant(tmp_path, capsys):
    """With --params a variant whose thrusters point elsewhere (wrong-rotated-45: every thruster 45 degrees
    further round), the pilot allocates its forces with --vehicle's B, as a pilot who knows only the file;
    the plant they drive is the variant (its speeds follow those commands through its own lag)."""
    variant = PlantParams.load("wrong-rotated-45", vehicle="dagon")
    cols = sim(tmp_path, "cmd", "--params", "wrong-rotated-45", "--record", "commands")
    truth = Plant(variant)
    want = np.clip(pilot_for(dagon(), cols["t"]), truth.n_min, truth.n_max)
    np.testing.assert_array_equal(np.stack([cols[c] for c in TH], 1), want)
    other = np.clip(pilot_for(variant, cols["t"]), truth.n_min, truth.n_max)
    assert np.abs(want - other).max() > 1.0  # allocated on the variant's B they would differ
    # the speeds are the variant's response to the same commands
    speeds = sim(tmp_path, "speed", "--params", "wrong-rotated-45")
    log = simulate(truth, scenarios.load("nominal"), want, DURATION, seed=SEED)
    np.testing.assert_allclose(np.stack([speeds[c] for c in TH], 1), log.n, rtol=0, atol=1e-12)
    capsys.readouterr()


def test_record_commands_writes_the_commands_and_says_so(tmp_path, capsys):
    """--record commands: the th columns are the commands (before the thrusters' lag), the preamble says
    ``thrusters: commands`` and the bag's /thrusters/command carries them; the default writes the speeds
    and ``thrusters: speeds``, its bag /thrusters/speed. --start-time is the preamble's t0 and the bag's first
    stamp."""
    start = 1_750_000_000.5
    cmd = sim(tmp_path, "cmd", "--record", "commands", "--format", "mcap", "--start-time", str(start))
    spd = sim(tmp_path, "spd")
    assert read_metadata(tmp_path / "cmd.csv") == {"thrusters": "commands", "t0": repr(start)}
    assert thruster_kind(tmp_path / "cmd.csv") == "commands" and time_origin(tmp_path / "cmd.csv") == start
    assert thruster_kind(tmp_path / "spd.csv") == "speeds" and time_origin(tmp_path / "spd.csv") == 0.0
    plant = Plant(dagon())
    want = np.clip(pilot_for(dagon(), cmd["t"]), plant.n_min, plant.n_max)
    got = np.stack([cmd[c] for c in TH], 1)
    np.testing.assert_array_equal(got, want)
    speeds = np.stack([spd[c] for c in TH], 1)
    assert np.abs(speeds - got).max() > 0.5  # the lag: the speeds trail the commands
    assert np.abs(speeds[1:] - got[:-1]).max() < np.abs(got[1:] - got[:-1]).max()  # ... toward them
    with AnyReader([tmp_path / "cmd"]) as reader:
        assert {c.topic for c in reader.connections} == {"/dvl/twist", "/imu/data", "/thrusters/command"}
        (conn,) = [c for c in reader.connections if c.topic == "/thrusters/command"]
        msgs: list[tuple[int, Any]] = []
        for _, stamp, raw in reader.messages([conn]):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            msgs.append((stamp, msg.data))
    assert msgs[0][0] == 1_750_000_000_500_000_000
    np.testing.assert_array_equal(np.array([m[1] for m in msgs]), got)
    capsys.readouterr()


def test_bad_record_and_start_time_are_one_line(capsys):
    for argv, message in [
        (["simulate", "--record", "pwm"], "--record: unknown name 'pwm' (known: speeds, commands)"),
        (["simulate", "--start-time", "-5"], "--start-time: must be a number in [0, 4102444800]"),
    ]:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and "Traceback" not in err
