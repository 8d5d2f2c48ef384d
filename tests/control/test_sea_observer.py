"""SEA model, gains and observer: hand-derived values and independent second methods."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from dma_opt.control.feedback import (
    PolePlacementError,
    UnobservableError,
    acker,
    continuous_to_discrete_poles,
    dlqr,
    kalman_gain,
    matrix_rank,
    observer_place,
    place,
)
from dma_opt.control.observer import LuenbergerObserver
from dma_opt.control.sea import (
    SEAModel,
    dma_points,
    linear_pair_force,
    linear_pair_points,
    nominal_stiffness,
    stiffness_controllability,
    taut_stiffness,
)
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad


def test_taut_stiffness_is_Nk_over_P(chain):
    assert taut_stiffness(chain) == pytest.approx(6 * 105.0 / 4, rel=1e-12)


def test_average_stiffness_between_softest_and_taut(chain):
    K = nominal_stiffness(chain, "average")
    # softest taut chain: one motor unit in each unit, Class II: k/4 ... up to N k / P
    assert 105.0 / 4 < K < 157.5


def test_sea_matrices_and_ranks_hand_derived():
    sea = SEAModel(mass=0.5, actuator_stiffness=150.0, load_stiffness=100.0, load_offset=10.0)
    np.testing.assert_allclose(sea.A, [[0, 1], [-500.0, 0]])
    np.testing.assert_allclose(sea.B, [[0], [300.0]])
    np.testing.assert_allclose(sea.controllability_matrix(), [[0, 300.0], [300.0, 0]])
    np.testing.assert_allclose(sea.observability_matrix(), [[1, 0], [0, 1]])
    assert sea.ranks() == (2, 2)


def test_from_load_uses_return_spring(chain):
    sea = SEAModel.from_load(chain, ReturnSpringLoad(), stiffness=150.0)
    assert sea.load_stiffness == 100.0 and sea.load_offset == pytest.approx(10.0)
    anta = SEAModel.from_load((chain, chain), AntagonisticLoad(), stiffness="taut")
    assert anta.actuator_stiffness == pytest.approx(2 * 157.5)
    assert anta.load_stiffness == 0.0


def test_discretize_matches_closed_form_oscillator():
    m, K, ks, s0, dt = 0.5, 150.0, 100.0, 10.0, 0.01
    sea = SEAModel(m, K, ks, s0)
    d = sea.discretize(dt)
    w = np.sqrt((K + ks) / m)
    c, s = np.cos(w * dt), np.sin(w * dt)
    np.testing.assert_allclose(d.A, [[c, s / w], [-w * s, c]], rtol=1e-12, atol=1e-12)
    g = K / m / w**2
    np.testing.assert_allclose(d.B[:, 0], [g * (1 - c), g * w * s], rtol=1e-10)
    g0 = s0 / m / w**2
    np.testing.assert_allclose(d.e, [g0 * (1 - c), g0 * w * s], rtol=1e-10)


def test_equilibrium_input_is_a_fixed_point():
    sea = SEAModel(0.5, 120.0, 100.0, 10.0)
    d = sea.discretize(0.01, disturbance=0.3)
    y = sea.equilibrium_input(0.09, 0.3)
    z = np.array([0.09, 0.0])
    np.testing.assert_allclose(d.step(z, y), z, atol=1e-14)


def test_disturbance_state_observable():
    sea = SEAModel(0.5, 120.0, 100.0, 10.0)
    d = sea.discretize(0.01, with_disturbance=True)
    from dma_opt.control.feedback import observability_matrix

    assert matrix_rank(observability_matrix(d.A, d.C)) == 3


# --- gains ---------------------------------------------------------------------------------
def test_deadbeat_double_integrator_gain_hand_derived():
    # x+ = x + dt v + dt^2/2 u, v+ = v + dt u; both poles at 0: K = [1/dt^2, 3/(2 dt)]
    dt = 0.1
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[dt**2 / 2], [dt]])
    g = acker(A, B, [0.0, 0.0])
    np.testing.assert_allclose(g.gain, [[1 / dt**2, 1.5 / dt]], rtol=1e-10)
    np.testing.assert_allclose(np.linalg.matrix_power(A - B @ g.gain, 2), 0.0, atol=1e-10)


def test_acker_agrees_with_scipy_place_poles():
    sea = SEAModel(0.5, 83.4, 100.0, 10.0)
    d = sea.discretize(0.01)
    poles = continuous_to_discrete_poles([-16 + 12j, -16 - 12j], 0.01)
    mine = place(d.A, d.B, poles).gain
    ref = scipy.signal.place_poles(d.A, d.B, poles).gain_matrix
    np.testing.assert_allclose(mine, ref, rtol=1e-8)


def test_dlqr_and_kalman_scalar_golden_ratio():
    # a = b = q = r = 1: P^2 - P - 1 = 0, P = golden ratio, K = P / (1 + P)
    phi = (1 + np.sqrt(5)) / 2
    g = dlqr(np.array([[1.0]]), np.array([[1.0]]), np.array([[1.0]]), np.array([[1.0]]))
    assert g.gain[0, 0] == pytest.approx(phi / (1 + phi), rel=1e-10)
    k = kalman_gain(np.array([[1.0]]), np.array([[1.0]]), np.array([[1.0]]), np.array([[1.0]]))
    assert k.gain[0, 0] == pytest.approx(phi / (1 + phi), rel=1e-10)


def test_multi_input_place():
    A = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.1], [0.0, 0.0, 0.7]])
    B = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    g = place(A, B, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A - B @ g.gain).real), [0.1, 0.2, 0.3],
                               atol=1e-9)


@pytest.mark.parametrize(
    "poles, match",
    [([0.5 + 0.1j, 0.4], "conjugate"), ([0.5], "2 poles"), ([1.2, 0.5], "unit circle")],
)
def test_bad_poles_raise(poles, match):
    A = np.array([[1.0, 0.01], [0.0, 1.0]])
    B = np.array([[0.0], [0.01]])
    with pytest.raises(PolePlacementError, match=match):
        place(A, B, poles)


def test_uncontrollable_and_unobservable_raise():
    A = np.array([[1.0, 0.01], [0.0, 1.0]])
    with pytest.raises(PolePlacementError, match="not controllable"):
        place(A, np.array([[1.0], [0.0]]), [0.5, 0.6])
    with pytest.raises(UnobservableError, match="not observable"):
        observer_place(A, np.array([[0.0, 1.0]]), [0.5, 0.6])


# --- observer --------------------------------------------------------------------------------
def test_observer_error_converges_at_the_placed_rate():
    sea = SEAModel(0.5, 83.4, 100.0, 10.0)
    d = sea.discretize(0.01)
    poles = np.array([0.5, 0.7])
    L = observer_place(d.A, d.C, poles).gain
    obs = LuenbergerObserver(d, L)
    z = np.array([0.095, 0.0])
    obs.reset(np.array([0.090, 0.05]))
    errs = []
    rng = np.random.default_rng(3)
    for _ in range(40):
        y = 0.09 + 0.002 * rng.standard_normal()
        obs.correct(float(d.C[0] @ z))
        errs.append(z - obs.z_pred)
        obs.predict(y)
        z = d.step(z, y)
    errs = np.array(errs)
    # exact: e_t = (A - L C)^t e_0, and the decay ratio tends to the slowest pole
    Ael = d.A - L @ d.C
    np.testing.assert_allclose(errs[25], np.linalg.matrix_power(Ael, 25) @ errs[0], atol=1e-15)
    ratio = np.linalg.norm(errs[30]) / np.linalg.norm(errs[29])
    assert ratio == pytest.approx(0.7, rel=1e-4)


def test_current_form_estimate_uses_the_measurement():
    sea = SEAModel(0.5, 83.4, 100.0, 10.0)
    d = sea.discretize(0.01)
    L = observer_place(d.A, d.C, [0.0, 0.0]).gain  # deadbeat: exact after two steps
    obs = LuenbergerObserver(d, L)
    z = np.array([0.095, 0.01])
    obs.reset(np.array([0.0, 0.0]))
    for _ in range(2):
        obs.correct(z[0])
        obs.predict(0.08)
        z = d.step(z, 0.08)
    np.testing.assert_allclose(obs.z_pred, z, atol=1e-12)


# --- stiffness controllability (paper Sec. 3.3.3, corrected Eq. 13) --------------------------
def test_linear_pair_force_corrected_eq13():
    k = 157.5
    for a, b in [(0.08, 0.11), (0.07, 0.12)]:
        F = linear_pair_force(np.array([0.09, 0.091]), k, a, b)
        assert (F[1] - F[0]) / 0.001 == pytest.approx(-2 * k, rel=1e-9)
        assert F[0] == pytest.approx(-k * (0.09 - a) + k * (b - 0.09), rel=1e-12)


def test_two_linear_springs_uncontrollable_in_stiffness():
    pts = linear_pair_points(0.095, 157.5, np.linspace(0.07, 0.09, 6), np.linspace(0.10, 0.12, 6))
    r = stiffness_controllability(pts, mass=0.5)
    assert r.input_rank == 1
    assert r.rank == 2 and not r.stiffness_controllable


def test_muscle_like_pair_controllable_in_stiffness(chain):
    load = AntagonisticLoad()
    pts = dma_points((chain, chain), load, 0.090)
    r = stiffness_controllability(pts, mass=0.5)
    assert r.input_rank == 2
    assert r.rank == 3 and r.stiffness_controllable
    # stiffness really depends on the pattern pair at one length
    assert np.ptp(pts[:, 1]) > 50.0


def test_return_spring_class_zero_has_no_input(chain):
    # below the all-active slack length (0.076 m) every pattern is slack: nothing can act
    pts = dma_points(chain, ReturnSpringLoad(), 0.074)
    assert np.all(pts[:, 0] == pts[0, 0])
    r = stiffness_controllability(pts, mass=0.5)
    assert r.input_rank == 0 and r.rank == 0
    r2 = stiffness_controllability(dma_points(chain, ReturnSpringLoad(), 0.088), mass=0.5)
    assert r2.rank == 3
