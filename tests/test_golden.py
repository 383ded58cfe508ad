"""Golden-file regression tests (as do-mpc's closed-loop tests): short ``auv replay``, ``auv track`` and
``auv estimate`` runs compared with the numbers stored in tests/golden/.

A difference beyond the tolerance fails with the largest one named. Two kinds of run, two tolerances:
- runs with no learning in the loop (PID and the oracle QP acting on the raw measurement; the replay
  and the filters, where what is learned does not feed back into the data) are deterministic up to
  the last bits of float kernels: compared to 1e-4 relative, time series included;
- closed loops that learn online are chaotic: a last-bit difference (another CPU's float32 kernel, a
  reordered sum) changes a retrain, hence the data, hence the model; over 75 s their RMSE moves by up
  to ~10% with no change of logic. Their summary figures are compared to 30% (a 2x regression fails).
After an intended change, regenerate with ``AUV_UPDATE_GOLDEN=1 python -m pytest tests/test_golden.py``
and say in the commit why the numbers moved.

The replay and the learned filter are deterministic on one CPU but not across CPUs: their early
stopping decides on the last bits, and MKL's float32 kernels round differently on another CPU (an
AMD EPYC's against the machine the default files were made on; tests/test_lockstep.py has one
such case). So a machine whose arithmetic differs may keep its own files in
``golden/arith-<fingerprint>/`` (``AUV_UPDATE_GOLDEN=arith`` writes them), where the fingerprint is a
hash of the bits of a short, fixed torch training run (:func:`fingerprint`). A machine with such a
folder is compared, to the same tolerances, with its own files; so is the machine the default files
were made on, once its fingerprint is in ``golden/default-fingerprint.txt`` (``AUV_UPDATE_GOLDEN=1``
writes it; none is recorded yet, as the default files predate the fingerprint). On any other
machine the arithmetic is unknown, and those bit-sensitive runs are compared with the default files
as the learning loops are: their summary figures to 30%, their time series not at all (on this AMD
the default replay's traces differ by up to 55%, its summaries by up to 13%), with a warning that
says how to make the machine's own files. A 2x regression still fails there.
"""

import csv
import functools
import hashlib
import json
import math
import os
import warnings
from pathlib import Path

import pytest

from experiments.cli import main

GOLDEN = Path(__file__).with_name("golden")
UPDATE = os.environ.get("AUV_UPDATE_GOLDEN", "")  # "1": the default files; "arith": this machine's own
RTOL, ATOL = 1e-4, 1e-9
CROSS_CPU_RTOL = 0.3  # a bit-sensitive run on a machine of unknown arithmetic: as the learning loops
DEFAULT_FINGERPRINT = GOLDEN / "default-fingerprint.txt"


@functools.cache
def fingerprint() -> str:
    """The bits of a short, fixed training run on the torch engine (a 5-member 16x16 ensemble, three
    epochs of batch 16, one thread): equal on machines whose float32 kernels round alike."""
    import torch

    from dynamics.learned.nn import stack_from
    from dynamics.learned.training import Trainer

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g = torch.Generator().manual_seed(0)
        x, y = torch.randn(100, 6, generator=g), torch.randn(100, 3, generator=g)
        t = Trainer(stack_from(6, 3, (16, 16)), 5, torch.Generator().manual_seed(1), 1e-2)
        t.fit(x, y, batch_size=16, max_epochs=3, patience=3)
        return hashlib.sha256(t.theta.numpy().tobytes()).hexdigest()[:16]
    finally:
        torch.set_num_threads(threads)


def golden_path(name: str) -> Path:
    """This machine's own file if it has one (``golden/arith-<fingerprint>/``), else the default."""
    own = GOLDEN / f"arith-{fingerprint()}" / f"{name}.json"
    if UPDATE == "arith" or (UPDATE != "1" and own.exists()):
        return own
    return GOLDEN / f"{name}.json"


def known_arithmetic(path: Path) -> bool:
    """Whether ``path`` was made on a machine whose float32 kernels round as this one's do: its own
    file, or the default files on the machine whose fingerprint they record."""
    if path.parent != GOLDEN:
        return True
    return DEFAULT_FINGERPRINT.exists() and fingerprint() in DEFAULT_FINGERPRINT.read_text().split()


