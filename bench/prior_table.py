"""A wrong-prior benchmark folder, per member: the default prior's row against each single prior.

    python bench/prior_table.py runs/wrong-test [--split wrong-test]

Reads ``auv benchmark --split wrong-tune|wrong-test --controllers "linear,linear(prior=physics),
linear(prior=none)" --prior auto`` output (rows ``linear--fifo``, ``linear_prior=physics--fifo``,
``linear_prior=none--fifo``) and prints, per member, the mean RMSE of each row over the member's cases, the
auto row's per-case ratio to the better single prior (mean, worst, cases within 1.3x) and its mean prior
weight per output; then each row's ratio to the better prior over all cases, and the closed loop's filter
(each case scored by the worse of its u and v estimate RMSE ratios to the better prior's).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROWS = {"physics": "linear_prior=physics--fifo", "none": "linear_prior=none--fifo", "auto": "linear--fifo"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--split", default="wrong-test")
    a = ap.parse_args(argv)
    runs: dict[str, dict[str, dict]] = defaultdict(dict)
    for f in (a.folder / a.split).glob("*/*/seed*/*/summary.json"):
        ref, member, seed, row = f.relative_to(a.folder / a.split).parts[:4]
        runs[row][f"{ref}/{member}/{seed}"] = json.loads(f.read_text())
    P, N, A = (runs[ROWS[k]] for k in ("physics", "none", "auto"))
    cases = sorted(set(P) & set(N) & set(A))
    if not cases:
        print(f"error: {a.folder / a.split}: no case has all of {', '.join(ROWS.values())}", file=sys.stderr)
        return 2

    def better(c: str, key: str) -> float:
        return min(P[c][key], N[c][key])

    print(
        "| member | `--prior physics` | `--prior none` | `--prior auto` | auto ÷ better prior, mean (worst case) "
        "| cases within 1.3x | prior weight u, v, r |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for m in sorted({c.split("/")[1] for c in cases}):
        cs = [c for c in cases if c.split("/")[1] == m]
        r = [A[c]["rmse_total"] / better(c, "rmse_total") for c in cs]
        w = [np.mean([A[c][f"prior_weight_{x}_mean"] for c in cs]) for x in "uvr"]
        means = [np.mean([X[c]["rmse_total"] for c in cs]) for X in (P, N, A)]
        print(
            f"| {m} | {means[0]:.4f} | {means[1]:.4f} | {means[2]:.4f} | {np.mean(r):.2f} ({max(r):.2f}) "
            f"| {sum(x <= 1.3 for x in r)}/{len(r)} | {w[0]:.2f}, {w[1]:.2f}, {w[2]:.2f} |"
        )
    for name, X in (("physics", P), ("none", N), ("auto", A)):
        r = np.array([X[c]["rmse_total"] / better(c, "rmse_total") for c in cases])
        e = np.array([max(X[c][f"estimate_rmse_{x}"] / better(c, f"estimate_rmse_{x}") for x in "uv") for c in cases])
        print(
            f"--prior {name}: mean RMSE {np.mean([X[c]['rmse_total'] for c in cases]):.4f}; ÷ better prior "
            f"mean {r.mean():.2f}, worst {r.max():.2f}, within 1.3x on {int((r <= 1.3).sum())}/{len(r)}; "
            f"filter u, v ÷ better prior's, worse of the two per case: mean {e.mean():.3f}, worst {e.max():.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
