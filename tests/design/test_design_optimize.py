"""Designs whose optimum is known by hand, feasibility of every returned design (hypothesis over
random specs, checked against the exact model directly), infeasible specs, and the certificate."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dma_opt.design import Design, certify, evaluate_exact, optimize_design, spec_from_dict
from dma_opt.errors import ConfigError, InfeasibleError

LA, T = 0.019, 0.004
LO = LA + T


def test_one_unit_stroke_hits_its_target_by_hand() -> None:
    # one unit: its critical length is its stop l_a + t, whatever k (derived by hand): a free
    # stroke meets a target inside its bounds exactly, and stops at the bound for one outside
    spec = spec_from_dict({
        "design": {"n_units": 1, "stiffness": "shared", "stroke_bounds": [0.003, 0.005], "starts": 2},
        "critical": [{"pattern": [3], "targets": [0.0235]}],
    })
    res = optimize_design(spec)
    assert res.design.stroke[0] == pytest.approx(0.0045, abs=1e-9)
    assert res.evaluation.objective == pytest.approx(0.0, abs=1e-6)
    spec2 = spec_from_dict({
        "design": {"n_units": 1, "stiffness": "shared", "stroke_bounds": [0.003, 0.005], "starts": 2},
        "critical": [{"pattern": [3], "targets": [0.0250]}],
    })
    res2 = optimize_design(spec2)
    assert res2.design.stroke[0] == pytest.approx(0.005, abs=1e-9)
    assert res2.evaluation.objective == pytest.approx(1.0, abs=1e-6)  # 1 mm short


def test_one_unit_force_curve_recovers_the_stiffness_by_hand() -> None:
    # a fully active unit of 6 lobes: F = 6 k (L - l_a); target points drawn with k = 123 N/m
    k = 123.0
    pts = [[0.0195, 6 * k * 0.0005], [0.0215, 6 * k * 0.0025]]
    spec = spec_from_dict({
        "design": {"n_units": 1, "stiffness": "shared", "norm": "sum_squares", "starts": 2},
        "curve": [{"pattern": [6], "lengths": [0.0195, 0.0215], "n_points": 5, "force": pts}],
    })
    res = optimize_design(spec)
    assert res.design.lobe_k[0, 0] == pytest.approx(k, rel=1e-9)
    assert res.evaluation.objective == pytest.approx(0.0, abs=1e-12)


def _two_unit_minimax(delta: float) -> tuple[float, float]:
    """Two units of six, pattern [3, 3], targets 2 l_o -+ delta (symmetric), by hand.

    With r = k_1/k_2 <= 1 the sorted critical lengths are l_a + l_o + t r and
    2 l_o + t (1/r - 1)/2, so with x = delta/t the errors are e1 = t (r - 1 + x) and
    e2 = t ((1/r - 1)/2 - x).  Both are negative between their zeros, -e1 falls and -e2 rises
    in r, so the minimax has e1 = e2: 2 r^2 + (4x - 1) r - 1 = 0.
    """
    x = delta / T
    r = (-(4 * x - 1) + math.sqrt((4 * x - 1) ** 2 + 8)) / 4
    return r, T * (1 - x - r) / 1e-3


@pytest.mark.parametrize("delta", [0.0, 0.0003, 0.0008])
def test_two_units_symmetric_targets_by_hand(delta: float) -> None:
    r, J = _two_unit_minimax(delta)
    spec = spec_from_dict({
        "design": {"n_units": 2, "stiffness": "per_unit", "starts": 4},
        "critical": [{"pattern": [3, 3], "targets": [2 * LO - delta, 2 * LO + delta]}],
    })
    res = optimize_design(spec)
    k = res.design.lobe_k[:, 0]
    ratio = min(k) / max(k)
    assert res.evaluation.objective == pytest.approx(J, abs=1e-7)
    assert ratio == pytest.approx(r, rel=1e-6)
    cert = certify(res)
    assert cert.kind == "global" and cert.better_design is None
    assert cert.lower_bound <= J + 1e-12 and cert.lower_bound >= J - 1e-6 * max(1, J) - 1e-12


def test_certificate_rejects_a_design_that_is_not_optimal() -> None:
    # the two-unit problem with the design forced to equal stiffnesses (optimal only for delta=0)
    spec = spec_from_dict({
        "design": {"n_units": 2, "stiffness": "per_unit", "starts": 2},
        "critical": [{"pattern": [3, 3], "targets": [2 * LO - 0.0008, 2 * LO + 0.0008]}],
    })
    res = optimize_design(spec)
    bad = Design(res.design.arch, np.full((2, 6), 100.0), res.design.rest_active, res.design.stroke, 0.5)
    ev = evaluate_exact(spec, bad)
    assert ev.objective == pytest.approx(0.8, abs=1e-9)  # equal k: both errors are delta
    cert = certify(replace(res, design=bad, evaluation=ev))
    assert cert.better_design is not None  # the search finds a better point
    assert cert.upper_bound < ev.objective - 0.1


def _direct_check(spec, res) -> list[str]:
    """Constraints checked on the exact Chain here, independently of evaluate_exact."""
    bad = []
    c = spec.constraints
    chain = res.design.chain()
    if c.operating_max is not None:
        for p in spec.pullout_patterns():
            if chain.ultimate_length(list(p)) < c.operating_max + c.pullout_margin - 1e-9:
                bad.append(f"pull-out {p}")
    full = [res.design.arch.n_motor_units] * res.design.arch.n_units
    bf = res.design.arch.n_chains * float(chain.force(float(np.sum(res.design.rest_active + res.design.stroke)), full))
    if c.blocked_force_min is not None and bf < c.blocked_force_min - 1e-9:
        bad.append("blocked min")
    if c.blocked_force_max is not None and bf > c.blocked_force_max + 1e-9:
        bad.append("blocked max")
    lo, hi = spec.stiffness_bounds
    if res.design.lobe_k.min() < lo - 1e-9 or res.design.lobe_k.max() > hi + 1e-9:
        bad.append("stiffness bounds")
    return bad


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000))
def test_returned_designs_never_violate_a_constraint(seed: int) -> None:
    rng = np.random.default_rng(seed)
    P = int(rng.integers(2, 4))
    pat = [int(v) for v in rng.integers(1, 6, P)]
    n_crit = sum(1 for m in pat if 0 < m < 6)
    targets = sorted(float(v) for v in rng.uniform(P * 0.0205, P * 0.0245, n_crit))
    cons = {"operating_max": float(P * 0.0215 + rng.uniform(0, 0.004)),
            "pullout_margin": 0.0005}
    if rng.random() < 0.5:
        cons["blocked_force_min"] = float(rng.uniform(1.0, 2.5))
    if rng.random() < 0.5:
        cons["blocked_force_max"] = float(rng.uniform(2.5, 4.0))
    data = {"design": {"n_units": P, "stiffness": "per_unit", "starts": 2,
                       "norm": "max" if rng.random() < 0.5 else "sum_squares"},
            "critical": [{"pattern": pat, "targets": targets}], "constraints": cons}
    spec = spec_from_dict(data, f"random-{seed}")
    try:
        res = optimize_design(spec)
    except InfeasibleError as exc:
        assert "cannot meet" in str(exc) or "no feasible" in str(exc)
        return
    assert res.evaluation.feasible
    assert _direct_check(spec, res) == []
    assert abs(res.evaluation.objective - res.nlp_objective) <= 1e-6 * max(1.0, res.evaluation.objective)


def test_infeasible_spec_names_the_conflicting_constraints() -> None:
    # blocked force needs stiff lobes, the pull-out margin soft ones: no k in the bounds has both
    spec = spec_from_dict({
        "design": {"n_units": 4, "stiffness": "shared", "starts": 2},
        "critical": [{"pattern": [4, 0, 1, 3], "targets": [0.087, 0.094, 0.097]}],
        "constraints": {"operating_max": 0.0935, "pullout_margin": 0.0005, "blocked_force_min": 3.0},
    }, "conflict.toml")
    with pytest.raises(InfeasibleError) as err:
        optimize_design(spec)
    msg = str(err.value)
    assert "conflict.toml" in msg and "blocked_force_min = 3.0" in msg and "no pull-out of [4, 0, 1, 3]" in msg


def test_infeasible_budget_is_reported() -> None:
    spec = spec_from_dict({
        "design": {"n_units": 4, "starts": 1},
        "critical": [{"pattern": [4, 0, 1, 3], "targets": [0.087, 0.094, 0.097]}],
        "constraints": {"motor_unit_budget": 12},
    }, "budget.toml")
    with pytest.raises(InfeasibleError, match="motor_unit_budget = 12"):
        optimize_design(spec)


@pytest.mark.parametrize("data, needle", [
    ({"design": {"stifness": "per_unit"}}, "unknown key 'design.stifness'"),
    ({"design": {"stiffness_bounds": [200.0, 60.0]}}, "upper bound 60.0 is below lower bound 200.0"),
    ({"critical": [{"pattern": [4, 0, 1, 3], "targets": [0.087, 0.094]}]}, "critical[0].targets"),
    ({"critical": [{"pattern": [4, 0, 9, 3], "targets": [0.087, 0.094, 0.097]}]}, "critical[0].pattern[2]' = 9"),
    ({"critical": [{"pattern": [4, 0, 1, 3], "targets": [0.097, 0.094, 0.087]}]}, "increasing order"),
    ({"design": {"n_units": 4}}, "no objective"),
    ({"critical": [{"pattern": [4, 0, 1, 3], "targets": [0.087, 0.094, 0.097]}],
      "constraints": {"pullout_margin": 0.001}}, "need 'constraints.operating_max'"),
    ({"critical": [{"pattern": [4, 0, 1, 3], "targets": [0.087, 0.094, 0.097]}],
      "robust": {"mode": "average"}}, "'robust.mode' must be one of"),
    ({"curve": [{"pattern": [6, 6, 6, 6], "lengths": [0.08, 0.09]}]}, "exactly one of 'force', 'exponential' or 'stiffness'"),
    ({"extra": {}}, "unknown table or key 'extra'"),
])
def test_bad_specs_name_the_key_and_the_file(data: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        spec_from_dict(data, "bad.toml")
    assert "bad.toml" in str(err.value) and needle in str(err.value)


def test_per_lobe_stiffness_does_at_least_as_well_as_per_unit() -> None:
    # more freedom can only help: per-lobe optimum <= per-unit optimum (hand value above), and the
    # exact re-check of the per-lobe design agrees with the NLP
    delta = 0.0008
    _, J = _two_unit_minimax(delta)
    spec = spec_from_dict({
        "design": {"n_units": 2, "stiffness": "per_lobe", "starts": 3},
        "critical": [{"pattern": [3, 3], "targets": [2 * LO - delta, 2 * LO + delta]}],
    })
    res = optimize_design(spec)
    assert res.evaluation.feasible
    assert res.evaluation.objective <= J + 1e-9
    assert res.evaluation.objective == pytest.approx(res.nlp_objective, abs=1e-9)
    assert certify(res).kind == "not_applicable"
