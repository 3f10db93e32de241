"""The kernel cache: thread-safe generation, a key that names the compiler, atomic files,
pruning, and the default flags (bit-identical to plain -O2)."""

from __future__ import annotations

import os
import threading
import time

import casadi as ca
import numpy as np
import pytest

from servofunnel.core import kernels
from servofunnel.core.feedback import ExponentialFunnel, FunnelController
from servofunnel.core.kernels import (
    DEFAULT_CFLAGS,
    cache_key,
    cflags,
    compile_functions,
    prune_cache,
)
from servofunnel.core.reference import paper_reference

needs_cc = pytest.mark.skipif(kernels.backend() != "c", reason="needs a C compiler")


def _fn(c: float, name: str = "kt") -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [ca.sin(x) * c + ca.exp(-x * x) / (1 + ca.sumsqr(x))])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("SERVOFUNNEL_CACHE", str(d))
    monkeypatch.setattr(kernels, "_loaded", {})
    return d


@needs_cc
def test_generation_never_changes_directory_and_threads_agree(cache, monkeypatch):
    def no_chdir(path):  # a chdir would move every thread of the process
        raise AssertionError(f"os.chdir({path!r}) called")

    monkeypatch.setattr(os, "chdir", no_chdir)
    cwd = os.getcwd()
    out: dict[int, np.ndarray] = {}

    def work(i: int) -> None:
        k = compile_functions([_fn(1.0 + i)]).kernel("kt")
        out[i] = k(np.array([0.1, 0.2, 0.3]))[0].copy()

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert os.getcwd() == cwd
    for i in range(4):
        ref = np.asarray(_fn(1.0 + i)(np.array([0.1, 0.2, 0.3]))).ravel()
        np.testing.assert_allclose(out[i].ravel(), ref, rtol=1e-14)


def test_cache_key_names_compiler_version_and_flags(monkeypatch):
    src = "int f(void) { return 1; }"
    base = cache_key(src, "/usr/bin/cc", ["-O2"])
    assert cache_key(src, "/usr/bin/cc", ["-O2"]) == base
    assert cache_key(src, "/usr/bin/cc", ["-O3"]) != base
    assert cache_key(src, "/usr/bin/clang", ["-O2"]) != base
    monkeypatch.setattr(kernels, "_compiler_version", lambda cc: "cc (fake) 99.0")
    assert cache_key(src, "/usr/bin/cc", ["-O2"]) != base  # an upgraded compiler
    monkeypatch.delenv("SERVOFUNNEL_CFLAGS", raising=False)
    assert cflags() == list(DEFAULT_CFLAGS)
    monkeypatch.setenv("SERVOFUNNEL_CFLAGS", "-O1 -g")
    assert cflags() == ["-O1", "-g"]


@needs_cc
def test_sources_are_written_atomically(cache, monkeypatch):
    compile_functions([_fn(7.0)])
    files = sorted(p.name for p in cache.iterdir())
    assert [f.rsplit(".", 1)[1] for f in files] == ["c", "so"]  # no temporary left behind
    c_file = next(cache.glob("k_*.c"))
    before = c_file.read_text()

    def boom(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        kernels._atomic_write_text(c_file, "truncated")
    assert c_file.read_text() == before  # the old content intact, no partial file
    assert sorted(p.name for p in cache.iterdir()) == files


def _entry(d, key: str, size: int, age_days: float) -> None:
    for suffix, n in ((".c", size // 2), (".so", size - size // 2)):
        p = d / f"k_{key}{suffix}"
        p.write_bytes(b"x" * n)
        t = time.time() - age_days * 86400.0
        os.utime(p, (t, t))


def test_prune_by_age_then_least_recently_used(tmp_path):
    d = tmp_path / "c"
    d.mkdir()
    _entry(d, "old", 1000, 40.0)
    _entry(d, "a", 1000, 3.0)
    _entry(d, "b", 1000, 2.0)
    _entry(d, "c", 1000, 1.0)
    (d / "unrelated.txt").write_text("keep me")
    tmp = d / ".k_x.so.tmp"
    tmp.write_bytes(b"partial")
    os.utime(tmp, (time.time() - 7200, time.time() - 7200))
    removed = prune_cache(max_bytes=2500, max_age_days=30.0, directory=d)
    left = sorted(p.name for p in d.iterdir())
    assert left == ["k_b.c", "k_b.so", "k_c.c", "k_c.so", "unrelated.txt"]
    assert len(removed) == 5  # old (2), a (2, least recently used), the stale temporary
    assert prune_cache(max_bytes=10**9, max_age_days=30.0, directory=d) == []
    with pytest.raises(ValueError, match="max_bytes must be >= 0"):
        prune_cache(max_bytes=-1, directory=d)
    with pytest.raises(ValueError, match="max_age_days must be > 0"):
        prune_cache(max_age_days=0.0, directory=d)


@needs_cc
def test_a_cache_hit_counts_as_use(cache):
    compile_functions([_fn(3.0)])
    so = next(cache.glob("k_*.so"))
    old = time.time() - 10 * 86400.0
    os.utime(so, (old, old))
    kernels._loaded.clear()
    compile_functions([_fn(3.0)])  # hit: the library is not rebuilt, its time refreshed
    assert so.stat().st_mtime > old + 9 * 86400.0


@needs_cc
def test_default_flags_are_bit_identical_to_plain_O2(cache, monkeypatch):
    """The default flags (-fno-semantic-interposition: gcc may inline CasADi's helpers;
    -fno-tree-vectorize: no vectorized work-vector copies) change speed only: same bits."""
    from servofunnel.sim.bench import torsional_bench
    from servofunnel.sim.simulator import Simulator

    ref = paper_reference()
    out = {}
    for flags in ("-O2", " ".join(DEFAULT_CFLAGS)):
        monkeypatch.setenv("SERVOFUNNEL_CFLAGS", flags)
        kernels._loaded.clear()
        fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate")
        res = Simulator(torsional_bench(), fb, 1000.0).run(3.0)
        out[flags] = res
    a, b = out.values()
    assert len(list(cache.glob("k_*.so"))) >= 2  # really two builds
    for name in ("u", "y", "y_true", "e"):
        assert np.array_equal(a.signals[name], b.signals[name]), name
