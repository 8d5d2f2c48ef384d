"""cvxpy with a mixed-integer solver it has: HIGHS for the MILP (``l1``), SCIP for the MIQP.

The program is written once as a DPP-compliant cvxpy problem whose bounds are cvxpy
``Parameter`` s (row and column bounds with a finite side); each solve only sets the parameter
values, so cvxpy re-uses its canonicalisation.  Warm start: cvxpy gives HIGHS the previous solve's
solution (``warm_start=True``) but has no way to pass a user's start solution to a MIP solver, so
the shifted plan is not used here (the result's message says so).  cvxpy does not report the MIP
dual bound; the result's bound is the solver's (HiGHS ``mip_dual_bound``) when cvxpy exposes it,
else the value implied by the gap tolerance of an ``optimal`` status.
"""

from __future__ import annotations

import warnings

import numpy as np

from dma_opt.control.mpc.backends._base import MIPSolverBase, RawSolve
from dma_opt.control.mpc.formulations import Bounds, MIPFormulation
from dma_opt.control.mpc.problem import MPCSettings
from dma_opt.errors import MissingExtraError, ParameterError

_BIG = 1e6  # a relaxed (dropped) bound: far beyond any length, speed or force of the model

_MILP = ("HIGHS", "SCIP", "GUROBI", "CPLEX", "MOSEK", "GLPK_MI", "CBC", "XPRESS", "COPT")
_MIQP = ("SCIP", "GUROBI", "CPLEX", "MOSEK", "XPRESS", "COPT")


