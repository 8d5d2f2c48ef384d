"""The tail value tables: a valid lower bound on the exact cost-to-go, and the same optima.

Oracle: ``_oracle.enumerate_problem`` (independent brute force over every pattern sequence), run
on the tail problem itself: ``k`` steps from the state ``(x, v)`` after a pattern ``p`` held
``run`` steps.  The table's value at that state and ``p``'s level must not exceed that optimum
(explicit tolerance ``TOL``), at random states, at cell corners and on cell edges, with random
disturbances of the table's bin, failed motor units, the pair, both costs and dwell 1-3.  A table
built from boxes shrunk towards the cell centres (an interpolation, not a bound) must be caught.
"""

from __future__ import annotations

import functools
from collections import OrderedDict

import numpy as np
import pytest
from _oracle import enumerate_problem
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st
from test_search import antagonistic, failed_units, small_settings, two_units

from dma_opt.control.mpc import _kernels_tail as KT
from dma_opt.control.mpc.problem import MPCProblem
from dma_opt.control.mpc.search import SearchSolver
from dma_opt.errors import ParameterError
from dma_opt.model.pattern_sets import chain_patterns

GRID = (5, 7, 3)
TOL = 1e-9  # the table may exceed the exact cost-to-go by at most this (absolute)
TAIL_GRID = (24, 12)  # small: any grid gives valid bounds; the search's default is (256, 112)
V_MAX = 0.08
STEP = 0.2  # disturbance bin width (N)
MODELS = {"two_units": two_units, "failed_units": failed_units, "pair": antagonistic}


@functools.cache
def _solver(model_name: str, cost: str, dwell: int) -> SearchSolver:
    model = MODELS[model_name]()
    st_ = small_settings(horizon=4, cost=cost, min_dwell=dwell)
    return SearchSolver(model, st_, grid=GRID, tail_steps=3, tail_grid=TAIL_GRID,
                        tail_v_max=V_MAX, tail_dist_step=STEP)


def _patterns(model):
    return [chain_patterns(c, None) for c in model.chains]


def _exact(solver: SearchSolver, k: int, x: float, v: float, prev, run: int, d: float) -> float:
    s = solver.settings
    from dataclasses import replace

    pr = MPCProblem(solver.model, replace(s, horizon=k), x, v, prev, held=run, disturbance=d)
    opt, _ = enumerate_problem(pr)
    return float(opt)


def _state(tab, a_frac: float, b_frac: float, corner: int) -> tuple[float, float]:
    """A state of the table's grid: interior (corner 0), a cell corner (1) or a cell edge (2)."""
    nx, nv = tab.W.shape[1], tab.W.shape[2]
    fa, fb = a_frac * nx, b_frac * nv
    if corner == 1:
        fa, fb = float(round(fa)), float(round(fb))
    elif corner == 2:
        fa = float(round(fa))
    return tab.x0 + fa * tab.dx, tab.v0 + fb * tab.dv


def _check(solver, tab, d, rng_draw, max_k: int) -> tuple[int, list[float]]:
    """Every draw: the table at its state and level <= the exact tail optimum (+ TOL)."""
    model = solver.model
    pats = _patterns(model)
    s = solver.settings
    ratios = []
    for a_frac, b_frac, corner, pick, run in rng_draw:
        x, v = _state(tab, a_frac, b_frac, corner)
        x = min(max(x, s.x_min), s.x_max)  # a search state is always inside the window
        prev = tuple(p[pick % len(p)] for p in pats)
        level = int(sum(int(np.sum(p)) for p in prev))
        for k in range(1, max_k + 1):
            w = float(KT.tail_value(tab, k, x, v, level))
            exact = _exact(solver, k, x, v, prev, run, d)
            assert w <= exact + TOL, (k, x, v, prev, run, d, w, exact)
            if np.isfinite(exact) and exact > 0:
                ratios.append(w / exact)
    return len(ratios), ratios


CASES = [(m, c, dw) for m in ("two_units", "failed_units") for c in ("l1", "quadratic")
         for dw in (1, 2, 3)] + [("pair", "l1", 1), ("pair", "quadratic", 3)]


@pytest.mark.parametrize("model_name, cost, dwell", CASES)
@seed(12)
@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(a=st.floats(0.0, 1.0), b=st.floats(0.25, 0.75), corner=st.integers(0, 2),
       pick=st.integers(0, 10_000), run=st.integers(0, 4), dfrac=st.floats(-0.5, 0.5))
def test_table_never_exceeds_the_exact_cost_to_go(model_name, cost, dwell, a, b, corner, pick,
                                                   run, dfrac) -> None:
    solver = _solver(model_name, cost, dwell)
    centre = 0.4 if model_name != "pair" else -0.2
    d = centre + dfrac * STEP  # anywhere in the bin of ``centre`` (its edges included)
    tab = solver.tail_table(solver.settings.reference, centre)
    _check(solver, tab, d, [(a, b, corner, pick, run)], 2 if model_name == "pair" else 3)


