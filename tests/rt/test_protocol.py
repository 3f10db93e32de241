"""Unit tests of the UDP protocol, the timing summary and the chunked log."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.rt import protocol as P
from servofunnel.rt.log import ChunkLog, load_log
from servofunnel.rt.timing import HIST_EDGES_US, TimingArrays, histogram, summarize, timing_report
from servofunnel.rt.transport import RTRunError, parse_udp_address

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@given(
    seq=st.integers(0, 2**64 - 1),
    t=floats,
    yu=st.lists(st.tuples(floats, floats), min_size=1, max_size=8),
    status=st.integers(0, 2**32 - 1),
)
@settings(max_examples=200, deadline=None)
def test_measurement_round_trip(seq, t, yu, status):
    y, ua = [a for a, _ in yu], [b for _, b in yu]
    m = len(y)
    buf = P.MeasurementPacker(m).pack(seq, t, y, ua, status)
    assert len(buf) == P.measurement_size(m) == 32 + 16 * m
    out, uo = np.zeros(m), np.zeros(m)
    s, tt, stt = P.parse_measurement(buf, len(buf), m, out, uo)
    assert (s, stt) == (seq, status)
    assert np.array_equal(out, np.array(y), equal_nan=True)
    assert np.array_equal(uo, np.array(ua), equal_nan=True)
    assert struct.pack("<d", tt) == struct.pack("<d", t)


@given(
    seq=st.integers(0, 2**64 - 1),
    u=st.lists(floats, min_size=1, max_size=8),
    flags=st.integers(0, 2**32 - 1),
)
@settings(max_examples=200, deadline=None)
def test_command_round_trip(seq, u, flags):
    m = len(u)
    buf = P.CommandPacker(m).pack(seq, u, flags)
    out = np.zeros(m)
    assert P.parse_command(buf, len(buf), m, out) == (seq, flags)
    assert np.array_equal(out, np.array(u), equal_nan=True)


def test_layout_matches_documented_offsets():
    buf = P.MeasurementPacker(2).pack(7, 0.5, [1.0, -2.0], [0.25, 0.5], P.MEAS_HELD)
    assert buf[0:4] == b"SFRT" and buf[4] == 2 and buf[5] == P.KIND_MEASUREMENT
    assert struct.unpack_from("<H", buf, 6)[0] == 2
    assert struct.unpack_from("<Q", buf, 8)[0] == 7
    assert struct.unpack_from("<I", buf, 16)[0] == P.MEAS_HELD
    assert struct.unpack_from("<5d", buf, 24) == (0.5, 1.0, -2.0, 0.25, 0.5)
    cmd = P.CommandPacker(1).pack(9, [0.25], P.CMD_STOP)
    assert struct.unpack_from("<4sBBHQIId", cmd, 0) == (b"SFRT", 2, 2, 1, 9, P.CMD_STOP, 0, 0.25)
    hello = P.pack_hello(1, 1000.0)
    assert len(hello) == 40 and hello[4] == P.VERSION_MAX
    assert struct.unpack_from("<dHHI", hello, 24) == (1000.0, P.VERSION_MIN, P.VERSION_MAX, 0)
    assert P.parse_hello(hello, len(hello)) == (1, 1000.0, 2, 2)
    w = P.pack_welcome(3, 500.0, 2)
    assert len(w) == 32 and w[5] == P.KIND_WELCOME and P.parse_welcome(w, 32) == (3, 500.0, 2)
    e = P.pack_error(P.ERR_RATE, 1, 1000.0, seq=4)
    assert len(e) == 40 and struct.unpack_from("<I", e, 16)[0] == P.ERR_RATE == 3
    assert P.parse_error(e, 40) == (P.ERR_RATE, 1, 1000.0, 2, 2)
    # a version-1 hello (32 bytes, no range) parses, so that a bench can refuse it
    v1 = b"SFRT\x01\x03\x01\x00" + bytes(16) + struct.pack("<d", 1000.0)
    assert P.parse_hello(v1, 32) == (1, 1000.0, 1, 1)


@pytest.mark.parametrize(
    ("vmin", "vmax", "expected"), [(1, 1, None), (2, 2, 2), (1, 9, 2), (3, 9, None)]
)
def test_version_negotiation(vmin, vmax, expected):
    assert P.negotiate(vmin, vmax) == expected


@given(data=st.binary(max_size=80))
@settings(max_examples=300, deadline=None)
def test_garbage_never_parses_or_raises(data):
    out = np.zeros(1)
    r = P.parse_measurement(data, len(data), 1, out)
    if r is not None:  # only a datagram of exactly the documented form parses
        assert len(data) == 48 and data[:6] == b"SFRT\x02\x01" and data[6:8] == b"\x01\x00"


@pytest.mark.parametrize(
    "mutate",
    [
        lambda b: b[:-1],  # truncated
        lambda b: b + b"\0",  # too long
        lambda b: b"XFRT" + b[4:],  # wrong magic
        lambda b: b[:4] + b"\x01" + b[5:],  # wrong version
        lambda b: b[:5] + b"\x02" + b[6:],  # wrong kind
        lambda b: b[:6] + b"\x02\x00" + b[8:],  # wrong m
    ],
)
def test_malformed_measurements_rejected(mutate):
    good = bytes(P.MeasurementPacker(1).pack(3, 0.003, [1.5], [0.5]))
    bad = mutate(good)
    assert P.parse_measurement(bad, len(bad), 1, np.zeros(1)) is None


def test_bad_parameters_named():
    with pytest.raises(P.ProtocolError, match="m: must be"):
        P.CommandPacker(0)
    with pytest.raises(P.ProtocolError, match="rate"):
        P.pack_hello(1, -1.0)
    with pytest.raises(RTRunError, match="--bench"):
        parse_udp_address("udp://localhost")
    assert parse_udp_address("udp://127.0.0.1:5000") == ("127.0.0.1", 5000)


def test_summary_and_histogram_closed_form():
    v = np.arange(1, 1001, dtype=float)  # 1 .. 1000 us
    s = summarize(v)
    assert s["min"] == 1 and s["max"] == 1000 and s["median"] == 500.5 and s["n"] == 1000
    assert s["p99"] == pytest.approx(np.percentile(v, 99))
    h = histogram(v)
    assert sum(h) == 1000 and len(h) == len(HIST_EDGES_US)
    assert h[HIST_EDGES_US.index(1000)] == 1  # only 1000 itself in [1000, 2000)
    assert h[0] == 1 and h[1] == 3  # [0, 2): {1}; [2, 5): {2, 3, 4}


def test_timing_report_missed_and_lateness():
    ta = TimingArrays(4)
    dt_ns = 1_000_000
    seq = np.array([0, 1, 3, 4])
    start = seq * dt_ns + np.array([10_000, 20_000, 10_000, 10_000])
    ta.seq[:], ta.start[:], ta.recv[:] = seq, start, start
    ta.compute_end[:] = start + 5_000
    ta.send[:] = start + np.array([6_000, 6_000, 2_000_000, 6_000])  # cycle 2 misses
    ta.count = 4
    r = timing_report(ta, 1e-3, self_clocked=False)
    assert r["missed"].tolist() == [False, False, True, False]
    assert np.allclose(r["lateness_us"], [0, 10, 0, 0])
    assert np.allclose(r["compute_us"], 5.0)
    assert np.allclose(r["period_error_us"][1:], [10, -10, 0])


def test_chunk_log_round_trip_and_incomplete(tmp_path):
    cols = ["t", "y", "u[0]", "u[1]"]
    log = ChunkLog(tmp_path / "r", cols, chunk=4, meta={"config": {"name": "x"}})
    for k in range(10):
        log.buf[log.i] = [k * 1e-3, k, 2 * k, 3 * k]
        log.commit()
    res = load_log(tmp_path / "r")  # not closed: two chunks of four rows
    assert res.status == "incomplete" and len(res) == 8
    assert np.array_equal(res["u"][:, 1], 3 * np.arange(8.0))
    done = log.close()
    assert len(done) == 10 and done.status == "ok"
    again = load_log(tmp_path / "r")
    assert np.array_equal(again["y"], np.arange(10.0))


def test_log_survives_sigkill(tmp_path):
    """A writer killed with SIGKILL leaves every completed chunk readable."""
    code = textwrap.dedent(f"""
        import os, sys, time
        from servofunnel.rt.log import ChunkLog
        log = ChunkLog({str(tmp_path / "k")!r}, ["t", "y"], chunk=100)
        k = 0
        while True:
            log.buf[log.i] = [k * 1e-3, k]
            if log.commit() and log.parts == 3:
                print("ready", flush=True)
            k += 1
            if log.parts >= 3:
                time.sleep(0.001)
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    res = load_log(tmp_path / "k")
    assert res.status == "incomplete" and len(res) >= 300 and len(res) % 100 == 0
    assert np.array_equal(res["y"], np.arange(len(res), dtype=float))


def test_background_log_writes_chunks_off_the_calling_thread(tmp_path, monkeypatch):
    """With ``background=True`` every part is written by the writer thread, in order, and
    the calling thread only hands chunks over (the ring is reused, nothing is lost)."""
    import threading

    writers = []
    real = ChunkLog._write_part

    def spy(self, buf, rows):
        writers.append(threading.current_thread().name)
        real(self, buf, rows)

    monkeypatch.setattr(ChunkLog, "_write_part", spy)
    log = ChunkLog(tmp_path / "r", ["t", "y"], chunk=10, background=True, ring=2)
    for k in range(95):  # 9 full chunks through a ring of two arrays, and 5 rows
        log.buf[log.i] = [k * 1e-3, k]
        log.commit()
    res = log.close()
    assert writers[:9] == ["rt-log-writer"] * 9 and len(writers) == 10
    assert len(res) == 95 and np.array_equal(res["y"], np.arange(95.0))
