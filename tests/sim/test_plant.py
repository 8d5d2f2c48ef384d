"""The exact plant against solve_ivp with terminal events (independent method), energy
conservation, hand-derived periods and event times, pull-out at the ultimate length, solenoid
delays, time reversal."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dma_opt.model import Chain, UnitParams, default_chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad
from dma_opt.sim import (
    PiecewiseConstantDisturbance,
    Plant,
    StepDisturbance,
    VelocitySwitch,
    run_closed_loop,
    simulate,
)
from dma_opt.sim.reference import reference_simulate

CH2 = default_chain(2)
SPRING = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.05)
DT = 1e-3


def samples(tr, t_final):
    sel = tr.row_kind == "sample"
    te = np.arange(1, round(t_final / DT)) * DT
    np.testing.assert_allclose(tr.t[sel], te, rtol=0, atol=1e-12)
    return te, tr.x[sel], tr.v[sel]


def n_kinks(tr):
    return sum(1 for e in tr.events if e.kind in ("class", "taut", "slack"))


@pytest.mark.parametrize("pattern", [[2, 1], [4, 2], [6, 0]])
def test_return_spring_matches_solve_ivp(pattern):
    tf = 3.0
    tr = simulate(CH2, SPRING, pattern, 0.0455, 0.15, tf, sample_dt=DT)
    te, x, v = samples(tr, tf)
    # the oracle tighter than reference_simulate's default (rtol 1e-12): with SciPy 1.17's
    # DOP853 that default drifts to 1.8e-9 s in the tenth kink time of [6, 0] (4e-12 at this
    # rtol, 4e-14 at 3e-14), so it, not the exact simulator, limited the comparison
    ref = reference_simulate(CH2, SPRING, pattern, 0.0455, 0.15, tf, te, rtol=1e-13, atol=1e-16)
    assert n_kinks(tr) >= 10
    assert np.abs(x - ref.x).max() < 1e-8
    assert np.abs(v - ref.v).max() < 1e-7
    kink_times = sorted(t for t, k in ref.events if k == "kink")
    ours = sorted(e.t for e in tr.events if e.kind in ("class", "taut", "slack", "pullout"))
    assert len(kink_times) == len(ours)
    assert np.abs(np.array(kink_times) - np.array(ours)).max() < 1e-9


def test_antagonistic_damped_step_disturbance_matches_solve_ivp():
    load = AntagonisticLoad(mass=0.5, fixture_distance=0.094, damping=0.3)
    tf = 2.0
    dist = StepDisturbance(1.0, 0.5)
    tr = simulate((CH2, CH2), load, ([3, 1], [2, 2]), 0.044, 0.3, tf, sample_dt=DT,
                  disturbance=dist)
    te, x, _ = samples(tr, tf)
    ref = reference_simulate((CH2, CH2), load, ([3, 1], [2, 2]), 0.044, 0.3, tf, te,
                             disturbance=dist)
    assert n_kinks(tr) >= 20
    assert len(tr.events_of("pullout")) >= 1
    assert np.abs(x - ref.x).max() < 1e-8
    # energy ledger closes with damping, a disturbance step and pull-outs
    e = tr.total_energy()
    assert np.abs(tr.energy_balance_error()).max() < 1e-10 * e[0]


def test_velocity_switching_closed_loop_matches_solve_ivp():
    tf = 3.0
    tr = run_closed_loop(CH2, SPRING, VelocitySwitch([6, 0], [3, 3]), 0.046, 0.1, tf,
                         sample_dt=DT, switch_on_time=0.0, switch_off_time=0.0)
    te, x, _ = samples(tr, tf)
    ref = reference_simulate(CH2, SPRING, VelocitySwitch([6, 0], [3, 3]), 0.046, 0.1, tf, te,
                             control_period=0.01)
    assert len(tr.events_of("switch")) >= 10
    assert np.abs(x - ref.x).max() < 1e-8


def test_energy_conserved_constant_pattern_no_damping():
    load = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.04)
    tr = simulate(CH2, load, [4, 2], 0.031, 0.0, 10.0, sample_dt=0.002)
    assert n_kinks(tr) >= 30
    assert not tr.events_of("pullout")
    e = tr.total_energy()
    assert np.abs(e - e[0]).max() <= 1e-10 * e[0]


def test_energy_per_lobe_equals_table_integral():
    from dma_opt.sim.energy import chain_elastic_energy, lobe_elastic_energy

    tab = CH2.table(np.array([[4, 2], [6, 0], [0, 0], [3, 3], [1, 5]]))
    L = np.linspace(0.030, 0.052, 57)
    np.testing.assert_allclose(chain_elastic_energy(tab, L), lobe_elastic_energy(tab, L),
                               rtol=1e-12, atol=1e-16)


def test_single_class_period_hand_value():
    # all off: both units in Class I (stiffness 6k each) for every length past 2 l_o = 0.046
    load = ReturnSpringLoad(mass=0.5, return_stiffness=30.0, return_length=0.10)
    Kc = 630.0 / 2.0
    x_eq = (30.0 * 0.10 + Kc * 0.046) / (30.0 + Kc)
    period = 2 * math.pi * math.sqrt(0.5 / (30.0 + Kc))
    plant = Plant(CH2, load, x_eq + 0.002, 0.0, initial_pattern=[0, 0])
    plant.advance(period / 2)
    assert plant.x == pytest.approx(x_eq - 0.002, abs=1e-15)
    plant.advance(period)
    assert plant.x == pytest.approx(x_eq + 0.002, abs=1e-15)
    assert abs(plant.v) < 1e-14
    assert not plant.events


def test_bilinear_oscillator_event_times_hand_value():
    # return spring unloaded exactly at the slack length 2 l_o: slack side k_r, taut side k_r + K
    L0 = 0.046
    kr, Kc, m, v0 = 30.0, 315.0, 0.5, 0.05
    load = ReturnSpringLoad(mass=m, return_stiffness=kr, return_length=L0)
    tr = simulate(CH2, load, [0, 0], L0, v0, 2.0)
    t_taut = math.pi * math.sqrt(m / (kr + Kc))  # half period on the stiff side
    t_slack = math.pi * math.sqrt(m / kr)  # half period on the soft side
    ev = tr.events
    assert ev[0].kind == "slack" and ev[0].t == pytest.approx(t_taut, rel=1e-14)
    assert ev[1].kind == "taut" and ev[1].t == pytest.approx(t_taut + t_slack, rel=1e-14)
    n = len(ev)
    assert ev[-1].t == pytest.approx(
        (n // 2) * (t_taut + t_slack) + (n % 2) * t_taut, rel=1e-13)
    for e in ev:
        assert e.x == L0
        assert abs(e.v) == pytest.approx(v0, rel=1e-13)


def test_pullout_exactly_at_ultimate_length_return_spring():
    load = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.04)
    pattern = [4, 2]
    ult = CH2.ultimate_length(pattern)
    tr = simulate(CH2, load, pattern, 0.040, 0.25, 0.5)
    po = tr.events_of("pullout")
    ev = po[0]
    assert ev.x == ult
    # at that length the active lobes of unit 1 carry exactly the holding force
    lf = CH2.lobe_forces(ult, pattern)
    assert lf[1, :2].max() == pytest.approx(0.5, rel=1e-12)
    assert lf[0, :4].max() < 0.5
    assert sorted(ev.detail["motor_units"]) == [(1, 0), (1, 1)]
    # afterwards the plant runs with [4, 0] (whose own ultimate length it then reaches too)
    assert list(CH2.counts(tr.effective_masks[-2][0])) == [4, 0]
    assert po[1].x == CH2.ultimate_length([4, 0])
    assert list(tr.effective_counts(0)[-1]) == [0, 0]
    assert ev.detail["energy"] < 0
    assert np.abs(tr.energy_balance_error()).max() < 1e-10 * tr.total_energy()[0]


def test_pullout_chain_b_at_its_ultimate_length():
    D = 0.094
    load = AntagonisticLoad(mass=0.5, fixture_distance=D)
    ult_b = CH2.ultimate_length([3, 3])
    tr = simulate((CH2, CH2), load, ([0, 0], [3, 3]), 0.047, -0.2, 0.3)
    po = [e for e in tr.events_of("pullout") if e.chain == 1]
    assert po, "chain B should be pulled out"
    assert D - po[0].x == pytest.approx(ult_b, abs=2e-17)


def test_heterogeneous_holding_forces_cascade():
    unit = UnitParams(holding_force=(0.45, 0.5, 0.5, 0.5, 0.5, 0.5))
    chain = Chain(unit, n_units=2)
    load = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.04)
    tr = simulate(chain, load, [4, 2], 0.040, 0.25, 0.3)
    po = tr.events_of("pullout")
    # the weak lobe (0.45 N) of unit 1 goes first, exactly at the pattern's ultimate length
    assert po[0].x == chain.ultimate_length([4, 2])
    assert (1, 0) in po[0].detail["motor_units"]


def test_solenoid_delays_and_reversal():
    load = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.04)
    plant = Plant(CH2, load, 0.036, 0.0, switch_on_time=0.030, switch_off_time=0.015)
    plant.command([3, 0])
    plant.advance(0.029)
    assert list(plant.effective_counts[0]) == [0, 0]
    plant.advance(0.031)
    assert list(plant.effective_counts[0]) == [3, 0]
    sw = plant.events[-1]
    assert sw.kind == "switch" and sw.t == 0.030
    plant.command([0, 0])  # off after 15 ms
    plant.advance(0.031 + 0.010)
    plant.command([3, 0])  # reversal before completion cancels the pending switch-off
    plant.advance(0.2)
    assert list(plant.effective_counts[0]) == [3, 0]
    assert len([e for e in plant.events if e.kind == "switch"]) == 1


def test_time_reversal_symmetry():
    load = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.04)
    a = simulate(CH2, load, [4, 2], 0.033, 0.12, 1.7)
    x1, v1 = a.x[-1], a.v[-1]
    b = simulate(CH2, load, [4, 2], x1, -v1, 1.7)
    assert b.x[-1] == pytest.approx(0.033, abs=1e-12)
    assert b.v[-1] == pytest.approx(-0.12, abs=1e-11)


def test_piecewise_disturbance_is_exact_and_changes_are_events():
    load = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.04)
    dist = PiecewiseConstantDisturbance((0.25, 0.6), (0.0, -0.2, 0.1))
    tr = simulate(CH2, load, [2, 2], 0.04, 0.0, 1.0, sample_dt=DT, disturbance=dist)
    te, x, _ = samples(tr, 1.0)
    ref = reference_simulate(CH2, load, [2, 2], 0.04, 0.0, 1.0, te, disturbance=dist)
    assert np.abs(x - ref.x).max() < 1e-8
    assert np.abs(tr.energy_balance_error()).max() < 1e-10 * max(tr.total_energy())


def test_function_disturbance_converges_second_order():
    load = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.04)
    fn = lambda t: 0.3 * math.sin(7.0 * t)
    from dma_opt.sim import FunctionDisturbance

    te = np.array([0.5, 1.0])
    ref = reference_simulate(CH2, load, [2, 2], 0.04, 0.0, 1.0, te,
                             disturbance=fn)
    errs = []
    for h in (4e-3, 2e-3):
        tr = simulate(CH2, load, [2, 2], 0.04, 0.0, 1.0, disturbance=FunctionDisturbance(fn, h))
        errs.append(abs(tr.x[-1] - ref.x[-1]))
    assert 3.0 < errs[0] / errs[1] < 5.0


from hypothesis import given, settings
from hypothesis import strategies as st

from dma_opt.model import enumerate_patterns

PATS2 = enumerate_patterns(6, 2, ordered=True)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(i=st.integers(0, len(PATS2) - 1), x0=st.floats(0.025, 0.050),
       v0=st.floats(-0.2, 0.2), kr=st.sampled_from([0.0, 20.0, 100.0]))
def test_energy_ledger_closes_for_random_patterns_and_states(i, x0, v0, kr):
    load = ReturnSpringLoad(mass=0.5, return_stiffness=kr, return_length=0.04)
    t_final = 1.0
    if kr == 0.0:
        v0 = abs(v0) + 0.01  # no spring: the mass must be heading into the chain
        # it leaves the chain at the slack length L0 no faster than sqrt(2 E0 / m) and coasts:
        # stop before the chain length would pass through zero (a physically impossible state,
        # which stops a run)
        e0 = simulate(CH2, load, PATS2[i], x0, v0, 0.0).total_energy()[0]
        t_final = min(1.0, float(CH2.slack_length(PATS2[i])) / np.sqrt(2.0 * e0 / load.mass))
    tr = simulate(CH2, load, PATS2[i], x0, v0, t_final)
    e = tr.total_energy()
    err = np.abs(tr.energy_balance_error()).max()
    assert err <= 1e-10 * max(e.max(), 1e-12)
    # with no pull-out and no switch, the energy itself is conserved
    if not tr.events_of("pullout"):
        assert np.abs(e - e[0]).max() <= 1e-10 * max(e[0], 1e-12)
    # lobe energies sum to the chain energy
    np.testing.assert_allclose(tr.lobe_energies(0).sum(axis=(1, 2)), tr.chain_energy(0),
                               rtol=1e-10, atol=1e-15)
