"""The fixed-order law of the design NLP and the certificate's vectorised law against the exact
model (:class:`dma_opt.model.Chain`) on random heterogeneous chains."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dma_opt.design import law as lw
from dma_opt.design.certify import _Law
from dma_opt.model import Chain, UnitParams


def _random_chain(seed: int, P: int, N: int):
    rng = np.random.default_rng(seed)
    k = rng.uniform(60.0, 200.0, (P, N))
    la = rng.uniform(0.017, 0.021, P)
    t = rng.uniform(0.003, 0.005, P)
    units = [UnitParams(n_motor_units=N, stiffness=tuple(k[i]), rest_active=float(la[i]),
                        rest_inactive=float(la[i] + t[i]), holding_force=0.5) for i in range(P)]
    law = lw.numeric_law(k, la, t, 0.5)
    pattern = [int(v) for v in rng.integers(0, N + 1, P)]
    return Chain(units), law, pattern, (k, la, t)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), P=st.integers(1, 4), N=st.integers(1, 6))
def test_fixed_order_law_matches_exact_chain(seed: int, P: int, N: int) -> None:
    chain, law, pattern, _ = _random_chain(seed, P, N)
    # critical lengths: the detected order gives the exact sorted critical lengths
    exact = np.asarray(chain.critical_lengths(pattern), dtype=float)
    exact = exact[~np.isnan(exact)]
    order = lw.critical_order(law, pattern)
    ours = []
    for r, unit in enumerate(order):
        d = {j: (lw.II if rr >= r else lw.III) for rr, j in enumerate(order)}
        br = lw.Branch("critical", tuple(sorted(d.items())), unit)
        assert all(v <= 1e-12 for v in lw.branch_residuals(law, pattern, None, br))
        ours.append(lw.critical_length(law, pattern, br))
    np.testing.assert_allclose(ours, exact, rtol=0, atol=1e-13)
    # force, stiffness and active-lobe loads at lengths across the whole range
    tab = chain.table(pattern)
    L0 = float(tab.slack_length[0])
    for L in np.linspace(max(L0 - 0.002, 0.001), L0 + 0.012, 17):
        br = lw.detect_length_branch(law, pattern, float(L))
        assert all(v <= 1e-12 for v in lw.branch_residuals(law, pattern, float(L), br))
        f, s = lw.force_at_length(law, pattern, float(L), br)
        assert f == pytest.approx(float(tab.force(L)[0]), abs=1e-12)
        if f > 0:
            assert s == pytest.approx(float(tab.stiffness(L)[0]), rel=1e-9)
            lf = tab.lobe_forces(L)[0]
            act = chain.active_masks(np.array(pattern))[0][0]
            np.testing.assert_allclose(sorted(lw.lobe_loads(law, pattern, float(L), br)),
                                       sorted(lf[act]), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), P=st.integers(1, 4), N=st.integers(1, 6))
def test_certificate_vectorised_law_matches_exact_chain(seed: int, P: int, N: int) -> None:
    chain, _, pattern, (k, la, t) = _random_chain(seed, P, N)
    v = _Law(k[None], la, t, 0.5)
    tab = chain.table(pattern)
    F = np.array([[0.0, 0.3, 1.1, 2.5]])
    np.testing.assert_allclose(v.length_at_force(pattern, F)[0], tab.length_at_force(F[0])[0], atol=1e-13)
    L = np.linspace(float(tab.slack_length[0]) - 0.002, float(tab.slack_length[0]) + 0.015, 40)
    np.testing.assert_allclose(v.force_at_length(pattern, L)[0], tab.force(L)[0], atol=1e-11)
    lu = v.ultimate_length(pattern)[0]
    assert lu == pytest.approx(float(tab.ultimate_length()[0]), abs=1e-13) or (
        np.isinf(lu) and np.isinf(tab.ultimate_length()[0]))
    full = [N] * P
    bf = v.blocked_force()[0]
    assert bf == pytest.approx(float(chain.force(float(np.sum(la + t)), full)), rel=1e-12)


def test_one_unit_critical_length_is_its_stop_by_hand() -> None:
    # a single partially active unit hardens when it reaches its stop: L_c = l_a + t, any k
    law = lw.numeric_law(np.full((1, 6), 137.0), np.array([0.019]), np.array([0.0042]), 0.5)
    br = lw.detect_critical_branch(law, [2], 0)
    assert lw.critical_length(law, [2], br) == pytest.approx(0.0232, abs=1e-15)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), P=st.integers(2, 4), N=st.integers(2, 6))
def test_certificate_critical_length_bounds_are_the_exact_range(seed: int, P: int, N: int) -> None:
    # on a box of unit scales the critical length of unit i rises with its own scale and falls
    # with every other one, so its range over the box is attained at two corners; the bound
    # (unit i's own term at its stop, the other units' lines at the opposite corner) must equal
    # the exact model's critical length at those corners, and hold every point inside
    from dma_opt.design.certify import _eps_tables, _Pair

    rng = np.random.default_rng(seed)
    eps = rng.uniform(0.9, 1.1, (1, P, N))  # one sample's lobe multipliers
    la = rng.uniform(0.017, 0.021, P)
    t = rng.uniform(0.003, 0.005, P)
    pattern = [int(v) for v in rng.integers(1, N, P)]  # every unit partially active
    lo = rng.uniform(60.0, 150.0, (1, P))
    hi = lo * rng.uniform(1.0, 1.4, (1, P))
    pair = _Pair(lo, hi, np.zeros(1, dtype=int), _eps_tables(eps), la, t, 0.5)
    fc, part = pair.law.critical(pattern)
    b_lo, b_hi = pair.split(pair.law.length_at_force(pattern, fc, swap=True, own_stop=True))

    def chain_at(scale: np.ndarray) -> Chain:
        k = scale[:, None] * eps[0]
        return Chain([UnitParams(n_motor_units=N, stiffness=tuple(k[i]), rest_active=float(la[i]),
                                 rest_inactive=float(la[i] + t[i]), holding_force=0.5)
                      for i in range(P)])

    def crit(scale: np.ndarray) -> np.ndarray:  # unsorted: the critical length of every unit
        tab = chain_at(scale).table(pattern)
        return tab.length_at_force(tab.critical_forces[0])[0]

    for a, i in enumerate(part):
        low_corner = hi[0].copy()
        low_corner[i] = lo[0, i]
        high_corner = lo[0].copy()
        high_corner[i] = hi[0, i]
        assert b_lo[0, a] == pytest.approx(crit(low_corner)[i], abs=1e-13)
        assert b_hi[0, a] == pytest.approx(crit(high_corner)[i], abs=1e-13)
    for _ in range(5):
        z = np.exp(rng.uniform(np.log(lo[0]), np.log(hi[0])))
        c = crit(z)[part]
        assert np.all(c >= b_lo[0] - 1e-13) and np.all(c <= b_hi[0] + 1e-13)
