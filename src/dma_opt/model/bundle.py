r"""Chains in parallel (the paper's "bundles of chains") sharing one length.

Every chain of a bundle spans the same length ``L``; the bundle force is the sum of the chain
forces, ``F(L) = sum_c F_c(L; p_c)``, and its stiffness the sum of the chain stiffnesses.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dma_opt.errors import ParameterError, PatternError
from dma_opt.model.chain import ArrayLike, Chain, ChainTable


class Bundle:
    """Chains in parallel, each with its own pattern, all at the bundle's length.

    Parameters
    ----------
    chains : sequence of Chain
        The chains in parallel (at least one).
    """

    def __init__(self, chains: Sequence[Chain]):
        self.chains: tuple[Chain, ...] = tuple(chains)
        if not self.chains:
            raise ParameterError("chains must hold at least one Chain")
        for i, c in enumerate(self.chains):
            if not isinstance(c, Chain):
                raise ParameterError(f"chains[{i}] must be a Chain but is {type(c).__name__}")

    @property
    def n_chains(self) -> int:
        """Number of chains in parallel."""
        return len(self.chains)

    def tables(self, patterns: Sequence[ArrayLike]) -> list[ChainTable]:
        """One table per chain for a sequence of per-chain patterns."""
        if len(patterns) != self.n_chains:
            raise PatternError(
                f"patterns must give one pattern per chain ({self.n_chains}) "
                f"but gives {len(patterns)}"
            )
        out = []
        for c, (chain, p) in enumerate(zip(self.chains, patterns, strict=True)):
            try:
                out.append(chain.table(p))
            except PatternError as exc:
                raise PatternError(f"patterns[{c}]: {exc}") from None
        return out

    @staticmethod
    def _first(v: np.ndarray) -> np.ndarray | float:
        v = v[0]
        return float(v) if np.ndim(v) == 0 else v

    def force(self, length: ArrayLike, patterns: Sequence[ArrayLike]) -> np.ndarray | float:
        """Bundle force: the sum of the chain forces at the common length."""
        return self._first(sum(t.force(length) for t in self.tables(patterns)))

    def stiffness(self, length: ArrayLike, patterns: Sequence[ArrayLike]) -> np.ndarray | float:
        """Bundle stiffness: the sum of the chain stiffnesses."""
        return self._first(sum(t.stiffness(length) for t in self.tables(patterns)))

    def chain_forces(self, length: ArrayLike, patterns: Sequence[ArrayLike]) -> list[np.ndarray]:
        """Force carried by each chain."""
        return [t.force(length)[0] for t in self.tables(patterns)]

    def unit_lengths(self, length: ArrayLike, patterns: Sequence[ArrayLike]) -> list[np.ndarray]:
        """Unit lengths of each chain (a list, one array per chain)."""
        return [t.unit_lengths(length)[0] for t in self.tables(patterns)]

    def unit_classes(self, length: ArrayLike, patterns: Sequence[ArrayLike]) -> list[np.ndarray]:
        """Unit classes of each chain (a list, one array per chain)."""
        return [t.unit_classes(length)[0] for t in self.tables(patterns)]

    def lobe_forces(self, length: ArrayLike, patterns: Sequence[ArrayLike]) -> list[np.ndarray]:
        """Lobe forces of each chain (a list, one array per chain)."""
        return [t.lobe_forces(length)[0] for t in self.tables(patterns)]

    def slack_length(self, patterns: Sequence[ArrayLike]) -> float:
        """Longest length at which no chain carries force (the shortest chain slack length)."""
        return float(min(t.slack_length[0] for t in self.tables(patterns)))

    def critical_lengths(self, patterns: Sequence[ArrayLike]) -> np.ndarray:
        """Sorted critical lengths of all chains (each chain's Class II to III points)."""
        vals = [t.critical_lengths()[0] for t in self.tables(patterns)]
        allv = np.concatenate(vals)
        return np.sort(allv[~np.isnan(allv)])

    def ultimate_length(self, patterns: Sequence[ArrayLike]) -> float:
        """Shortest ultimate length over the chains (the first pull-out)."""
        return float(min(t.ultimate_length()[0] for t in self.tables(patterns)))