class CvxpySolver(MIPSolverBase):
    """The canonical MPC problem as a cvxpy problem with integer variables.

    Parameters
    ----------
    model : PredictionModel
        Prediction model (chains, load, step).
    settings : MPCSettings
        Problem settings.
    formulation : {"hull", "bigm", "log"}
        MIP formulation (:mod:`dma_opt.control.mpc.formulations`).
    solver : str, optional
        cvxpy solver name; default the first installed of HIGHS, SCIP, ... for ``l1`` and of
        SCIP, GUROBI, ... for ``quadratic``.
    threads : int, optional
        Threads (passed to HiGHS; default its own choice).
    verbose : bool
        Print the solver log.
    """

    backend = "cvxpy"

    def __init__(self, model, settings, formulation="hull", *, solver: str | None = None,
                 threads: int | None = None, verbose: bool = False) -> None:
        self._solver_req = solver
        super().__init__(model, settings, formulation, threads=threads, verbose=verbose)

    def _check_cost(self, settings: MPCSettings) -> None:
        import cvxpy as cp  # a core dependency
        have = cp.installed_solvers()
        want = _MILP if settings.cost == "l1" else _MIQP
        if self._solver_req is not None:
            if self._solver_req not in have:
                raise ParameterError(f"solver = {self._solver_req!r} is not installed for cvxpy; "
                                     f"installed: {have}")
            if self._solver_req not in want:
                raise ParameterError(f"solver = {self._solver_req!r} cannot solve the "
                                     f"{'MILP' if settings.cost == 'l1' else 'MIQP'} of cost "
                                     f"{settings.cost!r}; use one of {want}")
            self.solver = self._solver_req
            return
        for name in want:
            if name in have:
                self.solver = name
                return
        if settings.cost == "quadratic":
            raise MissingExtraError("pyscipopt", "miqp", "cvxpy with the quadratic cost (an MIQP)")
        raise MissingExtraError("highspy", "mpc", "cvxpy with the l1 cost (a MILP)")

    def _load(self, form: MIPFormulation) -> None:
        import cvxpy as cp  # a core dependency
        mip = form.mip
        ints = np.flatnonzero(mip.integer)
        conts = np.flatnonzero(~mip.integer)
        xi = cp.Variable(len(ints), integer=True) if len(ints) else None
        xc = cp.Variable(len(conts))
        A = mip.A.tocsc()

        def expr(M):
            e = M[:, conts] @ xc
            return e + M[:, ints] @ xi if xi is not None else e

        # which sides can ever be finite: finite at build time or driven by theta
        drive_rl = np.asarray(abs(mip.G_row_lb).sum(axis=1)).ravel() > 0
        drive_ru = np.asarray(abs(mip.G_row_ub).sum(axis=1)).ravel() > 0
        self._rl = np.flatnonzero(np.isfinite(mip.row_lb0) | drive_rl)
        self._ru = np.flatnonzero(np.isfinite(mip.row_ub0) | drive_ru)
        self._cl = np.flatnonzero(np.isfinite(mip.col_lb0))
        self._cu = np.flatnonzero(np.isfinite(mip.col_ub0))
        self._p = {k: cp.Parameter(len(ix)) for k, ix in
                   (("rl", self._rl), ("ru", self._ru), ("cl", self._cl), ("cu", self._cu))}
        A = mip.A.tocsr()
        cons = []
        if len(self._rl):
            cons.append(expr(A[self._rl]) >= self._p["rl"])
        if len(self._ru):
            cons.append(expr(A[self._ru]) <= self._p["ru"])
        pos = np.empty(mip.n_cols, dtype=int)
        pos[conts] = np.arange(len(conts))
        pos[ints] = np.arange(len(ints))

        def col(ix):
            isint = mip.integer[ix]
            parts = []
            if (~isint).any():
                parts.append((np.flatnonzero(~isint), xc[pos[ix[~isint]]]))
            if isint.any():
                parts.append((np.flatnonzero(isint), xi[pos[ix[isint]]]))
            return parts

        for key, ix, sense in (("cl", self._cl, ">="), ("cu", self._cu, "<=")):
            for sel, e in col(ix):
                p = self._p[key][sel]
                cons.append(e >= p if sense == ">=" else e <= p)
        obj = mip.c[conts] @ xc + (mip.c[ints] @ xi if xi is not None else 0)
        qi = np.flatnonzero(mip.q)
        if len(qi):
            if mip.integer[qi].any():
                raise ParameterError("quadratic terms on integer variables are not supported")
            obj = obj + cp.sum(cp.multiply(mip.q[qi], cp.square(xc[pos[qi]])))
        self._prob = cp.Problem(cp.Minimize(obj), cons)
        self._xi, self._xc, self._ints, self._conts = xi, xc, ints, conts
        self._cp = cp

    def _run(self, bounds: Bounds, start: np.ndarray | None, time_limit: float | None,
             mip_gap: float) -> RawSolve:
        cp = self._cp

        def clip(a: np.ndarray) -> np.ndarray:
            return np.clip(np.nan_to_num(a, posinf=_BIG, neginf=-_BIG), -_BIG, _BIG)

        self._p["rl"].value = clip(bounds.row_lb[self._rl])
        self._p["ru"].value = clip(bounds.row_ub[self._ru])
        self._p["cl"].value = clip(bounds.col_lb[self._cl])
        self._p["cu"].value = clip(bounds.col_ub[self._cu])
        opts: dict = {}
        if self.solver == "HIGHS":
            opts = {"mip_rel_gap": float(mip_gap), "mip_abs_gap": 1e-10,
                    "primal_feasibility_tolerance": 1e-9, "mip_feasibility_tolerance": 1e-9}
            if self.threads is not None:
                opts["threads"] = self.threads
            if time_limit is not None:
                opts["time_limit"] = float(time_limit)
        elif self.solver == "SCIP":
            sp = {"limits/gap": float(mip_gap), "limits/absgap": 1e-10, "numerics/feastol": 1e-9,
                  # as the SCIP backend: no root cut loop on these flat problems (measured faster)
                  "separating/maxroundsroot": 0, "separating/maxrounds": 0}
            if time_limit is not None:
                sp["limits/time"] = float(time_limit)
            opts = {"scip_params": sp}
        try:
            with warnings.catch_warnings():  # 'inaccurate' is mapped to a status below
                warnings.filterwarnings("ignore", message="Solution may be inaccurate")
                self._prob.solve(solver=self.solver, warm_start=True, verbose=self.verbose, **opts)
        except cp.error.SolverError as exc:
            return RawSolve("error", None, float("inf"), -float("inf"), 0, f"cvxpy: {exc}")
        st = self._prob.status
        stats = self._prob.solver_stats
        nodes = int(getattr(stats, "num_iters", 0) or 0) if self.solver != "HIGHS" else 0
        extra = getattr(stats, "extra_stats", None)
        bound = float("nan")
        info = extra.get("info") if isinstance(extra, dict) else extra
        if info is not None and hasattr(info, "mip_dual_bound"):
            bound = float(getattr(info, "mip_dual_bound", np.nan))
            nodes = int(getattr(info, "mip_node_count", 0))
        w = None
        if self._xc.value is not None:
            w = np.zeros(len(self._conts) + len(self._ints))
            w[self._conts] = self._xc.value
            if self._xi is not None:
                w[self._ints] = self._xi.value
        obj = float(self._prob.value) if w is not None else float("inf")
        note = "warm start not used: cvxpy cannot pass a start solution to a MIP solver" \
            if start is not None else ""
        solve_time = float(getattr(stats, "solve_time", None) or 0.0)
        if st == cp.OPTIMAL_INACCURATE and w is not None and (
                time_limit is None or solve_time < 0.98 * time_limit):
            # cvxpy maps SCIP's 'gaplimit' (stopped at the requested gap) to optimal_inaccurate
            st = cp.OPTIMAL
        if not np.isfinite(bound) and w is not None:
            bound = obj - mip_gap * abs(obj) if st == cp.OPTIMAL else -float("inf")
        if st == cp.OPTIMAL and w is not None:
            return RawSolve("optimal", w, obj, bound, nodes, note)
        if st in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            return RawSolve("infeasible", None, float("inf"), float("inf"), nodes, note)
        if st in (cp.OPTIMAL_INACCURATE, cp.USER_LIMIT):
            return RawSolve("time_limit", w, obj, bound, nodes, "; ".join(x for x in (note, f"cvxpy {st}") if x))
        return RawSolve("error", w, obj, bound, nodes, f"cvxpy status {st}")
