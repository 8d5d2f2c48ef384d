"""Switching laws produce the patterns they promise; the closed-loop harness follows the protocol;
the batched simulator agrees with the scalar plant; bad input gives clear errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dma_opt.errors import InfeasibleError, ParameterError, PatternError
from dma_opt.model import default_chain, enumerate_patterns
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad
from dma_opt.sim import (
    ConstantPattern,
    FunctionLaw,
    Measurement,
    Plant,
    PositionSwitch,
    TimeSwitch,
    VelocitySwitch,
    run_closed_loop,
    simulate,
    simulate_batch,
    static_equilibrium,
)

CH2 = default_chain(2)
LOAD = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.04)


def commanded(tr):
    return [tuple(int(c) for c in s.commanded[0]) for s in tr.steps]


def test_time_switch_commands_by_time():
    law = TimeSwitch([0.05], [[2, 1], [3, 3]])
    tr = run_closed_loop(CH2, LOAD, law, 0.036, 0.0, 0.1)
    ts = [s.t for s in tr.steps]
    assert ts == pytest.approx([0.01 * k for k in range(10)], abs=1e-15)
    assert commanded(tr) == [(2, 1)] * 5 + [(3, 3)] * 5


def test_position_switch_follows_measured_position():
    law = PositionSwitch(0.0385, left=[0, 0], right=[4, 2])
    tr = run_closed_loop(CH2, LOAD, law, 0.033, 0.0, 1.0, switch_on_time=0, switch_off_time=0)
    for s, cmd in zip(tr.steps, commanded(tr), strict=True):
        assert cmd == ((0, 0) if s.x < 0.0385 else (4, 2))
    assert {(0, 0), (4, 2)} <= set(commanded(tr))


def test_velocity_switch_follows_velocity_sign():
    law = VelocitySwitch(extending=[3, 3], retracting=[6, 0])
    tr = run_closed_loop(CH2, LOAD, law, 0.033, 0.0, 1.0)
    prev = None
    for s, cmd in zip(tr.steps, commanded(tr), strict=True):
        want = (3, 3) if s.v > 0 else (6, 0) if s.v < 0 else (prev or (3, 3))
        assert cmd == want
        prev = cmd
    with pytest.raises(ParameterError, match="velocity"):
        run_closed_loop(CH2, LOAD, VelocitySwitch([3, 3], [6, 0]), 0.033, 0.0, 0.1,
                        measure_velocity=False)


def test_function_law_and_measurement_contents():
    seen: list[Measurement] = []

    def fn(meas):
        seen.append(meas)
        return (2, 0) if meas.t < 0.045 else np.array([1, 1])

    law = FunctionLaw(fn, reset_fn=seen.clear)
    tr = run_closed_loop(CH2, LOAD, law, 0.036, 0.01, 0.1, switch_on_time=0.02,
                         switch_off_time=0.01)
    assert len(seen) == 10 and len(tr.steps) == 10
    assert seen[0].velocity == 0.01 and seen[0].position == 0.036
    assert list(seen[1].commanded[0]) == [2, 0]  # commanded at the previous instant
    assert list(seen[1].effective[0]) == [0, 0]  # the solenoids still switching on
    assert list(seen[3].effective[0]) == [2, 0]  # 20 ms later
    assert commanded(tr)[-1] == (1, 1)


class _InfoController:
    def __init__(self):
        self.n = 0
        self.last_info = None

    def reset(self):
        self.n = 0

    def step(self, meas):
        self.n += 1
        self.last_info = {"solve_time": 0.001 * self.n, "status": "optimal"}
        return [1, 0]


def test_harness_records_controller_info_per_step():
    tr = run_closed_loop(CH2, LOAD, _InfoController(), 0.036, 0.0, 0.05)
    df = tr.steps_frame()
    assert list(df["info_solve_time"]) == pytest.approx([0.001, 0.002, 0.003, 0.004, 0.005])
    assert set(df["info_status"]) == {"optimal"}
    assert (df["wall_time"] >= 0).all()


def test_antagonistic_harness_takes_pattern_pairs():
    load = AntagonisticLoad(mass=0.5, fixture_distance=0.092)
    tr = run_closed_loop((CH2, CH2), load, ConstantPattern(([2, 2], [1, 0])), 0.046, 0.0, 0.2)
    assert [tuple(s.commanded[1]) for s in tr.steps][-1] == (1, 0)
    df = tr.to_frame()
    for col in ("pattern_A", "pattern_B", "force_A", "force_B", "classes_B", "energy_chain_B"):
        assert col in df
    assert df["commanded_B"].iloc[-1] == "1,0"
    with pytest.raises(PatternError, match="one pattern per chain"):
        run_closed_loop((CH2, CH2), load, ConstantPattern([2, 2]), 0.046, 0.0, 0.1)


def test_trajectory_frame_and_solenoid_on_time():
    law = TimeSwitch([0.3], [[2, 0], [0, 0]])
    tr = run_closed_loop(CH2, LOAD, law, 0.036, 0.0, 0.5)
    on = tr.solenoid_on_time(0)
    np.testing.assert_allclose(on[0], [0.3, 0.3, 0, 0, 0, 0], atol=1e-12)
    assert on[1].sum() == 0
    df = tr.to_frame()
    assert {"t", "x", "v", "kind", "classes_A", "energy_total", "work_switch"} <= set(df)
    assert (np.diff(df["t"]) >= 0).all()
    ev = tr.events_frame()
    assert set(ev["kind"]) >= {"switch"}


def test_batch_matches_scalar_plant():
    pats = enumerate_patterns(6, 2)
    rng = np.random.default_rng(7)
    B = 64
    P = pats[rng.integers(0, len(pats), B)]
    x0 = rng.uniform(0.032, 0.05, B)
    v0 = rng.uniform(-0.15, 0.15, B)
    for load in (LOAD, ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.04,
                                        damping=0.8)):
        res = simulate_batch(CH2, load, P, x0, v0, 2.0, sample_dt=0.01)
        for i in range(0, B, 8):
            tr = simulate(CH2, load, P[i], x0[i], v0[i], 2.0, sample_dt=0.01)
            sel = tr.row_kind == "sample"
            assert np.abs(tr.x[sel] - res.x[i, 1:-1]).max() < 1e-13
            assert res.x[i, -1] == pytest.approx(tr.x[-1], abs=1e-13)
            nk = sum(1 for e in tr.events if e.kind in ("class", "taut", "slack"))
            assert res.n_crossings[i] == nk
            assert res.n_pullouts[i] == len(tr.events_of("pullout"))
        assert res.n_pullouts.sum() > 0 and res.n_crossings.sum() > 100


def test_batch_antagonistic_matches_scalar():
    load = AntagonisticLoad(mass=0.5, fixture_distance=0.092, damping=0.2)
    pa = np.array([[2, 2], [6, 0], [3, 1], [0, 0]])
    pb = np.array([[1, 1], [2, 2], [6, 6], [4, 2]])
    x0 = np.array([0.044, 0.047, 0.045, 0.046])
    v0 = np.array([0.1, -0.1, 0.05, 0.2])
    res = simulate_batch((CH2, CH2), load, (pa, pb), x0, v0, 1.0, sample_dt=0.01,
                         disturbance=np.array([0.0, 0.2, -0.1, 0.0]))
    for i in range(4):
        tr = simulate((CH2, CH2), load, (pa[i], pb[i]), x0[i], v0[i], 1.0, sample_dt=0.01,
                      disturbance=[0.0, 0.2, -0.1, 0.0][i])
        sel = tr.row_kind == "sample"
        assert np.abs(tr.x[sel] - res.x[i, 1:-1]).max() < 1e-13


def test_static_equilibrium_hand_value_and_errors():
    # [4, 2] Class II in both units: series stiffness 1/(1/420 + 1/210) = 140 N/m from 0.038 m
    x = static_equilibrium(CH2, LOAD, [4, 2])
    assert x == pytest.approx((20 * 0.04 + 140 * 0.038) / 160, rel=1e-14)
    # a resting load has zero acceleration: the plant stays put
    p = Plant(CH2, LOAD, x, 0.0, initial_pattern=[4, 2])
    p.advance(1.0)
    assert abs(p.x - x) < 1e-15
    slack_load = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.030)
    with pytest.raises(InfeasibleError, match="cannot hold chain A taut"):
        static_equilibrium(CH2, slack_load, [4, 2], require_taut=True)
    strong = ReturnSpringLoad(mass=0.5, return_stiffness=100.0, return_length=0.100)
    with pytest.raises(InfeasibleError, match="pulled out"):
        static_equilibrium(CH2, strong, [3, 3])
    free = ReturnSpringLoad(mass=0.5, return_stiffness=0.0)
    with pytest.raises(InfeasibleError, match="no equilibrium"):
        static_equilibrium(CH2, free, [1, 1], disturbance=-0.1)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"x0": math.nan}, "x0 must be finite"),
        ({"v0": math.inf}, "v0 must be finite"),
        ({"x0": -0.01}, "x0 = -0.01"),
        ({"t_final": -1.0}, "t_final must be finite and >= 0"),
        ({"control_period": 0.0}, "control_period must be > 0"),
        ({"switch_on_time": -0.01}, "switch_on_time must be >= 0"),
        ({"initial_pattern": [7, 0]}, "only 6 healthy"),
        ({"sample_dt": -1.0}, "sample_dt must be > 0"),
        ({"disturbance": "big"}, "disturbance must be"),
    ],
)
def test_bad_input_names_the_argument(kwargs, match):
    args = {"x0": 0.036, "v0": 0.0, "t_final": 0.1}
    args.update({k: kwargs.pop(k) for k in list(kwargs) if k in args})
    with pytest.raises((ParameterError, PatternError), match=match):
        run_closed_loop(CH2, LOAD, ConstantPattern([1, 1]), args["x0"], args["v0"],
                        args["t_final"], **kwargs)


def test_bad_controller_output_and_load():
    with pytest.raises(PatternError, match="controller output.*only 6 healthy"):
        run_closed_loop(CH2, LOAD, ConstantPattern([9, 0]), 0.036, 0.0, 0.1)
    with pytest.raises(PatternError, match="3 entries"):
        run_closed_loop(CH2, LOAD, ConstantPattern([1, 1, 1]), 0.036, 0.0, 0.1)
    with pytest.raises(ParameterError, match="mass must be > 0"):
        ReturnSpringLoad(mass=0.0)
    with pytest.raises(ParameterError, match="needs 2 chain"):
        simulate(CH2, AntagonisticLoad(), [1, 1], 0.05, 0.0, 0.1)
    with pytest.raises(ParameterError, match="between the fixtures"):
        simulate((CH2, CH2), AntagonisticLoad(fixture_distance=0.09), ([1, 1], [1, 1]),
                 0.1, 0.0, 0.1)


def test_pullout_in_closed_loop_records_and_continues():
    strong = ReturnSpringLoad(mass=0.5, return_stiffness=100.0, return_length=0.100)
    tr = run_closed_loop(CH2, strong, ConstantPattern([3, 3]), 0.040, 0.0, 0.5,
                         initial_pattern=[3, 3])
    assert tr.events_of("pullout")
    assert tr.t[-1] == 0.5
    # the command stays [3, 3] but the pulled-out units stay off until re-commanded
    assert list(tr.steps[-1].commanded[0]) == [3, 3]
    assert list(tr.effective_counts(0)[-1]) == [0, 0]


def test_solenoid_delay_lands_on_the_control_grid():
    # commanded at t = 0.26 with a 30 ms delay: in effect at the instant 0.29 although
    # 0.01 * 26 + 0.03 = 0.29000000000000004 > 0.01 * 29 in floating point
    assert 0.01 * 26 + 0.03 > 0.01 * 29
    law = TimeSwitch([0.255], [[0, 0], [2, 0]])
    tr = run_closed_loop(CH2, LOAD, law, 0.036, 0.0, 0.35, switch_on_time=0.03)
    eff = [tuple(int(c) for c in s.effective[0]) for s in tr.steps]
    assert eff[28] == (0, 0) and eff[29] == (2, 0)
    assert [e.t for e in tr.events_of("switch")] == [0.29]
