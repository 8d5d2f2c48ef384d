"""The exact chain tables against an independent second method (nested brentq, ``oracles.py``).

Random heterogeneous chains (hypothesis, derandomized): 1-4 units, 1-6 lobes per unit, per-lobe
stiffness 20-400 N/m, active rest 10-30 mm, stroke 1-8 mm, holding force 0.2-3 N, random failed
motor units, patterns as counts (first healthy lobes on) or as boolean masks.  Lengths span the slack
region, every kink of the force law and beyond the ultimate length.

Tolerances (stated, absolute): force and lobe forces 1e-12 N (chain forces here reach ~40 N, so
this is a relative 2.5e-14 at worst); lengths 1e-13 m; stiffness 1e-9 relative against the
analytic oracle and 1e-5 relative against central finite differences of the oracle force.
"""

from __future__ import annotations

import math
import os

import dma_opt_tests_model_oracles as O
import numpy as np
import pytest
from dma_opt_tests_model_helpers import make_chain
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dma_opt.model import Chain, UnitClass, UnitParams

F_TOL = 1e-12  # N
L_TOL = 1e-13  # m

# DMA_OPT_MODEL_EXAMPLES=2000 for a long local hunt; CI uses the default (derandomized)
N_EXAMPLES = int(os.environ.get("DMA_OPT_MODEL_EXAMPLES", "60"))
SETTINGS = settings(
    max_examples=N_EXAMPLES,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@st.composite
def cases(draw, identical_lobes: bool = False, max_units: int = 4):
    """(chain, oracle chain, model pattern, sample lengths)."""
    raws = draw(O.raw_units_strategy(st, max_units=max_units, identical_lobes=identical_lobes))
    nmax = max(r.n for r in raws)
    as_mask = draw(st.booleans())
    actives = []
    if as_mask:
        pattern = np.zeros((len(raws), nmax), dtype=bool)
        for i, r in enumerate(raws):
            on = draw(st.lists(st.booleans(), min_size=r.n, max_size=r.n))
            act = tuple(bool(o and not f) for o, f in zip(on, r.failed))
            pattern[i, : r.n] = act
            actives.append(act)
    else:
        counts = [draw(st.integers(0, len(r.healthy))) for r in raws]
        pattern = np.array(counts, dtype=np.int64)
        actives = [r.active_from_count(c) for r, c in zip(raws, counts)]
    och = O.OChain([r.oracle(a) for r, a in zip(raws, actives)])
    # sample lengths: slack region, random taut lengths, every kink, the ultimate length
    l0 = och.slack_length
    kinks = och.breakpoint_lengths()
    f_top = 1.3 * max(och.breakpoint_forces()) + 1.0
    l_top = och.length_at_force(f_top)
    fr = draw(st.lists(st.floats(0.0, 1.0), min_size=4, max_size=8))
    lengths = [max(0.0, l0 - 0.004) + u * (l_top - max(0.0, l0 - 0.004)) for u in fr]
    mids = [(a + b) / 2 for a, b in zip(kinks, kinks[1:] + [l_top])]
    lengths += [l0, l0 * (1 - 1e-9), l_top] + kinks + mids
    ult = och.ultimate_length()
    if math.isfinite(ult):
        lengths += [ult, ult + 1e-4]
    return make_chain(raws), och, pattern, np.array(lengths), raws, actives


@SETTINGS
@given(cases())
def test_force_matches_root_finding(case):
    chain, och, pattern, lengths, _, _ = case
    got = chain.force(lengths, pattern)
    want = np.array([och.force(x) for x in lengths])
    np.testing.assert_allclose(got, want, rtol=0, atol=F_TOL)


@SETTINGS
@given(cases())
def test_unit_and_lobe_state_matches_root_finding(case):
    chain, och, pattern, lengths, _, _ = case
    taut = lengths[lengths > och.slack_length * (1 + 1e-12)]
    got_l = chain.unit_lengths(taut, pattern)
    want_l = np.array([och.unit_lengths(x) for x in taut])
    np.testing.assert_allclose(got_l, want_l, rtol=0, atol=L_TOL)
    got_lf = chain.lobe_forces(taut, pattern)  # (n, P, Nmax)
    for t, x in enumerate(taut):
        for i, (u, li) in enumerate(zip(och.units, och.unit_lengths(x))):
            want = u.lobe_forces(li)
            np.testing.assert_allclose(got_lf[t, i, : len(want)], want, rtol=0, atol=F_TOL)
            assert np.all(got_lf[t, i, len(want) :] == 0.0)  # padding lobes carry nothing


@SETTINGS
@given(cases(), st.lists(st.floats(0.0, 1.0), min_size=1, max_size=6))
def test_length_at_force_matches_root_finding(case, fr):
    chain, och, pattern, _, _, _ = case
    f_top = 1.3 * max(och.breakpoint_forces()) + 1.0
    forces = np.array([u * f_top for u in fr])
    got = chain.length_at_force(forces, pattern)
    want = np.array([och.length_at_force(f) for f in forces])
    np.testing.assert_allclose(got, want, rtol=0, atol=L_TOL)
    assert chain.slack_length(pattern) == pytest.approx(och.slack_length, abs=L_TOL, rel=0)


def _away_from_kinks(och: O.OChain, lengths: np.ndarray, gap: float) -> np.ndarray:
    kinks = np.array(och.breakpoint_lengths() + [och.slack_length])
    d = np.min(np.abs(lengths[:, None] - kinks[None, :]), axis=1)
    return lengths[d > gap]


@SETTINGS
@given(cases())
def test_stiffness_matches_oracle_and_finite_differences(case):
    chain, och, pattern, lengths, _, _ = case
    h = 1e-7
    pts = _away_from_kinks(och, lengths, 4 * h)
    if pts.size == 0:
        return
    got = np.atleast_1d(chain.stiffness(pts, pattern))
    exact = np.array([och.stiffness(x) for x in pts])
    np.testing.assert_allclose(got, exact, rtol=1e-9, atol=0)
    fd = np.array([(och.force(x + h) - och.force(x - h)) / (2 * h) for x in pts])
    np.testing.assert_allclose(got, fd, rtol=1e-5, atol=1e-6)


@SETTINGS
@given(cases())
def test_classes_match_definition(case):
    chain, och, pattern, lengths, _, _ = case
    got = np.atleast_2d(chain.unit_classes(lengths, pattern))
    for t, x in enumerate(lengths):
        if abs(x - och.slack_length) < 1e-12:
            continue  # the slack point itself: see test_slack_point_carries_no_force
        f = och.force(x)
        if f <= 0.0:
            assert np.all(got[t] == UnitClass.ZERO)
            continue
        ul = och.unit_lengths_at_force(f)
        rests = [r for u in och.units for r in u.l_o]
        if min(abs(li - r) for li in ul for r in rests) < 1e-9:
            continue  # at a class boundary the class is a convention; skip
        want = [u.klass(li, f) for u, li in zip(och.units, ul)]
        assert list(got[t]) == want, (x, ul, want)


@SETTINGS
@given(cases())
def test_slack_point_carries_no_force(case):
    # docs/actuator.md: for L <= L0 the chain force is 0, the units are Class 0, stiffness
    # (right derivative) is the first segment's.  Checked at the model's own L0, exactly.
    chain, och, pattern, _, _, _ = case
    l0 = chain.slack_length(pattern)
    assert chain.force(l0, pattern) == 0.0
    assert np.all(chain.unit_classes(l0, pattern) == UnitClass.ZERO)
    assert chain.force(l0 * (1 + 1e-9), pattern) > 0.0
    assert chain.stiffness(l0, pattern) == pytest.approx(
        och.stiffness(och.slack_length * (1 + 1e-9)), rel=1e-9
    )
    assert chain.stiffness(l0 * (1 - 1e-9), pattern) == 0.0


def test_slack_point_with_padded_lobes():
    # regression: padded lobes (k = 0, in units with fewer motor units than the widest) used to
    # add collinear chain breakpoints near k * 1 m of force; at L = L0 their line gave
    # F = +3.6e-15 N by cancellation, so the units read Class I instead of Class 0
    # unit 0 has 1 motor unit, unit 1 has 2: unit 0 gets one padding lobe (k = 0)
    chain = Chain(
        [
            UnitParams(
                n_motor_units=1, stiffness=20.0, rest_active=0.015625, rest_inactive=0.01953125
            ),
            UnitParams(
                n_motor_units=2, stiffness=20.0, rest_active=0.015625, rest_inactive=0.0234375
            ),
        ]
    )
    l0 = chain.slack_length([0, 0])
    assert l0 == 0.01953125 + 0.0234375  # both inactive: slack at the stops (exact in binary)
    assert chain.force(l0, [0, 0]) == 0.0
    assert np.all(chain.unit_classes(l0, [0, 0]) == UnitClass.ZERO)


@SETTINGS
@given(cases())
def test_critical_and_ultimate_lengths_match_oracle(case):
    chain, och, pattern, _, _, _ = case
    got = np.asarray(chain.critical_lengths(pattern))
    want = np.array(och.critical_lengths())
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=L_TOL)
    ult = chain.ultimate_length(pattern)
    want_u = och.ultimate_length()
    if math.isinf(want_u):
        assert math.isinf(ult)
        assert math.isinf(chain.ultimate_force(pattern))
    else:
        assert ult == pytest.approx(want_u, abs=1e-12, rel=0)
        assert chain.ultimate_force(pattern) == pytest.approx(och.force(want_u), abs=F_TOL, rel=0)
        # just past it some active lobe exceeds its holding force, just before none does
        lf_in = chain.lobe_forces(want_u - 1e-9, pattern)
        lf_out = chain.lobe_forces(want_u + 1e-9, pattern)
        act = np.asarray(chain.active_masks(pattern)[0][0])
        fh = np.zeros(act.shape)
        for i, u in enumerate(och.units):
            fh[i, : len(u.f_hold)] = u.f_hold
        assert np.all(lf_in[act] <= fh[act])
        assert np.any(lf_out[act] > fh[act])


