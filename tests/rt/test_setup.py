"""Process settings of a run: the loop's SCHED_FIFO and its helper threads' lower one."""

from __future__ import annotations

import os
import threading

from servofunnel.rt.setup import AUTO_FIFO, HELPER_FIFO, RealtimeSetup


def test_helper_threads_get_fifo_below_the_loop_and_lose_it_on_restore():
    started, done = threading.Event(), threading.Event()
    t = threading.Thread(target=lambda: (started.set(), done.wait(30)), daemon=True)
    t.start()
    started.wait(30)
    tid = t.native_id
    s = RealtimeSetup(timer_slack_ns=None, freeze_gc=False)
    try:
        rep = s.apply(helpers=[tid])
        if s.applied_fifo is None:  # not permitted here: said so, helpers left alone
            assert any("not permitted" in line for line in rep), rep
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER and s.helpers == []
        else:
            assert s.applied_fifo == AUTO_FIFO and s.helpers == [tid]
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO
            assert os.sched_getparam(tid).sched_priority == HELPER_FIFO < AUTO_FIFO
            assert any(line.startswith("helper threads (log writer)") for line in rep), rep
    finally:
        s.restore()
        done.set()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert os.sched_getscheduler(tid) == os.SCHED_OTHER
    t.join(30)
