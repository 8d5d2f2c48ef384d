"""The closed-loop contract every controller and switching law follows (do-mpc's ``make_step``).

A controller has ``reset()`` and ``step(measurement) -> pattern``.  The pattern is counts per unit
(shape (P,)) for one chain, or a tuple of two such patterns (chain A, chain B) for the antagonistic
load.  The closed-loop harness calls ``step`` once per control period with a :class:`Measurement`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Measurement:
    """What a controller sees at a control instant.

    Attributes
    ----------
    t : float
        Time in s.
    position : float
        Measured load position ``x`` (chain A length) in m.
    velocity : float or None
        Measured velocity in m/s, or None where only the position is measured.
    commanded : tuple of ndarray
        The pattern(s) commanded at the previous instant (one per chain).
    effective : tuple of ndarray
        The pattern(s) the plant actually has now (lagging solenoids, pull-outs), one per chain.
    """

    t: float
    position: float
    velocity: float | None
    commanded: tuple[np.ndarray, ...] = field(default_factory=tuple)
    effective: tuple[np.ndarray, ...] = field(default_factory=tuple)


@runtime_checkable
class Controller(Protocol):
    """Anything with ``reset()`` and ``step(measurement) -> pattern``."""

    def reset(self) -> None:
        """Return to the initial internal state."""

    def step(self, measurement: Measurement) -> np.ndarray | tuple[np.ndarray, ...]:
        """The pattern (or one pattern per chain) to command now."""
