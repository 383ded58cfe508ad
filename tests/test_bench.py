"""The bench/ scripts still run (tiny sizes; what they time is not checked here: speed is measured by
running them, never by a timed test)."""

import importlib.util
import json
from pathlib import Path

from .conftest import needs_cc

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
    load("bench_training").main(["--data", str(dagon_csv), "--points", "3", "--out", str(out)])
    assert json.loads(out.read_text())


def test_bench_estimation_runs(tmp_path, capsys):
    out = tmp_path / "estimation.json"
    assert load("bench_estimation").main(["--steps", "30", "--members", "2", "--out", str(out)]) == 0
    assert json.loads(out.read_text())


def test_bench_batched_training_runs(tmp_path, capsys):
    out = tmp_path / "batched.json"
    args = ["--runs", "1,2", "--epochs", "2", "--fits", "1", "--out", str(out)]
    assert load("bench_batched_training").main(args) == 0
    assert [r["runs"] for r in json.loads(out.read_text())["rows"]] == [1, 2]


@needs_cc
def test_bench_fused_runs(tmp_path, capsys, monkeypatch):
    mod = load("bench_fused")
    monkeypatch.setattr(mod, "CASES", [((4,), 8, 20)])
    out = tmp_path / "fused.json"
    assert mod.main(["--repeats", "1", "--out", str(out)]) == 0
    (case,) = json.loads(out.read_text())["cases"]
    assert case["torch_s_per_step"] > 0 and case["fused_s_per_step"] > 0 and case["max_weight_diff"] < 1e-3


@needs_cc
def test_bench_fused_against_another_build_of_the_epoch(tmp_path, capsys, monkeypatch):
    """--against compiles another version of _fused.c and times its epoch beside this one's; the
    same source gives the same bits (an older version with other arithmetic would say "differ")."""
    mod = load("bench_fused")
    monkeypatch.setattr(mod, "CASES", [((4,), 8, 20)])
    out = tmp_path / "fused.json"
    source = Path(__file__).resolve().parents[1] / "dynamics" / "learned" / "_fused.c"
    assert mod.main(["--repeats", "1", "--out", str(out), "--against", str(source)]) == 0
    (case,) = json.loads(out.read_text())["against"]["cases"]
    assert case["same_bits"] is True and case["other_s_per_step"] > 0 and case["this_s_per_step"] > 0
    assert "same" in capsys.readouterr().out


@needs_cc
def test_bench_sweep_runs_every_path(tmp_path, dagon_csv, capsys):
    out = tmp_path / "sweep.json"
    args = ["--data", str(dagon_csv), "--strategies", "fifo", "--seeds", "0", "--limit", "4", "--workers", "0"]
    assert load("bench_sweep").main([*args, "--paths", "per-run,batched,fused", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["wall_s"]) == {"per-run", "batched", "fused"} and res["max_rel_diff_cumulative_mse"]["batched"] == 0
    assert res["max_rel_diff_run"]["fused"] == "ensemble/fifo/seed0"
    walls = res["run_wall_s"]["fused"]
    assert set(walls) == {"ensemble/fifo/seed0"} and walls["ensemble/fifo/seed0"] > 0


@needs_cc
def test_bench_closed_loop_runs_both_engines(tmp_path, capsys):
    out = tmp_path / "closed_loop.json"
    args = ["--quick", "--workers", "0", "--out", str(out), "--"]
    args += ["--controllers", "pid", "--duration", "51", "--warmup", "45", "--references", "zigzag"]
    args += ["--scenarios", "nominal"]  # one PID run: its filter's model is learned
    assert load("bench_closed_loop").main(args) == 0
    res = json.loads(out.read_text())
    assert set(res["wall_s"]) == {"torch", "fused"} and res["runs"] == 1
    assert 0 <= res["rel_diff"]["estimate_rmse_total"]["max"] < 0.5


@needs_cc
def test_bench_products_times_every_product_against_the_ceiling(tmp_path, capsys):
    mod = load("bench_products")
    out = tmp_path / "products.json"
    assert mod.main(["--quick", "--repeats", "1", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["ceiling_macs_per_s"] > 0
    assert [c["product"] for c in res["cases"]] == [c[0] for c in mod.CASES]
    # each case's count of multiply-adds is its shape's (n terms x rows x columns)
    assert [c["macs"] for c in res["cases"]] == [n * rows * b for _, _, _, n, rows, b, _, _ in mod.CASES]
    assert all(c["seconds"] > 0 for c in res["cases"])
