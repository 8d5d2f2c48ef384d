"""Making schedules: from counts (a hand-written table), a closed-loop run, an open-loop MPC plan.

Every builder assigns counts to motor units with :class:`~dma_opt.hardware.assign.Assigner`
(fewest toggles, thermal spread, never a failed motor unit) and records the provenance.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dma_opt.errors import ParameterError
from dma_opt.hardware.assign import AssignmentSettings, assign_counts
from dma_opt.hardware.schedule import Schedule, describe_actuator
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load

__all__ = ["jsonable", "schedule_from_counts", "schedule_from_plan", "schedule_from_trajectory"]


def jsonable(obj: Any) -> Any:
    """Plain JSON data for provenance: dataclasses and mappings become dicts, tuples lists,
    NumPy scalars numbers, non-finite floats the strings ``"inf"``, ``"-inf"``, ``"nan"``,
    anything else its ``str``.

    Parameters
    ----------
    obj : Any
        Settings or notes.
    """
    import dataclasses
    import math

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else str(f)
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def _settings_for(settings: AssignmentSettings | None, ton: float, toff: float
                  ) -> AssignmentSettings:
    if settings is None:
        return AssignmentSettings(switch_on_time=ton, switch_off_time=toff)
    return settings


def schedule_from_counts(
    chains: Chain | Sequence[Chain],
    load: Load,
    counts: Any,
    control_period: float,
    *,
    times: Any = None,
    switch_on_time: float = 0.030,
    switch_off_time: float = 0.015,
    controller: str = "hand",
    controller_settings: dict[str, Any] | None = None,
    source: str = "table",
    predicted_x: Any = None,
    predicted_v: Any = None,
    assignment: AssignmentSettings | None = None,
    notes: dict[str, Any] | None = None,
) -> Schedule:
    """A schedule from a table of counts per step, chain and unit.

    Parameters
    ----------
    chains, load
        The actuator.
    counts : array_like, shape (K, C, P) (or (K, P) for one chain)
        Motor units on per unit at each step.
    control_period : float
        Step length in s.
    times : array_like, optional
        Step times (default ``k * control_period``).
    switch_on_time, switch_off_time : float
        Solenoid delays in s (recorded in the actuator description).
    controller, controller_settings, source, notes
        Provenance.
    predicted_x, predicted_v : array_like, optional
        Predicted state at each step.
    assignment : AssignmentSettings, optional
        How counts become motor units (default: no duty limit, the given switching times).

    Returns
    -------
    Schedule
    """
    chs = (chains,) if isinstance(chains, Chain) else tuple(chains)
    arr = np.asarray(counts)
    if arr.ndim == 2:
        arr = arr[:, None, :]
    K = arr.shape[0]
    t = np.arange(K) * float(control_period) if times is None else np.asarray(times, dtype=float)
    masks = assign_counts(chs, arr, control_period,
                          _settings_for(assignment, switch_on_time, switch_off_time), times=t)
    st = _settings_for(assignment, switch_on_time, switch_off_time)
    return Schedule(
        times=t, masks=masks, control_period=control_period,
        actuator=describe_actuator(chs, load, switch_on_time, switch_off_time),
        controller=controller, controller_settings=jsonable(dict(controller_settings or {})),
        source=source, predicted_x=None if predicted_x is None else np.asarray(predicted_x),
        predicted_v=None if predicted_v is None else np.asarray(predicted_v),
        notes={**jsonable(notes or {}), "assignment": {"duty_limit": st.duty_limit,
                                               "duty_window": st.duty_window,
                                               "force_tolerance": st.force_tolerance}},
    )


def schedule_from_trajectory(
    traj: Any,
    control_period: float,
    *,
    switch_on_time: float = 0.030,
    switch_off_time: float = 0.015,
    controller: str = "unknown",
    controller_settings: dict[str, Any] | None = None,
    assignment: AssignmentSettings | None = None,
    notes: dict[str, Any] | None = None,
) -> Schedule:
    """A schedule from a closed-loop run (:func:`dma_opt.sim.run_closed_loop`'s trajectory).

    The counts are the commanded counts of every controller call; the predicted states are the
    simulated states at those instants.

    Parameters
    ----------
    traj : Trajectory
        With ``steps`` (one per controller call), ``chains`` and ``load``.
    control_period : float
        The run's control period in s.
    switch_on_time, switch_off_time, controller, controller_settings, assignment, notes
        As in :func:`schedule_from_counts`.

    Returns
    -------
    Schedule
    """
    steps = list(traj.steps)
    if not steps:
        raise ParameterError("traj has no control steps (was it a closed-loop run?)")
    counts = np.array([[np.asarray(c) for c in s.commanded] for s in steps])
    t = np.array([s.t for s in steps])
    x = np.array([s.x for s in steps])
    v = np.array([s.v if s.v is not None else np.nan for s in steps])
    return schedule_from_counts(
        traj.chains, traj.load, counts, control_period, times=t,
        switch_on_time=switch_on_time, switch_off_time=switch_off_time, controller=controller,
        controller_settings=controller_settings, source="closed-loop", predicted_x=x,
        predicted_v=v,
        assignment=assignment, notes=notes)


def schedule_from_plan(
    chains: Chain | Sequence[Chain],
    load: Load,
    result: Any,
    control_period: float,
    *,
    t0: float = 0.0,
    switch_on_time: float = 0.030,
    switch_off_time: float = 0.015,
    controller_settings: dict[str, Any] | None = None,
    assignment: AssignmentSettings | None = None,
    notes: dict[str, Any] | None = None,
) -> Schedule:
    """A schedule from an open-loop MPC plan (an ``MPCResult`` with ``plan`` and ``states``).

    Parameters
    ----------
    chains, load
        The actuator.
    result : MPCResult
        ``result.plan`` (T, C, P) counts, ``result.states`` (T + 1, 2) predicted ``(x, v)``.
    control_period : float
        The plan's step in s.
    t0 : float
        Time of the first step.
    switch_on_time, switch_off_time, controller_settings, assignment, notes
        As in :func:`schedule_from_counts`.

    Returns
    -------
    Schedule
    """
    plan = np.asarray(result.plan)
    if plan.ndim != 3 or plan.shape[0] == 0:
        raise ParameterError(f"result has no plan (status {getattr(result, 'status', '?')!r})")
    states = np.asarray(result.states, dtype=float)
    T = plan.shape[0]
    return schedule_from_counts(
        chains, load, plan, control_period, times=t0 + np.arange(T) * control_period,
        switch_on_time=switch_on_time, switch_off_time=switch_off_time, controller="mpc",
        controller_settings=controller_settings, source="plan", predicted_x=states[:T, 0],
        predicted_v=states[:T, 1], assignment=assignment,
        notes={**(notes or {}), "status": str(getattr(result, "status", "")),
               "objective": _finite_or_none(getattr(result, "objective", None))})


def _finite_or_none(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if np.isfinite(f) else None
