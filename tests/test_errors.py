"""The shared number checks of :mod:`servofunnel.errors`: value back, or one line naming it."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from servofunnel.errors import UserError, finite_number, positive_number


class _Custom(ValueError):
    pass


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_finite_number_returns_every_finite_float(x):
    assert finite_number(x, "a") == x


@given(st.floats(min_value=0.0, exclude_min=True, allow_infinity=False))
def test_positive_number_returns_every_positive_float(x):
    assert positive_number(x, "a") == x


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("x", "funnel.c must be a real number, got 'x'"),
        (None, "funnel.c must be a real number, got None"),
        (math.nan, "funnel.c must be finite, got nan"),
        (-math.inf, "funnel.c must be finite, got -inf"),
    ],
)
def test_finite_number_names_the_field(value, message):
    with pytest.raises(_Custom) as info:
        finite_number(value, "funnel.c", _Custom)
    assert str(info.value) == message


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (0.0, "dt must be finite and > 0, got 0.0"),
        (-1, "dt must be finite and > 0, got -1.0"),
        (math.inf, "dt must be finite and > 0, got inf"),
        (math.nan, "dt must be finite and > 0, got nan"),
        ("fast", "dt must be finite and > 0, got 'fast'"),
    ],
)
def test_positive_number_names_the_field_and_range(value, message):
    with pytest.raises(UserError) as info:
        positive_number(value, "dt")
    assert str(info.value) == message
