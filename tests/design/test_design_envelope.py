"""Level-envelope targets (the strongest or weakest pattern of a level at each length matched to a
curve) and the exact shared-stiffness method that solves them: optima by hand, the closed-form
least-squares answer computed here from Chain independently, dense exact scans, pull-out and
infeasibility, bad specs, and the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dma_opt.cli import main
from dma_opt.config import load_config
from dma_opt.design import Design, evaluate_exact, optimize_design, spec_from_dict
from dma_opt.design.optimize import Architecture
from dma_opt.errors import ConfigError, InfeasibleError
from dma_opt.model import Chain, UnitParams


def _design(spec, arch: Architecture, k: float) -> Design:
    P, N = arch.n_units, arch.n_motor_units
    return Design(arch, np.full((P, N), k), np.full(P, spec.rest_active), np.full(P, spec.stroke),
                  spec.holding_force)


def test_one_unit_level_by_hand() -> None:
    # one unit of six lobes, level 3: the only pattern is [3], three lobes in parallel on their
    # Class II line F = 3 k (L - l_a) below l_o = 23 mm; the target 360 (L - 19 mm) wants k = 120
    Ls = [0.0195, 0.0225]
    spec = spec_from_dict({
        "design": {"n_units": 1, "stiffness": "shared"},
        "curve": [{"level": 3, "lengths": Ls, "n_points": 7,
                   "force": [[Ls[0], 360 * (Ls[0] - 0.019)], [Ls[1], 360 * (Ls[1] - 0.019)]]}],
    })
    res = optimize_design(spec)
    assert res.design.lobe_k[0, 0] == pytest.approx(120.0, rel=1e-12)
    assert res.evaluation.objective == pytest.approx(0.0, abs=1e-12)
    assert res.certificate.kind == "global" and res.certificate.method.startswith("convexity")


TWO = {
    "design": {"n_units": 2, "stiffness": "shared", "norm": "sum_squares", "stiffness_bounds": [20.0, 400.0]},
    "curve": [{"level": 6, "envelope": "max", "lengths": [0.0425, 0.0490], "n_points": 8,
               "force": [[0.0425, 0.1], [0.0490, 2.2]]}],
}


def _envelope_at_k1(lengths: np.ndarray, pick) -> np.ndarray:
    # the level-6 patterns of two units of six, written out by hand: [6,0] [5,1] [4,2] [3,3]
    # (and their mirror images, which have the same curves)
    unit = UnitParams(stiffness=1.0)
    tab = Chain(unit, n_units=2).table(np.array([[6, 0], [5, 1], [4, 2], [3, 3]]))
    return pick(tab.force(lengths), axis=0)


@pytest.mark.parametrize("envelope, pick", [("max", np.max), ("min", np.min)])
def test_least_squares_envelope_equals_the_closed_form(envelope: str, pick) -> None:
    # every force is proportional to k, so sum (k E_q - T_q)^2 is least at k = <E, T> / <E, E>
    data = {**TWO, "curve": [{**TWO["curve"][0], "envelope": envelope}]}
    spec = spec_from_dict(data)
    cv = spec.curves[0]
    E = _envelope_at_k1(np.asarray(cv.lengths), pick)
    T = np.asarray(cv.forces)
    k_star = float(E @ T / (E @ E))
    assert 20.0 < k_star < 400.0  # inside the bounds: the closed form is the answer
    res = optimize_design(spec)
    assert res.design.lobe_k[0, 0] == pytest.approx(k_star, rel=1e-9)
    assert res.evaluation.objective == pytest.approx(float(np.sum((k_star * E - T) ** 2)), rel=1e-9)
    np.testing.assert_allclose(res.evaluation.curve_forces[0][0], k_star * E, rtol=1e-12, atol=1e-14)


def test_max_norm_envelope_beats_a_dense_exact_scan() -> None:
    data = {**TWO, "design": {**TWO["design"], "norm": "max", "n_chains": [1, 2]}}
    spec = spec_from_dict(data)
    res = optimize_design(spec)
    arch = res.design.arch
    ks = np.geomspace(20.0, 400.0, 3000)
    scan = np.array([evaluate_exact(spec, _design(spec, arch, float(k))).objective for k in ks])
    assert res.evaluation.objective <= scan.min() + 1e-12
    assert res.evaluation.objective == pytest.approx(scan.min(), rel=2e-3)
    # the best of the integer choices: the other chain count is no better on its own scan
    other = Architecture(2, 3 - arch.n_chains, 6)
    scan2 = min(evaluate_exact(spec, _design(spec, other, float(k))).objective for k in ks[::10])
    assert res.evaluation.objective <= scan2 + 1e-12


def test_robust_worst_case_envelope_beats_a_dense_exact_scan() -> None:
    data = {**TWO, "design": {**TWO["design"], "norm": "max"},
            "robust": {"samples": 6, "stiffness_spread": 0.05, "rest_spread": 0.0002, "seed": 3}}
    spec = spec_from_dict(data)
    res = optimize_design(spec)
    arch = res.design.arch
    k = res.design.lobe_k[0, 0]  # the whole box coarsely, and finely around the answer
    ks = np.concatenate([np.geomspace(20.0, 400.0, 200), np.geomspace(k / 1.1, k * 1.1, 200)])
    scan = np.array([evaluate_exact(spec, _design(spec, arch, float(v))).objective for v in ks])
    assert res.evaluation.objective <= scan.min() + 1e-12
    assert res.evaluation.objective == pytest.approx(scan.min(), rel=2e-3)


def test_pullout_caps_the_stiffness_at_its_exact_limit() -> None:
    # a target far above what the level can give drives k up until a level pattern would pull
    # out at operating_max + margin: the design sits on that limit and holds, 1e-6 more does not
    data = {**TWO, "curve": [{**TWO["curve"][0], "force": [[0.0425, 50.0], [0.0490, 60.0]]}],
            "constraints": {"operating_max": 0.0480, "pullout_margin": 0.0003}}
    spec = spec_from_dict(data)
    res = optimize_design(spec)
    assert res.evaluation.feasible
    k = res.design.lobe_k[0, 0]
    assert k < 400.0
    up = evaluate_exact(spec, _design(spec, res.design.arch, k * (1 + 1e-6)))
    assert not up.feasible and any("pulls out" in v for v in up.violations)
    # every pattern of the level is checked by default, in the report's constraint list too
    assert len(res.evaluation.ultimate[0]) == 4


def test_conflicting_constraints_are_named() -> None:
    data = {**TWO, "constraints": {"operating_max": 0.0480, "pullout_margin": 0.0003,
                                   "blocked_force_min": 50.0}}
    with pytest.raises(InfeasibleError) as exc:
        optimize_design(spec_from_dict(data, "env.toml"))
    msg = str(exc.value)
    assert "env.toml" in msg and "blocked_force_min = 50.0 N" in msg and "pull-out" in msg


@pytest.mark.parametrize("change, needle", [
    ({"pattern": [6, 0]}, "exactly one of 'pattern'"),
    ({"envelope": "mean"}, "curve[0].envelope"),
    ({"level": 13}, "curve[0].level' = 13"),
    ({"level": -1}, "curve[0].level"),
])
def test_bad_envelope_curves_name_the_key(change: dict, needle: str) -> None:
    data = {**TWO, "curve": [{**TWO["curve"][0], **change}]}
    with pytest.raises(ConfigError) as exc:
        spec_from_dict(data, "env.toml")
    assert needle in str(exc.value) and "env.toml" in str(exc.value)


def test_envelope_needs_one_shared_stiffness_and_fixed_rest_lengths() -> None:
    with pytest.raises(ConfigError, match='needs design.stiffness = \\\\?"shared'):
        spec_from_dict({**TWO, "design": {**TWO["design"], "stiffness": "per_unit"}}, "env.toml")
    with pytest.raises(ConfigError, match="fixed rest lengths"):
        spec_from_dict({**TWO, "design": {**TWO["design"], "stroke_bounds": [0.003, 0.005]}}, "env.toml")
    with pytest.raises(ConfigError, match="envelope' needs 'level'"):
        spec_from_dict({**TWO, "curve": [{"pattern": [6, 0], "envelope": "max", "lengths": [0.043, 0.049],
                                          "force": [[0.043, 0.1], [0.049, 1.0]]}]}, "env.toml")


def test_cli_writes_an_envelope_design(tmp_path, capsys) -> None:
    spec = tmp_path / "env.toml"
    spec.write_text("""
[design]
stiffness = "shared"
stiffness_bounds = [40.0, 250.0]

[[curve]]
level = 8
envelope = "min"
lengths = [0.086, 0.092]
n_points = 5
force = [[0.086, 0.2], [0.092, 1.0]]

[constraints]
operating_max = 0.092
""")
    out = tmp_path / "out"
    assert main(["design", str(spec), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["optimum"] == "global" and summary["status"] == "feasible"
    report = (out / "report.md").read_text()
    assert "level 8 (min)" in report and "convexity" in report
    assert (out / "force_length.png").stat().st_size > 0 and (out / "stiffness_length.png").stat().st_size > 0
    cfg = load_config(out / "design.toml")
    assert cfg.unit.k[0] == pytest.approx(summary["stiffness"][0][0], rel=1e-12)
