"""Where the gain over the paper comes from: the paper's search in both units, today's presets, and
each strategy at its own best, on one stream prefix (issue 14's attribution table).

    python bench/attribution.py --data ../shared/data/dagon_dataset.csv [--limit 1000] [--trials 16]
        [--workers 1] [--engine auto] [--out runs/attribution]

For each of the paper's six strategies:
1. ``auv tune --units raw``: the paper's random search (its space; ``--trials`` of its 60 trials) on
   the validation split, in the data's own units as the paper's code trained;
2. the same search standardised (the same sampler seed: trial k draws the same parameters in both);
3. today's presets (``auv replay --strategy paper``), scored on validation too;
4. each strategy at its own best: of 1-3, the one with the lowest validation objective.
Every row is then reported on the *test* split (seeds 0, 1, 2), which no choice saw. Each step is an
``auv`` command that resumes, so the script does too. Writes OUT/attribution.csv and .md.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

STRATEGIES = ("fifo", "firo", "riro", "greedy", "threshold", "threshold-greedy")
PAPER = {"fifo": 45.87, "firo": 32.44, "riro": 28.61, "greedy": 23.01, "threshold": 21.50, "threshold-greedy": 24.93}


def auv(*args: str) -> None:
    cmd = [sys.executable, "-c", "import sys; from experiments.cli import main; sys.exit(main())", *args]
    print("+ auv " + " ".join(args), flush=True)
    subprocess.run(cmd, check=True)


def cumulative(folder: Path, strategy: str, seeds: list[int]) -> list[float]:
    return [
        json.loads((folder / "ensemble" / strategy / f"seed{k}" / "summary.json").read_text())["cumulative_mse"]
        for k in seeds
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--limit", type=int, default=1000)
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--engine", default="auto")
    ap.add_argument("--strategies", default=",".join(STRATEGIES))
    ap.add_argument("--out", default="runs/attribution")
    a = ap.parse_args(argv)
    out, strategies, test_seeds = Path(a.out), a.strategies.split(","), [0, 1, 2]
    common = ["--data", a.data, "--limit", str(a.limit), "--engine", a.engine, "--no-progress"]
    # the searches (validation split, seed 0), raw units first: the paper's code's way
    for s in strategies:
        for units in ("raw", "standardised"):
            auv("tune", "--strategy", s, "--units", units, "--trials", str(a.trials), "--workers", str(a.workers),
                "--out", str(out / f"tune-{units}" / s), *common)  # fmt: skip
    # today's presets on validation (for row 4's choice) and on test
    names = ",".join(strategies)
    rep = ["replay", "--strategy", names, "--workers", str(a.workers), *common]
    auv(*rep, "--seeds", "0", "--eval-split", "val", "--out", str(out / "presets-val"))
    auv(*rep, "--seeds", "0,1,2", "--out", str(out / "presets-test"))
    rows: dict[str, dict[str, dict]] = {"raw search": {}, "standardised search": {}, "presets": {}, "own best": {}}
    for s in strategies:
        val = {"presets": cumulative(out / "presets-val", s, [0])[0]}
        for units in ("raw", "standardised"):
            tune = out / f"tune-{units}" / s
            test = out / f"test-{units}" / s
            auv("replay", "--strategy", s, "--presets", str(tune / "best.toml"), "--seeds", "0,1,2",
                "--workers", str(a.workers), "--out", str(test), *common)  # fmt: skip
            with open(tune / "trials.csv") as fh:
                done = [r for r in csv.DictReader(fh) if r["state"] == "COMPLETE"]
            best = min(done, key=lambda r: float(r["cumulative_mse"]))
            val[f"{units} search"] = float(best["cumulative_mse"])
            rows[f"{units} search"][s] = {
                "val": float(best["cumulative_mse"]),
                "test": cumulative(test, s, test_seeds),
                "setting": {k: best[k] for k in ("layers", "units", "lr", "batch_size", "patience") if k in best}
                | {k: best[k] for k in ("p", "t", "q") if best.get(k)},
            }
        rows["presets"][s] = {"val": val["presets"], "test": cumulative(out / "presets-test", s, test_seeds)}
        pick = min(val, key=lambda k: val[k])
        rows["own best"][s] = {**rows[pick][s], "from": pick}

    def cell(r: dict) -> str:
        t = r["test"]
        mean = sum(t) / len(t)
        sd = (sum((x - mean) ** 2 for x in t) / (len(t) - 1)) ** 0.5
        return f"{mean:.3f} ± {sd:.3f}"

    with open(out / "attribution.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["row", "strategy", "val_objective", "test_mean", "test_seeds", "setting", "from"])
        for name, per in rows.items():
            for s, r in per.items():
                t = r["test"]
                w.writerow([name, s, r["val"], sum(t) / len(t), " ".join(f"{x:.6g}" for x in t),
                            json.dumps(r.get("setting", {})), r.get("from", "")])  # fmt: skip
    lines = [
        f"cumulative MSE on the test split over the first {a.limit} stream points (mean ± sample std, seeds 0-2; "
        f"searches: {a.trials} random trials on validation, seed 0; engine {a.engine})",
        "",
        "| row | " + " | ".join(strategies) + " |",
        "| --- | " + " | ".join("---" for _ in strategies) + " |",
    ]
    for name, per in rows.items():
        lines.append(f"| {name} | " + " | ".join(cell(per[s]) for s in strategies) + " |")
    lines.append("| own best: from | " + " | ".join(rows["own best"][s]["from"] for s in strategies) + " |")
    (out / "attribution.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