# ---------------------------------------------------------------------------------------------
# The paper's matrix form (Eqs. 9-12 + closure row) wherever every unit is taut
# ---------------------------------------------------------------------------------------------
@st.composite
def paper_cases(draw):
    P = draw(st.integers(1, 5))
    n = [draw(st.integers(1, 6)) for _ in range(P)]
    k = [draw(st.floats(20.0, 400.0)) for _ in range(P)]
    l_a = draw(st.floats(0.010, 0.030))
    l_o = l_a + draw(st.floats(0.001, 0.008))
    counts = [draw(st.integers(0, ni)) for ni in n]
    return P, n, k, l_a, l_o, counts, draw(st.lists(st.floats(1e-6, 1.0), min_size=3, max_size=8))


@settings(max_examples=150, derandomize=True, deadline=None)
@given(paper_cases())
def test_paper_matrix_form_agrees_when_taut(case):
    _, n, k, l_a, l_o, counts, fr = case
    units = [
        UnitParams(
            n_motor_units=ni,
            stiffness=ki,
            rest_active=l_a,
            rest_inactive=l_o,
            holding_force=math.inf,
        )
        for ni, ki in zip(n, k)
    ]
    chain = Chain(units)
    l0 = chain.slack_length(counts)
    assert l0 == pytest.approx(sum(l_a if m else l_o for m in counts), abs=1e-15)
    lengths = [l0 + u * 0.02 for u in fr]  # taut: every unit carries load (no Class 0)
    for x in lengths:
        ell, cls = O.paper_matrix_unit_lengths(x, counts, n, k, l_a, l_o)
        np.testing.assert_allclose(chain.unit_lengths(x, counts), ell, rtol=0, atol=1e-13)
        assert chain.force(x, counts) == pytest.approx(
            O.paper_matrix_force(x, counts, n, k, l_a, l_o), abs=F_TOL, rel=0
        )
        if min(abs(li - l_o) for li in ell) > 1e-9:
            assert list(chain.unit_classes(x, counts)) == cls
