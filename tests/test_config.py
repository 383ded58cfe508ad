"""One settings dataclass per command: options and --config TOML files from it, one-line errors that
name the option or the file, line and key, and the resolved settings written beside the results."""

import json

import pytest

from experiments.cli import build_parser, command_settings, main
from experiments.closed_loop import TrackConfig
from experiments.config import resolve


def run_main(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_a_config_file_sets_the_run_and_options_override_it(tmp_path, capsys):
    cfg = tmp_path / "run.toml"
    cfg.write_text('controller = "pid"\nduration = 61\nwarmup = 30.0\nseed = 3\nestimator = "raw"\n')
    out = tmp_path / "o"
    code, stdout, err = run_main(
        capsys, "track", "--config", str(cfg), "--duration", "62", "--out", str(out), "--no-progress"
    )
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["controller"] == "pid" and s["config"]["seed"] == 3 and s["config"]["estimator"] == "raw"
    assert s["config"]["duration"] == 62.0  # the command line wins over the file
    # the resolved settings are written beside the results and read back as a config file
    again = resolve(TrackConfig, config=out / "config.toml")
    engine = s["config"]["learner"]["engine"]
    want = TrackConfig.of(controller="pid", duration=62.0, warmup=30.0, seed=3, estimator="raw", engine=engine)
    assert again.to_dict() == want.to_dict()
    assert s["config"]["learner"]["engine"] in ("c", "torch")  # the engine that ran, not "auto"


@pytest.mark.parametrize(
    "text, fragment",
    [
        ('controller = "pid"\nhorizn = 5\n', "run.toml:2: key 'horizn': unknown key"),
        ('duration = "long"\n', "run.toml:1: key 'duration': expected a number, got 'long'"),
        ("seed = 1.5\n", "run.toml:1: key 'seed': expected an integer, got 1.5"),
        ('error_scale = [0.02, "a", 0.05]\n', "run.toml:1: key 'error_scale': expected a list of numbers"),
        ("horizon = 0\n", "run.toml:1: key 'horizon': must be an integer in [1, 200] (steps ahead) (got 0)"),
        ('controller = "magic"\n', "run.toml:1: key 'controller': unknown name 'magic'"),
        ("[linear]\nhorizn = 5\n", "run.toml:2: [linear] key 'horizn': unknown key (known: horizon, rate_weight"),
        ("[mppi]\nhorizon = 3\nsamples = 1\n", "run.toml:3: [mppi] key 'samples': must be an integer in [2, 65536]"),
        (
            "[magic]\nx = 1\n",
            "run.toml:1: table [magic]: unknown table (known: [learner], [evidence], [health], [linear]",
        ),
        ("duration = = 3\n", "run.toml: Invalid value (at line 1, column 12)"),
    ],
)
def test_a_bad_config_file_names_the_file_line_and_key(tmp_path, capsys, text, fragment):
    cfg = tmp_path / "run.toml"
    cfg.write_text(text)
    code, _, err = run_main(capsys, "track", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert code == 2 and fragment in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_a_missing_config_file_is_one_line(tmp_path, capsys):
    code, _, err = run_main(capsys, "replay", "--config", str(tmp_path / "nope.toml"))
    assert code == 2 and "nope.toml: cannot read the config file" in err and err.count("\n") == 1


@pytest.mark.parametrize(
    "command, text, check",
    [
        (
            "replay",
            'strategy = ["fifo", "riro"]\nseeds = [0, 1]\nlimit = 50\nscaling = "minmax"\n',
            lambda c: c.strategy == ("fifo", "riro") and c.seeds == (0, 1) and c.limit == 50 and c.scaling == "minmax",
        ),
        ("replay", 'strategy = "paper"\n', lambda c: len(c.strategy) == 7),
        (
            "compare",
            'controllers = ["linear"]\nhorizon = [10, 20]\nduration = 120\nseeds = [4]\n',
            lambda c: c.controllers == ("linear",) and c.horizon == (10, 20) and c.duration == (120.0,),
        ),
        (
            "estimate",
            'source = "sim"\nseed = [0, 2]\nestimator = ["ukf-physics"]\nduration = 90\n',
            lambda c: c.seed == (0, 2) and c.estimator == ("ukf-physics",) and c.duration == 90.0,
        ),
        (
            "track",
            'controller = "linear"\nerror_scale = [0.02, 0.02, 0.03]\n',
            lambda c: c.controller == "linear" and c.linear.error_scale == c.mppi.error_scale == (0.02, 0.02, 0.03),
        ),
        (
            "track",
            'horizon = 12\n[linear]\nhorizon = 8\n[learner]\nstrategy = "riro"\n',
            lambda c: (c.linear.horizon, c.mppi.horizon, c.cem.horizon, c.strategy) == (8, 12, 12, "riro"),
        ),
    ],
)
def test_every_command_reads_its_settings_from_a_file(tmp_path, command, text, check, dagon_csv):
    from experiments.compare_cmd import CompareConfig
    from experiments.estimate import EstimateConfig
    from experiments.replay_cmd import ReplayConfig

    cls = {"replay": ReplayConfig, "compare": CompareConfig, "estimate": EstimateConfig, "track": TrackConfig}[command]
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    args = build_parser().parse_args([command, "--config", str(cfg)])
    assert check(command_settings(cls, args))


@pytest.mark.parametrize(
    "argv",
    [
        ["replay", "--limit", "5", "--strategy", "fifo"],
        ["track", "--duration", "61"],
        ["compare", "--duration", "61", "--seeds", "0", "--scenarios", "nominal"],
        ["estimate", "--duration", "60", "--calibration", "60"],
        ["toy", "--points", "20", "--frames", "1"],
        ["calibrate", "--max-nfev", "1", "--out", "PARAMS", "--report", "FILE"],
    ],
)
def test_out_naming_an_existing_file_is_refused_before_anything_is_written(tmp_path, capsys, argv, dagon_csv):
    file = tmp_path / "taken"
    file.write_text("keep me\n")
    argv = [str(file) if a == "FILE" else str(tmp_path / "p.toml") if a == "PARAMS" else a for a in argv]
    if "--report" not in argv:
        argv += ["--out", str(file)]
    if argv[0] in ("replay", "calibrate"):
        argv += ["--data", str(dagon_csv)]
    code, _, err = run_main(capsys, *argv)
    assert code == 2 and "is a file, not a folder" in err and err.count("\n") == 1, err
    assert file.read_text() == "keep me\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # nothing else written


def test_simulate_out_naming_a_folder_is_refused(tmp_path, capsys):
    code, _, err = run_main(capsys, "simulate", "--duration", "10", "--out", str(tmp_path))
    assert code == 2 and "is a folder, not a file" in err


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["track", "--seed", "-1"], "--seed: must be an integer in [0, 4294967295]"),
        (["simulate", "--seed", "-1"], "--seed: must be an integer in [0, 4294967295]"),
        (["compare", "--seeds", "-1"], "--seeds: must be an integer in [0, 4294967295]"),
        (["benchmark", "--seeds", "-1", "--list"], "--seeds: must be an integer in [0, 4294967295]"),
        (["replay", "--seeds", "4294967296"], "--seeds: must be an integer in [0, 4294967295]"),
        (["tune", "--seed", "-3"], "--seed: must be an integer in [0, 4294967295]"),
        (["track", "--duration", "1e12"], "--duration: must be a number in (0, 86400]"),
        (["track", "--horizon", "100000"], "--horizon: must be an integer in [1, 200]"),
        (["compare", "--horizon", "10,100000"], "--horizon: must be an integer in [1, 200]"),
        (["benchmark", "--controllers", "linear(horizon=100000)", "--list"], "horizon: must be an integer in [1, 200]"),
        (["track", "--samples", "10000000"], "--samples: must be an integer in [2, 65536]"),
    ],
)
def test_values_that_once_crashed_or_hung_are_one_line_and_exit_2(tmp_path, capsys, argv, fragment):
    """Each bound comes from what the value implies (a seed: 32 bits for numpy and torch; a day of
    simulated time: 70 MB of time series; 200 steps of horizon: 0.1 s a QP solve), checked by the
    field's type, so every command that takes one refuses it alike, before anything runs."""
    code, out, err = run_main(capsys, *argv, "--out", str(tmp_path / "o"))
    assert code == 2 and fragment in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not (tmp_path / "o").exists() and "seed -1" not in out
