"""Progress bars with an ETA for long operations, on stderr, only where a person watches.

A bar is shown only when all of these hold:

* stderr is a terminal (a pipe, a file, CI logs and notebooks get nothing);
* progress is not switched off: the command line's ``--quiet`` calls :func:`set_enabled` with
  False, and the environment variable ``DMA_OPT_PROGRESS=off`` does the same for any process
  (``on`` forces bars even without a terminal, for testing);
* the operation has run longer than a short delay (one second), so quick calls stay silent.

Bars are drawn by tqdm (a core dependency) and never touch stdout, so ``--json`` output stays
one clean object.  The long operations that report progress: building the MPC's offline cut
tables (:func:`dma_opt.control.mpc.bounds.build_cut_table`), closed-loop runs of the command line
(``mpc run``, ``baseline run``, ``simulate --switch``) and the studies.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from dma_opt.errors import ConfigError

__all__ = ["ProgressController", "enabled", "progress", "quiet", "set_enabled"]

_OVERRIDE: bool | None = None
DELAY_S = 1.0
"""Seconds an operation runs before its bar appears."""
MININTERVAL_S = 0.25
"""Least seconds between two redraws of a bar."""


def set_enabled(flag: bool | None) -> None:
    """Switch progress bars on or off for this process (None: decide from the terminal).

    Parameters
    ----------
    flag : bool or None
        False silences every bar (the command line's ``--quiet``), True shows them even without
        a terminal, None restores the default (shown when stderr is a terminal).
    """
    global _OVERRIDE
    _OVERRIDE = flag


@contextmanager
def quiet(flag: bool = True) -> Iterator[None]:
    """Silence progress bars inside the block when ``flag`` is true, then restore the setting.

    Parameters
    ----------
    flag : bool
        Silence (True) or leave the setting as it is (False).

    Yields
    ------
    None
        Nothing; the block runs with bars off.
    """
    global _OVERRIDE
    before = _OVERRIDE
    if flag:
        _OVERRIDE = False
    try:
        yield
    finally:
        _OVERRIDE = before


def enabled() -> bool:
    """Whether progress bars are shown now (see the module docstring).

    Returns
    -------
    bool
        True when bars are drawn.

    Raises
    ------
    ConfigError
        ``DMA_OPT_PROGRESS`` has a value other than on/off/auto.
    """
    if _OVERRIDE is not None:
        return _OVERRIDE
    env = os.environ.get("DMA_OPT_PROGRESS", "auto").strip().lower()
    if env in ("off", "0", "no", "false"):
        return False
    if env in ("on", "1", "yes", "true"):
        return True
    if env not in ("auto", ""):
        raise ConfigError(f"DMA_OPT_PROGRESS must be 'on', 'off' or 'auto' but is {env!r}")
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # closed or replaced stderr
        return False


class _Silent:
    """What :func:`progress` yields when bars are off: accepts the same calls, draws nothing."""

    def update(self, n: int = 1) -> None:
        """Ignore ``n`` steps of progress.

        Parameters
        ----------
        n : int
            Steps done.
        """

    def set_postfix_str(self, text: str) -> None:
        """Ignore a status text.

        Parameters
        ----------
        text : str
            Text shown after the bar.
        """


@contextmanager
def progress(total: int | None, desc: str, unit: str = "it") -> Iterator[Any]:
    """A progress bar (tqdm on stderr) for ``total`` steps, or a silent stand-in.

    Parameters
    ----------
    total : int or None
        Number of steps (None: unknown, no ETA).
    desc : str
        What is being done, shown before the bar.
    unit : str
        Name of one step.

    Yields
    ------
    object
        Has ``update(n=1)`` and ``set_postfix_str(text)``.
    """
    if not enabled():
        yield _Silent()
        return
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, delay=DELAY_S,
               mininterval=MININTERVAL_S, dynamic_ncols=True, leave=False)
    try:
        yield bar
    finally:
        bar.close()


class ProgressController:
    """A controller that advances a progress bar at every step and otherwise is ``inner``.

    Parameters
    ----------
    inner : object
        The controller (``reset()``, ``step(measurement)``); every other attribute
        (``records``, ``last_info``, ``settings``, ...) is read from it.
    bar : object
        From :func:`progress`; ``update(1)`` is called after each step.
    status : callable, optional
        ``status(inner) -> str`` shown after the bar (e.g. the last solve time).
    """

    def __init__(self, inner: Any, bar: Any, status: Callable[[Any], str] | None = None) -> None:
        self._inner = inner
        self._bar = bar
        self._status = status

    def reset(self) -> None:
        """Reset the inner controller."""
        self._inner.reset()

    def step(self, measurement: Any) -> Any:
        """The inner controller's pattern; one step of progress.

        Parameters
        ----------
        measurement : Measurement
            Passed on unchanged.

        Returns
        -------
        ndarray or tuple of ndarray
            The inner controller's output.
        """
        out = self._inner.step(measurement)
        self._bar.update(1)
        if self._status is not None:
            self._bar.set_postfix_str(self._status(self._inner))
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)
