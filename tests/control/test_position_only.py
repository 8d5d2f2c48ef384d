"""Controllers on a plant that measures the position only, as a device does.

A device senses neither the velocity nor which motor units have latched (``effective`` is
empty).  A controller with a delay model must then take the pattern acting over the next step
from its own commands: the one issued ``delay_steps`` instants ago.  Taking the last command (which
has not acted yet) biased the observer and the in-flight prediction, and the MPC on a device
limit-cycled between 87.1 and 92.5 mm where the simulator holds 90 mm within 0.1 mm.
"""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.config import default_config
from dma_opt.control.linear_mpc import LinearMPC, LinearMPCSettings
from dma_opt.control.mpc import make_mpc
from dma_opt.hardware.executor import PositionOnlyPlant
from dma_opt.sim import Plant, run_loop

CFG = default_config()
CHAIN = CFG.chains()[0]
LOAD = CFG.load()
DT = CFG.plant.control_period


def _hybrid():
    return make_mpc(CFG.chains(), LOAD, CFG.mpc, switch_on_time=CFG.plant.switch_on_time,
                    switch_off_time=CFG.plant.switch_off_time)


def _linear():
    return LinearMPC(CHAIN, LOAD, LinearMPCSettings(), delay_steps=2)


def _last_positions(plant, ctl, t_final: float = 1.5, n: int = 50) -> np.ndarray:
    tr = run_loop(plant, ctl, t_final, control_period=DT, measure_velocity=False)
    return np.array([s.x for s in tr.steps[-n:]])


@pytest.mark.parametrize("make", [_hybrid, _linear], ids=["hybrid_mpc", "linear_mpc"])
def test_position_only_loop_holds_the_reference_as_the_sensed_one_does(make) -> None:
    sensed = _last_positions(Plant(CHAIN, LOAD, 0.095, 0.0), make())
    blind = _last_positions(PositionOnlyPlant(Plant(CHAIN, LOAD, 0.095, 0.0)), make())
    # the sensed loop: within about 0.1 mm of 90 mm over the last half second
    assert np.abs(sensed - 0.090).max() < 0.3e-3
    # without the effective patterns: the same band (before the fix: 87.1 .. 92.5 mm)
    assert np.abs(blind - 0.090).max() < 0.3e-3
    assert abs(blind.mean() - sensed.mean()) < 0.1e-3


LATENCY = 0.006  # s: a device loop's write, after the measurement (its 5 ms compute deadline)


def _hybrid_told(latency: float):
    from dma_opt.control.mpc.controller import HybridMPCOptions

    opts = HybridMPCOptions(control_period=DT, latency=latency)
    return make_mpc(CFG.chains(), LOAD, CFG.mpc, opts, switch_on_time=CFG.plant.switch_on_time,
                    switch_off_time=CFG.plant.switch_off_time)


def test_a_latency_the_mpc_is_not_told_of_makes_it_limit_cycle_and_telling_it_cures_it() -> None:
    """The pattern computed from the measurement at t_k reaches the plant at t_k + 6 ms (a
    device loop).  Not told, the MPC swings by millimetres (the emulator's 86-94 mm); told
    (``HybridMPCOptions.latency``), it holds the simulator's band again."""
    def late() -> PositionOnlyPlant:
        return PositionOnlyPlant(Plant(CHAIN, LOAD, 0.095, 0.0), command_latency=LATENCY,
                                 control_period=DT)

    untold = _last_positions(late(), _hybrid_told(0.0), t_final=3.0, n=100)
    told = _last_positions(late(), _hybrid_told(LATENCY), t_final=3.0, n=100)
    assert np.ptp(untold) > 3e-3  # a limit cycle of several millimetres
    assert np.abs(told - 0.090).max() < 0.3e-3
    assert abs(told.mean() - 0.090) < 0.1e-3


def test_an_instant_the_mpc_missed_is_accounted_for_with_the_pattern_applied_there() -> None:
    """Stepped at t = 0 and again at 2 dt, told that [3, 3, 1, 0] was applied at dt (it was
    busy then): the commands in flight are then that pattern and the new answer (delay 2),
    the observer predicted over both periods, and the dwell counts from dt.  Not told, it took
    the 2 dt since its last step for one period: its commands in flight were its own answer
    at 0 and the new one, one instant out of step with the plant."""
    from dma_opt.sim.protocol import Measurement

    applied = np.array([3, 3, 1, 0])

    def run(missed):
        mpc = _hybrid_told(0.0)
        assert mpc.delay_steps == 2
        mpc.reset()
        zero = (np.zeros(4, dtype=np.int64),)
        first = mpc.step(Measurement(t=0.0, position=0.095, velocity=None, commanded=zero,
                                       effective=()))
        mpc.step(Measurement(t=2 * DT, position=0.0948, velocity=None, commanded=zero,
                             effective=()), missed=missed)
        return mpc, first

    told, first = run([(DT, applied)])
    q = [tuple(int(v) for v in p[0]) for p in told._queue]
    assert q[0] == tuple(applied)
    assert len(q) == 2 and told._k == 3  # three instants: 0, dt (missed), 2 dt
    untold, first_u = run(())
    assert np.array_equal(first, first_u)
    qu = [tuple(int(v) for v in p[0]) for p in untold._queue]
    assert qu[0] == tuple(int(v) for v in first)  # its answer at 0, held at dt
    assert untold._k == 3
