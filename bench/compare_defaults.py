"""Two benchmark folders of one split, a row of each: their mean ratio to the same oracle, per case paired.

    python bench/compare_defaults.py OLD NEW [--row linear--fifo] [--oracle oracle-linear]

OLD and NEW are ``auv benchmark --out`` folders run at two commits (e.g. before and after a default changed);
the oracle's RMSE is read from OLD, so both rows are divided by the same number on every case. Prints a table
(mean ratio, its 95% t interval over the (reference, scenario) groups' means, the paired ratio NEW / OLD with
its interval and the p of an exact sign-flip test over the groups) and writes DIR/compare.json into NEW.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.benchmark import group_ci, n_groups, sign_flip_p  # noqa: E402


def rmses(folder: Path, row: str) -> dict[str, float]:
    """case (split/reference/scenario/seed) -> the row's RMSE total."""
    out = {}
    for f in sorted(folder.glob(f"*/*/*/seed*/{row}/summary.json")):
        case = "/".join(f.relative_to(folder).parts[:4])
        v = json.loads(f.read_text()).get("rmse_total")
        if v is not None:
            out[case] = float(v)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--row", default="linear--fifo", help="the row's folder name in both")
    ap.add_argument("--new-row", default=None, help="the row's folder name in NEW (default: --row)")
    ap.add_argument("--oracle", default="oracle-linear", help="the oracle's folder name in OLD")
    a = ap.parse_args(argv)
    old, new, orc = rmses(a.old, a.row), rmses(a.new, a.new_row or a.row), rmses(a.old, a.oracle)
    cases = sorted(set(old) & set(new) & set(orc))
    if not cases:
        print(f"error: no case has {a.row} in both folders and {a.oracle} in {a.old}", file=sys.stderr)
        return 2
    groups = ["/".join(c.split("/")[1:3]) for c in cases]  # (reference, scenario): its seeds are not independent
    r_old = np.array([old[c] / orc[c] for c in cases])
    r_new = np.array([new[c] / orc[c] for c in cases])
    paired = np.log(r_new / r_old)
    res: dict[str, Any] = {
        "cases": len(cases),
        "groups": n_groups(paired, groups),
        "old_ratio_mean": float(r_old.mean()),
        "old_ratio_ci": group_ci(r_old, groups),
        "new_ratio_mean": float(r_new.mean()),
        "new_ratio_ci": group_ci(r_new, groups),
        "mean_ratio_change": float(r_new.mean() / r_old.mean() - 1),
        "paired_geometric_ratio": float(np.exp(paired.mean())),
        "paired_ci": tuple(float(np.exp(x)) for x in group_ci(paired, groups)),
        "paired_p": sign_flip_p(paired, groups),
        "new_better_share": float(np.mean(paired < 0)),
        "worst_case": cases[int(np.argmax(paired))],
        "worst_case_ratio": float(np.exp(paired.max())),
    }
    print(
        f"{len(cases)} cases in {res['groups']} (reference, scenario) groups; RMSE over {a.oracle} of {a.old} "
        f"(95% t intervals over the groups' means, G={res['groups']})"
    )
    for which, name in (("old", a.row), ("new", a.new_row or a.row)):
        lo, hi = res[f"{which}_ratio_ci"]
        print(f"  {which} {name:28s} {res[f'{which}_ratio_mean']:.3f} [{lo:.3f}, {hi:.3f}]")
    print(f"  mean ratio new / old - 1: {100 * res['mean_ratio_change']:+.1f}%")
    lo, hi = res["paired_ci"]
    print(
        f"  paired per case, geometric mean new / old: {res['paired_geometric_ratio']:.3f} [{lo:.3f}, {hi:.3f}], "
        f"sign-flip p {res['paired_p']:.3g}"
    )
    worst = f"{res['worst_case']} x{res['worst_case_ratio']:.2f}"
    print(f"  new better on {100 * res['new_better_share']:.0f}% of cases; worst {worst}")
    (a.new / "compare.json").write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
