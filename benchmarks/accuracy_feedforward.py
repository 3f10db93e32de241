"""Accuracy of the servo-constraint feedforward against exact inverses, as dt halves.

Run: ``python benchmarks/accuracy_feedforward.py [--quick] [--held-only]``. Prints the
README's accuracy table (Markdown): the maximum input error ``max_k |u[k] - u_exact(t_{k+1})|`` at
``dt = 2, 1, 0.5, 0.25, 0.125 ms`` (``--quick``: down to 0.5 ms), the ratio per halving
(geometric mean over the halvings; 2 is first order, 4 second), and the step-doubling
estimate the solver reports at 1 kHz (``FeedforwardTrajectory.error_estimate_max``), for

* r = 1: torsional oscillator, ``y = phi1'``, the paper's reference (15 s), normal-form inverse;
* r = 2: torsional oscillator, ``y = phi1``, 0 -> 1 rad in 2 s (5 s), internal-dynamics inverse;
* r = 4: two-mass chain (flat, no internal dynamics), 0 -> 1 m in 2 s (5 s), flat input;
* r = 4: three-mass chain, middle position (internal dynamics), 0 -> 1 m in 2 s (5 s);
* r = (4, 4): planar crane with cart force and winch tension (flat), load (0, -0.5) ->
  (1, -0.3) m in 3 s (4 s), its flat inverse.

The exact inverses are the tests' (``tests/core/feedforward/test_servo.py``, imported) and
:func:`servofunnel.core.systems.planar_crane_flat`. Each row says which formulation ran
(``direct``: the paper's scheme, differencing ``y_ref`` r times; ``projected``: index
reduction with the reference's exact derivatives).

A second table (alone with ``--held-only``) gives what a sampled loop sees: the input held
over each sample, applied to the continuous nominal model (propagated exactly by the
zero-order-hold matrix exponential; the models there are linear), and the error ``max_k
|y(t_k) - y_ref(t_k)|`` at the sample instants, for the pointwise schemes and
:class:`~servofunnel.core.feedforward.held.HeldInputFeedforward` (``exact`` at relative
degree 1, ``midpoint`` above, and ``midpoint4``), at relative degrees 1, 2, 3 (the
three-mass chain's load velocity) and 4.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.core.feedforward.test_held import held_tracking_error
from tests.core.feedforward.test_servo import (  # the tests' exact inverses, not a copy
    chain,
    chain3,
    exact_angle_output,
    exact_chain,
    exact_chain3,
    exact_velocity_output,
    torsional,
)

from servofunnel.core.feedforward import HeldInputFeedforward, ServoConstraintFeedforward
from servofunnel.core.reference import PolynomialTransition, paper_reference
from servofunnel.core.systems import planar_crane, planar_crane_flat, three_mass_chain


def _crane_exact(ref, t: np.ndarray) -> np.ndarray:
    Y = np.stack([ref(t, k).T for k in range(5)])
    return planar_crane_flat(planar_crane(), Y)[2].T


def cases():
    """(label, model, reference, exact inverse, t_end, formulations)."""
    step = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    crane_ref = PolynomialTransition([0.0, -0.5], [1.0, -0.3], 0.0, 3.0)

    def first(fn):
        return lambda ref, t: np.asarray(fn(ref, t)).reshape(len(t), -1)

    return [
        ("1, torsional y = phi1'", torsional(), paper_reference(),
         first(exact_velocity_output), 15.0, ("direct",)),
        ("2, torsional y = phi1", torsional("angle"), step,
         first(exact_angle_output), 5.0, ("direct", "projected")),
        ("4, two-mass chain (flat)", chain(), step, first(exact_chain), 5.0,
         ("direct", "projected")),
        ("4, three-mass chain, middle", chain3(), step, first(exact_chain3), 5.0,
         ("direct", "projected")),
        ("(4, 4), planar crane (flat)", planar_crane(), crane_ref, _crane_exact, 4.0,
         ("projected",)),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only 2, 1 and 0.5 ms")
    ap.add_argument("--held-only", action="store_true", help="only the held-input table")
    args = ap.parse_args()
    dts = (2e-3, 1e-3, 5e-4) if args.quick else (2e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4)
    t_start = time.perf_counter()
    if not args.held_only:
        pointwise_table(dts)
    held_table(dts)
    print(f"\n({time.perf_counter() - t_start:.0f} s)")


def pointwise_table(dts) -> None:
    """The input error against the exact inverses (first table)."""
    head = " | ".join(f"{dt * 1e3:g} ms" for dt in dts)
    print(
        f"| relative degree, system | method | formulation | peak u | {head} | ratio per "
        "halving | estimate at 1 ms | Newton max |"
    )
    print("|---" * (7 + len(dts)) + "|")
    for label, model, ref, exact, t_end, forms in cases():
        for method in ("euler", "bdf2"):
            for form in forms:
                errs, est, iters, peak = [], math.nan, 0, 0.0
                for dt in dts:
                    ff = ServoConstraintFeedforward(model, ref, dt, method=method, formulation=form)
                    tr = ff.solve(t_end)
                    ue = exact(ref, tr.t + dt)
                    peak = float(np.abs(ue).max())
                    errs.append(float(np.abs(tr.u - ue).max()))
                    iters = max(iters, int(tr.iterations.max()))
                    if dt == 1e-3:
                        est = tr.error_estimate_max
                ratio = (errs[0] / errs[-1]) ** (1.0 / (len(errs) - 1))
                cells = " | ".join(f"{e:.2g}" for e in errs)
                print(
                    f"| {label} | {method} | {form} | {peak:.3g} | {cells} | {ratio:.2f} | "
                    f"{est:.2g} | {iters} |"
                )


def held_table(dts) -> None:
    """The held-input tracking error of the continuous model at the samples (second table)."""
    head = " | ".join(f"{dt * 1e3:g} ms" for dt in dts)
    print(
        "\n| held-input tracking at the samples, system | feedforward | peak y | "
        f"{head} | ratio per halving |"
    )
    print("|---" * (4 + len(dts)) + "|")
    step = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    fast = PolynomialTransition(0.0, 4 * np.pi, 0.0, 2.0)
    load = PolynomialTransition(0.0, 10.0, 0.0, 4.0)
    kinds = ("euler", "bdf2", "held")
    high = (*kinds, "midpoint4")
    rows = [
        ("1, torsional y = phi1', 0 -> 4 pi rad/s in 2 s", torsional(), fast, 2.2, kinds),
        ("2, torsional y = phi1", torsional("angle"), step, 3.0, high),
        ("3, three-mass chain, load velocity, 0 -> 10 rad/s in 4 s", three_mass_chain(), load,
         6.0, high),
        ("4, three-mass chain, middle", chain3(), step, 3.0, high),
    ]
    for label, model, ref, t_end, kinds in rows:
        peak = float(np.abs(ref(np.linspace(0.0, t_end, 1001))).max())
        for kind in kinds:
            errs = []
            for dt in dts:
                if kind in ("held", "midpoint4"):
                    held = HeldInputFeedforward(
                        model, ref, dt, method=None if kind == "held" else kind
                    )
                    tr = held.solve(t_end)
                else:
                    tr = ServoConstraintFeedforward(model, ref, dt, method=kind).solve(
                        t_end, estimate_error=False
                    )
                errs.append(held_tracking_error(tr, model, ref, t_end))
            ratio = (errs[0] / errs[-1]) ** (1.0 / (len(errs) - 1))
            name = (
                f"HeldInputFeedforward, {held.method}"
                if kind in ("held", "midpoint4")
                else f"{kind}, {tr.formulation}"
            )
            cells = " | ".join(f"{e:.2g}" for e in errs)
            print(f"| {label} | {name} | {peak:.3g} | {cells} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
