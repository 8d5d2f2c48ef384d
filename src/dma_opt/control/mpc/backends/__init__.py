"""MIP backends for the canonical MPC problem: one file per solver (cvxpy's layout).

Every backend is a class ``XSolver(model, settings, formulation="hull", ...)`` that builds the
mixed-integer program once (:mod:`dma_opt.control.mpc.formulations`) and whose
``solve(problem, warm_start=None) -> MPCResult`` updates only the data and re-solves.

:data:`BACKENDS` maps a name ``"<solver>-<formulation>"`` to a factory
``factory(model, settings, **options)``; :func:`available_backends` lists those whose solver is
installed.  Optional solvers are imported lazily: a missing one raises
:class:`~dma_opt.errors.MissingExtraError` naming the extra (``miqp`` for ``pyscipopt``).

=================  ==========================  ======================================
backend            solver                      costs
=================  ==========================  ======================================
``highs-*``        HiGHS via ``highspy``       ``l1`` (MILP); no MIQP
``scip-*``         SCIP via ``pyscipopt``      ``l1`` and ``quadratic`` (MIQP)
``cvxpy-*``        cvxpy + HIGHS / SCIP        ``l1`` (HIGHS), ``quadratic`` (SCIP)
=================  ==========================  ======================================
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from functools import partial

#: the MIP formulations (:data:`dma_opt.control.mpc.formulations.FORMULATIONS`, spelled here so
#: that naming a backend does not import the formulations and scipy.sparse: ``dma-opt mpc step``
#: with the search validates the solver name on every call)
FORMULATIONS = ("hull", "bigm", "log")


def _highs(formulation: str, model, settings, **options):
    from dma_opt.control.mpc.backends.highs import HighsSolver

    return HighsSolver(model, settings, formulation, **options)


def _scip(formulation: str, model, settings, **options):
    from dma_opt.control.mpc.backends.scip import ScipSolver

    return ScipSolver(model, settings, formulation, **options)


def _cvxpy(formulation: str, model, settings, **options):
    from dma_opt.control.mpc.backends.cvxpy_backend import CvxpySolver

    return CvxpySolver(model, settings, formulation, **options)


BACKENDS: dict[str, Callable] = {}
for _f in FORMULATIONS:
    BACKENDS[f"highs-{_f}"] = partial(_highs, _f)
    BACKENDS[f"scip-{_f}"] = partial(_scip, _f)
    BACKENDS[f"cvxpy-{_f}"] = partial(_cvxpy, _f)

_NEEDS = {"highs": "highspy", "scip": "pyscipopt", "cvxpy": "cvxpy"}


def available_backends() -> list[str]:
    """Names in :data:`BACKENDS` whose solver package is importable."""
    ok = {k: importlib.util.find_spec(v) is not None for k, v in _NEEDS.items()}
    return [name for name in BACKENDS if ok[name.split("-")[0]]]


__all__ = ["BACKENDS", "available_backends"]
