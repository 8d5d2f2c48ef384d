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
