"""The run's tags in C (libcrypto's SHA-256 through ctypes) against the standard library.

Reference: :mod:`hmac` over the bytes ``docs/rt-protocol.md`` section 14 lists. The C path
must give byte-identical tags, reject every altered byte in constant time, and fall back to
:mod:`hashlib` when asked to (or when its self-test fails).
"""

from __future__ import annotations

import hashlib
import hmac
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.rt import auth as A
from servofunnel.rt import protocol as P
from servofunnel.rt.auth import BACKENDS, TAG, Auth

needs_c = pytest.mark.skipif(A.c_functions() is None, reason="no libcrypto or C compiler")


def pair(key: bytes, **kw) -> tuple[Auth, Auth]:
    c, b = Auth(key, **kw), Auth(key, **kw)
    h = bytearray(c.seal_hello(P.pack_hello(1, 1000.0)))
    assert b.open_hello(h, len(h)) == 40
    w = bytearray(b.seal_welcome(P.pack_welcome(1, 1000.0, 2)))
    assert c.open_reply(w, len(w), with_nonce=True) == 32
    return c, b


@needs_c
@settings(max_examples=60, deadline=None, derandomize=True)
@given(key=st.binary(min_size=16, max_size=150), msg=st.binary(min_size=1, max_size=300))
def test_c_tags_equal_the_standard_librarys(key, msg):
    c, b = pair(key)
    assert c.backend == b.backend == BACKENDS[0]
    ref = hmac.new(key, c.c_nonce + c.b_nonce + msg, hashlib.sha256).digest()[:TAG]
    for m in (msg, bytearray(msg)):  # bytes passed as they are, a bytearray by address
        sealed = c.seal(m)
        assert type(sealed) is type(m) and bytes(sealed) == msg + ref
    rx = bytearray(2048)
    rx[: len(msg) + TAG] = msg + ref
    assert b.open(rx, len(msg) + TAG) == len(msg)
    assert b.open(bytes(msg + ref), len(msg) + TAG) == len(msg)


@needs_c
@settings(max_examples=30, deadline=None, derandomize=True)
@given(msg=st.binary(min_size=1, max_size=100), data=st.data())
def test_c_open_rejects_any_altered_byte_and_short_datagrams(msg, data):
    c, b = pair(os.urandom(32))
    good = bytearray(c.seal(msg))
    i = data.draw(st.integers(0, len(good) - 1))
    rx = bytearray(512)
    rx[: len(good)] = good
    rx[i] ^= data.draw(st.integers(1, 255))
    assert b.open(rx, len(good)) == -1
    assert b.open(rx, TAG) == -1  # no message
    assert b.open(bytearray(good), len(good) + 1) == -1  # longer than the buffer
    assert b.bad_tag == 3
    rx[i] = good[i]
    assert b.open(rx, len(good)) == len(msg)


@needs_c
def test_the_receive_buffer_rebinds_when_another_one_comes():
    c, b = pair(os.urandom(32))
    bufs = [bytearray(256) for _ in range(12)]  # more than are kept pinned
    for k, buf in enumerate(bufs * 2):
        msg = bytes([k]) * 30
        s = c.seal(bytearray(msg))
        buf[: len(s)] = s
        assert b.open(buf, len(s)) == 30
        buf[0] ^= 1
        assert b.open(buf, len(s)) == -1


def test_hashlib_path_when_c_is_off_gives_the_same_tags():
    key = os.urandom(32)
    c, b = pair(key, use_c=False)
    assert c.backend == b.backend == BACKENDS[1] and c.c_state == 0
    msg = bytearray(P.CommandPacker(1).pack(3, [0.5]))
    ref = hmac.new(key, c.c_nonce + c.b_nonce + msg, hashlib.sha256).digest()[:TAG]
    assert bytes(c.seal(msg))[-TAG:] == ref


@needs_c
def test_a_failed_self_test_falls_back_to_hashlib(monkeypatch):
    """If the C tag differs from hashlib's at set-up, hashlib is used for the run."""
    key = os.urandom(32)
    c, b = Auth(key), Auth(key)  # hashlib's pads are made here, from the right key
    real = A._key_blocks
    monkeypatch.setattr(A, "_key_blocks", lambda k: (bytes(64), real(k)[1]))  # C: wrong
    h = bytearray(c.seal_hello(P.pack_hello(1, 1000.0)))
    assert b.open_hello(h, len(h)) == 40
    w = bytearray(b.seal_welcome(P.pack_welcome(1, 1000.0, 2)))
    assert c.open_reply(w, len(w), with_nonce=True) == 32
    assert c.backend == b.backend == BACKENDS[1] and c.c_state == 0
    msg = bytearray(P.CommandPacker(1).pack(3, [0.5]))
    ref = hmac.new(key, c.c_nonce + c.b_nonce + msg, hashlib.sha256).digest()[:TAG]
    s = c.seal(msg)
    assert bytes(s)[-TAG:] == ref and b.open(bytearray(s), len(s)) == len(msg)


@needs_c
def test_the_per_message_calls_are_builtins_that_check_their_arguments():
    c, b = pair(os.urandom(32))
    msg = bytearray(P.CommandPacker(1).pack(3, [0.5]))
    s = bytearray(c.seal(msg))
    assert type(c._tag_b) is type(len) and type(b._open_b) is type(len)
    with pytest.raises(TypeError):
        c._tag_b(1)
    with pytest.raises(TypeError):
        b._open_b(1.5, 2)
    assert b.open(s, len(s)) == len(msg) and bytes(c.seal(msg)) == bytes(s)
