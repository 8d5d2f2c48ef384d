r"""Switching laws (paper Sec. 3.2, Figure 8) as controllers of the common protocol.

Each has ``reset()`` and ``step(measurement) -> pattern`` and is sampled by the closed-loop harness
every control period, so a law switches at the first control instant at which its condition holds
(and the solenoid delays then apply).  Patterns are counts per unit (or boolean masks), or a tuple
of two for the antagonistic load; they are returned as given.

* :class:`ConstantPattern`: ``p(t) = p``.
* :class:`TimeSwitch`: ``p(t) = p_i`` for ``times[i-1] <= t < times[i]``.
* :class:`PositionSwitch`: ``p = left`` if ``x < threshold`` else ``right``.
* :class:`VelocitySwitch`: ``p = extending`` while ``v > 0``, ``retracting`` while ``v < 0``, and
  the previous pattern at ``v = 0`` (paper Fig. 8d: the "stiff" pattern on one half of the cycle).
* :class:`FunctionLaw`: any ``fn(measurement) -> pattern``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from dma_opt.errors import ParameterError
from dma_opt.sim.protocol import Measurement


class ConstantPattern:
    """Always the same pattern.

    Parameters
    ----------
    pattern : pattern or tuple of patterns
    """

    def __init__(self, pattern: Any) -> None:
        self.pattern = pattern

    def reset(self) -> None:
        """Nothing to reset."""

    def step(self, measurement: Measurement) -> Any:
        """The constant pattern."""
        return self.pattern


class TimeSwitch:
    """Pattern ``patterns[i]`` on ``[times[i-1], times[i])`` (``patterns[0]`` before ``times[0]``).

    Parameters
    ----------
    times : sequence of float
        Increasing switching times (s), ``len(patterns) - 1`` of them.
    patterns : sequence of patterns
    """

    def __init__(self, times: Sequence[float], patterns: Sequence[Any]) -> None:
        ts = [float(t) for t in times]
        if len(patterns) != len(ts) + 1:
            raise ParameterError(
                f"patterns must have len(times) + 1 = {len(ts) + 1} entries but has {len(patterns)}"
            )
        for i, t in enumerate(ts):
            if not math.isfinite(t) or t < 0 or (i and t <= ts[i - 1]):
                raise ParameterError(f"times must be finite, >= 0 and increasing; times[{i}] = {t}")
        self.times = ts
        self.patterns = list(patterns)

    def reset(self) -> None:
        """Nothing to reset."""

    def step(self, measurement: Measurement) -> Any:
        """The pattern of the current time interval."""
        i = int(np.searchsorted(self.times, measurement.t, side="right"))
        return self.patterns[i]


class PositionSwitch:
    """``left`` while ``x < threshold``, else ``right`` (paper Fig. 8c: switch at the origin).

    Parameters
    ----------
    threshold : float
        Switching position (m).
    left, right : pattern
    """

    def __init__(self, threshold: float, left: Any, right: Any) -> None:
        th = float(threshold)
        if not math.isfinite(th):
            raise ParameterError(f"threshold must be a finite position in m but is {threshold!r}")
        self.threshold = th
        self.left = left
        self.right = right

    def reset(self) -> None:
        """Nothing to reset."""

    def step(self, measurement: Measurement) -> Any:
        """``left`` or ``right`` by the measured position."""
        return self.left if measurement.position < self.threshold else self.right


class VelocitySwitch:
    """``extending`` while ``v > 0``, ``retracting`` while ``v < 0`` (paper Fig. 8d).

    Parameters
    ----------
    extending : pattern
        Pattern while the load moves in +x (chain A lengthening).
    retracting : pattern
        Pattern while the load moves in -x.
    """

    def __init__(self, extending: Any, retracting: Any) -> None:
        self.extending = extending
        self.retracting = retracting
        self._last: Any = None

    def reset(self) -> None:
        """Forget the last pattern."""
        self._last = None

    def step(self, measurement: Measurement) -> Any:
        """The pattern for the sign of the measured velocity (the previous one at v = 0)."""
        v = measurement.velocity
        if v is None:
            raise ParameterError(
                "VelocitySwitch needs the velocity: run it with measure_velocity=True"
            )
        if v > 0:
            self._last = self.extending
        elif v < 0:
            self._last = self.retracting
        elif self._last is None:
            self._last = self.extending
        return self._last


class FunctionLaw:
    """Any user function ``fn(measurement) -> pattern``.

    Parameters
    ----------
    fn : callable
        Called at every control instant.
    reset_fn : callable, optional
        Called by :meth:`reset`.
    """

    def __init__(self, fn: Callable[[Measurement], Any],
                 reset_fn: Callable[[], None] | None = None) -> None:
        if not callable(fn):
            raise ParameterError(f"fn must be callable but is {fn!r}")
        self.fn = fn
        self.reset_fn = reset_fn

    def reset(self) -> None:
        """Call ``reset_fn`` if given."""
        if self.reset_fn is not None:
            self.reset_fn()

    def step(self, measurement: Measurement) -> Any:
        """``fn(measurement)``."""
        return self.fn(measurement)
