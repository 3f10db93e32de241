"""A killed reproduction leaves no process behind: its workers die with it.

``servofunnel reproduce`` is started in a new session, its workers are waited for (children
of the reproduction's process), the reproduction is killed with SIGKILL, and every process
of its session must be gone within a bound (a worker notices through PR_SET_PDEATHSIG at
once; the bound is generous for a loaded machine).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc")


def _session(sid: int) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":  # field 6 of stat: session id
            pids.append(int(d.name))
    return pids


def test_kill_9_of_reproduce_leaves_no_worker(tmp_path):
    p = subprocess.Popen(
        [sys.executable, "-m", "servofunnel.cli", "reproduce", "--out", str(tmp_path / "o"),
         "--jobs", "2"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )
    try:
        runs = tmp_path / "o" / "runs"
        deadline = time.monotonic() + 120
        # the workers are busy once the first run directories appear
        while (not runs.is_dir() or len(list(runs.iterdir())) < 2) and time.monotonic() < deadline:
            assert p.poll() is None, "reproduce ended before its workers started"
            time.sleep(0.05)
        assert len(_session(p.pid)) >= 3, "expected the reproduction and its workers"
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        deadline = time.monotonic() + 30
        while _session(p.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _session(p.pid), f"left behind: {_session(p.pid)}"
    finally:
        for pid in _session(p.pid):
            os.kill(pid, signal.SIGKILL)
