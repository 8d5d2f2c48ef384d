"""Hand-derived values for small chains and for the default actuator (derivations in comments).

Notation (docs/actuator.md): a unit with ``N`` identical lobes of stiffness ``k``, ``M`` active,
stroke ``l_t = l_o - l_a``:  Class II ``f = M k (l - l_a)`` up to ``l_o`` (force ``M k l_t``), then
Class III ``f = N k l - k (M l_a + (N - M) l_o)``; Class I (M = 0) ``f = N k (l - l_o)``.
In series every unit carries the same ``F``; the chain stiffness is ``1 / sum_i 1/K_i``.
Tolerances: 1e-12 N on forces, 1e-13 m on lengths, 1e-9 N/m on stiffnesses (all absolute).
"""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.model import Chain, UnitClass, UnitParams, default_chain

F, L, K = 1e-12, 1e-13, 1e-9
Z, I, II, III = (int(c) for c in UnitClass)


# ---------------------------------------------------------------------------------------------
# (a) One unit, N = 2, k = 100 N/m, l_a = 0.010 m, l_o = 0.020 m (l_t = 0.010), F_hold = 1.2 N
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def one_unit() -> Chain:
    u = UnitParams(
        n_motor_units=2, stiffness=100.0, rest_active=0.010, rest_inactive=0.020, holding_force=1.2
    )
    return Chain(u, n_units=1)


def test_one_unit_one_active(one_unit):
    p = [1]
    # slack at l_a = 0.010; Class II: F = 100 (L - 0.010) up to L = l_o = 0.020 (F = 1 N)
    assert one_unit.slack_length(p) == pytest.approx(0.010, abs=L)
    assert one_unit.force(0.015, p) == pytest.approx(0.5, abs=F)
    assert one_unit.stiffness(0.015, p) == pytest.approx(100.0, abs=K)
    np.testing.assert_allclose(one_unit.critical_lengths(p), [0.020], atol=L)
    # Class III: F = 200 L - 100 (0.010 + 0.020) = 200 L - 3  ->  F(0.025) = 2 N, K = 200
    assert one_unit.force(0.025, p) == pytest.approx(2.0, abs=F)
    assert one_unit.stiffness(0.025, p) == pytest.approx(200.0, abs=K)
    assert np.array_equal(
        one_unit.unit_classes(np.array([0.005, 0.015, 0.025]), p), [[Z], [II], [III]]
    )
    # lobes at l = 0.025: active 100 (0.025 - 0.010) = 1.5 N, inactive 100 (0.025 - 0.020) = 0.5 N
    np.testing.assert_allclose(one_unit.lobe_forces(0.025, p), [[1.5, 0.5]], atol=F)
    # pull-out: active lobe 100 (l - 0.010) <= 1.2  ->  l <= 0.022, F = 200 * 0.022 - 3 = 1.4 N
    assert one_unit.ultimate_length(p) == pytest.approx(0.022, abs=L)
    assert one_unit.ultimate_force(p) == pytest.approx(1.4, abs=F)


def test_one_unit_inactive_and_full(one_unit):
    # M = 0: slack at l_o = 0.020, Class I, F = 200 (L - 0.020); no active lobe: no pull-out
    assert one_unit.slack_length([0]) == pytest.approx(0.020, abs=L)
    assert one_unit.force(0.023, [0]) == pytest.approx(0.6, abs=F)
    assert one_unit.unit_classes(0.023, [0])[0] == I
    assert one_unit.critical_lengths([0]).size == 0
    assert one_unit.ultimate_length([0]) == np.inf
    # M = N = 2: F = 200 (L - 0.010), Class II at every taut length, no critical length;
    # pull-out at 100 (l - 0.010) = 1.2 -> l = 0.022, F = 2.4 N
    assert one_unit.force(0.030, [2]) == pytest.approx(4.0, abs=F)
    assert one_unit.unit_classes(0.030, [2])[0] == II
    assert one_unit.critical_lengths([2]).size == 0
    assert one_unit.ultimate_length([2]) == pytest.approx(0.022, abs=L)
    assert one_unit.ultimate_force([2]) == pytest.approx(2.4, abs=F)


