"""The search split over threads (``SearchSolver(threads=2)``): the same optimum, a true bound.

Known answers: exhaustive enumeration (``_oracle``) at short horizons, the one-thread search on
longer ones, and the reference evaluator ``evaluate_plan`` for plans of stopped solves.  The
split starts at once (``serial_nodes=0``) so that every solve below runs in two parts.
"""

from __future__ import annotations

import copy
import zlib

import numba as nb
import numpy as np
import pytest
from _oracle import enumerate_problem
from test_search import antagonistic, failed_units
from test_search_hard import GRID, _model, _settings  # the same small instances

from dma_opt.control.mpc._kernels import _atomic_xchg
from dma_opt.control.mpc.problem import MPCProblem, MPCSettings, evaluate_plan
from dma_opt.control.mpc.search import SearchSolver
from dma_opt.errors import ParameterError
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.pattern_sets import chain_patterns
from dma_opt.model.prediction import PredictionModel


def _instances(model: PredictionModel, st: MPCSettings, seed: bytes, n: int):
    rng = np.random.default_rng(zlib.crc32(seed))
    pats = chain_patterns(model.chains[0], None)
    out = []
    for i in range(n):
        out.append(MPCProblem(model, st, float(rng.uniform(0.039, 0.051)),
                              float(rng.uniform(-0.15, 0.15)), (pats[rng.integers(len(pats))],),
                              held=int(rng.integers(0, 4)), disturbance=(0.0, 0.4, -0.4)[i % 3]))
    return out


@nb.njit(cache=True)
def _xchg_twice(a):
    first = _atomic_xchg(a, 1, 7)
    second = _atomic_xchg(a, 1, 9)
    return first, second


def test_atomic_exchange_returns_the_old_value() -> None:
    a = np.array([4, 5, 6], dtype=np.int64)
    assert _xchg_twice(a) == (5, 7)
    assert a.tolist() == [4, 9, 6]


@pytest.mark.parametrize("levels", [1, 2])
@pytest.mark.parametrize(("T", "dwell"), [(3, 1), (3, 3), (4, 2)])
def test_split_search_equals_enumeration(T: int, dwell: int, levels: int) -> None:
    """Two parts claiming subtrees below the first ``levels`` free choices: every optimum as
    enumerated (so no subtree is lost), the bound below it, the plan priced exactly."""
    model = _model()
    st = _settings(horizon=T, min_dwell=dwell)
    par = SearchSolver(model, st, grid=GRID, threads=2, serial_nodes=0, split_levels=levels)
    n_opt = 0
    for pr in _instances(model, st, b"split%d%d%d" % (T, dwell, levels), 6):
        opt, _ = enumerate_problem(pr)
        res = par.solve(pr)
        if not np.isfinite(opt):
            assert res.status == "infeasible"
            continue
        n_opt += 1
        assert res.status == "optimal"
        assert res.objective == pytest.approx(opt, rel=1e-7)
        assert res.bound <= opt + 1e-9
        ev = evaluate_plan(pr, [p[0] for p in res.plan])
        assert ev.feasible and ev.objective == pytest.approx(res.objective, rel=1e-12)
    assert n_opt >= 3


def test_split_search_with_ordered_patterns_and_two_chains() -> None:
    """Failed motor units (ordered patterns) and the antagonistic pair: as enumerated."""
    for model, T in ((failed_units(), 3), (antagonistic(), 2)):
        st = MPCSettings(horizon=T, min_dwell=1, mip_gap=1e-9) if len(model.chains) > 1 \
            else _settings(horizon=T, min_dwell=1)
        par = SearchSolver(model, st, grid=GRID, threads=2, serial_nodes=0)
        if len(model.chains) > 1:
            pats = [chain_patterns(c, None) for c in model.chains]
            probs = [MPCProblem(model, st, x, 0.0, (pats[0][i], pats[1][j]))
                     for x, i, j in ((0.092, 0, 0), (0.095, 3, 1), (0.089, 5, 7))]
        else:
            probs = _instances(model, st, b"ordered", 5)
        for pr in probs:
            opt, _ = enumerate_problem(pr)
            res = par.solve(pr)
            if not np.isfinite(opt):
                assert res.status == "infeasible"
                continue
            assert res.objective == pytest.approx(opt, rel=1e-7)
            assert res.bound <= opt + 1e-9


@pytest.mark.parametrize("serial_nodes", [0, 5])
def test_split_search_equals_one_thread_on_longer_horizons(serial_nodes: int) -> None:
    """T = 8 with a dwell of 3 on the default actuator's four units: the same optimum as the
    one-thread search (both proven to a gap of 1e-9)."""
    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    st = MPCSettings(horizon=8, min_dwell=3, mip_gap=1e-9)
    one = SearchSolver(model, st, grid=(5, 7, 3))
    two = SearchSolver(model, st, grid=(5, 7, 3), threads=2, serial_nodes=serial_nodes)
    rng = np.random.default_rng(zlib.crc32(b"long%d" % serial_nodes))
    pats = chain_patterns(model.chains[0], None)
    for d in (0.0, -0.4):
        x0 = float(rng.uniform(0.084, 0.096))
        ok = pats[pats.sum(axis=1) <= 8]
        pr = MPCProblem(model, st, x0, float(rng.uniform(-0.04, 0.04)),
                        (ok[rng.integers(len(ok))],), held=int(rng.integers(1, 4)),
                        disturbance=d)
        a, b = one.solve(pr), two.solve(pr)
        assert a.status == b.status
        if a.status == "optimal":
            assert b.objective == pytest.approx(a.objective, rel=1e-8)
            assert b.bound <= a.objective + 1e-9 and a.bound <= b.objective + 1e-9


def test_split_search_stopped_by_node_limit_is_honest() -> None:
    """A node limit shared by the parts: a feasible plan, never below the optimum, and a bound
    that is a true lower bound."""
    model = _model()
    st = _settings(horizon=4, min_dwell=1)
    stopped = SearchSolver(model, st, grid=GRID, threads=2, serial_nodes=2, node_limit=6)
    for pr in _instances(model, st, b"limit", 6):
        opt, _ = enumerate_problem(pr)
        res = stopped.solve(pr)
        if not np.isfinite(opt):
            continue
        assert res.status in ("optimal", "node_limit")
        assert res.bound <= opt + 1e-9
        if res.plan.shape[0]:
            ev = evaluate_plan(pr, [p[0] for p in res.plan])
            assert ev.feasible and res.objective >= opt - 1e-12


def test_thread_options_are_validated_and_a_copy_shares_the_threads() -> None:
    model = _model()
    st = _settings(horizon=2)
    for kw, name in (({"threads": 0}, "threads"), ({"serial_nodes": -1}, "serial_nodes"),
                     ({"split_levels": 0}, "split_levels"), ({"threads": 1.5}, "threads"),
                     ({"threads": True}, "threads")):
        with pytest.raises(ParameterError, match=name):
            SearchSolver(model, st, grid=GRID, **kw)
    solver = SearchSolver(model, st, grid=GRID, threads=2, serial_nodes=0)
    pr = _instances(model, st, b"pickle", 1)[0]
    first = solver.solve(pr)
    again = copy.copy(solver).solve(pr)  # as the benchmark's solvers with other time limits
    assert again.status == first.status and again.objective == first.objective
