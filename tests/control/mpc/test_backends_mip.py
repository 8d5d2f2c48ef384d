"""Every MIP backend x formulation x cost agrees with exhaustive enumeration (1e-6 relative).

The oracle (``_enumerate.py``) is written independently of the MIP builder; each test builds one
solver and re-solves it for several random states, previous patterns and dwell histories, so the
data update of the built model is exercised too.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from _enumerate import enumerate_optimum
from _mipcases import antagonistic_model, hetero_model, random_problem, settings, small_model

from dma_opt.control.mpc.backends import BACKENDS, available_backends
from dma_opt.control.mpc.problem import MPCProblem, MPCSettings, evaluate_plan
from dma_opt.errors import MissingExtraError, ParameterError
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.prediction import PredictionModel

FORMS = ("hull", "bigm", "log")
VARIANTS = {"plain": {"pullout": True, "min_dwell": 1}, "nopull": {"pullout": False, "min_dwell": 1},
            "dwell3": {"pullout": True, "min_dwell": 3}}
CASES = [(b, f, c, v) for b, costs in (("highs", ("l1",)), ("scip", ("l1", "quadratic")),
                                         ("cvxpy", ("l1", "quadratic")))
         for f in FORMS for c in costs for v in VARIANTS]


def agree(result, problem) -> None:
    opt, plan = enumerate_optimum(problem)
    if plan is None:
        assert result.status == "infeasible", (result.status, result.message)
        assert result.message.startswith("infeasible:")
        assert result.plan.shape[0] == 0 and result.objective == np.inf
        return
    assert result.status == "optimal", (result.status, result.message)
    ev = evaluate_plan(problem, [tuple(p) for p in result.plan])
    assert ev.feasible, ev.violation
    assert ev.objective == pytest.approx(result.objective, rel=1e-12)
    assert result.objective == pytest.approx(opt, rel=1e-6)
    assert result.bound <= result.objective + 1e-12
    assert result.bound == pytest.approx(opt, rel=1e-6)
    assert np.allclose(result.states, ev.states)


@pytest.mark.parametrize(("backend", "form", "cost", "variant"), CASES,
                         ids=["-".join(c) for c in CASES])
def test_matches_enumeration_two_units(backend: str, form: str, cost: str, variant: str) -> None:
    T = 2
    st = settings(horizon=T, cost=cost, **VARIANTS[variant])
    model = small_model()
    solver = BACKENDS[f"{backend}-{form}"](model, st)
    assert solver.name == f"{backend}-{form}"
    rng = np.random.default_rng(zlib.crc32(f"{backend}{form}{cost}{variant}".encode()))
    for _ in range(2):
        problem = random_problem(model, st, rng)
        agree(solver.solve(problem), problem)


@pytest.mark.parametrize(("name", "cost"), [("highs-hull", "l1"), ("highs-bigm", "l1"),
                                            ("highs-log", "l1"), ("scip-bigm", "quadratic")])
def test_two_units_horizon_three_with_dwell(name: str, cost: str) -> None:
    st = settings(horizon=3, cost=cost, min_dwell=2)
    model = small_model()
    solver = BACKENDS[name](model, st)
    rng = np.random.default_rng(3)
    for _ in range(2):
        problem = random_problem(model, st, rng)
        agree(solver.solve(problem), problem)


@pytest.mark.parametrize("name", ["highs-bigm"])
def test_two_units_horizon_four(name: str) -> None:
    st = settings(horizon=4, min_dwell=2)
    model = small_model()
    problem = MPCProblem(model, st, 0.043, 0.02, (np.array([3, 1]),), held=1)
    agree(BACKENDS[name](model, st).solve(problem), problem)


@pytest.mark.parametrize(("name", "cost"), [("highs-hull", "l1"), ("highs-bigm", "l1"),
                                            ("highs-log", "l1"), ("scip-hull", "quadratic")])
def test_four_units_horizon_two(name: str, cost: str) -> None:
    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    st = MPCSettings(horizon=2, cost=cost, mip_gap=1e-9, min_dwell=2)
    problem = MPCProblem(model, st, 0.093, -0.03, (np.array([4, 2, 2, 0]),), held=2)
    agree(BACKENDS[name](model, st).solve(problem), problem)


@pytest.mark.parametrize(("name", "cost"), [("highs-hull", "l1"), ("highs-bigm", "l1"),
                                            ("highs-log", "l1"), ("scip-log", "quadratic")])
def test_antagonistic_pair(name: str, cost: str) -> None:
    model = antagonistic_model()
    st = settings(horizon=2, cost=cost, x_min=0.040, x_max=0.055, reference=0.0475, min_dwell=2)
    solver = BACKENDS[name](model, st)
    rng = np.random.default_rng(7)
    for _ in range(2):
        problem = random_problem(model, st, rng, x_range=(0.045, 0.050))
        agree(solver.solve(problem), problem)


@pytest.mark.parametrize(("name", "cost"), [("highs-hull", "l1"), ("highs-bigm", "l1"),
                                            ("highs-log", "l1"), ("scip-hull", "quadratic")])
def test_heterogeneous_units_with_failed_motor_units(name: str, cost: str) -> None:
    model = hetero_model()
    st = settings(horizon=2, cost=cost)
    solver = BACKENDS[name](model, st)
    rng = np.random.default_rng(11)
    healthy = model.chains[0].n_healthy
    for _ in range(3):
        problem = random_problem(model, st, rng)
        r = solver.solve(problem)
        agree(r, problem)
        assert np.all(r.plan[:, 0, :] <= healthy[None, :])  # never a failed motor unit


def test_disturbance_and_reference_are_data() -> None:
    """One solver, problems whose disturbance and per-step reference differ."""
    st = settings(horizon=3)
    solver = BACKENDS["highs-bigm"](small_model(), st)
    for d, ref in ((0.4, [0.044, 0.045, 0.047]), (-0.3, [0.046, 0.046, 0.043])):
        problem = MPCProblem(small_model(), st, 0.0445, 0.0, (np.array([2, 2]),),
                             reference=np.array(ref), disturbance=d)
        agree(solver.solve(problem), problem)


def test_start_outside_the_built_range_rebuilds() -> None:
    st = settings(horizon=2, pullout=False)
    solver = BACKENDS["highs-hull"](small_model(), st)
    problem = MPCProblem(small_model(), st, 0.070, -1.6, (np.array([0, 0]),))
    agree(solver.solve(problem), problem)


# --- infeasible problems ---------------------------------------------------------------------
@pytest.mark.parametrize("name", ["highs-hull", "scip-bigm", "cvxpy-log"])
def test_infeasible_position(name: str) -> None:
    st = settings(horizon=2)
    model = small_model()
    problem = MPCProblem(model, st, 0.0515, 0.8, (np.array([0, 0]),))  # overshoots x_max anyway
    r = BACKENDS[name](model, st).solve(problem)
    assert enumerate_optimum(problem)[1] is None
    assert r.status == "infeasible"
    assert "position bounds" in r.message and "any plan" in r.message


@pytest.mark.parametrize("name", ["highs-log", "scip-hull"])
def test_infeasible_dwell_with_pullout(name: str) -> None:
    """Dwell keeps [6, 6], which is pulled out at this length: dropping either restores it."""
    st = settings(horizon=2, min_dwell=3, x_max=0.060)
    model = small_model()
    problem = MPCProblem(model, st, 0.050, 0.0, (np.array([6, 6]),), held=1)
    assert enumerate_optimum(problem)[1] is None
    r = BACKENDS[name](model, st).solve(problem)
    assert r.status == "infeasible"
    assert "pull-out" in r.message and "dwell" in r.message


# --- warm start, limits, errors -------------------------------------------------------------------
@pytest.mark.parametrize("name", ["highs-hull", "highs-log", "scip-bigm", "cvxpy-hull"])
def test_warm_start(name: str) -> None:
    st = settings(horizon=2, min_dwell=2)
    model = small_model()
    problem = MPCProblem(model, st, 0.0445, 0.0, (np.array([2, 2]),), held=3)
    solver = BACKENDS[name](model, st)
    r0 = solver.solve(problem)
    r1 = solver.solve(problem, warm_start=r0.plan)
    assert r1.status == "optimal" and r1.objective == pytest.approx(r0.objective, rel=1e-9)
    bad = np.array([[[6, 6]], [[0, 0]]])  # changes at both steps: breaks the dwell
    r2 = solver.solve(problem, warm_start=bad)
    assert r2.objective == pytest.approx(r0.objective, rel=1e-9)
    assert "warm start ignored" in r2.message
    if name.startswith("cvxpy"):
        assert "cvxpy cannot pass a start solution" in r1.message
    with pytest.raises(ParameterError, match="warm_start must have shape"):
        solver.solve(problem, warm_start=np.zeros((3, 1, 2)))


@pytest.mark.parametrize("name", ["highs-hull", "scip-hull"])
def test_time_limit_is_honoured(name: str) -> None:
    """An instance that cannot be finished within the limit must stop with ``time_limit``.

    The default actuator at T = 10 without dwell needs far more than a minute to prove
    (about 10^5 search nodes, docs/mpc.md), so a 0.5 s limit cannot end ``optimal``.
    """
    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    st = MPCSettings(horizon=10, min_dwell=1, time_limit=0.5, mip_gap=0.0)
    problem = MPCProblem(model, st, 0.095, 0.0, (np.zeros(4, dtype=int),))
    r = BACKENDS[name](model, st).solve(problem)
    assert r.status == "time_limit", (r.status, r.message)
    if r.plan.size:
        assert np.isfinite(r.objective)
        assert evaluate_plan(problem, [tuple(p) for p in r.plan]).feasible
        assert r.gap >= 0 and r.bound <= r.objective
    else:
        assert r.objective == np.inf and "time limit" in r.message
        assert not r.bound > r.objective


def test_highs_refuses_the_quadratic_cost() -> None:
    with pytest.raises(ParameterError, match="MIQP, which HiGHS cannot solve"):
        BACKENDS["highs-hull"](small_model(), settings(horizon=1, cost="quadratic"))


def test_missing_scip_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "pyscipopt", None)  # import pyscipopt -> ImportError
    with pytest.raises(MissingExtraError, match=r"dma_opt\[miqp\]") as err:
        BACKENDS["scip-hull"](small_model(), settings(horizon=1))
    assert err.value.extra == "miqp"


def test_registry() -> None:
    assert set(BACKENDS) == {f"{b}-{f}" for b in ("highs", "scip", "cvxpy") for f in FORMS}
    assert set(available_backends()) <= set(BACKENDS)
    assert "highs-hull" in available_backends()


def test_problem_must_match_the_built_settings() -> None:
    st = settings(horizon=2)
    solver = BACKENDS["highs-hull"](small_model(), st)
    other = settings(horizon=2, q_x=5.0)
    with pytest.raises(ParameterError, match="settings differ"):
        solver.solve(MPCProblem(small_model(), other, 0.045, 0.0, (np.array([0, 0]),)))
    loose = settings(horizon=2, mip_gap=1e-3, time_limit=5.0)  # solver-only fields may change
    assert solver.solve(MPCProblem(small_model(), loose, 0.045, 0.0, (np.array([0, 0]),))).status == "optimal"
    with pytest.raises(ParameterError, match="formulation must be one of"):
        BACKENDS["highs-hull"].func("convex", small_model(), st)


def test_naming_a_backend_does_not_import_the_formulations() -> None:
    """The registry spells the formulations itself (same names as the formulations module), so
    `dma-opt mpc step` with the search validates a solver name without importing scipy.sparse
    and the MIP formulations (a fresh interpreter shows it)."""
    import subprocess
    import sys

    from dma_opt.control.mpc import backends, formulations

    assert backends.FORMULATIONS == formulations.FORMULATIONS
    code = ("import sys; from dma_opt.control.mpc.backends import BACKENDS; "
            "assert 'highs-log' in BACKENDS; "
            "print('dma_opt.control.mpc.formulations' in sys.modules, 'scipy.sparse' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
