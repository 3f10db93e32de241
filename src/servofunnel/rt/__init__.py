"""Real-time operation: run a controller against a bench over UDP, and a simulated bench.

* :mod:`~servofunnel.rt.protocol` - the versioned little-endian UDP message format
  (``docs/rt-protocol.md``);
* :mod:`~servofunnel.rt.loop` - the controller side (:func:`run_controller`), bench- or
  self-clocked, with safety policies and process settings (:class:`RealtimeSetup`);
* :mod:`~servofunnel.rt.server` - the digital twin served in real time (:func:`serve`);
* :mod:`~servofunnel.rt.timing` - per-cycle timing and ``cyclictest``-like summaries;
* :mod:`~servofunnel.rt.log` - the chunked log that survives a kill (:func:`load_log`);
* :mod:`~servofunnel.cli.rt` - the ``rt`` and ``bench serve`` commands.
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
