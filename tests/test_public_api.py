"""The public names: what ``from servofunnel import ...`` offers, before and after the re-layout.

Release 0.1 exported the names in ``V01``; they must keep importing from the top namespace.
The module paths of 0.1 (a flat package) still import, with a ``DeprecationWarning`` that
names the new place, and resolve to the very module that now holds the code.
"""

from __future__ import annotations

import importlib
import subprocess
import sys
import warnings

import pytest

import servofunnel

#: ``servofunnel.__all__`` of release 0.1.
V01 = (
    "CallableReference", "ConstantFunnel", "ConstantReference", "Controller", "ExponentialFunnel",
    "FeedforwardTable", "FunnelController", "FunnelViolation", "InconsistentInitialValues",
    "LinearSystem", "ModelError", "MultibodyModel", "NewtonFailure", "PolynomialTransition",
    "Reference", "ServoConstraintFeedforward", "TwoDOFController", "UserError", "__version__",
    "byrnes_isidori", "mass_spring_chain", "paper_funnel", "paper_reference",
    "torsional_oscillator", "torsional_reduced_linear",
)

#: Old module path -> a name it held, and the module that holds it now.
OLD_PATHS = {
    "servofunnel.bench": ("torsional_bench", "servofunnel.sim.bench"),
    "servofunnel.bench.presets": ("torsional_bench", "servofunnel.sim.bench.presets"),
    "servofunnel.feedback": ("FunnelController", "servofunnel.core.feedback"),
    "servofunnel.feedforward": ("ServoConstraintFeedforward", "servofunnel.core.feedforward"),
    "servofunnel.combined": ("TwoDOFController", "servofunnel.core.twodof"),
    "servofunnel.model": ("MultibodyModel", "servofunnel.core.model"),
    "servofunnel.reference": ("paper_reference", "servofunnel.core.reference"),
    "servofunnel.results": ("Result", "servofunnel.sim.results"),
    "servofunnel.io": ("atomic_write_text", "servofunnel.sim.files"),
    "servofunnel.experiments.config": ("validate", "servofunnel.config.schema"),
    "servofunnel.findings": ("evaluate_findings", "servofunnel.paper.findings"),
    "servofunnel.reproduce": ("reproduce", "servofunnel.paper.reproduce"),
}


@pytest.mark.parametrize("name", V01)
def test_every_name_of_release_0_1_imports_from_the_top(name):
    assert hasattr(servofunnel, name)
    assert name in servofunnel.__all__


def test_every_public_name_resolves():
    for name in servofunnel.__all__:
        assert getattr(servofunnel, name) is not None, name


def test_the_simulation_names_load_lazily():
    code = (
        "import sys, servofunnel\n"
        "assert 'servofunnel.sim.simulator' not in sys.modules\n"
        "from servofunnel import simulate, torsional_bench\n"
        "assert 'servofunnel.sim.simulator' in sys.modules\n"
        "from servofunnel.sim.simulator import simulate as s\n"
        "assert s is simulate\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.parametrize("old", sorted(OLD_PATHS))
def test_module_paths_of_release_0_1_import_with_a_deprecation_warning(old):
    name, new = OLD_PATHS[old]
    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mod = importlib.import_module(old)
    assert mod is importlib.import_module(new)
    assert hasattr(mod, name)
    msgs = [str(w.message) for w in caught if issubclass(w.category, DeprecationWarning)]
    assert any(old in m and new in m for m in msgs), msgs
