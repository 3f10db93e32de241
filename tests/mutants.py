"""A small, fixed mutation check of the safety layer and the core: ``make mutants``.

Each mutation is one deliberate bug: an exact piece of source text replaced by another. For
each, the tree (``src``, ``tests``, ``docs``, ``benchmarks``, the top-level files) is
copied to a temporary directory, the mutation is applied to the copy, and the tests that
should catch it run against the copy (``PYTHONPATH`` puts the copy's ``src`` first). A
mutation is *caught* when those tests fail. The script prints a table and exits 1 if any
mutation was not caught (or if its source text is no longer found: the table then says
so, and the list needs updating).

Not part of ``make test``: it runs the selected tests once per mutation (a few minutes).

Usage: ``python tests/mutants.py [--only NAME ...] [--list]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str  # relative to the repository root
    old: str
    new: str
    tests: tuple[str, ...]  # pytest arguments


SAFETY = "src/servofunnel/rt/safety.py"
SERVER = "src/servofunnel/rt/server.py"
LOOP = "src/servofunnel/rt/loop.py"
FAST = "src/servofunnel/rt/fastpath.py"
AUTH = "src/servofunnel/rt/auth.py"
FAST_TESTS = ("tests/rt/test_fastpath.py",)

MUTATIONS: tuple[Mutation, ...] = (
    Mutation(
        "rt: u_max clip removed (flag still set)",
        SAFETY,
        "np.clip(u, -opts.u_max, opts.u_max, out=u)",
        "pass",
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: flag SATURATED never set",
        SAFETY,
        "flags |= P.CMD_SATURATED",
        "flags |= 0",
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: flag RATE_LIMITED never set",
        SAFETY,
        "flags |= P.CMD_RATE_LIMITED",
        "flags |= 0",
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: flag HOLD never set",
        SAFETY,
        "flags |= P.CMD_HOLD",
        "flags |= 0",
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: flag ZERO never set",
        SAFETY,
        "flags |= P.CMD_ZERO",
        "flags |= 0",
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: rate limit removed",
        SAFETY,
        "u[:] = self.u_prev + np.clip(du, -lim, lim)",
        "pass",
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: fault policies hold and zero swapped",
        SAFETY,
        'if opts.on_fault == "zero":',
        'if opts.on_fault == "hold":',
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: policy stop does not stop",
        SAFETY,
        'if self.opts.on_fault == "stop":\n                self.stop = True',
        'if self.opts.on_fault == "stop":\n                pass',
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: hold never expires",
        SAFETY,
        ">= self.hold_samples",
        ">= 10**12",
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: duplicate measurement accepted",
        SAFETY,
        "if seq <= self.last_seq:",
        "if seq < self.last_seq:",
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: no sequence window",
        SAFETY,
        "if gap >= self.window:",
        "if False:",
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: funnel violation not handled (by type)",
        SAFETY,
        "except FunnelViolation as exc:",
        "except ZeroDivisionError as exc:",
        ("tests/rt/test_safety.py",),
    ),
    Mutation(
        "rt: bench WATCHDOG/FAULT bits ignored",
        LOOP,
        "        if status & (P.MEAS_WATCHDOG | P.MEAS_FAULT):\n            what",
        "        if False:\n            what",
        ("tests/rt/test_loop.py", "-k", "watchdog_or_fault"),
    ),
    Mutation(
        "rt: early END counted as ok",
        LOOP,
        "done = self.safety.last_seq >= self.n - 1 or seq >= self.n",
        "done = True",
        ("tests/rt/test_loop.py", "-k", "early_end"),
    ),
    Mutation(
        "rt bench: watchdog never trips",
        SERVER,
        "        if now - since > wd_ns:",
        "        if False:",
        ("tests/rt/test_conformance.py", "-k", "serve and watchdog and bench-clocked"),
    ),
    Mutation(
        "rt bench: the bench's own stall counted as the controller's silence",
        SERVER,
        "since = self.unanswered  #",
        "since = self.last_valid  #",
        ("tests/rt/test_faults.py", "-k", "stalled_bench"),
    ),
    Mutation(
        "rt bench: watchdog judged before the socket is drained",
        SERVER,
        "        if self.ended or self.ep.drain(self.on_datagram):\n            return True\n",
        "        self.check_watchdog(start, wd_ns)\n"
        "        if self.ended or self.ep.drain(self.on_datagram):\n            return True\n",
        ("tests/rt/test_safety.py", "-k", "drains"),
    ),
    Mutation(
        "rt bench: STOP dropped when the sample already had its command",
        SERVER,
        "if flags & P.CMD_STOP:  #",
        "if flags & P.CMD_STOP and seq > self.last_cmd_seq:  #",
        ("tests/rt/test_conformance.py", "-k", "serve and stop and bench-clocked"),
    ),
    Mutation(
        "rt bench: late command applied",
        SERVER,
        "if seq == self.k and seq == self.sent and not self.applied:",
        "if seq <= self.sent and not self.applied:",
        ("tests/rt/test_conformance.py", "-k", "serve and stop and bench-clocked"),
    ),
    Mutation(
        "rt fast path (C): u_max clip removed (flag still set)",
        FAST,
        "      if (u[i] > s->u_max) u[i] = s->u_max;\n"
        "      else if (u[i] < -s->u_max) u[i] = -s->u_max;\n",
        "",
        FAST_TESTS,
    ),
    Mutation(
        "rt fast path (C): rate limit removed (flag still set)",
        FAST,
        "        u[i] = up[i] + du;\n",
        "",
        FAST_TESTS,
    ),
    Mutation(
        "rt fast path (C): sequence check loosened (gaps and jumps taken as nominal)",
        FAST,
        "if (seq != s->last_seq + 1 || seq >= s->n_last) return -1;",
        "if (seq <= s->last_seq || seq >= s->n_last) return -1;",
        FAST_TESTS,
    ),
    Mutation(
        "rt fast path (C): duplicates taken as nominal",
        FAST,
        "if (seq != s->last_seq + 1 || seq >= s->n_last) return -1;",
        "if (seq > s->last_seq + 1 || seq >= s->n_last) return -1;",
        FAST_TESTS,
    ),
    Mutation(
        "rt fast path (C): HELD bit not counted",
        FAST,
        "if (status & $MEAS_HELD) s->bench_held++;",
        "",
        FAST_TESTS,
    ),
    Mutation(
        "rt fast path (C): self-clocked request not checked",
        FAST,
        "if (s->want >= 0 && seq != s->want) return -1;",
        "",
        FAST_TESTS,
    ),
    Mutation(
        "rt fast path (C): tag check skipped",
        FAST,
        "n = ((sf_rt_open_fn)s->open)(s->hmac, b, nb);",
        "n = nb - 16;",
        FAST_TESTS,
    ),
    Mutation(
        "rt fast path (C): outside flag ignored",
        FAST,
        "if (f != 0 || bad || (s->outside && s->outside[0] != 0.0)) {",
        "if ((f & ~1) != 0 || bad) {",
        FAST_TESTS,
    ),
    Mutation(
        "rt fast path (C): status bits not checked",
        FAST,
        "if (status & $MEAS_BITS) return -1;",
        "if (0) return -1;",
        FAST_TESTS,
    ),
    Mutation(
        "rt fast path: taken while a fault is latched",
        FAST,
        "            safety.fault is None\n            and not safety.stop",
        "            True\n            and not safety.stop",
        FAST_TESTS,
    ),
    Mutation(
        "rt auth (C): tag compare always succeeds",
        AUTH,
        "return diff ? -1 : m;",
        "return m;",
        ("tests/rt/test_auth_c.py",),
    ),
    Mutation(
        "core: funnel law sign flipped",
        "src/servofunnel/core/feedback/controller.py",
        "    u_fb = -sign * gain * e\n",
        "    u_fb = sign * gain * e\n",
        ("tests/core/feedback/test_funnel.py",),
    ),
    Mutation(
        "core: on_boundary='raise' never raises",
        "src/servofunnel/core/controller.py",
        'if self.on_boundary == "raise":\n                raise self.violation(t, first)',
        'if self.on_boundary == "raise":\n                pass',
        ("tests/core/test_controller.py", "tests/core/feedback"),
    ),
)


def run_one(mut: Mutation, python: str) -> tuple[str, float, str]:
    """Apply ``mut`` to a copy of the tree and run its tests; return (verdict, s, note)."""
    text = (ROOT / mut.path).read_text(encoding="utf-8")
    if text.count(mut.old) != 1:
        return "stale", 0.0, f"{mut.path}: the text to mutate is found {text.count(mut.old)} times"
    with tempfile.TemporaryDirectory(prefix="mutant-") as tmp:
        copy = Path(tmp)
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache")
        for part in ("src", "tests", "docs", "benchmarks"):
            shutil.copytree(ROOT / part, copy / part, ignore=ignore)
        for f in ("pyproject.toml", "README.md", "Makefile"):
            shutil.copy(ROOT / f, copy / f)
        (copy / mut.path).write_text(text.replace(mut.old, mut.new), encoding="utf-8")
        env = dict(os.environ, PYTHONPATH=str(copy / "src") + os.pathsep + str(copy))
        t0 = time.monotonic()
        p = subprocess.run(
            [python, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *mut.tests],
            cwd=copy,
            env=env,
            capture_output=True,
            text=True,
            timeout=1800,
        )
        dt = time.monotonic() - t0
    tail = (p.stdout.strip().splitlines() or [""])[-1]
    if p.returncode == 1:
        return "caught", dt, tail
    if p.returncode == 0:
        return "NOT caught", dt, tail
    return "error", dt, f"pytest exit {p.returncode}: {tail}"


def main(argv: list[str] | None = None) -> int:
    """Run the mutations; print the table; exit 1 unless every one was caught."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="*", default=None, help="names (substrings) to run")
    ap.add_argument("--list", action="store_true", help="list the mutations and exit")
    a = ap.parse_args(argv)
    muts = [m for m in MUTATIONS if a.only is None or any(s in m.name for s in a.only)]
    if a.list:
        for m in muts:
            print(f"{m.name}  [{m.path}] -> {' '.join(m.tests)}")
        return 0
    rows = []
    for m in muts:
        verdict, dt, note = run_one(m, sys.executable)
        rows.append((m.name, verdict, dt, note))
        print(f"{verdict:10s} {dt:6.1f} s  {m.name}  ({note})", flush=True)
    print("\n| mutation | verdict | tests run | s |\n|---|---|---|---:|")
    for (name, verdict, dt, _), m in zip(rows, muts):
        print(f"| {name} | {verdict} | `{' '.join(m.tests)}` | {dt:.0f} |")
    bad = [r for r in rows if r[1] != "caught"]
    print(f"\n{len(rows) - len(bad)} of {len(rows)} caught")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
