r"""Widest stiffness range at an operating length, and the fewest motor units, by exact enumeration.

At an operating length ``L`` the patterns an actuator can hold there are those whose force lies
in a window ``[F_lo, F_hi]`` and that do not pull out up to ``L + margin``.  Their stiffnesses are
the stiffness values available at ``L``; the design goal is the widest set,
``max K / min K``, spread as evenly as possible (the largest gap between neighbouring values of
``ln K`` as small as possible).

With identical units whose lobes share one stiffness ``k`` (rest lengths fixed), the law scales:
``L(F; c k) = L(F / c; k)``, so at a fixed length the force, the stiffness and every lobe's load
are proportional to ``k`` (``C`` parallel chains multiply force and stiffness by ``C``).  With
``phi_p, kappa_p, lambda_p`` the force, stiffness and largest active-lobe load of pattern ``p``
at ``k = 1`` (the chain law in closed form, vectorised over the patterns; it equals
:class:`dma_opt.model.Chain` to rounding, which the tests check), pattern ``p`` is available for
``k`` in

.. math:: F_{lo} \le C k \phi_p \le F_{hi}, \qquad k \lambda_p(L + \text{margin}) \le F_{hold},

and the stiffness ratio among the available patterns does not depend on ``k`` at all.  The
objective is therefore piecewise constant in ``k``, changing only at the finitely many
breakpoints ``F_lo / (C phi_p)``, ``F_hi / (C phi_p)``, ``F_hold / lambda_p``: evaluating one
``k`` inside every interval between consecutive breakpoints enumerates every possible value, which
is a complete (global) search, exact up to the breakpoints themselves; all intervals are scanned
at once (their available sets as one boolean matrix).  The integers are enumerated around it.
The chosen design is re-checked with the exact model at its own ``k``.

For the fewest motor units, architectures are visited in increasing ``C P N``; the first with a
stiffness ``k`` meeting the required ratio (and blocked force) is the answer, and every smaller
architecture was shown infeasible by the same enumeration.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from dma_opt.design.optimize import Architecture, Design
from dma_opt.design.spec import DesignSpec
from dma_opt.errors import InfeasibleError
from dma_opt.model.chain import Chain
from dma_opt.model.patterns import enumerate_patterns
from dma_opt.model.unit import UnitParams

BREAK_RTOL = 1e-9
"""Relative distance below which two stiffness breakpoints are one (rounding of equal values)."""


@dataclass(frozen=True)
class RangeEvaluation:
    """The patterns available at the operating length for one design (exact model).

    Attributes
    ----------
    patterns : ndarray, shape (n, P)
        Every distinct pattern of the architecture.
    force, stiffness : ndarray, shape (n,)
        Bundle force and stiffness of each at the operating length.
    ultimate : ndarray, shape (n,)
        Ultimate length of each.
    available : ndarray of bool, shape (n,)
        In the force window and no pull-out up to ``length + margin``.
    ratio : float
        ``max K / min K`` over the available patterns (0 when none).
    max_gap : float
        Largest gap between neighbouring distinct ``ln K`` values of the available patterns.
    n_levels : int
        Number of distinct stiffness values available.
    blocked_force : float
        Bundle blocked force.
    """

    patterns: np.ndarray
    force: np.ndarray
    stiffness: np.ndarray
    ultimate: np.ndarray
    available: np.ndarray
    ratio: float
    max_gap: float
    n_levels: int
    blocked_force: float


@dataclass(frozen=True)
class RangeResult:
    """The outcome of :func:`stiffness_range_design`.

    Attributes
    ----------
    spec : DesignSpec
        The problem.
    design : Design
        The chosen actuator.
    evaluation : RangeEvaluation
        Its exact evaluation at the operating length.
    k_interval : tuple of float
        The interval of lobe stiffness over which the same optimum holds (the design takes its
        geometric middle).
    candidates : list of dict
        One row per architecture: best ratio, or why it fails.
    objective : str
        ``"stiffness_range"`` or ``"motor_units"``.
    breakpoints : int
        Intervals enumerated over all architectures.
    solve_time_s : float
        Wall time.
    """

    spec: DesignSpec
    design: Design
    evaluation: RangeEvaluation
    k_interval: tuple[float, float]
    candidates: list[dict]
    objective: str
    breakpoints: int
    solve_time_s: float


def _chain(arch: Architecture, spec: DesignSpec, k: float) -> Chain:
    u = UnitParams(n_motor_units=arch.n_motor_units, stiffness=float(k), rest_active=spec.rest_active,
                   rest_inactive=spec.rest_active + spec.stroke, holding_force=spec.holding_force)
    return Chain(u, n_units=arch.n_units)


def _gap(K: np.ndarray) -> tuple[float, float, int]:
    """``(max K / min K, largest gap between neighbouring distinct ln K, number of distinct K)``."""
    if K.size == 0:
        return 0.0, np.inf, 0
    lk = np.unique(np.round(np.log(K), 12))
    gap = float(np.max(np.diff(lk))) if lk.size > 1 else np.inf
    return float(K.max() / K.min()), gap, int(lk.size)


def _table_at(tab, x: float) -> tuple[np.ndarray, np.ndarray]:
    """Force and stiffness (right derivative, 0 while slack) of every pattern of an exact table
    at one chain length, all patterns at once.

    The table's force law is piecewise linear with breakpoints ``(L_q, Phi_q)`` and slope
    ``S_q`` right of each (:class:`dma_opt.model.chain.ChainTable`; padded entries have
    ``L_q = inf``), so with ``q`` the last breakpoint at or below ``x`` the force is
    ``Phi_q + S_q (x - L_q)`` (0 left of the first): what ``ChainTable.force`` and
    ``ChainTable.stiffness`` compute pattern by pattern.
    """
    bl, bf, sl = tab.breaks_length, tab.breaks_force, tab.slopes
    q = (bl <= x).sum(axis=1) - 1  # (B,); -1 while slack (padded entries are inf)
    qq = np.maximum(q, 0)[:, None]
    f = np.take_along_axis(bf, qq, 1)[:, 0] + np.take_along_axis(sl, qq, 1)[:, 0] * (
        x - np.take_along_axis(bl, qq, 1)[:, 0])
    return np.where(q < 0, 0.0, f), np.where(q < 0, 0.0, np.take_along_axis(sl, qq, 1)[:, 0])


def _table_length_at(tab, force: np.ndarray) -> np.ndarray:
    """Chain length of every pattern at its own force ``force[b] >= 0`` (finite), all at once:
    the inverse of the table's piecewise-linear law, ``L_q + (F - Phi_q) / S_q`` with ``q`` the
    last valid breakpoint at or below ``F`` (what ``ChainTable.ultimate_length`` computes unit by
    unit)."""
    bl, bf, sl = tab.breaks_length, tab.breaks_force, tab.slopes
    valid = np.isfinite(bl)  # padded entries carry force 0 and must not count
    q = np.maximum(((bf <= force[:, None]) & valid).sum(axis=1) - 1, 0)[:, None]
    return (np.take_along_axis(bl, q, 1)[:, 0]
            + (force - np.take_along_axis(bf, q, 1)[:, 0]) / np.take_along_axis(sl, q, 1)[:, 0])


def evaluate_range(spec: DesignSpec, arch: Architecture, k: float) -> RangeEvaluation:
    """The available patterns and their stiffness range for lobe stiffness ``k`` (exact model).

    Every pattern's exact table is built by :class:`dma_opt.model.Chain` (one batched build) and
    evaluated at the operating length for all patterns at once (:func:`_table_at`); the ultimate
    length is the table's length at the ultimate force (:func:`_table_length_at`).  None of it
    uses the closed form the enumeration searches with, so this is an independent check of it.

    Parameters
    ----------
    spec : DesignSpec
        Holds the operating length, force window and margins.
    arch : Architecture
        The integers.
    k : float
        Lobe stiffness (N/m).
    """
    sr = spec.stiffness_range
    if sr is None:
        raise InfeasibleError(f"{spec.source}: no [stiffness_range] table")
    chain = _chain(arch, spec, k)
    pats = enumerate_patterns(arch.n_motor_units, arch.n_units)
    tab = chain.table(pats)
    C = arch.n_chains
    f, s = _table_at(tab, sr.length)
    F, K = C * f, C * s
    fu = tab.ultimate_force
    fin = np.isfinite(fu)
    ult = np.where(fin, _table_length_at(tab, np.where(fin, fu, 0.0)), np.inf)
    avail = (F >= sr.force_window[0] - 1e-12) & (F <= sr.force_window[1] + 1e-12) & (
        ult >= sr.length + sr.pullout_margin - 1e-12) & (K > 0)
    ratio, gap, n = _gap(K[avail])
    # blocked force: the all-on pattern (one of the rows) held at the all-off rest length
    lo_sum = arch.n_units * (spec.rest_active + spec.stroke)
    on = int(np.flatnonzero((pats == arch.n_motor_units).all(axis=1))[0])
    bf = C * float(_table_at(tab, lo_sum)[0][on])
    return RangeEvaluation(pats, F, K, ult, avail, ratio, gap, n, bf)


def _closed_form(pats: np.ndarray, N: int, la: float, t: float, lengths: np.ndarray,
                 hist: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    r"""Force and stiffness of every pattern of one chain of identical units with lobe stiffness 1.

    Unit ``i`` with ``M_i`` of ``N`` lobes active carries force ``F`` at length
    ``g_i(F) = l^o + F / N`` (``M_i = 0``), ``l^a + F / N`` (``M_i = N``) or
    ``min(l^a + F / M_i, l^o + (F - M_i t) / N)``; ``L(F) = sum_i g_i(F)`` is concave and
    piecewise linear with breakpoints at ``F = 0`` and at the critical forces ``M_i t``, so
    ``F(L)`` is found on the segment whose breakpoint lengths enclose ``L`` (slack, force 0,
    below the first).  Vectorised over patterns and lengths; tested against
    :class:`dma_opt.model.Chain`.

    A unit's law depends only on its count ``M``, so a pattern is its histogram ``c_M`` (units
    with ``M`` active) and ``L(F) = sum_M c_M g_M(F)``.  Every pattern's breakpoints lie in the
    one set ``F_q = q t``, ``q = 0 .. N - 1`` (0 and every possible critical force): a breakpoint
    of another pattern is a point on a straight piece of this one's law, so all patterns share
    it, and the breakpoint lengths and the compliances right of them are two small matrix
    products ``c @ g_M(F_q)`` and ``c @ (dg_M/dF)(F_q^+)``.

    Parameters
    ----------
    pats : ndarray of int, shape (B, P)
        Patterns.
    N : int
        Lobes per unit.
    la, t : float
        Active rest length and stroke (m).
    lengths : ndarray, shape (J,)
        Chain lengths (m).
    hist : ndarray, shape (B, N + 1), optional
        The patterns' histograms (:func:`_histograms`), when the caller has them.

    Returns
    -------
    tuple of ndarray, shape (B, J)
        Force (N) and stiffness (N/m, the right derivative, 0 while slack).
    """
    if hist is None:
        hist = _histograms(pats, N)
    fq, lb, comp = _shared_breakpoints(hist, N, la, t)
    x = np.asarray(lengths, dtype=float).ravel()
    # (B, J): the last breakpoint at or below each length (-1 while slack), one length at a time
    # (a count over the short axis per length is cheaper than one sum over a (B, N, J) array)
    seg = np.empty((hist.shape[0], x.size), dtype=np.intp)
    for j, xj in enumerate(x):
        seg[:, j] = np.count_nonzero(lb <= xj, axis=1) - 1
    q = np.maximum(seg, 0)
    rows = np.arange(hist.shape[0])[:, None]
    c = comp[rows, q]
    force = np.where(seg < 0, 0.0, fq[q] + (x[None, :] - lb[rows, q]) / c)
    stiff = np.where(seg < 0, 0.0, 1.0 / c)
    return force, stiff


def _histograms(pats: np.ndarray, N: int) -> np.ndarray:
    """``(B, N + 1)`` float: how many units of each pattern have ``M = 0 .. N`` lobes active."""
    p = np.asarray(pats, dtype=np.int64)
    B = p.shape[0]
    idx = (np.arange(B)[:, None] * (N + 1) + p).ravel()
    return np.bincount(idx, minlength=B * (N + 1)).reshape(B, N + 1).astype(float)


def _shared_breakpoints(hist: np.ndarray, N: int, la: float, t: float
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The breakpoints ``F_q = q t`` shared by every pattern (:func:`_closed_form`), the chain
    length at each, ``(B, N)``, and the chain compliance right of each, ``(B, N)``, for the
    histograms ``hist`` (B, N + 1) at lobe stiffness 1."""
    M = np.arange(N + 1.0)[:, None]  # (N+1, 1) unit states
    fq = t * np.arange(N, dtype=float)  # (N,)
    lo = la + t
    # g_M(F) = min(l^a + F / M, l^o + (F - M t) / N); the first line is absent when M = 0 and
    # both are l^a + F / N when M = N
    line2 = la + fq / np.where(M > 0, M, 1.0)
    g = np.minimum(np.where(M > 0, line2, np.inf), lo + (fq - M * t) / N)  # (N+1, N)
    # compliance right of F_q: 1 / M while a partial unit is in Class II (F < M t), else 1 / N
    cu = np.where((M > 0) & (M < N) & (fq < M * t), 1.0 / np.where(M > 0, M, 1.0), 1.0 / N)
    return fq, hist @ g, hist @ cu


