"""The conformance kit: it passes against ``bench serve`` and against a second bench written
from the specification alone (``spec_bench.py``), in both clocking modes and with both
endings; and each rule has a broken bench variant that the kit catches.

The kit is tolerant of timing by design (a late command may be held; only an input that was
not sent for that sample, a missing reply or a missing END fails a rule), so these tests
hold on a loaded machine; the bounds used (``timeout``) only limit how long a failing case
waits.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from servofunnel.rt.check import RULES, SECURITY_RULES, run_check
from tests.rt import spec_bench
from tests.rt.rt_procs import start_bench

TIMEOUT = 0.5
KEY = os.urandom(32)
DENIED = "127.0.0.2"  # on loopback: an address of this machine that the allow-list omits
SECURE = {"key": KEY, "allow": ["127.0.0.1"]}  # a spec bench with both security features


def outcomes(results):
    return {r.rule: r.outcome for r in results}


def check(bench, end="stop", samples=100, **kw):
    try:
        return outcomes(
            run_check(("127.0.0.1", bench.port), end=end, samples=samples, timeout=TIMEOUT, **kw)
        )
    finally:
        bench.halt = True
        bench.join(5)


def by_ending(end):
    return (
        {r for r in RULES if "watchdog" in r} if end == "stop" else {"stop-accepted", "end-final"}
    )


@pytest.mark.parametrize("polled", [False, True], ids=["bench-clocked", "polled"])
@pytest.mark.parametrize("end", ["stop", "watchdog"])
def test_kit_passes_against_the_independent_bench(polled, end):
    b = spec_bench.start(polled=polled)
    got = check(b, end)
    assert "FAIL" not in got.values(), got
    skipped = {r for r, o in got.items() if o == "SKIP"}
    unchecked = {r for r in SECURITY_RULES if r != "busy-no-takeover"}
    assert skipped == by_ending(end) | unchecked
    assert b.status == ("stop" if end == "stop" else "watchdog")


@pytest.mark.parametrize("polled", [False, True], ids=["bench-clocked", "polled"])
@pytest.mark.parametrize("end", ["stop", "watchdog"])
def test_kit_passes_the_security_rules_against_the_independent_bench(polled, end):
    b = spec_bench.start(polled=polled, **SECURE)
    got = check(b, end, key=KEY, denied_from=DENIED)
    assert "FAIL" not in got.values(), got
    assert {r for r, o in got.items() if o == "SKIP"} == by_ending(end)
    assert b.status == ("stop" if end == "stop" else "watchdog")
    assert b.counts["bad_tag"] >= 3 and b.counts["denied"] >= 2 and b.counts["busy"] >= 2


def test_without_the_key_an_authenticating_bench_is_checked_as_far_as_possible():
    b = spec_bench.start(key=KEY)
    got = check(b)
    checked = {"malformed-ignored", "auth-hello-untagged", "auth-hello-bad-tag"}
    assert {got[r] for r in checked} == {"PASS"}
    assert {o for r, o in got.items() if r not in checked} == {"SKIP"}
    assert b.status == "no_hello" or b.client is None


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
    "busy_takeover": {"busy-no-takeover"},
    "ignore_allow": {"allow-denied"},
    "accept_untagged_hello": {"auth-hello-untagged"},
    "accept_bad_hello_tag": {"auth-hello-bad-tag"},
    "tag_without_nonces": {"auth-tags"},
    "accept_bad_tag": {"auth-bad-tag-dropped"},
    "trust_tagged": {"auth-replay-seq"},
    "rekey": {"auth-replay-run"},
}
# the security variants run with the bench's security on and the kit told about it
SECURED = {"ignore_allow", *(b for b, rules in CAUGHT_BY.items() if min(rules)[:5] == "auth-")}


def test_every_rule_has_a_broken_variant():
    assert set(CAUGHT_BY) == set(spec_bench.BROKEN)
    assert set().union(*CAUGHT_BY.values()) == set(RULES)


@pytest.mark.parametrize("broken", sorted(CAUGHT_BY))
def test_kit_catches_the_broken_bench(broken):
    polled = broken == "polled_unasked"
    end = "watchdog" if "watchdog" in broken or "trip" in broken else "stop"
    secure = broken in SECURED
    # 200 Hz and 300 samples: each injected case happens three times, 5 ms before the next
    # sample, so that a loaded machine does not make every instance arrive late
    b = spec_bench.start(rate=200.0, polled=polled, broken=(broken,), **(SECURE if secure else {}))
    kw = {"key": KEY, "denied_from": DENIED} if secure else {}
    got = check(b, end, samples=300, **kw)
    failed = {r for r, o in got.items() if o == "FAIL"}
    assert failed & CAUGHT_BY[broken], (broken, got)


def kit_against_bench_serve(tmp_path, end, polled, bench_args=(), kit_args=()):
    bench, port = start_bench(
        tmp_path / "b", "--duration", "30", *(["--polled"] * polled), *bench_args
    )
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
            *kit_args,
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
    return lines, out_b


@pytest.mark.parametrize("end", ["stop", "watchdog"])
@pytest.mark.parametrize("polled", [False, True], ids=["bench-clocked", "polled"])
def test_kit_passes_against_bench_serve(tmp_path, end, polled):
    kit_against_bench_serve(tmp_path, end, polled)


@pytest.mark.parametrize(
    ("end", "polled"), [("stop", False), ("watchdog", True)], ids=["stop", "watchdog-polled"]
)
def test_kit_passes_the_security_rules_against_bench_serve(tmp_path, end, polled):
    key = tmp_path / "bench.key"
    key.write_bytes(KEY)
    key.chmod(0o600)
    lines, out_b = kit_against_bench_serve(
        tmp_path,
        end,
        polled,
        ("--key-file", str(key), "--allow", "127.0.0.1"),
        ("--key-file", str(key), "--denied-from", DENIED),
    )
    passed = {x.split()[1].rstrip(":") for x in lines if x.startswith("PASS")}
    assert set(SECURITY_RULES) <= passed, lines
    assert "link: authenticated" in out_b
    counters = next(x for x in out_b.splitlines() if x.startswith("counters:"))
    count = dict(c.rsplit(" ", 1) for c in counters[len("counters: ") :].split(", "))
    # the kit's wrong-tag and untagged commands and its wrong-tag hello (the replayed
    # run's command too) are counted; the denied address's hellos as well
    assert int(count["bad_tag"]) >= 3 and int(count["denied"]) >= 2
