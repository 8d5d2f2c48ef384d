"""The study's hand formulas against the simulator: energy ratio per cycle of velocity switching
and the overshoot recurrence of the Class Zero limit cycle (ideal switching)."""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.sim import VelocitySwitch, run_closed_loop
from dma_opt.studies import paper_sim as ps


def test_velocity_switching_energy_ratio_per_cycle_equals_hand_formula():
    # ideal switching: instant solenoids, 1 ms control period
    tr = run_closed_loop(ps.CHAIN, ps.LOAD, VelocitySwitch(ps.STIFF, ps.SOFT), ps.X0_V, 0.0, 3.0,
                         initial_pattern=ps.STIFF, control_period=1e-3, switch_on_time=0.0,
                         switch_off_time=0.0)
    _, e, _ = ps.cycle_energies(tr)
    assert e.size >= 3
    # from the second cycle on both patterns stay in Class II: r = (k_r + K_w) / (k_r + K_s)
    assert ps.predicted_ratio() == pytest.approx(107.5 / 177.5, rel=1e-15)
    np.testing.assert_allclose(e[2:] / e[1:-1], ps.predicted_ratio(), rtol=2e-4)
    assert not tr.events_of("pullout") and not tr.events_of("latch_failed")


def test_class_zero_limit_cycle_overshoot_recurrence():
    tr = run_closed_loop(ps.CHAIN, ps.LOAD, VelocitySwitch(ps.STIFF, ps.SOFT), ps.X0_V, 0.0, 6.0,
                         initial_pattern=ps.STIFF, control_period=1e-3, switch_on_time=0.0,
                         switch_off_time=0.0, disturbance=ps.D_FIG11, sample_dt=1e-3)
    _, _, x = ps.cycle_energies(tr)
    u = x - ps.X_R
    pred = [ps.next_overshoot(float(a), abs(ps.D_FIG11)) for a in u[:-1]]
    np.testing.assert_allclose(u[1:], pred, rtol=0, atol=2e-6)
    # converging towards the limit cycle of amplitude -d / k_r = 5 mm, never below it
    assert np.all(np.diff(u) < 0) and u[-1] > 0
    assert tr.x.min() < ps.X_R + ps.D_FIG11 / ps.K_R - 0.005 + 1e-3


def test_zeta_from_ratio_inverts_the_viscous_decay():
    import math

    z = 0.05
    r = math.exp(-4 * math.pi * z / math.sqrt(1 - z * z))
    assert ps.zeta_from_ratio(r) == pytest.approx(z, rel=1e-12)
