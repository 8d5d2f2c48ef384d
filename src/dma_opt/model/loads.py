r"""Loads driven by DMAs (paper Figs. 7 and 13, ``model.md`` section 4).

The mass position ``x`` is the length of chain A measured from its fixed end.

* :class:`ReturnSpringLoad`: ``m x'' = k_r (x_r - x) - F_A(x; p) + d - c x'``.
* :class:`AntagonisticLoad`: fixtures ``D`` apart, chain B spans ``D - x``:
  ``m x'' = -F_A(x; p_A) + F_B(D - x; p_B) + d - c x'``.

Both are written as ``m x'' = s(x) + sum_c sigma_c F_c(lambda_c(x)) + d - c x'`` with the spring force
``s``, chain signs ``sigma = (-1,)`` or ``(-1, +1)`` and chain lengths ``lambda_c``: every consumer
(simulator, prediction model, controllers) uses that one form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dma_opt.errors import ParameterError


def _positive(name: str, value: float, allow_zero: bool = False) -> float:
    v = float(value)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ParameterError(f"{name} must be {'>= 0' if allow_zero else '> 0'} but is {value!r}")
    return v


@dataclass(frozen=True)
class ReturnSpringLoad:
    """A mass pulled by one chain against a linear return spring (paper Figure 7).

    Parameters
    ----------
    mass : float
        Load mass ``m`` in kg, > 0.
    return_stiffness : float
        Return spring stiffness ``k_r`` in N/m, >= 0.
    return_length : float
        Position ``x_r`` at which the return spring is unloaded, in m.
    damping : float
        Viscous damping ``c`` in N s/m, >= 0 (0 in the paper).
    """

    mass: float = 0.5
    return_stiffness: float = 100.0
    return_length: float = 0.100
    damping: float = 0.0

    def __post_init__(self) -> None:
        _positive("mass", self.mass)
        _positive("return_stiffness", self.return_stiffness, allow_zero=True)
        _positive("return_length", self.return_length, allow_zero=True)
        _positive("damping", self.damping, allow_zero=True)

    n_chains = 1
    signs = (-1.0,)

    def chain_lengths(self, x: np.ndarray | float) -> tuple[np.ndarray | float, ...]:
        """Length of each chain at mass position ``x``."""
        return (x,)

    def spring_force(self, x: np.ndarray | float) -> np.ndarray | float:
        """Force of the return spring on the mass, ``k_r (x_r - x)``."""
        return self.return_stiffness * (self.return_length - x)

    @property
    def spring_stiffness(self) -> float:
        """``-d s / dx``, the stiffness of the spring part."""
        return self.return_stiffness

    def spring_energy(self, x: np.ndarray | float) -> np.ndarray | float:
        """Elastic energy of the return spring, ``k_r (x - x_r)^2 / 2``."""
        return 0.5 * self.return_stiffness * (np.asarray(x) - self.return_length) ** 2


@dataclass(frozen=True)
class AntagonisticLoad:
    """A mass between two chains whose fixtures are ``fixture_distance`` apart (paper Figure 13).

    Parameters
    ----------
    mass : float
        Load mass in kg, > 0.
    fixture_distance : float
        Distance ``D`` between the fixed ends, in m; chain B has length ``D - x``.
    damping : float
        Viscous damping in N s/m, >= 0.
    """

    mass: float = 0.5
    fixture_distance: float = 0.190
    damping: float = 0.0

    def __post_init__(self) -> None:
        _positive("mass", self.mass)
        _positive("fixture_distance", self.fixture_distance)
        _positive("damping", self.damping, allow_zero=True)

    n_chains = 2
    signs = (-1.0, 1.0)

    def chain_lengths(self, x: np.ndarray | float) -> tuple[np.ndarray | float, ...]:
        """Lengths of chains A and B at mass position ``x``."""
        return (x, self.fixture_distance - x)

    def spring_force(self, x: np.ndarray | float) -> np.ndarray | float:
        """No spring besides the chains."""
        return 0.0 * np.asarray(x, dtype=float)

    @property
    def spring_stiffness(self) -> float:
        """No spring besides the chains."""
        return 0.0

    def spring_energy(self, x: np.ndarray | float) -> np.ndarray | float:
        """No spring besides the chains."""
        return 0.0 * np.asarray(x, dtype=float)


Load = ReturnSpringLoad | AntagonisticLoad
