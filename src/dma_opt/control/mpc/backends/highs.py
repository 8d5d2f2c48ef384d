"""HiGHS through ``highspy`` directly: the MILP of the ``l1`` cost.

The model is passed to one ``highspy.Highs`` instance at construction; each solve changes only
column and row bounds (``changeColsBounds``/``changeRowsBounds``), passes the warm start with
``setSolution`` and runs the branch-and-bound again.  HiGHS solves MILPs and continuous QPs but not
MIQPs, so the ``quadratic`` cost is refused with a clear error (use SCIP).
"""

from __future__ import annotations

import highspy
import numpy as np

from dma_opt.control.mpc._highs import quiet_highs
from dma_opt.control.mpc.backends._base import MIPSolverBase, RawSolve
from dma_opt.control.mpc.formulations import Bounds, MIPFormulation
from dma_opt.control.mpc.problem import MPCSettings
from dma_opt.errors import ParameterError


class HighsSolver(MIPSolverBase):
    """The canonical MPC problem as a MILP solved by HiGHS (``highspy``).

    Parameters
    ----------
    model : PredictionModel
        Prediction model (chains, load, step).
    settings : MPCSettings
        Problem settings; ``cost`` must be ``"l1"``.
    formulation : {"hull", "bigm", "log"}
        MIP formulation (:mod:`dma_opt.control.mpc.formulations`).
    threads : int, optional
        HiGHS threads (default: HiGHS's own choice; HiGHS keeps one scheduler per process).
    verbose : bool
        Print the HiGHS log.
    """

    backend = "highs"
    supports_quadratic = False

    def _check_cost(self, settings: MPCSettings) -> None:
        if settings.cost != "l1":
            raise ParameterError(
                f"cost = {settings.cost!r} makes the MPC an MIQP, which HiGHS cannot solve (it "
                "solves MILPs and continuous QPs only); use cost='l1' with HiGHS, or the SCIP "
                "backend ('scip-hull', extra 'miqp') or 'cvxpy-hull' with SCIP for 'quadratic'"
            )

    def _load(self, form: MIPFormulation) -> None:
        mip = form.mip
        h = quiet_highs(self.verbose)
        if self.threads is not None:
            # HiGHS has one global thread scheduler: re-create it for another thread count
            h.resetGlobalScheduler(True)
            h.setOptionValue("threads", self.threads)
        h.setOptionValue("mip_abs_gap", 1e-10)
        h.setOptionValue("primal_feasibility_tolerance", 1e-9)
        h.setOptionValue("mip_feasibility_tolerance", 1e-9)
        inf = highspy.kHighsInf
        lp = highspy.HighsLp()
        lp.num_col_ = mip.n_cols
        lp.num_row_ = mip.n_rows
        lp.col_cost_ = mip.c.astype(float)
        lp.col_lower_ = np.where(np.isfinite(mip.col_lb0), mip.col_lb0, -inf)
        lp.col_upper_ = np.where(np.isfinite(mip.col_ub0), mip.col_ub0, inf)
        lp.row_lower_ = np.where(np.isfinite(mip.row_lb0), mip.row_lb0, -inf)
        lp.row_upper_ = np.where(np.isfinite(mip.row_ub0), mip.row_ub0, inf)
        A = mip.A.tocsc()
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = A.indptr.astype(np.int32)
        lp.a_matrix_.index_ = A.indices.astype(np.int32)
        lp.a_matrix_.value_ = A.data.astype(float)
        lp.integrality_ = [highspy.HighsVarType.kInteger if b else highspy.HighsVarType.kContinuous
                           for b in mip.integer]
        h.passModel(lp)
        self._h = h
        self._hs = highspy
        self._cols = np.arange(mip.n_cols, dtype=np.int32)
        self._rows = np.arange(mip.n_rows, dtype=np.int32)

    def _run(self, bounds: Bounds, start: np.ndarray | None, time_limit: float | None,
             mip_gap: float) -> RawSolve:
        hs, h = self._hs, self._h
        inf = hs.kHighsInf
        h.clearSolver()
        h.changeColsBounds(len(self._cols), self._cols,
                           np.where(np.isfinite(bounds.col_lb), bounds.col_lb, -inf),
                           np.where(np.isfinite(bounds.col_ub), bounds.col_ub, inf))
        h.changeRowsBounds(len(self._rows), self._rows,
                           np.where(np.isfinite(bounds.row_lb), bounds.row_lb, -inf),
                           np.where(np.isfinite(bounds.row_ub), bounds.row_ub, inf))
        h.setOptionValue("time_limit", float(time_limit) if time_limit is not None else inf)
        h.setOptionValue("mip_rel_gap", float(mip_gap))
        if start is not None:
            sol = hs.HighsSolution()
            sol.col_value = list(start)
            sol.value_valid = True
            h.setSolution(sol)
        try:
            h.run()
        except Exception as exc:  # noqa: BLE001 - any solver failure becomes an 'error' status
            return RawSolve("error", None, float("inf"), -float("inf"), 0, f"HiGHS failed: {exc}")
        ms = h.getModelStatus()
        info = h.getInfo()
        nodes = int(info.mip_node_count)
        bound = float(info.mip_dual_bound)
        has_sol = info.primal_solution_status == 2  # kSolutionStatusFeasible
        w = np.array(h.getSolution().col_value) if has_sol else None
        obj = float(info.objective_function_value) if has_sol else float("inf")
        M = hs.HighsModelStatus
        if ms == M.kOptimal:
            return RawSolve("optimal", w, obj, bound, nodes)
        if ms == M.kInfeasible:
            return RawSolve("infeasible", None, float("inf"), float("inf"), nodes)
        if ms in (M.kTimeLimit, M.kInterrupt, M.kIterationLimit, M.kSolutionLimit):
            return RawSolve("time_limit", w, obj, bound, nodes, h.modelStatusToString(ms))
        return RawSolve("error", w, obj, bound, nodes, f"HiGHS status {h.modelStatusToString(ms)}")
