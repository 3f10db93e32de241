"""``Result.channels(name)``: every signal as ``(N, k)``, a read-only view."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.sim.results import Result


def _result() -> Result:
    t = np.linspace(0.0, 1.0, 11)
    return Result(t, {"u": np.sin(t), "q": np.column_stack([t, 2 * t]), "flag": t > 0.5})


def test_one_channel_becomes_a_column_and_several_stay_as_they_are():
    res = _result()
    u = res.channels("u")
    assert res["u"].shape == (11,) and u.shape == (11, 1)  # res["u"] keeps its shape
    np.testing.assert_array_equal(u[:, 0], res["u"])
    assert res.channels("q").shape == (11, 2) and res.channels("q") is res["q"]
    assert res.channels("flag").dtype == bool and res.channels("t").shape == (11, 1)


def test_channels_is_a_read_only_view_not_a_copy():
    res = _result()
    u = res.channels("u")
    assert np.shares_memory(u, res["u"]) and u.base is not None
    with pytest.raises(ValueError, match="read-only"):
        u[0, 0] = 1.0


def test_a_difference_with_a_model_layer_array_keeps_its_shape():
    """The hazard the accessor removes: (N,) - (N, 1) broadcasts to (N, N)."""
    res = _result()
    traj_u = np.sin(res.t)[:, None]  # FeedforwardTrajectory.u, reference(t): (N, m)
    assert (res["u"] - traj_u).shape == (11, 11)
    d = res.channels("u") - traj_u
    assert d.shape == (11, 1) and np.all(d == 0.0)


def test_unknown_names_are_named(tmp_path):
    with pytest.raises(KeyError, match=r"no signal 'x' \(signals: u, q, flag\)"):
        _result().channels("x")


def test_a_saved_and_loaded_run_gives_the_same_channels(tmp_path):
    res = _result()
    res.save(tmp_path / "run")
    back = Result.load(tmp_path / "run")
    for name in ("u", "q"):
        np.testing.assert_array_equal(back.channels(name), res.channels(name))
