r"""The canonical hybrid MPC problem (``docs/mpc.md``) and its reference evaluation.

State ``(x_t, v_t)``, one pattern per chain and step, horizon ``T``, step ``dt``; prediction by
:class:`dma_opt.model.prediction.PredictionModel` (semi-implicit Euler, force at the start of the
step).  Cost (``l1``; ``quadratic`` squares the two state terms):

.. math::
    J = \sum_{t=1}^{T} \big(q_x |x_t - x^{ref}_t| + q_v |v_t|\big)
      + \sum_{t=0}^{T-1} \big(r_{level} \textstyle\sum_i p_{t,i}
      + r_{toggle} \textstyle\sum_i |p_{t,i} - p_{t-1,i}|\big)

``p_{-1}`` is the pattern applied now; for identical units counts are compared sorted (the least
number of toggles over orderings).  Constraints: ``x_min <= x_t <= x_max`` for t = 1..T; no pull-out,
``max(x_t, x_{t+1}) <= ult(p_t)`` for t = 0..T-1 (antagonistic chain B: ``D - min(x_t, x_{t+1}) <=
ult(q_t)``); counts within the healthy motor units; optionally ``level(p_t) <= max_level`` and a
minimum dwell: a pattern, once applied, stays for at least ``min_dwell`` steps before it changes
(``held`` says how many steps ``p_{-1}`` has been applied already).

Soft window (``MPCSettings.window = "soft"``): the position bounds become an exact penalty, ordered
lexicographically before the cost.  The *window violation* of a plan is

.. math::
    V = \sum_{t=1}^{T} \max\big(0,\ (x_{min} - \epsilon) - x_t,\ x_t - (x_{max} + \epsilon)\big),
    \qquad \epsilon = 10^{-12}\ \mathrm{m}

(metres summed over the steps; ``epsilon`` is the feasibility tolerance of the hard bounds, so
``V = 0`` exactly when the plan keeps the hard window), and the soft problem minimises ``(V, J)``
lexicographically: the least violation first, then the least cost among the plans that reach it.
Where the hard problem is feasible its optimum has ``V = 0`` and is the soft optimum; where it is
not, the soft optimum is the least-violating plan.  Pull-out, the dwell, the level cap and failed
motor units stay hard.

Every formulation and solver in :mod:`dma_opt.control.mpc` solves exactly this problem, and
:func:`evaluate_plan` is the reference every one of them is checked against.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from dma_opt.errors import DmaOptError, InfeasibleError, ParameterError, PatternError
from dma_opt.model.pattern_sets import chain_patterns
from dma_opt.model.prediction import PredictionModel

HELD_LONG = 10**9
"""``held`` meaning "the previous pattern has been applied long enough for any dwell": the
default of :class:`MPCProblem` and what a controller reports before its first change."""

MAX_HORIZON = 100_000
"""Longest horizon (and dwell) accepted, in steps."""
MAX_WEIGHT = 1e9
"""Largest cost weight accepted."""
MAX_TIME_LIMIT = 1e6
"""Longest solve time limit accepted (s)."""

Status = Literal["optimal", "window_violated", "time_limit", "node_limit", "infeasible", "error"]

WINDOW_TOL = 1e-12
"""Feasibility tolerance of the position bounds, in m (also the dead zone of the violation)."""
WINDOWS = ("hard", "soft")
"""Values of :attr:`MPCSettings.window`."""


def window_violation(positions: np.ndarray | Sequence[float], x_min: float, x_max: float) -> float:
    r"""Window violation ``V = sum_t max(0, (x_min - eps) - x_t, x_t - (x_max + eps))`` in m.

    ``eps`` is :data:`WINDOW_TOL`; the sum runs over the given positions in order (pass
    ``x_1..x_T``, not ``x_0``), with the same floating-point operations as the search kernel, so
    both give the same number for the same states.

    Parameters
    ----------
    positions : array_like
        Predicted positions ``x_1 .. x_T`` in m.
    x_min, x_max : float
        The position window in m.
    """
    lo = float(x_min) - WINDOW_TOL
    hi = float(x_max) + WINDOW_TOL
    total = 0.0
    for xt in np.asarray(positions, dtype=float):
        total += max(0.0, max(lo - float(xt), float(xt) - hi))
    return total


@dataclass(frozen=True)
class MPCSettings:
    """Settings of the canonical MPC problem.

    Attributes
    ----------
    horizon : int
        Number of steps ``T`` (>= 1).
    q_x, q_v : float
        Weights on position error and velocity (>= 0).
    r_level, r_toggle : float
        Weights on active motor units and on solenoid toggles (>= 0).
    cost : {"l1", "quadratic"}
        Absolute values (MILP) or squares (MIQP) on the state terms.
    reference : float
        Position reference ``x_ref`` in m, within ``[x_min, x_max]`` (a per-step reference may
        be given to the problem).
    x_min, x_max : float
        Position bounds for t = 1..T, in m.
    pullout : bool
        Enforce the no-pull-out constraint.
    min_dwell : int
        Least number of steps a pattern is held before it changes (1: no constraint).
    max_level : int or None
        Largest activation level allowed per chain.
    time_limit : float or None
        Wall-clock limit per solve in s (None: none).
    mip_gap : float
        Relative optimality gap at which a solve stops and counts as optimal.
    window : {"hard", "soft"}
        ``"hard"``: ``x_min <= x_t <= x_max`` is a constraint (a state the window cannot hold
        is ``infeasible``).  ``"soft"``: the window is an exact penalty ordered before the cost
        (module docstring): the least-violating plan, then the cheapest; the same optimum as
        ``"hard"`` wherever that is feasible.  Only the search solver supports ``"soft"``.
    """

    horizon: int = 10
    q_x: float = 100.0
    q_v: float = 1.0
    r_level: float = 0.01
    r_toggle: float = 0.01
    cost: Literal["l1", "quadratic"] = "l1"
    reference: float = 0.090
    x_min: float = 0.076
    x_max: float = 0.100
    pullout: bool = True
    min_dwell: int = 1
    max_level: int | None = None
    time_limit: float | None = None
    mip_gap: float = 1e-4
    window: Literal["hard", "soft"] = "hard"

    def __post_init__(self) -> None:
        if self.window not in WINDOWS:
            raise ParameterError(f"window must be 'hard' or 'soft' but is {self.window!r}")
        if not isinstance(self.pullout, (bool, np.bool_)):
            raise ParameterError(f"pullout must be True or False but is {self.pullout!r}")
        for name in ("q_x", "q_v", "r_level", "r_toggle", "reference", "x_min", "x_max",
                     "mip_gap", "time_limit"):
            v = getattr(self, name)
            if v is None and name == "time_limit":
                continue
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer,
                                                                      np.floating)):
                raise ParameterError(f"{name} must be a number but is {v!r}")
        for name in ("min_dwell", "max_level"):
            v = getattr(self, name)
            if v is None and name == "max_level":
                continue
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
                raise ParameterError(f"{name} must be an integer but is {v!r}")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)):
            raise ParameterError(f"horizon must be an integer >= 1 but is {self.horizon!r}")
        if self.horizon > MAX_HORIZON:
            raise ParameterError(f"horizon = {self.horizon} is beyond {MAX_HORIZON} steps "
                                 "(no MPC looks that far ahead)")
        if self.min_dwell > MAX_HORIZON:
            raise ParameterError(f"min_dwell = {self.min_dwell} is beyond {MAX_HORIZON} steps")
        if self.time_limit is not None and not (np.isfinite(self.time_limit)
                                                and self.time_limit <= MAX_TIME_LIMIT):
            raise ParameterError(f"time_limit must be at most {MAX_TIME_LIMIT:g} s or None but "
                                 f"is {self.time_limit!r}")
        for name in ("q_x", "q_v", "r_level", "r_toggle"):
            if abs(getattr(self, name)) > MAX_WEIGHT:
                raise ParameterError(
                    f"{name} = {getattr(self, name)!r} is beyond {MAX_WEIGHT:g}: the cost would "
                    "lose every digit of its other terms (scale the weights down together)")
        if not 0 <= self.mip_gap <= 1:
            raise ParameterError(f"mip_gap must be a relative gap in [0, 1] but is "
                                 f"{self.mip_gap!r}")
        if self.horizon < 1:
            raise ParameterError(f"horizon must be >= 1 but is {self.horizon}")
        for name in ("q_x", "q_v", "r_level", "r_toggle"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ParameterError(f"{name} must be a finite number >= 0 but is {v!r}")
        if self.cost not in ("l1", "quadratic"):
            raise ParameterError(f"cost must be 'l1' or 'quadratic' but is {self.cost!r}")
        for name in ("reference", "x_min", "x_max"):
            if not np.isfinite(getattr(self, name)):
                raise ParameterError(f"{name} must be finite but is {getattr(self, name)!r}")
        if self.x_min >= self.x_max:
            raise ParameterError(
                f"x_min = {self.x_min} must be below x_max = {self.x_max} (contradictory bounds)"
            )
        if not (self.x_min <= self.reference <= self.x_max):
            raise ParameterError(
                f"reference = {self.reference!r} m must lie within the position bounds "
                f"[x_min, x_max] = [{self.x_min}, {self.x_max}] (an unreachable reference)"
            )
        if isinstance(self.min_dwell, bool) or int(self.min_dwell) != self.min_dwell or self.min_dwell < 1:
            raise ParameterError(f"min_dwell must be an integer >= 1 but is {self.min_dwell!r}")
        if self.max_level is not None and self.max_level < 0:
            raise ParameterError(f"max_level must be >= 0 or None but is {self.max_level!r}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ParameterError(f"time_limit must be > 0 or None but is {self.time_limit!r}")
        if not self.mip_gap >= 0:
            raise ParameterError(f"mip_gap must be >= 0 but is {self.mip_gap!r}")


@dataclass(frozen=True)
class MPCProblem:
    """One instance of the canonical problem: model, settings and the current situation.

    Attributes
    ----------
    model : PredictionModel
        Chains, load and step.
    settings : MPCSettings
        Weights, bounds and constraints.
    x0, v0 : float
        Current state.
    previous : tuple of ndarray
        Pattern applied now, one per chain (``p_{-1}``).
    held : int
        Steps for which ``previous`` has already been applied (for the dwell constraint).
    reference : ndarray, shape (T,)
        Position reference for t = 1..T (defaults to ``settings.reference``).
    disturbance : float
        Constant disturbance force ``d`` in N assumed over the horizon (data of this instance:
        one solver serves every disturbance).
    """

    model: PredictionModel
    settings: MPCSettings
    x0: float
    v0: float
    previous: tuple[np.ndarray, ...]
    held: int = HELD_LONG
    reference: np.ndarray = field(default=None)  # type: ignore[assignment]
    disturbance: float = 0.0

    def __post_init__(self) -> None:
        for name in ("x0", "v0"):
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer,
                                                                      np.floating)):
                raise ParameterError(f"{name} must be a number but is {v!r}")
        if not (np.isfinite(self.x0) and np.isfinite(self.v0)):
            raise ParameterError(f"state (x0, v0) must be finite but is ({self.x0}, {self.v0})")
        if not np.isfinite(self.disturbance):
            raise ParameterError(f"disturbance must be finite but is {self.disturbance!r}")
        object.__setattr__(self, "disturbance", float(self.disturbance))
        chains = self.model.chains
        prev = self.previous
        if len(chains) == 1 and not isinstance(prev, tuple):
            prev = (np.asarray(prev),)
        if len(prev) != len(chains):
            raise PatternError(
                f"previous must give one pattern per chain ({len(chains)}) but gives {len(prev)}"
            )
        prev_c = []
        for i, (c, p) in enumerate(zip(chains, prev, strict=True)):
            try:
                prev_c.append(np.asarray(c.counts(p), dtype=np.int64))
            except DmaOptError as exc:
                where = "previous" if len(chains) == 1 else f"previous[{i}] (chain {'AB'[i]})"
                raise PatternError(f"{where}: {exc}") from None
        prev_c = tuple(prev_c)
        object.__setattr__(self, "previous", prev_c)
        T = self.settings.horizon
        ref = self.reference
        if ref is None:
            ref = np.full(T, self.settings.reference)
        ref = np.asarray(ref, dtype=float)
        if ref.ndim == 0:
            ref = np.full(T, float(ref))
        if ref.shape != (T,) or not np.all(np.isfinite(ref)):
            raise ParameterError(f"reference must be finite with shape ({T},) but has {ref.shape}")
        object.__setattr__(self, "reference", ref)
        if isinstance(self.held, (bool, np.bool_)) or not isinstance(self.held, (int, np.integer)):
            raise ParameterError(f"held must be an integer number of steps but is {self.held!r}")
        if self.held < 0:
            raise ParameterError(f"held must be >= 0 but is {self.held}")

    @property
    def horizon(self) -> int:
        """Horizon ``T``."""
        return self.settings.horizon

    def pattern_sets(self) -> list[np.ndarray]:
        """The candidate patterns of each chain (canonical rows, level cap applied)."""
        return [chain_patterns(c, self.settings.max_level) for c in self.model.chains]


@dataclass(frozen=True)
class PlanEvaluation:
    """The cost and feasibility of one plan, by direct simulation of the prediction model.

    Attributes
    ----------
    objective : float
        The cost ``J`` (module docstring).
    states : ndarray, shape (T+1, 2)
        Predicted ``(x, v)`` from ``x_0``.
    feasible : bool
        Every hard constraint holds (with a soft window the position bounds are not one).
    violation : str
        ``""`` when feasible, else the first hard constraint violated.
    window_violation : float
        ``V`` of the module docstring (m, summed over t = 1..T), whatever the window setting;
        with a soft window plans are ordered by ``(window_violation, objective)``.
    """

    objective: float
    states: np.ndarray  # (T+1, 2)
    feasible: bool
    violation: str  # "" when feasible, else the first constraint violated
    window_violation: float = 0.0


def _toggles(chain_identical: bool, a: np.ndarray, b: np.ndarray) -> int:
    if chain_identical:
        a, b = np.sort(a), np.sort(b)
    return int(np.abs(a - b).sum())


def evaluate_plan(problem: MPCProblem, plan: Sequence[np.ndarray | Sequence[np.ndarray]]) -> PlanEvaluation:
    """Simulate ``plan`` (T patterns, or T tuples of one pattern per chain) and price it exactly.

    This is the reference definition of the objective and the constraints.
    """
    s = problem.settings
    T = s.horizon
    chains = problem.model.chains
    nc = len(chains)
    if len(plan) != T:
        raise ParameterError(f"plan must have {T} steps (the horizon) but has {len(plan)}")
    steps: list[tuple[np.ndarray, ...]] = []
    for t, p in enumerate(plan):
        pt = (p,) if nc == 1 and not (isinstance(p, tuple)) else tuple(p)  # type: ignore[arg-type]
        if len(pt) != nc:
            raise PatternError(f"plan[{t}] must give {nc} pattern(s) but gives {len(pt)}")
        steps.append(tuple(np.asarray(c.counts(q), dtype=np.int64) for c, q in zip(chains, pt, strict=True)))
    states = problem.model.rollout(problem.x0, problem.v0, steps, problem.disturbance)
    J = 0.0
    for t in range(1, T + 1):
        ex = states[t, 0] - problem.reference[t - 1]
        vv = states[t, 1]
        if s.cost == "l1":
            J += s.q_x * abs(ex) + s.q_v * abs(vv)
        else:
            J += s.q_x * ex * ex + s.q_v * vv * vv
    prev = problem.previous
    for t in range(T):
        for c, chain in enumerate(chains):
            J += s.r_level * int(steps[t][c].sum())
            J += s.r_toggle * _toggles(chain.identical, steps[t][c], (prev if t == 0 else steps[t - 1])[c])
    violation = ""
    x = states[:, 0]
    for t in range(1, T + 1):
        if s.window == "soft":
            break  # a penalty, not a constraint: priced by window_violation below
        if x[t] < s.x_min - WINDOW_TOL or x[t] > s.x_max + WINDOW_TOL:
            violation = f"position bound at step {t}: x = {x[t]:.6g} outside [{s.x_min}, {s.x_max}]"
            break
    if not violation and s.pullout:
        form = problem.model.form
        for t in range(T):
            for c, chain in enumerate(chains):
                ult = float(chain.ultimate_length(steps[t][c]))
                lens = [form.chain_length(c, x[t]), form.chain_length(c, x[t + 1])]
                if max(lens) > ult + 1e-12:
                    violation = f"pull-out of chain {c} at step {t}: length {max(lens):.6g} > ultimate {ult:.6g}"
                    break
            if violation:
                break
    if not violation and s.max_level is not None:
        for t in range(T):
            for c in range(nc):
                if int(steps[t][c].sum()) > s.max_level:
                    violation = f"level cap at step {t}: {int(steps[t][c].sum())} > {s.max_level}"
    if not violation and s.min_dwell > 1:
        # run length of the pattern in force before each step
        seq = [prev] + steps
        run = problem.held
        for t in range(T):
            same = all(_toggles(ch.identical, seq[t + 1][c], seq[t][c]) == 0 for c, ch in enumerate(chains))
            if same:
                run += 1
            else:
                if run < s.min_dwell:
                    violation = f"dwell at step {t}: pattern changed after {run} < {s.min_dwell} steps"
                    break
                run = 1
    return PlanEvaluation(float(J), states, violation == "", violation,
                          window_violation(x[1:], s.x_min, s.x_max))


@dataclass(frozen=True)
class MPCResult:
    """What every MPC solve returns (never None).

    Attributes
    ----------
    plan : ndarray, shape (T, n_chains, P)
        The patterns (counts) per step and chain.
    states : ndarray, shape (T+1, 2)
        Predicted ``(x, v)``.
    objective : float
        Cost of the plan (``inf`` if none found).
    bound : float
        Best proven lower bound on the optimum.
    gap : float
        ``(objective - bound) / max(|objective|, 1e-9)``.
    status : {"optimal", "window_violated", "time_limit", "node_limit", "infeasible", "error"}
        Outcome: ``optimal`` (gap <= ``mip_gap``); ``window_violated`` (soft window only: no
        plan keeps the position window, proven, and ``plan`` is the least-violating one, the
        cheapest among those to ``mip_gap``; ``window_violation`` says by how much);
        ``time_limit`` / ``node_limit`` (the solve was
        stopped by the wall-clock or node limit: the best plan found and its gap, or an empty
        plan with ``objective = inf`` if none was found); ``infeasible`` (proven, ``message``
        names the constraints); ``error`` (the solver failed).
    solve_time_s : float
        Wall-clock time of the solve.
    nodes : int
        Search or branch-and-bound nodes explored.
    message : str
        Why infeasible (the constraint that cannot be met), or solver remarks.
    solver : str
        Which formulation/backend produced it.
    window_violation : float
        The plan's window violation ``V`` in m (module docstring; 0 when it keeps the window,
        and for an empty plan).  Only a soft window returns plans with ``V > 0``.
    """

    plan: np.ndarray
    states: np.ndarray
    objective: float
    bound: float
    gap: float
    status: Status
    solve_time_s: float
    nodes: int = 0
    message: str = ""
    solver: str = ""
    window_violation: float = 0.0

    @property
    def reason(self) -> str:
        """``"<status>: <why>"`` in one line (the message's first line).  The solvers' messages
        may already begin with their status (``"infeasible: no plan keeps ..."``); it is not
        repeated."""
        lines = (self.message or "").strip().splitlines()
        why = lines[0].strip() if lines else ""
        if why.lower().startswith(f"{self.status.lower()}:"):
            why = why[len(self.status) + 1:].strip()
        return f"{self.status}: {why}" if why else str(self.status)

    @property
    def first(self) -> tuple[np.ndarray, ...]:
        """The patterns to apply now (one per chain)."""
        if self.plan.size == 0:
            raise InfeasibleError(f"no plan to apply: {self.reason}")
        return tuple(self.plan[0])

    def to_dict(self) -> dict:
        """JSON-ready summary (the keys of ``dma-opt mpc step --json``)."""
        return {
            "patterns": self.plan.tolist(),
            "states": self.states.tolist(),
            "objective": self.objective,
            "bound": self.bound,
            "gap": self.gap,
            "status": self.status,
            "solve_time_s": self.solve_time_s,
            "nodes": self.nodes,
            "message": self.message,
            "solver": self.solver,
            "window_violation": self.window_violation,
        }

    def plot(self, problem: MPCProblem, *, title: str = "") -> Any:
        """The predicted horizon against the bounds, the reference and the pull-out limit.

        Parameters
        ----------
        problem : MPCProblem
            The problem this result solves (its settings, reference and previous pattern).
        title : str
            Figure title (default: status and objective).

        Returns
        -------
        matplotlib.figure.Figure
            :func:`dma_opt.plots.horizon_figure`.
        """
        from dma_opt.plots import horizon_figure

        return horizon_figure(self, problem, title=title)
