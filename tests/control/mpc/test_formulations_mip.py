"""The solver-neutral MIP builder: unit segments by hand, exactness of the formulation on given
plans (no solver), the known optima of the default actuator, and agreement between formulations."""

from __future__ import annotations

import numpy as np
import pytest
from _enumerate import enumerate_optimum
from _mipcases import antagonistic_model, hetero_model, settings, small_model

from dma_opt.control.mpc.backends import BACKENDS
from dma_opt.control.mpc.formulations import FORMULATIONS, MIPFormulation, unit_segments
from dma_opt.control.mpc.problem import MPCProblem, MPCSettings, evaluate_plan
from dma_opt.errors import ParameterError
from dma_opt.model import Chain, UnitParams, default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.pattern_sets import chain_patterns
from dma_opt.model.prediction import PredictionModel

try:
    import pyscipopt  # noqa: F401

    HAVE_SCIP = True
except ImportError:  # the miqp extra is optional; SCIP then drops out of the comparison
    HAVE_SCIP = False


def test_unit_segments_by_hand() -> None:
    """Default unit, two of six active: f = 105 (2 max(0, l - 0.019) + 4 max(0, l - 0.023))."""
    us = unit_segments(UnitParams(), 2)
    assert np.allclose(us.rest, [0.019, 0.023])
    assert np.allclose(us.force, [0.0, 2 * 105 * 0.004])  # 0.84 N at the stops
    assert np.allclose(us.stiffness, [210.0, 630.0])
    lam = 0.019 + 0.5 / 105  # an active lobe holds 0.5 N
    assert us.fmax == pytest.approx(2 * 0.5 + 4 * 105 * (lam - 0.023), rel=1e-12)
    off = unit_segments(UnitParams(), 0)
    assert np.allclose(off.rest, [0.023]) and off.fmax == np.inf
    full = unit_segments(UnitParams(), 6)
    assert np.allclose(full.rest, [0.019]) and np.allclose(full.stiffness, [630.0])
    assert full.fmax == pytest.approx(6 * 0.5, rel=1e-12)
    # failed motor units: the healthy ones are switched on, failed lobes stay on their stops
    u = UnitParams(n_motor_units=4, stiffness=(100.0, 90.0, 110.0, 105.0), failed=(True, False, False, True))
    s1 = unit_segments(u, 1)
    assert np.allclose(s1.stiffness, [90.0, 405.0])
    assert s1.length_at(0.0) == pytest.approx(0.019)
    assert s1.length_at(90 * 0.004 + 405 * 0.001) == pytest.approx(0.024)


