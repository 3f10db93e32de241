"""The conformance kit: it passes against ``bench serve`` and against a second bench written
from the specification alone (``spec_bench.py``), in both clocking modes and with both
endings; and each rule has a broken bench variant that the kit catches.

The kit is tolerant of timing by design (a late command may be held; only an input that was
not sent for that sample, a missing reply or a missing END fails a rule), so these tests
hold on a loaded machine; the bounds used (``timeout``) only limit how long a failing case
waits.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from servofunnel.rt.check import RULES, run_check
from tests.rt import spec_bench
from tests.rt.rt_procs import start_bench

TIMEOUT = 0.5


def outcomes(results):
    return {r.rule: r.outcome for r in results}


def check(bench, end="stop", samples=100):
    try:
        return outcomes(
            run_check(("127.0.0.1", bench.port), end=end, samples=samples, timeout=TIMEOUT)
        )
    finally:
        bench.halt = True
        bench.join(5)


@pytest.mark.parametrize("polled", [False, True], ids=["bench-clocked", "polled"])
@pytest.mark.parametrize("end", ["stop", "watchdog"])
def test_kit_passes_against_the_independent_bench(polled, end):
    b = spec_bench.start(polled=polled)
    got = check(b, end)
    assert "FAIL" not in got.values(), got
    skipped = {r for r, o in got.items() if o == "SKIP"}
    assert skipped == (
        {r for r in RULES if "watchdog" in r} if end == "stop" else {"stop-accepted", "end-final"}
    )
    assert b.status == ("stop" if end == "stop" else "watchdog")


# the rule each broken variant must fail (a broken bench may fail others as well)
CAUGHT_BY = {
    "reply_malformed": {"malformed-ignored"},
    "no_rate_check": {"hello-rate"},
    "no_m_check": {"hello-m"},
    "no_version_check": {"hello-version"},
    "welcome_wrong_version": {"welcome"},
    "polled_unasked": {"start", "measurement-seq", "end-final"},
    "seq_repeat": {"measurement-seq"},
    "echo_zero": {"zoh-echo"},
    "accept_duplicate": {"duplicate-dropped"},
    "accept_late": {"late-dropped"},
    "accept_future": {"future-dropped"},
    "accept_nonfinite": {"nonfinite-dropped"},
    "accept_truncated": {"malformed-dropped"},
    "no_busy": {"busy"},
    "no_hello_repeat": {"hello-repeat"},
    "strict_stop": {"stop-accepted"},
    "measure_after_end": {"end-final"},
    "no_watchdog": {"watchdog-trips"},
    "watchdog_no_zero": {"watchdog-zero"},
    "watchdog_unlatched": {"watchdog-latched"},
    "no_end_after_trip": {"watchdog-end"},
    "no_held_bit": {"zoh-echo"},
}


def test_every_rule_has_a_broken_variant():
    assert set(CAUGHT_BY) == set(spec_bench.BROKEN)
    assert set().union(*CAUGHT_BY.values()) == set(RULES)


@pytest.mark.parametrize("broken", sorted(CAUGHT_BY))
def test_kit_catches_the_broken_bench(broken):
    polled = broken == "polled_unasked"
    end = "watchdog" if "watchdog" in broken or "trip" in broken else "stop"
    # 200 Hz and 300 samples: each injected case happens three times, 5 ms before the next
    # sample, so that a loaded machine does not make every instance arrive late
    b = spec_bench.start(rate=200.0, polled=polled, broken=(broken,))
    got = check(b, end, samples=300)
    failed = {r for r, o in got.items() if o == "FAIL"}
    assert failed & CAUGHT_BY[broken], (broken, got)


@pytest.mark.parametrize("end", ["stop", "watchdog"])
@pytest.mark.parametrize("polled", [False, True], ids=["bench-clocked", "polled"])
def test_kit_passes_against_bench_serve(tmp_path, end, polled):
    bench, port = start_bench(tmp_path / "b", "--duration", "30", *(["--polled"] * polled))
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "servofunnel.cli.rt",
            "bench",
            "check",
            f"udp://127.0.0.1:{port}",
            "--end",
            end,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    out_b, _ = bench.communicate(timeout=60)
    lines = p.stdout.splitlines()
    assert p.returncode == 0, p.stdout + p.stderr
    assert len(lines) == len(RULES) + 1 and not [x for x in lines if x.startswith("FAIL")]
    assert ("status: controller_stop" if end == "stop" else "status: watchdog") in out_b
