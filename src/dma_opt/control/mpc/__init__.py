"""Hybrid (mixed-integer) MPC of DMAs: the canonical problem, solvers and the controller.

* :mod:`.problem`: :class:`MPCSettings`, :class:`MPCProblem`, :func:`evaluate_plan` (the reference
  cost and constraints), :class:`MPCResult`.
* :mod:`.search`: :class:`SearchSolver`, the fast exact branch and bound (``"search"``).
* :mod:`.formulations` and :mod:`.backends`: MIP formulations and HiGHS/SCIP/cvxpy backends.
* :mod:`.controller`: :class:`HybridMPC`, the closed-loop controller.

:func:`make_solver` builds any of them by name.
"""

from __future__ import annotations

from typing import Any

from dma_opt.errors import ParameterError
from dma_opt.model.prediction import PredictionModel

from .problem import MPCProblem, MPCResult, MPCSettings, evaluate_plan

__all__ = [
    "HybridMPC",
    "HybridMPCOptions",
    "MPCProblem",
    "MPCResult",
    "MPCSettings",
    "SearchSolver",
    "delay_steps_for",
    "evaluate_plan",
    "make_mpc",
    "make_solver",
    "solver_names",
]


def solver_names() -> list[str]:
    """Names :func:`make_solver` accepts: ``"search"`` and every registered backend."""
    names = ["search"]
    try:
        from .backends import BACKENDS  # type: ignore[attr-defined]

        names += [n for n in BACKENDS if n != "search"]
    except ImportError:  # backends package not importable: only the search
        pass
    return names


def make_solver(name: str, model: PredictionModel, settings: MPCSettings, **options: Any):
    """Build the solver ``name`` for a prediction model and settings.

    Parameters
    ----------
    name : str
        ``"search"`` (:class:`SearchSolver`) or a key of
        ``dma_opt.control.mpc.backends.BACKENDS`` (looked up lazily).
    model : PredictionModel
        The prediction model.
    settings : MPCSettings
        The problem settings.
    **options
        Passed to the solver's constructor, which rejects unknown ones.

    Returns
    -------
    object
        A solver with ``solve(problem, warm_start=None) -> MPCResult``.
    """
    if name == "search":
        from .search import SearchSolver

        return SearchSolver(model, settings, **options)
    try:
        from .backends import BACKENDS  # type: ignore[attr-defined]
    except ImportError as exc:
        raise ParameterError(
            f"solver {name!r} is unknown: only 'search' is available ({exc})"
        ) from exc
    if name not in BACKENDS:
        raise ParameterError(
            f"solver must be one of {', '.join(['search', *BACKENDS])} but is {name!r}"
        )
    return BACKENDS[name](model, settings, **options)


def __getattr__(name: str):  # lazy: importing the package must not compile numba kernels
    if name == "SearchSolver":
        from .search import SearchSolver

        return SearchSolver
    if name in ("HybridMPC", "HybridMPCOptions", "make_mpc", "delay_steps_for"):
        from . import controller

        return getattr(controller, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
