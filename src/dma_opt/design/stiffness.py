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
at ``k = 1`` (from the exact model), pattern ``p`` is available for ``k`` in

.. math:: F_{lo} \le C k \phi_p \le F_{hi}, \qquad k \lambda_p(L + \text{margin}) \le F_{hold},

and the stiffness ratio among the available patterns does not depend on ``k`` at all.  The
objective is therefore piecewise constant in ``k``, changing only at the finitely many
breakpoints ``F_lo / (C phi_p)``, ``F_hi / (C phi_p)``, ``F_hold / lambda_p``: evaluating one
``k`` inside every interval between consecutive breakpoints enumerates every possible value, which
is a complete (global) search, exact up to the breakpoints themselves.  The integers are
enumerated around it.  The chosen design is re-checked with the exact model at its own ``k``.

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


def evaluate_range(spec: DesignSpec, arch: Architecture, k: float) -> RangeEvaluation:
    """The available patterns and their stiffness range for lobe stiffness ``k`` (exact model).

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
    assert sr is not None
    chain = _chain(arch, spec, k)
    pats = enumerate_patterns(arch.n_motor_units, arch.n_units)
    tab = chain.table(pats)
    C = arch.n_chains
    F = C * tab.force(sr.length)
    K = C * tab.stiffness(sr.length)
    ult = tab.ultimate_length()
    avail = (F >= sr.force_window[0] - 1e-12) & (F <= sr.force_window[1] + 1e-12) & (
        ult >= sr.length + sr.pullout_margin - 1e-12) & (K > 0)
    ratio, gap, n = _gap(K[avail])
    lo_sum = arch.n_units * (spec.rest_active + spec.stroke)
    bf = C * float(chain.force(lo_sum, [arch.n_motor_units] * arch.n_units))
    return RangeEvaluation(pats, F, K, ult, avail, ratio, gap, n, bf)


def _unit_profile(spec: DesignSpec, arch: Architecture):
    """Force, stiffness and largest active-lobe load of every pattern at k = 1 N/m."""
    sr = spec.stiffness_range
    chain = _chain(arch, spec, 1.0)
    pats = enumerate_patterns(arch.n_motor_units, arch.n_units)
    tab = chain.table(pats)
    phi = arch.n_chains * tab.force(sr.length)
    kap = arch.n_chains * tab.stiffness(sr.length)
    lf = tab.lobe_forces(sr.length + sr.pullout_margin)  # (B, P, N)
    lam = np.where(tab.active, lf, 0.0).reshape(len(pats), -1).max(axis=1)
    return pats, phi, kap, lam


def _score(ratio: float, gap: float) -> tuple[float, float]:
    return (-ratio, gap)


def _best_k(spec: DesignSpec, arch: Architecture) -> tuple[tuple | None, int]:
    """Best (score, k interval) over the lobe stiffness box, by enumerating the breakpoints."""
    sr = spec.stiffness_range
    _, phi, kap, lam = _unit_profile(spec, arch)
    k_lo, k_hi = spec.stiffness_bounds
    bps = [k_lo, k_hi]
    with np.errstate(divide="ignore"):
        for arr in (sr.force_window[0] / phi, sr.force_window[1] / phi, spec.holding_force / lam):
            bps += [float(v) for v in arr if np.isfinite(v) and k_lo < v < k_hi]
    c = spec.constraints
    N, C = arch.n_motor_units, arch.n_chains
    bf_unit = C * N * spec.stroke  # blocked force of the bundle per unit of k (identical units)
    if c.blocked_force_min is not None:
        bps.append(min(max(c.blocked_force_min / bf_unit, k_lo), k_hi))
    if c.blocked_force_max is not None:
        bps.append(min(max(c.blocked_force_max / bf_unit, k_lo), k_hi))
    bps = np.unique(bps)
    best = None
    for a, b in itertools.pairwise(bps):
        k = float(np.sqrt(a * b))
        if c.blocked_force_min is not None and bf_unit * k < c.blocked_force_min:
            continue
        if c.blocked_force_max is not None and bf_unit * k > c.blocked_force_max:
            continue
        avail = (phi * k >= sr.force_window[0]) & (phi * k <= sr.force_window[1]) & (
            lam * k <= spec.holding_force) & (kap > 0)
        ratio, gap, n = _gap(kap[avail] * k)
        if n == 0:
            continue
        if sr.min_ratio is not None and ratio < sr.min_ratio:
            continue
        sc = _score(ratio, gap)
        if best is None or sc < best[0] or (sc == best[0] and np.log(b / a) > np.log(best[1][1] / best[1][0])):
            best = (sc, (float(a), float(b)))
    return best, len(bps) - 1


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
