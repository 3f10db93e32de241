"""Timing of the stable-inversion boundary value problem (issue 15).

Run: ``python benchmarks/bench_stable_inversion.py``. The torsional oscillator with the
relocated output ``phi1' + 2 (phi2' - phi1')`` (non-minimum phase), the paper's reference
over 15 s at 1 kHz (about 75k unknowns with the pre- and post-actuation), implicit Euler:
building the sparse residual and Jacobian (CasADi) and the Newton solve (scipy spsolve),
best of 3, next to the forward solve of the minimum-phase output ``phi1'`` over the same
grid in the same run (the baseline). Target: the BVP solve <= 1 s.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.core.feedforward.test_servo import relocated, torsional

from servofunnel.core.feedforward import ServoConstraintFeedforward, StableInversionFeedforward
from servofunnel.core.reference import paper_reference


def best(fn, reps: int = 3) -> tuple[float, object]:
    out, times = None, []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> None:
    ref = paper_reference()
    dt = 1e-3
    t_fwd, _ = best(
        lambda: ServoConstraintFeedforward(torsional(), ref, dt).solve(15.0, estimate_error=False)
    )
    t_build, si = best(
        lambda: StableInversionFeedforward(relocated(2.0), ref, dt, t0=0.0, tf=15.0), reps=1
    )
    t_solve, tr = best(si.solve)
    unknowns = si._nW
    print(f"forward solve, minimum-phase output, 15 s at 1 kHz: {t_fwd * 1e3:.1f} ms (baseline)")
    print(
        f"stable inversion, {tr.t.size} steps from t = {tr.t[0]:.3f} s, {unknowns} unknowns: "
        f"build {t_build:.2f} s, solve {t_solve:.2f} s ({t_solve / t_fwd:.0f}x the forward solve)"
    )
    print("target: solve <= 1 s")


if __name__ == "__main__":
    main()