def _unit_profile(spec: DesignSpec, P: int, N: int):
    """Force, stiffness and largest active-lobe load of every pattern of one chain at k = 1 N/m.

    Closed form (:func:`_closed_form`); the lobe load of an active unit at chain force ``F`` is
    ``g_i(F) - l^a`` (lobe stiffness 1): ``F / N`` when fully active, ``min(F / M_i,
    t + (F - M_i t) / N)`` when partially active.  One chain: ``C`` chains in parallel multiply
    the force and the stiffness by ``C`` and leave the lobe loads unchanged, so one profile serves
    every ``C``.
    """
    sr = spec.stiffness_range
    pats = enumerate_patterns(N, P)
    t = spec.stroke
    lp = sr.length + sr.pullout_margin
    hist = _histograms(pats, N)
    f, s = _closed_form(pats, N, spec.rest_active, t, np.array([sr.length, lp]), hist=hist)
    fp = f[:, 1:2]  # (B, 1) chain force at length + margin
    # the load is the same for every unit of one count M > 0 and falls as M grows (both lines
    # do), so the largest is that of the smallest count present: per count, then the largest
    # over the counts the pattern holds
    M = np.arange(1.0, N + 1.0)  # (N,)
    load = np.minimum(fp / M, t + (fp - M * t) / N)  # (B, N); M = N gives F / N
    lam = np.where(hist[:, 1:] > 0, load, 0.0).max(axis=1)
    return pats, f[:, 0], s[:, 0], lam


