"""Stiffness-length target curves: optima known by hand, the NLP's stiffness against the exact
model, and the spec's and certificate's answers."""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.design import certify, evaluate_exact, optimize_design, spec_from_dict
from dma_opt.design import optimize as op
from dma_opt.errors import ConfigError


def test_one_fully_active_unit_by_hand() -> None:
    # six active lobes in parallel: S = 6 k on the taut chain (l > l_a = 19 mm), so S = 720 N/m
    # wants k = 120 N/m
    spec = spec_from_dict({
        "design": {"n_units": 1, "stiffness": "shared", "norm": "sum_squares", "starts": 2},
        "curve": [{"pattern": [6], "lengths": [0.0195, 0.0215], "n_points": 3,
                   "stiffness": [[0.0195, 720.0], [0.0215, 720.0]]}],
    })
    res = optimize_design(spec)
    assert res.design.lobe_k[0, 0] == pytest.approx(120.0, rel=1e-9)
    assert res.evaluation.objective == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(res.evaluation.curve_forces[0][0], 720.0, rtol=1e-12)


def test_two_units_across_a_class_transition_by_hand() -> None:
    # pattern [6, 3], one shared k: below the second unit's critical force 3 k t it is Class II
    # (compliance 1/(3k)) and the chain stiffness is 1/(1/(6k) + 1/(3k)) = 2 k; above it the
    # unit is on its Class III line (1/(6k)) and the stiffness is 3 k.  At 40 mm the chain
    # (slack length 38 mm) carries 2 k * 2 mm < 3 k * 4 mm: Class II for every k; at 50 mm,
    # 2 k * 12 mm > 12 mm k: Class III.  Targets 240 and 360 N/m are both met by k = 120 N/m.
    spec = spec_from_dict({
        "design": {"n_units": 2, "stiffness": "shared", "norm": "sum_squares", "starts": 3},
        "curve": [{"pattern": [6, 3], "lengths": [0.040, 0.050], "n_points": 2,
                   "stiffness": [[0.040, 240.0], [0.050, 360.0]]}],
    })
    res = optimize_design(spec)
    assert res.design.lobe_k[0, 0] == pytest.approx(120.0, rel=1e-9)
    assert res.evaluation.objective == pytest.approx(0.0, abs=1e-10)
    # with targets that disagree (2k = 200, 3k = 360) least squares gives k = (2*200 + 3*360)/13
    spec2 = spec_from_dict({
        "design": {"n_units": 2, "stiffness": "shared", "norm": "sum_squares", "starts": 3},
        "curve": [{"pattern": [6, 3], "lengths": [0.040, 0.050], "n_points": 2,
                   "stiffness": [[0.040, 200.0], [0.050, 360.0]]}],
    })
    res2 = optimize_design(spec2)
    assert res2.design.lobe_k[0, 0] == pytest.approx((2 * 200 + 3 * 360) / 13, rel=1e-9)


STIFF = {
    "design": {"n_units": 3, "stiffness": "per_unit", "norm": "sum_squares", "starts": 2},
    "curve": [{"pattern": [4, 1, 3], "lengths": [0.0560, 0.0720], "n_points": 7,
               "stiffness": [[0.0560, 0.0], [0.0720, 300.0]]}],
}


def test_nlp_stiffness_equals_the_exact_model() -> None:
    spec = spec_from_dict(STIFF)
    arch = op.architectures(spec)[0]
    nlp = op._NLP(spec, arch)
    rng = np.random.default_rng(11)
    for _ in range(8):
        z = np.exp(rng.uniform(np.log(nlp.lo), np.log(nlp.hi)))
        state = op._detect_state(spec, nlp.laws([float(v) for v in z]))
        ev = evaluate_exact(spec, nlp.layout.design(z, spec))
        np.testing.assert_allclose(nlp.errors_at(z, state)[0], ev.errors[0], rtol=0, atol=1e-9)


def test_stiffness_curves_are_not_certified_and_say_why() -> None:
    spec = spec_from_dict(STIFF)
    res = optimize_design(spec, starts=2)
    cert = certify(res)
    assert cert.kind == "not_applicable" and "not monotone" in cert.reason


@pytest.mark.parametrize("curve, needle", [
    ({"pattern": [6], "lengths": [0.02, 0.021], "force": [[0.02, 1], [0.021, 2]],
      "stiffness": [[0.02, 1], [0.021, 2]]}, "exactly one of 'force', 'exponential' or 'stiffness'"),
    ({"pattern": [6], "lengths": [0.02, 0.021], "stiffness": [[0.02, 1]]}, "curve[0].stiffness"),
    ({"pattern": [6], "lengths": [0.02, 0.03], "stiffness": [[0.02, 1], [0.025, 2]]}, "curve[0].lengths"),
])
def test_bad_stiffness_curves_name_the_key(curve: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=None) as exc:
        spec_from_dict({"design": {"n_units": 1, "stiffness": "shared"}, "curve": [curve]}, "s.toml")
    assert needle in str(exc.value) and "s.toml" in str(exc.value)