# ---------------------------------------------------------------------------------------------
# (b) Two units, N = 3, k = 100, l_a = 0.010, l_o = 0.014 (l_t = 0.004), F_hold = 0.5, p = [1 2]
#   unit A (M=1): II  f = 100 (l - 0.010) up to f = 0.4 at l = 0.014; III f = 300 l - 3.8
#   unit B (M=2): II  f = 200 (l - 0.010) up to f = 0.8 at l = 0.014; III f = 300 l - 3.4
#   L0 = 0.020; K = 1/(1/100 + 1/200) = 200/3 until F = 0.4 at L = 0.020 + 0.4 * 3/200 = 0.026;
#   then 1/(1/300 + 1/200) = 120 until F = 0.8 at L = 0.026 + 0.4/120 = 0.029333...;
#   then 1/(1/300 + 1/300) = 150 = N k / P.
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def two_units() -> Chain:
    u = UnitParams(
        n_motor_units=3, stiffness=100.0, rest_active=0.010, rest_inactive=0.014, holding_force=0.5
    )
    return Chain(u, n_units=2)


@pytest.mark.parametrize("p", [[1, 2], [2, 1]])  # identical units commute
def test_two_units_hand_values(two_units, p):
    c = two_units
    assert c.slack_length(p) == pytest.approx(0.020, abs=L)
    np.testing.assert_allclose(c.critical_lengths(p), [0.026, 0.026 + 0.4 / 120], atol=L)
    lens = np.array([0.023, 0.028, 0.031])
    # L = 0.023: F = (200/3) 0.003 = 0.2; l_A = 0.012, l_B = 0.011
    # L = 0.028: F = 0.4 + 120 * 0.002 = 0.64; l_A = (0.64 + 3.8)/300 = 0.0148, l_B = 0.0132
    # L = 0.031: F = 0.8 + 150 (0.031 - 0.0293333) = 1.05; l_A = 4.85/300, l_B = 4.45/300
    np.testing.assert_allclose(c.force(lens, p), [0.2, 0.64, 1.05], atol=F)
    np.testing.assert_allclose(c.stiffness(lens, p), [200 / 3, 120.0, 150.0], atol=K)
    want_l = np.array([[0.012, 0.011], [0.0148, 0.0132], [4.85 / 300, 4.45 / 300]])
    want_c = np.array([[II, II], [III, II], [III, III]])
    order = [0, 1] if p == [1, 2] else [1, 0]
    np.testing.assert_allclose(c.unit_lengths(lens, p), want_l[:, order], atol=L)
    assert np.array_equal(c.unit_classes(lens, p), want_c[:, order])
    # lobes at L = 0.031: A active 100 (4.85/300 - 0.010) = 0.61667, inactive 0.21667 (x2);
    # B active 100 (4.45/300 - 0.010) = 0.48333 (x2), inactive 0.08333; each unit sums to 1.05
    lf = c.lobe_forces(0.031, p)
    want_lf = np.array([[1.85 / 3, 0.65 / 3, 0.65 / 3], [1.45 / 3, 1.45 / 3, 0.25 / 3]])
    np.testing.assert_allclose(lf, want_lf[order], atol=F)
    # pull-out: A's active lobe in III carries (F + 3.8)/3 - 1 = 0.5 at F = 0.7 (B's only at 1.1)
    # L_ult = 0.026 + (0.7 - 0.4)/120 = 0.0285
    assert c.ultimate_force(p) == pytest.approx(0.7, abs=F)
    assert c.ultimate_length(p) == pytest.approx(0.0285, abs=L)
    assert c.length_at_force(0.64, p) == pytest.approx(0.028, abs=L)


