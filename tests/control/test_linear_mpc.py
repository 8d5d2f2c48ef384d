"""The continuous-input MPC peer: its QP against closed forms and an independent QP solver."""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.control.linear_mpc import LinearMPC, LinearMPCSettings
from dma_opt.errors import ParameterError
from dma_opt.model import default_chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad


def _condensed(load, dt, T):
    """x = Phi z0 + Gam U + E for the semi-implicit Euler step, written from the recurrence."""
    m, ks, c = load.mass, load.spring_stiffness, load.damping
    s0 = float(load.spring_force(0.0))
    a = dt / m
    Ad = np.array([[1 - dt * a * ks, dt * (1 - a * c)], [-a * ks, 1 - a * c]])
    Bd = np.array([dt * a, a])
    ed = np.array([dt * a, a])  # times (s0 + d)
    Phi = np.zeros((2 * T, 2))
    Gam = np.zeros((2 * T, T))
    E = np.zeros((2 * T,))
    Ak = np.eye(2)
    for t in range(T):
        Ak = Ad @ Ak
        Phi[2 * t:2 * t + 2] = Ak
    for t in range(T):
        for j in range(t + 1):
            Gam[2 * t:2 * t + 2, j] = np.linalg.matrix_power(Ad, t - j) @ Bd
            E[2 * t:2 * t + 2] += np.linalg.matrix_power(Ad, t - j) @ ed
    return Phi, Gam, E, s0


def _closed_form(ctl: LinearMPC, x0, v0, ref, d, u_prev):
    """Unconstrained optimum by weighted least squares on the condensed prediction."""
    s = ctl.settings
    T = s.horizon
    Phi, Gam, E, s0 = _condensed(ctl.load, ctl.dt, T)
    base = Phi @ np.array([x0, v0]) + E * (s0 + d)
    Sx = np.zeros((T, 2 * T))
    Sv = np.zeros((T, 2 * T))
    Sx[np.arange(T), 2 * np.arange(T)] = 1.0
    Sv[np.arange(T), 2 * np.arange(T) + 1] = 1.0
    D = np.eye(T) - np.eye(T, k=-1)
    ueq = ctl.load.spring_stiffness * ref - s0 - d
    prev = np.zeros(T)
    prev[0] = u_prev
    rows = [np.sqrt(s.q_x) * Sx @ Gam, np.sqrt(s.q_v) * Sv @ Gam, np.sqrt(s.r_u) * np.eye(T),
            np.sqrt(s.r_du) * D]
    rhs = [np.sqrt(s.q_x) * (ref - Sx @ base), -np.sqrt(s.q_v) * Sv @ base,
           np.sqrt(s.r_u) * ueq, np.sqrt(s.r_du) * prev]
    U, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    X = base + Gam @ U
    return U, X


@pytest.mark.parametrize("T, r_u, d", [(1, 0.0, 0.0), (5, 0.0, 0.4), (12, 1e-2, -0.3)])
def test_unconstrained_equals_closed_form(T, r_u, d):
    """Bounds inactive: OSQP's plan equals the least-squares closed form of the condensed QP."""
    st = LinearMPCSettings(horizon=T, r_u=r_u, x_min=-1.0, x_max=1.0, eps=1e-9)
    ctl = LinearMPC(default_chain(), ReturnSpringLoad(), st)
    rng = np.random.default_rng(5 + T)
    for _ in range(3):
        x0, v0 = rng.uniform(0.085, 0.095), rng.uniform(-0.05, 0.05)
        ref = np.full(T, 0.090) + 0.002 * np.sin(np.arange(T))
        u_prev = rng.uniform(-2.0, 0.0)
        bounds = np.tile([-1e3, 1e3], (T, 1))
        sol = ctl.solve(x0, v0, ref, d, u_prev, bounds)
        U, X = _closed_form(ctl, x0, v0, ref, d, u_prev)
        assert sol.status == "solved"
        np.testing.assert_allclose(sol.forces, U, rtol=0, atol=1e-6)
        np.testing.assert_allclose(sol.states[1:, 0], X[0::2], rtol=0, atol=1e-9)
        np.testing.assert_allclose(sol.states[1:, 1], X[1::2], rtol=0, atol=1e-7)
        assert np.all(sol.violation <= 1e-9)


def test_horizon_one_hand_derived():
    """T = 1, only q_x and r_du: u minimises q_x (x1 - r)^2 + r_du (u - u_prev)^2 by hand."""
    st = LinearMPCSettings(horizon=1, q_v=0.0, r_u=0.0, x_min=-1.0, x_max=1.0, eps=1e-10)
    load = ReturnSpringLoad()
    ctl = LinearMPC(default_chain(), load, st)
    x0, v0, d, up, r = 0.093, 0.01, 0.0, -1.0, 0.090
    dt, m = 0.01, load.mass
    # x1 = x0 + dt v0 + dt^2/m (k_r (x_r - x0) + u + d) = c0 + g u
    g = dt * dt / m
    c0 = x0 + dt * v0 + g * (load.return_stiffness * (load.return_length - x0) + d)
    u = (st.q_x * g * (r - c0) + st.r_du * up) / (st.q_x * g * g + st.r_du)
    sol = ctl.solve(x0, v0, np.array([r]), d, up, np.array([[-1e3, 1e3]]))
    assert sol.forces[0] == pytest.approx(u, abs=1e-7)