def _random_feasible_plans(problem: MPCProblem, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Up to n feasible plans: patterns held for a random number of steps, then changed."""
    pats = problem.pattern_sets()
    T, nc = problem.horizon, len(pats)
    out: list[np.ndarray] = []
    for _ in range(300):
        if len(out) == n:
            break
        first = [pats[c][rng.integers(0, len(pats[c]))] for c in range(nc)]
        then = [pats[c][rng.integers(0, len(pats[c]))] for c in range(nc)]
        switch = int(rng.integers(1, T + 1))
        plan = np.stack([np.stack(first if t < switch else then) for t in range(T)])
        if evaluate_plan(problem, [tuple(p) for p in plan]).feasible:
            out.append(plan)
    return out


CONSISTENCY = [(f, cost, plant) for f in FORMULATIONS for cost in ("l1", "quadratic")
               for plant in ("small", "hetero", "antagonistic")]


@pytest.mark.parametrize(("form", "cost", "plant"), CONSISTENCY, ids=["-".join(c) for c in CONSISTENCY])
def test_feasible_plans_are_exact_points_of_the_mip(form: str, cost: str, plant: str) -> None:
    """For feasible plans the builder's solution vector meets every bound and row (1e-9) and its
    objective equals the reference cost: the MIP contains every feasible plan at its exact price."""
    model = {"small": small_model, "hetero": hetero_model, "antagonistic": antagonistic_model}[plant]()
    extra = {"antagonistic": {"x_min": 0.040, "x_max": 0.055, "reference": 0.0475}}.get(plant, {})
    rng = np.random.default_rng(5)
    for kw in ({"min_dwell": 1}, {"min_dwell": 2, "max_level": 7}):
        st = settings(horizon=3, cost=cost, **extra, **kw)
        form_ = MIPFormulation(model, st, form)
        mip = form_.mip
        checked = 0
        for _ in range(4):
            x0 = rng.uniform(0.046, 0.049) if plant == "antagonistic" else rng.uniform(0.041, 0.048)
            prev = tuple(np.array([rng.integers(0, u.n_healthy + 1) for u in c.units]) for c in model.chains)
            problem = MPCProblem(model, st, x0, rng.uniform(-0.03, 0.03), prev, held=int(rng.integers(0, 3)))
            b = form_.bounds(form_.theta(problem))
            for plan in _random_feasible_plans(problem, rng, 2):
                w = form_.start_from_plan(problem, plan)
                assert w is not None
                r = mip.A @ w
                assert np.all(r >= b.row_lb - 1e-9) and np.all(r <= b.row_ub + 1e-9)
                assert np.all(w >= b.col_lb - 1e-9) and np.all(w <= b.col_ub + 1e-9)
                assert np.allclose(w[mip.integer], np.round(w[mip.integer]))
                ev = evaluate_plan(problem, [tuple(p) for p in plan])
                assert mip.c @ w + mip.q @ (w * w) == pytest.approx(ev.objective, rel=1e-9)
                checked += 1
        assert checked >= 4


def test_infeasible_plans_have_no_start() -> None:
    st = settings(horizon=2, min_dwell=3)
    model = small_model()
    form = MIPFormulation(model, st, "hull")
    problem = MPCProblem(model, st, 0.045, 0.0, (np.array([2, 2]),), held=3)
    assert form.start_from_plan(problem, np.array([[[3, 0]], [[0, 0]]])) is None  # dwell broken


# --- known optima of the default actuator (docs/mpc.md reference instance) -------------------------------------------
KNOWN = {1: 0.501100, 2: 1.003793, 3: 1.508491}


@pytest.mark.parametrize("form", FORMULATIONS)
def test_known_optima_default_actuator(form: str) -> None:
    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    for T, value in KNOWN.items():
        st = MPCSettings(horizon=T, mip_gap=1e-7)
        r = BACKENDS[f"highs-{form}"](model, st).solve(MPCProblem(model, st, 0.095, 0.0, (np.zeros(4, dtype=int),)))
        assert r.status == "optimal"
        assert r.objective == pytest.approx(value, abs=1e-6)  # the notes give six decimals


def test_level_cap_against_enumeration() -> None:
    st = settings(horizon=2, max_level=5)
    model = small_model()
    problem = MPCProblem(model, st, 0.0425, 0.02, (np.array([4, 4]),))
    opt, plan = enumerate_optimum(problem)
    assert plan is not None
    for form in FORMULATIONS:
        r = BACKENDS[f"highs-{form}"](model, st).solve(problem)
        assert r.objective == pytest.approx(opt, rel=1e-6)
        assert np.all(r.plan.sum(-1) <= 5)


def test_formulations_agree_on_a_longer_horizon() -> None:
    """Horizon 4 with a dwell of 3: the hull and big-M formulations under two solvers agree with
    each other and with enumeration (the log formulation is compared up to horizon 3 only: it is
    much slower here, see benchmarks/bench_mip.py)."""
    st = settings(horizon=4, min_dwell=3)
    model = small_model()
    problem = MPCProblem(model, st, 0.0435, 0.01, (np.array([3, 2]),), held=3)
    opt, plan = enumerate_optimum(problem)
    assert plan is not None
    objs = []
    names = ["highs-hull", "highs-bigm"] + (["scip-bigm"] if HAVE_SCIP else [])
    for name in names:
        r = BACKENDS[name](model, st).solve(problem)
        assert r.status == "optimal", r.message
        assert evaluate_plan(problem, [tuple(p) for p in r.plan]).feasible
        objs.append(r.objective)
    assert np.allclose(objs, opt, rtol=1e-6, atol=0)


def test_bad_input() -> None:
    model = small_model()
    with pytest.raises(ParameterError, match="formulation must be one of"):
        MIPFormulation(model, settings(horizon=1), "sos2")
    form = MIPFormulation(model, settings(horizon=1), "hull")
    with pytest.raises(ParameterError, match="unknown constraint group"):
        form.bounds(np.zeros(form.n_theta), ("speed",))
    two = Chain(UnitParams(n_motor_units=3), n_units=2)
    three = Chain(UnitParams(n_motor_units=3), n_units=3)
    from dma_opt.model.loads import AntagonisticLoad

    pair = PredictionModel([two, three], AntagonisticLoad(fixture_distance=0.11), 0.01)
    with pytest.raises(ParameterError, match="same number of units"):
        MIPFormulation(pair, settings(horizon=1), "hull")
    with pytest.raises(ParameterError, match="contradictory bounds"):
        MPCSettings(x_min=0.1, x_max=0.05)
    assert len(chain_patterns(default_chain(2))) == 28
