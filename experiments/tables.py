"""The results table in the paper's layout: rows are metrics, columns strategies, cells mean ± std
over seeds with the paper's figure beside it."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .paper import METRIC_LABELS, METRICS, STRATEGY_ORDER, paper_value


@dataclass(frozen=True)
class Cell:
    mean: float | None
    std: float | None
    n: int
    paper: float | None


def _value(summary: Mapping, metric: str) -> float | None:
    v = summary.get(metric)
    if v is None:
        return None
    v = float(v)
    return 100.0 * v if metric == "dataset_use" else v  # the table shows dataset use in percent


def aggregate(summaries: Mapping[str, Mapping], uq: str) -> dict[str, dict[str, Cell]]:
    """summaries keyed 'uq/strategy/seedK' -> {strategy: {metric: Cell}} for one uq."""
    by_strategy: dict[str, list[Mapping]] = {}
    for key, s in summaries.items():
        k_uq, strategy, _ = key.split("/")
        if k_uq == uq:
            by_strategy.setdefault(strategy, []).append(s)
    order = [s for s in STRATEGY_ORDER if s in by_strategy] + sorted(set(by_strategy) - set(STRATEGY_ORDER))
    table: dict[str, dict[str, Cell]] = {}
    for strategy in order:
        runs = by_strategy[strategy]
        row = {}
        for metric in METRICS:
            vals = [v for v in (_value(s, metric) for s in runs) if v is not None and np.isfinite(v)]
            mean = float(np.mean(vals)) if vals else None
            std = float(np.std(vals, ddof=1)) if len(vals) > 1 else (0.0 if vals else None)
            row[metric] = Cell(mean, std, len(vals), paper_value(uq, strategy, metric))
        table[strategy] = row
    return table


def _fmt(metric: str, v: float | None) -> str:
    if v is None:
        return "—"
    if metric == "min_mse":
        return f"{v:.5f}" if abs(v) < 0.01 else f"{v:.4f}"
    if metric == "mean_r2":
        return f"{v:.3f}"
    if metric == "cumulative_mse":
        return f"{v:.2f}"
    return f"{v:.1f}"


def cell_text(metric: str, c: Cell, with_paper: bool = True) -> str:
    if c.mean is None:
        text = "—"
    elif c.n > 1:
        text = f"{_fmt(metric, c.mean)} ± {_fmt(metric, c.std)}"
    else:
        text = _fmt(metric, c.mean)
    if with_paper and c.paper is not None:
        text += f" ({_fmt(metric, c.paper)})"
    return text


def rows(table: Mapping[str, Mapping[str, Cell]], with_paper: bool = True,
         columns: Sequence[str] | None = None) -> tuple[list[str], list[list[str]]]:
    """Header [metric, strategies...] and one row per metric; a missing strategy shows "—"."""
    columns = list(table) if columns is None else list(columns)
    header = ["metric", *columns]
    body = [
        [METRIC_LABELS[m]] + [cell_text(m, table[s][m], with_paper) if s in table else "—" for s in columns]
        for m in METRICS
    ]
    return header, body


def markdown(table: Mapping[str, Mapping[str, Cell]], title: str | None = None, seeds: int | None = None) -> str:
    header, body = rows(table)
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join(" --- " for _ in header) + "|")
    lines += ["| " + " | ".join(r) + " |" for r in body]
    note = "cells: mean ± std over seeds" if (seeds or 0) > 1 else "cells: one seed"
    lines += ["", f"{note}; the paper's figure in parentheses. Offline: test MSE of the model trained on all data."]
    return "\n".join(lines) + "\n"


def terminal(table: Mapping[str, Mapping[str, Cell]], title: str | None = None) -> str:
    """A fixed-width rendering for the terminal."""
    header, body = rows(table)
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths))  # noqa: E731
    out = [title] if title else []
    out += [line(header), "  ".join("-" * w for w in widths)] + [line(r) for r in body]
    return "\n".join(out)


def tidy_rows(summaries: Mapping[str, Mapping], uqs: Sequence[str]) -> tuple[list[str], list[list]]:
    """Long format with numbers: uq, strategy, metric, mean, std, n, paper."""
    header = ["uq", "strategy", "metric", "mean", "std", "n_seeds", "paper"]
    out = []
    for uq in uqs:
        for strategy, row in aggregate(summaries, uq).items():
            for metric, c in row.items():
                out.append([uq, strategy, metric, c.mean, c.std, c.n, c.paper])
    return header, out
