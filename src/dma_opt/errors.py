"""Domain exceptions of dma_opt.

Every error subclasses a built-in so that callers may catch ``ValueError`` or ``ImportError`` as
usual; the message always names the argument, what was expected and what came.
"""

from __future__ import annotations


class DmaOptError(Exception):
    """Base class of every dma_opt error."""


class ParameterError(DmaOptError, ValueError):
    """A physical or numerical parameter is out of its domain (e.g. non-positive stiffness)."""


class PatternError(DmaOptError, ValueError):
    """An activation pattern the actuator cannot realise (wrong shape, too many, failed unit on)."""


class ConfigError(DmaOptError, ValueError):
    """A configuration file or value is malformed: unknown key, wrong type, impossible value."""


class InfeasibleError(DmaOptError, ValueError):
    """An optimisation or simulation request has no feasible answer; the message says why."""


class BudgetError(DmaOptError, ValueError):
    """A request would exceed the resource budget (:mod:`dma_opt.budget`).

    Parameters
    ----------
    message : str
        What was asked, the estimate, the limit and how to raise it.
    key : str
        The ``[budget]`` key of the limit (``"max_patterns"``).
    """

    def __init__(self, message: str, key: str = "") -> None:
        super().__init__(message)
        self.key = key


class MissingExtraError(DmaOptError, ImportError):
    """An optional dependency is not installed; the message names the extra to install."""

    def __init__(self, package: str, extra: str, purpose: str) -> None:
        super().__init__(
            f"{purpose} needs the optional package '{package}', which is not installed; "
            f"install it with: pip install 'dma_opt[{extra}]'"
        )
        self.package = package
        self.extra = extra


def require(module: str, extra: str, purpose: str):
    """Import an optional module or raise :class:`MissingExtraError` naming the extra."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingExtraError(module, extra, purpose) from exc
