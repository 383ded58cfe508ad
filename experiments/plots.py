"""Replay figures: test MSE, R², incoming uncertainty and cumulative MSE over the stream,
one line per strategy (the mean over seeds)."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dynamics.io import atomic_write_bytes  # noqa: E402

FIGURES = {
    "mse": ("test MSE", True),
    "r2": ("test R²", False),
    "uncertainty": ("incoming point's uncertainty (mean std)", True),
    "cumulative_mse": ("cumulative MSE", False),
}


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        cols: dict[str, list[float]] = {k: [] for k in r.fieldnames or []}
        for row in r:
            for k, v in row.items():
                cols[k].append(float(v) if v != "" else np.nan)
    return {k: np.asarray(v) for k, v in cols.items()}


def _smooth(y: np.ndarray, w: int) -> np.ndarray:
    if w <= 1 or len(y) < w:
        return y
    k = np.ones(w) / w
    return np.convolve(np.nan_to_num(y, nan=np.nanmean(y)), k, mode="same")


def save_png(fig, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def replay_figures(runs: Mapping[str, Sequence[Path]], out_dir: Path, title: str) -> list[Path]:
    """runs: strategy -> metrics.csv paths (one per seed). Writes out_dir/<figure>.png."""
    data = {s: [read_metrics(p) for p in paths] for s, paths in runs.items() if paths}
    written = []
    for key, (label, logy) in FIGURES.items():
        fig, ax = plt.subplots(figsize=(8, 4.2))
        for strategy, seeds in data.items():
            if strategy == "offline":
                finals = [m["mse"][-1] for m in seeds if key == "mse"]
                if finals:
                    ax.axhline(float(np.mean(finals)), color="k", ls="--", lw=1, label="offline (final)")
                continue
            n = min(len(m["iteration"]) for m in seeds)
            y = np.nanmean(np.stack([m[key][:n] for m in seeds]), axis=0)
            if key == "uncertainty":
                y = _smooth(y, 25)
            ax.plot(seeds[0]["iteration"][:n], y, lw=1.2, label=strategy)
        if logy:
            ax.set_yscale("log")
        if key == "r2":
            ax.set_ylim(-1.0, 1.0)
        ax.set_xlabel("stream iteration")
        ax.set_ylabel(label)
        ax.set_title(f"{title}: {label}")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, ncol=2)
        path = out_dir / f"{key}.png"
        save_png(fig, path)
        written.append(path)
    return written