@pytest.mark.parametrize("cost", ["l1", "quadratic"])
def test_table_is_not_trivial_and_holds_at_every_corner(cost: str) -> None:
    """Not a table of zeros: on the corners of a sweep it recovers much of the exact value."""
    solver = _solver("two_units", cost, 2)
    tab = solver.tail_table(solver.settings.reference, 0.0)
    draws = [(a, b, 1, p, 3) for a in np.linspace(0.05, 0.95, 5) for b in (0.4, 0.5, 0.6)
             for p in (0, 7, 20)]
    n, ratios = _check(solver, tab, 0.0, draws, 2)
    assert n >= 40
    assert float(np.median(ratios)) > 0.3, np.median(ratios)


def test_a_weakened_correction_is_caught() -> None:
    """Boxes shrunk to the cell centres (an interpolation of the values, no correction): the same
    check finds states where that table exceeds the exact cost-to-go."""
    solver = _solver("two_units", "l1", 1)
    good = solver.tail_table(solver.settings.reference, 0.0)
    bad = KT.make_tail(solver._kmodel, solver._ktab, solver._kcost, solver.settings.reference,
                       -0.5 * STEP, 0.5 * STEP, 2, TAIL_GRID[0], TAIL_GRID[1], V_MAX, 0,
                       cell_scale=0.0)
    rng = np.random.default_rng(5)
    pats = _patterns(solver.model)
    s = solver.settings
    caught = 0
    for _ in range(40):
        x, v = _state(good, rng.uniform(), rng.uniform(0.3, 0.7), 2)
        x = min(max(x, s.x_min), s.x_max)
        prev = (pats[0][rng.integers(len(pats[0]))],)
        level = int(np.sum(prev[0]))
        exact = _exact(solver, 1, x, v, prev, 3, 0.0)
        assert KT.tail_value(good, 1, x, v, level) <= exact + TOL
        caught += KT.tail_value(bad, 1, x, v, level) > exact + TOL
    assert caught >= 3, caught


@pytest.mark.parametrize("model_name", ["two_units", "failed_units", "pair"])
@pytest.mark.parametrize("cost", ["l1", "quadratic"])
@pytest.mark.parametrize("dwell", [1, 2, 3])
def test_optima_with_tables_equal_enumeration(model_name: str, cost: str, dwell: int) -> None:
    model = MODELS[model_name]()
    T = 2 if model_name == "pair" else 3
    st_ = small_settings(horizon=T, cost=cost, min_dwell=dwell, mip_gap=1e-9)
    solver = SearchSolver(model, st_, grid=GRID, tail_steps=T - 1, tail_grid=TAIL_GRID,
                          tail_v_max=V_MAX)
    rng = np.random.default_rng(hash((model_name, cost, dwell)) % 2**32)
    from test_search import check_against_oracle, random_problem

    for _ in range(4):
        d = float(rng.choice([0.0, 0.3, -0.3]))
        check_against_oracle(solver, random_problem(model, st_, rng, disturbance=d))


@pytest.mark.parametrize("dwell", [1, 2, 3])
def test_tables_keep_the_optimum_at_longer_horizons(dwell: int) -> None:
    """T = 7: the same optimum (to the gap) as without the tables; without a dwell (where these
    small instances need hundreds of nodes) the tables prune some."""
    model = two_units()
    st_ = small_settings(horizon=7, min_dwell=dwell, mip_gap=1e-7)
    plain = SearchSolver(model, st_, grid=GRID, tail_steps=0)
    tabled = SearchSolver(model, st_, grid=GRID, tail_steps=6, tail_grid=(64, 32),
                          tail_v_max=V_MAX)
    from test_search import random_problem

    rng = np.random.default_rng(7 + dwell)
    fewer = 0
    for _ in range(6):
        pr = random_problem(model, st_, rng, disturbance=float(rng.choice([0.0, 0.25])))
        a, b = plain.solve(pr), tabled.solve(pr)
        assert a.status == b.status
        if a.status == "optimal":
            assert b.objective == pytest.approx(a.objective, rel=2e-7, abs=1e-12)
            assert b.bound <= a.objective + 1e-9
            fewer += b.nodes < a.nodes
    if dwell == 1:
        assert fewer >= 3, fewer  # the tables prune (else this test would not test them)