def test_shared_stiffness_curves_are_certified_global_by_convexity() -> None:
    # one shared k: the bundle stiffness at every length is k times its value at k = 1, so the
    # sum of squares is a convex quadratic in k; the answer beats a dense exact scan
    from dma_opt.design import Design

    data = {"design": {"n_units": 3, "stiffness": "shared", "norm": "sum_squares"},
            "curve": [{"pattern": [4, 1, 3], "lengths": [0.0560, 0.0720], "n_points": 7,
                       "stiffness": [[0.0560, 0.0], [0.0720, 300.0]]}]}
    spec = spec_from_dict(data)
    res = optimize_design(spec)
    assert res.certificate.kind == "global" and res.certificate.method.startswith("convexity")
    a = res.design.arch

    def obj(k: float) -> float:
        d = Design(a, np.full((3, 6), k), np.full(3, spec.rest_active), np.full(3, spec.stroke), 0.5)
        return evaluate_exact(spec, d).objective

    scan = min(obj(float(k)) for k in np.geomspace(60.0, 200.0, 2000))
    assert res.evaluation.objective <= scan + 1e-12
    assert res.evaluation.objective == pytest.approx(scan, rel=1e-4)


def test_per_unit_stiffness_curves_are_reported_local_with_the_reason() -> None:
    from dma_opt.design.certify import certify_design
    from dma_opt.design.report import optimum_kind

    res = certify_design(optimize_design(spec_from_dict(STIFF), starts=2))
    kind, text = optimum_kind(res)
    assert kind == "local" and "not monotone" in text and "IPOPT starts" in text


def _two_unit_staircase_optimum(la: float, t: float, L: np.ndarray, y: np.ndarray, w: float,
                                k_lo: float, k_hi: float) -> float:
    # pattern [6, 3], k0 and k1 free: unit 1's critical force 3 k1 t puts unit 0 at la + k1 t /
    # (2 k0), so its critical length is 2 la + t + t r / 2 (r = k1 / k0); the right-derivative
    # stiffness is 6 k0 r / (r + 2) below it (Class II) and 6 k0 r / (1 + r) from it on (Class
    # III).  For each r the errors are linear in k0: least squares in k0 in closed form, clipped
    # to the bounds (a convex quadratic), on a dense grid of r plus every r that puts the
    # critical length exactly at a sample length (where the optimum of a staircase sits)
    r = np.geomspace(k_lo / k_hi, k_hi / k_lo, 200001)
    r_at = 2 * (L - 2 * la - t) / t
    r_at = r_at[(r_at >= r[0]) & (r_at <= r[-1])]
    # at a critical length exactly on a sample length, the side the sample falls on is the last
    # bit of a rounding: both sides are limits of designs, so both are candidates
    r = np.concatenate([r, r_at, r_at])
    shift = np.concatenate([np.zeros(r.size - 2 * r_at.size), np.full(r_at.size, -1e-12),
                            np.full(r_at.size, 1e-12)])
    III = L[None, :] >= (2 * la + t + t * r / 2 + shift)[:, None]
    h = np.where(III, (6 * r / (1 + r))[:, None], (6 * r / (r + 2))[:, None])
    c = np.clip((h @ y) / (h * h).sum(axis=1), np.maximum(k_lo, k_lo / r), np.minimum(k_hi, k_hi / r))
    return float(((w * (c[:, None] * h - y)) ** 2).sum(axis=1).min())


def test_order_search_reaches_the_staircase_optimum_of_a_two_unit_chain(monkeypatch) -> None:
    # a ramp target 100 -> 250 N/m over 13 lengths for pattern [6, 3] with one stiffness per
    # unit: the exact global optimum (by the closed form above) is a two-step staircase whose
    # step sits exactly at a sample length (an infimum, reached where the exact model's rounding
    # leaves that sample on the Class II side); the multistart and its walk stop in neighbouring
    # orders (no order inequality active), and the search over neighbouring orders reaches it
    la, t, w = 0.019, 0.004, 0.01
    L, y = np.linspace(0.042, 0.054, 13), np.linspace(100.0, 250.0, 13)
    best = _two_unit_staircase_optimum(la, t, L, y, w, 40.0, 250.0)

    def spec(seed: int):
        return spec_from_dict({
            "design": {"n_units": 2, "stiffness": "per_unit", "norm": "sum_squares", "starts": 4,
                       "seed": seed, "stiffness_bounds": [40.0, 250.0]},
            "curve": [{"pattern": [6, 3], "lengths": [0.042, 0.054], "n_points": 13,
                       "stiffness": [[0.042, 100.0], [0.054, 250.0]], "weight": w}]})

    for seed in (0, 3):
        res = optimize_design(spec(seed))
        assert res.evaluation.objective == pytest.approx(best, rel=1e-9)
        assert res.candidates[0]["order_moves"] >= 1
    # without the search over neighbouring orders the multistart of seed 0 stops short of it
    op._NLP_CACHE.clear()
    monkeypatch.setattr(op, "_order_search", lambda nlp, top: (top, 0))
    assert optimize_design(spec(0)).evaluation.objective > best * (1 + 1e-3)


def test_stiffness_neighbours_move_one_transition_by_one_sample() -> None:
    # by hand: three sample lengths, unit 1 Class II at the first two and Class III at the last
    from dma_opt.design import law as lw

    spec = spec_from_dict({"design": {"n_units": 2, "stiffness": "per_unit"},
                           "curve": [{"pattern": [6, 3], "lengths": [0.042, 0.046], "n_points": 3,
                                      "stiffness": [[0.042, 100.0], [0.046, 200.0]]}]})
    state = {("curve", 0, 0, q): lw.Branch("length", ((1, c),)) for q, c in enumerate((lw.II, lw.II, lw.III))}
    got = [tuple(n[("curve", 0, 0, q)].as_dict()[1] for q in range(3)) for n in op._stiffness_neighbours(spec, state)]
    assert sorted(got) == sorted([(lw.II, lw.III, lw.III), (lw.II, lw.II, lw.II)])
