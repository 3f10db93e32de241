"""Grey-box identification of the bench: fit the digital twin to recorded runs.

``identify(runs, params, ...)`` (the command ``servofunnel identify``) loads run
directories or CSV / .mat / Parquet logs (:mod:`~servofunnel.ident.data`), fits the named
bench values (:mod:`~servofunnel.ident.params`) by an output-error multiple-shooting
problem of the smooth sampled twin (:mod:`~servofunnel.ident.model`,
:mod:`~servofunnel.ident.fit`), verifies the estimates with the exact twin, and writes a
``[bench]`` table, ``run.json`` and a figure (:mod:`~servofunnel.ident.report`).
"""

from servofunnel.ident.data import Record, load_record, replay
from servofunnel.ident.identify import Identification, bench_values, identify, nrmse
from servofunnel.ident.params import PARAMETERS, IdentError

__all__ = [
    "PARAMETERS",
    "IdentError",
    "Identification",
    "Record",
    "bench_values",
    "identify",
    "load_record",
    "nrmse",
    "replay",
]
