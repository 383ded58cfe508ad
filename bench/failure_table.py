"""A thruster-failure benchmark folder, per case: the default learned row against PID, the nominal-model QP
and the oracles, and what the thrusters' healths did.

    python bench/failure_table.py runs/failure-test-rov [--split failure-test]

Reads ``auv benchmark --split failure-test --vehicle bluerov2-heavy --controllers "linear,pid,nominal-linear,
oracle-linear,oracle-linear(estimator=truth)"`` output (or the test split's thruster-failure cases) and prints
one line per case: each row's RMSE, the default's ratio to the bound oracle (the true plant on the true
state), the seconds from the failure until the failed thruster's health is below 0.3, and the least health of
the other thrusters after the warm-up; then the counts the targets of issue 35 ask for. A benchmark keeps no
time series, so there the time is the summary's ``health_detect_s`` (below 0.3 for a failure from commit
671455f on; below 0.5 in summaries written before it).
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

DEFAULT = "linear--fifo"
ROWS = {"pid": "pid", "nominal": "nominal-linear", "oracle": "oracle-linear", "bound": "oracle-linear_estimator=truth"}


def health_times(folder: Path, fault_time: float, thruster: int, warmup: float) -> tuple[float | None, float]:
    """(seconds from the failure until the thruster's health is below 0.3, the others' least health after the
    warm-up) from a run's timeseries.csv."""
    with open(folder / "timeseries.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["t"]) for r in rows])
    names = sorted((k for k in rows[0] if k.startswith("health_n")), key=lambda k: int(k[len("health_n") :]))
    H = np.array([[float(r[k] or "nan") for k in names] for r in rows])
    below = np.flatnonzero((t >= fault_time) & (H[:, thruster - 1] < 0.3))
    others = [j for j in range(len(names)) if j != thruster - 1]
    least = float(np.nanmin(H[t >= warmup][:, others]))
    return (float(t[below[0]] - fault_time) if len(below) else None), least


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--split", default="failure-test")
    a = ap.parse_args(argv)
    runs: dict[str, dict[str, tuple[dict, Path]]] = defaultdict(dict)
    for f in (a.folder / a.split).glob("*/*/seed*/*/summary.json"):
        ref, scen, seed, row = f.relative_to(a.folder / a.split).parts[:4]
        if "failure" in scen:
            runs[row][f"{ref}/{scen}/{seed}"] = (json.loads(f.read_text()), f.parent)
    cases = sorted(set(runs[DEFAULT]).intersection(*(set(runs[r]) for r in ROWS.values())))
    if not cases:
        print(
            f"error: {a.folder / a.split}: no failure case has all of {DEFAULT}, {', '.join(ROWS.values())}",
            file=sys.stderr,
        )
        return 2
    print(
        "| case | default | PID | nominal QP | oracle on the estimate | bound oracle | default ÷ oracle on the "
        "estimate | default ÷ bound | health < 0.3 after [s] | others' least health |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    below_pid = below_nom = fast = healthy = 0
    ratios, to_est = [], []
    for c in cases:
        s, folder = runs[DEFAULT][c]
        r = {k: runs[v][c][0]["rmse_total"] for k, v in ROWS.items()}
        m = re.search(r"thruster-failure(?:-n(\d+))?@([0-9.]+)", c)
        thruster = int(m.group(1) or 2) if m else 2
        fault_time = float(m.group(2)) if m else float(s.get("fault_time", 0.0))
        if (folder / "timeseries.csv").is_file():
            detect, least = health_times(folder, fault_time, thruster, s["config"]["warmup"])
        else:  # a benchmark keeps the summaries only: the time to the summary's level (0.3 for a failure)
            detect, least = s["health_detect_s"][0], s["health_min_unfaulted"]
        ratio = s["rmse_total"] / r["bound"]
        ratios.append(ratio)
        to_est.append(s["rmse_total"] / r["oracle"])
        below_pid += s["rmse_total"] < r["pid"]
        below_nom += s["rmse_total"] < r["nominal"]
        fast += detect is not None and detect <= 5.0
        healthy += least > 0.8
        seen = "-" if detect is None else f"{detect:.1f}"
        print(
            f"| {c} | {s['rmse_total']:.4f} | {r['pid']:.4f} | {r['nominal']:.4f} | {r['oracle']:.4f} | "
            f"{r['bound']:.2e} | {to_est[-1]:.2f} | {ratio:.2f} | {seen} | {least:.2f} |"
        )
    n = len(cases)
    print()
    print(
        f"cases: {n}; the default below PID on {below_pid}, below the nominal QP on {below_nom}; "
        f"its mean ratio to the oracle on the estimate {np.mean(to_est):.2f} (worst {np.max(to_est):.2f}), to the "
        f"bound oracle {np.mean(ratios):.2f}; "
        f"the failed thruster's health below 0.3 within 5 s on {fast}; the others above 0.8 throughout on {healthy}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
