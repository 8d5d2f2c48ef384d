"""The two brute-force oracles agree with each other.

``_enumerate.enumerate_optimum`` (oracle of the MIP tests) and ``_oracle.enumerate_problem``
(oracle of the search tests) are written independently: different pattern generators
(``model.patterns.enumerate_patterns`` vs ``model.pattern_sets.chain_patterns``), different
frontier layouts and dwell bookkeeping (toggle-zero vs pattern-index equality).  They must give
the same optimum (1e-9 relative) and the same feasibility verdict on random instances of every
kind of plant: identical units, ordered units with failed motor units, an antagonistic pair,
each cost, with and without pull-out and dwell.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from _enumerate import enumerate_optimum
from _mipcases import antagonistic_model, hetero_model, random_problem, settings, small_model
from _oracle import enumerate_problem

from dma_opt.control.mpc.problem import evaluate_plan

PLANTS = {
    "identical": (small_model, {}, {}),
    "hetero": (hetero_model, {}, {}),
    "antagonistic": (antagonistic_model,
                     {"reference": 0.0475, "x_min": 0.043, "x_max": 0.052},
                     {"x_range": (0.045, 0.050)}),
}


@pytest.mark.parametrize("plant", list(PLANTS))
@pytest.mark.parametrize("cost", ["l1", "quadratic"])
@pytest.mark.parametrize("variant", [{"pullout": True, "min_dwell": 1},
                                     {"pullout": False, "min_dwell": 1},
                                     {"pullout": True, "min_dwell": 3}])
def test_the_two_enumerators_agree(plant: str, cost: str, variant: dict) -> None:
    make, st_kw, pr_kw = PLANTS[plant]
    model = make()
    st = settings(horizon=2, cost=cost, **st_kw, **variant)
    rng = np.random.default_rng(zlib.crc32(f"{plant}-{cost}-{sorted(variant.items())}".encode()))
    n_feasible = 0
    for _ in range(4):
        pr = random_problem(model, st, rng, **pr_kw)
        a, plan_a = enumerate_optimum(pr)
        b, plan_b = enumerate_problem(pr)
        assert (plan_a is None) == (plan_b is None), (a, b)
        if plan_a is None:
            assert a == b == np.inf
            continue
        n_feasible += 1
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12)
        # each plan is feasible and priced at its optimum by the reference evaluator
        for plan, val in ((plan_a, a), (plan_b, b)):
            ev = evaluate_plan(pr, plan)
            assert ev.feasible and ev.objective == pytest.approx(val, rel=1e-9, abs=1e-12)
    assert n_feasible >= 1  # the comparison is not vacuous
