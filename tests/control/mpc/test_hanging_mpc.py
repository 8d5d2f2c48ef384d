"""The hanging mass in the exact MPC search and every MIP backend, against exhaustive enumeration.

Two units of six hold a 0.1 kg mass (0.98 N) with 21 patterns taut and without pull-out, resting
between 41 and 49 mm; the problem asks for 45 mm within [38, 52] mm.  Both brute-force oracles
(``_enumerate.enumerate_optimum`` and ``_oracle.enumerate_problem``) are independent of the search
and the MIP builders and read the load only through its form.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from _enumerate import enumerate_optimum
from _mipcases import random_problem, settings
from _oracle import enumerate_problem

from dma_opt.control.mpc.backends import BACKENDS, available_backends
from dma_opt.control.mpc.problem import MPCProblem, evaluate_plan
from dma_opt.control.mpc.search import SearchSolver
from dma_opt.model import default_chain
from dma_opt.model.loads import HangingLoad
from dma_opt.model.prediction import PredictionModel

MODEL = PredictionModel(default_chain(2), HangingLoad(mass=0.1), 0.01)


def check(result, problem, opt, has_plan) -> None:
    if not has_plan:
        assert result.status == "infeasible", (result.status, result.message)
        return
    assert result.status == "optimal", (result.status, result.message)
    ev = evaluate_plan(problem, [tuple(p) for p in result.plan])
    assert ev.feasible, ev.violation
    assert ev.objective == pytest.approx(result.objective, rel=1e-9)
    assert result.objective == pytest.approx(opt, rel=1e-6)
    assert result.bound <= opt + 1e-9 * max(1.0, abs(opt))


def test_the_two_oracles_agree_on_the_hanging_mass() -> None:
    st = settings(horizon=3, min_dwell=2)
    rng = np.random.default_rng(zlib.crc32(b"hanging-oracles"))
    for _ in range(4):
        problem = random_problem(MODEL, st, rng)
        a, _ = enumerate_optimum(problem)
        b, _ = enumerate_problem(problem)
        assert a == pytest.approx(b, rel=1e-12) or (np.isinf(a) and np.isinf(b))


@pytest.mark.parametrize("variant", [{"min_dwell": 1}, {"min_dwell": 3}, {"pullout": False},
                                     {"cost": "quadratic"}])
def test_search_matches_enumeration(variant) -> None:
    st = settings(horizon=4, mip_gap=1e-9, **variant)
    solver = SearchSolver(MODEL, st, grid=(5, 7, 3))
    rng = np.random.default_rng(zlib.crc32(repr(variant).encode()))
    n_feasible = 0
    for _ in range(5):
        problem = random_problem(MODEL, st, rng)
        opt, plan = enumerate_optimum(problem)
        check(solver.solve(problem), problem, opt, plan is not None)
        n_feasible += plan is not None
    assert n_feasible >= 3


def test_search_lifts_a_falling_mass() -> None:
    """From the all-off rest (49.1 mm) the optimum (T = 4) must start lifting the mass to 45 mm."""
    st = settings(horizon=4, mip_gap=1e-9)
    problem = MPCProblem(MODEL, st, 0.0491, 0.0, (np.array([0, 0]),))
    res = SearchSolver(MODEL, st, grid=(5, 7, 3)).solve(problem)
    opt, _ = enumerate_problem(problem)
    assert res.status == "optimal" and res.objective == pytest.approx(opt, rel=1e-6)
    assert res.states[-1, 0] < 0.0491 - 3e-3  # the chain lifts the mass close to 45 mm
    assert res.plan[0].sum() > 0


# every backend on the MILP; the MIQP on SCIP (cvxpy's quadratic path is checked elsewhere and slow)
BACKEND_CASES = [(name, cost) for name in sorted(BACKENDS)
                 for cost in (("l1", "quadratic") if name.startswith("scip") else ("l1",))]


@pytest.mark.parametrize(("name", "cost"), BACKEND_CASES, ids=[f"{n}-{c}" for n, c in BACKEND_CASES])
def test_every_mip_backend_matches_enumeration(name: str, cost: str) -> None:
    if name not in available_backends():
        pytest.skip(f"{name.split('-')[0]} is not installed (extra 'miqp')")
    st = settings(horizon=2, cost=cost, min_dwell=2)
    solver = BACKENDS[name](MODEL, st)
    rng = np.random.default_rng(zlib.crc32(f"hanging{name}{cost}".encode()))
    for _ in range(2):
        problem = random_problem(MODEL, st, rng)
        opt, plan = enumerate_optimum(problem)
        res = solver.solve(problem)
        check(res, problem, opt, plan is not None)
        if plan is not None:
            assert res.bound == pytest.approx(opt, rel=1e-6)
