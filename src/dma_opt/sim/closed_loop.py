r"""The closed-loop harness every controller is judged with, and open-loop simulation.

:func:`run_closed_loop` samples the true plant (:class:`~dma_opt.sim.plant.Plant`) every
``control_period``: at ``t_k = k * control_period`` (k = 0, 1, ... while ``t_k < t_final``) it
builds a :class:`~dma_opt.sim.protocol.Measurement` (exact position, velocity or None, the patterns
commanded at the previous instant and the effective ones now), calls ``controller.step`` and
commands the returned pattern(s) through the solenoid delays; the plant then runs exactly (every
event located) until the next instant.  ``controller.reset()`` is called once first.

Per control step a :class:`~dma_opt.sim.trajectory.ControlStep` is recorded with the commanded and
effective counts, the wall time of ``step`` and ``controller.last_info`` when the controller has
that attribute (the MPC's and the baseline's typed step records, kept as they are; anything
mutable is copied).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from dma_opt.budget import check_simulation
from dma_opt.errors import ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load
from dma_opt.model.ranges import omega_max
from dma_opt.sim.disturbance import Disturbance
from dma_opt.sim.plant import Plant, normalize_patterns
from dma_opt.sim.protocol import SWITCH_OFF_TIME, SWITCH_ON_TIME, Controller, PlantInterface
from dma_opt.sim.trajectory import ControlStep, Trajectory


def _check_times(t_final: float, control_period: float) -> tuple[float, float]:
    try:
        tf = float(t_final)
        cp = float(control_period)
    except (TypeError, ValueError):
        raise ParameterError(
            f"t_final and control_period must be numbers but are {t_final!r}, {control_period!r}"
        ) from None
    if not math.isfinite(tf) or tf < 0:
        raise ParameterError(f"t_final must be finite and >= 0 (seconds) but is {t_final!r}")
    if not math.isfinite(cp) or cp <= 0:
        raise ParameterError(f"control_period must be > 0 (seconds) but is {control_period!r}")
    return tf, cp


def _snapshot(info: Any) -> Any:
    """The controller's ``last_info`` as of now: frozen records as they are, anything else copied
    (a dict the controller may change later)."""
    if info is None:
        return None
    params = getattr(type(info), "__dataclass_params__", None)
    if params is not None and params.frozen:
        return info
    return copy.deepcopy(info)


def run_closed_loop(
    chains: Chain | Sequence[Chain],
    load: Load,
    controller: Controller,
    x0: float,
    v0: float,
    t_final: float,
    *,
    control_period: float = 0.01,
    disturbance: float | Disturbance | Any = 0.0,
    switch_on_time: float = SWITCH_ON_TIME,
    switch_off_time: float = SWITCH_OFF_TIME,
    initial_pattern: Any = None,
    measure_velocity: bool = True,
    sample_dt: float | None = None,
    max_events: int = 10_000_000,
) -> Trajectory:
    """Simulate ``controller`` in closed loop with the exact plant.

    Parameters
    ----------
    chains : Chain or sequence of Chain
        One chain per chain of the load, as a tuple; a single Chain for a one-chain load.
    load : Load
        Any load of :mod:`dma_opt.model.loads` (the plant reads its ``LoadForm``).
    controller : Controller
        Anything with ``reset()`` and ``step(measurement) -> pattern`` (one pattern for one chain,
        a tuple of one per chain for a load with several chains); counts per unit or boolean masks.
    x0, v0 : float
        Initial position (m) and velocity (m/s).
    t_final : float
        Final time (s), >= 0.
    control_period : float
        Time between controller calls (s).
    disturbance : float, callable of t, or Disturbance
        Disturbance force (N): constant, step (``StepDisturbance``) and piecewise constant are
        exact; a callable is sampled at 1 ms cell midpoints (``FunctionDisturbance``).
    switch_on_time, switch_off_time : float
        Solenoid delays (s); 0 makes commands act at once.
    initial_pattern : pattern or tuple, optional
        Solenoid state at t = 0 (effective and commanded); default all off.
    measure_velocity : bool
        Pass the exact velocity to the controller (else ``velocity=None``).
    sample_dt : float, optional
        Also record the exact state on a uniform grid (for smooth plots).
    max_events : int
        Safety limit on event-loop iterations.

    Returns
    -------
    Trajectory
        Rows at the start, every event, every control instant (kind ``"control"``) and the end;
        ``trajectory.steps`` holds one :class:`ControlStep` per controller call.

    Raises
    ------
    ParameterError
        Bad times, states or plant parameters.
    PatternError
        The controller returned a pattern the actuator cannot realise.
    """
    tf, cp = _check_times(t_final, control_period)
    plant = Plant(chains, load, x0, v0, disturbance=disturbance, switch_on_time=switch_on_time,
                  switch_off_time=switch_off_time, initial_pattern=initial_pattern,
                  sample_dt=sample_dt, max_events=max_events)
    check_simulation(tf, sample_dt=sample_dt, control_period=cp,
                     omega_max=omega_max(plant.chains, load))  # before the loop starts
    return run_loop(plant, controller, t_final, control_period=control_period,
                    measure_velocity=measure_velocity)


def run_loop(
    plant: PlantInterface,
    controller: Controller,
    t_final: float,
    *,
    control_period: float = 0.01,
    measure_velocity: bool = True,
) -> Any:
    """Run ``controller`` in closed loop with any plant (simulator, device, replayed log).

    At ``t_k = k * control_period`` (k = 0, 1, ... while ``t_k < t_final``, relative to the plant's
    time at the call): ``plant.advance(t_k)`` (not at k = 0), ``plant.measure()``,
    ``controller.step(measurement)``, ``plant.command(pattern)``; then ``plant.advance(t_final)``
    and ``plant.finish(steps)``.  ``controller.reset()`` is called once first.

    A real-time plant may skip instants it can no longer meet (a device's overrun policy,
    :class:`dma_opt.hardware.executor.DevicePlant`): when ``plant.t`` after ``advance(t_k)`` is a
    later instant ``t_j`` of the grid, the loop goes on from ``j`` (and ends if ``t_j`` is at or
    past ``t_final``).  A simulator never does, and its loop is unchanged.

    Parameters
    ----------
    plant : PlantInterface
        Anything with ``t``, ``measure()``, ``command(pattern)``, ``advance(t)`` and
        ``finish(steps)`` (:class:`~dma_opt.sim.protocol.PlantInterface`).
    controller : Controller
        Anything with ``reset()`` and ``step(measurement) -> pattern``.
    t_final : float
        Run length (s), >= 0.
    control_period : float
        Time between controller calls (s), > 0.
    measure_velocity : bool
        Pass the plant's velocity to the controller (else ``velocity=None``).

    Returns
    -------
    Any
        What ``plant.finish(steps)`` returns: a :class:`~dma_opt.sim.trajectory.Trajectory` for
        the simulator, with one :class:`ControlStep` per controller call in ``steps``.

    Raises
    ------
    ParameterError
        Bad times, or ``plant``/``controller`` lack the interface.
    PatternError
        The controller returned a pattern the actuator cannot realise.
    """
    tf, cp = _check_times(t_final, control_period)
    for obj, name, methods in ((controller, "controller", ("reset", "step")),
                               (plant, "plant", ("measure", "command", "advance", "finish"))):
        missing = [m for m in methods if not hasattr(obj, m)]
        if missing:
            raise ParameterError(
                f"{name} must have {', '.join(m + '()' for m in methods)} but "
                f"{type(obj).__name__} lacks {', '.join(missing)}"
            )
    t0 = float(plant.t)
    controller.reset()
    steps: list[ControlStep] = []
    k = 0
    while True:
        tk = t0 + k * cp
        if k * cp >= tf and not (k == 0 and tf == 0):
            break
        if k > 0:
            plant.advance(tk)
            t_now = float(plant.t)
            if t_now > tk:  # a real-time plant skipped instants it could no longer meet
                k = round((t_now - t0) / cp)
                if k * cp >= tf:
                    break
        true = plant.measure()
        meas = true if measure_velocity or true.velocity is None else \
            dataclasses.replace(true, velocity=None)
        w0 = time.perf_counter()
        out = controller.step(meas)
        wall = time.perf_counter() - w0
        masks = plant.command(out, "controller output")
        cmd = tuple(m.sum(axis=-1) for m in masks)
        info = getattr(controller, "last_info", None)
        steps.append(ControlStep(t=true.t, x=true.position, v=true.velocity,
                                 measured_velocity=meas.velocity, commanded=cmd,
                                 effective=meas.effective, info=_snapshot(info),
                                 wall_time=wall))
        k += 1
        if tf == 0:
            break
    if plant.t <= t0 + tf:
        plant.advance(t0 + tf)
    return plant.finish(steps)


def simulate(
    chains: Chain | Sequence[Chain],
    load: Load,
    pattern: Any,
    x0: float,
    v0: float,
    t_final: float,
    *,
    disturbance: float | Disturbance | Any = 0.0,
    sample_dt: float | None = None,
    max_events: int = 10_000_000,
) -> Trajectory:
    """Open-loop simulation with a constant pattern (effective from t = 0; no solenoid delay).

    Parameters
    ----------
    chains, load, x0, v0, t_final, disturbance, sample_dt, max_events
        As in :func:`run_closed_loop`.
    pattern : pattern or tuple of patterns
        The pattern(s) held throughout (pull-outs still drop motor units).

    Returns
    -------
    Trajectory
    """
    tf, _ = _check_times(t_final, 1.0)
    plant = Plant(chains, load, x0, v0, disturbance=disturbance, initial_pattern=pattern,
                  sample_dt=sample_dt, max_events=max_events)
    check_simulation(tf, sample_dt=sample_dt, omega_max=omega_max(plant.chains, load))
    plant.advance(tf)
    plant.record("end")
    return plant.trajectory()


def counts_tuple(chains: tuple[Chain, ...], patterns: Any) -> tuple[np.ndarray, ...]:
    """Counts per unit, one array per chain, of a pattern or tuple of patterns."""
    return tuple(m.sum(axis=-1) for m in normalize_patterns(chains, patterns))
