"""`auv replay`: the paper's online-learning experiment on a logged stream, many runs in parallel.

A run is (uq, strategy, seed); it writes ``DIR/<uq>/<strategy>/seed<k>/metrics.csv`` and
``summary.json`` (summary last, both atomically). A run whose summary exists with the same config is
skipped, so a killed sweep resumes where it stopped; ``force`` redoes it.
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dynamics.data import Dataset, load_dagon
from dynamics.io import RunMismatch, atomic_write_csv, atomic_write_json, load_finished
from dynamics.learned.buffers import make_strategy
from dynamics.learned.lockstep import groups, run_offline_many, run_streams
from dynamics.learned.models import ModelConfig, make_model
from dynamics.learned.online import METRIC_COLUMNS, OnlineLearner, RunResult, make_stream, run_offline, run_stream

from .executors import Pool, Reporter, make_pool, run_jobs
from .progress import Bars


@dataclass(frozen=True)
class OfflineConfig:
    """How the Offline upper bound trains: once on all training data until early stopping fires."""

    max_epochs: int = 3000
    patience: int = 30
    batch_size: int = 32
    eval_every: int = 10


@dataclass(frozen=True)
class RunSpec:
    """Everything that determines one run's numbers (and nothing that does not)."""

    uq: str
    strategy: str
    seed: int
    params: dict
    model: dict
    buffer: int
    data: str
    data_sha256: str
    split: str = "subsampled_sequential"
    eval_split: str = "test"
    limit: int | None = None
    scaling: str = "none"
    offline: dict = field(default_factory=dict)
    tag: str = ""  # a sub-folder of its own (auv tune: the trial's number); not part of the identity

    @property
    def key(self) -> str:
        return f"{self.tag + '/' if self.tag else ''}{self.uq}/{self.strategy}/seed{self.seed}"

    def config(self) -> dict:
        """The run's identity, stored in summary.json and compared on resume (the path may differ)."""
        d = asdict(self)
        d.pop("data")
        d.pop("tag")
        if self.strategy != "offline":
            d.pop("offline")
        return d


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def run_dir(out: Path, spec: RunSpec) -> Path:
    return out / spec.key


_LOADED: dict[tuple, Dataset] = {}  # a worker's last log: the runs of a sweep share one file


def _load(path: str, sha256: str) -> Dataset:
    """The log at ``path``, parsed once per worker process and reused while the file's size and
    modification time stay what they were (parsing and checking 11,567 rows takes 0.2-0.4 s, a
    tenth of a 400-point run on the fused engine)."""
    try:
        st = os.stat(path)
    except OSError:
        return load_dagon(path)  # its one-line DataError
    key = (path, sha256, st.st_size, st.st_mtime_ns)
    if key not in _LOADED:
        _LOADED.clear()
        data = load_dagon(path)
        for a in (data.X, data.Y):
            a.flags.writeable = False  # shared by the worker's runs: none may change it
        _LOADED[key] = data
    return _LOADED[key]


def _stream_and_model(spec: RunSpec):
    data = _load(spec.data, spec.data_sha256)
    stream = make_stream(
        data, buffer=spec.buffer, split=spec.split, limit=spec.limit, evaluate_on=spec.eval_split, scaling=spec.scaling
    )
    cfg = ModelConfig(**{**spec.model, "hidden": tuple(spec.model["hidden"])})
    model = make_model(spec.uq, data.X.shape[1], data.Y.shape[1], cfg, seed=spec.seed)
    return data, stream, model


def _learner(spec: RunSpec, model, data) -> OnlineLearner:
    rng = np.random.default_rng([spec.seed, 7919])
    strategy = make_strategy(spec.strategy, rng, **spec.params)
    return OnlineLearner(model, strategy, spec.buffer, data.X.shape[1], data.Y.shape[1])


def _finish(spec: RunSpec, result: RunResult) -> RunResult:
    result.summary["schema"] = SCHEMA
    result.summary["config"] = spec.config()
    return result


def execute(spec: RunSpec, report: Callable[[int, int], None] | None = None) -> RunResult:
    """Run one replay in this process (the worker side). Deterministic given the spec."""
    data, stream, model = _stream_and_model(spec)
    if spec.strategy == "offline":
        off = OfflineConfig(**spec.offline)
        result = run_offline(model, stream, off.max_epochs, off.patience, off.batch_size, off.eval_every, report)
    else:
        result = run_stream(_learner(spec, model, data), stream, report)
    return _finish(spec, result)


def batch_key(spec: RunSpec) -> tuple | None:
    """What runs must share to be stepped together over one stream (None: it runs alone): the
    ensemble's streaming runs of one model configuration on one stream. Runs on the fused engine go
    alone: each of their fits is one C call, which stepping runs together epoch by epoch would cut
    into one call per epoch (tests/test_fused.py: a run's bits are the same either way)."""
    if spec.uq != "ensemble" or spec.model.get("engine", "torch") == "fused":
        return None
    model = tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in sorted(spec.model.items()))
    stream = (spec.buffer, spec.data, spec.data_sha256, spec.split, spec.eval_split, spec.limit, spec.scaling)
    if spec.strategy == "offline":  # seeds of the Offline bound: one long fit each, trained together
        return ("offline", model, tuple(sorted(spec.offline.items())), *stream)
    return (model, *stream)


