"""Typed per-step records of the controllers, and a list of them that becomes a table.

Every controller keeps one frozen record per control step in ``controller.records`` (a
:class:`StepRecords`) and the latest in ``controller.last_info``; the closed-loop harness stores
that record in each :class:`~dma_opt.sim.trajectory.ControlStep`.  Records are immutable, so
nothing is copied per step.  ``records.to_frame()`` gives one row per step (patterns as
text, ``"3,3+1,1"``), ``record.to_dict()`` a JSON-ready mapping.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

__all__ = ["BaselineStepRecord", "LinearMPCStepRecord", "MPCStepRecord", "StepRecords", "pattern_tuple", "solve_stats"]


def pattern_tuple(patterns: tuple[np.ndarray, ...] | list) -> tuple[tuple[int, ...], ...]:
    """One pattern per chain as nested tuples of int (hashable, immutable, JSON-ready).

    Parameters
    ----------
    patterns : sequence of array_like
        Counts per unit, one array per chain.
    """
    return tuple(tuple(int(v) for v in np.asarray(p).ravel()) for p in patterns)


class _Record:
    """``to_dict`` and ``to_frame`` for the record dataclasses."""

    def to_dict(self) -> dict[str, Any]:
        """The fields as a mapping; ``pattern`` as nested lists (one list per chain)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}  # type: ignore[arg-type]
        out["pattern"] = [list(p) for p in out["pattern"]]
        return out

    def to_frame(self) -> Any:
        """A one-row pandas DataFrame (see :meth:`StepRecords.to_frame`)."""
        return StepRecords([self]).to_frame()


@dataclass(frozen=True)
class MPCStepRecord(_Record):
    """What :class:`~dma_opt.control.mpc.HybridMPC` did at one control instant.

    Attributes
    ----------
    t : float
        Control instant in s.
    x_hat, v_hat, d_hat : float
        Estimated position (m), velocity (m/s) and disturbance (N).
    x_pred, v_pred : float
        The state the problem was solved from (after delay compensation).
    reference : float
        Reference for the first predicted step, in m.
    status : str
        The solve's status (``optimal``, ``window_violated``, ``time_limit``, ``node_limit``,
        ``infeasible``, ``error``).
    objective, bound, gap : float
        The solve's objective, proven lower bound and relative gap (``inf`` without a plan).
    nodes : int
        Search or branch-and-bound nodes.
    solve_time_s : float
        Wall-clock time of the solve.
    solver : str
        Which solver produced it.
    message : str
        The solver's remark (why infeasible, why stopped).
    fallback : str
        ``""``, or which fallback was commanded and why.
    held : int
        Steps the commanded pattern has been held (capped at ``HELD_LONG``).
    pattern : tuple of tuple of int
        The commanded pattern, one per chain.
    rearmed : int
        Units commanded off at this step, against the plan, to re-fire motor units the plant
        dropped (commanded but not effective after the switch-on time; see
        :class:`~dma_opt.control.mpc.HybridMPC`).
    """

    t: float
    x_hat: float
    v_hat: float
    d_hat: float
    x_pred: float
    v_pred: float
    reference: float
    status: str
    objective: float
    bound: float
    gap: float
    nodes: int
    solve_time_s: float
    solver: str
    message: str
    fallback: str
    held: int
    pattern: tuple[tuple[int, ...], ...]
    rearmed: int = 0


@dataclass(frozen=True)
class BaselineStepRecord(_Record):
    """What :class:`~dma_opt.control.baseline.BaselineController` did at one control instant.

    Attributes
    ----------
    t : float
        Control instant in s.
    x_hat, v_hat, d_hat : float
        Observer estimate of position (m), velocity (m/s) and disturbance (N; 0 if not estimated).
    motor_position : float
        The SEA feedback's motor position ``y`` in m.
    command : float
        Net actuator force on the mass asked for, ``G = K (y - x)``, in N.
    force : float
        Net actuator force the chosen pattern(s) give at the measured position, in N.
    error : float
        ``force - command`` in N.
    saturated : {"", "high", "low"}
        ``"high"``: no allowed pattern gives a larger net force (``"low"``: a smaller one).
    n_allowed : int
        Patterns (or pairs) allowed by the pull-out test.
    pattern : tuple of tuple of int
        The commanded pattern, one per chain.
    """

    t: float
    x_hat: float
    v_hat: float
    d_hat: float
    motor_position: float
    command: float
    force: float
    error: float
    saturated: str
    n_allowed: int
    pattern: tuple[tuple[int, ...], ...]


