"""The bench/ scripts still run (tiny sizes; what they time is not checked here: speed is measured by
running them, never by a timed test)."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_mpc_runs(tmp_path, capsys):
    out = tmp_path / "mpc.json"
    load("bench_mpc").main(["--steps", "2", "--samples", "32", "--horizon", "4", "--members", "2", "--out", str(out)])
    res = json.loads(out.read_text())
    for row in ("mppi", "linear", "oracle (mppi on the plant)", "oracle-linear"):
        assert res[row]["median_ms"] > 0


def test_bench_training_runs(tmp_path, dagon_csv, capsys):
    out = tmp_path / "training.json"
    mod = load("bench_training")
    mod.EPOCHS = 2
    mod.main(["--data", str(dagon_csv), "--points", "3", "--shapes", "1", "--candidates", "numba", "--out", str(out)])
    rec = json.loads(out.read_text())
    (row,) = rec["us_per_member_step"]
    assert row["hidden"] == [32, 32] and row["c"] > 0 and row["torch"] > 0 and row["per-member loop"] > 0
    assert set(rec["learner_ms_per_point"]) == {"c", "torch"}


def test_bench_estimation_runs(tmp_path, capsys):
    out = tmp_path / "estimation.json"
    assert load("bench_estimation").main(["--steps", "30", "--members", "2", "--out", str(out)]) == 0
    assert json.loads(out.read_text())


def test_bench_engines_runs_a_job_here_and_on_a_baseline(tmp_path, capsys, monkeypatch):
    """The engines bench checks out a baseline revision and runs a job there and here (a tiny job:
    the plain track command, shortened, against this very checkout's HEAD as the baseline)."""
    mod = load("bench_engines")
    monkeypatch.setitem(mod.JOBS, "track", ["track", "--duration", "8", "--warmup", "2", "--no-progress"])
    monkeypatch.setattr(mod, "figures", lambda job, out: {"summary": (out / "summary.json").exists()})
    out = tmp_path / "engines.json"
    import subprocess

    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True)
    args = ["--baseline", head.stdout.strip(), "--jobs", "track", "--base-engines", ""]
    assert mod.main([*args, "--out", str(out)]) == 0
    res = json.loads(out.read_text())["jobs"]["track"]
    assert set(res["wall_s"]) == {"this", "baseline"} and all(v > 0 for v in res["wall_s"].values())
    assert res["figures"]["this"] == {"summary": True} and res["ratio"]["baseline"] > 0
