"""The search on hard instances: the cheap first incumbent, the cutoff and fast infeasibility.

Known answers: exhaustive enumeration (``_oracle``) at short horizons, the reference evaluator
``evaluate_plan``, a hand-computed cost bound, and the physics of a tension-only chain.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from _oracle import enumerate_problem

from dma_opt.control.mpc.bounds import plan_cost_bound
from dma_opt.control.mpc.problem import MPCProblem, MPCSettings, evaluate_plan
from dma_opt.control.mpc.search import SearchSolver
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.pattern_sets import chain_patterns
from dma_opt.model.prediction import PredictionModel

GRID = (5, 7, 3)


def _model() -> PredictionModel:
    return PredictionModel(default_chain(2), ReturnSpringLoad(return_length=0.060), 0.01)


def _settings(**kw) -> MPCSettings:
    base = {"reference": 0.045, "x_min": 0.038, "x_max": 0.052, "mip_gap": 1e-9}
    base.update(kw)
    return MPCSettings(**base)


def test_plan_cost_bound_hand_value() -> None:
    """T = 2, l1: per step q_x max(x_max - r, r - x_min) + q_v |v|max + r_l L + r_t tog."""
    st = _settings(horizon=2)
    ref = np.array([0.045, 0.045])
    got = plan_cost_bound(st, 0.01, 0.050, 0.0, ref, max_level=12, max_toggles=12)
    ex = max(0.052 - 0.045, 0.045 - 0.038)  # 0.007
    v1 = (0.052 - 0.038) / 0.01  # x0 inside the window
    hand = 2 * 100 * ex + 2 * 1.0 * v1 + 2 * (0.01 * 12 + 0.01 * 12)
    assert got == pytest.approx(hand, rel=1e-8)
    assert got > hand
    # with an acceleration bound a = 4 m/s^2 from rest: |v_1| <= 0.04, |v_2| <= 0.08 m/s
    got_a = plan_cost_bound(st, 0.01, 0.050, 0.0, ref, 12, 12, max_accel=4.0)
    assert got_a == pytest.approx(hand - 2 * v1 + 0.04 + 0.08, rel=1e-8)


@pytest.mark.parametrize("dwell", [1, 3])
def test_plan_cost_bound_exceeds_every_feasible_plan(dwell: int) -> None:
    """Random plans at T = 3 (dwell 3: constant plans): every feasible one costs less."""
    model = _model()
    st = _settings(horizon=3, min_dwell=dwell)
    pats = chain_patterns(model.chains[0], None)
    solver = SearchSolver(model, st, cuts=False)
    rng = np.random.default_rng(zlib.crc32(b"cutoff") + dwell)
    n_feasible = 0
    for _ in range(400):
        pr = MPCProblem(model, st, float(rng.uniform(0.040, 0.050)),
                        float(rng.uniform(-0.3, 0.3)), (pats[rng.integers(len(pats))],),
                        held=int(rng.integers(3, 6)))
        if dwell == 1:
            plan = [pats[rng.integers(len(pats))] for _ in range(3)]
        else:  # one change at step 0 (allowed: held >= 3), then held
            plan = [pats[rng.integers(len(pats))]] * 3
        ev = evaluate_plan(pr, plan)
        cut = solver.cutoff(pr)
        if ev.feasible:
            n_feasible += 1
            assert ev.objective < cut
    assert n_feasible >= 20  # the property was exercised


def _doomed(T: int, dwell: int = 3) -> MPCProblem:
    """The -1.5 N closed loop's state (results/mpc): 84 mm, -178 mm/s, d = -1.06 N, all off.

    The return spring (100 N/m to 100 mm) and the disturbance leave about 1 N to stop the mass;
    a tension-only chain can only pull it further down, so every plan leaves [76, 100] mm."""
    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    st = MPCSettings(horizon=T, min_dwell=dwell, time_limit=30.0)
    return MPCProblem(model, st, 0.083724, -0.177522, (np.zeros(4, dtype=int),), held=4,
                      disturbance=-1.0575)


def test_deep_infeasibility_is_proven_in_few_nodes() -> None:
    """The relaxation and the cutoff prove at once what took 273,000 nodes (2 s) before; the
    reachable intervals prove it before any node."""
    pr = _doomed(10)
    fast = SearchSolver(pr.model, pr.settings, reachability=False).solve(pr)
    assert fast.status == "infeasible" and fast.nodes <= 50
    assert "position bounds" in fast.message and "relaxation" in fast.message
    reach = SearchSolver(pr.model, pr.settings)
    first = reach.solve(pr)
    assert first.status == "infeasible" and first.nodes == 0
    assert "reachable intervals" in first.message and reach.reachability(pr) > 0
    # the same verdict by the search without cuts, cutoff, cheap incumbent or reachability (a
    # plain enumeration with pruning by the exact prefix cost only; the oracle is too slow at
    # T = 10)
    plain = SearchSolver(pr.model, pr.settings, cuts=False, first_incumbent=False,
                         reachability=False)
    slow = plain.solve(pr)
    assert slow.status == "infeasible" and slow.nodes > 100 * max(fast.nodes, 1)


@pytest.mark.parametrize("T, dwell", [(2, 1), (2, 3), (3, 3)])
def test_infeasibility_agrees_with_enumeration(T: int, dwell: int) -> None:
    """Short horizons of the doomed state, and a faster one: verdicts and optima as enumerated."""
    from _enumerate import enumerate_optimum

    faster = _doomed(T, dwell)
    faster = MPCProblem(faster.model, faster.settings, 0.0790, -0.40, faster.previous, held=4,
                        disturbance=faster.disturbance)
    verdicts = []
    for pr in (_doomed(T, dwell), faster):
        res = SearchSolver(pr.model, pr.settings, grid=GRID).solve(pr)
        opt, _ = enumerate_optimum(pr, max_sequences=10_000_000)
        verdicts.append(res.status)
        assert (res.status == "infeasible") == (not np.isfinite(opt))
        if np.isfinite(opt):
            assert res.objective == pytest.approx(opt, rel=1e-6)
    assert verdicts[1] == "infeasible"  # 0.4 m/s, 3 mm above the bound: no plan at all


def test_node_limit_one_still_returns_a_feasible_plan() -> None:
    """A solve stopped at once has the cheap incumbent: feasible, priced exactly, honest gap."""
    model = _model()
    st = _settings(horizon=6, min_dwell=3)
    solver = SearchSolver(model, st, grid=GRID, node_limit=1)
    exact = SearchSolver(model, st, grid=GRID)
    rng = np.random.default_rng(zlib.crc32(b"first incumbent"))
    pats = chain_patterns(model.chains[0], None)
    n_plans = 0
    for _ in range(10):
        pr = MPCProblem(model, st, float(rng.uniform(0.042, 0.048)),
                        float(rng.uniform(-0.03, 0.03)), (pats[rng.integers(len(pats))],),
                        held=int(rng.integers(1, 4)))
        ref = exact.solve(pr)
        res = solver.solve(pr)
        if ref.status == "infeasible":
            assert res.plan.shape[0] == 0
            continue
        assert res.status in ("node_limit", "optimal") and res.plan.shape[0] == 6
        n_plans += 1
        ev = evaluate_plan(pr, [p[0] for p in res.plan])
        assert ev.feasible and ev.objective == pytest.approx(res.objective, rel=1e-12)
        assert res.objective >= ref.objective - 1e-12
        assert res.bound <= ref.objective + 1e-9  # the reported bound is a true lower bound
    assert n_plans >= 5


def test_without_first_incumbent_a_stopped_solve_has_no_plan() -> None:
    """The comparison switch: node limit 1 and no cheap incumbent leaves no plan (as before)."""
    model = _model()
    st = _settings(horizon=6, min_dwell=3)
    pr = MPCProblem(model, st, 0.046, 0.0, (np.zeros(2, dtype=int),))
    res = SearchSolver(model, st, grid=GRID, node_limit=1, first_incumbent=False).solve(pr)
    assert res.status == "node_limit" and res.plan.shape[0] == 0 and res.objective == np.inf


@pytest.mark.parametrize("dwell", [1, 3])
def test_cutoff_and_first_incumbent_keep_the_optimum(dwell: int) -> None:
    """Random instances at T = 3, disturbed: same optimum as enumeration, bound below it."""
    rng = np.random.default_rng(zlib.crc32(b"hard") + dwell)
    for d in (0.0, 0.4, -0.4):
        model = _model()
        st = _settings(horizon=3, min_dwell=dwell)
        solver = SearchSolver(model, st, grid=GRID)
        pats = chain_patterns(model.chains[0], None)
        for _ in range(4):
            pr = MPCProblem(model, st, float(rng.uniform(0.039, 0.051)),
                            float(rng.uniform(-0.2, 0.2)), (pats[rng.integers(len(pats))],),
                            held=int(rng.integers(0, 4)), disturbance=d)
            res = solver.solve(pr)
            opt, _ = enumerate_problem(pr)
            if not np.isfinite(opt):
                assert res.status == "infeasible"
                continue
            assert res.status == "optimal"
            assert res.objective == pytest.approx(opt, rel=1e-6)
            assert res.bound <= opt + 1e-9


@pytest.mark.parametrize("dwell", [1, 3])
def test_beam_incumbent_keeps_the_optimum_and_is_feasible(dwell: int) -> None:
    """The beam-search first incumbent (``beam_width``): same optimum as enumeration at T = 3;
    a solve stopped at once returns the beam's plan, feasible and priced exactly, never below
    the optimum (failed motor units too: ordered patterns)."""
    from test_search import failed_units

    rng = np.random.default_rng(zlib.crc32(b"beam") + dwell)
    for model in (_model(), failed_units()):
        st = _settings(horizon=3, min_dwell=dwell)
        solver = SearchSolver(model, st, grid=GRID, beam_width=4)
        stopped = SearchSolver(model, st, grid=GRID, beam_width=4, node_limit=1,
                               first_incumbent=False)
        pats = chain_patterns(model.chains[0], None)
        n_plans = 0
        for d in (0.0, 0.4, -0.4):
            for _ in range(3):
                pr = MPCProblem(model, st, float(rng.uniform(0.039, 0.051)),
                                float(rng.uniform(-0.2, 0.2)), (pats[rng.integers(len(pats))],),
                                held=int(rng.integers(0, 4)), disturbance=d)
                opt, _ = enumerate_problem(pr)
                res = solver.solve(pr)
                if not np.isfinite(opt):
                    assert res.status == "infeasible"
                    continue
                assert res.status == "optimal"
                assert res.objective == pytest.approx(opt, rel=1e-6)
                first = stopped.solve(pr)
                if first.plan.shape[0] == 0:
                    continue
                n_plans += 1
                ev = evaluate_plan(pr, [p[0] for p in first.plan])
                assert ev.feasible and ev.objective == pytest.approx(first.objective, rel=1e-12)
                assert first.objective >= opt - 1e-12
        assert n_plans >= 3


def test_beam_width_is_validated() -> None:
    with pytest.raises(ValueError, match="beam_width"):
        SearchSolver(_model(), _settings(horizon=2), grid=GRID, beam_width=-1)


@pytest.mark.parametrize(("T", "dwell"), [(3, 2), (3, 3), (4, 3)])
def test_hold_lookahead_keeps_the_optimum(T: int, dwell: int) -> None:
    """The bound that prices the holds the dwell forces after a child: same optimum as
    enumeration and as the search without it, never more nodes, a true lower bound."""
    model = _model()
    st = _settings(horizon=T, min_dwell=dwell)
    on = SearchSolver(model, st, grid=GRID)
    off = SearchSolver(model, st, grid=GRID, hold_lookahead=False)
    pats = chain_patterns(model.chains[0], None)
    rng = np.random.default_rng(zlib.crc32(b"hold") + 10 * T + dwell)
    n_opt = 0
    for d in (0.0, 0.4, -0.4):
        for _ in range(3):
            pr = MPCProblem(model, st, float(rng.uniform(0.040, 0.050)),
                            float(rng.uniform(-0.15, 0.15)), (pats[rng.integers(len(pats))],),
                            held=int(rng.integers(0, 4)), disturbance=d)
            opt, _ = enumerate_problem(pr)
            a, b = on.solve(pr), off.solve(pr)
            if not np.isfinite(opt):
                assert a.status == b.status == "infeasible"
                continue
            n_opt += 1
            assert a.status == b.status == "optimal"
            assert a.objective == pytest.approx(opt, rel=1e-7)
            assert b.objective == pytest.approx(opt, rel=1e-7)
            assert a.bound <= opt + 1e-9
            assert a.nodes <= b.nodes
    assert n_opt >= 3
