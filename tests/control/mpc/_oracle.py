"""Exhaustive enumeration of the canonical MPC problem, written independently of the search.

Every joint pattern sequence is expanded breadth-first, all states of one depth at once, with the
model's own ``Chain.force`` / ``Chain.ultimate_length`` (nothing from ``control.mpc.search``,
``bounds`` or ``_kernels``).  Costs and constraints follow ``docs/mpc.md`` literally:
``l1`` or squared state terms for t = 1..T, levels and sorted-L1 toggles for t = 0..T-1, position
bounds and pull-out with the reference evaluator's 1e-12 tolerance, minimum dwell from ``held``.
Feasible only up to a few hundred thousand sequences (two units: T <= 4; four units: T <= 2).

:func:`enumerate_soft` is the same enumeration for the soft window: the position bounds drop no
sequence; each carries its violation ``V = sum_t max(0, (x_min - 1e-12) - x_t, x_t - (x_max +
1e-12))`` and the answer is the least ``(V, J)`` in lexicographic order.
"""

from __future__ import annotations

import itertools

import numpy as np

from dma_opt.control.mpc.problem import MPCProblem
from dma_opt.model.pattern_sets import chain_patterns


def _toggles(identical: bool, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if identical:
        a, b = np.sort(a, axis=-1), np.sort(b, axis=-1)
    return np.abs(a - b).sum(axis=-1)


def enumerate_problem(problem: MPCProblem, max_sequences: int = 2_000_000):
    """Optimum of ``problem`` by brute force (the window hard, whatever the settings say).

    Returns
    -------
    (objective, plan) : (float, list of tuple of ndarray)
        ``(inf, None)`` when no sequence is feasible.
    """
    cost, _, plan = _enumerate(problem, max_sequences, soft=False)
    return cost, plan


def enumerate_soft(problem: MPCProblem, max_sequences: int = 2_000_000):
    """The soft-window optimum by brute force: the least ``(V, J)`` (module docstring).

    Returns
    -------
    (objective, violation, plan) : (float, float, list of tuple of ndarray)
        ``(inf, inf, None)`` when pull-out and the dwell leave no sequence.
    """
    cost, vio, plan = _enumerate(problem, max_sequences, soft=True)
    return cost, vio, plan


def _enumerate(problem: MPCProblem, max_sequences: int, soft: bool):
    s = problem.settings
    model = problem.model
    chains = model.chains
    load = model.load
    T = s.horizon
    pats = [chain_patterns(c, s.max_level) for c in chains]
    joint = list(itertools.product(*[range(len(p)) for p in pats]))
    J = len(joint)
    if J**T > max_sequences:
        raise ValueError(f"{J}^{T} sequences is too many to enumerate")
    jidx = np.array(joint, dtype=np.int64).reshape(J, len(chains))
    level = np.zeros(J)
    for c, p in enumerate(pats):
        level += p[jidx[:, c]].sum(axis=1)
    # toggles between joint patterns, and from the previous pattern
    tog = np.zeros((J, J))
    tog_prev = np.zeros(J)
    for c, (ch, p) in enumerate(zip(chains, pats, strict=True)):
        pc = p[jidx[:, c]]
        tog += _toggles(ch.identical, pc[:, None, :], pc[None, :, :])
        tog_prev += _toggles(ch.identical, pc, np.asarray(problem.previous[c])[None, :])
    ult = [np.asarray(ch.ultimate_length(p), dtype=float) if s.pullout else np.full(len(p), np.inf)
           for ch, p in zip(chains, pats, strict=True)]
    # is the previous pattern one of the joint patterns? (for the dwell rule)
    prev_same = tog_prev == 0
    # frontier arrays
    x = np.array([problem.x0], dtype=float)
    v = np.array([problem.v0], dtype=float)
    cost = np.zeros(1)
    vio = np.zeros(1)
    last = np.full(1, -1, dtype=np.int64)  # -1: the previous (applied now) pattern
    run = np.array([problem.held], dtype=np.int64)
    ok = np.ones(1, dtype=bool)
    hist = np.zeros((1, 0), dtype=np.int64)
    for t in range(T):
        n = x.size
        # children: every frontier state x every joint pattern
        X = np.repeat(x, J)
        V = np.repeat(v, J)
        C = np.repeat(cost, J)
        W = np.repeat(vio, J)
        Lst = np.repeat(last, J)
        R = np.repeat(run, J)
        OK = np.repeat(ok, J)
        H = np.repeat(hist, J, axis=0)
        jj = np.tile(np.arange(J), n)
        total = np.asarray(load.spring_force(X), dtype=float) + problem.disturbance - load.damping * V
        lens = load.chain_lengths(X)
        for c, (ch, p) in enumerate(zip(chains, pats, strict=True)):
            L = np.maximum(np.asarray(lens[c], dtype=float), 0.0)
            F = ch.table(p).force(L)  # (n_c, n*J) every pattern at every child's length
            Fc = F[jidx[jj, c], np.arange(X.size)]
            total = total + load.signs[c] * Fc
        V1 = V + model.dt * total / load.mass
        X1 = X + model.dt * V1
        ex = X1 - problem.reference[t]
        if s.cost == "l1":
            C = C + s.q_x * np.abs(ex) + s.q_v * np.abs(V1)
        else:
            C = C + s.q_x * ex * ex + s.q_v * V1 * V1
        tg = np.where(Lst < 0, tog_prev[jj], tog[np.maximum(Lst, 0), jj])
        C = C + s.r_level * level[jj] + s.r_toggle * tg
        # dwell: changing is allowed only after min_dwell steps of the current pattern
        same = np.where(Lst < 0, prev_same[jj], Lst == jj)
        if s.min_dwell > 1:  # min_dwell = 1 is no constraint, even with held = 0
            OK &= same | (R >= s.min_dwell)
        R = np.where(same, R + 1, 1)
        if soft:
            W = W + np.maximum(0.0, np.maximum((s.x_min - 1e-12) - X1, X1 - (s.x_max + 1e-12)))
        else:
            OK &= (X1 >= s.x_min - 1e-12) & (X1 <= s.x_max + 1e-12)
        if s.pullout:
            lens1 = load.chain_lengths(X1)
            for c in range(len(chains)):
                u = ult[c][jidx[jj, c]]
                OK &= np.maximum(np.asarray(lens[c]), np.asarray(lens1[c])) <= u + 1e-12
        # keep only feasible children (an infeasible prefix stays infeasible)
        keep = OK
        x, v, cost, last, run, ok = X1[keep], V1[keep], C[keep], jj[keep], R[keep], OK[keep]
        vio = W[keep]
        hist = np.column_stack([H[keep], jj[keep]])
        if x.size == 0:
            return np.inf, np.inf, None
    if soft:  # least violation first, then least cost among the plans that reach it
        least = vio == vio.min()
        b = int(np.flatnonzero(least)[np.argmin(cost[least])])
    else:
        b = int(np.argmin(cost))
    plan = []
    for t in range(T):
        j = hist[b, t]
        plan.append(tuple(pats[c][jidx[j, c]] for c in range(len(chains))))
    return float(cost[b]), float(vio[b]), plan
