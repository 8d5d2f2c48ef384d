"""Pure NumPy physics of discrete muscle-like actuators: units, chains, bundles, patterns."""

from dma_opt.model.bundle import Bundle
from dma_opt.model.chain import Chain, ChainTable
from dma_opt.model.patterns import (
    activation_level,
    canonical,
    enumerate_patterns,
    n_distinct_patterns,
    parse_pattern,
    toggle_count,
)
from dma_opt.model.unit import UnitClass, UnitParams

__all__ = [
    "Bundle",
    "Chain",
    "ChainTable",
    "UnitClass",
    "UnitParams",
    "activation_level",
    "canonical",
    "default_chain",
    "enumerate_patterns",
    "n_distinct_patterns",
    "parse_pattern",
    "toggle_count",
]


def default_chain(n_units: int = 4) -> Chain:
    """The default actuator of ``docs/actuator.md`` (assumed values): P units of six."""
    return Chain(UnitParams(), n_units=n_units)
