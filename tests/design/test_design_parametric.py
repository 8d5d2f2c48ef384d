"""The one-NLP-per-architecture formulation (branch choices as parameters), the certificate run
with the starts, and the certificate's box split: each against an independent computation."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dma_opt.design import certify, evaluate_exact, optimize_design, spec_from_dict
from dma_opt.design import optimize as op
from dma_opt.design.certify import _split

LA, T = 0.019, 0.004
LO = LA + T

ROBUST = {
    "design": {"n_units": 3, "stiffness": "per_unit", "starts": 4, "stiffness_bounds": [60.0, 200.0]},
    "critical": [{"pattern": [4, 1, 3], "targets": [0.0610, 0.0640, 0.0665]},
                 {"pattern": [2, 2, 6], "targets": [0.0650, 0.0660]}],
    "constraints": {"operating_max": 0.064, "pullout_margin": 0.0005},
    "robust": {"samples": 5, "stiffness_spread": 0.05, "seed": 3},
}

CURVES = {
    "design": {"n_units": 3, "stiffness": "per_lobe", "norm": "sum_squares", "starts": 2},
    # lengths from slack (below the all-active rest length 57 mm) to every class transition
    "curve": [{"pattern": [4, 1, 3], "lengths": [0.0560, 0.0720], "n_points": 9,
               "force": [[0.0560, 0.0], [0.0720, 2.0]]}],
    "constraints": {"operating_max": 0.066, "pullout_margin": 0.0005, "blocked_force_min": 1.0},
}


def _pairs(values):
    return [float(v) for _, v in values]


@pytest.mark.parametrize("data", [ROBUST, CURVES], ids=["robust-critical", "curves-slack"])
def test_parametric_build_equals_the_per_order_build(data: dict) -> None:
    # the parameters p of a state, put into the one formulation, give the same errors,
    # constraints and branch residuals as the expressions built for that state alone
    spec = spec_from_dict(data)
    arch = op.architectures(spec)[0]
    nlp = op._NLP(spec, arch)
    rng = np.random.default_rng(7)
    kinds = set()
    for _ in range(6):
        z = np.exp(rng.uniform(np.log(nlp.lo), np.log(nlp.hi)))
        zl = [float(v) for v in z]
        laws = nlp.laws(zl)
        state = op._detect_state(spec, laws)
        kinds |= {getattr(v, "kind", "crit") for v in state.values()}
        _, la, t = nlp.layout.unpack(zl, spec)
        e_old, c_old, b_old = op._build(spec, laws, state, arch, sum(la) + sum(t))
        layout = op._ParamLayout()
        big = [0.0] * 100_000
        op._build_param(spec, laws, arch, sum(la) + sum(t), big, layout)
        pv = list(layout.values(state)) + big
        e_new, c_new, b_new = op._build_param(spec, laws, arch, sum(la) + sum(t), pv, op._ParamLayout())
        np.testing.assert_allclose(np.array(e_new, float), np.array(e_old, float), rtol=0, atol=1e-12)
        np.testing.assert_allclose(nlp.errors_at(z, state), np.array(e_old, float), rtol=0, atol=1e-12)
        new_res = dict(zip([k for k, _ in b_new], _pairs(b_new), strict=True))
        for key, val in zip([k for k, _ in b_old], _pairs(b_old), strict=True):
            assert new_res[key] == pytest.approx(val, abs=1e-12)
        # a slack evaluation has no lobe loads in the per-order build; here they are the constant -1
        worst_old = max(_pairs(c_old), default=-np.inf)
        worst_new = max([v for v in _pairs(c_new) if v != -1.0], default=-np.inf)
        assert worst_new == pytest.approx(worst_old, abs=1e-12)
    if data is CURVES:
        assert {"slack", "length"} <= kinds  # both kinds of length evaluation were exercised


def test_certify_with_the_starts_matches_the_full_multistart() -> None:
    spec = spec_from_dict(ROBUST)
    full = optimize_design(spec)
    cert_full = certify(full)
    early = optimize_design(spec, certify_time=30.0)
    assert early.certificate is not None and early.certificate.kind == "global"
    assert early.n_starts <= spec.starts
    # both are certified global optima of the same problem: equal objectives within the tolerance
    assert cert_full.kind == "global"
    assert early.evaluation.objective == pytest.approx(full.evaluation.objective, abs=2e-6)
    assert early.evaluation.feasible
    # and no point of a grid over the box (exact model) beats the certified lower bound
    ks = np.geomspace(60.0, 200.0, 9)
    best = np.inf
    for k in itertools.product(ks, repeat=3):
        d = early.design.__class__(early.design.arch, np.repeat(np.array(k)[:, None], 6, axis=1),
                                   early.design.rest_active, early.design.stroke, 0.5)
        ev = evaluate_exact(spec, d)
        if ev.feasible:
            best = min(best, ev.objective)
    assert early.certificate.lower_bound <= best + 1e-12


@pytest.mark.parametrize("q", [1, 2, 3])
def test_split_tiles_each_box(q: int) -> None:
    # the children of each box lie in it, do not overlap and fill it: their log-volumes (over the
    # dimensions of non-zero width) add up to the parent's, and a zero-width dimension is never
    # halved (that would only duplicate children)
    rng = np.random.default_rng(q)
    lo = np.exp(rng.uniform(0, 1, (5, 3)))
    hi = lo * np.exp(rng.uniform(0.1, 1, (5, 3)))
    hi[0, 1] = lo[0, 1]  # a face box: zero width in one dimension
    L, H, parent = _split(lo, hi, q)
    for b in range(lo.shape[0]):
        cl, ch = L[parent == b], H[parent == b]
        w = np.log(hi[b] / lo[b]) > 0
        assert cl.shape[0] == 2 ** min(q, int(w.sum()))
        assert np.all(cl >= lo[b] * (1 - 1e-15)) and np.all(ch <= hi[b] * (1 + 1e-15))
        vol = np.prod(np.log(ch / cl)[:, w], axis=1)
        assert np.all(vol > 0)
        assert np.sum(vol) == pytest.approx(np.prod(np.log(hi[b] / lo[b])[w]), rel=1e-12)
        centres = np.sqrt(cl * ch)
        for i in range(cl.shape[0]):  # each child's centre lies in no other child
            inside = np.all((centres[i] >= cl) & (centres[i] <= ch), axis=1)
            assert inside.sum() == 1


def test_sample_by_sample_bounds_are_valid_lower_bounds() -> None:
    # bounding the worst case over samples with the first samples only gives at most the full
    # bound (a valid lower bound), and exactly the full bound when nothing is cut off
    import sys

    cm = sys.modules["dma_opt.design.certify"]
    spec = spec_from_dict(ROBUST)
    arch = op.architectures(spec)[0]
    bd = cm._Bounder(spec, arch)
    rng = np.random.default_rng(5)
    lo = np.exp(rng.uniform(np.log(60), np.log(200), (40, 3)))
    hi = lo * np.exp(rng.uniform(0.0, 0.3, (40, 3)))
    full, _, _ = bd.bounds(lo, hi)
    first = np.array([3, 1])
    np.testing.assert_allclose(bd.objective_bounds(lo, hi, np.inf, first), full, rtol=0, atol=1e-12)
    cut = float(np.median(full))
    part = bd.objective_bounds(lo, hi, cut, first)
    assert np.all(part <= full + 1e-12)
    assert np.all((part >= cut) | np.isclose(part, full, rtol=0, atol=1e-12))
