"""dma_opt: design, simulation and mixed-integer MPC of discrete muscle-like actuators.

The physics lives in :mod:`dma_opt.model` (pure NumPy); see ``docs/actuator.md`` in the
repository for the conventions.  SI units everywhere.
"""

from dma_opt.errors import (
    ConfigError,
    DmaOptError,
    InfeasibleError,
    MissingExtraError,
    ParameterError,
    PatternError,
)

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "DmaOptError",
    "InfeasibleError",
    "MissingExtraError",
    "ParameterError",
    "PatternError",
    "__version__",
]