# ---------------------------------------------------------------------------------------------
# (c) The default actuator (N = 6, k = 105, l_a = 0.019, l_o = 0.023, F_hold = 0.5), P = 4
# ---------------------------------------------------------------------------------------------
def test_default_pattern_4013():
    c = default_chain()
    p = [4, 0, 1, 3]
    # slack: three active units at l_a, one inactive at l_o: 3 * 0.019 + 0.023 = 0.080
    assert c.slack_length(p) == pytest.approx(0.080, abs=L)
    # initial stiffness 1/(1/420 + 1/630 + 1/105 + 1/315) = 105 / (1/4 + 1/6 + 1 + 1/3) = 60
    assert c.stiffness(0.0805, p) == pytest.approx(60.0, abs=K)
    # critical forces M k l_t = 0.42 M: 0.42 (M=1), 1.26 (M=3), 1.68 (M=4).
    # L(0.42) = 0.020 + 0.0236667 + 0.023 + 0.0203333 = 0.087
    # L(1.26) = 0.022 + 0.025 + (0.023 + 0.84/630) + 0.023 = 0.0943333
    # L(1.68) = 0.023 + 0.0256667 + 0.025 + (0.023 + 0.42/630) = 0.0973333
    np.testing.assert_allclose(
        c.critical_lengths(p), [0.087, 0.094 + 1 / 3000, 0.097 + 1 / 3000], atol=L
    )
    assert c.force(0.087, p) == pytest.approx(0.42, abs=F)
    # pull-out: the M=1 unit in III has active-lobe force F/6 + 5 (0.42)/6 = 0.5 at F = 0.9
    # (M=3: F/6 + 0.21 -> 1.74; M=4: F/6 + 0.14 -> 2.16), so F_ult = 0.9 N;
    # between 0.087 and L_ult the stiffness is 105 / (1/4 + 1/6 + 1/6 + 1/3) = 1260/11;
    # L_ult = 0.087 + 0.48 * 11/1260 = 0.0911905
    assert c.ultimate_force(p) == pytest.approx(0.9, abs=F)
    assert c.stiffness(0.089, p) == pytest.approx(1260 / 11, abs=K)
    assert c.ultimate_length(p) == pytest.approx(0.087 + 0.48 * 11 / 1260, abs=L)
    # past the last critical length every unit is at N k: 630 / 4 = 157.5
    assert c.stiffness(0.1, p) == pytest.approx(157.5, abs=K)
    # classes: slack; all taut below 0.087 (II, I, II, II); after each critical length
    cls = c.unit_classes(np.array([0.079, 0.085, 0.090, 0.095, 0.1]), p)
    assert np.array_equal(
        cls,
        [[Z, Z, Z, Z], [II, I, II, II], [II, I, III, II], [II, I, III, III], [III, I, III, III]],
    )


def test_default_pattern_6200():
    c = default_chain()
    p = [6, 2, 0, 0]
    # slack 2 * 0.019 + 2 * 0.023 = 0.084; K0 = 105 / (1/6 + 1/2 + 1/6 + 1/6) = 105
    assert c.slack_length(p) == pytest.approx(0.084, abs=L)
    assert c.stiffness(0.085, p) == pytest.approx(105.0, abs=K)
    # one critical length: the M=2 unit at F = 0.84, L = 0.084 + 0.84/105 = 0.092
    np.testing.assert_allclose(c.critical_lengths(p), [0.092], atol=L)
    # pull-out: M=2 unit in III: active lobe F/6 + 4 (0.42)/6 = 0.5 at F = 1.32 (M=6: F = 3);
    # L_ult = 0.092 + (1.32 - 0.84)/157.5
    assert c.ultimate_force(p) == pytest.approx(1.32, abs=F)
    assert c.ultimate_length(p) == pytest.approx(0.092 + 0.48 / 157.5, abs=L)
    assert c.stiffness(0.093, p) == pytest.approx(157.5, abs=K)
