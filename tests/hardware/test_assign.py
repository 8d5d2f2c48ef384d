"""Assignment of counts to motor units: exhaustive toggle-minimality, failed units, duty, force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dma_opt.errors import InfeasibleError
from dma_opt.hardware.assign import (
    Assigner,
    AssignmentSettings,
    assign_counts,
    unit_force_deviation,
)
from dma_opt.model.chain import Chain
from dma_opt.model.unit import UnitParams


def _all_masks(N, n, failed):
    healthy = [j for j in range(N) if not failed[j]]
    for S in itertools.combinations(healthy, n):
        m = np.zeros(N, dtype=bool)
        m[list(S)] = True
        yield m


@settings(max_examples=60, deadline=None, derandomize=True)
@given(N=st.integers(2, 5), seed=st.integers(0, 10_000))
def test_toggle_minimal_per_step_exhaustive(N, seed):
    """Every step's toggles equal the minimum over all allowed masks (enumerated)."""
    rng = np.random.default_rng(seed)
    failed = tuple(bool(b) for b in rng.random(N) < 0.25)
    if all(failed):
        failed = (False,) + failed[1:]
    u = UnitParams(n_motor_units=N, failed=failed)
    chain = Chain(u, n_units=2)
    H = N - sum(failed)
    counts = rng.integers(0, H + 1, size=(12, 2))
    a = Assigner(chain, 0.01)
    prev = np.zeros((1, 2, N), dtype=bool)
    for k in range(len(counts)):
        m = a.step([counts[k]])
        assert not (m[0][:, np.array(failed)]).any()
        assert np.array_equal(m[0].sum(axis=-1), counts[k])
        for i in range(2):
            best = min(int((x != prev[0, i]).sum()) for x in _all_masks(N, counts[k, i], failed))
            assert int((m[0, i] != prev[0, i]).sum()) == best
        prev = m
    assert a.extra_toggles == 0


def test_whole_sequence_minimal_exhaustive():
    """Over a short sequence, the total toggles equal the minimum over all mask sequences."""
    N = 3
    chain = Chain(UnitParams(n_motor_units=N), n_units=1)
    counts = [1, 2, 1, 0, 2, 3, 1]
    got = assign_counts(chain, np.array(counts)[:, None], 0.01)
    tog = int(np.sum(got[1:] != got[:-1])) + int(got[0].sum())
    best = None
    options = [list(_all_masks(N, n, (False,) * N)) for n in counts]
    for seq in itertools.product(*options):
        t = int(seq[0].sum()) + sum(int((a != b).sum()) for a, b in zip(seq[1:], seq[:-1]))
        best = t if best is None else min(best, t)
    assert tog == best == sum(abs(b - a) for a, b in zip([0] + counts[:-1], counts))


def test_thermal_spread_even():
    """A unit toggling between 1 and 0 motor units rotates through all of them."""
    chain = Chain(UnitParams(n_motor_units=4), n_units=1)
    counts = np.tile(np.array([[1], [1], [1], [1], [0], [0]]), (8, 1))
    m = assign_counts(chain, counts, 0.01)
    on = m[:, 0, 0].sum(axis=0)
    assert on.sum() == 32 and on.tolist() == [8, 8, 8, 8]


def test_deterministic():
    chain = Chain(UnitParams(), n_units=4)
    rng = np.random.default_rng(1)
    counts = rng.integers(0, 7, size=(50, 4))
    a = assign_counts(chain, counts, 0.01)
    b = assign_counts(chain, counts, 0.01)
    assert np.array_equal(a, b)


def test_never_failed_and_count_checked():
    u = UnitParams(failed=(True, False, True, False, False, False))
    chain = Chain(u, n_units=4)
    m = assign_counts(chain, np.array([[4, 4, 0, 1], [3, 0, 2, 4]]), 0.01)
    assert not m[:, 0, :, 0].any() and not m[:, 0, :, 2].any()
    from dma_opt.errors import PatternError

    with pytest.raises(PatternError, match="4 healthy"):
        assign_counts(chain, np.array([[5, 0, 0, 0]]), 0.01)


