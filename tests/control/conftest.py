"""Fixtures shared by the baseline-controller tests in ``tests/control``.

``chain`` (the default actuator) and ``table`` (its Method II lookup table) are module-scoped, so
each test module builds its own, as before.  They are also visible in ``tests/control/mpc``, which
neither requests nor defines fixtures of these names (a module-level fixture there would override
these).
"""

from __future__ import annotations

import pytest

from dma_opt.control.quantize import LookupTable
from dma_opt.model import Chain, default_chain


@pytest.fixture(scope="module")
def chain() -> Chain:
    """The default actuator: 4 units x 6 motor units (``docs/actuator.md``)."""
    return default_chain()


@pytest.fixture(scope="module")
def table(chain: Chain) -> LookupTable:
    """The Method II lookup table of :func:`chain` on its default grid."""
    return LookupTable.build(chain)
