"""The hanging mass (``m x'' = m g - F(x) + d - c x'``) in every simulator: the exact plant against
solve_ivp (an independent integrator), free fall while the chain is slack (closed form), the
energy ledger with gravity, exact statics against the chain force, the batch simulator against
the scalar plant."""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.errors import InfeasibleError
from dma_opt.model import default_chain
from dma_opt.model.loads import HangingLoad
from dma_opt.sim import StepDisturbance, simulate, simulate_batch, static_equilibrium
from dma_opt.sim.reference import reference_simulate

CH2 = default_chain(2)  # two units of six: slack 38..46 mm
LOAD = HangingLoad(mass=0.1)
DT = 1e-3


def samples(tr, t_final):
    sel = tr.row_kind == "sample"
    te = np.arange(1, round(t_final / DT)) * DT
    np.testing.assert_allclose(tr.t[sel], te, rtol=0, atol=1e-12)
    return te, tr.x[sel], tr.v[sel]


@pytest.mark.parametrize("pattern", [[2, 1], [4, 2], [6, 0]])
def test_hanging_matches_solve_ivp(pattern):
    """Dropped from 38 mm (slack): the chain catches the mass; the overshoot pulls lobes out."""
    tf = 2.0
    tr = simulate(CH2, LOAD, pattern, 0.038, 0.0, tf, sample_dt=DT)
    te, x, v = samples(tr, tf)
    ref = reference_simulate(CH2, LOAD, pattern, 0.038, 0.0, tf, te)
    assert len(tr.events) >= 4
    kinks = sorted(t for t, k in ref.events if k == "kink")
    ours = sorted(e.t for e in tr.events if e.kind in ("class", "taut", "slack", "pullout"))
    assert len(kinks) == len(ours)
    assert np.abs(np.array(kinks) - np.array(ours)).max() < 1e-9
    assert np.abs(x - ref.x).max() < 1e-8
    assert np.abs(v - ref.v).max() < 1e-7


def test_damped_hanging_with_a_disturbance_step_matches_solve_ivp():
    load = HangingLoad(mass=0.1, damping=0.4)
    tf = 1.5
    dist = StepDisturbance(0.5, -0.3)
    tr = simulate(CH2, load, [3, 3], 0.044, 0.2, tf, sample_dt=DT, disturbance=dist)
    te, x, _ = samples(tr, tf)
    ref = reference_simulate(CH2, load, [3, 3], 0.044, 0.2, tf, te, disturbance=dist)
    assert np.abs(x - ref.x).max() < 1e-8
    # the ledger closes with gravity, damping and the step (scale: m g times the travel)
    scale = load.form.force * np.ptp(tr.x) + tr.kinetic_energy().max()
    assert np.abs(tr.energy_balance_error()).max() < 1e-9 * scale


def test_free_fall_while_slack_is_the_closed_form():
    """Every chain slack below 38 mm: x(t) = x0 + v0 t + g t^2 / 2 until it becomes taut."""
    load = HangingLoad(mass=0.1, gravity=9.81)
    tr = simulate(CH2, load, [6, 6], 0.020, 0.0, 0.03, sample_dt=DT)
    te, x, v = samples(tr, 0.03)
    taut = [e.t for e in tr.events if e.kind == "taut"]
    t_taut = taut[0] if taut else np.inf
    sel = te < t_taut
    assert sel.sum() >= 20
    np.testing.assert_allclose(x[sel], 0.020 + 0.5 * 9.81 * te[sel] ** 2, rtol=0, atol=1e-15)
    np.testing.assert_allclose(v[sel], 9.81 * te[sel], rtol=0, atol=1e-13)


def test_static_equilibrium_carries_the_weight():
    """At rest the chain force equals m g + d exactly (hand check of f(x*) = 0)."""
    for p, d in (([2, 2], 0.0), ([4, 2], 0.0), ([6, 6], 0.2), ([0, 0], -0.1)):
        x = static_equilibrium(CH2, LOAD, p, d, require_taut=True)
        assert float(CH2.force(x, p)) == pytest.approx(LOAD.form.force + d, rel=1e-12)
    # the slack lengths of the all-on and all-off patterns bracket the rest positions
    assert 0.038 < static_equilibrium(CH2, LOAD, [6, 6]) < static_equilibrium(CH2, LOAD, [0, 0])


def test_static_equilibrium_refuses_a_load_that_pulls_out():
    heavy = HangingLoad(mass=1.0)  # 9.8 N > 6 lobes x 0.5 N per unit
    with pytest.raises(InfeasibleError, match="pulled out"):
        static_equilibrium(CH2, heavy, [6, 6])


def test_batch_equals_the_scalar_plant():
    rng = np.random.default_rng(8)
    B = 6
    P = rng.integers(0, 7, size=(B, 2))
    x0 = rng.uniform(0.036, 0.047, B)
    v0 = rng.uniform(-0.1, 0.1, B)
    res = simulate_batch(CH2, LOAD, P, x0, v0, 1.0, sample_dt=0.01)
    for b in range(B):
        tr = simulate(CH2, LOAD, P[b], x0[b], v0[b], 1.0, sample_dt=0.01)
        sel = tr.row_kind == "sample"
        np.testing.assert_allclose(res.x[b, 1:-1], tr.x[sel], rtol=0, atol=1e-12)
