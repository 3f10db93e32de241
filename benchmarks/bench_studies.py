"""Benchmark of study execution and of a study's results at scale.

Run: ``python benchmarks/bench_studies.py [--runs N] [--scaling-runs M] [--scale-runs K]``
(``--only-scale`` skips the simulations: planning, resume scan and report only).

* **scaling**: the same Monte-Carlo study (combined P_fb6 + P_ffw5 at 2 kHz, 15 s runs,
  bench friction and the controller's model inertia drawn) on 1 and on 2
  local worker processes, kernels compiled beforehand (on-disk cache), simulators
  built per process (as in a real study). Target: >= 1.7x on this 2-core machine.
* **1,000-run study**: the torsional bench at 2 kHz, ``--runs`` runs (default 1000),
  on all cores. Target: <= 60 s here.
* **scheduling overhead**: 1 - (sum of the runs' compute time) / (workers x wall time),
  an upper bound on the time lost to batching, process start-up, result transfer and
  writing the Parquet parts. Target: < 10 %.
* **100k-run study's results** (``--scale-runs``, default 100,000; synthetic rows, no
  simulation): planning (expanding the study into runs with ids and documents), the
  resume scan (the run ids in the store, what is left to do) and ``study-report``, each
  timed. Target: each <= 10 s. Baseline in the same run: the same rows as one file per
  batch, never compacted, read file by file (what resume and report did before
  compaction); its time per file is printed with the ratio.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from servofunnel.sim.metrics import PAPER_METRICS
from servofunnel.studies import StudyStore, expand, load_study, run_study, study_report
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


def scale_study(runs: int) -> dict:
    """A study of about ``runs`` runs: 2 controllers x 5 rates x 10 funnel sets x draws."""
    return {
        "name": "bench_scale",
        "base": "combined_P6_2kHz",
        "samples": max(1, runs // 100),
        "seed": 5,
        "grid": [
            {"name": "controller", "cases": [
                {"label": "feedback", "unset": ["controller.feedforward"]},
                {"label": "combined", "set": {"controller.feedforward.f_act": 0.08}}]},
            {"path": "rate", "values": [500.0, 1000.0, 2000.0, 5000.0, 10000.0]},
            {"name": "funnel", "paths": ["controller.feedback.funnel.s",
                                         "controller.feedback.funnel.c"],
             "values": [[1.0 + i, 0.3 + 0.02 * i] for i in range(10)],
             "labels": [f"F{i}" for i in range(10)]},
        ],
        "random": [{"path": "bench.Fc", "distribution": "uniform", "low": 1.5, "high": 2.5}],
    }


def synthetic_rows(plan, rng) -> list[dict]:
    """One plausible result record per run (no simulation)."""
    out = []
    held = rng.random(len(plan)) < 0.8
    metrics = rng.lognormal(-3.0, 1.5, size=(len(plan), len(PAPER_METRICS)))
    for k, r in enumerate(plan.runs):
        out.append({"run_id": r.run_id, **r.labels, **r.values,
                    "status": "ok" if held[k] else "left_funnel",
                    **dict(zip(PAPER_METRICS, metrics[k].tolist(), strict=True)),
                    "t_left_funnel": np.nan if held[k] else float(rng.uniform(0, 15)),
                    "t_end": 15.0, "t_event": np.nan, "error": "", "wall_time": 0.3,
                    "cpu_time": 0.3, "worker": "bench:1"})
    return out


def scale(runs: int, part_rows: int) -> None:
    """Planning, resume scan and report of a ``runs``-run study (synthetic rows)."""
    import pyarrow.parquet as pq

    from servofunnel.sim.files import write_parquet_atomic

    doc = scale_study(runs)
    t0, c0 = time.perf_counter(), time.process_time()
    plan = expand(load_study(doc))
    t_plan, c_plan = time.perf_counter() - t0, time.process_time() - c0
    rows = synthetic_rows(plan, np.random.default_rng(0))
    with tempfile.TemporaryDirectory() as d:
        store = StudyStore(Path(d) / "s")
        store.start(plan)
        t0 = time.perf_counter()
        for i in range(0, len(rows), part_rows):
            store.write_part(rows[i:i + part_rows])
        store.compact()
        t_write = time.perf_counter() - t0
        n_parts = -(-len(rows) // part_rows)
        t0, c0 = time.perf_counter(), time.process_time()
        fresh = StudyStore(Path(d) / "s")
        done = fresh.done_ids(repair=True)
        todo = [r for r in plan.runs if r.run_id not in done]
        t_scan, c_scan = time.perf_counter() - t0, time.process_time() - c0
        assert not todo and len(done) == len(plan)
        t0, c0 = time.perf_counter(), time.process_time()
        study_report(Path(d) / "s")
        t_report, c_report = time.perf_counter() - t0, time.process_time() - c0
        n_files = len(fresh.part_files())
        # baseline: the same rows as one never-compacted file per batch, read one by one
        base_dir = Path(d) / "flat"
        base_dir.mkdir()
        n_base = min(n_parts, 2000)
        for i in range(n_base):
            write_parquet_atomic(pq.read_table(fresh.part_files()[0]).slice(
                (i * part_rows) % max(1, len(rows) - part_rows), part_rows),
                base_dir / f"part-{i:06d}.parquet")
        t0 = time.perf_counter()
        ids: set[str] = set()
        for f in sorted(base_dir.iterdir()):
            ids.update(pq.read_table(f, columns=["run_id"]).column("run_id").to_pylist())
        t_base = time.perf_counter() - t0
    per_file = t_base / n_base
    print(f"{len(plan)}-run study's results (synthetic rows, {n_parts} batches of "
          f"{part_rows}; load average {load()}):")
    print("  (wall time, and this process's CPU time: on a loaded machine wall > CPU)")
    print(f"  planning (expand)        : {t_plan:6.2f} s, CPU {c_plan:5.2f} s   (target <= 10 s; "
          f"{t_plan / len(plan) * 1e6:.1f} us per run)")
    print(f"  resume scan              : {t_scan:6.2f} s, CPU {c_scan:5.2f} s   (target <= 10 s; "
          f"{n_files} files after compaction)")
    print(f"  study-report             : {t_report:6.2f} s, CPU {c_report:5.2f} s   "
          "(target <= 10 s; 6 figures)")
    print(f"  writing the parts        : {t_write:6.2f} s   ({n_parts} atomic writes + "
          "compaction)")
    print(f"  baseline, one file per batch read one by one: {per_file * 1e3:.2f} ms per file "
          f"({n_base} files read), {per_file * n_parts:.1f} s for the {n_parts} files -> "
          f"compacted scan {per_file * n_parts / max(t_scan, 1e-9):.1f}x faster")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000, help="runs of the large study")
    ap.add_argument("--scaling-runs", type=int, default=120, help="runs of the scaling study")
    ap.add_argument("--scale-runs", type=int, default=100_000,
                    help="runs of the synthetic results study")
    ap.add_argument("--part-rows", type=int, default=50, help="runs per part (synthetic)")
    ap.add_argument("--only-scale", action="store_true", help="skip the simulated studies")
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    print(f"cores: {cores}, python {sys.version.split()[0]}")
    scale(a.scale_runs, a.part_rows)
    if a.only_scale:
        return 0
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
