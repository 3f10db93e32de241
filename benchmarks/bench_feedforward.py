"""Benchmark of the servo-constraint feedforward (torsional oscillator, paper reference).

Run: ``python benchmarks/bench_feedforward.py [--calls N]``. Prints a table:

* online ``step()`` latency from Python (median / p99 / p99.9 over ``N`` calls, default
  200,000, the reference restarted every 15 s of model time outside the timed region),
  for the C Newton driver, the library's numpy loop (compiled residual/Jacobian kernels
  + ``numpy.linalg.solve``) and a plain-numpy implicit-Euler Newton step written out by
  hand for this model, all measured in the same run, with the ratio to the C driver;
  and the held-input feedforward's online step (``exact`` on the speed, ``midpoint`` on
  the angle), which has no C driver;
* offline ``solve(15 s)`` at 2 kHz (30,001 steps), wall time (best and median of 7).

Targets: online median <= 5 us, p99.9 <= 50 us; offline <= 50 ms.
"""

from __future__ import annotations

import argparse
import time

import casadi as ca
import numpy as np

from servofunnel.core.feedforward import HeldInputFeedforward, ServoConstraintFeedforward
from servofunnel.core.model import MultibodyModel
from servofunnel.core.reference import paper_reference

I1, I2, K, D = 0.136, 0.12, 33.6, 0.016


def torsional(output: str = "speed") -> MultibodyModel:
    """The two-inertia oscillator; output the motor speed (r = 1) or its angle (r = 2)."""
    q, v, u = ca.SX.sym("q", 2), ca.SX.sym("v", 2), ca.SX.sym("u", 1)
    s = -D * (v[0] - v[1]) - K * (q[0] - q[1])
    h = v[0] if output == "speed" else q[0]
    return MultibodyModel(q, v, u, ca.diag(ca.DM([I1, I2])), ca.vertcat(s, -s), ca.DM([1, 0]), h)


class PlainNumpyStep:
    """Implicit Euler + servo-constraint, Newton with numpy, residual written by hand."""

    def __init__(self, ref, dt: float):
        self.ref, self.dt = ref, dt
        self.reset()

    def reset(self) -> None:
        self.q = np.zeros(2)
        self.v = np.zeros(2)
        self.u = 0.0
        self.n = 0

    def _res(self, z):
        q1, v1, u1 = z[:2], z[2:4], z[4]
        dt = self.dt
        s = -D * (v1[0] - v1[1]) - K * (q1[0] - q1[1])
        return np.array(
            [
                q1[0] - self.q[0] - dt * v1[0],
                q1[1] - self.q[1] - dt * v1[1],
                I1 * (v1[0] - self.v[0]) - dt * (s + u1),
                I2 * (v1[1] - self.v[1]) + dt * s,
                v1[0] - self.yr,
            ]
        )

    def _jac(self):
        dt = self.dt
        return np.array(
            [
                [1, 0, -dt, 0, 0],
                [0, 1, 0, -dt, 0],
                [dt * K, -dt * K, I1 + dt * D, -dt * D, -dt],
                [-dt * K, dt * K, -dt * D, I2 + dt * D, 0],
                [0, 0, 1, 0, 0],
            ]
        )

    def step(self) -> float:
        self.yr = self.ref(self.dt * (self.n + 1))[0]
        z = np.concatenate([self.q + self.dt * self.v, self.v, [self.u]])
        for it in range(10):
            F = self._res(z)
            if it >= 1 and np.max(np.abs(F)) <= 1e-10:
                break
            z -= np.linalg.solve(self._jac(), F)
        self.q, self.v, self.u = z[:2], z[2:4], z[4]
        self.n += 1
        return self.u


def time_calls(step, reset, calls: int, period: int) -> np.ndarray:
    out = np.empty(calls)
    clock = time.perf_counter_ns
    done = 0
    while done < calls:
        reset()
        for _ in range(min(period, calls - done)):
            t0 = clock()
            step()
            out[done] = clock() - t0
            done += 1
    return out * 1e-3  # us


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=200_000, help="online calls (>= 100k)")
    args = parser.parse_args()
    ref = paper_reference()
    dt = 1e-3
    model = torsional()
    ff_c = ServoConstraintFeedforward(model, ref, dt)
    ff_py = ServoConstraintFeedforward(model, ref, dt, backend="python")
    plain = PlainNumpyStep(ref, dt)
    period = 15_000

    # agreement check of the three implementations over the first second
    a = np.array([ff_c.step()[0] for _ in range(1000)])
    b = np.array([ff_py.step()[0] for _ in range(1000)])
    c = np.array([plain.step() for _ in range(1000)])
    print(
        f"max |C - numpy loop| = {np.abs(a - b).max():.2e}, "
        f"max |C - plain numpy| = {np.abs(a - c).max():.2e}"
    )

    rows = []
    n_slow = max(20_000, args.calls // 10)
    # the held-input feedforward (the held value lands the continuous model on y_ref(t_{k+1})):
    # its online step runs Newton (exact, r = 1) or the inverse model's RK4 and projection
    # (midpoint, the angle, r = 2) in Python around compiled kernels
    held_exact = HeldInputFeedforward(model, ref, dt)
    held_mid = HeldInputFeedforward(torsional("angle"), ref, dt)
    for name, obj, n in (
        ("online step, C Newton driver", ff_c, args.calls),
        ("online step, library numpy loop", ff_py, n_slow),
        ("online step, plain numpy", plain, n_slow),
        ("held-input step, exact (r = 1)", held_exact, n_slow),
        ("held-input step, midpoint (r = 2)", held_mid, n_slow),
    ):
        samples = time_calls(obj.step, obj.reset, n, period)
        rows.append((name, n, *np.percentile(samples, [50, 99, 99.9])))
    base = rows[0][2]
    print(f"\n{'':34s} {'calls':>8s} {'median':>9s} {'p99':>9s} {'p99.9':>9s} {'ratio':>7s}")
    for name, n, med, p99, p999 in rows:
        print(f"{name:34s} {n:8d} {med:7.2f}us {p99:7.2f}us {p999:7.2f}us {med / base:6.1f}x")

    ff2 = ServoConstraintFeedforward(model, ref, 5e-4)
    walls = []
    for _ in range(7):
        t0 = time.perf_counter()
        tr = ff2.solve(15.0)
        walls.append(time.perf_counter() - t0)
    print(
        f"\noffline solve 15 s at 2 kHz ({tr.t.size} steps): best {min(walls) * 1e3:.1f} ms, "
        f"median {np.median(walls) * 1e3:.1f} ms, "
        f"Newton updates/step max {tr.iterations.max()}"
    )
    print("targets: online median <= 5 us, p99.9 <= 50 us; offline <= 50 ms")


if __name__ == "__main__":
    main()
