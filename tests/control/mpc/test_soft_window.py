"""The soft position window: an exact penalty ordered before the cost.

Known answers: the hard search wherever the hard problem is feasible (same plan, same cost), and
the independent brute force ``_oracle.enumerate_soft`` (least violation, then least cost) at
T <= 3, including states from which no plan keeps the window; the reference evaluator
``evaluate_plan`` prices every plan; the closed loop with the unreachable reference of the paper's
Fig. 12 (-1.5 N) never falls back.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import pytest
from _oracle import enumerate_problem, enumerate_soft

from dma_opt.control.mpc import make_solver
from dma_opt.control.mpc.problem import (
    MPCProblem,
    MPCSettings,
    evaluate_plan,
    window_violation,
)
from dma_opt.control.mpc.search import SearchSolver
from dma_opt.errors import ParameterError
from dma_opt.model import Chain, UnitParams, default_chain
from dma_opt.model.loads import AntagonisticLoad, HangingLoad, ReturnSpringLoad
from dma_opt.model.prediction import PredictionModel

GRID = (5, 7, 3)


def _return() -> PredictionModel:
    return PredictionModel(default_chain(2), ReturnSpringLoad(return_length=0.060), 0.01)


def _failed() -> PredictionModel:
    u = UnitParams()
    uf = UnitParams(failed=(True, False, False, True, False, False))
    return PredictionModel(Chain([u, uf]), ReturnSpringLoad(return_length=0.060), 0.01)


def _antagonistic() -> PredictionModel:
    ch = Chain(UnitParams(n_motor_units=3), n_units=2)
    return PredictionModel([ch, ch], AntagonisticLoad(mass=0.5, fixture_distance=0.092), 0.01)


def _hanging() -> PredictionModel:
    return PredictionModel(default_chain(2), HangingLoad(mass=0.1), 0.01)


# (model, reference, x_min, x_max) per load; windows where all of them are reachable at rest
LOADS = {
    "return": (_return, 0.045, 0.038, 0.052),
    "failed": (_failed, 0.045, 0.038, 0.052),
    "antagonistic": (_antagonistic, 0.046, 0.041, 0.051),
    "hanging": (_hanging, 0.045, 0.040, 0.050),
}


def _settings(load: str, **kw) -> MPCSettings:
    _, ref, lo, hi = LOADS[load]
    base = {"reference": ref, "x_min": lo, "x_max": hi, "mip_gap": 1e-9}
    base.update(kw)
    return MPCSettings(**base)


def _problem(model, st, rng, fast: bool, disturbance: float = 0.0) -> MPCProblem:
    """A random state; ``fast``: near a bound and moving towards it (often no plan keeps the
    window), sometimes already outside it."""
    lo, hi, w = st.x_min, st.x_max, st.x_max - st.x_min
    if fast:
        if rng.random() < 0.5:
            x0, v0 = rng.uniform(hi - 0.2 * w, hi + 0.05 * w), rng.uniform(0.15, 0.5)
        else:
            x0, v0 = rng.uniform(lo - 0.05 * w, lo + 0.2 * w), rng.uniform(-0.5, -0.15)
    else:
        x0, v0 = rng.uniform(lo + 0.2 * w, hi - 0.2 * w), rng.uniform(-0.05, 0.05)
    prev = tuple(np.array([rng.integers(0, u.n_healthy + 1) for u in c.units])
                 for c in model.chains)
    if fast and rng.random() < 0.7:  # mostly all off: a held pattern that pulls out is no test
        prev = tuple(np.zeros(c.n_units, dtype=np.int64) for c in model.chains)
    return MPCProblem(model, st, float(x0), float(v0), prev, held=int(rng.integers(0, 4)),
                      disturbance=disturbance)


def test_window_setting_is_validated() -> None:
    with pytest.raises(ParameterError, match="window must be 'hard' or 'soft' but is 'elastic'"):
        MPCSettings(window="elastic")


def test_window_violation_hand_value() -> None:
    """0.5 mm above, inside, 1 mm below: 1.5 mm (less 2e-12 of dead zone)."""
    v = window_violation([0.1005, 0.09, 0.075], 0.076, 0.100)
    assert v == pytest.approx(0.0015 - 2e-12, abs=1e-15)
    assert window_violation([0.076, 0.100 + 5e-13], 0.076, 0.100) == 0.0


@pytest.mark.parametrize("load", ["return", "antagonistic", "hanging"])
@pytest.mark.parametrize("cost", ["l1", "quadratic"])
@pytest.mark.parametrize("dwell", [1, 2, 3])
def test_soft_equals_hard_where_the_hard_problem_is_feasible(load: str, cost: str,
                                                             dwell: int) -> None:
    model = LOADS[load][0]()
    hard = _settings(load, horizon=3, cost=cost, min_dwell=dwell)
    soft = dataclasses.replace(hard, window="soft")
    sh = SearchSolver(model, hard, grid=GRID)
    ss = SearchSolver(model, soft, grid=GRID)
    rng = np.random.default_rng(zlib.crc32(f"soft=hard {load} {cost} {dwell}".encode()))
    n_feasible = 0
    for i in range(6):
        ph = _problem(model, hard, rng, fast=i == 5)
        ps = dataclasses.replace(ph, settings=soft)
        rh = sh.solve(ph)
        if rh.status != "optimal":
            continue
        n_feasible += 1
        rs = ss.solve(ps)
        assert rs.status == "optimal", (rs.status, rs.message)
        assert rs.window_violation == 0.0
        assert rs.objective == rh.objective
        np.testing.assert_array_equal(rs.plan, rh.plan)
        ev = evaluate_plan(ps, [tuple(p) for p in rs.plan])
        assert ev.feasible and ev.window_violation == 0.0
        assert ev.objective == pytest.approx(rs.objective, rel=1e-9)
    assert n_feasible >= 3


def _check_soft_against_oracle(solver, problem) -> str:
    opt, vio, _ = enumerate_soft(problem)
    res = solver.solve(problem)
    # the reachable intervals bound the violation of every plan from below
    assert solver.reachability(problem) <= (vio if np.isfinite(vio) else np.inf)
    if not np.isfinite(opt):
        assert res.status == "infeasible", (res.status, res.message)
        assert res.plan.shape[0] == 0
        return "infeasible"
    assert res.window_violation == pytest.approx(vio, rel=1e-9, abs=1e-12)
    assert res.objective == pytest.approx(opt, rel=1e-6, abs=1e-12)
    assert res.bound <= opt + 1e-9 * max(1.0, abs(opt))
    ev = evaluate_plan(problem, [tuple(p) for p in res.plan])
    assert ev.feasible, ev.violation  # pull-out and the dwell stay hard
    assert ev.objective == pytest.approx(res.objective, rel=1e-9, abs=1e-12)
    assert ev.window_violation == pytest.approx(res.window_violation, rel=1e-9, abs=1e-15)
    if vio > 0:
        assert res.status == "window_violated", (res.status, res.message)
        assert "window violated" in res.message
        hard = dataclasses.replace(problem, settings=dataclasses.replace(problem.settings,
                                                                         window="hard"))
        assert not np.isfinite(enumerate_problem(hard)[0])  # the hard problem is infeasible
        return "violated"
    assert res.status == "optimal"
    return "optimal"


@pytest.mark.parametrize("load", ["return", "failed", "antagonistic", "hanging"])
@pytest.mark.parametrize("cost", ["l1", "quadratic"])
@pytest.mark.parametrize("dwell", [1, 3])
def test_soft_optimum_equals_enumeration(load: str, cost: str, dwell: int) -> None:
    model = LOADS[load][0]()
    T = 2 if load == "antagonistic" else 3
    st = _settings(load, horizon=T, cost=cost, min_dwell=dwell, window="soft")
    solver = SearchSolver(model, st, grid=GRID)
    rng = np.random.default_rng(zlib.crc32(f"soft-enum {load} {cost} {dwell}".encode()))
    seen = []
    for i in range(8):
        seen.append(_check_soft_against_oracle(solver, _problem(model, st, rng, fast=i % 4 != 0)))
    assert seen.count("violated") >= 2, seen  # the interesting case is exercised


def test_soft_with_a_disturbance_and_a_start_outside_the_window() -> None:
    """x0 below the window, a downward disturbance: the least-violating plan, by enumeration."""
    model = _return()
    st = _settings("return", horizon=3, min_dwell=2, window="soft")
    solver = SearchSolver(model, st, grid=GRID)
    for x0, v0, d in [(0.0375, -0.05, -0.3), (0.0525, 0.3, 0.2), (0.039, -0.4, 0.0)]:
        pr = MPCProblem(model, st, x0, v0, (np.array([0, 0]),), held=1, disturbance=d)
        assert _check_soft_against_oracle(solver, pr) == "violated"


def test_soft_warm_start_and_node_limit_keep_a_plan() -> None:
    """A node limit of one: still a plan (the first dive), its violation honest."""
    model = _return()
    st = _settings("return", horizon=3, window="soft")
    pr = MPCProblem(model, st, 0.0515, 0.5, (np.array([0, 0]),))
    full = SearchSolver(model, st, grid=GRID).solve(pr)
    assert full.status == "window_violated"
    res = SearchSolver(model, st, grid=GRID, node_limit=1).solve(pr)
    assert res.plan.shape[0] == 3
    ev = evaluate_plan(pr, [tuple(p) for p in res.plan])
    assert ev.window_violation == pytest.approx(res.window_violation, abs=1e-15)
    assert res.window_violation >= full.window_violation - 1e-12
    warm = SearchSolver(model, st, grid=GRID).solve(pr, warm_start=full.plan)
    assert warm.objective == pytest.approx(full.objective, rel=1e-9)


def test_mip_backends_refuse_the_soft_window() -> None:
    st = _settings("return", horizon=2, window="soft")
    with pytest.raises(ParameterError, match="soft window is solved by the 'search' solver"):
        make_solver("highs-hull", _return(), st)


def test_closed_loop_unreachable_reference_never_falls_back() -> None:
    """The situation of Fig. 12 (a -1.5 N disturbance; the reference needs a push a tension-only
    chain cannot give), on two units: the hard window makes the MPC infeasible on some steps (a
    fallback each); the soft window never falls back."""
    from dma_opt.control.mpc import make_mpc
    from dma_opt.sim.closed_loop import run_closed_loop
    from dma_opt.studies.mpc_study import default_settings

    chain = default_chain(2)
    load = ReturnSpringLoad(return_length=0.060)
    out = {}
    for window in ("hard", "soft"):
        st = default_settings(0.045, 5, None, x_min=0.038, x_max=0.052, window=window)
        ctl = make_mpc((chain,), load, st)
        run_closed_loop((chain,), load, ctl, 0.050, 0.0, 0.6, disturbance=-1.5, sample_dt=1e-3)
        out[window] = ctl.records.to_frame()
    hard, soft = out["hard"], out["soft"]
    assert (hard.status == "infeasible").sum() > 0  # the hard window cannot be kept
    assert (hard.fallback != "").sum() == (hard.status == "infeasible").sum()
    assert (soft.fallback == "").all()
    assert set(soft.status) <= {"optimal", "window_violated"}
    assert (soft.status == "window_violated").sum() > 0
