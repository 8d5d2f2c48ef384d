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
