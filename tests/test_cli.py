"""The `auv replay` / `auv toy` commands: one-line errors, result files, resume, determinism."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments.cli import main

FAST = ["--hidden", "8", "--members", "3", "--patience", "2", "--max-epochs", "5", "--batch-size", "16"]


def run_main(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--buffer", "0"], "--buffer: must be a finite number >= 1 (got 0)"),
        (["--threshold", "-1"], "--threshold: must be a finite number >= 0 (got -1.0)"),
        (["--accept-prob", "0"], "--accept-prob: must be a number in (0, 1] (got 0)"),
        (["--accept-prob", "1.5"], "--accept-prob: must be a number in (0, 1] (got 1.5)"),
        (["--strategy", "lifo"], "--strategy: unknown name 'lifo'"),
        (["--uq", "bayes"], "--uq: unknown name 'bayes'"),
        (["--seeds", "a,b"], "--seeds: expected a comma list of integers, got 'a,b'"),
        (["--buffer", "x"], "--buffer: expected an integer, got 'x'"),
        (["--limit", "0"], "--limit: must be a finite number >= 1"),
        (["--hidden", "0,4"], "--hidden: must be a finite number > 0 (got 0)"),
        (["--scaling", "log"], "--scaling: unknown name 'log'"),
        (["--presets", "nosuch"], "--presets: cannot read 'nosuch': No such file or directory (shipped presets: paper"),
        (["--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_bad_options_one_line_exit_2(capsys, dagon_csv, tmp_path, argv, fragment):
    code, out, err = run_main(capsys, "replay", "--data", str(dagon_csv), "--out", str(tmp_path), *argv)
    assert code == 2
    assert fragment in err
    assert err.startswith("auv replay: error:") and err.count("\n") == 1
    assert "Traceback" not in err
    assert not any(tmp_path.iterdir())  # nothing written


def test_unreadable_data_names_the_file(capsys, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("u,v,r,th1,th2,th3,udot,vdot,rdot\n1,2,3,4,5,6,7,8,oops\n")
    code, _, err = run_main(capsys, "replay", "--data", str(bad), "--out", str(tmp_path / "o"))
    assert code == 2 and f"{bad}:2:9: column 'rdot': not a number: 'oops'" in err
    code, _, err = run_main(capsys, "replay", "--data", str(tmp_path / "missing.csv"))
    assert code == 2 and "no such file" in err


def _numbers(summary):
    """A run's figures, without how it was run (its time, the size of the batch it was stepped in)."""
    return {k: v for k, v in summary.items() if k not in ("wall_s", "batch")}


def test_replay_writes_runs_tables_and_figures(capsys, dagon_csv, tmp_path):
    out = tmp_path / "r"
    code, stdout, _ = run_main(
        capsys,
        "replay",
        "--data",
        str(dagon_csv),
        "--strategy",
        "fifo,threshold,offline",
        "--limit",
        "30",
        "--seeds",
        "0,1",
        "--workers",
        "0",
        "--offline-epochs",
        "3",
        "--out",
        str(out),
        "--no-progress",
        *FAST,
    )
    assert code == 0
    for strategy in ("fifo", "threshold", "offline"):
        for seed in (0, 1):
            d = out / "ensemble" / strategy / f"seed{seed}"
            summary = json.loads((d / "summary.json").read_text())
            assert {
                "min_mse",
                "mean_r2",
                "cumulative_mse",
                "dataset_use",
                "final_mse",
                "retrains",
                "wall_s",
                "config",
            } <= set(summary)
            assert 0.0 <= summary["dataset_use"] <= 1.0
            header = (d / "metrics.csv").read_text().splitlines()[0]
            assert header == "iteration,mse,r2,cumulative_mse,uncertainty,stored"
    fifo = json.loads((out / "ensemble/fifo/seed0/summary.json").read_text())
    assert fifo["dataset_use"] == 1.0 and fifo["retrains"] == 30
    thr = json.loads((out / "ensemble/threshold/seed0/summary.json").read_text())
    assert thr["config"]["params"] == {"t": 0.0156}  # the paper's ensemble threshold
    rows = (out / "ensemble/fifo/seed0/metrics.csv").read_text().splitlines()
    assert len(rows) == 31
    md = (out / "table.md").read_text()
    assert "| metric | offline | fifo | threshold |" in md and "cumulative MSE" in md and "(45.87)" in md
    csv_lines = (out / "table.csv").read_text().splitlines()
    assert csv_lines[0] == "uq,metric,offline,fifo,threshold" and len(csv_lines) == 5
    assert "cumulative MSE" in stdout and "(21.50)" in stdout
    for fig in ("mse", "r2", "uncertainty", "cumulative_mse"):
        assert (out / "ensemble" / f"{fig}.png").stat().st_size > 1000


