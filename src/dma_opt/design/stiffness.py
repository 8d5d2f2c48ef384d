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
    lo_sum = arch.n_units * (spec.rest_active + spec.stroke)
    bf = C * float(chain.force(lo_sum, [arch.n_motor_units] * arch.n_units))
    return RangeEvaluation(pats, F, K, ult, avail, ratio, gap, n, bf)


def _closed_form(pats: np.ndarray, N: int, la: float, t: float, lengths: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    r"""Force and stiffness of every pattern of one chain of identical units with lobe stiffness 1.

    Unit ``i`` with ``M_i`` of ``N`` lobes active carries force ``F`` at length
    ``g_i(F) = l^o + F / N`` (``M_i = 0``), ``l^a + F / N`` (``M_i = N``) or
    ``min(l^a + F / M_i, l^o + (F - M_i t) / N)``; ``L(F) = sum_i g_i(F)`` is concave and
    piecewise linear with breakpoints at ``F = 0`` and at the critical forces ``M_i t``, so
    ``F(L)`` is found on the segment whose breakpoint lengths enclose ``L`` (slack, force 0,
    below the first).  Vectorised over patterns and lengths; tested against
    :class:`dma_opt.model.Chain`.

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

    Returns
    -------
    tuple of ndarray, shape (B, J)
        Force (N) and stiffness (N/m, the right derivative, 0 while slack).
    """
    M = np.asarray(pats, dtype=float)
    B = M.shape[0]
    lo = la + t
    part = (M > 0) & (M < N)
    fb = np.concatenate([np.zeros((B, 1)), np.sort(np.where(part, M * t, np.inf), axis=1)], axis=1)
    fin = np.isfinite(fb)
    f3 = np.where(fin, fb, 0.0)[:, :, None]  # (B, Q, 1)
    M3, part3 = M[:, None, :], part[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        line2 = la + f3 / M3
    line3 = lo + (f3 - M3 * t) / N
    g = np.where(M3 == 0, lo + f3 / N, np.where(M3 >= N, la + f3 / N, np.minimum(line2, line3)))
    lb = np.where(fin, g.sum(axis=2), np.inf)  # (B, Q) breakpoint lengths
    # compliance right of each breakpoint: Class II (1 / M_i) while F < M_i t, else 1 / N
    with np.errstate(divide="ignore"):
        comp = np.where(part3 & (f3 < M3 * t), 1.0 / M3, 1.0 / N).sum(axis=2)
    slope = 1.0 / comp  # (B, Q)
    x = np.asarray(lengths, dtype=float)
    seg = (lb[:, :, None] <= x[None, None, :]).sum(axis=1) - 1  # (B, J); -1 while slack
    q = np.maximum(seg, 0)
    rows = np.arange(B)[:, None]
    force = np.where(seg < 0, 0.0, fb[rows, q] + slope[rows, q] * (x[None, :] - lb[rows, q]))
    stiff = np.where(seg < 0, 0.0, slope[rows, q])
    return force, stiff


def _unit_profile(spec: DesignSpec, arch: Architecture):
    """Force, stiffness and largest active-lobe load of every pattern at k = 1 N/m.

    Closed form (:func:`_closed_form`); the lobe load of an active unit at chain force ``F`` is
    ``g_i(F) - l^a`` (lobe stiffness 1): ``F / N`` when fully active, ``min(F / M_i,
    t + (F - M_i t) / N)`` when partially active.
    """
    sr = spec.stiffness_range
    pats = enumerate_patterns(arch.n_motor_units, arch.n_units)
    N, t = arch.n_motor_units, spec.stroke
    lp = sr.length + sr.pullout_margin
    f, s = _closed_form(pats, N, spec.rest_active, t, np.array([sr.length, lp]))
    phi = arch.n_chains * f[:, 0]
    kap = arch.n_chains * s[:, 0]
    fp = f[:, 1:2]  # (B, 1) chain force at length + margin
    M = pats.astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        load = np.where(M >= N, fp / N, np.minimum(fp / M, t + (fp - M * t) / N))
    lam = np.where(M > 0, load, 0.0).max(axis=1)
    return pats, phi, kap, lam


def _score(ratio: float, gap: float) -> tuple[float, float]:
    return (-ratio, gap)


def _best_k(spec: DesignSpec, arch: Architecture) -> tuple[tuple | None, int]:
    """Best (score, k interval) over the lobe stiffness box, by enumerating the breakpoints.

    Every interval between consecutive breakpoints is scanned at once: its set of available
    patterns is fixed, the ratio ``max K / min K`` and the ln-gaps do not depend on ``k`` (they
    are ratios of the ``kappa_p``), and the best interval is the lexicographic minimum of
    ``(-ratio, largest ln-gap)`` (both rounded to 9 decimals), the widest interval among ties.
    """
    sr = spec.stiffness_range
    _, phi, kap, lam = _unit_profile(spec, arch)
    k_lo, k_hi = spec.stiffness_bounds
    with np.errstate(divide="ignore"):
        arr = np.concatenate([sr.force_window[0] / phi, sr.force_window[1] / phi,
                              spec.holding_force / lam])
    bps = [k_lo, k_hi, *arr[np.isfinite(arr) & (arr > k_lo) & (arr < k_hi)].tolist()]
    c = spec.constraints
    N, C = arch.n_motor_units, arch.n_chains
    bf_unit = C * N * spec.stroke  # blocked force of the bundle per unit of k (identical units)
    if c.blocked_force_min is not None:
        bps.append(min(max(c.blocked_force_min / bf_unit, k_lo), k_hi))
    if c.blocked_force_max is not None:
        bps.append(min(max(c.blocked_force_max / bf_unit, k_lo), k_hi))
    bps = np.unique(bps)
    n_int = len(bps) - 1
    a, b = bps[:-1], bps[1:]
    k = np.sqrt(a * b)  # (I,) one stiffness inside each interval
    ok = np.ones(k.size, dtype=bool)
    if c.blocked_force_min is not None:
        ok &= bf_unit * k >= c.blocked_force_min
    if c.blocked_force_max is not None:
        ok &= bf_unit * k <= c.blocked_force_max
    pos = kap > 0
    order = np.argsort(kap[pos])
    kp = kap[pos][order]
    lk = np.log(kp)  # sorted ln kappa of the patterns with a stiffness
    kk = k[:, None]
    avail = ((phi[pos][order] * kk >= sr.force_window[0]) & (phi[pos][order] * kk <= sr.force_window[1])
             & (lam[pos][order] * kk <= spec.holding_force))  # (I, n)
    n = kp.size
    if n == 0:  # no pattern is taut at the operating length
        return None, n_int
    any_av = avail.any(axis=1)
    first = np.argmax(avail, axis=1)
    last = n - 1 - np.argmax(avail[:, ::-1], axis=1)
    ratio = np.where(any_av, kp[last] / kp[first], 0.0)
    ok &= any_av
    if sr.min_ratio is not None:
        ok &= ratio >= sr.min_ratio
    if not ok.any():
        return None, n_int
    cand = np.flatnonzero(ok)
    # the ratio ranks first: only the intervals of the best (rounded) ratio need their gaps
    rr = np.round(ratio[cand], 9)
    cand = cand[rr == rr.max()]
    av = avail[cand]
    # largest ln-gap between neighbouring distinct available values: the step from each available
    # pattern back to the previous available one (equal values, a step below 1e-12, are one level)
    idx = np.where(av, np.arange(n)[None, :], -1)
    prev = np.concatenate([np.full((cand.size, 1), -1), np.maximum.accumulate(idx, axis=1)[:, :-1]], axis=1)
    step = np.where(av & (prev >= 0), lk[None, :] - lk[np.maximum(prev, 0)], 0.0)
    distinct = step > 1e-12
    levels = 1 + distinct.sum(axis=1)
    gap = np.where(levels > 1, np.where(distinct, step, 0.0).max(axis=1, initial=0.0), np.inf)
    width = np.log(b[cand] / a[cand])
    # ratios and gaps equal to rounding (the same pattern ratios met in several intervals) tie,
    # and the widest interval wins (the most margin in k)
    jj = np.lexsort((-width, np.round(gap, 9)))[0]
    j = cand[jj]
    return (_score(float(ratio[j]), float(gap[jj])), (float(a[j]), float(b[j]))), n_int


def stiffness_range_design(spec: DesignSpec) -> RangeResult:
    """Widest (then most evenly spread) stiffness set at the operating length, or the fewest motor
    units that reach ``min_ratio``; exact enumeration (see the module docstring).

    Parameters
    ----------
    spec : DesignSpec
        A spec with a ``[stiffness_range]`` table and ``stiffness = "shared"``.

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
    if fewest:
        archs.sort(key=lambda a: (a.motor_units, a.n_chains, a.n_units))
    cands, total = [], 0
    best = None
    for a in archs:
        if fewest and best is not None and a.motor_units > best[2].motor_units:
            cands.append({"architecture": a, "status": "not needed", "ratio": None})
            continue
        b, nb = _best_k(spec, a)
        total += nb
        if b is None:
            cands.append({"architecture": a, "status": "infeasible", "ratio": None})
            continue
        cands.append({"architecture": a, "status": "feasible", "ratio": -b[0][0], "max_gap": b[0][1],
                      "k_interval": b[1]})
        key = (a.motor_units,) + b[0] if fewest else b[0] + (a.motor_units,)
        if best is None or key < best[0]:
            best = (key, b, a)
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
