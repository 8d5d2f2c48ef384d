"""Small study specs shared by the study tests (short runs, so the whole folder stays fast)."""

from __future__ import annotations

import copy
from typing import Any

import pytest

BASE: dict[str, Any] = {
    "study": {"name": "tiny", "seed": 7, "t_final": 0.5, "window": 0.2},
    "config": {"mpc": {"horizon": 2}},
    "axes": [{"key": "unit.stiffness", "values": [95.0, 105.0]}],
    "scenarios": [{"name": "step", "x0": 0.095, "reference": 0.090}],
    "controllers": [{"name": "baseline", "type": "baseline"}],
}


@pytest.fixture
def spec_dict() -> dict[str, Any]:
    """A two-run baseline study of 0.5 s runs (a fresh copy per test)."""
    return copy.deepcopy(BASE)