def test_same_command_twice_same_numbers(capsys, dagon_csv, tmp_path):
    args = [
        "replay",
        "--data",
        str(dagon_csv),
        "--strategy",
        "riro,greedy",
        "--limit",
        "25",
        "--workers",
        "0",
        "--no-progress",
        *FAST,
    ]
    assert run_main(capsys, *args, "--out", str(tmp_path / "a"))[0] == 0
    assert run_main(capsys, *args, "--out", str(tmp_path / "b"))[0] == 0
    for s in ("riro", "greedy"):
        a = json.loads((tmp_path / f"a/ensemble/{s}/seed0/summary.json").read_text())
        b = json.loads((tmp_path / f"b/ensemble/{s}/seed0/summary.json").read_text())
        assert _numbers(a) == _numbers(b)
        assert (tmp_path / f"a/ensemble/{s}/seed0/metrics.csv").read_text() == (
            tmp_path / f"b/ensemble/{s}/seed0/metrics.csv"
        ).read_text()


def test_rerun_skips_finished_runs_and_refuses_a_changed_config(capsys, dagon_csv, tmp_path):
    out = tmp_path / "r"
    args = [
        "replay",
        "--data",
        str(dagon_csv),
        "--strategy",
        "fifo,firo",
        "--limit",
        "20",
        "--workers",
        "0",
        "--no-progress",
        "--out",
        str(out),
        *FAST,
    ]
    assert run_main(capsys, *args)[0] == 0
    done = out / "ensemble/fifo/seed0/summary.json"
    stamp = done.stat().st_mtime_ns
    (out / "ensemble/firo/seed0/summary.json").unlink()  # as if killed before firo finished
    code, _, err = run_main(capsys, *args)
    assert code == 0 and "resumed: 1 finished run(s)" in err
    assert done.stat().st_mtime_ns == stamp  # not redone
    assert (out / "ensemble/firo/seed0/summary.json").is_file()
    code, _, err = run_main(capsys, *args, "--force")
    assert code == 0 and done.stat().st_mtime_ns != stamp
    code, _, err = run_main(capsys, *args, "--lr", "0.01")
    assert code == 2 and "another configuration" in err and "summary.json" in err


def test_killed_sweep_resumes_with_nothing_lost(dagon_csv, tmp_path):
    """A real interruption: SIGINT the command once the first run is written, then run it again."""
    out = tmp_path / "r"
    cmd = [
        sys.executable,
        "-m",
        "experiments.cli",
        "replay",
        "--data",
        str(dagon_csv),
        "--strategy",
        "fifo,firo,riro,reservoir",
        "--limit",
        "60",
        "--workers",
        "1",
        "--no-progress",
        "--out",
        str(out),
        *FAST,
    ]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = out / "ensemble/fifo/seed0/summary.json"
    # no deadline: on a loaded machine the first run may take minutes (the look ends when it is written or
    # the command has ended)
    while not first.exists() and proc.poll() is None:
        time.sleep(0.05)
    assert first.exists()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    finished = sorted(p.parent.parent.name for p in out.glob("ensemble/*/seed0/summary.json"))
    if proc.returncode != 0:  # interrupted before the end
        assert proc.returncode == 130 and "resume" in err and "Traceback" not in err
    assert "fifo" in finished
    stamp = first.stat().st_mtime_ns
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800)  # a hang guard
    assert done.returncode == 0, done.stderr
    assert first.stat().st_mtime_ns == stamp
    assert len(list(out.glob("ensemble/*/seed0/summary.json"))) == 4
    assert not list(out.rglob("*.tmp"))  # no half-written file left behind


