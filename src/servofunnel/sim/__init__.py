"""Layer 2, simulation: the digital twin, the sampled-data simulator, results and metrics.

* :mod:`~servofunnel.sim.bench` - plant integration, friction, actuator, sensors, presets;
* :mod:`~servofunnel.sim.simulator` - the sampled-data runner (:func:`simulate`,
  :class:`Simulator`); it owns the sampling semantics;
* :mod:`~servofunnel.sim.twin` - the same bench stepped one sample at a time
  (:class:`BenchTwin`, what the real-time bench server runs);
* :mod:`~servofunnel.sim.results` - :class:`Result` and its files;
* :mod:`~servofunnel.sim.files` - atomic writes and completion markers;
* :mod:`~servofunnel.sim.metrics` - the paper's metrics as pure functions;
* :mod:`~servofunnel.sim.status` - the one table of run statuses.

May import: layer 1 (:mod:`servofunnel.core`), pyarrow, pandas (matplotlib only lazily).
"""

from __future__ import annotations

from servofunnel._lazy import lazy_exports

_EXPORTS = {
    "simulate": "simulator",
    "Simulator": "simulator",
    "BenchTwin": "twin",
    "Result": "results",
    "Event": "results",
    "ResultError": "results",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
