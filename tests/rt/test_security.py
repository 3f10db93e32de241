"""The authenticated bench link: key files, tags, nonces, the allow-list, and intruders on
loopback while a legitimate run goes on.

An intruder in this process sends, during a run between ``bench serve`` and ``rt`` (both
with the same key), hellos from its own port, commands with a wrong key, and commands of
an "earlier run" (sealed with the right key but another run's nonces). Asserted: the
legitimate run ends normally, every intruder datagram is counted by the bench, and every
input the bench applied is one the controller sent for that sample.
"""

from __future__ import annotations

import os
import re
import socket
import threading
import time

import numpy as np
import pytest

from servofunnel.rt import protocol as P
from servofunnel.rt.auth import NONCE, TAG, Auth, load_key
from servofunnel.rt.log import load_log
from servofunnel.rt.transport import RTRunError
from tests.rt.rt_procs import start_bench, start_rt


@pytest.fixture
def keyfile(tmp_path):
    p = tmp_path / "bench.key"
    p.write_bytes(os.urandom(32))
    p.chmod(0o600)
    return p


def handshake(key):
    c, b = Auth(key), Auth(key)
    hello = c.seal_hello(P.pack_hello(1, 1000.0))
    buf = bytearray(hello)
    assert b.open_hello(buf, len(buf)) == 40
    w = bytearray(b.seal_welcome(P.pack_welcome(1, 1000.0, 2)))
    assert c.open_reply(w, len(w), with_nonce=True) == 32
    return c, b


def test_tags_verify_and_any_change_is_dropped(keyfile):
    key = load_key(keyfile)
    c, b = handshake(key)
    cmd = bytes(P.CommandPacker(1).pack(5, [0.25]))
    sealed = bytearray(c.seal(cmd))
    assert len(sealed) == len(cmd) + TAG and b.open(sealed, len(sealed)) == len(cmd)
    assert sealed[: len(cmd)] == cmd
    for i in (0, 8, 24, len(sealed) - 1):  # header, seq, payload, tag
        bad = bytearray(sealed)
        bad[i] ^= 1
        assert b.open(bad, len(bad)) == -1
    assert b.bad_tag == 4
    # the other direction, and a datagram of another run (same key, other nonces)
    meas = bytes(P.MeasurementPacker(1).pack(3, 0.003, [1.0], [0.25]))
    m = bytearray(b.seal(meas))
    assert c.open(m, len(m)) == len(meas)
    c2, _ = handshake(key)
    old = bytearray(c2.seal(cmd))
    assert b.open(old, len(old)) == -1
    # a hello tagged with another key
    other = Auth(os.urandom(32)).seal_hello(P.pack_hello(1, 1000.0))
    assert Auth(key).open_hello(bytearray(other), len(other)) == -1
    assert len(other) == 40 + NONCE + TAG and key.hex() not in repr(b)


@pytest.mark.parametrize("n", [16, 32, 64, 65, 200])
def test_tags_are_hmac_sha256_of_the_specified_bytes(n):
    """Independent reference: the standard library's ``hmac`` over the bytes that
    ``docs/rt-protocol.md`` section 14 lists (keys longer than a block are hashed first)."""
    import hashlib
    import hmac

    key = os.urandom(n)

    def ref(*parts):
        return hmac.new(key, b"".join(parts), hashlib.sha256).digest()[:TAG]

    c, b = Auth(key), Auth(key)
    hello = P.pack_hello(1, 1000.0)
    sealed = c.seal_hello(hello)
    assert sealed[40 + NONCE :] == ref(b"SFRT-hello", hello, c.c_nonce)
    assert b.open_hello(bytearray(sealed), len(sealed)) == 40
    w = P.pack_welcome(1, 1000.0, 2)
    ws = b.seal_welcome(w)
    assert ws[32 + NONCE :] == ref(c.c_nonce, w, b.b_nonce)
    err = P.pack_error(P.ERR_BUSY, 1, 1000.0)
    assert b.seal_error(err)[40:] == ref(c.c_nonce, err)
    assert c.open_reply(bytearray(ws), len(ws), with_nonce=True) == 32
    cmd = P.CommandPacker(1).pack(7, [0.5])
    assert bytes(c.seal(cmd))[32:] == ref(c.c_nonce, b.b_nonce, cmd)
    meas = P.MeasurementPacker(1).pack(7, 0.007, [1.0], [0.5])
    assert bytes(b.seal(meas))[48:] == ref(c.c_nonce, b.b_nonce, meas)


def test_key_file_must_be_private_and_long_enough(tmp_path):
    p = tmp_path / "k"
    p.write_bytes(os.urandom(32))
    p.chmod(0o644)
    with pytest.raises(RTRunError, match="chmod 600"):
        load_key(p)
    p.chmod(0o600)
    assert len(load_key(p)) == 32
    p.write_bytes(b"short")
    with pytest.raises(RTRunError, match="at least 16"):
        load_key(p)
    with pytest.raises(RTRunError, match="cannot read"):
        load_key(tmp_path / "missing")


