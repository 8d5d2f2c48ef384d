"""The set of patterns a chain can realise, and the toggle cost between them."""

from __future__ import annotations

from math import comb, prod

import numpy as np

from dma_opt.errors import ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.patterns import enumerate_patterns


def chain_patterns(chain: Chain, max_level: int | None = None) -> np.ndarray:
    """Every pattern (counts) the chain can realise, one canonical row per distinct force law.

    Identical units (no failures): the ``C(N+P, P)`` multisets in non-increasing order.  Otherwise
    every ordered pattern within each unit's healthy motor units.  ``max_level`` caps the total.
    """
    from dma_opt.budget import check_pattern_count

    if max_level is not None and (isinstance(max_level, bool) or not isinstance(
            max_level, (int, np.integer)) or max_level < 0):
        raise ParameterError(f"max_level must be an integer >= 0 or None but is {max_level!r}")
    P, N = chain.n_units, chain.max_motor_units
    if chain.identical:
        nh = chain.units[0].n_healthy
        n, detail = comb(nh + P, P), f"{nh} healthy motor units x {P} identical units: C({nh + P}, {P})"
    else:
        sizes = [int(v) for v in chain.n_healthy]
        n = prod(v + 1 for v in sizes)
        detail = f"units that differ: the product of (healthy motor units + 1) over {P} units"
    check_pattern_count(n, P, N, "chain", detail)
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
    from dma_opt.budget import current, format_bytes

    p = np.asarray(patterns)
    if p.ndim != 2 or p.dtype.kind not in "iu":
        raise ParameterError(f"patterns must be an integer array of shape (n, P) but has "
                             f"shape {p.shape} and dtype {p.dtype}")
    need = 8.0 * p.shape[0] ** 2 * (1 + p.shape[1])
    if need > current().memory_bytes:
        from dma_opt.errors import BudgetError

        raise BudgetError(
            f"toggle_matrix: {p.shape[0]} patterns need about {format_bytes(need)}, over the "
            f"budget of {current().memory_gib:g} GiB; raise [budget] memory_gib", key="memory_gib")
    if chain.identical:
        p = np.sort(p, axis=1)
    n = p.shape[0]
    out = np.empty((n, n), dtype=np.int64)
    # in blocks of rows: the (rows, n, P) difference stays small (2,401 ordered patterns of a
    # chain with failed units would otherwise take 2 x 184 MB at once)
    step = max(1, (1 << 22) // max(1, n * max(1, p.shape[1])))
    for i0 in range(0, n, step):
        out[i0:i0 + step] = np.abs(p[i0:i0 + step, None, :] - p[None, :, :]).sum(axis=-1)
    return out