def test_mark_failed_during_run():
    chain = Chain(UnitParams(n_motor_units=3), n_units=1)
    a = Assigner(chain, 0.01)
    m0 = a.step([np.array([2])])
    j = int(np.flatnonzero(m0[0, 0])[0])
    a.mark_failed(0, 0, j)
    m1 = a.step([np.array([2])])
    assert not m1[0, 0, j] and m1[0, 0].sum() == 2


def test_duty_limit():
    """Duty 0.5 over 4 steps: a coil may be on at most 2 of any 4 steps."""
    chain = Chain(UnitParams(n_motor_units=2), n_units=1)
    s = AssignmentSettings(duty_limit=0.5, duty_window=4, switch_on_time=0, switch_off_time=0)
    m = assign_counts(chain, np.ones((40, 1), dtype=int), 0.01, s)
    x = m[:, 0, 0].astype(int)
    for j in range(2):
        w = np.convolve(x[:, j], np.ones(4, dtype=int), mode="valid")
        assert w.max() <= 2
    assert np.all(m[:, 0, 0].sum(axis=-1) == 1)
    with pytest.raises(InfeasibleError, match="duty limit"):
        assign_counts(chain, np.full((10, 1), 2), 0.01, s)


def test_unit_force_deviation_hand_derived():
    # lobes k = (100, 200), l_a = 0.019, l_o = 0.023: swapping which one is on changes the law
    u = UnitParams(n_motor_units=2, stiffness=(100.0, 200.0))
    ch = Chain(u, n_units=1)
    a = np.array([True, False])
    b = np.array([False, True])
    # beyond 0.023 both laws are affine: F_a - F_b = 100 (l - .019) + 200 (l - .023)
    #   - 100 (l - .023) - 200 (l - .019) = 100 * .004 - 200 * .004 = -0.4 N
    assert unit_force_deviation(ch, 0, a, b) == pytest.approx(0.4, abs=1e-12)
    assert unit_force_deviation(ch, 0, a, a) == 0.0


def test_force_tolerance_restricts_and_chain_bound_holds():
    u = UnitParams(n_motor_units=4, stiffness=(100.0, 104.0, 130.0, 101.0))
    ch = Chain(u, n_units=3)
    tol = 0.02
    s = AssignmentSettings(force_tolerance=tol, switch_on_time=0, switch_off_time=0)
    rng = np.random.default_rng(5)
    counts = rng.integers(0, 5, size=(40, 3))
    m = assign_counts(ch, counts, 0.01, s)
    L = np.linspace(0.0, 0.12, 600)
    for k in range(len(counts)):
        planned = ch.force(L, counts[k])
        got = ch.force(L, m[k, 0])
        assert np.max(np.abs(got - planned)) <= tol + 1e-9
        for i in range(3):
            plan = np.zeros(4, dtype=bool)
            plan[: counts[k, i]] = True
            assert unit_force_deviation(ch, i, m[k, 0, i], plan) <= tol + 1e-12
    # without the tolerance, the thermal rotation uses the stiff lobe 2 for some count-1 steps
    free = assign_counts(ch, counts, 0.01, AssignmentSettings(switch_on_time=0,
                                                              switch_off_time=0))
    dev = max(np.max(np.abs(ch.force(L, free[k, 0]) - ch.force(L, counts[k])))
              for k in range(len(counts)))
    assert dev > tol


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), split=st.integers(1, 15))
def test_record_continues_exactly_as_if_the_assigner_had_chosen(seed, split):
    """An assigner that records another's first ``split`` states (``record``) then assigns the
    rest chooses exactly what the other chooses: the duty window, on-time and toggle history
    carry over."""
    rng = np.random.default_rng(seed)
    chain = Chain(UnitParams(n_motor_units=5), n_units=2)
    s = AssignmentSettings(duty_limit=0.6, duty_window=5)
    counts = rng.integers(0, 3, size=(20, 2))
    a = Assigner((chain,), 0.01, s)
    want = [a.step([c]) for c in counts]
    b = Assigner((chain,), 0.01, s)
    for m in want[:split]:
        b.record(m)
    got = want[:split] + [b.step([c]) for c in counts[split:]]
    for k, (x, y) in enumerate(zip(want, got, strict=True)):
        assert np.array_equal(x, y), f"step {k}"
    assert b.extra_toggles == a.extra_toggles
