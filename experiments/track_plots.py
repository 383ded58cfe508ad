"""The figure of one ``auv track`` run: reference vs actual per axis with the model's uncertainty band,
thrust (and, with ``--prior auto``, the weight of the file's thruster map per output), the thrusters' healths
where they are estimated, the points stored so far and
the solve time (on a log axis: the first solve, which builds the QP, takes a second or more)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .plots import plt, save_png


def track_figure(cols: dict, path: Path, summary: dict) -> None:
    t = np.asarray(cols["t"], dtype=float)
    health = [np.asarray(cols[f"health_n{j}"], dtype=float) for j in range(1, 1000) if f"health_n{j}" in cols]
    health = health if any(np.isfinite(h).any() for h in health) else []
    fig, axes = plt.subplots(5 + bool(health), 1, figsize=(11, 12 + 2 * bool(health)), sharex=True)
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
    from .track_cmd import vehicle

    learned = f" / {c['learner']['strategy']}" if "learner" in c and summary.get("retrains") else ""
    axes[0].set_title(
        f"{c['controller']}{learned} on {vehicle(c)}, scenario {c['scenario']}, reference {c['reference']}: "
        f"RMSE total {summary['rmse_total']:.4f} (after {c['warmup']:g} s)",
        fontsize=10,
    )
    j = 1
    while f"n{j}" in cols:  # n1 .. nN, one per thruster
        axes[3].plot(t, cols[f"n{j}"], lw=0.8, label=f"n{j}")
        j += 1
    axes[3].set_ylabel("command")
    axes[3].legend(loc="upper right", fontsize=8)
    weights = [np.asarray(cols.get(f"prior_weight_{x}", []), dtype=float) for x in "uvr"]
    if all(len(w) == len(t) for w in weights) and any(np.isfinite(w).any() for w in weights):
        ax3 = axes[3].twinx()  # --prior auto: the weight of the file's thruster map per output
        for w, x, style in zip(weights, "uvr", ("-", "--", ":")):
            ax3.plot(t, w, color="k", ls=style, lw=0.9, alpha=0.7, label=f"prior weight {x}")
        ax3.set_ylim(-0.05, 1.05)
        ax3.set_ylabel("file's map weight")
        ax3.legend(loc="lower right", fontsize=8)
    if health:  # the thrusters' healths
        axh = axes[4]
        for j, h in enumerate(health):
            axh.plot(t, h, lw=1.0, color=f"C{j}", label=f"n{j + 1}")
        axh.set_ylim(-0.05, max(1.55, float(np.nanmax(np.concatenate(health))) + 0.05))
        axh.set_ylabel("thruster health")
        axh.legend(loc="lower left", fontsize=8, ncol=min(len(health), 4))
    stored = np.asarray(cols["stored"], dtype=float) == 1
    solve = np.asarray(cols["solve_ms"], dtype=float)
    axes[-1].plot(t, np.where(solve > 0, solve, np.nan), lw=0.6, color="C2", label="solve time [ms]")
    axes[-1].set_yscale("log")
    axes[-1].set_ylabel("solve [ms, log]")
    if stored.any():
        ax2 = axes[-1].twinx()
        buffer = c.get("learner", {}).get("buffer")
        ax2.plot(t, np.cumsum(stored), color="C3", lw=1)
        ax2.set_ylabel("points stored, total" + (f"\n(the buffer keeps {buffer})" if buffer else ""), color="C3")
    if summary.get("fault_time") is not None:
        for ax in axes:
            ax.axvline(summary["fault_time"], color="r", lw=0.8, alpha=0.6)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    save_png(fig, path)
