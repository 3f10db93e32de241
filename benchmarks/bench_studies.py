"""Benchmark of study execution: scaling over local workers, a 1,000-run study, overhead.

Run: ``python benchmarks/bench_studies.py [--runs N] [--scaling-runs M]``.

* **scaling**: the same Monte-Carlo study (combined P_fb6 + P_ffw5 at 2 kHz, 15 s runs,
  bench friction and the controller's model inertia drawn) on 1 and on 2
  local worker processes, kernels compiled beforehand (on-disk cache), simulators
  built per process (as in a real study). Target: >= 1.7x on this 2-core machine.
* **1,000-run study**: the torsional bench at 2 kHz, ``--runs`` runs (default 1000),
  on all cores. Target: <= 60 s here.
* **scheduling overhead**: 1 - (sum of the runs' compute time) / (workers x wall time),
  an upper bound on the time lost to batching, process start-up, result transfer and
  writing the Parquet parts. Target: < 10 %.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from servofunnel.studies import run_study
from servofunnel.studies.execute import clear_cache


def study(samples: int) -> dict:
    """A Monte-Carlo study of the combined controller at 2 kHz (``samples`` runs)."""
    return {
        "name": "bench_mc",
        "base": "combined_P6_2kHz",
        "samples": samples,
        "seed": 11,
        "random": [
            {"path": "bench.Fc", "distribution": "uniform", "low": 1.5, "high": 2.5},
            {"path": "controller.feedforward.model.I1", "distribution": "lognormal",
             "median": 0.136, "sigma": 0.05},
        ],
    }


def load() -> str:
    """The 1-minute load average (other jobs on a shared machine skew every figure)."""
    try:
        return f"{os.getloadavg()[0]:.2f}"
    except OSError:  # pragma: no cover
        return "n/a"


def timed(doc: dict, workers: int) -> tuple[float, object]:
    clear_cache()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        s = run_study(doc, Path(d) / "out", workers=workers, progress=None)
        return time.perf_counter() - t0, s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000, help="runs of the large study")
    ap.add_argument("--scaling-runs", type=int, default=120, help="runs of the scaling study")
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    print(f"cores: {cores}, python {sys.version.split()[0]}")
    timed(study(4), 1)  # compile the kernels once (on-disk cache)

    t1, s1 = timed(study(a.scaling_runs), 1)
    t2, s2 = timed(study(a.scaling_runs), 2)
    r1, r2 = s1.computed / t1, s2.computed / t2
    print(f"load average before: {load()}")
    print(f"scaling study: {a.scaling_runs} runs of 15 s at 2 kHz")
    for w, t, s, r in ((1, t1, s1, r1), (2, t2, s2, r2)):
        print(f"  {w} worker{'s' if w > 1 else ' '}: {t:7.2f} s  {r:6.1f} runs/s  ({s.batches} "
              f"batches; per run {s.compute_time / s.computed * 1e3:.0f} ms wall, "
              f"{s.cpu_time / s.computed * 1e3:.0f} ms CPU)")
    print(f"  speed-up : {r2 / r1:.2f}x   (target >= 1.7x; wall > CPU per run means the "
          "workers waited for a core: the machine is shared)")

    tl, sl = timed(study(a.runs), cores)
    overhead = 1.0 - sl.compute_time / (min(cores, max(sl.batches, 1)) * tl)
    print(f"large study: {sl.computed} runs on {cores} workers in {tl:.1f} s "
          f"({sl.computed / tl:.1f} runs/s, {sl.batches} batches, "
          f"{sl.compute_time / sl.computed * 1e3:.0f} ms compute per run)   (target <= 60 s "
          "for 1000)")
    print(f"  per run: {sl.compute_time / sl.computed * 1e3:.0f} ms wall, "
          f"{sl.cpu_time / sl.computed * 1e3:.0f} ms CPU; CPU-bound estimate on {cores} free "
          f"cores: {sl.cpu_time / cores:.1f} s; load average after: {load()}")
    print(f"  scheduling overhead <= {max(overhead, 0.0):.1%} of wall time x workers "
          "(target < 10 %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
