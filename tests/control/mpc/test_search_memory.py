"""Memory-lean table builds: the chain hull from per-level force envelopes, blocked toggles.

Known answers: the hull of every feasible pattern's ``(x, f, level)`` point (evaluated pattern
by pattern with the chain's own force law, independently of the envelope reduction) lies inside
the reduced hull, every reduced point is one of those points, and the blocked toggle matrix
equals the sorted L1 distance computed pair by pair.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from dma_opt.control.mpc.bounds import chain_hull
from dma_opt.model import Chain, UnitParams
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.pattern_sets import chain_patterns, toggle_matrix


def _varied_chain() -> Chain:
    """Two units of six, one motor unit failed, lobe stiffness differing by 4 % (ordered)."""
    u = UnitParams()
    return Chain([replace(u, stiffness=0.98 * u.stiffness),
                  replace(u.with_failed([False, True] + [False] * 4), stiffness=1.02 * u.stiffness)])


@pytest.mark.parametrize("error", [None, ("l1", 0.045, 0.045), ("quadratic", 0.044, 0.046)])
def test_envelope_hull_holds_every_pattern_point(error) -> None:
    chain = _varied_chain()
    load = ReturnSpringLoad(return_length=0.060)
    pats = chain_patterns(chain, None)
    x_min, x_max = 0.038, 0.052
    hull = chain_hull(chain, pats, load, 0, x_min, x_max, True, error=error)
    rng = np.random.default_rng(2026)
    xs = np.concatenate([[x_min, x_max], rng.uniform(x_min, x_max, 40)])
    lengths = np.maximum(np.asarray(load.form.chain_length(0, xs), dtype=float), 0.0)
    n_in = 0
    for p in pats:
        tab = chain.table(p[None, :])
        ult = tab.ultimate_length()[0]
        f = tab.force(lengths)[0]
        for x, L, fx in zip(xs, lengths, f, strict=True):
            if L > ult:
                continue
            z = [x, fx, float(p.sum())]
            if error is not None:
                lo, hi = error[1], error[2]
                d = max(0.0, lo - x, x - hi)
                z.append(d if error[0] == "l1" else d * d)  # a real error >= the hull's psi
            assert np.max(hull.A @ np.array(z) - hull.b) <= 1e-9
            n_in += 1
    assert n_in > 0.5 * len(pats) * len(xs)
    # and it is no larger than needed: its largest force is the largest feasible pattern force
    # (a vertex; forces grow with the chain's length, so a pattern's largest feasible force is
    # at the longest length it may hold: the window's end or its ultimate length, pull-out)
    from scipy.optimize import linprog

    dim = hull.A.shape[1]
    c = np.zeros(dim)
    c[1] = -1.0
    bounds = [(x_min, x_max), (None, None), (0, None)] + [(0, None)] * (dim - 3)
    top = -linprog(c, A_ub=hull.A, b_ub=hull.b, bounds=bounds, method="highs").fun
    ends = np.maximum(np.asarray(load.form.chain_length(0, np.array([x_min, x_max])),
                                 dtype=float), 0.0)
    lo_len, hi_len = float(ends.min()), float(ends.max())
    best = -np.inf
    for p in pats:
        tab = chain.table(p[None, :])
        L = min(float(tab.ultimate_length()[0]), hi_len)
        if L >= lo_len:
            best = max(best, float(tab.force(np.array([L]))[0, 0]))
    assert top == pytest.approx(best, rel=1e-7)


def test_blocked_toggle_matrix_equals_pairwise_distance() -> None:
    chain = _varied_chain()
    pats = chain_patterns(chain, None)
    got = toggle_matrix(chain, pats)
    rng = np.random.default_rng(7)
    for i, j in rng.integers(0, len(pats), size=(200, 2)):
        assert got[i, j] == int(np.abs(pats[i] - pats[j]).sum())
    same = Chain(UnitParams(), n_units=3)
    sp = chain_patterns(same, None)
    ts = toggle_matrix(same, sp)
    for i, j in rng.integers(0, len(sp), size=(200, 2)):
        assert ts[i, j] == int(np.abs(np.sort(sp[i]) - np.sort(sp[j])).sum())
    assert ts.dtype == np.int64 and np.array_equal(ts, ts.T)