def compared(name: str, want: dict, rtol: float, bit_sensitive: bool, path: Path) -> tuple[dict, float]:
    """The golden figures to compare and their tolerance: all of them to ``rtol``, or, for a
    bit-sensitive run on a machine of unknown arithmetic, the summary figures to CROSS_CPU_RTOL."""
    if not bit_sensitive or known_arithmetic(path):
        return want, rtol
    warnings.warn(
        f"{name}: this machine's float32 arithmetic (fingerprint {fingerprint()}) is not the one {path} was "
        f"made with, so only its summary figures are compared, to {CROSS_CPU_RTOL:g}; for the strict check, "
        "write this machine's own files with AUV_UPDATE_GOLDEN=arith python -m pytest tests/test_golden.py",
        stacklevel=3,
    )
    return {k: v for k, v in want.items() if "_trace." not in k}, max(rtol, CROSS_CPU_RTOL)


def flatten(x, prefix=""):
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    if isinstance(x, (list, tuple)):
        out = {}
        for i, v in enumerate(x):
            out.update(flatten(v, f"{prefix}{i}."))
        return out
    return {prefix[:-1]: x}


def check(name: str, got: dict, rtol: float = RTOL, bit_sensitive: bool = False) -> None:
    """``got`` against the golden file ``name`` to ``rtol``. ``bit_sensitive``: a run whose figures
    depend on the last bits of float32 kernels (see the module's text)."""
    path = golden_path(name)
    if UPDATE:
        path.parent.mkdir(exist_ok=True)
        path.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        if UPDATE == "1" and bit_sensitive:
            DEFAULT_FINGERPRINT.write_text(fingerprint() + "\n")
        pytest.skip(f"wrote {path}")
    want = json.loads(path.read_text())
    g, w = flatten(got), flatten(want)
    assert set(g) == set(w), f"{name}: keys differ: missing {sorted(set(w) - set(g))}, new {sorted(set(g) - set(w))}"
    w, rtol = compared(name, w, rtol, bit_sensitive, path)
    worst, where = 0.0, None
    for k, a in w.items():
        b = g[k]
        if isinstance(a, str) or a is None or isinstance(a, bool):
            assert b == a, f"{name}: {k} is {b!r}, golden {a!r}"
            continue
        if math.isnan(a) and math.isnan(b):
            continue
        excess = abs(b - a) / (ATOL + rtol * abs(a))
        if excess > worst:
            worst, where = excess, (k, a, b)
    if worst > 1:
        k, a, b = where
        raise AssertionError(
            f"{name}: the largest difference is at {k}: {b!r} against the golden {a!r} "
            f"(relative {abs(b - a) / max(abs(a), 1e-300):.2e}, tolerance {rtol:g}; {path})"
        )


def column(path: Path, name: str, every: int) -> list[float]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [float(r[name]) if r[name] != "" else float("nan") for r in rows[::every]]