def execute_batch(specs: Sequence[RunSpec], report: Callable[[int, int], None] | None = None) -> list[RunResult]:
    """Several runs sharing a :func:`batch_key`, stepped together (``dynamics.learned.lockstep``):
    each gives the numbers it gives alone (tests/test_lockstep.py), in less time."""
    if len(specs) == 1:
        return [execute(specs[0], report)]
    if len({batch_key(s) for s in specs}) != 1 or batch_key(specs[0]) is None:
        raise ValueError("execute_batch: the runs must share a batch key")
    built = [_stream_and_model(spec) for spec in specs]
    stream = built[0][1]
    if specs[0].strategy == "offline":
        off = OfflineConfig(**specs[0].offline)
        models = [m for _, _, m in built]
        results = run_offline_many(models, stream, off.max_epochs, off.patience, off.batch_size, off.eval_every, report)
    else:
        learners = [_learner(spec, model, data) for spec, (data, _, model) in zip(specs, built)]
        results = run_streams(learners, stream, report)
    return [_finish(spec, r) for spec, r in zip(specs, results)]


def _run_task(specs: list[RunSpec], reporter: Reporter | None) -> list[RunResult]:
    return execute_batch(specs, reporter)


def write_result(out: Path, spec: RunSpec, result: RunResult) -> Path:
    d = run_dir(out, spec)
    atomic_write_csv(d / "metrics.csv", columns={c: result.metrics[c] for c in METRIC_COLUMNS})
    atomic_write_json(d / "summary.json", result.summary)  # last: its presence marks the run done
    return d


# rough share of stream points each strategy retrains on (scheduling order only)
EXPECTED_COST = {
    "fifo": 1.0,
    "firo": 1.0,
    "greedy": 0.6,  # its 8-unit net trains faster than the others' 32x32
    "offline": 1.0,
    "threshold": 0.3,
    "riro": 0.25,
    "adaptive-threshold": 0.25,
    "threshold-greedy": 0.1,
    "reservoir": 0.05,
}


SCHEMA = 2  # of a run's summary.json; a summary of another schema is not reused


class ConfigMismatch(ValueError):
    pass


def load_done(out: Path, spec: RunSpec) -> dict | None:
    """The stored summary of a finished run with the same config, None if not finished."""
    try:
        return load_finished(run_dir(out, spec) / "summary.json", spec.config(), SCHEMA)
    except RunMismatch as exc:
        raise ConfigMismatch(str(exc)) from None


@dataclass
class SweepResult:
    summaries: dict[str, dict]  # key -> summary
    failed: dict[str, str]  # key -> one-line error
    skipped: list[str]


def sweep(
    specs: Sequence[RunSpec],
    out: Path,
    workers: int = 2,
    scheduler: str | None = None,
    force: bool = False,
    show_progress: bool = True,
    pool: Pool | None = None,
    batch: int | None = None,
) -> SweepResult:
    """Run every spec (skipping finished ones), writing each result as it completes.

    Runs that share a :func:`batch_key` are stepped together in batches of at most ``batch`` runs
    (default: enough batches of each key to keep every worker busy; 1: every run alone, the per-run
    path); one batch is one job for the pool or the Dask cluster, and its runs are written when it
    ends."""
    summaries: dict[str, dict] = {}
    skipped: list[str] = []
    todo: list[RunSpec] = []
    for spec in specs:
        done = None if force else load_done(out, spec)
        if done is not None:
            summaries[spec.key] = done
            skipped.append(spec.key)
        else:
            todo.append(spec)
    failed: dict[str, str] = {}
    if not todo:
        return SweepResult(summaries, failed, skipped)
    jobs = plan_batches(todo, workers, batch)
    bars = Bars(total_runs=len(todo), enabled=show_progress)
    try:
        if pool is None:
            with make_pool(workers, scheduler) as p:
                _drive(p, jobs, out, bars, summaries, failed)
        else:
            _drive(pool, jobs, out, bars, summaries, failed)
    finally:
        bars.close()
    return SweepResult(summaries, failed, skipped)


def _cost(job: list[RunSpec]) -> float:
    """A batch's rough cost: its runs' work over the speed-up of stepping them together."""
    return sum(EXPECTED_COST.get(s.strategy, 0.5) for s in job) / len(job) ** 0.5


def plan_batches(todo: Sequence[RunSpec], workers: int, batch: int | None) -> list[list[RunSpec]]:
    """The jobs, costliest first (less idle tail): each key's runs (one model configuration on one
    stream) sorted by cost and cut in order into batches of at most ``batch`` runs, by default into
    one batch per worker, so the costly runs share a batch and every worker has one of each key.
    (One batch per key and a split only for idle workers left the 18 runs of the paper's 2x32
    presets on one core: 13.1 min for the 27-run table against 11.5.)"""
    per_key: dict = {}
    for s in todo:
        per_key.setdefault(batch_key(s), []).append(s)
    jobs: list[list[RunSpec]] = []
    for key, runs in per_key.items():
        runs = sorted(runs, key=lambda s: -EXPECTED_COST.get(s.strategy, 0.5))
        if key is None:
            jobs += [[r] for r in runs]
            continue
        size = max(1, int(batch)) if batch is not None else -(-len(runs) // max(1, workers))
        jobs += groups(runs, batch_key, size)
    jobs.sort(key=_cost, reverse=True)
    return jobs


def _job_key(specs: list[RunSpec]) -> str:
    return specs[0].key if len(specs) == 1 else f"{specs[0].key} +{len(specs) - 1}"


def _drive(pool: Pool, jobs, out, bars, summaries, failed) -> None:
    def done(key, specs, results):
        for spec, result in zip(specs, results):
            write_result(out, spec, result)
            summaries[spec.key] = result.summary

    errors = run_jobs(pool, [(_job_key(g), g) for g in jobs], _run_task, bars, done, runs=len)
    by_key = {_job_key(g): g for g in jobs}
    for key, msg in errors.items():
        for spec in by_key[key]:
            failed[spec.key] = msg
    if failed:
        for key, msg in failed.items():
            print(f"auv replay: run {key} failed: {msg}", file=sys.stderr)