def test_replay_through_the_console_script_with_a_process_pool(dagon_csv, tmp_path):
    """The CI replay on the real file: --limit 200 through the installed `auv` and two workers."""
    out = tmp_path / "ci"
    auv = Path(sys.executable).parent / "auv"  # the console script installed beside this interpreter
    assert auv.is_file(), "install the project first (pip install -e .)"
    res = subprocess.run(
        [
            str(auv),
            "replay",
            "--data",
            str(dagon_csv),
            "--strategy",
            "fifo,threshold-greedy",
            "--limit",
            "200",
            "--workers",
            "2",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    s = json.loads((out / "ensemble/fifo/seed0/summary.json").read_text())
    assert s["config"]["limit"] == 200 and s["retrains"] == 200
    assert 0 < s["min_mse"] < 0.01  # better than predicting the mean (0.0099) already
    assert "minimum MSE" in res.stdout


def test_toy_writes_a_gif_per_strategy(capsys, tmp_path):
    code, out, _ = run_main(
        capsys, "toy", "--strategy", "fifo,greedy,offline", "--points", "40", "--frames", "3", "--out", str(tmp_path)
    )
    assert code == 0
    for s in ("fifo", "greedy", "offline"):
        data = (tmp_path / f"{s}.gif").read_bytes()
        assert data[:6] in (b"GIF89a", b"GIF87a")
    assert run_main(capsys, "toy", "--points", "5", "--buffer", "10")[0] == 2


def test_model_presets_per_strategy_and_explicit_overrides(dagon_csv):
    from experiments.cli import build_parser, command_settings
    from experiments.replay_cmd import ReplayConfig, build_specs

    def specs(*extra):
        args = build_parser().parse_args(["replay", "--data", str(dagon_csv), "--strategy", "all", *extra])
        return {s.strategy: s for s in build_specs(command_settings(ReplayConfig, args))}

    s = specs()
    assert s["fifo"].model["hidden"] == [32, 32] and s["fifo"].model["patience"] == 3
    assert s["greedy"].model["hidden"] == [8]
    assert s["threshold-greedy"].model["hidden"] == [16, 16]
    assert s["offline"].model["hidden"] == [64, 64, 64] and s["offline"].offline["patience"] == 30
    assert s["adaptive-threshold"].params == {"q": 0.8, "window": 100, "drop": "random"}
    o = specs("--hidden", "4,4", "--patience", "7", "--threshold", "0.03", "--uq", "dropout")
    assert all(sp.model["hidden"] == [4, 4] and sp.model["patience"] == 7 for sp in o.values())
    assert o["threshold"].params == {"t": 0.03} and o["riro"].params == {"p": 0.3}  # dropout's paper p
    assert o["fifo"].uq == "dropout"


def test_shipped_paper_presets_validate_and_say_where_each_value_comes_from():
    import fnmatch
    import tomllib

    from dynamics.learned.models import ModelConfig
    from dynamics.learned.presets import model_preset, preset_file, preset_names
    from experiments.paper import PAPER_STRATEGIES
    from experiments.replay_cmd import load_presets

    assert "paper" in preset_names()
    path = preset_file("paper")
    root = Path(__file__).resolve().parents[1]
    package_data = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    rel = path.relative_to(root / "dynamics" / "learned").as_posix()
    assert any(fnmatch.fnmatch(rel, g) for g in package_data["dynamics.learned"])  # shipped with the package
    presets = load_presets("paper")
    assert {s for uq, s in presets if uq == "ensemble"} == set(PAPER_STRATEGIES)
    for (uq, strategy), (model, _) in presets.items():
        ModelConfig(**{**model_preset(uq, strategy), **model})
    assert presets[("ensemble", "fifo")][0] == {
        "hidden": [64, 64, 64],
        "lr": 1e-4,
        "batch_size": 2,
        "patience": 5,
        "max_epochs": 100,
        "members": 10,
    }
    assert presets[("ensemble", "riro")][1] == {"p": 0.2}
    assert presets[("ensemble", "threshold")][1] == {"t": 0.0156}
    assert presets[("ensemble", "threshold-greedy")][1] == {"t": 0.0228}
    assert "standardise" not in str(presets)  # the units stay --units' (the paper's row adds --units raw)
    for line in path.read_text().splitlines():  # every value says whether it was read or assumed
        if "=" in line and not line.lstrip().startswith("#"):
            assert "# read" in line or "# assumed" in line, line


def test_replay_presets_paper_reaches_the_run(capsys, dagon_csv, tmp_path):
    argv = ["replay", "--data", str(dagon_csv), "--strategy", "fifo", "--presets", "paper", "--units", "raw"]
    argv += ["--limit", "3", "--max-epochs", "2", "--workers", "0", "--no-progress", "--out", str(tmp_path)]
    code, _, err = run_main(capsys, *argv)
    assert code == 0, err
    model = json.loads((tmp_path / "ensemble/fifo/seed0/summary.json").read_text())["config"]["model"]
    assert model["lr"] == 1e-4 and model["batch_size"] == 2 and model["hidden"] == [64, 64, 64]  # the file's
    assert model["max_epochs"] == 2 and model["standardise"] is False  # the options given still win


def test_dask_scheduler_runs_the_same_sweep(capsys, dagon_csv, tmp_path):
    """--scheduler ADDR sends the runs to a Dask cluster and gives the numbers of the local pool."""
    distributed = pytest.importorskip("distributed")
    args = ["replay", "--data", str(dagon_csv), "--strategy", "fifo,threshold", "--limit", "20", "--no-progress", *FAST]
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as c:
        code, _, err = run_main(capsys, *args, "--scheduler", c.scheduler_address, "--out", str(tmp_path / "dask"))
    assert code == 0, err
    assert run_main(capsys, *args, "--workers", "0", "--out", str(tmp_path / "local"))[0] == 0
    for s in ("fifo", "threshold"):
        a = json.loads((tmp_path / f"dask/ensemble/{s}/seed0/summary.json").read_text())
        b = json.loads((tmp_path / f"local/ensemble/{s}/seed0/summary.json").read_text())
        assert _numbers(a) == _numbers(b)


def _replay_table(capsys, out, data, *extra):
    code, stdout, _ = run_main(
        capsys, "replay", "--data", str(data), "--strategy", "fifo", "--limit", "20", "--workers", "0",
        "--out", str(out), "--no-progress", *FAST, *extra,
    )  # fmt: skip
    assert code == 0
    return stdout, (out / "table.md").read_text(), (out / "results.csv").read_text().splitlines()


def test_replay_shows_the_papers_figures_only_on_its_log_and_vehicle(capsys, dagon_csv, tmp_path):
    """The paper's Dagon figures stand beside a replay's own only on the Dagon log (by its contents)
    with the Dagon vehicle (by its values: a commented copy of its file counts, a changed one does not)."""
    fifo_paper = "(45.87)"  # the paper's cumulative MSE of FIFO with the ensemble
    copy = tmp_path / "dagon-copy.toml"
    from dynamics.plant.params import DAGON_PARAMS

    copy.write_text("# a copy of the shipped file\n" + DAGON_PARAMS.read_text())
    stdout, md, res = _replay_table(capsys, tmp_path / "a", dagon_csv, "--vehicle", str(copy))
    assert fifo_paper in stdout and fifo_paper in md and "paper's figure in parentheses" in stdout
    assert res[0].endswith(",paper") and any(r.endswith(",45.87") for r in res)
    # another log: the Dagon log less its last row
    lines = Path(dagon_csv).read_text().splitlines(keepends=True)
    other = tmp_path / "other.csv"
    other.write_text("".join(lines[:-1]))
    stdout, md, res = _replay_table(capsys, tmp_path / "b", other)
    assert fifo_paper not in stdout and fifo_paper not in md and "(" not in md.split("\n\n")[1]
    assert "no paper figures" in stdout and "not the paper's log and vehicle" in md
    assert all(r.endswith(",") for r in res[1:])  # results.csv's paper column empty
    # the Dagon log on another vehicle (Dagon's file with other damping)
    changed = tmp_path / "changed.toml"
    changed.write_text(DAGON_PARAMS.read_text().replace("d_lin = [13.96", "d_lin = [19.96"))
    stdout, md, _ = _replay_table(capsys, tmp_path / "c", dagon_csv, "--vehicle", str(changed))
    assert fifo_paper not in stdout and fifo_paper not in md


@pytest.mark.parametrize(
    "use", [["--reference", "log"], ["--prior", "log"], ["--reference", "dagon", "--prior", "log"]]
)
def test_track_refuses_a_log_of_another_thruster_count(capsys, dagon_csv, tmp_path, use):
    """--reference log and --prior log check the log's thruster columns against the vehicle's: one line
    naming --data, the file and both counts, exit 2, nothing written."""
    out = tmp_path / "o"
    argv = ["track", "--vehicle", "bluerov2-heavy", *use, "--data", str(dagon_csv), "--out", str(out)]
    code, stdout, err = run_main(capsys, *argv, "--no-progress")
    assert code == 2 and "Traceback" not in err and err.count("\n") == 1, err
    assert f"--data: {dagon_csv}: the log has 3 thruster columns, the vehicle 4" in err
    assert ("--prior log" if "--prior" in use else "--reference log") in err
    assert not out.exists() and not stdout
