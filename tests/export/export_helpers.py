"""Helpers of the export tests (imported by the test modules and conftest)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

needs_cc = pytest.mark.skipif(
    shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler"
)


def replay_python(ctrl, dt: float, Y: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Step a Python controller over the measurements ``Y``; commands and every log signal."""
    ctrl.reset(0.0, dt)
    n = len(Y)
    u = np.zeros((n, ctrl.m))
    logs: dict[str, list] = {}
    for k in range(n):
        u[k] = ctrl.step(k * dt, Y[k])
        for key, v in ctrl.last.items():
            logs.setdefault(key, []).append(np.array(v, dtype=float))
    return u, {k: np.array(v) for k, v in logs.items()}
