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

from .models import EnsembleModel, batch_key
from .online import Decision, OnlineLearner, Record, RunResult, Stream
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


def groups(items: Sequence[T], key: Callable[[T], Hashable | None], size: int) -> list[list[T]]:
    """Sort ``items`` into batches of at most ``size`` that share ``key`` (None: a batch of its own),
    in the order their keys first appear; a key's items are spread evenly over its batches."""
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
        out += [members[j::n] for j in range(n)]
    return out + alone
