"""Benchmark of the exported C controller: package generation + compilation, and the step.

Run: ``python benchmarks/bench_export.py [--experiment NAME] [--repeats R]``.

1. ``export_controller`` + ``compile_package`` of the experiment's controller (target:
   <= 5 s together).
2. The exported step in C (feedforward Newton step + funnel + combination + safety
   policy), timed per call with ``clock_gettime`` in a small C driver that replays the
   measurements of a simulated run (all 15,001 samples, ``R`` times). Targets: median
   <= 0.3 us, p99.9 <= 2 us.
3. Baseline in the same run: the Python ``TwoDOFController.step`` of the same controller
   on the same measurements (timed per call with ``perf_counter_ns``); ratios printed.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from servofunnel.experiments.build import build_controller, load_experiment, simulate_experiment
from servofunnel.export import export_controller
from servofunnel.export.native import compile_package, find_compiler

DRIVER = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "@P@.h"

static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv)
{
    FILE *f = fopen(argv[1], "rb");
    long n, k, r, repeats = atol(argv[2]), total;
    double *y, *ns, dt = @PU@_DT, sink = 0.0;
    @P@_params par; @P@_ctx ctx; @P@_out out;
    fseek(f, 0, SEEK_END); n = ftell(f) / (long)sizeof(double); fseek(f, 0, SEEK_SET);
    y = malloc(sizeof(double) * (size_t)n);
    if (fread(y, sizeof(double), (size_t)n, f) != (size_t)n) return 1;
    fclose(f);
    total = n * repeats;
    ns = malloc(sizeof(double) * (size_t)total);
    @P@_default_params(&par);
    if (@P@_init(&ctx, &par) < 0) return 1;
    for (r = 0; r < repeats; ++r) {
        @P@_reset(&ctx, 0.0);
        for (k = 0; k < n; ++k) {
            struct timespec a, b;
            clock_gettime(CLOCK_MONOTONIC, &a);
            @P@_step(&ctx, (double)k * dt, &y[k], &out);
            clock_gettime(CLOCK_MONOTONIC, &b);
            ns[r * n + k] = (double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec);
            sink += out.u[0];
        }
    }
    {   /* the cost of the clock itself, subtracted */
        struct timespec a, b;
        double *c = malloc(sizeof(double) * 100000);
        for (k = 0; k < 100000; ++k) {
            clock_gettime(CLOCK_MONOTONIC, &a);
            clock_gettime(CLOCK_MONOTONIC, &b);
            c[k] = (double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec);
        }
        qsort(c, 100000, sizeof(double), cmp);
        qsort(ns, (size_t)total, sizeof(double), cmp);
        printf("%.1f %.1f %.1f %.1f %g\n", ns[total / 2], ns[(long)(0.999 * (double)total)],
               ns[total - 1], c[50000], sink);
    }
    return 0;
}
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", default="combined_P6_1kHz")
    ap.add_argument("--repeats", type=int, default=5, help="replays of the run in C")
    a = ap.parse_args()
    exp = load_experiment(a.experiment, [])
    res = simulate_experiment(exp)
    Y = np.asarray(res["y"], dtype=float).reshape(len(res.t), -1)
    dt = 1.0 / exp.rate

    with tempfile.TemporaryDirectory(prefix="bench_export_") as tmp:
        d = Path(tmp) / "pkg"
        ctrl = build_controller(exp.config)
        t0 = time.perf_counter()
        export_controller(ctrl, d, name=exp.name, dt=dt)
        t1 = time.perf_counter()
        compile_package(d)
        t2 = time.perf_counter()
        print(
            f"{exp.name}: generation {t1 - t0:.2f} s + compilation {t2 - t1:.2f} s = "
            f"{t2 - t0:.2f} s (target <= 5 s)"
        )

        # C step, timed in C
        (d / "bench.c").write_text(DRIVER.replace("@PU@", "SFC").replace("@P@", "sfc"))
        cc = find_compiler() or "cc"
        exe = d / "bench"
        subprocess.run(
            [
                cc,
                "-std=c99",
                "-O2",
                "-o",
                str(exe),
                str(d / "bench.c"),
                str(d / "sfc.c"),
                str(d / "sfc_kernels.c"),
                "-lm",
            ],
            check=True,
        )
        Y[:, 0].astype(np.float64).tofile(d / "y.bin")
        out = subprocess.run(
            [str(exe), str(d / "y.bin"), str(a.repeats)], capture_output=True, text=True, check=True
        ).stdout.split()
        c_med, c_p999, c_max, clock = (float(v) for v in out[:4])
        c_med, c_p999 = c_med - clock, c_p999 - clock

    # Python baseline, same measurements
    ctrl = build_controller(exp.config)
    times = []
    for _ in range(2):
        ctrl.reset(0.0, dt)
        for k in range(len(Y)):
            y = Y[k]
            ta = time.perf_counter_ns()
            ctrl.step(k * dt, y)
            times.append(time.perf_counter_ns() - ta)
    ns = np.sort(np.asarray(times, dtype=float))
    p_med, p_p999 = float(np.median(ns)), float(ns[int(0.999 * len(ns))])
    print(
        f"exported C step ({a.repeats} x {len(Y)} calls, clock cost {clock:.0f} ns "
        f"subtracted): median {c_med / 1e3:.3f} us, p99.9 {c_p999 / 1e3:.3f} us, "
        f"max {c_max / 1e3:.1f} us (targets: median <= 0.3 us, p99.9 <= 2 us)"
    )
    print(
        f"Python TwoDOFController.step (baseline, same run): median {p_med / 1e3:.3f} us, "
        f"p99.9 {p_p999 / 1e3:.3f} us"
    )
    print(f"ratio Python / C: median {p_med / c_med:.1f}x, p99.9 {p_p999 / c_p999:.1f}x")


if __name__ == "__main__":
    main()
