"""Bad input raises the right error class (subclasses of ValueError) naming argument and value."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dma_opt.errors import ParameterError, PatternError
from dma_opt.model import Bundle, Chain, UnitParams, default_chain


def test_error_classes_are_value_errors():
    assert issubclass(ParameterError, ValueError)
    assert issubclass(PatternError, ValueError)


@pytest.mark.parametrize(
    ("pattern", "match"),
    [
        ([4, 0, 1], r"pattern has 3 entries but the chain has 4 units"),
        ([4, 0, 1, 3, 2], r"pattern has 5 entries but the chain has 4 units"),
        ([4, 0, 7, 3], r"pattern\[2\] = 7 .*6 healthy"),
        ([4, -1, 1, 3], r"pattern\[1\] = -1"),
        ([4.5, 0, 1, 3], r"pattern must hold integer counts.*4\.5"),
        (np.ones((3, 6), dtype=bool), r"pattern.*shape \(4, 6\).*\(3, 6\)"),
    ],
)
def test_bad_patterns(pattern, match):
    c = default_chain()
    with pytest.raises(PatternError, match=match):
        c.force(0.09, pattern)


def test_count_above_healthy_names_failed_units():
    u = UnitParams(failed=(True, False, True, False, False, False))  # 4 healthy
    c = Chain([UnitParams(), u])
    c.force(0.05, [6, 4])  # fine
    with pytest.raises(PatternError, match=r"pattern\[1\] = 5 but unit 1 has only 4 healthy"):
        c.force(0.05, [6, 5])


def test_failed_motor_unit_named_active():
    u = UnitParams(failed=(False, False, True, False, False, False))
    c = Chain([u, UnitParams()])
    mask = np.zeros((2, 6), dtype=bool)
    mask[0, 2] = True
    with pytest.raises(PatternError, match=r"motor unit 2 of unit 0 .*failed"):
        c.force(0.05, mask)
    mask[0, 2], mask[0, 3] = False, True
    assert c.force(0.05, mask) >= 0.0  # a healthy one is fine


def test_bundle_names_the_chain():
    b = Bundle([default_chain(), default_chain()])
    with pytest.raises(PatternError, match=r"patterns\[1\]: pattern\[0\] = 9"):
        b.force(0.09, [[4, 0, 1, 3], [9, 0, 0, 0]])
    with pytest.raises(PatternError, match=r"one pattern per chain \(2\) but gives 1"):
        b.force(0.09, [[4, 0, 1, 3]])


@pytest.mark.parametrize(
    ("length", "match"),
    [
        (math.nan, r"length must be finite.*nan"),
        ([0.09, math.nan], r"length must be finite.*length\[1\] = nan"),
        (-0.01, r"length must be >= 0.*-0\.01"),
        ([0.09, 0.1, -1.0], r"length\[2\] = -1\.0"),
        (math.inf, r"length must be finite.*inf"),
    ],
)
@pytest.mark.parametrize(
    "query", ["force", "stiffness", "unit_lengths", "unit_classes", "lobe_forces"]
)
def test_bad_lengths(length, match, query):
    c = default_chain()
    with pytest.raises(ParameterError, match=match):
        getattr(c, query)(length, [4, 0, 1, 3])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"stiffness": 0.0}, r"stiffness\[0\] = 0\.0 but lobe stiffness must be > 0"),
        ({"stiffness": -105.0}, r"stiffness\[0\] = -105\.0"),
        ({"stiffness": (105.0, 105.0, -1.0, 105.0, 105.0, 105.0)}, r"stiffness\[2\] = -1\.0"),
        ({"stiffness": math.nan}, r"stiffness\[0\] = nan"),
        ({"rest_inactive": 0.019}, r"rest_inactive\[0\] = 0\.019 must exceed rest_active\[0\]"),
        ({"rest_inactive": 0.010}, r"rest_inactive\[0\] = 0\.01 must exceed rest_active\[0\]"),
        ({"rest_active": -0.001}, r"rest_active\[0\] = -0\.001"),
        ({"holding_force": 0.0}, r"holding_force\[0\] = 0\.0"),
        ({"n_motor_units": 0}, r"n_motor_units must be an integer >= 1 but is 0"),
        ({"stiffness": (105.0, 105.0)}, r"stiffness must be one number or one value per lobe"),
        ({"failed": (True, False)}, r"failed must be 6 booleans"),
    ],
)
def test_bad_unit_params(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        UnitParams(**kwargs)


def test_bad_chain_construction():
    with pytest.raises(ParameterError, match=r"n_units must be >= 1 but is 0"):
        Chain(UnitParams(), n_units=0)
    with pytest.raises(ParameterError, match=r"n_units is required"):
        Chain(UnitParams())
    with pytest.raises(ParameterError, match=r"units\[1\] must be a UnitParams but is int"):
        Chain([UnitParams(), 3])


def test_bad_force_for_inverse():
    c = default_chain()
    with pytest.raises(ParameterError, match=r"force must be finite and >= 0.*-1"):
        c.length_at_force(-1.0, [4, 0, 1, 3])
