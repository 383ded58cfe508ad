"""The figure of one ``auv track`` run: reference vs actual per axis with the model's uncertainty band,
thrust, stored points and solve time."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .plots import plt, save_png


def track_figure(cols: dict, path: Path, summary: dict) -> None:
    t = np.asarray(cols["t"], dtype=float)
    fig, axes = plt.subplots(5, 1, figsize=(11, 12), sharex=True)
    for ax, a, unit in zip(axes[:3], "uvr", ("m/s", "m/s", "rad/s")):
        ax.plot(t, cols[f"ref_{a}"], "k--", lw=1, label="reference")
        ax.plot(t, cols[a], lw=1, label="actual")
        pred = np.asarray(cols[f"pred_{a}"], dtype=float)
        unc = np.asarray(cols["unc"], dtype=float)
        if np.isfinite(pred).any():
            ax.fill_between(
                t, pred - 2 * unc, pred + 2 * unc, color="C1", alpha=0.3, lw=0, label="model: next step ± 2 std"
            )
        ax.set_ylabel(f"{a} [{unit}]")
    axes[0].legend(loc="upper right", fontsize=8)
    c = summary["config"]
    axes[0].set_title(
        f"{c['controller']} / {c['strategy']} on {c['scenario']}: RMSE total {summary['rmse_total']:.4f} "
        f"(after {c['warmup']:g} s)"
    )
    for j in range(3):
        axes[3].plot(t, cols[f"n{j + 1}"], lw=0.8, label=f"n{j + 1}")
    axes[3].set_ylabel("command")
    axes[3].legend(loc="upper right", fontsize=8)
    stored = np.asarray(cols["stored"], dtype=float) == 1
    axes[4].plot(t, cols["solve_ms"], lw=0.6, color="C2", label="solve time [ms]")
    axes[4].set_ylabel("solve [ms]")
    if stored.any():
        ax2 = axes[4].twinx()
        ax2.plot(t, np.cumsum(stored), color="C3", lw=1, label="stored points")
        ax2.set_ylabel("stored points")
    if summary.get("fault_time") is not None:
        for ax in axes:
            ax.axvline(summary["fault_time"], color="r", lw=0.8, alpha=0.6)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    save_png(fig, path)
