"""Run every benchmark script in this folder (``make bench``).

Each ``bench_*.py`` prints its own table: figures measured in the same run against a
baseline measured alongside (ratios), never compared with fixed thresholds in tests.
These machines are shared and noisy: read medians and high percentiles, not single runs.
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path


def main() -> int:
    here = Path(__file__).parent
    scripts = sorted(here.glob("bench_*.py"))
    only = set(sys.argv[1:])
    for script in scripts:
        if only and script.stem not in only:
            continue
        print(f"\n=== {script.stem} ===", flush=True)
        runpy.run_path(str(script), run_name="__main__")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
