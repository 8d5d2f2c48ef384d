"""Method I and II quantizers, the lookup table file, pull-out and saturation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dma_opt.control.quantize import (
    LinearQuantizer,
    PairQuantizer,
    TableMismatchError,
    TableQuantizer,
    align_pattern,
)
from dma_opt.io import load_lookup_table, save_lookup_table
from dma_opt.model import Chain, UnitParams, default_chain
from dma_opt.model.loads import AntagonisticLoad
from dma_opt.model.pattern_sets import chain_patterns
from dma_opt.model.patterns import toggle_count


@pytest.fixture(scope="module")
def q2(chain, table):
    return TableQuantizer(chain, table)


def _exhaustive(chain, command, length, previous):
    """Independent reference: exact forces of every pattern, then the stated rules in Python."""
    pats = chain_patterns(chain)
    F = chain.table(pats).force(length)
    ult = chain.table(pats).ultimate_length()
    best = None
    for p, f, u in zip(pats, F, ult, strict=True):
        if u < length:
            continue
        key = (abs(f - command), toggle_count(previous, p), int(p.sum()))
        if best is None or key[0] < best[0][0] - 1e-9 or (
            abs(key[0] - best[0][0]) <= 1e-9 and key[1:] < best[0][1:]
        ):
            best = (key, p, f)
    return best


def test_table_shape_and_default_grid(chain, table):
    assert table.forces.shape == (210, 1000)
    assert table.grid[0] == pytest.approx(0.076)
    h = table.grid[1] - table.grid[0]
    assert table.grid[-2] == pytest.approx(0.102, abs=1e-12)  # last breakpoint, one cell to go
    assert table.grid[-1] == pytest.approx(0.102 + h, abs=1e-12)


def test_method_two_equals_exhaustive_on_grid(chain, table, q2):
    rng = np.random.default_rng(11)
    for _ in range(60):
        L = float(table.grid[rng.integers(0, 1000)])
        u = float(rng.uniform(-0.5, 3.5))
        prev = chain_patterns(chain)[rng.integers(0, 210)]
        got = q2.quantize(u, L, prev)
        key, _p, _f = _exhaustive(chain, u, L, prev)
        assert abs(got.force - u) == pytest.approx(key[0], abs=1e-9)
        assert toggle_count(prev, got.pattern) == key[1]
        assert int(got.pattern.sum()) == key[2]


def test_method_two_off_grid_within_interpolation_bound(chain, table, q2):
    bound = table.interpolation_error_bound()
    assert 0 < bound < 5e-3
    pats = chain_patterns(chain)
    tab = chain.table(pats)
    rng = np.random.default_rng(5)
    for _ in range(60):
        L = float(rng.uniform(0.077, 0.101))
        u = float(rng.uniform(0.0, 3.0))
        got = q2.quantize(u, L)
        F = tab.force(L)
        ok = tab.ultimate_length() >= L
        true_best = np.min(np.abs(F[ok] - u))
        true_got = abs(float(chain.force(L, got.pattern)) - u)
        assert true_got <= true_best + 2 * bound + 1e-12
        assert chain.ultimate_length(got.pattern) >= L


def test_outside_the_grid_is_exact(chain, q2):
    pats = chain_patterns(chain)
    for L in (0.060, 0.0755, 0.105, 0.12):
        np.testing.assert_allclose(q2.forces_at(L), chain.table(pats).force(L), atol=1e-9)
    r = q2.quantize(-0.3, 0.07)  # every chain slack: nothing below 0 N
    assert r.force == 0.0 and r.saturated == "low"


def test_ties_prefer_fewer_toggles_then_lower_level(chain, q2):
    # slack chain: every pattern gives 0 N, so all tie; stay put, or the lowest level from off
    assert q2.quantize(0.0, 0.080, np.array([2, 1, 0, 0])).pattern.tolist() == [2, 1, 0, 0]
    assert q2.quantize(0.0, 0.080, np.array([0, 0, 0, 0])).pattern.tolist() == [0, 0, 0, 0]


def test_pullout_respected_with_lookahead(chain, q2):
    got = q2.quantize(4.0, 0.0950, length_next=0.0953)
    assert chain.ultimate_length(got.pattern) >= 0.0953
    assert q2.quantize(4.0, 0.0950).pattern.tolist() == [6, 6, 6, 6]  # holds to 0.09505 m
    unconstrained = TableQuantizer(chain, q2.table, respect_pullout=False).quantize(4.0, 0.0953)
    assert chain.ultimate_length(unconstrained.pattern) < 0.0953  # the cap mattered


def test_saturation_is_reported(q2):
    hi = q2.quantize(50.0, 0.09)
    assert hi.saturated == "high"
    lo = q2.quantize(-5.0, 0.095)
    assert lo.saturated == "low" and lo.pattern.tolist() == [0, 0, 0, 0]
    assert q2.quantize(1.0, 0.09).saturated == ""


def test_table_file_round_trip_and_refusal(tmp_path, chain, table):
    path = save_lookup_table(table, tmp_path / "t.npz")
    back = load_lookup_table(path, chain)
    np.testing.assert_array_equal(back.forces, table.forces)
    np.testing.assert_array_equal(back.patterns, table.patterns)
    other = Chain(UnitParams(stiffness=110.0), n_units=4)
    with pytest.raises(TableMismatchError, match="stiffness"):
        load_lookup_table(path, other)
    with pytest.raises(TableMismatchError, match="n_units"):
        load_lookup_table(path, default_chain(3))
    with pytest.raises(TableMismatchError):
        TableQuantizer(other, table)
    # stored as plain arrays: readable without pickle
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == {"patterns", "grid", "forces", "ultimate_length", "meta"}


def test_table_matches_exact_forces(chain, table):
    pats = table.patterns
    rng = np.random.default_rng(2)
    idx = rng.integers(0, table.grid.size, 20)
    np.testing.assert_allclose(table.forces[:, idx], chain.table(pats).force(table.grid[idx]),
                               atol=1e-12)


# --- Method I ---------------------------------------------------------------------------------
def test_method_one_exact_past_every_critical_length(chain):
    q1 = LinearQuantizer(chain)
    # at 0.1 m every unit of an evenly spread pattern is past its stop (Class I/III): exact scaling
    for n in range(25):
        F = float(chain.force(0.1, q1.spread(n)))
        assert F == pytest.approx(q1.linear_force(0.1, n), abs=1e-12)


@settings(max_examples=150, deadline=None)
@given(u=st.floats(0.05, 3.0), L=st.floats(0.078, 0.1))
def test_method_one_within_stated_bound(u, L):
    default_chain()
    q1 = _q1()
    r = q1.quantize(u, L)
    if r.saturated or r.pullout_limited or r.force <= 0:
        return
    assert abs(r.force - u) <= q1.error_bound(r.pattern, r.force) + 1e-12


_Q1: list = []


def _q1() -> LinearQuantizer:
    if not _Q1:
        _Q1.append(LinearQuantizer(default_chain()))
    return _Q1[0]


def test_method_one_bound_is_tight_in_class_two(chain):
    # [1,1,1,1] at its slack length + tiny: Class II everywhere, the Class-II term dominates
    q1 = LinearQuantizer(chain)
    p = q1.spread(4)
    assert p.tolist() == [1, 1, 1, 1]
    L = float(chain.slack_length(p)) + 1e-4
    F = float(chain.force(L, p))
    gap = F - q1.linear_force(L, 4)
    assert gap == pytest.approx(q1.error_bound(p, F) - q1.K * q1.l_t / 12, rel=1e-9)


def test_method_one_spread_respects_failures():
    u = UnitParams(failed=(True, True, False, False, False, False))
    ch = Chain([UnitParams(), u, UnitParams(), UnitParams()])
    q1 = LinearQuantizer(ch)
    p = q1.spread(22)
    assert p[1] == 4 and p.sum() == 22
    assert q1.n_max == 22


def test_method_one_refuses_heterogeneous_lobes():
    ch = Chain([UnitParams(stiffness=100.0), UnitParams(), UnitParams(), UnitParams()])
    with pytest.raises(ValueError, match="Method II"):
        LinearQuantizer(ch)


def test_method_one_pullout_lowers_level(chain):
    q1 = LinearQuantizer(chain)
    free = LinearQuantizer(chain, respect_pullout=False).quantize(2.0, 0.0953)
    assert chain.ultimate_length(free.pattern) < 0.0953
    r = q1.quantize(2.0, 0.0953)
    assert r.pullout_limited and r.saturated == "high"
    assert chain.ultimate_length(r.pattern) >= 0.0953
    assert r.pattern.sum() < free.pattern.sum()


# --- alignment and pairs -------------------------------------------------------------------------
@settings(max_examples=100, deadline=None)
@given(a=st.lists(st.integers(0, 6), min_size=4, max_size=4),
       b=st.lists(st.integers(0, 6), min_size=4, max_size=4))
def test_alignment_reaches_least_toggles(a, b):
    a, b = np.array(a), np.array(b)
    aligned = align_pattern(a, b)
    assert sorted(aligned.tolist()) == sorted(b.tolist())
    assert np.abs(aligned - a).sum() == toggle_count(a, b)


def test_pair_method_two_equals_exhaustive(chain):
    load = AntagonisticLoad()
    pq = PairQuantizer((chain, chain), load, "II")
    pats = chain_patterns(chain)
    rng = np.random.default_rng(8)
    for _ in range(8):
        x = float(rng.choice(pq.qa.table.grid[(pq.qa.table.grid > 0.088) & (pq.qa.table.grid < 0.093)]))
        xb = load.fixture_distance - x
        u = float(rng.uniform(-2, 2))
        got = pq.quantize(u, x)
        FA = chain.table(pats).force(x)
        FB = chain.table(pats).force(xb)
        ok = (chain.table(pats).ultimate_length()[:, None] >= x) & (
            chain.table(pats).ultimate_length()[None, :] >= xb)
        net = FB[None, :] - FA[:, None]
        best = np.min(np.abs(net[ok] - u))
        # pair forces come from the table interpolated at xb (off-grid): allow its bound
        assert abs(got.force - u) <= best + 2 * pq.qb.table.interpolation_error_bound()


def test_pair_method_one_uses_one_chain_at_a_time(chain):
    load = AntagonisticLoad()
    pq = PairQuantizer((chain, chain), load, "I")
    x = 0.0945  # both chains taut when all off (slack 92 mm); B spans 95.5 mm
    f_off = float(chain.force(load.fixture_distance - x, [0, 0, 0, 0])) - float(chain.force(x, [0, 0, 0, 0]))
    r0 = pq.quantize(f_off, x)
    assert [p.tolist() for p in r0.patterns] == [[0] * 4, [0] * 4]
    assert r0.force == pytest.approx(f_off, abs=1e-12)
    up = pq.quantize(f_off + 0.3, x)  # B must pull harder, A stays off
    assert up.patterns[0].tolist() == [0] * 4 and up.patterns[1].sum() > 0
    down = pq.quantize(f_off - 0.3, x)  # A must pull harder, B stays off
    assert down.patterns[1].tolist() == [0] * 4 and down.patterns[0].sum() > 0
    assert down.force < f_off < up.force
