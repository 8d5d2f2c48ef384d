"""SCIP through ``pyscipopt`` (extra ``miqp``): the MILP (``l1``) and the MIQP (``quadratic``).

The model is built once in one ``pyscipopt.Model``; each solve calls ``freeTransform`` and
changes only the bounds whose data changed (``chgVarLb/Ub``, ``chgLhs/chgRhs``), passes the warm
start with ``addSol`` and re-optimises.  The quadratic cost enters through epigraph variables,
:math:`s_j \\ge q_j w_j^2` (convex quadratic constraints), minimising :math:`\\sum_j s_j`; the
data (reference) stays in linear rows, so the quadratic constraints never change.
"""

from __future__ import annotations

import numpy as np

from dma_opt.control.mpc.backends._base import MIPSolverBase, RawSolve
from dma_opt.control.mpc.formulations import Bounds, MIPFormulation
from dma_opt.errors import require


class ScipSolver(MIPSolverBase):
    """The canonical MPC problem solved by SCIP (``pyscipopt``, extra ``miqp``).

    Parameters
    ----------
    model : PredictionModel
        Prediction model (chains, load, step).
    settings : MPCSettings
        Problem settings; both costs are supported.
    formulation : {"hull", "bigm", "log"}
        MIP formulation (:mod:`dma_opt.control.mpc.formulations`).
    threads : int, optional
        Accepted for a uniform interface; SCIP solves with one thread.
    verbose : bool
        Print the SCIP log.
    cuts : bool
        Keep SCIP's default cutting planes and heuristics.  Default False: separation off and fast
        heuristics, which on these flat problems was 10-20x faster on the two-unit test cases (the
        root cut loop closes little of the gap; measured, see ``benchmarks/bench_mip.py``).
    """

    backend = "scip"

    def __init__(self, model, settings, formulation="hull", *, threads: int | None = None,
                 verbose: bool = False, cuts: bool = False) -> None:
        self.cuts = bool(cuts)
        super().__init__(model, settings, formulation, threads=threads, verbose=verbose)

    def _load(self, form: MIPFormulation) -> None:
        scip = require("pyscipopt", "miqp", "the SCIP MPC backend (MIQP for the quadratic cost)")
        mip = form.mip
        m = scip.Model()
        m.hideOutput(not self.verbose)
        self._inf = m.infinity()
        inf = self._inf

        def fin(a: np.ndarray) -> np.ndarray:
            return np.clip(np.where(np.isfinite(a), a, np.sign(a) * inf), -inf, inf)

        lb, ub = fin(mip.col_lb0), fin(mip.col_ub0)
        xs = [m.addVar(lb=float(lb[j]), ub=float(ub[j]), vtype="I" if mip.integer[j] else "C")
              for j in range(mip.n_cols)]
        A = mip.A.tocsr()
        rlb, rub = fin(mip.row_lb0), fin(mip.row_ub0)
        conss = []
        for r in range(mip.n_rows):
            lo, hi = A.indptr[r], A.indptr[r + 1]
            expr = scip.quicksum(float(v) * xs[j] for j, v in zip(A.indices[lo:hi], A.data[lo:hi], strict=True))
            cons = m.addCons(scip.Expr() + expr <= float(rub[r]) if rub[r] < inf else expr >= -inf)
            m.chgLhs(cons, float(rlb[r]) if rlb[r] > -inf else -inf)
            m.chgRhs(cons, float(rub[r]) if rub[r] < inf else inf)
            conss.append(cons)
        obj = scip.quicksum(float(mip.c[j]) * xs[j] for j in np.flatnonzero(mip.c))
        for j in np.flatnonzero(mip.q):
            sj = m.addVar(lb=0.0, ub=None, vtype="C")
            # q inside the constraint: its feasibility tolerance then costs at most feastol each
            m.addCons(sj >= float(mip.q[j]) * xs[j] * xs[j])
            obj = obj + sj
        m.setObjective(obj, "minimize")
        m.setParam("numerics/feastol", 1e-9)
        if not self.cuts:
            m.setSeparating(scip.SCIP_PARAMSETTING.OFF)
            m.setHeuristics(scip.SCIP_PARAMSETTING.FAST)
        m.setParam("limits/absgap", 1e-10)
        self._m, self._x, self._cons = m, xs, conss
        self._cur = (lb.copy(), ub.copy(), rlb.copy(), rub.copy())

    def _run(self, bounds: Bounds, start: np.ndarray | None, time_limit: float | None,
             mip_gap: float) -> RawSolve:
        m, inf = self._m, self._inf

        def fin(a: np.ndarray) -> np.ndarray:
            return np.clip(np.where(np.isfinite(a), a, np.sign(a) * inf), -inf, inf)

        m.freeTransform()
        lb, ub, rlb, rub = fin(bounds.col_lb), fin(bounds.col_ub), fin(bounds.row_lb), fin(bounds.row_ub)
        clb, cub, crlb, crub = self._cur
        # widen first, then tighten, so that lb <= ub holds at every call
        for j in np.flatnonzero((lb != clb) | (ub != cub)):
            m.chgVarLb(self._x[j], -inf)
            m.chgVarUb(self._x[j], float(ub[j]))
            m.chgVarLb(self._x[j], float(lb[j]))
        for r in np.flatnonzero((rlb != crlb) | (rub != crub)):
            m.chgLhs(self._cons[r], -inf)
            m.chgRhs(self._cons[r], float(rub[r]))
            m.chgLhs(self._cons[r], float(rlb[r]))
        self._cur = (lb, ub, rlb, rub)
        m.setParam("limits/time", float(time_limit) if time_limit is not None else 1e20)
        m.setParam("limits/gap", float(mip_gap))
        if start is not None:
            sol = m.createSol()
            for j, v in enumerate(start):
                m.setSolVal(sol, self._x[j], float(v))
            m.addSol(sol, free=True)
        try:
            m.optimize()
        except Exception as exc:  # noqa: BLE001 - any solver failure becomes an 'error' status
            return RawSolve("error", None, float("inf"), -float("inf"), 0, f"SCIP failed: {exc}")
        st = m.getStatus()
        nodes = int(m.getNNodes())
        has = m.getNSols() > 0
        w = obj = None
        if has:
            best = m.getBestSol()
            w = np.array([m.getSolVal(best, x) for x in self._x])
            obj = float(m.getSolObjVal(best))
        bound = float(m.getDualbound())
        if st in ("optimal", "gaplimit") and has:
            return RawSolve("optimal", w, obj, bound, nodes)
        if st == "infeasible":
            return RawSolve("infeasible", None, float("inf"), float("inf"), nodes)
        if st in ("timelimit", "userinterrupt", "nodelimit", "memlimit", "stallnodelimit"):
            return RawSolve("time_limit", w, obj if has else float("inf"), bound, nodes, f"SCIP {st}")
        return RawSolve("error", w, obj if has else float("inf"), bound, nodes, f"SCIP status {st}")
