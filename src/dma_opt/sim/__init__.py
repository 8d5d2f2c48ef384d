r"""Exact simulation of DMA-driven loads, the closed-loop harness, switching laws, energy.

Closed loop (what every controller is judged with)::

    from dma_opt.sim import run_closed_loop
    traj = run_closed_loop(chains, load, controller, x0, v0, t_final,
                           control_period=0.01, disturbance=0.0,
                           switch_on_time=SWITCH_ON_TIME, switch_off_time=SWITCH_OFF_TIME,
                           initial_pattern=None, measure_velocity=True, sample_dt=None)

* ``chains``: one :class:`~dma_opt.model.Chain` per chain of the load, as a tuple
  (``(chain_A, chain_B)`` for ``AntagonisticLoad``); a single Chain is accepted for a one-chain
  load (``ReturnSpringLoad``, ``HangingLoad``).  ``load`` from :mod:`dma_opt.model.loads`; every
  part of the library reads only its ``LoadForm``.
* ``controller``: ``reset()`` once, then ``step(Measurement) -> pattern`` at every
  ``t_k = k * control_period < t_final`` (:mod:`dma_opt.sim.protocol`).  The measurement holds the
  exact position, the exact velocity (or None with ``measure_velocity=False``), the counts commanded
  at the previous instant and the effective counts now (lagging solenoids, pull-outs), one array per
  chain.  The output is one pattern (one chain) or a tuple of two, counts per unit or boolean
  masks; it goes through the solenoid delays (a motor unit commanded on becomes active
  ``switch_on_time`` later, off ``switch_off_time`` later; a reversal cancels a pending switch;
  completions within 1 ps after a control instant count as at it).  A motor unit pulled out
  (its lobe reached the holding force) stays off while its command stays on: it latches again
  only after being commanded off and then on.  A controller that keeps commanding a pattern
  whose motor units were pulled out therefore keeps the weaker effective pattern; the
  measurement's ``effective`` shows it.
* ``disturbance``: a number, ``StepDisturbance(time, after, before)``,
  ``PiecewiseConstantDisturbance`` (all exact) or any callable of time (``FunctionDisturbance``,
  sampled at 1 ms cell midpoints, not exact).
* Returns a :class:`Trajectory`: arrays ``t, x, v`` (one row per start / event / control instant /
  sample / end), ``effective_counts(chain)``, ``commanded_counts(chain)``, ``chain_force(chain)``,
  ``unit_classes(chain)``, energies (``kinetic_energy``, ``spring_energy``, ``chain_energy``,
  ``lobe_energies``, ``total_energy``), the ledger ``work_switch, work_pullout, work_disturbance, work_damping``,
  ``energy_balance_error()``, ``solenoid_on_time(chain)``, ``events`` (list of :class:`Event`:
  class / taut / slack / pullout / switch / latch_failed), ``steps`` (one :class:`ControlStep`
  per controller call: commanded and effective counts, ``info`` = a copy of
  ``controller.last_info`` if the controller has it, ``wall_time`` of ``step``), and the pandas
  views ``to_frame()``, ``events_frame()``, ``steps_frame()``.

Open loop: :func:`simulate` (a constant pattern from t = 0), or drive a :class:`Plant` directly
(``plant.command(pattern)``, ``plant.advance(t)``, ``plant.trajectory()``).

Batched: :func:`simulate_batch` runs many independent constant-pattern trajectories vectorised
over NumPy arrays (the same closed form and event logic as the scalar plant), returning a
:class:`BatchResult` on a uniform time grid.

Reference: :func:`dma_opt.sim.reference.reference_simulate` integrates the same plant with
``scipy.integrate.solve_ivp`` and terminal events (independent check and speed baseline).

Statics: :func:`static_equilibrium` (exact rest position for given patterns).

Switching laws (paper Fig. 8): :class:`ConstantPattern`, :class:`TimeSwitch`,
:class:`PositionSwitch`, :class:`VelocitySwitch`, :class:`FunctionLaw`.

What is exact: between events the motion is the closed-form solution of a (damped) harmonic
oscillator or a free mass; every event time (breakpoint crossings, slack/taut, pull-out at the
ultimate length) is located to machine precision on a monotone piece; solenoid completions,
control instants and disturbance changes are scheduled events.  Only a general function-of-time
disturbance is approximated (piecewise constant).
"""

from dma_opt.sim.batch import BatchResult, simulate_batch
from dma_opt.sim.closed_loop import run_closed_loop, run_loop, simulate
from dma_opt.sim.disturbance import (
    ConstantDisturbance,
    FunctionDisturbance,
    PiecewiseConstantDisturbance,
    StepDisturbance,
)
from dma_opt.sim.laws import (
    ConstantPattern,
    FunctionLaw,
    PositionSwitch,
    TimeSwitch,
    VelocitySwitch,
)
from dma_opt.sim.plant import Plant, SimulationError
from dma_opt.sim.protocol import (
    SWITCH_OFF_TIME,
    SWITCH_ON_TIME,
    Controller,
    Measurement,
    PlantInterface,
)
from dma_opt.sim.statics import static_equilibrium
from dma_opt.sim.trajectory import ControlStep, Event, Trajectory

__all__ = [
    "SWITCH_OFF_TIME",
    "SWITCH_ON_TIME",
    "BatchResult",
    "ConstantDisturbance",
    "ConstantPattern",
    "ControlStep",
    "Controller",
    "Event",
    "FunctionDisturbance",
    "FunctionLaw",
    "Measurement",
    "PiecewiseConstantDisturbance",
    "Plant",
    "PlantInterface",
    "PositionSwitch",
    "SimulationError",
    "StepDisturbance",
    "TimeSwitch",
    "Trajectory",
    "VelocitySwitch",
    "run_closed_loop",
    "run_loop",
    "simulate",
    "simulate_batch",
    "static_equilibrium",
]