def test_replay_golden(tmp_path, dagon_csv):
    out = tmp_path / "r"
    assert (
        main(
            [
                "replay",
                "--data",
                str(dagon_csv),
                "--strategy",
                "fifo,riro,threshold,reservoir",
                "--limit",
                "60",
                "--hidden",
                "16,16",
                "--members",
                "5",
                "--workers",
                "0",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    got = {}
    for s in ("fifo", "riro", "threshold", "reservoir"):
        d = out / "ensemble" / s / "seed0"
        summ = json.loads((d / "summary.json").read_text())
        got[s] = {k: summ[k] for k in ("min_mse", "mean_r2", "cumulative_mse", "dataset_use", "final_mse", "retrains")}
        got[s]["mse_trace"] = column(d / "metrics.csv", "mse", 10)
        got[s]["uncertainty_trace"] = column(d / "metrics.csv", "uncertainty", 10)
    check("replay", got, rtol=1e-3, bit_sensitive=True)


def track(out, *args: str) -> dict:
    """``auv track`` for 75 s (RMSE after 30 s) with ``args``; its summary."""
    argv = ["track", *args, "--duration", "75", "--warmup", "30", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    return json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("controller", ["pid", "oracle-linear"])
def test_track_golden_deterministic(tmp_path, controller):
    """No learning in the loop: the same numbers to the last bits, the time series too."""
    out = tmp_path / "t"
    s = track(out, "--controller", controller, "--estimator", "raw", "--scenario", "thruster-failure@40")
    got = {k: s[k] for k in ("rmse_u", "rmse_v", "rmse_r", "rmse_total", "effort", "after_fault_rmse_total")}
    for c in ("u", "v", "r", "n1", "est_u"):
        got[c] = column(out / "timeseries.csv", c, 25)
    check(f"track-{controller}", got)


@pytest.mark.parametrize("controller, prior", [("linear", "none"), ("linear", "physics"), ("mppi", "none")])
def test_track_golden_learning(tmp_path, controller, prior):
    """Learning in the loop: chaotic in detail, so the summary figures only, to 30%."""
    extra = ["--samples", "256", "--horizon", "10"] if controller == "mppi" else []
    s = track(tmp_path / "t", "--controller", controller, "--prior", prior, *extra)
    got = {k: s[k] for k in ("rmse_total", "effort", "dataset_use", "estimate_rmse_total")}
    check(f"track-{controller}-{prior}", got, rtol=0.3)


def test_estimate_golden(tmp_path):
    out = tmp_path / "e"
    assert (
        main(
            [
                "estimate",
                "--source",
                "sim",
                "--duration",
                "90",
                "--calibration",
                "90",
                "--estimator",
                "ukf-learned-q,ukf-physics,random-walk",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    got = {"tuned_g": s["tuned_g"]}
    for n in ("ukf-learned-q", "ukf-physics", "random-walk"):
        got[n] = {k: s[n][k] for k in ("rmse_u", "rmse_v", "rmse_r", "nees_mean", "nees_in_bounds", "coverage_2sigma")}
        got[n]["dropout_rmse_u"] = s[n]["in_dropout"]["rmse_u"]
    check("estimate", got, rtol=1e-3, bit_sensitive=True)


def _scaled(x, factor: float, traces: float = 1.0):
    """A golden file's figures with every summary number times ``factor`` and every trace number times
    ``traces``."""
    if isinstance(x, dict):
        return {k: _scaled(v, factor, traces) if not k.endswith("_trace") else _scaled(v, traces) for k, v in x.items()}
    if isinstance(x, list):
        return [_scaled(v, factor, traces) for v in x]
    return x * factor if isinstance(x, float) else x


def test_a_machine_of_unknown_arithmetic_compares_bit_sensitive_runs_loosely(monkeypatch, tmp_path):
    """No own files and not the default files' machine: the replay's summaries to 30%, its traces not
    at all, with a warning; a 2x regression still fails. A known machine stays strict."""
    if UPDATE:
        pytest.skip("writing golden files")
    want = json.loads((GOLDEN / "replay.json").read_text())
    monkeypatch.setattr(f"{__name__}.fingerprint", lambda: "unknown-cpu-0000")
    assert golden_path("replay") == GOLDEN / "replay.json" and not known_arithmetic(GOLDEN / "replay.json")
    with pytest.warns(UserWarning, match="AUV_UPDATE_GOLDEN=arith"):
        check("replay", _scaled(want, 1.2, traces=1.6), rtol=1e-3, bit_sensitive=True)
    with pytest.warns(UserWarning), pytest.raises(AssertionError, match="largest difference"):
        check("replay", _scaled(want, 2.0), rtol=1e-3, bit_sensitive=True)
    with pytest.raises(AssertionError, match="tolerance 0.001"):  # not bit-sensitive: strict anywhere
        check("replay", _scaled(want, 1.2), rtol=1e-3)
    # the default files' own machine, once its fingerprint is recorded, is strict
    recorded = tmp_path / "default-fingerprint.txt"
    recorded.write_text("unknown-cpu-0000\n")
    monkeypatch.setattr(f"{__name__}.DEFAULT_FINGERPRINT", recorded)
    assert known_arithmetic(GOLDEN / "replay.json")
    with pytest.raises(AssertionError, match="tolerance 0.001"):
        check("replay", _scaled(want, 1.2), rtol=1e-3, bit_sensitive=True)
    for own in GOLDEN.glob("arith-*"):  # a machine with its own files is strict
        monkeypatch.setattr(f"{__name__}.fingerprint", lambda own=own: own.name.removeprefix("arith-"))
        assert golden_path("replay") == own / "replay.json" and known_arithmetic(own / "replay.json")
        with pytest.raises(AssertionError, match="tolerance 0.001"):
            check("replay", _scaled(json.loads((own / "replay.json").read_text()), 1.2), rtol=1e-3, bit_sensitive=True)
