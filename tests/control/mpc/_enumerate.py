"""Exhaustive enumeration of the canonical MPC problem: the independent oracle of the MIP tests.

Every sequence of patterns (one per chain and step) is simulated at once with NumPy, written here
from ``docs/mpc.md`` and the chains' exact force tables, not from the MIP code: sequences
are grown step by step, infeasible ones dropped as soon as a constraint fails (position bounds,
pull-out at both ends of a step, minimum dwell with the ``held`` run length), and the cheapest
survivor is returned.  Its cost is confirmed with :func:`evaluate_plan`.
"""

from __future__ import annotations

import itertools

import numpy as np

from dma_opt.control.mpc.problem import MPCProblem, evaluate_plan
from dma_opt.model.patterns import enumerate_patterns


def _patterns(chain, max_level):
    if chain.identical:
        pats = enumerate_patterns(chain.units[0].n_healthy, chain.n_units)
    else:
        pats = enumerate_patterns([u.n_healthy for u in chain.units])
    if max_level is not None:
        pats = pats[pats.sum(axis=1) <= max_level]
    return pats


def _toggles(a: np.ndarray, b: np.ndarray, identical: bool) -> np.ndarray:
    """|a - b|_1 between every row of a and every row of b (sorted counts if identical)."""
    if identical:
        a, b = np.sort(a, axis=-1), np.sort(b, axis=-1)
    return np.abs(a[:, None, :] - b[None, :, :]).sum(-1)


def enumerate_optimum(problem: MPCProblem, max_sequences: int = 3_000_000):
    """Optimal objective and plan by exhaustive enumeration, or ``(inf, None)`` if infeasible.

    Returns
    -------
    (float, list of tuple of ndarray | None)
    """
    s = problem.settings
    m = problem.model
    load = m.load
    chains = m.chains
    T = s.horizon
    pats = [_patterns(c, s.max_level) for c in chains]
    tabs = [c.table(p) for c, p in zip(chains, pats, strict=True)]
    ults = [t.ultimate_length() for t in tabs]
    joint = np.array(list(itertools.product(*[range(len(p)) for p in pats])))  # (J, nc)
    J = len(joint)
    level = sum(pats[c][joint[:, c]].sum(1) for c in range(len(chains)))
    tog = sum(_toggles(pats[c], pats[c], chains[c].identical)[joint[:, c][:, None], joint[:, c][None, :]]
              for c in range(len(chains)))  # (J, J)
    tog_prev = sum(_toggles(problem.previous[c][None], pats[c], chains[c].identical)[0][joint[:, c]]
                   for c in range(len(chains)))  # (J,)
    x = np.array([problem.x0])
    v = np.array([problem.v0])
    cost = np.zeros(1)
    hist = np.zeros((1, 0), dtype=int)
    run = np.array([problem.held])
    last = np.array([-1])  # -1: the previous pattern
    for t in range(T):
        n = len(x)
        if n * J > max_sequences:
            raise RuntimeError(f"enumeration too large: {n} x {J} sequences at step {t}")
        lens = load.chain_lengths(x)
        net = load.spring_force(x) + problem.disturbance - load.damping * v  # (n,)
        net = np.broadcast_to(net, (J, n)).copy()
        for c in range(len(chains)):
            Fc = tabs[c].force(np.maximum(np.asarray(lens[c], dtype=float), 0.0))  # (B_c, n)
            net += load.signs[c] * Fc[joint[:, c]]
        v1 = v[None] + m.dt * net / load.mass
        x1 = x[None] + m.dt * v1
        e = x1 - problem.reference[t]
        if s.cost == "l1":
            stage = s.q_x * np.abs(e) + s.q_v * np.abs(v1)
        else:
            stage = s.q_x * e * e + s.q_v * v1 * v1
        tg = np.where(last[None] < 0, tog_prev[:, None], tog[np.maximum(last, 0)].T)  # (J, n)
        c1 = cost[None] + stage + s.r_level * level[:, None] + s.r_toggle * tg
        ok = (x1 >= s.x_min - 1e-12) & (x1 <= s.x_max + 1e-12)
        if s.pullout:
            lens1 = load.chain_lengths(x1)
            for c in range(len(chains)):
                u = ults[c][joint[:, c]][:, None]
                ok &= (np.asarray(lens[c])[None] <= u + 1e-12) & (lens1[c] <= u + 1e-12)
        same = tg == 0
        if s.min_dwell > 1:
            ok &= same | (run[None] >= s.min_dwell)
        run1 = np.where(same, run[None] + 1, 1)
        jj, ii = np.nonzero(ok)
        x, v, cost = x1[jj, ii], v1[jj, ii], c1[jj, ii]
        run, last = run1[jj, ii], jj
        hist = np.concatenate([hist[ii], jj[:, None]], axis=1)
        if len(x) == 0:
            return float("inf"), None
    b = int(np.argmin(cost))
    plan = [tuple(pats[c][joint[j, c]] for c in range(len(chains))) for j in hist[b]]
    ev = evaluate_plan(problem, plan)
    if not ev.feasible or abs(ev.objective - cost[b]) > 1e-9 * max(1.0, abs(cost[b])):
        raise AssertionError(f"enumeration disagrees with evaluate_plan: {cost[b]} vs {ev}")
    return float(cost[b]), plan
