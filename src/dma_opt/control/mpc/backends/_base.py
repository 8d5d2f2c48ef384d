"""What every MIP backend shares: data update, warm start, result assembly, infeasibility diagnosis.

A backend subclasses :class:`MIPSolverBase` and implements :meth:`MIPSolverBase._load` (pass a
:class:`~dma_opt.control.mpc.formulations.SparseMIP` to its solver, once) and
:meth:`MIPSolverBase._run` (set bounds, optionally a start solution, solve, report).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dma_opt import budget
from dma_opt.control.mpc.formulations import FORMULATIONS, Bounds, MIPFormulation
from dma_opt.control.mpc.problem import MPCProblem, MPCResult, MPCSettings, evaluate_plan
from dma_opt.errors import ParameterError
from dma_opt.model.prediction import PredictionModel


@dataclass(frozen=True)
class RawSolve:
    """What a solver reports: status in {optimal, time_limit, infeasible, error}, solution, bound."""

    status: str
    w: np.ndarray | None
    objective: float
    bound: float
    nodes: int
    message: str = ""


_GROUP_TEXT = {
    "pullout": "the no-pull-out constraint",
    "dwell": "the minimum dwell",
    "level": "the level cap",
}


class MIPSolverBase:
    """Common machinery of the MIP backends (see the backend classes for parameters)."""

    backend = "base"
    supports_quadratic = True

    def __init__(
        self,
        model: PredictionModel,
        settings: MPCSettings,
        formulation: str = "hull",
        *,
        threads: int | None = None,
        verbose: bool = False,
    ) -> None:
        if formulation not in FORMULATIONS:
            raise ParameterError(f"formulation must be one of {FORMULATIONS} but is {formulation!r}")
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int)
                                    or threads < 1):
            raise ParameterError(f"threads must be None or an integer >= 1 but is {threads!r}")
        if settings.window != "hard":
            raise ParameterError(
                f"window = {settings.window!r}: the MIP backends solve the hard window only; the "
                "soft window is solved by the 'search' solver")
        self.settings = settings
        self.model = model
        self.formulation = formulation
        self.threads = threads
        self.verbose = bool(verbose)
        self.name = f"{self.backend}-{formulation}"
        self._check_cost(settings)
        self.form = MIPFormulation(model, settings, formulation)
        self._load(self.form)

    # --- to implement ----------------------------------------------------------------------
    def _check_cost(self, settings: MPCSettings) -> None:
        """Raise if the backend cannot solve this cost (HiGHS: no MIQP)."""

    def _load(self, form: MIPFormulation) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _run(self, bounds: Bounds, start: np.ndarray | None, time_limit: float | None,
             mip_gap: float) -> RawSolve:  # pragma: no cover - abstract
        raise NotImplementedError

    # --- the contract ------------------------------------------------------------------------
    def solve(self, problem: MPCProblem, warm_start: np.ndarray | None = None, *,
              deadline: float | None = None) -> MPCResult:
        """Solve one instance: update the data (state, previous, held, reference), re-solve.

        Parameters
        ----------
        problem : MPCProblem
            Same model and settings (up to ``time_limit``/``mip_gap``) as at construction; the
            disturbance, state, previous pattern, dwell and reference are the problem's data.
        warm_start : ndarray, shape (T, n_chains, P), optional
            A complete feasible plan, passed to the solver as a start solution (ignored, with a
            remark in the message, if it is infeasible for this problem).
        deadline : float, optional
            A :func:`time.perf_counter` time by which the solver stops with its best plan: its
            time limit is the earlier of the settings' ``time_limit`` and what is left until
            then.

        Returns
        -------
        MPCResult
            ``optimal`` (within ``mip_gap``), ``time_limit`` (best plan and gap, or no plan),
            ``infeasible`` (message naming the constraint that cannot be met) or ``error``.
        """
        t0 = time.perf_counter()
        self.form.check_problem(problem)
        if self.form.needs_rebuild(problem):
            s = self.settings
            w = s.x_max - s.x_min
            lo, hi = min(problem.x0, s.x_min) - w, max(problem.x0, s.x_max) + w
            self.form = MIPFormulation(self.model, self.settings, self.formulation, (lo, hi))
            self._load(self.form)
        s = problem.settings
        notes: list[str] = []
        theta = self.form.theta(problem)
        bounds = self.form.bounds(theta)
        start = None
        if warm_start is not None:
            start = self.form.start_from_plan(problem, warm_start)
            if start is None:
                notes.append("warm start ignored: the plan is infeasible for this problem")
        # no time limit in the settings: the budget's default, so no solve runs unbounded
        tl = s.time_limit if s.time_limit is not None else budget.current().mip_time_limit
        if deadline is not None:  # the earlier of the two; a solver needs a positive limit
            tl = min(tl, max(float(deadline) - time.perf_counter(), 1e-4))
        raw = self._run(bounds, start, tl, s.mip_gap)
        result = self._result(problem, raw, t0, notes)
        if result.status == "infeasible":
            deadline = t0 + tl
            why = self.diagnose(problem, theta, deadline)
            result = MPCResult(**{**result.__dict__, "message": why,
                                  "solve_time_s": time.perf_counter() - t0})
        return result

    def _empty(self) -> np.ndarray:
        return np.zeros((0, self.form.nc, self.form.P), dtype=np.int64)

    def _result(self, problem: MPCProblem, raw: RawSolve, t0: float, notes: list[str]) -> MPCResult:
        T = self.form.T
        msg = "; ".join(notes + ([raw.message] if raw.message else []))
        if raw.w is None or raw.status in ("infeasible", "error"):
            status = raw.status if raw.status in ("infeasible", "error", "time_limit") else "error"
            if raw.status == "time_limit":
                msg = f"{msg}; no feasible plan found within the time limit".strip("; ")
            return MPCResult(self._empty(), np.zeros((0, 2)), float("inf"), float(raw.bound),
                             float("inf"), status, time.perf_counter() - t0, raw.nodes, msg, self.name)
        plan = self.form.plan_from(raw.w)
        steps = [tuple(plan[t, c] for c in range(self.form.nc)) for t in range(T)]
        ev = evaluate_plan(problem, steps)
        obj = ev.objective
        if not ev.feasible:
            msg = "; ".join([msg, f"plan violates by solver tolerance: {ev.violation}"]).strip("; ")
        if abs(obj - raw.objective) > 1e-5 * max(1.0, abs(obj)):
            msg = "; ".join([msg, (f"solver objective {raw.objective:.9g} differs from the plan's "
                             f"exact cost {obj:.9g}")]).strip("; ")
        bound = min(float(raw.bound), obj)
        gap = max(0.0, (obj - bound) / max(abs(obj), 1e-9))
        status = raw.status if raw.status in ("optimal", "time_limit") else "error"
        return MPCResult(plan, ev.states, float(obj), bound, float(gap), status,  # type: ignore[arg-type]
                         time.perf_counter() - t0, raw.nodes, msg, self.name)

    # --- why infeasible ---------------------------------------------------------------------------
    def diagnose(self, problem: MPCProblem, theta: np.ndarray, deadline: float | None = None) -> str:
        """Name the constraint(s) that make ``problem`` infeasible, by re-solving relaxations.

        Without position bounds, pull-out, dwell and level cap every plan is feasible, so: each of
        pull-out, dwell and level cap is dropped in turn; if none alone restores feasibility, all
        three are dropped, and if that is still infeasible the position bounds alone cannot be met.
        With a ``deadline`` (``time.perf_counter()`` value) the re-solves share what is left of the
        time limit; a relaxation not decided in time counts as not restoring feasibility.
        """

        def left() -> float | None:
            return None if deadline is None else max(1e-3, deadline - time.perf_counter())

        s = problem.settings
        present = [g for g in ("pullout", "dwell", "level")
                   if (g == "pullout" and s.pullout) or (g == "dwell" and s.min_dwell > 1)
                   or (g == "level" and s.max_level is not None)]
        single = []
        undecided = False
        for g in present:
            raw = self._run(self.form.bounds(theta, (g,)), None, left(), 1.0)
            if raw.status in ("optimal", "time_limit") and raw.w is not None:
                single.append(g)
            undecided |= raw.status in ("time_limit", "error") and raw.w is None
        x1 = self._x1_range(problem)
        where = (f"from x0 = {problem.x0:.6g} m, v0 = {problem.v0:.6g} m/s the next position "
                 f"x_1 lies in [{x1[0]:.6g}, {x1[1]:.6g}] m for every pattern")
        if single:
            names = " or ".join(_GROUP_TEXT[g] for g in single)
            return (f"infeasible: the position bounds [{s.x_min}, {s.x_max}] m cannot be met together "
                    f"with {names}; dropping {names} makes it feasible ({where})")
        if present:
            raw = self._run(self.form.bounds(theta, tuple(present)), None, left(), 1.0)
            undecided |= raw.status in ("time_limit", "error") and raw.w is None
            if raw.status in ("optimal", "time_limit") and raw.w is not None:
                names = " and ".join(_GROUP_TEXT[g] for g in present)
                return (f"infeasible: the position bounds [{s.x_min}, {s.x_max}] m cannot be met "
                        f"together with {names} (no single one of them alone explains it; {where})")
        tail = ("; diagnosis incomplete: a relaxation was not decided within the time limit"
                if undecided else "")
        return (f"infeasible: the position bounds [{s.x_min}, {s.x_max}] m cannot be met over the "
                f"horizon by any plan ({where}){tail}")

    def _x1_range(self, problem: MPCProblem) -> tuple[float, float]:
        """Reachable ``x_1`` over the candidate patterns (all-off vs all-on per chain: bounds)."""
        m = problem.model
        pats = problem.pattern_sets()
        xs = []
        for c0 in (0, -1):
            for c1 in (0, -1):
                ps = tuple(pats[c][c0 if c == 0 else c1] for c in range(len(pats)))
                xs.append(m.step(problem.x0, problem.v0, ps, problem.disturbance)[0])
        return float(min(xs)), float(max(xs))
