"""The figure of one ``auv estimate`` run: estimate vs truth per axis with ±2σ bands, NEES with its
95% bounds, DVL dropouts shaded."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from estimation.metrics import chi2_bounds

from .plots import plt, save_png


def _shade(ax, t, dropout):
    d = np.asarray(dropout, dtype=bool)
    if not d.any():
        return
    edges = np.flatnonzero(np.diff(np.r_[0, d.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[a], t[min(b, len(t)) - 1], color="0.85", lw=0, zorder=0)


def estimate_figure(cols: dict, path: Path, summary: dict) -> None:
    t = np.asarray(cols["t"], dtype=float)
    names = list(summary["config"]["estimators"])
    fig, axes = plt.subplots(4, 1, figsize=(11, 11), sharex=True)
    for ax, a, unit in zip(axes[:3], "uvr", ("m/s", "m/s", "rad/s")):
        _shade(ax, t, cols["dropout"])
        ax.plot(t, cols[f"z_{a}"], ".", ms=1.5, color="0.6", label="measurement")
        ax.plot(t, cols[f"true_{a}"], "k", lw=1, label="truth")
        for i, n in enumerate(names):
            x, s = np.asarray(cols[f"{n}:{a}"]), np.asarray(cols[f"{n}:std_{a}"])
            ax.plot(t, x, lw=0.8, color=f"C{i}", label=n)
            ax.fill_between(t, x - 2 * s, x + 2 * s, color=f"C{i}", alpha=0.15, lw=0)
        ax.set_ylabel(f"{a} [{unit}]")
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    c = summary["config"]
    axes[0].set_title(f"{c['source']} / {c['scenario']}, seed {c['seed']}: estimate ± 2σ (grey: DVL dropout)")
    ax = axes[3]
    _shade(ax, t, cols["dropout"])
    for i, n in enumerate(names):
        ax.semilogy(t, np.maximum(np.asarray(cols[f"{n}:nees"], dtype=float), 1e-6), lw=0.6, color=f"C{i}", label=n)
    lo, hi = chi2_bounds(3)
    for b in (lo, hi):
        ax.axhline(b, color="k", ls="--", lw=0.8)
    ax.set_ylabel("NEES (95% bounds)")
    ax.set_xlabel("t [s]")
    save_png(fig, path)