@dataclass(frozen=True)
class _Profile:
    """The taut patterns of one ``(P, N)`` at ``k = 1`` and one chain, sorted by stiffness."""

    phi: np.ndarray  # force at the operating length
    kap: np.ndarray  # stiffness there, increasing
    lam: np.ndarray  # largest active-lobe load at length + margin
    lk: np.ndarray  # ln kap
    bound: tuple[float, float]  # (largest possible ratio, smallest possible ln-gap at that ratio)


def _profile(spec: DesignSpec, P: int, N: int) -> _Profile:
    r"""The sorted profile of :func:`_unit_profile` and the bound every design of ``(P, N)``
    obeys, whatever ``C`` and ``k``.

    The counted patterns are a subset of the taut ones (``kappa_p > 0``; tautness at a fixed
    length does not depend on ``k``), so the ratio is at most ``R_max = max kappa / min kappa``
    over the taut patterns; a set that reaches ``R_max`` holds both extreme patterns, and
    removing values between them can only widen gaps, so its largest ln-gap is at least that of
    all the taut patterns, ``G_min``.
    """
    _, phi, kap, lam = _unit_profile(spec, P, N)
    pos = kap > 0
    order = np.argsort(kap[pos], kind="stable")
    kp = kap[pos][order]
    lk = np.log(kp)
    if kp.size == 0:
        bound = (0.0, np.inf)
    else:
        d = np.diff(lk)
        g = float(d.max()) if d.size and d.max() > 1e-12 else np.inf
        bound = (float(kp[-1] / kp[0]), g)
    return _Profile(phi[pos][order], kp, lam[pos][order], lk, bound)


