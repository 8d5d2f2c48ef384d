"""Properties of the exact chain model over random chains (hypothesis, derandomized).

* force continuous and non-decreasing in length: on a sorted grid ``0 <= F(L_{t+1}) - F(L_t)``
  ``<= K_max (L_{t+1} - L_t) + 1e-12`` with ``K_max`` the chain stiffness with every lobe loaded
  (a Lipschitz bound, so no jumps), and no jump across each kink (``|F(x+d) - F(x-d)| <= 2 K_max d``);
* stiffness non-decreasing (hardening) on the same grid;
* permutation invariance for identical units (1e-12 N);
* stiffness ``N k / P`` past the last critical length (identical lobes, with and without failures);
* batched results equal per-pattern results (exactly);  Bundle force = sum of chain forces.
"""

from __future__ import annotations

import itertools
import os

import dma_opt_tests_model_oracles as O
import numpy as np
import pytest
from dma_opt_tests_model_helpers import make_chain
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dma_opt.model import Bundle, Chain, UnitParams, default_chain, enumerate_patterns

# DMA_OPT_MODEL_EXAMPLES=2000 for a long local hunt; CI uses the default (derandomized)
N_EXAMPLES = int(os.environ.get("DMA_OPT_MODEL_EXAMPLES", "60"))
SETTINGS = settings(
    max_examples=N_EXAMPLES,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


@st.composite
def chain_and_pattern(draw, identical_lobes=False):
    raws = draw(O.raw_units_strategy(st, identical_lobes=identical_lobes))
    counts = np.array([draw(st.integers(0, len(r.healthy))) for r in raws], dtype=np.int64)
    return raws, make_chain(raws), counts


def _kmax(raws) -> float:
    return 1.0 / sum(1.0 / sum(r.k) for r in raws)


@SETTINGS
@given(chain_and_pattern())
def test_force_continuous_nondecreasing_and_hardening(case):
    raws, chain, p = case
    l0 = chain.slack_length(p)
    crit = chain.critical_lengths(p)
    top = (crit.max() if crit.size else l0) + 0.02
    x = np.linspace(max(0.0, l0 - 0.005), top, 2001)
    f = chain.force(x, p)
    s = chain.stiffness(x, p)
    kmax = _kmax(raws)
    df = np.diff(f)
    assert np.all(df >= -1e-12)
    assert np.all(df <= kmax * np.diff(x) * (1 + 1e-9) + 1e-12)
    assert np.all(np.diff(s) >= -1e-9 * kmax)
    assert np.all(s <= kmax * (1 + 1e-12))
    assert np.all(f[x <= l0] == 0.0)
    # no jump across any kink of the table
    tab = chain.table(p)
    kinks = tab.breaks_length[0][np.isfinite(tab.breaks_length[0])]
    d = 1e-9
    jump = chain.force(kinks + d, p) - chain.force(np.maximum(kinks - d, 0.0), p)
    assert np.all(np.abs(jump) <= 2 * kmax * d + 1e-12)


@settings(max_examples=40, derandomize=True, deadline=None)
@given(
    st.integers(1, 6),
    st.integers(2, 5),
    st.floats(20.0, 400.0),
    st.floats(0.010, 0.030),
    st.floats(0.001, 0.008),
    st.data(),
)
def test_permutation_invariance_identical_units(n, P, k, la, stroke, data):
    chain = Chain(
        UnitParams(
            n_motor_units=n,
            stiffness=k,
            rest_active=la,
            rest_inactive=la + stroke,
            holding_force=1.0,
        ),
        n_units=P,
    )
    p = np.array(data.draw(st.lists(st.integers(0, n), min_size=P, max_size=P)))
    perm = np.array(data.draw(st.permutations(list(range(P)))))
    x = np.linspace(0.0, P * (la + stroke) + 0.03, 301)
    np.testing.assert_allclose(chain.force(x, p[perm]), chain.force(x, p), atol=1e-12, rtol=0)
    np.testing.assert_allclose(
        chain.stiffness(x, p[perm]), chain.stiffness(x, p), rtol=1e-12, atol=0
    )
    np.testing.assert_allclose(
        chain.unit_lengths(x, p[perm]), chain.unit_lengths(x, p)[:, perm], atol=1e-13, rtol=0
    )
    np.testing.assert_allclose(
        chain.critical_lengths(p[perm]), chain.critical_lengths(p), atol=1e-13, rtol=0
    )
    assert chain.ultimate_length(p[perm]) == pytest.approx(chain.ultimate_length(p), abs=1e-13)


@settings(max_examples=40, derandomize=True, deadline=None)
@given(
    st.integers(1, 6),
    st.integers(1, 5),
    st.floats(20.0, 400.0),
    st.floats(0.010, 0.030),
    st.floats(0.001, 0.008),
    st.data(),
)
def test_stiffness_nk_over_p_past_class_ii(n, P, k, la, stroke, data):
    # every unit past Class II: each at N k (Class I, III, or M = N in II), so 1/sum(1/(Nk)) = Nk/P
    # -- also with failed motor units: a failed lobe is an inactive lobe and still a spring
    failed = tuple(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    u = UnitParams(
        n_motor_units=n,
        stiffness=k,
        rest_active=la,
        rest_inactive=la + stroke,
        holding_force=1.0,
        failed=failed,
    )
    chain = Chain(u, n_units=P)
    p = np.array(data.draw(st.lists(st.integers(0, u.n_healthy), min_size=P, max_size=P)))
    crit = chain.critical_lengths(p)
    # past the last critical length (or the slack length if none) plus the stroke margin
    start = max(crit.max() if crit.size else 0.0, chain.slack_length(p)) + 1e-6
    x = start + np.linspace(0.0, 0.05, 11)
    np.testing.assert_allclose(chain.stiffness(x, p), n * k / P, rtol=1e-12, atol=0)
    # just before the first critical length the chain is strictly softer when some unit is in II
    if crit.size:
        assert chain.stiffness(crit.min() - 1e-9, p) < n * k / P * (1 - 1e-12)


@SETTINGS
@given(st.data())
def test_batched_equals_single(data):
    raws = data.draw(O.raw_units_strategy(st, max_units=3, max_lobes=4))
    chain = make_chain(raws)
    pats = np.array(
        [
            [data.draw(st.integers(0, len(r.healthy))) for r in raws]
            for _ in range(data.draw(st.integers(1, 6)))
        ],
        dtype=np.int64,
    )
    x = np.linspace(0.0, 0.2, 97)
    tab = chain.table(pats)
    bf, bs = tab.force(x), tab.stiffness(x)
    bul, bcl = tab.unit_lengths(x), tab.unit_classes(x)
    blf = tab.lobe_forces(x)
    bcrit, bult = tab.critical_lengths(), tab.ultimate_length()
    for b, p in enumerate(pats):
        assert np.array_equal(chain.force(x, p), bf[b])
        assert np.array_equal(chain.stiffness(x, p), bs[b])
        assert np.array_equal(chain.unit_lengths(x, p), bul[b])
        assert np.array_equal(chain.unit_classes(x, p), bcl[b])
        assert np.array_equal(chain.lobe_forces(x, p), blf[b])
        c = chain.critical_lengths(p)
        assert np.array_equal(c, bcrit[b][~np.isnan(bcrit[b])])
        assert chain.ultimate_length(p) == bult[b]
        assert chain.slack_length(p) == tab.slack_length[b]
    # the Chain-level batched call returns the same
    assert np.array_equal(chain.force(x, pats), bf)


def test_bundle_force_is_sum_of_chains():
    c1 = default_chain()
    c2 = Chain(
        UnitParams(n_motor_units=4, stiffness=80.0, rest_active=0.02, rest_inactive=0.025),
        n_units=3,
    )
    b = Bundle([c1, c2])
    pats = [[4, 0, 1, 3], [2, 4, 0]]
    x = np.linspace(0.05, 0.12, 501)
    f = b.force(x, pats)
    np.testing.assert_allclose(f, c1.force(x, pats[0]) + c2.force(x, pats[1]), atol=1e-12, rtol=0)
    np.testing.assert_allclose(
        b.stiffness(x, pats),
        c1.stiffness(x, pats[0]) + c2.stiffness(x, pats[1]),
        rtol=1e-12,
        atol=0,
    )
    forces = b.chain_forces(x, pats)
    np.testing.assert_allclose(forces[0], c1.force(x, pats[0]), atol=0, rtol=0)
    assert b.slack_length(pats) == pytest.approx(
        min(c1.slack_length(pats[0]), c2.slack_length(pats[1])), abs=1e-15
    )
    assert b.ultimate_length(pats) == pytest.approx(
        min(c1.ultimate_length(pats[0]), c2.ultimate_length(pats[1])), abs=1e-15
    )
    np.testing.assert_allclose(
        b.critical_lengths(pats),
        np.sort(np.concatenate([c1.critical_lengths(pats[0]), c2.critical_lengths(pats[1])])),
        atol=0,
        rtol=0,
    )


# ---------------------------------------------------------------------------------------------
# Counts (docs/actuator.md; the paper's Sec. 2.4)
# ---------------------------------------------------------------------------------------------
def test_pattern_counts_n6_p4():
    pats = enumerate_patterns(6, 4)
    assert pats.shape == (210, 4)  # C(N + P, P) = C(10, 4)
    # brute force: the multisets of 4 counts in 0..6 (sorted tuples of every ordered pattern)
    multisets = {tuple(sorted(t, reverse=True)) for t in itertools.product(range(7), repeat=4)}
    assert {tuple(r) for r in pats} == multisets
    assert len({tuple(r) for r in pats}) == 210  # no duplicates
    assert [tuple(r) for r in pats] == sorted(tuple(r) for r in pats)  # sorted
    levels = pats.sum(axis=1)
    assert sorted(set(levels.tolist())) == list(range(25))  # N P + 1 = 25 levels
    lv8 = enumerate_patterns(6, 4, level=8)
    # partitions of 8 into <= 4 parts, none above 6: 15 partitions of 8 minus (8) and (7,1)
    assert len(lv8) == 13 == int((levels == 8).sum())
    assert {(4, 3, 1, 0), (6, 2, 0, 0), (2, 2, 2, 2)} <= {
        tuple(sorted(r, reverse=True)) for r in lv8
    }
    assert enumerate_patterns(6, 4, ordered=True).shape == (2401, 4)  # (N + 1)^P


def test_distinct_force_laws_are_210():
    # The physical claim behind C(N+P, P): the 2401 ordered patterns give exactly 210 distinct
    # force-length curves (identical units commute; different multisets differ).  Curves are
    # compared on a grid that crosses every slack and critical length: within a multiset they
    # agree to 1e-12 N, between multisets they differ somewhere by more than 1e-4 N.
    c = default_chain()
    ordered = enumerate_patterns(6, 4, ordered=True)
    x = np.linspace(0.07, 0.12, 4001)
    f = c.table(ordered).force(x)
    key = [tuple(sorted(r, reverse=True)) for r in ordered]
    reps: dict[tuple, np.ndarray] = {}
    for k_, row in zip(key, f):
        if k_ in reps:
            np.testing.assert_allclose(row, reps[k_], atol=1e-12, rtol=0)
        else:
            reps[k_] = row
    assert len(reps) == 210
    curves = np.array(list(reps.values()))
    for i in range(len(curves) - 1):
        gap = np.abs(curves[i + 1 :] - curves[i]).max(axis=-1)
        assert gap.min() > 1e-4


@settings(max_examples=200, derandomize=True, deadline=None)
@given(st.integers(1, 5), st.integers(1, 7), st.data())
def test_toggle_count_is_min_over_orderings(P, N, data):
    from dma_opt.model import toggle_count

    a = data.draw(st.lists(st.integers(0, N), min_size=P, max_size=P))
    b = data.draw(st.lists(st.integers(0, N), min_size=P, max_size=P))
    # brute force over every renumbering of the units of b
    best = min(sum(abs(x - y) for x, y in zip(a, perm)) for perm in itertools.permutations(b))
    assert toggle_count(a, b) == best
    assert toggle_count(a, b, identical=False) == sum(abs(x - y) for x, y in zip(a, b))


@SETTINGS
@given(chain_and_pattern())
def test_unit_lengths_sum_to_chain_length_and_lobes_to_force(case):
    # closure: sum_i l_i = L at every length (slack region: the documented scaling convention);
    # statics: each unit's lobe forces sum to the chain force (1e-12 N)
    raws, chain, p = case
    l0 = chain.slack_length(p)
    x = np.linspace(0.5 * l0, l0 + 0.05, 301)
    ul = chain.unit_lengths(x, p)
    np.testing.assert_allclose(ul.sum(axis=-1), x, atol=1e-13, rtol=0)
    f = chain.force(x, p)
    lf = chain.lobe_forces(x, p).sum(axis=-1)  # (n, P)
    np.testing.assert_allclose(lf, np.repeat(f[:, None], len(raws), axis=1), atol=1e-12, rtol=0)


def test_chain_patterns_and_toggle_matrix():
    from dma_opt.model.pattern_sets import chain_patterns, toggle_matrix

    c = default_chain()
    pats = chain_patterns(c)
    assert pats.shape == (210, 4)
    assert len(chain_patterns(c, max_level=8)) == int((pats.sum(axis=1) <= 8).sum())
    assert np.all(chain_patterns(c, max_level=8).sum(axis=1) <= 8)
    # heterogeneous (one unit with 2 failed motor units): ordered, 5 * 7^3 patterns
    het = Chain([UnitParams(failed=(True, True, False, False, False, False))] + [UnitParams()] * 3)
    hp = chain_patterns(het)
    assert hp.shape == (5 * 7**3, 4)
    assert hp[:, 0].max() == 4
    # toggle matrix against brute force over orderings (identical) and in place (heterogeneous)
    sub = pats[::17]
    tm = toggle_matrix(c, sub)
    for i, a in enumerate(sub):
        for j, b in enumerate(sub):
            best = min(
                sum(abs(x - y) for x, y in zip(a, perm)) for perm in itertools.permutations(b)
            )
            assert tm[i, j] == best
    hs = hp[::97]
    assert np.array_equal(toggle_matrix(het, hs), np.abs(hs[:, None] - hs[None]).sum(-1))


@pytest.mark.parametrize("N, P", [(0, 1), (0, 3), (1, 1), (1, 5), (3, 2), (4, 4), (6, 4), (8, 4), (2, 7), (5, 3)])
def test_identical_unit_patterns_equal_the_sorted_multisets(N, P):
    # the patterns of identical units read in the order they are generated equal the multisets
    # as non-increasing tuples, lexicographically sorted, built independently; with a level too
    want = sorted({tuple(sorted(t, reverse=True)) for t in itertools.product(range(N + 1), repeat=P)})
    pats = enumerate_patterns(N, P)
    assert pats.dtype == np.int64 and pats.shape == (len(want), P) and pats.flags.c_contiguous
    assert [tuple(r) for r in pats.tolist()] == want
    for lv in {0, N * P // 2, N * P, N * P + 1}:
        got = enumerate_patterns(N, P, level=lv)
        assert [tuple(r) for r in got.tolist()] == [w for w in want if sum(w) == lv]
