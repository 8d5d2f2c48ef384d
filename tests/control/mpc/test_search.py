"""The exact search engine against exhaustive enumeration and the known optima.

Oracle: ``_oracle.enumerate_problem`` (independent brute force).  Every comparison asks for equal
objectives to 1e-6 relative, a plan that the reference evaluator prices at the reported objective
and finds feasible, and a reported lower bound not above the true optimum.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from _oracle import enumerate_problem

from dma_opt.control.mpc import make_solver
from dma_opt.control.mpc.bounds import TailRelaxation, chain_hull
from dma_opt.control.mpc.problem import MPCProblem, MPCSettings, evaluate_plan
from dma_opt.control.mpc.search import SearchSolver
from dma_opt.model import Chain, UnitParams, default_chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad
from dma_opt.model.prediction import PredictionModel

GRID = (5, 7, 3)  # a small cut grid keeps the tests fast (any grid gives valid bounds)


def two_units() -> PredictionModel:
    """Two units of six (28 patterns); return spring unloaded at 0.060 m."""
    return PredictionModel(default_chain(2), ReturnSpringLoad(return_length=0.060), 0.01)


def failed_units() -> PredictionModel:
    """Two units of six, unit 1 with two failed motor units: ordered patterns (7 x 5 = 35)."""
    u = UnitParams()
    uf = UnitParams(failed=(True, False, False, True, False, False))
    return PredictionModel(Chain([u, uf]), ReturnSpringLoad(return_length=0.060), 0.01)


def antagonistic() -> PredictionModel:
    """Two chains of two units of three motor units (10 patterns each), fixtures 0.092 m apart."""
    ch = Chain(UnitParams(n_motor_units=3), n_units=2)
    return PredictionModel([ch, ch], AntagonisticLoad(mass=0.5, fixture_distance=0.092), 0.01)


def small_settings(**kw) -> MPCSettings:
    base = {"reference": 0.045, "x_min": 0.038, "x_max": 0.052, "mip_gap": 1e-9}
    base.update(kw)
    return MPCSettings(**base)


def random_problem(model, st, rng, x_range=(0.041, 0.049), v_range=(-0.05, 0.05),
                   disturbance=0.0):
    prev = tuple(np.array([rng.integers(0, u.n_healthy + 1) for u in c.units])
                 for c in model.chains)
    return MPCProblem(model, st, float(rng.uniform(*x_range)), float(rng.uniform(*v_range)), prev,
                      held=int(rng.integers(0, 4)), disturbance=disturbance)


def check_against_oracle(solver, problem) -> None:
    opt, _ = enumerate_problem(problem)
    res = solver.solve(problem)
    if not np.isfinite(opt):
        assert res.status == "infeasible", (res.status, res.objective)
        assert res.plan.shape[0] == 0 and res.message
        return
    assert res.status == "optimal"
    assert res.objective == pytest.approx(opt, rel=1e-6, abs=1e-12)
    assert res.bound <= opt + 1e-9 * max(1.0, abs(opt))
    ev = evaluate_plan(problem, [tuple(p) for p in res.plan])
    assert ev.feasible, ev.violation
    assert ev.objective == pytest.approx(res.objective, rel=1e-9, abs=1e-12)
    np.testing.assert_allclose(res.states, ev.states, rtol=0, atol=1e-12)


# --- the known optima on the default actuator (docs/mpc.md reference instance) --------------------------------------
DEFAULT = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)


@pytest.mark.parametrize(
    "T, dwell, expected",
    [(1, 1, 0.501100), (2, 1, 1.003793), (3, 1, 1.508491), (5, 1, 2.507363),
     (10, 3, 2.969669)],
)
def test_known_optima_default_actuator(T: int, dwell: int, expected: float) -> None:
    # a proven gap of 1e-9 so the six decimals of the notes are the test's tolerance
    st = MPCSettings(horizon=T, min_dwell=dwell, mip_gap=1e-9)
    pr = MPCProblem(DEFAULT, st, 0.095, 0.0, (np.zeros(4, dtype=int),))
    # (T = 10 without dwell, 2.936849, takes about 10^5 nodes: checked by benchmarks/bench_mpc.py)
    res = SearchSolver(DEFAULT, st, grid=(9, 11, 5)).solve(pr)
    assert res.status == "optimal"
    assert res.gap <= st.mip_gap
    assert res.objective == pytest.approx(expected, abs=5e-7)
    assert res.bound <= res.objective
    ev = evaluate_plan(pr, [tuple(p) for p in res.plan])
    assert ev.feasible and ev.objective == pytest.approx(res.objective, rel=1e-12)


def test_dwell_optimum_confirmed_by_highs() -> None:
    """The dwell-3 optimum on the default actuator, search against HiGHS (hull MIP), both proven.

    The notes' T = 10 value (2.969669, from the search itself) takes HiGHS about 20 s, too slow
    for the suite; the same instance at T = 5 checks the dwell handling of the two methods against
    each other (an independent formulation of the same constraints).
    """
    st = MPCSettings(horizon=5, min_dwell=3, mip_gap=1e-9)
    pr = MPCProblem(DEFAULT, st, 0.095, 0.0, (np.zeros(4, dtype=int),))
    res = SearchSolver(DEFAULT, st, grid=(9, 11, 5)).solve(pr)
    mip = make_solver("highs-hull", DEFAULT, st).solve(pr)
    assert res.status == "optimal" and mip.status == "optimal", (res.status, mip.status)
    assert res.objective == pytest.approx(mip.objective, abs=5e-7)
    # the dwell binds: the optimum is above the unconstrained T = 5 one (2.507363, notes)
    assert res.objective > 2.507363 + 1e-3
    ev = evaluate_plan(pr, [tuple(p) for p in mip.plan])
    assert ev.feasible and ev.objective == pytest.approx(mip.objective, rel=1e-9)


def test_default_actuator_two_steps_against_enumeration() -> None:
    rng = np.random.default_rng(5)
    st = MPCSettings(horizon=2, mip_gap=1e-9)
    solver = SearchSolver(DEFAULT, st, grid=GRID)
    for _ in range(3):
        pr = random_problem(DEFAULT, st, rng, x_range=(0.085, 0.098), v_range=(-0.05, 0.05))
        check_against_oracle(solver, pr)


# --- random problems against enumeration -----------------------------------------------------
@pytest.mark.parametrize("cost", ["l1", "quadratic"])
@pytest.mark.parametrize("pullout", [True, False])
@pytest.mark.parametrize("dwell", [1, 3])
def test_two_units_horizon3(cost: str, pullout: bool, dwell: int) -> None:
    rng = np.random.default_rng(zlib.crc32(f"{cost}-{pullout}-{dwell}".encode()))
    model = two_units()
    st = small_settings(horizon=3, cost=cost, pullout=pullout, min_dwell=dwell)
    solver = SearchSolver(model, st, grid=GRID)
    for _ in range(4):
        check_against_oracle(solver, random_problem(model, st, rng))


def test_no_dwell_constraint_even_when_the_previous_pattern_was_just_applied() -> None:
    """min_dwell = 1 is no constraint (evaluate_plan), also with held = 0: the search used to
    forbid any change at step 0 then (and the oracle shared the mistake)."""
    model = two_units()
    st = small_settings(horizon=2)
    solver = SearchSolver(model, st, grid=GRID)
    pr = MPCProblem(model, st, 0.045, 0.0, (np.array([6, 6]),), held=0)
    res = solver.solve(pr)
    held_long = solver.solve(MPCProblem(model, st, 0.045, 0.0, (np.array([6, 6]),)))
    assert res.status == "optimal" and res.objective == pytest.approx(held_long.objective,
                                                                      rel=1e-12)
    assert not np.array_equal(res.plan[0, 0], [6, 6])  # it does change at once
    check_against_oracle(solver, pr)


def test_two_units_horizon4_and_variants() -> None:
    rng = np.random.default_rng(11)
    model = two_units()
    st = small_settings(horizon=4, max_level=9)
    solver = SearchSolver(model, st, grid=GRID)
    plain = SearchSolver(model, st, cuts=False, dominance=False)
    for _ in range(2):
        pr = random_problem(model, st, rng, disturbance=0.3)
        check_against_oracle(solver, pr)
        check_against_oracle(plain, pr)


def test_four_units_horizon2_quadratic_with_dwell() -> None:
    rng = np.random.default_rng(3)
    st = MPCSettings(horizon=2, cost="quadratic", min_dwell=2, mip_gap=1e-9)
    solver = SearchSolver(DEFAULT, st, grid=GRID)
    for _ in range(3):
        check_against_oracle(solver, random_problem(DEFAULT, st, rng, (0.085, 0.098)))


@pytest.mark.parametrize("cost", ["l1", "quadratic"])
def test_failed_motor_units(cost: str) -> None:
    rng = np.random.default_rng(7)
    model = failed_units()
    st = small_settings(horizon=3, cost=cost)
    solver = SearchSolver(model, st, grid=GRID)
    for _ in range(3):
        pr = random_problem(model, st, rng)
        check_against_oracle(solver, pr)
        res = solver.solve(pr)
        healthy = model.chains[0].n_healthy
        assert np.all(res.plan[:, 0, :] <= healthy)  # never beyond the failed mask


@pytest.mark.parametrize("dwell", [1, 2])
def test_antagonistic_pair(dwell: int) -> None:
    rng = np.random.default_rng(13 + dwell)
    model = antagonistic()
    st = MPCSettings(horizon=3, reference=0.046, x_min=0.041, x_max=0.051, min_dwell=dwell,
                     mip_gap=1e-9)
    solver = SearchSolver(model, st, grid=GRID)
    for _ in range(3):
        check_against_oracle(solver, random_problem(model, st, rng, (0.043, 0.049)))


def test_time_varying_reference() -> None:
    rng = np.random.default_rng(17)
    model = two_units()
    st = small_settings(horizon=3)
    solver = SearchSolver(model, st, grid=GRID)
    for _ in range(3):
        base = random_problem(model, st, rng)
        ref = rng.uniform(0.043, 0.048, size=3)
        pr = MPCProblem(model, st, base.x0, base.v0, base.previous, held=base.held, reference=ref)
        check_against_oracle(solver, pr)


# --- infeasibility, limits, warm start ----------------------------------------------------------
def test_infeasible_reports_the_cause() -> None:
    model = two_units()
    st = small_settings(horizon=3)
    pr = MPCProblem(model, st, 0.0515, 0.5, (np.zeros(2, dtype=int),))  # flies past x_max
    opt, _ = enumerate_problem(pr)
    assert not np.isfinite(opt)
    res = SearchSolver(model, st, grid=GRID).solve(pr)
    assert res.status == "infeasible" and res.plan.shape[0] == 0
    assert "position bounds" in res.message
    assert res.to_dict()["status"] == "infeasible"


def test_dwell_with_a_disallowed_previous_pattern_is_infeasible() -> None:
    model = two_units()
    st = small_settings(horizon=2, min_dwell=3, max_level=4)
    pr = MPCProblem(model, st, 0.045, 0.0, (np.array([6, 6]),), held=1)
    assert not np.isfinite(enumerate_problem(pr)[0])
    res = SearchSolver(model, st, grid=GRID).solve(pr)
    assert res.status == "infeasible" and "dwell" in res.message


def test_node_limit_returns_best_plan_with_honest_gap() -> None:
    st = MPCSettings(horizon=6)
    pr = MPCProblem(DEFAULT, st, 0.095, 0.0, (np.zeros(4, dtype=int),))
    full = SearchSolver(DEFAULT, st).solve(pr)
    # one dive takes T = 6 expansions: the limit stops right after the first incumbent
    res = SearchSolver(DEFAULT, st, node_limit=10).solve(pr)
    assert full.nodes > 10
    assert res.status == "node_limit" and res.nodes <= 10
    assert "node limit" in res.message
    assert res.plan.shape[0] == 6
    ev = evaluate_plan(pr, [tuple(p) for p in res.plan])
    assert ev.feasible and ev.objective == pytest.approx(res.objective, rel=1e-12)
    assert res.objective >= full.objective - 1e-9
    assert res.bound <= full.objective + 1e-9
    assert res.gap == pytest.approx((res.objective - res.bound) / res.objective)


def test_warm_start_is_the_first_incumbent() -> None:
    rng = np.random.default_rng(23)
    model = two_units()
    st = small_settings(horizon=4)
    solver = SearchSolver(model, st, grid=GRID)
    pr = random_problem(model, st, rng)
    best = solver.solve(pr)
    # starting from the optimum, the search only has to prove it: never more nodes
    again = solver.solve(pr, warm_start=best.plan)
    assert again.objective == pytest.approx(best.objective, rel=1e-12)
    assert again.nodes <= best.nodes
    # an infeasible warm start is ignored
    bad = np.full_like(best.plan, 6)
    assert solver.solve(pr, warm_start=bad).objective == pytest.approx(best.objective, rel=1e-12)


# --- the bounds themselves ------------------------------------------------------------------------
@pytest.mark.parametrize("cost", ["l1", "quadratic"])
def test_tail_relaxation_is_a_lower_bound(cost: str) -> None:
    """V_k(theta) <= the optimum of the k-step problem, for LP and cuts (every child, k = 2)."""
    rng = np.random.default_rng(29)
    model = two_units()
    st = small_settings(horizon=3, cost=cost)
    solver = SearchSolver(model, st, grid=GRID)
    pats = solver.tables.patterns[0]
    hull = chain_hull(model.chains[0], pats, model.load, 0, st.x_min, st.x_max, st.pullout)
    aug = chain_hull(model.chains[0], pats, model.load, 0, st.x_min, st.x_max, st.pullout,
                     error=(cost, st.reference, st.reference))
    lp = TailRelaxation(model, st, [hull], 2, aug_hulls=[aug])
    cuts = solver._cut_tables[(st.reference, st.reference)]
    sub = MPCSettings(**{**st.__dict__, "horizon": 2})
    n_checked = 0
    for _ in range(12):
        x = float(rng.uniform(0.041, 0.049))
        v = float(rng.uniform(-0.05, 0.05))
        p = pats[rng.integers(len(pats))]
        pr = MPCProblem(model, sub, x, v, (p,))
        opt, _ = enumerate_problem(pr)
        theta = np.array([x, v, p.sum(), st.reference, st.reference, 0.0])
        val, _ = lp.value(theta)
        if np.isfinite(opt):
            assert val <= opt + 1e-7
            assert cuts.evaluate(2, theta) <= opt + 1e-7
            n_checked += 1
    assert n_checked >= 6


def test_make_solver_and_bad_input() -> None:
    st = MPCSettings(horizon=2)
    assert make_solver("search", DEFAULT, st).name == "search"
    with pytest.raises(ValueError, match="solver"):
        make_solver("no-such-solver", DEFAULT, st)
    with pytest.raises(TypeError):
        make_solver("search", DEFAULT, st, bogus=1)
    other = MPCSettings(horizon=3)
    pr = MPCProblem(DEFAULT, other, 0.09, 0.0, (np.zeros(4, dtype=int),))
    with pytest.raises(ValueError, match="settings"):
        SearchSolver(DEFAULT, st).solve(pr)
    with pytest.raises(ValueError, match="horizon"):
        MPCSettings(horizon=0)
    with pytest.raises(ValueError, match="contradictory"):
        MPCSettings(x_min=0.1, x_max=0.09)
    for bad in (1.0, 0.0759, 0.1001):
        with pytest.raises(ValueError, match=r"reference = .* \[x_min, x_max\] = \[0.076, 0.1\]"):
            MPCSettings(reference=bad)
    assert MPCSettings(reference=0.076).reference == 0.076  # the bounds themselves are allowed


def test_a_deadline_stops_the_search_with_its_incumbent_and_an_honest_gap() -> None:
    """``solve(deadline=)``: a deadline already past stops the search at its first clock read
    with the incumbent it has (priced exactly, its gap against its own bound); a deadline far
    ahead changes nothing (the same plan, objective and node count as without one)."""
    import time

    st = MPCSettings(horizon=6)
    pr = MPCProblem(DEFAULT, st, 0.095, 0.0, (np.zeros(4, dtype=int),))
    solver = SearchSolver(DEFAULT, st)
    full = solver.solve(pr)
    late = solver.solve(pr, deadline=time.perf_counter() - 1.0)
    assert late.status == "time_limit" and late.nodes < full.nodes
    assert late.plan.shape[0] == 6  # the first incumbent (cheap plans) is in before the search
    ev = evaluate_plan(pr, [tuple(p) for p in late.plan])
    assert ev.feasible and ev.objective == pytest.approx(late.objective, rel=1e-12)
    assert late.objective >= full.objective - 1e-9 and late.bound <= full.objective + 1e-9
    assert late.gap == pytest.approx((late.objective - late.bound) / late.objective)
    ahead = solver.solve(pr, deadline=time.perf_counter() + 600.0)
    assert ahead.status == full.status and ahead.nodes == full.nodes
    assert ahead.objective == full.objective and np.array_equal(ahead.plan, full.plan)
