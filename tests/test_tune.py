"""``auv tune``: the paper's search space, its outputs, resuming after kill -9, two processes sharing a study."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from experiments.cli import main
from experiments.tune_cmd import BATCHES, LAYERS, LRS, PATIENCES, UNITS, preset_table, suggest

RIRO_PARAMS = {"layers", "units", "lr", "batch_size", "patience", "p"}
SMALL = ["--buffer", "20", "--limit", "3", "--workers", "0", "--no-progress"]
# trials of a few seconds (the torch engine, 30 points): long next to the ~1 ms between the test's look at a
# running trial and its kill, and longer, not shorter, on a loaded machine
SLOW = ["--engine", "torch", "--limit", "30"]


def _study(out: Path, name: str):
    return optuna.load_study(study_name=name, storage=f"sqlite:///{(out / 'study.db').resolve()}")


def test_the_search_space_is_the_papers():
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    seen = {"hidden": set(), "lr": set(), "batch_size": set(), "patience": set(), "t": []}
    for _ in range(200):
        t = study.ask()
        s = suggest(t, "threshold")
        study.tell(t, 0.0)
        seen["hidden"].add(s["hidden"])
        for k in ("lr", "batch_size", "patience"):
            seen[k].add(s[k])
        seen["t"].append(s["threshold"])
    assert {len(h) for h in seen["hidden"]} == set(LAYERS)
    assert {u for h in seen["hidden"] for u in h} == set(UNITS)
    assert all(len(set(h)) == 1 for h in seen["hidden"])  # the same units in every layer
    assert seen["lr"] == set(LRS) and seen["batch_size"] == set(BATCHES) and seen["patience"] == set(PATIENCES)
    assert 1e-3 <= min(seen["t"]) and max(seen["t"]) <= 1e-1
    riro = optuna.trial.FixedTrial({"layers": 2, "units": 8, "lr": 1e-3, "batch_size": 4, "patience": 5, "p": 0.3})
    assert suggest(riro, "riro") == {"hidden": (8, 8), "lr": 1e-3, "batch_size": 4, "patience": 5, "accept_prob": 0.3}
    assert preset_table(riro.params)["hidden"] == [8, 8]
    assert preset_table(riro.params, "raw")["standardise"] is False  # best.toml keeps the units


def test_tune_writes_its_files_and_best_toml_reproduces_the_best_trial(tmp_path, dagon_csv):
    out = tmp_path / "t"
    argv = ["tune", "--data", str(dagon_csv), "--strategy", "threshold", "--trials", "2", "--out", str(out), *SMALL]
    assert main(argv) == 0
    for f in ("trials.csv", "best.toml", "history.png", "config.toml", "study.db"):
        assert (out / f).is_file(), f
    rows = (out / "trials.csv").read_text().splitlines()
    assert rows[0].startswith("number,state,cumulative_mse,layers,units,lr,batch_size,patience,t")
    assert len(rows) == 3 and all(",COMPLETE," in r for r in rows[1:])
    study = _study(out, "ensemble-threshold")
    best = study.best_trial
    # the preset file replays the best trial: the same validation cumulative MSE
    rep = tmp_path / "r"
    argv = ["replay", "--data", str(dagon_csv), "--presets", str(out / "best.toml"), "--strategy", "threshold"]
    argv += ["--eval-split", "val", "--out", str(rep), *SMALL]
    assert main(argv) == 0
    summ = json.loads((rep / "ensemble" / "threshold" / "seed0" / "summary.json").read_text())
    assert summ["cumulative_mse"] == best.value  # the same computation, exactly
    assert summ["config"]["params"]["t"] == pytest.approx(best.params["t"])
    # --trials is the study's total: a rerun with 3 adds one
    assert (
        main(["tune", "--data", str(dagon_csv), "--strategy", "threshold", "--trials", "3", "--out", str(out), *SMALL])
        == 0
    )
    assert len(_study(out, "ensemble-threshold").get_trials(states=(TrialState.COMPLETE,))) == 3


def _tune(out: Path, dagon_csv, trials: int, *extra: str) -> subprocess.Popen:
    argv = [sys.executable, "-m", "experiments.cli", "tune", "--data", str(dagon_csv), "--strategy", "riro"]
    argv += ["--trials", str(trials), "--out", str(out), "--heartbeat", "0.5", *SMALL, *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _running_trial(db: Path) -> int | None:
    """The number of a trial of ``db`` that is running with every RIRO parameter drawn, read through a
    read-only sqlite connection: opening the study through Optuna while the tune process creates it would
    race its schema set-up (both writing the alembic version: seen once as a UNIQUE constraint failure)."""
    import sqlite3

    if not db.exists():
        return None
    try:
        con = sqlite3.connect(f"file:{db.resolve()}?mode=ro", uri=True, timeout=1.0)
        try:
            rows = con.execute(
                "SELECT t.number, p.param_name FROM trials t JOIN trial_params p ON p.trial_id = t.trial_id "
                "WHERE t.state = 'RUNNING'"
            ).fetchall()
        finally:
            con.close()
    except sqlite3.Error:  # the tables are not there yet, or the file is being written
        return None
    params: dict[int, set] = {}
    for number, name in rows:
        params.setdefault(number, set()).add(name)
    done = [n for n, names in params.items() if names == RIRO_PARAMS]
    return done[0] if done else None


def _kill_while_a_trial_runs(out: Path, dagon_csv):
    """Start ``auv tune`` into ``out`` and kill -9 it while a trial runs; that trial as stored after the
    kill, or None if it finished between the last look and the kill (a race of the test, not the tool)."""
    proc = _tune(out, dagon_csv, 3, *SLOW)
    seen = None
    # no deadline: on a loaded machine the first trial may take minutes to start (10x slower was seen
    # on CI's shared cores); the look ends when a trial is seen running or the process has ended
    while seen is None and proc.poll() is None:
        time.sleep(0.3)
        number = _running_trial(out / "study.db")
        # only once all its parameters are drawn: a kill between two suggest calls would leave
        # the trial with fewer parameters than the retry (which draws the rest afresh)
        if number is not None:
            os.kill(proc.pid, signal.SIGKILL)
            seen = number
    log, _ = proc.communicate(timeout=600)  # a hang guard only: after a kill -9 it returns at once
    if seen is None:  # every trial ended between two looks: the race of the test again
        assert proc.returncode == 0, log
        return None
    (stored,) = [t for t in _study(out, "ensemble-riro").get_trials() if t.number == seen]
    return stored if stored.state == TrialState.RUNNING else None


def test_a_killed_tune_resumes_without_losing_or_repeating_a_trial(tmp_path, dagon_csv):
    for attempt in range(3):  # a trial lasts seconds, the window between look and kill about 1 ms
        out = tmp_path / f"t{attempt}"
        killed = _kill_while_a_trial_runs(out, dagon_csv)
        if killed is not None:
            break
    assert killed is not None, "three times the trials finished between the looks and the kill"
    assert set(killed.params) == RIRO_PARAMS  # as stored after the kill
    done = _tune(out, dagon_csv, 3, *SLOW)
    log, _ = done.communicate(timeout=1800)  # a hang guard, not a bound on its time
    assert done.returncode == 0, log
    assert f"took over stale trial(s) [{killed.number}]" in log
    trials = _study(out, "ensemble-riro").get_trials()
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    assert len(complete) == 3  # the study's total, no more
    assert [t.state for t in trials if t.number == killed.number] == [TrialState.FAIL]
    retry = [t for t in complete if t.user_attrs.get("retry_of") == killed.number]
    assert len(retry) == 1 and retry[0].params == killed.params  # asked again, once


def test_two_processes_share_one_study(tmp_path, dagon_csv):
    out = tmp_path / "t"
    main(["tune", "--data", str(dagon_csv), "--strategy", "riro", "--trials", "1", "--out", str(out), *SMALL])
    a, b = _tune(out, dagon_csv, 8), _tune(out, dagon_csv, 8)
    for p in (a, b):
        log, _ = p.communicate(timeout=1800)  # a hang guard, not a bound on its time
        assert p.returncode == 0, log
    trials = _study(out, "ensemble-riro").get_trials()
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    assert len(complete) == 8
    assert len({t.user_attrs["pid"] for t in complete if t.number > 0}) == 2  # both did some of the work
    assert len({tuple(sorted(t.params.items())) for t in complete}) == 8  # no two drew the same parameters


def test_tune_refuses_bad_input(tmp_path, dagon_csv, capsys):
    out = tmp_path / "t"
    base = ["tune", "--data", str(dagon_csv), "--strategy", "riro", "--trials", "1", "--out", str(out), *SMALL]
    assert main([*base, "--storage", "nosuchdb://x"]) == 2
    assert "--storage" in capsys.readouterr().err
    assert main([*base, "--eval-split", "test"]) == 2
    assert main([*base, "--grace", "1", "--heartbeat", "1"]) == 2
    assert "--grace 1: must be more than two heartbeats" in capsys.readouterr().err
    assert main(base) == 0
    capsys.readouterr()
    assert main([*base[:-7], "--buffer", "30", *SMALL[2:]]) == 2  # the same study with another objective
    assert "other settings (buffer)" in capsys.readouterr().err


def test_a_scheduler_and_two_workers_started_from_the_command_line(tmp_path, dagon_csv):
    """docs/tune.md's cluster recipe, locally: `dask scheduler`, two `dask worker`s, then auv replay
    and auv tune with --scheduler give the local pool's numbers and the study's total."""
    import socket

    from distributed import Client

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    addr = f"tcp://127.0.0.1:{port}"
    dask = str(Path(sys.executable).with_name("dask"))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env}
    scheduler = [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"]
    procs = [subprocess.Popen(scheduler, **quiet)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen([dask, "worker", addr, "--nthreads", "1", "--no-dashboard"], **quiet))
        with Client(addr, timeout=60) as c:
            c.wait_for_workers(2, timeout=900)  # a hang guard: workers start slowly on loaded cores
        base = ["replay", "--data", str(dagon_csv), "--strategy", "fifo,riro", "--seeds", "0,1", "--no-progress"]
        base += ["--buffer", "20", "--limit", "4", "--hidden", "8", "--members", "3"]
        assert main([*base, "--workers", "0", "--out", str(tmp_path / "local")]) == 0
        assert main([*base, "--scheduler", addr, "--out", str(tmp_path / "dask")]) == 0
        for rel in ("ensemble/fifo/seed1", "ensemble/riro/seed0"):
            a = json.loads((tmp_path / "local" / rel / "summary.json").read_text())
            b = json.loads((tmp_path / "dask" / rel / "summary.json").read_text())
            assert b["cumulative_mse"] == a["cumulative_mse"]
        out = tmp_path / "t"
        argv = ["tune", "--data", str(dagon_csv), "--strategy", "riro", "--trials", "2", "--out", str(out)]
        argv += ["--buffer", "20", "--limit", "3", "--workers", "2", "--scheduler", addr, "--no-progress"]
        assert main(argv) == 0
        assert len(_study(out, "ensemble-riro").get_trials(states=(TrialState.COMPLETE,))) == 2
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def test_replay_presets_file_errors_name_the_file_and_the_key(tmp_path, dagon_csv, capsys):
    base = ["replay", "--data", str(dagon_csv), "--strategy", "fifo", "--out", str(tmp_path / "r"), "--no-progress"]
    cases = {
        '["ensemble"."fifo"]\nhiden = [8]\n': "unknown key 'hiden'",
        '["ensemble"."lifo"]\nlr = 0.1\n': "[ensemble.lifo] is not a strategy",
        '["nosuchuq"."fifo"]\nlr = 0.1\n': "[nosuchuq] is not an uncertainty model",
        '["ensemble"."fifo"]\nlr = -1.0\n': "invalid lr",
        '["ensemble"."fifo"\nlr = 1\n': "presets.toml",
    }
    for text, message in cases.items():
        f = tmp_path / "presets.toml"
        f.write_text(text)
        assert main([*base, "--presets", str(f)]) == 2
        err = capsys.readouterr().err
        assert message in err and str(f) in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "r" / "ensemble").exists()  # nothing ran
    assert main([*base, "--presets", str(tmp_path / "missing.toml")]) == 2
    assert "cannot read" in capsys.readouterr().err
