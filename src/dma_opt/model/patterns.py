r"""Activation patterns: enumeration, levels and toggle counts (``docs/actuator.md`` and ``docs/mpc.md``).

For ``P`` identical units with ``N`` motor units each, the force law depends only on the multiset
of counts, so the distinct patterns number ``C(N + P, P)`` (210 for N=6, P=4).  There are
``N P + 1`` activation levels, ``(N + 1)^P`` ordered patterns and ``2^(N P)`` solenoid states.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from math import comb, prod

import numpy as np

from dma_opt.errors import ParameterError, PatternError

MAX_COUNT = 1000
"""Largest count a parsed pattern may hold (a unit has at most 1000 motor units)."""


def _positive_int(name: str, value: int, minimum: int = 1, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ParameterError(f"{name} must be an integer >= {minimum} but is {value!r}")
    if maximum is not None and value > maximum:
        raise ParameterError(f"{name} = {value} is beyond any actuator (at most {maximum})")
    return int(value)


def _check_count(n_rows: int, n_units: int, what: str) -> None:
    """Refuse an enumeration beyond the budget before building it (:mod:`dma_opt.budget`)."""
    from dma_opt.budget import current, format_bytes
    from dma_opt.errors import BudgetError

    b = current()
    need = 8.0 * n_rows * max(n_units, 1) * 3  # rows, the sort keys and the sorted copy
    if n_rows > b.max_patterns or need > b.memory_bytes:
        raise BudgetError(
            f"enumerate_patterns: {what} = {n_rows} patterns (about {format_bytes(need)}) is "
            f"over the budget of {b.max_patterns} patterns / "
            f"{b.memory_gib:g} GiB; raise [budget] max_patterns (Python: "
            "dma_opt.budget.use(Budget(max_patterns=...)))", key="max_patterns")


def n_distinct_patterns(n_motor_units: int, n_units: int) -> int:
    """``C(N + P, P)``: distinct patterns of identical units."""
    return comb(n_motor_units + n_units, n_units)


def enumerate_patterns(
    n_motor_units: int | Sequence[int],
    n_units: int | None = None,
    *,
    ordered: bool = False,
    level: int | None = None,
) -> np.ndarray:
    """All activation patterns as a lexicographically sorted integer array.

    Parameters
    ----------
    n_motor_units : int or sequence of int
        Motor units per unit ``N`` (identical units), or the activatable count of each unit
        (heterogeneous units; implies ``ordered=True``).
    n_units : int
        Number of units ``P`` (required with a single ``n_motor_units``).
    ordered : bool
        False (identical units): one pattern per multiset of counts, written in non-increasing order,
        ``C(N+P, P)`` rows.  True: every ordered pattern, ``prod_i (N_i + 1)`` rows.
    level : int, optional
        Keep only patterns with this activation level (total active motor units).

    Returns
    -------
    ndarray of int, shape (n_patterns, P)
    """
    if isinstance(n_motor_units, (list, tuple, np.ndarray)):
        if np.ndim(n_motor_units) != 1 or len(n_motor_units) == 0:
            raise ParameterError(f"n_motor_units must be an integer or a non-empty list of "
                                 f"integers but is {n_motor_units!r}")
        sizes = []
        for i, v in enumerate(n_motor_units):
            if isinstance(v, (float, np.floating)) and float(v).is_integer():
                v = int(v)
            sizes.append(_positive_int(f"n_motor_units[{i}]", v, 0, MAX_COUNT))
        if n_units is not None and n_units != len(sizes):
            raise ParameterError(f"n_units = {n_units} but {len(sizes)} unit sizes were given")
        _check_count(prod(s + 1 for s in sizes), len(sizes), "prod(n_motor_units + 1)")
        pats = np.array(list(itertools.product(*[range(s + 1) for s in sizes])), dtype=np.int64)
    else:
        N = _positive_int("n_motor_units", n_motor_units, 0, MAX_COUNT)  # type: ignore[arg-type]
        if n_units is None:
            raise ParameterError("n_units is required with a single n_motor_units")
        P = _positive_int("n_units", n_units, 1, MAX_COUNT)
        _check_count((N + 1) ** P if ordered else comb(N + P, P), P,
                     f"({N} + 1)^{P}" if ordered else f"C({N} + {P}, {P})")
        if ordered:
            pats = np.array(list(itertools.product(range(N + 1), repeat=P)), dtype=np.int64)
        else:
            # the multisets as non-increasing tuples: combinations of (N, ..., 0) come in
            # decreasing lexicographic order, so reversed they are already sorted (no lexsort);
            # read straight into an array (no list of tuples)
            combos = itertools.combinations_with_replacement(range(N, -1, -1), P)
            n = comb(N + P, P)
            flat = np.fromiter(itertools.chain.from_iterable(combos), dtype=np.int64, count=n * P)
            pats = np.ascontiguousarray(flat.reshape(n, P)[::-1])
            if level is not None:
                pats = pats[pats.sum(axis=1) == _positive_int("level", level, 0)]
            return pats
    pats = pats.reshape(-1, pats.shape[-1] if pats.ndim == 2 else 0)
    if level is not None:
        lv = _positive_int("level", level, 0)
        pats = pats[pats.sum(axis=1) == lv]
    order = np.lexsort(pats.T[::-1])
    return pats[order]


def activation_level(pattern: np.ndarray | Sequence[int]) -> np.ndarray | int:
    """Total number of active motor units (sum over the last axis, or over a boolean mask)."""
    arr = np.asarray(pattern)
    if arr.dtype == bool:
        lv = arr.sum(axis=(-1, -2))
    else:
        lv = arr.sum(axis=-1)
    return int(lv) if np.ndim(lv) == 0 else lv


def canonical(pattern: np.ndarray | Sequence[int]) -> np.ndarray:
    """The pattern with its counts in non-increasing order (identical units commute)."""
    arr = np.asarray(pattern)
    return -np.sort(-arr, axis=-1)


def toggle_count(
    a: np.ndarray | Sequence[int],
    b: np.ndarray | Sequence[int],
    *,
    identical: bool = True,
) -> np.ndarray | int:
    """Least number of solenoid toggles that turn pattern ``a`` into pattern ``b``.

    For count patterns of identical units the units may be renumbered, and the least number of
    toggles over all orderings is the L1 distance of the sorted counts (``docs/mpc.md``).
    With ``identical=False`` counts are compared in place; boolean masks count differing solenoids.
    """
    x, y = np.asarray(a), np.asarray(b)
    if x.shape[-1] != y.shape[-1]:
        raise PatternError(
            f"patterns must have the same number of units but have {x.shape[-1]} and {y.shape[-1]}"
        )
    if x.dtype == bool or y.dtype == bool:
        if x.dtype != y.dtype or x.shape[-2:] != y.shape[-2:]:
            raise PatternError("boolean patterns must both be boolean masks of the same shape")
        t = (x ^ y).sum(axis=(-1, -2))
    else:
        if identical:
            x, y = np.sort(x, axis=-1), np.sort(y, axis=-1)
        t = np.abs(x - y).sum(axis=-1)
    return int(t) if np.ndim(t) == 0 else t


def parse_pattern(text: str, name: str = "pattern") -> np.ndarray:
    """Parse ``"4,0,1,3"`` (or ``"4 0 1 3"`` / ``"[4 0 1 3]"``) into an integer array."""
    cleaned = text.strip().strip("[]()").replace(",", " ").split()
    if not cleaned:
        raise PatternError(f"{name} must list counts such as 4,0,1,3 but is {text!r}")
    if "+" in text:  # the two chains of an antagonistic pair, where one chain is expected
        raise PatternError(
            f"{name} must be the counts of one chain, such as 4,0,1,3, but is {text!r} ('A+B' "
            "joins the patterns of an antagonistic pair's two chains; this takes one chain's)")
    try:
        vals = [int(v) for v in cleaned]
    except ValueError:
        raise PatternError(
            f"{name} must list integer counts such as 4,0,1,3 but is {text!r}"
        ) from None
    for i, v in enumerate(vals):
        if not 0 <= v <= MAX_COUNT:
            raise PatternError(
                f"{name}[{i}] = {v} is not a count of active motor units (0 to {MAX_COUNT})")
    return np.array(vals, dtype=np.int64)