def _score(ratio: float, gap: float) -> tuple[float, float]:
    """Ranking key of a (ratio, largest ln-gap) pair: the ratio first (larger is better), then the
    gap (smaller is better), both rounded to 9 decimals so that values equal to rounding tie."""
    return (-round(ratio, 9), round(gap, 9))


def _row_gaps(av: np.ndarray, lk: np.ndarray) -> np.ndarray:
    """Largest step between neighbouring available values of each row of ``av``.

    Parameters
    ----------
    av : ndarray of bool, shape (I, n)
        Available patterns per row; every row has at least one.
    lk : ndarray, shape (n,)
        Non-decreasing values (``ln kappa``) of the columns.

    Returns
    -------
    ndarray, shape (I,)
        Per row, the largest ``lk[j] - lk[i]`` over consecutive available columns ``i < j``;
        equal values (a step below 1e-12) are one level, and a row of a single level has an
        infinite gap.

    Notes
    -----
    The available cells in row-major order are each row's values in increasing order, so the
    steps between consecutive cells, with each row's first cell given none, are the steps within
    the rows; one reduction over each row's run of cells takes their largest (no per-cell
    scatter).
    """
    n = av.shape[1]
    flat = np.flatnonzero(av)
    v = lk[flat - (flat // n) * n]
    step = np.empty(v.size)
    step[:1] = 0.0
    np.subtract(v[1:], v[:-1], out=step[1:])
    cnt = np.count_nonzero(av, axis=1)
    if cnt.min(initial=1) < 1:
        raise ValueError(f"av must have an available column in every row but row "
                         f"{int(np.argmin(cnt))} has none")
    starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    step[starts] = 0.0  # a row's first cell follows the previous row's last: no step
    gmax = np.maximum.reduceat(step, starts) if starts.size else np.zeros(0)
    return np.where(gmax > 1e-12, gmax, np.inf)


def _best_k(spec: DesignSpec, arch: Architecture, prof: _Profile | None = None
            ) -> tuple[tuple | None, int]:
    """Best (score, k interval) over the lobe stiffness box, by enumerating the breakpoints.

    Every interval between consecutive breakpoints is scanned at once: its set of available
    patterns is fixed, the ratio ``max K / min K`` and the ln-gaps do not depend on ``k`` (they
    are ratios of the ``kappa_p``), and the best interval is the lexicographic minimum of
    ``(-ratio, largest ln-gap)`` (both rounded to 9 decimals), the widest interval among ties.
    Breakpoints closer than :data:`BREAK_RTOL` (relative) are one: equal values that rounded
    apart, between which no stiffness has the set of patterns a point there would see.

    Parameters
    ----------
    spec : DesignSpec
        The problem.
    arch : Architecture
        The integers.
    prof : _Profile, optional
        The profile of ``(arch.n_units, arch.n_motor_units)`` (computed when not given).

    Returns
    -------
    tuple
        ``((score, (k_lo, k_hi)) or None, number of intervals)``; ``score`` holds the unrounded
        ``(-ratio, gap)``.
    """
    sr = spec.stiffness_range
    if prof is None:
        prof = _profile(spec, arch.n_units, arch.n_motor_units)
    C, N = arch.n_chains, arch.n_motor_units
    phi, kp, lam, lk = C * prof.phi, prof.kap, prof.lam, prof.lk  # ratios of kp need no C
    k_lo, k_hi = spec.stiffness_bounds
    f_lo, f_hi = sr.force_window
    with np.errstate(divide="ignore"):
        arr = np.concatenate([f_lo / phi, f_hi / phi, spec.holding_force / lam])
    ends = [k_lo, k_hi]
    c = spec.constraints
    bf_unit = C * N * spec.stroke  # blocked force of the bundle per unit of k (identical units)
    if c.blocked_force_min is not None:
        ends.append(min(max(c.blocked_force_min / bf_unit, k_lo), k_hi))
    if c.blocked_force_max is not None:
        ends.append(min(max(c.blocked_force_max / bf_unit, k_lo), k_hi))
    bps = np.unique(np.concatenate([ends, arr[np.isfinite(arr) & (arr > k_lo) & (arr < k_hi)]]))
    # breakpoints equal in exact arithmetic (one pattern entering the window where another
    # leaves it) round to values a few ulp apart; the "interval" between them holds a set of
    # patterns that exists at no stiffness (or at one point only), so a run of breakpoints each
    # closer than BREAK_RTOL to the one before is one breakpoint, and the intervals lie between
    # the last of one run and the first of the next
    far = np.diff(bps) > BREAK_RTOL * bps[1:]
    a, b = bps[:-1][far], bps[1:][far]
    n_int = a.size
    n = kp.size
    if n == 0:  # no pattern is taut at the operating length
        return None, n_int
    k = np.sqrt(a * b)  # (I,) one stiffness inside each interval
    ok = np.ones(k.size, dtype=bool)
    if c.blocked_force_min is not None:
        ok &= bf_unit * k >= c.blocked_force_min
    if c.blocked_force_max is not None:
        ok &= bf_unit * k <= c.blocked_force_max
    # pattern p counts for k in [f_lo / phi_p, min(f_hi / phi_p, F_hold / lam_p)]
    with np.errstate(divide="ignore"):
        k_from = f_lo / phi
        k_to = np.minimum(f_hi / phi, spec.holding_force / lam)
    kk = k[ok][:, None]
    avail = (kk >= k_from) & (kk <= k_to)  # (I_ok, n), patterns in increasing stiffness
    rows = np.flatnonzero(ok)
    any_av = avail.any(axis=1)
    if not any_av.any():
        return None, n_int
    avail, rows = avail[any_av], rows[any_av]
    first = np.argmax(avail, axis=1)
    last = n - 1 - np.argmax(avail[:, ::-1], axis=1)
    ratio = kp[last] / kp[first]
    keep = np.ones(rows.size, dtype=bool)
    if sr.min_ratio is not None:
        keep &= ratio >= sr.min_ratio
    if not keep.any():
        return None, n_int
    # the ratio ranks first: only the intervals of the best (rounded) ratio need their gaps
    rr = np.round(ratio, 9)
    keep &= rr == rr[keep].max()
    av, cand = avail[keep], rows[keep]
    gap = _row_gaps(av, lk)
    width = np.log(b[cand] / a[cand])
    # ratios and gaps equal to rounding (the same pattern ratios met in several intervals) tie,
    # and the widest interval wins (the most margin in k)
    jj = np.lexsort((-width, np.round(gap, 9)))[0]
    j = cand[jj]
    r_j = float(kp[last[keep][jj]] / kp[first[keep][jj]])
    return ((-r_j, float(gap[jj])), (float(a[j]), float(b[j]))), n_int


def stiffness_range_design(spec: DesignSpec, prune: bool = True) -> RangeResult:
    """Widest (then most evenly spread) stiffness set at the operating length, or the fewest motor
    units that reach ``min_ratio``; exact enumeration (see the module docstring).

    The integer choices are visited best bound first (:func:`_profile`: no design of ``(P, N)``
    has a ratio above ``R_max``, nor at ``R_max`` a largest ln-gap below ``G_min``); a choice
    whose bound ``(-R_max, G_min, C P N)`` cannot beat the best design found so far (ranked
    ``(-ratio, gap, C P N)``, ratio and gap rounded to 9 decimals) is not enumerated, which keeps
    the search complete.  For the fewest motor units, a choice whose ``R_max`` is below
    ``min_ratio`` is infeasible without enumeration.

    Parameters
    ----------
    spec : DesignSpec
        A spec with a ``[stiffness_range]`` table and ``stiffness = "shared"``.
    prune : bool
        Skip the integer choices the bound rules out (default).  ``False`` enumerates every
        choice: the same design, slower (the tests compare the two).

    Raises
    ------
    InfeasibleError
        No architecture and stiffness gives an available pattern (or the required ratio).
    """
    t0 = time.perf_counter()
    sr = spec.stiffness_range
    if sr is None:
        raise InfeasibleError(f"{spec.source}: no [stiffness_range] table")
    budget = spec.constraints.motor_unit_budget
    archs = [Architecture(P, C, N) for P, C, N in itertools.product(spec.n_units, spec.n_chains, spec.n_motor_units)]
    archs = [a for a in archs if budget is None or a.motor_units <= budget]
    if not archs:
        raise InfeasibleError(f"{spec.source}: every integer choice exceeds motor_unit_budget = {budget}")
    fewest = spec.minimize == "motor_units"
    profiles: dict[tuple[int, int], _Profile] = {}

    def prof(a: Architecture) -> _Profile:
        key = (a.n_units, a.n_motor_units)
        if key not in profiles:  # one profile serves every C (see _unit_profile)
            profiles[key] = _profile(spec, *key)
        return profiles[key]

    def bound(a: Architecture) -> tuple:
        r, g = prof(a).bound
        return (a.motor_units,) if fewest else _score(r, g) + (a.motor_units,)

    order = sorted(archs, key=lambda a: (a.motor_units, a.n_chains, a.n_units) if fewest
                   else bound(a) + (a.n_chains, a.n_units))
    rows: dict[Architecture, dict] = {}
    total = 0
    best = None
    for a in order:
        r_max, g_min = prof(a).bound
        if fewest and best is not None and a.motor_units > best[2].motor_units:
            rows[a] = {"architecture": a, "status": "not needed", "ratio": None}
            continue
        if prune and fewest and sr.min_ratio is not None and round(r_max, 9) < round(sr.min_ratio, 9):
            rows[a] = {"architecture": a, "status": f"infeasible (bound: ratio <= {r_max:.6g})", "ratio": None}
            continue
        if prune and not fewest and best is not None and bound(a) >= best[0]:
            rows[a] = {"architecture": a, "status": "ruled out by its bound", "ratio": None,
                       "bound": (r_max, g_min)}
            continue
        b, nb = _best_k(spec, a, prof(a))
        total += nb
        if b is None:
            rows[a] = {"architecture": a, "status": "infeasible", "ratio": None}
            continue
        rows[a] = {"architecture": a, "status": "feasible", "ratio": -b[0][0], "max_gap": b[0][1],
                   "k_interval": b[1]}
        key = (a.motor_units,) + _score(-b[0][0], b[0][1]) if fewest else _score(-b[0][0], b[0][1]) + (a.motor_units,)
        if best is None or key < best[0]:
            best = (key, b, a)
    cands = [rows[a] for a in archs]  # in the spec's order
    if best is None:
        need = f" a ratio of at least {sr.min_ratio}" if sr.min_ratio is not None else " an available pattern"
        raise InfeasibleError(
            f"{spec.source}: infeasible spec: no architecture and lobe stiffness in "
            f"[{spec.stiffness_bounds[0]}, {spec.stiffness_bounds[1]}] N/m gives{need} with force in "
            f"[{sr.force_window[0]}, {sr.force_window[1]}] N at {sr.length} m without pull-out"
            + (" and the blocked-force bounds" if spec.constraints.blocked_force_min or spec.constraints.blocked_force_max else ""))
    _, (_, (a_k, b_k)), arch = best
    k = float(np.sqrt(a_k * b_k))
    N, P = arch.n_motor_units, arch.n_units
    design = Design(arch, np.full((P, N), k), np.full(P, spec.rest_active), np.full(P, spec.stroke),
                    spec.holding_force)
    ev = evaluate_range(spec, arch, k)
    return RangeResult(spec, design, ev, (a_k, b_k), cands, "motor_units" if fewest else "stiffness_range",
                       total, time.perf_counter() - t0)