@dataclass(frozen=True)
class LinearMPCStepRecord(_Record):
    """What :class:`~dma_opt.control.linear_mpc.LinearMPC` did at one control instant.

    Attributes
    ----------
    t : float
        Control instant in s.
    x_hat, v_hat, d_hat : float
        Measured position (m), estimated velocity (m/s) and disturbance (N).
    x_pred, v_pred : float
        The state the QP was solved from (after delay compensation).
    reference : float
        Reference for the first predicted step, in m.
    force : float
        The QP's first net force ``u_0`` in N (before quantization).
    force_lo, force_hi : float
        The first step's input bounds in N (net forces of the patterns that do not pull out).
    status : str
        OSQP's status (``solved``, ``solved inaccurate``, ``maximum iterations reached``, ...).
    iterations : int
        OSQP iterations.
    solve_time_s : float
        Wall-clock time of the QP solve.
    violation : float
        Largest constraint violation of the returned solution.
    pattern : tuple of tuple of int
        The commanded pattern, one per chain.
    """

    t: float
    x_hat: float
    v_hat: float
    d_hat: float
    x_pred: float
    v_pred: float
    reference: float
    force: float
    force_lo: float
    force_hi: float
    status: str
    iterations: int
    solve_time_s: float
    violation: float
    pattern: tuple[tuple[int, ...], ...]


class StepRecords(list):
    """The records of one run (a list), with :meth:`to_frame` and :meth:`column`."""

    def column(self, name: str) -> np.ndarray:
        """One field over every record as an array (``pattern``: shape (n, n_chains, P)).

        Parameters
        ----------
        name : str
            A field of the records (e.g. ``"solve_time_s"``).
        """
        return np.array([getattr(r, name) for r in self])

    def to_frame(self) -> Any:
        """A pandas DataFrame, one row per step; ``pattern`` in the one text form of patterns
        (``"4,0,1,3"``, chains joined by ``+``: :func:`dma_opt.io.format_pattern`)."""
        import pandas as pd

        from dma_opt.io import format_pattern

        rows = []
        for r in self:
            d = r.to_dict()
            d["pattern"] = format_pattern(r.pattern)
            rows.append(d)
        return pd.DataFrame(rows)


def solve_stats(records: Sequence[MPCStepRecord]) -> dict[str, Any]:
    """Median, p95 and max of the per-step solve times (ms), median nodes, the largest finite
    gap, the count of each status and of fallbacks, over MPC step records.

    Parameters
    ----------
    records : sequence of MPCStepRecord
        The records of a run (``HybridMPC.records``).
    """
    st = np.array([r.solve_time_s for r in records]) * 1e3
    gaps = np.array([r.gap for r in records if math.isfinite(r.gap)])
    statuses: dict[str, int] = {}
    for r in records:
        statuses[r.status] = statuses.get(r.status, 0) + 1
    return {
        "steps": len(records),
        "solve_ms_median": float(np.median(st)) if st.size else math.nan,
        "solve_ms_p95": float(np.percentile(st, 95)) if st.size else math.nan,
        "solve_ms_max": float(st.max()) if st.size else math.nan,
        "nodes_median": float(np.median([r.nodes for r in records])) if records else math.nan,
        "gap_max": float(gaps.max()) if gaps.size else math.nan,
        "statuses": statuses,
        "fallbacks": sum(1 for r in records if r.fallback),
    }
