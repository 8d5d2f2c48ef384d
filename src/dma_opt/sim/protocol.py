"""The closed-loop contract every controller, switching law and plant follows (do-mpc's ``make_step``).

A controller has ``reset()`` and ``step(measurement) -> pattern``.  The pattern is counts per unit
(shape (P,)) for one chain, or a tuple of two such patterns (chain A, chain B) for the antagonistic
load.  The closed-loop harness calls ``step`` once per control period with a :class:`Measurement`.

A plant (:class:`PlantInterface`) is what the harness drives: ``measure()`` gives the
:class:`Measurement` at the current instant, ``command(pattern)`` validates and applies a pattern,
``advance(t)`` lets time run to ``t`` (the simulator integrates exactly; a device waits on its clock)
and ``finish(steps)`` closes the run and returns its record.  The exact simulator
(:class:`dma_opt.sim.plant.Plant`) is one implementation; a hardware device, a replayed log or
another simulator are others.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

SWITCH_ON_TIME = 0.030
"""Default solenoid delay (s) from a motor unit's on command to its lobe latching (the paper's
actuator; every plant, harness and study default)."""

SWITCH_OFF_TIME = 0.015
"""Default solenoid delay (s) from a motor unit's off command to its lobe releasing."""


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


@runtime_checkable
class PlantInterface(Protocol):
    """What :func:`dma_opt.sim.closed_loop.run_loop` drives: the simulator, a device, a replayed log.

    The harness calls, per control instant ``t_k``: ``advance(t_k)`` (not at k = 0), ``measure()``,
    the controller, then ``command(pattern)``; at the end ``advance(t_final)`` and
    ``finish(steps)``.
    """

    @property
    def t(self) -> float:
        """The plant's current time in s."""

    def measure(self) -> Measurement:
        """The measurement at the current time (position, velocity or None, commanded, effective)."""

    def command(self, patterns: Any, name: str = "pattern") -> tuple[np.ndarray, ...]:
        """Validate and apply pattern(s) now; return the commanded (P, N) masks, one per chain.

        ``name`` is what an error message calls ``patterns`` (the harness passes
        ``"controller output"``).

        Raises
        ------
        PatternError
            The pattern cannot be realised by this plant's actuator.
        """

    def advance(self, t: float) -> None:
        """Let time run to ``t`` (s), ``t`` >= the current time."""

    def finish(self, steps: list[Any]) -> Any:
        """End the run and return its record (a :class:`~dma_opt.sim.trajectory.Trajectory` for
        the simulator), given one :class:`~dma_opt.sim.trajectory.ControlStep` per controller call."""
