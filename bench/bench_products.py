"""The fused engine's products one by one, at the shapes the paper's table trains and scores, against
this core's arithmetic ceiling measured in the same run.

    python bench/bench_products.py [--repeats 5] [--out runs/bench/products.json] [--quick]

Compiles a small C harness around ``dynamics/learned/_fused.c`` (its own ``product``, the loop every
forward, weight-gradient and input-gradient product of an epoch goes through, and the prediction's)
with the library's flags, and times each product alone on data in the L1/L2 cache, the best of
``--repeats``. The ceiling is 14 independent chains of vector multiplies and adds in registers (the
library multiplies and adds separately: ``-ffp-contract=off``), so "of ceiling" is the fraction of
this core's multiply-add rate a product reaches, with no memory traffic, no Python and no Adam.
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.record import write_record  # noqa: E402
from dynamics.learned import fused  # noqa: E402

# (name, xr, xt, n, rows, b, relu, masked): z [rows, b] = init + X M, X(i, t) = x[i xr + t xt], n terms.
# FIFO/FIRO's 2x32 nets (6 -> 32 -> 32 -> 3) at batch 16: every product of one step, then the score's
# 64-row blocks; then the Offline bound's 3x64 nets at batch 32 (a hidden layer's forward and weight
# gradient).
CASES = [
    ("2x32 step: forward 6->32", 6, 1, 6, 16, 32, 1, 0),
    ("2x32 step: forward 32->32", 32, 1, 32, 16, 32, 1, 0),
    ("2x32 step: forward 32->3", 32, 1, 32, 16, 3, 0, 0),
    ("2x32 step: weight grad 32x3", 1, 32, 16, 32, 3, 0, 0),
    ("2x32 step: input grad 3->32", 3, 1, 3, 16, 32, 0, 1),
    ("2x32 step: weight grad 32x32", 1, 32, 16, 32, 32, 0, 0),
    ("2x32 step: input grad 32->32", 32, 1, 32, 16, 32, 0, 1),
    ("2x32 step: weight grad 6x32", 1, 6, 16, 6, 32, 0, 0),
    ("2x32 score: 64 rows 6->32", 6, 1, 6, 64, 32, 2, 0),
    ("2x32 score: 64 rows 32->32", 32, 1, 32, 64, 32, 2, 0),
    ("2x32 score: 64 rows 32->3", 32, 1, 32, 64, 3, 0, 0),
    ("3x64 step: forward 64->64", 64, 1, 64, 32, 64, 1, 0),
    ("3x64 step: weight grad 64x64", 1, 64, 32, 64, 64, 0, 0),
]

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include "%(source)s"
#include <stdio.h>
#include <time.h>
static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}
static float X[64 * 64], M[64 * 64], Z[64 * 64], INIT[64], MASK[64 * 64];
/* 14 chains of acc = acc + acc * k: each a multiply and an add, all independent across chains */
__attribute__((noipa)) static float ceiling_run(long iters, float k) {
    v8 acc[14];
    const v8 kv = {k, k, k, k, k, k, k, k};
    for (int j = 0; j < 14; j++) acc[j] = (v8){1.0f + j, 1, 1, 1, 1, 1, 1, 1};
    for (long i = 0; i < iters; i++)
        for (int j = 0; j < 14; j++) acc[j] = acc[j] + acc[j] * kv;
    float s = 0.0f;
    for (int j = 0; j < 14; j++) s += acc[j][0];
    return s;
}
int main(void) {
    const int repeats = %(repeats)d;
    const long work = %(work)ldL;
    for (int i = 0; i < 64 * 64; i++) {
        X[i] = (float)(i %% 7) * 0.1f - 0.3f;
        M[i] = (float)(i %% 5) * 0.1f - 0.2f;
        MASK[i] = (float)(i %% 3) - 1.0f;
    }
    for (int i = 0; i < 64; i++) INIT[i] = 0.01f * (float)i;
    double best = 1e30;
    float sink = 0.0f;
    volatile float k_opaque = 1e-9f; /* not a constant the compiler could fold the loop with */
    for (int r = 0; r < repeats; r++) {
        const long iters = work / 112;
        double t0 = now();
        sink += ceiling_run(iters, k_opaque);
        double dt = now() - t0;
        if (dt < best) best = dt;
    }
    printf("ceiling %%.6e %%ld\n", best, (work / 112) * 112);
    const long cases[][8] = {%(cases)s};
    for (unsigned c = 0; c < sizeof cases / sizeof cases[0]; c++) {
        const long *k = cases[c];
        const long macs = k[3] * k[4] * k[5];
        const long reps = work / macs + 1;
        const float *init = k[1] == 1 || k[7] ? NULL : INIT; /* gradients have no bias term */
        best = 1e30;
        for (int r = 0; r < repeats; r++) {
            double t0 = now();
            for (long q = 0; q < reps; q++)
                product(X, k[1], k[2], k[3], k[4], M, k[5], init, Z, k[5], k[5], (int)k[6], k[7] ? MASK : NULL, k[5]);
            double dt = (now() - t0) / (double)reps;
            if (dt < best) best = dt;
            sink += Z[0];
        }
        printf("case %%u %%.6e %%ld\n", c, best, macs);
    }
    return sink == 12345.0f;
}
"""


def run_harness(repeats: int, work: int) -> tuple[float, list[tuple[float, int]]]:
    """(ceiling multiply-adds per second, [(seconds, multiply-adds) per case])."""
    cases = ", ".join("{0, " + ", ".join(str(int(v)) for v in c[1:]) + "}" for c in CASES)
    source = str(fused._SOURCE).replace("\\", "\\\\").replace('"', '\\"')
    flags = [f for f in fused._FLAGS if f not in ("-shared", "-fPIC")]
    with tempfile.TemporaryDirectory() as tmp:
        c_file, exe = Path(tmp) / "products.c", Path(tmp) / "products"
        c_file.write_text(HARNESS % {"source": source, "repeats": repeats, "work": work, "cases": cases})
        done = subprocess.run(
            [fused._compiler(), *flags, str(c_file), "-o", str(exe), "-lm"], capture_output=True, text=True
        )
        if done.returncode != 0:
            raise SystemExit(f"the harness did not compile: {(done.stderr.strip().splitlines() or ['?'])[-1]}")
        out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split("\n")
    ceil_s, ceil_macs = out[0].split()[1:]
    rows = [(float(ln.split()[2]), int(ln.split()[3])) for ln in out[1:] if ln.startswith("case")]
    return int(ceil_macs) / float(ceil_s), rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="runs/bench/products.json")
    ap.add_argument("--quick", action="store_true", help="a little work per case (a smoke run)")
    args = ap.parse_args(argv)
    ceiling, rows = run_harness(args.repeats, 200_000 if args.quick else 200_000_000)
    print(f"  ceiling (14 chains of vector multiply + add in registers): {ceiling / 1e9:.1f} G multiply-adds/s")
    print(f"  {'product':<32} {'us':>8} {'G MAC/s':>8} {'of ceiling':>10}")
    result: dict = {"ceiling_macs_per_s": ceiling, "cases": [], "machine": platform.platform()}
    for (name, *_), (seconds, macs) in zip(CASES, rows):
        rate = macs / seconds
        print(f"  {name:<32} {seconds * 1e6:8.3f} {rate / 1e9:8.2f} {rate / ceiling:9.0%}")
        result["cases"].append({"product": name, "seconds": seconds, "macs": macs, "macs_per_s": rate})
    write_record(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
