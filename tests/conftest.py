"""Shared test fixtures.

``run_both`` runs one controller on both paths of the simulator, the compiled sample map
and the controller's own Python ``step`` (``Simulator(..., backend="python")``), so a test
can check that the symbolic block and the Python code of a controller agree.

Property tests (hypothesis) draw at random on a developer's machine, where a new failing
example is worth finding; under CI (``CI`` set, as ``.ci/run`` runs) they are derandomized,
so a submission is judged on the same draws every time and a found counterexample is kept as
an ``@example`` in its test.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture
def run_both() -> Callable[..., tuple[Any, Any]]:
    """``run_both(bench, make, rate, duration, **run_kw) -> (compiled, python)`` results.

    ``make()`` builds a fresh controller for each path (controllers keep state).
    ``run_kw`` goes to :meth:`Simulator.run` (``seed``, ``q0``, ``v0``); ``sim_kw`` (a
    dict) to the :class:`Simulator` of both.
    """
    from servofunnel.sim.simulator import Simulator

    def run(bench, make, rate, duration, *, sim_kw=None, **run_kw):
        sim_kw = dict(sim_kw or {})
        a = Simulator(bench, make(), rate, backend="compiled", **sim_kw).run(duration, **run_kw)
        b = Simulator(bench, make(), rate, backend="python", **sim_kw).run(duration, **run_kw)
        assert a.meta["compiled"] and not b.meta["compiled"]
        return a, b

    return run