def test_constrained_equals_cvxpy():
    """Active force bounds and a soft window: OSQP's optimum equals cvxpy's (Clarabel)."""
    cp = pytest.importorskip("cvxpy")
    if "CLARABEL" not in cp.installed_solvers():
        pytest.skip("cvxpy has no Clarabel solver")
    T = 8
    st = LinearMPCSettings(horizon=T, x_max=0.0955, rho=1e3, eps=1e-9)
    load = ReturnSpringLoad()
    ctl = LinearMPC(default_chain(), load, st)
    x0, v0, d, up = 0.095, 0.06, 0.2, -0.5
    ref = np.full(T, 0.090)
    bounds = np.tile([-1.2, -0.3], (T, 1))
    sol = ctl.solve(x0, v0, ref, d, up, bounds)
    # the same QP written independently in cvxpy
    dt, m, kr, xr = 0.01, load.mass, load.return_stiffness, load.return_length
    x = cp.Variable(T + 1)
    v = cp.Variable(T + 1)
    u = cp.Variable(T)
    sl = cp.Variable(T, nonneg=True)
    cons = [x[0] == x0, v[0] == v0, u >= bounds[:, 0], u <= bounds[:, 1]]
    for t in range(T):
        cons += [v[t + 1] == v[t] + dt / m * (kr * (xr - x[t]) + u[t] + d),
                 x[t + 1] == x[t] + dt * v[t + 1]]
    cons += [x[1:] >= st.x_min - sl, x[1:] <= st.x_max + sl]
    ueq = kr * ref - kr * xr - d
    du = cp.hstack([u[0] - up, u[1:] - u[:-1]])
    cost = (st.q_x * cp.sum_squares(x[1:] - ref) + st.q_v * cp.sum_squares(v[1:])
            + st.r_u * cp.sum_squares(u - ueq) + st.r_du * cp.sum_squares(du) + st.rho * cp.sum(sl))
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver="CLARABEL")
    assert np.any(np.isclose(sol.forces, bounds[:, 0], atol=1e-6)
                  | np.isclose(sol.forces, bounds[:, 1], atol=1e-6)), "a bound must be active"
    assert sol.violation.max() > 1e-5, "the window must be violated (soft constraint active)"
    np.testing.assert_allclose(sol.forces, u.value, atol=2e-5)
    np.testing.assert_allclose(sol.violation, sl.value, atol=1e-7)


@pytest.mark.parametrize("antagonistic", [False, True])
def test_force_bounds_brute_force(antagonistic):
    """Bounds = least and largest net force over every pattern that does not pull out."""
    from dma_opt.model.pattern_sets import chain_patterns

    ch = default_chain()
    load = AntagonisticLoad() if antagonistic else ReturnSpringLoad()
    chains = (ch, ch) if antagonistic else ch
    ctl = LinearMPC(chains, load, LinearMPCSettings(reference=0.095 if antagonistic else 0.09,
                                                    x_min=0.084 if antagonistic else 0.076,
                                                    x_max=0.106 if antagonistic else 0.100),
                    pullout_margin=0.0)
    pats = chain_patterns(ch, None)
    ult = np.array([ch.ultimate_length(p) for p in pats])
    for x, xn in [(0.088, 0.0885), (0.093, 0.092), (0.097, None)]:
        got = ctl.force_bounds(x, xn)
        per = []
        for c, L in enumerate(load.chain_lengths(x)):
            Ln = L if xn is None else max(L, load.chain_lengths(xn)[c])
            f = np.array([ch.force(L, p) for p in pats])
            per.append(f[ult >= Ln] * load.signs[c])
        lo = sum(float(v.min()) for v in per)
        hi = sum(float(v.max()) for v in per)
        # the lookup table interpolates on a 1000-point grid (its documented error bound)
        assert got[0] == pytest.approx(lo, abs=2e-3)
        assert got[1] == pytest.approx(hi, abs=2e-3)


def test_closed_loop_reaches_reference_without_pullout():
    """On the exact plant the peer settles near 90 mm (no pull-out, window kept)."""
    from dma_opt.control.metrics import trajectory_metrics
    from dma_opt.sim.closed_loop import run_closed_loop

    ch = default_chain()
    load = ReturnSpringLoad()
    ctl = LinearMPC(ch, load, LinearMPCSettings(), delay_steps=2)
    tr = run_closed_loop(ch, load, ctl, 0.095, 0.0, 1.5, disturbance=0.5, sample_dt=1e-3)
    m = trajectory_metrics(tr, 0.090, window=0.5)
    assert m.pullouts == 0
    # offset-free with the disturbance estimate: the mean settles within one force step
    # (about 0.1 N at 90 mm) over the 250 N/m of return spring plus taut chain: 0.4 mm
    assert abs(m.offset) < 0.4e-3
    assert tr.x.min() >= 0.076 and tr.x.max() <= 0.100
    ctl.reset()
    assert ctl.records == []


def test_settings_errors_name_the_argument():
    with pytest.raises(ParameterError, match="horizon"):
        LinearMPCSettings(horizon=0)
    with pytest.raises(ParameterError, match="q_x"):
        LinearMPCSettings(q_x=-1.0)
    with pytest.raises(ParameterError, match="reference"):
        LinearMPCSettings(reference=0.2)
    with pytest.raises(ParameterError, match="pullout_margin"):
        LinearMPC(default_chain(), ReturnSpringLoad(), pullout_margin=1.0)
    with pytest.raises(ParameterError, match="chains"):
        LinearMPC(default_chain(), AntagonisticLoad())
