r"""Disturbance forces ``d(t)`` on the load.

The simulator is exact when ``d`` is piecewise constant in time: every change of value is a
scheduled event and the closed form holds between them.  Constant, step and piecewise-constant
disturbances are therefore simulated exactly.  A general function of time is approximated by a
piecewise-constant one on a fixed grid of cells ``[k h, (k+1) h)`` holding the value at the cell
midpoint, ``d(t) ~ d((k + 1/2) h)`` (the midpoint rule: the error of the trajectory is
``O(h^2)``); ``h`` is :attr:`FunctionDisturbance.resolution`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dma_opt.errors import ParameterError


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ParameterError(f"{name} must be a finite force in N but is {value!r}")
    return v


@dataclass(frozen=True)
class ConstantDisturbance:
    """A constant force ``d`` (N)."""

    value: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "value", _finite("disturbance", self.value))

    exact = True

    def next_change(self, t: float) -> float:
        """The first time after ``t`` at which the value changes (``inf``: never)."""
        return math.inf

    def value_on(self, t_a: float, t_b: float) -> float:
        """The (constant) value used on ``[t_a, t_b]``."""
        return self.value

    def __call__(self, t: float) -> float:
        return self.value


@dataclass(frozen=True)
class PiecewiseConstantDisturbance:
    """``values[0]`` before ``times[0]``, ``values[i]`` on ``[times[i-1], times[i])``,
    ``values[-1]`` after ``times[-1]``; ``len(values) == len(times) + 1``."""

    times: tuple[float, ...]
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        ts = tuple(float(t) for t in self.times)
        vs = tuple(_finite(f"disturbance values[{i}]", v) for i, v in enumerate(self.values))
        if len(vs) != len(ts) + 1:
            raise ParameterError(
                f"disturbance values must have len(times) + 1 = {len(ts) + 1} entries "
                f"but has {len(vs)}"
            )
        for i, t in enumerate(ts):
            if not math.isfinite(t) or t < 0:
                raise ParameterError(f"disturbance times[{i}] = {t} but must be finite and >= 0")
            if i and t <= ts[i - 1]:
                raise ParameterError(
                    f"disturbance times must increase but times[{i}] = {t} <= times[{i-1}]"
                )
        object.__setattr__(self, "times", ts)
        object.__setattr__(self, "values", vs)

    exact = True

    def next_change(self, t: float) -> float:
        """The first change time strictly after ``t``."""
        for s in self.times:
            if s > t:
                return s
        return math.inf

    def value_on(self, t_a: float, t_b: float) -> float:
        """The value on ``[t_a, t_b]`` (which never straddles a change)."""
        return self(0.5 * (t_a + t_b))

    def __call__(self, t: float) -> float:
        i = int(np.searchsorted(self.times, t, side="right"))
        return self.values[i]


def StepDisturbance(time: float, after: float, before: float = 0.0) -> PiecewiseConstantDisturbance:
    """A step from ``before`` to ``after`` at ``time`` (exact)."""
    return PiecewiseConstantDisturbance((time,), (before, after))


@dataclass(frozen=True)
class FunctionDisturbance:
    """Any function of time, sampled at cell midpoints on a grid of width ``resolution`` (s).

    Not exact: the simulator sees ``d((k + 1/2) h)`` on ``[k h, (k + 1) h)``.
    """

    fn: Callable[[float], float]
    resolution: float = 1e-3

    def __post_init__(self) -> None:
        if not callable(self.fn):
            raise ParameterError(f"disturbance function must be callable but is {self.fn!r}")
        r = float(self.resolution)
        if not math.isfinite(r) or r <= 0:
            raise ParameterError(f"resolution must be > 0 (seconds) but is {self.resolution!r}")

    exact = False

    def next_change(self, t: float) -> float:
        """The next grid time after ``t``."""
        h = self.resolution
        k = math.floor(t / h + 1e-9) + 1
        return k * h

    def value_on(self, t_a: float, t_b: float) -> float:
        """The midpoint value of the grid cell holding ``[t_a, t_b]``."""
        h = self.resolution
        k = math.floor(0.5 * (t_a + t_b) / h)
        return _finite("disturbance(t)", self.fn((k + 0.5) * h))

    def __call__(self, t: float) -> float:
        return float(self.fn(t))


Disturbance = ConstantDisturbance | PiecewiseConstantDisturbance | FunctionDisturbance


def as_disturbance(d: float | Disturbance | Callable[[float], float] | Sequence[float]) -> Disturbance:
    """Normalise a number (constant), a disturbance object, or a callable (sampled at 1 ms)."""
    if isinstance(d, (ConstantDisturbance, PiecewiseConstantDisturbance, FunctionDisturbance)):
        return d
    if callable(d):
        return FunctionDisturbance(d)
    if isinstance(d, (int, float, np.integer, np.floating)) and not isinstance(d, bool):
        return ConstantDisturbance(float(d))
    raise ParameterError(
        "disturbance must be a number (N), a callable of time, or a ConstantDisturbance / "
        f"PiecewiseConstantDisturbance / FunctionDisturbance, but is {d!r}"
    )
