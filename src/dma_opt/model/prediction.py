r"""The canonical discrete-time prediction model shared by every controller (``docs/mpc.md``).

Semi-implicit Euler with the chain force taken at the start of the step:

.. math::
    a_t &= \big(s(x_t) + \textstyle\sum_c \sigma_c F_c(\lambda_c(x_t); p_{c,t}) + d - c\,v_t\big)/m \\
    v_{t+1} &= v_t + \Delta t\, a_t, \qquad x_{t+1} = x_t + \Delta t\, v_{t+1}

For the return-spring load this is ``v_{t+1} = v_t + dt/m (k_r (x_r - x_t) - F_t + d - c v_t)``.
The model is the plant's description only (chains, load form, step); the disturbance ``d`` is data
of each prediction (an argument of :meth:`PredictionModel.step`, a field of an MPC problem), so a
controller builds its model once.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dma_opt.errors import ParameterError, PatternError
from dma_opt.model.chain import ArrayLike, Chain
from dma_opt.model.loads import Load, LoadForm, as_chains


class PredictionModel:
    """Discrete-time model ``(x, v) -> (x+, v+)`` for one pattern per chain.

    Parameters
    ----------
    chains : Chain or sequence of Chain
        One chain per chain of the load (``load.n_chains``); a single Chain for a one-chain load.
    load : Load
        The load (any of :mod:`dma_opt.model.loads`); the model reads its ``form``.
    dt : float
        Step length in s, > 0.
    """

    def __init__(
        self,
        chains: Chain | Sequence[Chain],
        load: Load,
        dt: float,
    ) -> None:
        self.chains: tuple[Chain, ...] = as_chains(chains, load)
        if not np.isfinite(dt) or dt <= 0:
            raise ParameterError(f"dt must be > 0 (seconds) but is {dt!r}")
        self.load = load
        self.form: LoadForm = load.form
        self.dt = float(dt)

    def same_as(self, other: PredictionModel) -> bool:
        """True if ``other`` predicts the same: the same chains, load and step.

        Parameters
        ----------
        other : PredictionModel
            The model to compare with.
        """
        return other is self or (
            len(other.chains) == len(self.chains)
            and all(a is b or a == b or repr(a) == repr(b)
                    for a, b in zip(other.chains, self.chains, strict=True))
            and other.load == self.load and other.dt == self.dt
        )

    def _patterns(self, patterns: ArrayLike | Sequence[ArrayLike]) -> list[ArrayLike]:
        if len(self.chains) == 1:
            if isinstance(patterns, tuple) and len(patterns) == 1:
                return [patterns[0]]  # one pattern per chain, given as a 1-tuple
            return [patterns]  # type: ignore[list-item]
        if len(patterns) != len(self.chains):  # type: ignore[arg-type]
            raise PatternError(
                f"patterns must give one pattern per chain ({len(self.chains)}) "
                f"but gives {len(patterns)}"  # type: ignore[arg-type]
            )
        return list(patterns)  # type: ignore[arg-type]

    def net_force(
        self, x: ArrayLike, v: ArrayLike, patterns: ArrayLike | Sequence[ArrayLike],
        disturbance: float = 0.0,
    ) -> np.ndarray | float:
        """Total force on the mass at ``(x, v)`` with the given pattern(s) and disturbance (N)."""
        x = np.asarray(x, dtype=float)
        form = self.form
        total = form.spring_force(x) + disturbance - form.damping * np.asarray(v)
        for chain, sign, length, p in zip(
            self.chains, form.sigma, form.chain_lengths(x), self._patterns(patterns),
            strict=True,
        ):
            total = total + sign * chain.force(np.maximum(length, 0.0), p)
        return total

    def step(
        self, x: ArrayLike, v: ArrayLike, patterns: ArrayLike | Sequence[ArrayLike],
        disturbance: float = 0.0,
    ) -> tuple[np.ndarray | float, np.ndarray | float]:
        """One step of the canonical model under disturbance ``d`` (N); ``(x_next, v_next)``."""
        a = self.net_force(x, v, patterns, disturbance) / self.form.mass
        v1 = np.asarray(v, dtype=float) + self.dt * a
        x1 = np.asarray(x, dtype=float) + self.dt * v1
        if np.ndim(x1) == 0:
            return float(x1), float(v1)
        return x1, v1

    def rollout(
        self, x0: float, v0: float, plan: Sequence[ArrayLike] | Sequence[Sequence[ArrayLike]],
        disturbance: float = 0.0,
    ) -> np.ndarray:
        """States ``(x_t, v_t)`` for t = 0..T under a plan of T patterns (per chain) and a
        constant disturbance (N); shape (T+1, 2)."""
        out = np.empty((len(plan) + 1, 2))
        out[0] = (x0, v0)
        x, v = float(x0), float(v0)
        for t, p in enumerate(plan):
            x, v = self.step(x, v, p, disturbance)  # type: ignore[assignment]
            out[t + 1] = (x, v)
        return out
