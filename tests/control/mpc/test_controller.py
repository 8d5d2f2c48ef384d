"""HybridMPC in closed loop on the exact plant (solenoid delays, pull-out modelled).

Known answers: the constraints the MPC enforces must hold on the real plant (no pull-out, dwell
between changes, never a failed motor unit), the offset-free estimate must converge to the true
disturbance, and regulation/tracking must end near the reference.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dma_opt.control.metrics import trajectory_metrics
from dma_opt.control.mpc.controller import HybridMPC, HybridMPCOptions
from dma_opt.control.mpc.problem import MPCSettings
from dma_opt.errors import ParameterError
from dma_opt.model import Chain, UnitParams, default_chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad
from dma_opt.sim.closed_loop import run_closed_loop
from dma_opt.sim.protocol import Controller, Measurement

SETTINGS = MPCSettings(horizon=5, min_dwell=3)


def dwell_ok(traj, dwell: int) -> bool:
    cmds = [tuple(np.sort(c)) for st in traj.steps for c in st.commanded]
    changes = [k for k in range(1, len(cmds)) if cmds[k] != cmds[k - 1]]
    return all(b - a >= dwell for a, b in itertools.pairwise(changes))


def test_protocol_and_regulation() -> None:
    ch, load = default_chain(), ReturnSpringLoad()
    ctl = HybridMPC(ch, load, SETTINGS, HybridMPCOptions(delay_steps=2))
    assert isinstance(ctl, Controller)
    traj = run_closed_loop(ch, load, ctl, 0.095, 0.0, 0.8, sample_dt=1e-3)
    m = trajectory_metrics(traj, 0.090, window=0.3)
    assert m.pullouts == 0
    assert m.position_radius < 5e-4  # ends within half a millimetre
    assert dwell_ok(traj, 3)
    recs = ctl.records
    assert len(recs) == len(traj.steps) == 80
    assert all(r.status == "optimal" and r.gap <= SETTINGS.mip_gap for r in recs)
    assert all(r.bound <= r.objective for r in recs)
    assert traj.steps[-1].info.solve_time_s == recs[-1].solve_time_s


def test_offset_free_with_a_constant_disturbance() -> None:
    ch, load = default_chain(), ReturnSpringLoad()
    ctl = HybridMPC(ch, load, SETTINGS, HybridMPCOptions(delay_steps=2))
    traj = run_closed_loop(ch, load, ctl, 0.095, 0.0, 1.0, disturbance=0.5, sample_dt=1e-3)
    m = trajectory_metrics(traj, 0.090, window=0.3)
    assert m.pullouts == 0
    assert abs(ctl.records[-1].d_hat - 0.5) < 0.05
    assert abs(m.offset) < 3e-4
    # the same run without the estimate sits further from the reference
    blind = HybridMPC(ch, load, SETTINGS,
                      HybridMPCOptions(delay_steps=2, estimate_disturbance=False))
    traj_b = run_closed_loop(ch, load, blind, 0.095, 0.0, 1.0, disturbance=0.5, sample_dt=1e-3)
    mb = trajectory_metrics(traj_b, 0.090, window=0.3)
    assert abs(mb.offset) > abs(m.offset)


def test_failed_motor_units_are_never_commanded() -> None:
    u = UnitParams()
    uf = UnitParams(failed=(True, True, False, False, False, True))
    ch = Chain([u, uf, u, u])
    load = ReturnSpringLoad()
    ctl = HybridMPC(ch, load, SETTINGS, HybridMPCOptions(delay_steps=2))
    traj = run_closed_loop(ch, load, ctl, 0.095, 0.0, 0.5)
    healthy = ch.n_healthy
    for st in traj.steps:
        assert np.all(st.commanded[0] <= healthy)
    m = trajectory_metrics(traj, 0.090, window=0.2)
    assert m.pullouts == 0 and m.position_radius < 1e-3


def test_replan_after_a_failure() -> None:
    """The plant loses three motor units at t = 0.3 s; set_chains re-plans with what is left."""
    healthy_chain = default_chain()
    uf = UnitParams(failed=(True, True, True, False, False, False))
    broken = Chain([uf, UnitParams(), UnitParams(), UnitParams()])
    load = ReturnSpringLoad()
    ctl = HybridMPC(healthy_chain, load, SETTINGS, HybridMPCOptions(delay_steps=2))

    class Failing:
        def __init__(self) -> None:
            self.switched = False

        def reset(self) -> None:
            ctl.reset()

        def step(self, meas: Measurement):
            if meas.t >= 0.3 and not self.switched:
                ctl.set_chains(broken)
                self.switched = True
            return ctl.step(meas)

    from dma_opt.model.pattern_sets import chain_patterns

    old_solver = ctl.solver
    # the broken chain is the plant from the start (its failed units are simply never on before)
    run_closed_loop(broken, load, Failing(), 0.095, 0.0, 0.6)
    # a re-plan happened: a new solver, built on the broken chain (derated by the margin)
    assert ctl.solver is not old_solver and ctl.chains == (broken,)
    assert ctl.solver.model.chains[0].n_healthy.tolist() == [3, 6, 6, 6]
    allowed = {tuple(int(v) for v in p) for p in chain_patterns(broken)}
    assert len(allowed) == 4 * 7**3  # 4 levels on unit 0, 7 on the others (ordered patterns)
    after = [r for r in ctl.records if r.t >= 0.3]
    before = [r for r in ctl.records if r.t < 0.3]
    assert len(after) == 30 and len(before) == 30
    assert all(tuple(r.pattern[0]) in allowed and not r.fallback for r in after)
    # the searched candidate sets: before, the healthy identical chain's multisets of 4 counts
    # in 0..6 (C(10, 4) = 210); after, the broken chain's ordered patterns
    assert old_solver.n_joint == 210 and ctl.solver.n_joint == 4 * 7**3
    assert all(tuple(sorted(r.pattern[0], reverse=True)) in
               {tuple(int(v) for v in p) for p in chain_patterns(default_chain())} for r in before)


def test_antagonistic_pair() -> None:
    ch = Chain(UnitParams(n_motor_units=3), n_units=2)
    load = AntagonisticLoad(mass=0.5, fixture_distance=0.092)
    st = MPCSettings(horizon=4, reference=0.046, x_min=0.041, x_max=0.051, min_dwell=3)
    ctl = HybridMPC([ch, ch], load, st, HybridMPCOptions(delay_steps=2))
    traj = run_closed_loop([ch, ch], load, ctl, 0.044, 0.0, 0.8, sample_dt=1e-3)
    m = trajectory_metrics(traj, 0.046, window=0.3)
    assert m.pullouts == 0
    assert m.position_radius < 1e-3
    assert all(len(s.commanded) == 2 for s in traj.steps)


def test_tracking_a_step_reference() -> None:
    ch, load = default_chain(), ReturnSpringLoad()

    def ref(t: float) -> float:
        return 0.090 if t < 0.3 else 0.093

    ctl = HybridMPC(ch, load, SETTINGS,
                    HybridMPCOptions(delay_steps=2, reference_levels=(0.090, 0.093)), reference=ref)
    traj = run_closed_loop(ch, load, ctl, 0.090, 0.0, 0.9, sample_dt=1e-3)
    m = trajectory_metrics(traj, 0.093, window=0.3)
    # 0.093 m is just past the all-off slack length (0.092 m), where few distinct forces exist:
    # the loop ends in a quantisation limit cycle of about half a millimetre around the reference
    assert m.pullouts == 0
    assert abs(m.offset) < 2e-4 and m.position_radius < 1e-3
    assert ctl.records[0].reference == 0.090 and ctl.records[-1].reference == 0.093


@pytest.mark.parametrize("gains", [None, (2 * np.pi * 3.0, 1.0)])
def test_deadline_mode_falls_back_and_records_it(gains) -> None:
    """A node limit of 1 stops every search before its first descent reaches a full plan, so
    every step falls back to the Method II quantizer of the PD force law (known answer: the
    quantizer called directly on the recorded estimate), with the default or given gains."""
    from dma_opt.control.quantize import TableQuantizer

    ch, load = default_chain(), ReturnSpringLoad()
    st = MPCSettings(horizon=10, min_dwell=3, time_limit=1.0)
    kw = {} if gains is None else {"fallback_wn": gains[0], "fallback_zeta": gains[1]}
    # without the cheap first incumbent (which would give every step a plan)
    ctl = HybridMPC(ch, load, st, HybridMPCOptions(
        delay_steps=2, solver_options={"grid": (5, 5, 3), "node_limit": 1,
                                       "first_incumbent": False}, **kw))
    traj = run_closed_loop(ch, load, ctl, 0.095, 0.0, 0.2)
    assert len(traj.steps) == len(ctl.records) == 20
    assert all(r.fallback for r in ctl.records)
    quant = TableQuantizer(ch)
    wn, zeta = (2 * np.pi * 5.0, 0.8) if gains is None else gains
    dt = 0.01
    prev = np.zeros(4, dtype=int)
    for r in ctl.records:
        assert r.status == "node_limit" and r.fallback.startswith("quantizer (node_limit")
        assert r.objective == np.inf
        x, v, d, ref = r.x_pred, r.v_pred, r.d_hat, r.reference
        want = load.mass * (-(wn**2) * (x - ref) - 2 * zeta * wn * v)
        net = want - (float(load.spring_force(x)) + d)
        expected = quant.quantize(-net, x, prev, x + dt * v).pattern
        assert sorted(r.pattern[0]) == sorted(np.asarray(expected).tolist())
        prev = np.asarray(r.pattern[0])
    # the commanded patterns are the recorded ones
    for stp, r in zip(traj.steps, ctl.records, strict=True):
        assert tuple(stp.commanded[0].tolist()) == r.pattern[0]


def test_all_off_fallback_commands_every_motor_unit_off() -> None:
    ch, load = default_chain(), ReturnSpringLoad()
    st = MPCSettings(horizon=10, min_dwell=3)
    ctl = HybridMPC(ch, load, st, HybridMPCOptions(
        fallback="all_off", solver_options={"grid": (5, 5, 3), "node_limit": 1,
                                            "first_incumbent": False}))
    # start from a non-zero command: all-off is not "hold the previous pattern"
    p = ctl.step(Measurement(t=0.0, position=0.09, velocity=0.0,
                             commanded=(np.array([6, 6, 0, 0]),)))
    assert np.array_equal(p, np.zeros(4, dtype=int))
    assert ctl.records[-1].fallback.startswith("all_off (node_limit")


def test_solver_setup_is_done_at_construction() -> None:
    """Nothing is built inside the first step: kernels warmed up, every needed cut table made."""
    ch, load = default_chain(), ReturnSpringLoad()
    ctl = HybridMPC(ch, load, SETTINGS, HybridMPCOptions(solver_options={"grid": (5, 5, 3)}))
    assert ctl.solver._warm and set(ctl.solver._cut_tables) == {(0.090, 0.090)}
    ctl = HybridMPC(ch, load, SETTINGS, HybridMPCOptions(
        solver_options={"grid": (5, 5, 3)}, reference_levels=(0.090, 0.093)),
        reference=lambda t: 0.090)
    assert set(ctl.solver._cut_tables) == {(0.090, 0.090), (0.093, 0.093), (0.090, 0.093)}
    ctl = HybridMPC(ch, load, SETTINGS, HybridMPCOptions(solver_options={"grid": (5, 5, 3)}),
                    reference=lambda t: 0.090)
    assert None in ctl.solver._cut_tables  # a reference function: the reference-free table
    before = dict(ctl.solver._cut_tables)
    ctl.step(Measurement(t=0.0, position=0.095, velocity=0.0))
    assert ctl.solver._cut_tables == before


def test_bad_input() -> None:
    ch, load = default_chain(), ReturnSpringLoad()
    with pytest.raises(ParameterError, match="outside the position bounds"):
        HybridMPC(ch, load, SETTINGS, reference=0.2)
    for bad in ("panic", "hold"):
        with pytest.raises(ParameterError, match="fallback must be 'quantizer' or 'all_off'"):
            HybridMPC(ch, load, SETTINGS, HybridMPCOptions(fallback=bad))  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="fallback_wn"):
        HybridMPC(ch, load, SETTINGS, HybridMPCOptions(fallback_wn=0.0))
    with pytest.raises(ParameterError, match="fallback_zeta"):
        HybridMPC(ch, load, SETTINGS, HybridMPCOptions(fallback_zeta=-0.1))
    with pytest.raises(ParameterError, match="delay_steps"):
        HybridMPC(ch, load, SETTINGS, HybridMPCOptions(delay_steps=-1))
    ctl = HybridMPC(ch, load, SETTINGS)
    with pytest.raises(ParameterError, match="finite"):
        ctl.step(Measurement(t=0.0, position=float("nan"), velocity=0.0))


def test_a_reference_jump_past_a_level_builds_no_table_in_a_step() -> None:
    """Levels 85, 90, 93 mm: a reference function that jumps 85 -> 93 mm gives horizon tails
    spanning [85, 93] mm; the table for that span is prepared at construction (every pair of
    levels), so no step builds one (before: only neighbour pairs, and the step built the
    reference-free table, 24 s on the default grid)."""
    ch, load = default_chain(2), ReturnSpringLoad(return_length=0.060)
    st = MPCSettings(reference=0.045, x_min=0.038, x_max=0.052, horizon=5, min_dwell=3)

    def ref(t: float) -> float:
        return 0.042 if t < 0.05 else 0.048

    ctl = HybridMPC(ch, load, st, HybridMPCOptions(
        delay_steps=2, solver_options={"grid": (5, 5, 3)},
        reference_levels=(0.042, 0.045, 0.048)), reference=ref)
    prepared = set(ctl.solver._cut_tables)
    assert (0.042, 0.048) in prepared and None not in prepared
    run_closed_loop(ch, load, ctl, 0.043, 0.0, 0.15)
    assert set(ctl.solver._cut_tables) == prepared  # nothing built inside a step


def test_it_continues_from_a_pattern_applied_instead_of_its_answer() -> None:
    """When another pattern than the MPC's last answer was applied (a real-time loop's fallback
    or earlier plan step), ``step(..., applied=)`` says so and the MPC continues from it: with a
    minimum dwell of 3 it must hold that pattern (a change just happened), so its next answer
    is that pattern, whatever it had planned itself.  The plant's ``commanded`` alone changes
    nothing (a plant reports commands without its failed motor units, which the MPC's re-fire
    logic must see as they were)."""
    ch, load = default_chain(), ReturnSpringLoad()
    ctl = HybridMPC(ch, load, SETTINGS)
    zero = np.zeros(4, dtype=np.int64)
    p0 = ctl.step(Measurement(t=0.0, position=0.092, velocity=0.0, commanded=(zero,)))
    assert len(ctl.plan_ahead) == SETTINGS.horizon - 1
    other = np.array([2, 2, 2, 0])
    assert not np.array_equal(np.sort(p0), np.sort(other))
    p1 = ctl.step(Measurement(t=0.01, position=0.092, velocity=0.0, commanded=(other,)),
                  applied=other)
    assert ctl.records[-1].fallback == "" and ctl.records[-1].status != "infeasible"
    assert np.array_equal(p1, other)
    # its own answer applied: the plan ahead is followed as made
    ahead = ctl.plan_ahead
    p2 = ctl.step(Measurement(t=0.02, position=0.092, velocity=0.0, commanded=(p1,)))
    assert np.array_equal(p2, other) and np.array_equal(np.sort(ahead[0][0]), np.sort(p2))
    # without applied=, the same measurement leaves the MPC on its own answer p0
    ctl.reset()
    q0 = ctl.step(Measurement(t=0.0, position=0.092, velocity=0.0, commanded=(zero,)))
    q1 = ctl.step(Measurement(t=0.01, position=0.092, velocity=0.0, commanded=(other,)))
    assert np.array_equal(q0, p0) and not np.array_equal(np.sort(q1), np.sort(other))


def test_deadline_in_the_past_answers_with_the_first_incumbent() -> None:
    import time

    ch, load = default_chain(), ReturnSpringLoad()
    ctl = HybridMPC(ch, load, MPCSettings(horizon=6))
    m = Measurement(t=0.0, position=0.095, velocity=0.0, commanded=(np.zeros(4, int),))
    ctl.step(m)
    full = ctl.records[-1]
    ctl.reset()
    ctl.step(m, deadline=time.perf_counter() - 1.0)
    rec = ctl.records[-1]
    assert full.status == "optimal"
    assert rec.status == "time_limit" and rec.fallback == "" and rec.nodes < full.nodes
    assert rec.objective >= full.objective - 1e-12 and rec.bound <= full.objective + 1e-12
    assert rec.gap == pytest.approx((rec.objective - rec.bound) / rec.objective)
