"""The set of patterns a chain can realise, and the toggle cost between them."""

from __future__ import annotations

import numpy as np

from dma_opt.model.chain import Chain
from dma_opt.model.patterns import enumerate_patterns


def chain_patterns(chain: Chain, max_level: int | None = None) -> np.ndarray:
    """Every pattern (counts) the chain can realise, one canonical row per distinct force law.

    Identical units (no failures): the ``C(N+P, P)`` multisets in non-increasing order.  Otherwise
    every ordered pattern within each unit's healthy motor units.  ``max_level`` caps the total.
    """
    if chain.identical:
        pats = enumerate_patterns(chain.units[0].n_healthy, chain.n_units)
    else:
        pats = enumerate_patterns(list(chain.n_healthy))
    if max_level is not None:
        pats = pats[pats.sum(axis=1) <= max_level]
    return pats


def toggle_matrix(chain: Chain, patterns: np.ndarray) -> np.ndarray:
    """Least solenoid toggles between every pair of patterns, shape (n, n).

    Identical units commute, so sorted counts are compared; otherwise counts in place.
    """
    p = np.asarray(patterns)
    if chain.identical:
        p = np.sort(p, axis=1)
    return np.abs(p[:, None, :] - p[None, :, :]).sum(axis=-1)
