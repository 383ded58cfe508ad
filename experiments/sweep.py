"""The one resumable sweep of every command that runs many runs: ``auv replay``, ``auv compare``,
``auv benchmark`` and ``auv tune`` (whose trials' runs are replay runs).

A sweep is a list of :class:`Job`: each names its folder under the sweep's root (``key``), what
determines its numbers (``identity``), what the worker gets (``payload``) and a rough cost. For each
job, :func:`run`

1. reuses a finished run: its ``summary.json`` exists with the same identity and summary schema (one
   with another identity or schema is refused, never patched: ``--force`` redoes it);
2. runs the others, the costliest first, on the executor (a local process pool with one torch thread
   per worker, inline with 0 workers, or a Dask cluster), with one progress bar overall and one per
   run in flight;
3. writes each finished run as it arrives, in the parent (``write``: every file atomically, the
   summary last, so its presence marks the run done);
4. reports a run that failed with its key and the one-line reason, and goes on with the others.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dynamics.io import load_finished

from .executors import Pool, make_pool
from .progress import Bars


@dataclass(frozen=True)
class Job:
    """One run of a sweep: its folder (``key``, relative to the root), its identity (compared on
    resume), what its task gets, and a rough cost (the costliest run first)."""

    key: str
    identity: dict
    payload: Any
    cost: float = 1.0


@dataclass
class Result:
    summaries: dict[str, dict] = field(default_factory=dict)  # key -> summary, finished runs (new or reused)
    failed: dict[str, str] = field(default_factory=dict)  # key -> one-line error
    skipped: list[str] = field(default_factory=list)  # keys reused from an earlier call


def run(
    jobs: Sequence[Job],
    root: Path,
    task: Callable[[Any, Any], Any],
    write: Callable[[Path, Any], dict],
    *,
    schema: int,
    command: str,
    workers: int = 2,
    scheduler: str | None = None,
    force: bool = False,
    progress: bool = True,
    pool: Pool | None = None,
) -> Result:
    """Every job not finished yet: ``task(payload, reporter)`` in a worker, then ``write(folder,
    result) -> summary`` in this process. ``command`` names the sweep in failure messages. A finished
    run of another identity or schema raises :class:`dynamics.io.RunMismatch`."""
    res = Result()
    todo: list[Job] = []
    for job in jobs:
        done = None if force else load_finished(root / job.key / "summary.json", job.identity, schema)
        if done is None:
            todo.append(job)
        else:
            res.summaries[job.key] = done
            res.skipped.append(job.key)
    if not todo:
        return res
    todo.sort(key=lambda j: -j.cost)
    bars = Bars(total_runs=len(todo), enabled=progress)
    try:
        if pool is None:
            with make_pool(workers, scheduler) as p:
                _drive(p, todo, root, task, write, bars, res)
        else:
            _drive(pool, todo, root, task, write, bars, res)
    finally:
        bars.close()
    for key, msg in res.failed.items():
        print(f"{command}: run {key} failed: {msg}", file=sys.stderr)
    return res


def _drive(pool: Pool, todo: list[Job], root: Path, task, write, bars: Bars, res: Result) -> None:
    futures = {}
    for job in todo:
        futures[pool.executor.submit(task, job.payload, pool.reporter(job.key))] = job
        if pool.kind == "inline":
            bars.update(pool.drain())
    pending = set(futures)
    while pending:
        finished, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
        bars.update(pool.drain())
        for f in finished:
            job = futures[f]
            try:
                result = f.result()
                res.summaries[job.key] = write(root / job.key, result)
            except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others
                res.failed[job.key] = f"{type(exc).__name__}: {exc}".splitlines()[0]
                bars.finish(job.key, ok=False)
                continue
            bars.finish(job.key, ok=True)
