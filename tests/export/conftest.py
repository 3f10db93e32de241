"""Fixtures of the export tests: simulated runs and their exported, compiled controllers.

``exported(name, *overrides)`` simulates the shipped experiment (the measurements to
replay), builds a fresh Python controller of it, exports that controller and compiles
the package; results are cached per session, since several tests replay the same run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest


@dataclass
class Exported:
    exp: Any
    result: Any
    directory: Any
    library: Any

    @property
    def dt(self) -> float:
        return 1.0 / self.exp.rate

    def python_controller(self):
        from servofunnel.experiments.build import build_controller

        return build_controller(self.exp.config)

    def measurements(self) -> np.ndarray:
        t = self.result.t
        return np.asarray(self.result["y"], dtype=float).reshape(len(t), -1)


@pytest.fixture(scope="session")
def exported(tmp_path_factory):
    from servofunnel.experiments.build import load_experiment, simulate_experiment
    from servofunnel.export import export_controller
    from servofunnel.export.native import compile_package

    cache: dict[tuple, Exported] = {}

    def get(name: str, *overrides: str, prefix: str = "sfc") -> Exported:
        key = (name, overrides, prefix)
        if key not in cache:
            exp = load_experiment(name, list(overrides))
            res = simulate_experiment(exp)
            from servofunnel.experiments.build import build_controller

            d = tmp_path_factory.mktemp(name)
            export_controller(
                build_controller(exp.config), d, name=exp.name, prefix=prefix, dt=1.0 / exp.rate
            )
            cache[key] = Exported(exp, res, d, compile_package(d))
        return cache[key]

    return get
