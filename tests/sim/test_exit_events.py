"""A funnel exit names the error variable that reached its bound.

For the funnel of relative degree r the guarantee is ``||w_k|| < 1`` for every error
variable; when one reaches 1 while ``||e||`` is still far inside ``psi``, the event must say
which (``||w_3|| = 1``), not report ``|e|`` against ``psi``. The case: the shipped
relative-degree-3 chain with a 16x stronger feedback, which leaves the funnel early.
"""

from __future__ import annotations

import numpy as np

from servofunnel.experiments.build import load_experiment, simulate_experiment


def test_a_higher_order_exit_names_the_error_variable():
    exp = load_experiment("three_mass_rd3_1kHz", ["controller.feedback.scale=0.0286",
                                                  "duration=2.0"])
    res = simulate_experiment(exp)
    assert res.status == "left_funnel"
    ev = [e for e in res.events if e.kind == "left_funnel"]
    assert ev and ev[0].message.startswith("||w_"), ev[0].message
    assert ev[0].values["value"] >= ev[0].values["bound"] == 1.0
    k = int(np.searchsorted(res.t, ev[0].t))
    assert abs(float(np.ravel(res["e"])[k])) < float(res["psi"][k])  # |e| alone is inside