class Intruder(threading.Thread):
    """Sends hellos and forged commands to the bench for ``seconds``, then stops."""

    def __init__(self, port, key, seconds=0.6):
        super().__init__(daemon=True)
        self.bench = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.seconds = seconds
        self.wrong = Auth(os.urandom(32))
        self.earlier, _ = handshake(key)  # a run that is not this one
        self.sent = {"hello": 0, "wrong_key": 0, "earlier_run": 0}

    def run(self):
        t_end = time.monotonic() + self.seconds
        k = 0
        while time.monotonic() < t_end:
            self.sock.sendto(self.wrong.seal_hello(P.pack_hello(1, 1000.0)), self.bench)
            self.sent["hello"] += 1
            for j in range(k, k + 20):  # guessed seqs around the run's
                cmd = bytes(P.CommandPacker(1).pack(j, [0.9]))
                self.sock.sendto(cmd + os.urandom(TAG), self.bench)
                self.sock.sendto(self.earlier.seal(cmd), self.bench)
                self.sent["wrong_key"] += 1
                self.sent["earlier_run"] += 1
            k += 20
            time.sleep(0.01)


@pytest.mark.parametrize("allow", [False, True], ids=["key", "key+allow"])
def test_an_intruder_never_drives_the_bench(tmp_path, keyfile, allow):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    ctrl_port = s.getsockname()[1]
    s.close()
    extra = ["--allow", f"127.0.0.1:{ctrl_port}"] if allow else []
    bench, port = start_bench(
        tmp_path / "b", "--duration", "3", "--key-file", str(keyfile), *extra
    )  # longer than the controller: the bench ends on its STOP
    ctrl = start_rt(
        tmp_path / "c",
        port,
        "--duration",
        "2",
        "--key-file",
        str(keyfile),
        "--bind",
        f"127.0.0.1:{ctrl_port}",
    )
    # start the intruder once the run is going (the bench's log exists)
    t_end = time.monotonic() + 60
    while not (tmp_path / "b" / "run.json").exists() and time.monotonic() < t_end:
        time.sleep(0.01)
    intruder = Intruder(port, load_key(keyfile))
    intruder.start()
    out_c, _ = ctrl.communicate(timeout=120)
    out_b, _ = bench.communicate(timeout=120)
    intruder.join()
    assert ctrl.returncode == 0 and bench.returncode == 0, out_c + out_b
    assert "link: authenticated" in out_c and "link: authenticated" in out_b
    # both sides tag in C, and the controller's nominal cycles ran in its C fast path
    assert out_c.count("tags: C (libcrypto SHA256)") == out_b.count("tags: C (libcrypto") == 1
    assert re.search(r"cycle: C fast path \((\d+) of", out_c)[1] != "0", out_c
    c, b = load_log(tmp_path / "c"), load_log(tmp_path / "b")
    assert c.status == "ok" and b.status == "controller_stop"
    cb = b.meta["counters"]
    forged = intruder.sent["wrong_key"] + intruder.sent["earlier_run"]
    if allow:  # the intruder's port is not the allowed one: nothing of it is even verified
        assert cb["denied"] == intruder.sent["hello"]
        assert cb["foreign"] == forged + intruder.sent["hello"]
        assert any(e.kind == "denied" for e in b.events)
    else:  # its hellos fail their tag; its commands fail their tags
        assert cb["bad_tag"] == intruder.sent["hello"] + forged
    # every input the bench applied was sent by the controller for that sample
    sent = dict(zip(c.seq.astype(int), c.u))
    accepted = b.held == 0
    assert accepted.sum() > 0.5 * len(b)
    assert all(sent[int(k)] == u for k, u in zip(b.seq[accepted], b.u[accepted]))
    assert not np.any(b.u == 0.9)
    assert cb["accepted"] == int(accepted.sum())


def test_a_non_loopback_listen_needs_an_allow_list(tmp_path):
    import subprocess
    import sys

    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "servofunnel.cli.rt",
            "bench",
            "serve",
            "combined_P6_1kHz",
            "--listen",
            "0.0.0.0:0",
            "--out",
            str(tmp_path / "d"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2 and "--allow" in p.stderr and p.stderr.count("\n") == 1
    assert not (tmp_path / "d").exists()


def test_a_controller_without_the_key_is_told_that_the_bench_authenticates(tmp_path, keyfile):
    bench, port = start_bench(tmp_path / "b", "--duration", "3", "--key-file", str(keyfile))
    ctrl = start_rt(tmp_path / "c", port, "--duration", "1")
    out_c, _ = ctrl.communicate(timeout=120)
    bench.kill()
    bench.communicate(timeout=60)
    assert ctrl.returncode == 1, out_c
    assert "status: bench_refused" in out_c and "(auth)" in out_c and "--key-file" in out_c
    assert load_log(tmp_path / "c").status == "bench_refused"
