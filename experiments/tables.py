"""Tables: one renderer for the terminal and for markdown, one definition of "mean ± std", and the
replay's table in the paper's layout (rows are metrics, columns strategies, cells mean ± std over
seeds with the paper's figure beside it).

"mean ± std" everywhere in this project is the mean and the *sample* standard deviation (ddof = 1,
the unbiased variance) over the values (seeds, cases); one value has no spread (std 0 is shown as
the value alone).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .paper import METRIC_LABELS, METRICS, STRATEGY_ORDER, paper_value


def mean_std(values) -> tuple[float | None, float | None]:
    """(mean, sample std) of the finite values; (None, None) for none, std 0 for one."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return None, None
    return float(v.mean()), (float(v.std(ddof=1)) if len(v) > 1 else 0.0)


def fmt_mean_std(values, digits: int = 4) -> str:
    """ "mean ± std" (sample std) of the finite values, the value alone for one, "—" for none."""
    v = [x for x in values if x is not None and np.isfinite(x)]
    m, s = mean_std(v)
    if m is None:
        return "—"
    return f"{m:.{digits}f} ± {s:.{digits}f}" if len(v) > 1 else f"{m:.{digits}f}"


def render_table(
    header: Sequence[str] | None,
    body: Sequence[Sequence],
    markdown: bool = False,
    style: str | None = None,
    indent: int = 0,
) -> str:
    """A table as markdown (``| a | b |``) or fixed-width text for the terminal (columns padded, a
    dashed line under the header; no header: aligned name / value lines). Cells are str()-ed."""
    markdown = markdown or style == "markdown"
    rows = [[str(c) for c in r] for r in body]
    head = [str(h) for h in header] if header is not None else None
    pad = " " * indent
    if markdown:
        assert head is not None, "a markdown table needs a header"
        lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(pad + x for x in lines)
    allr = ([head] if head else []) + rows
    ncol = max(len(r) for r in allr)
    widths = [max(len(r[i]) for r in allr if i < len(r)) for i in range(ncol)]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    out = []
    if head:
        out += [line(head), "  ".join("-" * w for w in widths)]
    out += [line(r) for r in rows]
    return "\n".join(pad + x for x in out)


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
            mean, std = mean_std(vals)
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


def rows(
    table: Mapping[str, Mapping[str, Cell]], with_paper: bool = True, columns: Sequence[str] | None = None
) -> tuple[list[str], list[list[str]]]:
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
    lines = [f"### {title}", ""] if title else []
    lines.append(render_table(header, body, markdown=True))
    note = "cells: mean ± std (sample std) over seeds" if (seeds or 0) > 1 else "cells: one seed"
    lines += [
        "",
        f"{note}; the paper's figure in parentheses. Offline: its final test MSE (no checkpoint chosen on the "
        "test set).",
    ]
    return "\n".join(lines) + "\n"


def terminal(table: Mapping[str, Mapping[str, Cell]], title: str | None = None) -> str:
    """A fixed-width rendering for the terminal."""
    header, body = rows(table)
    return ((title + "\n") if title else "") + render_table(header, body)


def tidy_rows(summaries: Mapping[str, Mapping], uqs: Sequence[str]) -> tuple[list[str], list[list]]:
    """Long format with numbers: uq, strategy, metric, mean, std, n, paper."""
    header = ["uq", "strategy", "metric", "mean", "std", "n_seeds", "paper"]
    out = []
    for uq in uqs:
        for strategy, row in aggregate(summaries, uq).items():
            for metric, c in row.items():
                out.append([uq, strategy, metric, c.mean, c.std, c.n, c.paper])
    return header, out
