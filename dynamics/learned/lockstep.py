"""Many replay runs stepped in lockstep over one stream, their retrains fitted as one tensor program.

Each run keeps what makes it a run: its own model (weights, Adam state, generator), strategy, buffer
and early stopping. At each stream point every run measures the point's uncertainty and asks its
strategy; the runs that stored it are then retrained together by
:func:`~dynamics.learned.models.fit_together`, which gives each the numbers its own ``fit`` would
have (tests/test_lockstep.py checks a batch against the runs alone). A run that does not retrain at
a point is simply left out of that point's fit.

Only runs whose models share a :func:`~dynamics.learned.models.batch_key` (dense ensembles of one
configuration) can be stepped together; :func:`groups` sorts a sweep's runs into such batches.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable, Sequence
from typing import TypeVar

import numpy as np

from .models import EnsembleModel, batch_key
from .online import Decision, OnlineLearner, Record, RunResult, Stream, evaluate, offline_result
from .training import SharedFits

Progress = Callable[[int, int], None]
T = TypeVar("T")


def run_streams(
    learners: Sequence[OnlineLearner], stream: Stream, progress: Progress | None = None, chunk: int = 40
) -> list[RunResult]:
    """:func:`~dynamics.learned.online.run_stream` for every learner over the same ``stream``, their
    retrains trained together (:class:`~dynamics.learned.training.SharedFits`). Each learner goes
    through the stream at its own pace: one that does not store a point, or whose retrain has ended,
    moves on while the others train. Every learner's model must share one batch key. ``progress``
    gets the points done by the slowest run. Each result's ``wall_s`` is its share of the batch's time
    (the batch's time / the number of runs); ``batch`` is that number."""
    if not learners:
        return []
    keys = {batch_key(lr.model, lr.max_epochs) for lr in learners}
    if None in keys or len(keys) != 1:
        raise ValueError("run_streams: every learner needs a dense ensemble of one configuration")
    t0 = time.perf_counter()
    models: list[EnsembleModel] = [lr.model for lr in learners]  # type: ignore[misc]
    cfg = models[0].config
    max_epochs = cfg.max_epochs if learners[0].max_epochs is None else int(learners[0].max_epochs)
    fits = SharedFits(
        [m.trainer for m in models], learners[0].buffer.capacity, cfg.batch_size, max_epochs, cfg.patience, chunk
    )
    T = len(stream.X)
    at = [0] * len(learners)  # the next point of each run (-1: its warm start is fitting)
    records: list[Record | None] = [None] * len(learners)
    pending: dict[int, Decision] = {}

    def start(k: int) -> None:
        lr = learners[k]
        x, y = models[k]._training_data(lr.buffer.X, lr.buffer.Y)
        fits.start(k, x, y)

    def advance(k: int) -> None:
        """Offer run k its next points until one is stored (its retrain starts) or the stream ends."""
        lr, rec = learners[k], records[k]
        assert rec is not None
        while at[k] < T:
            d = lr.offer(stream.X[at[k]], stream.Y[at[k]])
            if d.stored:
                pending[k] = d
                start(k)
                return
            rec.add(at[k], d)
            at[k] += 1

    for k, lr in enumerate(learners):
        lr.warm_start(stream.init_X, stream.init_Y, fit=False)
        at[k] = -1
        start(k)
    done = 0
    while fits.busy:
        for k, report in fits.epoch():
            models[k]._count(report)
            learners[k].retrained()
            if at[k] < 0:  # the warm start's fit
                learners[k].retrains -= 1  # the initial fit is not a stream retrain
                records[k] = Record(learners[k], stream)
                at[k] = 0
            else:
                d = pending.pop(k)
                rec = records[k]
                assert rec is not None
                rec.add(at[k], Decision(d.uncertainty, True, d.slot, True))
                at[k] += 1
            advance(k)
        slowest = min(max(a, 0) for a in at)
        if progress is not None and slowest > done:
            done = slowest
            progress(done, T)
    if progress is not None and done < T:
        progress(T, T)
    share = (time.perf_counter() - t0) / len(learners)
    results = []
    for rec in records:
        assert rec is not None
        r = rec.result(share)
        r.summary["batch"] = len(learners)
        results.append(r)
    return results


def run_offline_many(
    models: Sequence[EnsembleModel],
    stream: Stream,
    max_epochs: int,
    patience: int,
    batch_size: int | None = None,
    eval_every: int = 10,
    progress: Progress | None = None,
    chunk: int = 40,
) -> list[RunResult]:
    """:func:`~dynamics.learned.online.run_offline` for several models (seeds) as one tensor program:
    the members that have stopped leave it (the Offline bound's patience of 30 lets members run for
    very different numbers of epochs). The models must share a batch key."""
    if not models:
        return []
    keys = {batch_key(m) for m in models}
    if None in keys or len(keys) != 1:
        raise ValueError("run_offline_many: the models must be dense ensembles of one configuration")
    t0 = time.perf_counter()
    X = np.concatenate([stream.init_X, stream.X])
    Y = np.concatenate([stream.init_Y, stream.Y])
    bs = models[0].config.batch_size if batch_size is None else int(batch_size)
    fits = SharedFits([m.trainer for m in models], len(X), bs, max_epochs, patience, chunk)
    rows: list[list[tuple[int, float, float]]] = [[] for _ in models]

    def hook(k: int) -> Callable[[int], None]:
        def on_epoch(j: int) -> None:
            if (j + 1) % eval_every == 0:
                rows[k].append((j + 1, *evaluate(models[k], stream)))
            if k == 0 and progress is not None:
                progress(j + 1, max_epochs)

        return on_epoch

    for k, m in enumerate(models):
        x, y = m._training_data(X, Y)
        fits.start(k, x, y, on_epoch=hook(k))
    reports = {}
    while fits.busy:
        for k, report in fits.epoch():
            models[k]._count(report)
            reports[k] = report
    share = (time.perf_counter() - t0) / len(models)
    results = [offline_result(m, stream, rows[k], reports[k], share, len(X)) for k, m in enumerate(models)]
    for r in results:
        r.summary["batch"] = len(models)
    return results


def groups(items: Sequence[T], key: Callable[[T], Hashable | None], size: int) -> list[list[T]]:
    """Sort ``items`` into batches of at most ``size`` that share ``key`` (None: a batch of its own),
    in the order their keys first appear; a key's items are cut in order into batches of even sizes
    (so a caller that sorts them by cost puts the costly runs together: a batch is as fast as its
    busiest runs, and many of them fill it best)."""
    by_key: dict[Hashable, list[T]] = {}
    alone: list[list[T]] = []
    for it in items:
        k = key(it)
        if k is None:
            alone.append([it])
        else:
            by_key.setdefault(k, []).append(it)
    out: list[list[T]] = []
    for members in by_key.values():
        n = -(-len(members) // max(1, size))  # batches for this key
        cuts = [-(-j * len(members) // n) for j in range(n + 1)]
        out += [members[a:b] for a, b in zip(cuts[:-1], cuts[1:])]
    return out + alone
