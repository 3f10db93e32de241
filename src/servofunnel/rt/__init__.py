"""Real-time operation: run a controller against a bench over UDP, and a simulated bench.

Modules, each named after its job (the protocol's specification is ``docs/rt-protocol.md``):

* :mod:`~servofunnel.rt.protocol` - the versioned little-endian message layout;
* :mod:`~servofunnel.rt.transport` - addresses, the UDP endpoint and its one receive loop,
  deadlines (:func:`~servofunnel.rt.transport.wait_until`);
* :mod:`~servofunnel.rt.safety` - the controller's safety layer, pure (no sockets, no
  clock): sequence rules, faults and their bounded policies, limits;
* :mod:`~servofunnel.rt.setup` - process settings (scheduling, affinity, gc) and their report;
* :mod:`~servofunnel.rt.loop` - the controller side (:func:`run_controller`), bench- or
  self-clocked;
* :mod:`~servofunnel.rt.server` - the digital twin served in real time (:func:`serve`);
* :mod:`~servofunnel.rt.check` - the conformance kit (``servofunnel bench check``);
* :mod:`~servofunnel.rt.timing` - per-cycle timing and ``cyclictest``-like summaries;
* :mod:`~servofunnel.rt.log` - the chunked log that survives a kill (:func:`load_log`);
* :mod:`~servofunnel.cli.rt` - the ``rt`` and ``bench`` commands.
"""

from __future__ import annotations

from servofunnel.rt.log import ChunkLog, load_log
from servofunnel.rt.loop import LoopOptions, RealtimeSetup, RTRunError, run_controller
from servofunnel.rt.server import serve

__all__ = [
    "ChunkLog",
    "LoopOptions",
    "RTRunError",
    "RealtimeSetup",
    "load_log",
    "run_controller",
    "serve",
]
