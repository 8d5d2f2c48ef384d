"""The closed-form piece against the matrix exponential (an independent method), and its event
location: turning points where the velocity vanishes, crossings exact and never skipped."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from dma_opt.sim.batch import _first_turn, _state
from dma_opt.sim.kernel import Piece


def expm_state(t, x0, v0, m, c, K, F0):
    """Exact solution of the affine system [x, v, 1]' = A [x, v, 1] by the matrix exponential."""
    A = np.array([[0.0, 1.0, 0.0], [-K / m, -c / m, F0 / m], [0.0, 0.0, 0.0]])
    y = expm(A * t) @ np.array([x0, v0, 1.0])
    return y[0], y[1]


REGIMES = [
    # m, c, K, F0: undamped, underdamped, critical, overdamped, free damped, free undamped
    (0.5, 0.0, 120.0, 5.0),
    (0.5, 1.3, 120.0, 5.0),
    (0.5, 2.0 * math.sqrt(0.5 * 120.0), 120.0, 5.0),
    (0.5, 40.0, 120.0, 5.0),
    (0.5, 0.7, 0.0, 0.3),
    (0.5, 0.0, 0.0, -0.3),
]


@pytest.mark.parametrize("m,c,K,F0", REGIMES)
def test_piece_matches_matrix_exponential(m, c, K, F0):
    p = Piece(0.05, 0.2, m, c, K, F0)
    for t in (0.0, 1e-4, 0.013, 0.1, 0.37, 1.0):
        x, v = p.state(t)
        xr, vr = expm_state(t, 0.05, 0.2, m, c, K, F0)
        assert abs(x - xr) < 1e-13 * max(1.0, abs(xr))
        assert abs(v - vr) < 1e-12 * max(1.0, abs(vr))


@pytest.mark.parametrize("m,c,K,F0", REGIMES)
def test_vectorised_kernel_equals_scalar(m, c, K, F0):
    ts = np.array([0.0, 0.01, 0.2, 0.9])
    xb, vb = _state(ts, np.full(4, 0.05), np.full(4, -0.1), m, c, np.full(4, K), np.full(4, F0))
    p = Piece(0.05, -0.1, m, c, K, F0)
    for i, t in enumerate(ts):
        x, v = p.state(t)
        assert xb[i] == pytest.approx(x, abs=1e-16)
        assert vb[i] == pytest.approx(v, abs=1e-15)
    tz = _first_turn(np.array([0.05]), np.array([-0.1]), m, c, np.array([K]), np.array([F0]))[0]
    assert tz == pytest.approx(p.first_turn(), rel=1e-14) or (math.isinf(tz) and math.isinf(
        p.first_turn()))


def test_first_turn_undamped_hand_value():
    # x = xe + R cos(w t - phi): from y0 = 0, v0 > 0 the first turning point is a quarter period
    K, m = 200.0, 0.5
    p = Piece(0.02, 0.3, m, 0.0, K, K * 0.02)  # xe = 0.02 = x0
    assert p.first_turn() == pytest.approx(0.5 * math.pi / math.sqrt(K / m), rel=1e-15)
    # starting at rest away from equilibrium: the next turning point is half a period later
    q = Piece(0.03, 0.0, m, 0.0, K, K * 0.02)
    assert q.first_turn() == pytest.approx(math.pi / math.sqrt(K / m), rel=1e-15)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    c=st.sampled_from([0.0, 0.4, 3.0, 60.0]),
    K=st.sampled_from([0.0, 20.0, 150.0, 800.0]),
    F0=st.floats(-3.0, 3.0),
    x0=st.floats(0.03, 0.05),
    v0=st.floats(-0.3, 0.3),
    frac=st.floats(0.01, 0.99),
)
def test_turning_point_and_crossing_are_exact(c, K, F0, x0, v0, frac):
    m = 0.5
    p = Piece(x0, v0, m, c, K, F0)
    tz = p.first_turn()
    horizon = min(tz, 2.0)
    if math.isfinite(tz):
        _, vz = p.state(tz)
        assert abs(vz) < 1e-12 * (1 + abs(v0) + abs(F0))
    s = 1.0 if (v0 > 0 or (v0 == 0 and p.acceleration0() > 0)) else -1.0
    if v0 == 0 and p.acceleration0() == 0:
        return
    # monotone on [0, horizon]: a boundary at a fraction of the travel is crossed exactly once
    x_end, _ = p.state(horizon)
    if s * (x_end - x0) <= 1e-12:
        return
    b = x0 + frac * (x_end - x0)
    tau = p.crossing(b, s, horizon)
    xt, _ = p.state(tau)
    assert abs(xt - b) <= 4e-16 * max(1.0, abs(b)) + 1e-16
    # never stepped over: dense check that x has not reached b before tau
    ts = np.linspace(0.0, tau, 200)[:-1]
    xs = np.array([p.state(t)[0] for t in ts])
    assert np.all(s * (xs - b) < 1e-15)


def test_crossing_when_newton_approaches_from_below():
    # from rest at 17.5 mm on a 20 N/m spring centred at 40 mm: x = 40 - 22.5 cos(w t) mm; the
    # Newton iterates approach b = 38 mm from below; the root is (pi - acos(2/22.5)...)/w
    m, K, xe, x0 = 0.5, 20.0, 0.040, 0.017498926083985393
    p = Piece(x0, 0.0, m, 0.0, K, K * xe)
    w = math.sqrt(K / m)
    t_hand = math.acos((xe - 0.038) / (xe - x0)) / w
    tau = p.crossing(0.038, 1.0, p.first_turn())
    assert tau == pytest.approx(t_hand, rel=1e-14)
    tb = _state(np.array([tau]), np.array([x0]), np.array([0.0]), m, 0.0, np.array([K]),
                np.array([K * xe]))[0][0]
    assert tb == pytest.approx(0.038, abs=1e-16)


def test_denormal_velocity_against_the_force_turns_at_once():
    # found by hypothesis: v0 = 2e-311 with the force pulling back must not be read as a turning
    # point half a period away (that would skip every event on the way down)
    p = Piece(0.046875, 2.225073858507e-311, 0.5, 0.0, 335.0, 335.0 * 0.04)
    assert p.first_turn() == 0.0
    tz = _first_turn(np.array([0.046875]), np.array([2.225073858507e-311]), 0.5, 0.0,
                     np.array([335.0]), np.array([335.0 * 0.04]))[0]
    assert tz == 0.0
