"""Cost of the run-directory guarantees, against baselines measured in the same run.

* writing: ``write_run`` (staging directory, SHA-256 manifest, atomic swap with the
  previous run) vs the bare ``Result.save`` into a fresh directory (no hashes, no swap);
* reading: ``check_complete`` (size and SHA-256 of every listed file) vs reading the same
  bytes (the floor of any content check);
* validation: ``load_experiment`` + ``check_experiment`` (builds bench and controller) vs
  ``load_experiment`` alone (schema and cross-checks).

Run: ``.venv/bin/python benchmarks/bench_rundir.py`` (medians of 7 repeats, 15 s runs at
2 kHz: the paper's largest files).
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from pathlib import Path

from servofunnel.experiments.build import check_experiment, load_experiment, simulate_experiment
from servofunnel.experiments.runs import write_run
from servofunnel.sim.files import check_complete

REPEATS = 7


def _median(fn) -> float:
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    exp = load_experiment("fb_P1_2kHz")
    res = simulate_experiment(exp)
    tmp = Path(tempfile.mkdtemp(prefix="bench_rundir."))
    try:
        counter = iter(range(10**6))
        bare = _median(lambda: res.save(tmp / f"bare{next(counter)}"))
        target = tmp / "run"
        write_run(res, target, name=exp.name, figure=False)  # a previous run to replace
        policy = _median(lambda: write_run(res, target, name=exp.name, figure=False))
        files = [p for p in target.iterdir() if p.is_file()]
        size = sum(p.stat().st_size for p in files)
        raw = _median(lambda: [p.read_bytes() for p in files])
        check = _median(lambda: check_complete(target))
        schema = _median(lambda: load_experiment("combined_P6_2kHz"))
        full = _median(lambda: check_experiment(load_experiment("combined_P6_2kHz")))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"run of {len(res)} samples, {size / 2**20:.2f} MiB of files (median of {REPEATS})")
    print(f"{'what':44s} {'ms':>8s} {'baseline ms':>12s} {'ratio':>6s}")
    rows = [
        ("write_run (stage, hash, swap) vs Result.save", policy, bare),
        ("check_complete (sha256) vs reading the bytes", check, raw),
        ("validate: + build bench, table, reset vs schema", full, schema),
    ]
    for name, t, base in rows:
        print(f"{name:44s} {t * 1e3:8.2f} {base * 1e3:12.2f} {t / base:6.2f}")


if __name__ == "__main__":
    main()