def test_tail_options_are_validated() -> None:
    model, st_ = two_units(), small_settings(horizon=3)
    for kw, word in (({"tail_steps": -1}, "tail_steps"), ({"tail_steps": 1.5}, "tail_steps"),
                     ({"tail_grid": (0, 4)}, "tail_grid"), ({"tail_v_max": 0.0}, "tail_v_max"),
                     ({"tail_dist_step": -0.1}, "tail_dist_step"),
                     ({"tail_grid": (4, 512)}, "tail_grid")):
        with pytest.raises(ParameterError, match=word):
            SearchSolver(model, st_, grid=GRID, **kw)
    off = SearchSolver(model, st_, grid=GRID, tail_steps=0)
    assert not off.tail_table(0.045, 0.0).enabled
    assert SearchSolver(model, st_, grid=GRID).tail_steps == 2  # on by default, <= horizon - 1
    on = SearchSolver(model, st_, grid=GRID, tail_steps=5, tail_grid=(8, 4),
                      tail_dist_step=0.2)
    assert on.tail_steps == 2  # at most horizon - 1
    tab = on.tail_table(0.045, 0.05)
    assert tab.W.shape[:3] == (3, 8, 4)
    assert on.tail_table(0.045, 0.09) is tab  # the same bin [-0.1, 0.1]
    assert on.tail_table(0.045, 0.11) is not tab
    # outside the grid's velocity range the table bounds nothing
    assert KT.tail_value(tab, 1, 0.045, 10.0, 0) == 0.0


def test_a_table_built_in_the_background_serves_later_solves() -> None:
    model = two_units()
    st_ = small_settings(horizon=3, mip_gap=1e-9)
    solver = SearchSolver(model, st_, grid=GRID, tail_grid=(32, 16), tail_v_max=V_MAX,
                          tail_background=True)
    pr = MPCProblem(model, st_, 0.047, 0.02, (np.array([2, 1]),), disturbance=0.05)
    first = solver.solve(pr)  # the cuts alone: the table is being built
    solver._tail_pool.shutdown(wait=True)
    assert len(solver._tails) == 1 and not solver._tail_pending
    second = solver.solve(pr)
    assert second.status == first.status == "optimal"
    assert second.objective == pytest.approx(first.objective, rel=1e-9)
    from test_search import check_against_oracle

    check_against_oracle(solver, pr)


def test_tail_tables_are_shared_by_the_solvers_of_a_process(monkeypatch):
    """A second solver on the same problem data takes the first one's table (a study builds one
    controller per run) and finds the same optimum as one that built its own; other settings or
    another disturbance bin get their own table; each solver counts only the tables it used."""
    from dma_opt.control.mpc import search as search_mod

    monkeypatch.setattr(search_mod, "_TAIL_CACHE", OrderedDict())
    model, st_ = two_units(), small_settings(horizon=3)
    kw = {"grid": GRID, "tail_steps": 2, "tail_grid": (8, 4), "tail_dist_step": 0.2}
    a = SearchSolver(model, st_, **kw)
    b = SearchSolver(two_units(), st_, **kw)
    assert b.tail_table(0.045, 0.0) is a.tail_table(0.045, 0.0)
    assert len(b._tails) == 1 and len(a._tails) == 1
    assert a.tail_table(0.045, 0.3) is not a.tail_table(0.045, 0.0)
    assert len(b._tails) == 1  # a's second table is not b's
    dwell = SearchSolver(model, small_settings(horizon=3, min_dwell=2), **kw)
    assert dwell.tail_table(0.045, 0.0) is not a.tail_table(0.045, 0.0)
    monkeypatch.setattr(search_mod, "_TAIL_CACHE", OrderedDict())
    own = SearchSolver(two_units(), st_, **kw)
    mine = own.tail_table(0.045, 0.0)
    assert mine is not a.tail_table(0.045, 0.0)
    np.testing.assert_array_equal(mine.W, a.tail_table(0.045, 0.0).W)
    prev = tuple(np.zeros(ch.n_units, dtype=np.int64) for ch in model.chains)
    prob = MPCProblem(model, st_, 0.046, 0.01, prev)
    ra, ro = b.solve(prob), own.solve(prob)
    assert ra.status == ro.status == "optimal" and ra.objective == ro.objective


def test_the_shared_tail_tables_keep_the_most_recently_used(monkeypatch):
    """The process keeps at most TAIL_CACHE_TABLES tables, the least recently used dropped
    first; a solver keeps the tables it took."""
    from dma_opt.control.mpc import search as search_mod

    monkeypatch.setattr(search_mod, "_TAIL_CACHE", OrderedDict())
    monkeypatch.setattr(search_mod, "TAIL_CACHE_TABLES", 2)
    kw = {"grid": GRID, "tail_steps": 2, "tail_grid": (8, 4), "tail_dist_step": 0.2}
    a = SearchSolver(two_units(), small_settings(horizon=3), **kw)
    t0 = a.tail_table(0.045, 0.0)
    t1 = a.tail_table(0.045, 0.2)
    b = SearchSolver(two_units(), small_settings(horizon=3), **kw)
    assert b.tail_table(0.045, 0.0) is t0  # a hit: now the most recently used
    a.tail_table(0.045, 0.4)  # a third table: the least recently used (d = 0.2) is dropped
    assert len(search_mod._TAIL_CACHE) == 2
    c = SearchSolver(two_units(), small_settings(horizon=3), **kw)
    assert c.tail_table(0.045, 0.0) is t0
    assert c.tail_table(0.045, 0.2) is not t1  # built again
    np.testing.assert_array_equal(c.tail_table(0.045, 0.2).W, t1.W)
    assert len(a._tails) == 3  # a solver keeps its own
