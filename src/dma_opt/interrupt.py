"""Cooperative interruption: Ctrl-C and SIGTERM reach long compiled loops as a polled flag.

A compiled (numba) loop never hands control back to the Python interpreter, so Python's signal
handlers cannot run inside it and a ``KeyboardInterrupt`` raised from its rare object-mode calls
corrupts the call (``SystemError: ... returned a result with an exception set``).  Instead:

* :func:`deferred` wraps a call into compiled code.  While it is active a SIGINT only records
  the request (:func:`request`); on leaving the block a pending request is raised as
  :class:`Interrupted` (a ``KeyboardInterrupt``), so the caller sees an ordinary Ctrl-C.
* The compiled loops call :func:`poll` every few thousand evaluations (from object mode) and stop
  with an "interrupted" status when it returns a signal number.

The command line (:mod:`dma_opt.cli`) installs handlers for SIGINT and SIGTERM that call
:func:`request` and raise :class:`Interrupted` outside :func:`deferred` blocks.  Library users
keep Python's default Ctrl-C behaviour, extended into the compiled search.
"""

from __future__ import annotations

import _signal
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["Interrupted", "clear", "deferred", "deferring", "pending", "poll", "request"]

_SIGINT = int(signal.SIGINT)
_pending: int = 0
_depth: int = 0


class Interrupted(KeyboardInterrupt):
    """A run was stopped by a signal (SIGINT or SIGTERM); ``signum`` says which.

    Parameters
    ----------
    signum : int
        The signal number.
    """

    def __init__(self, signum: int = signal.SIGINT) -> None:
        self.signum = int(signum)
        super().__init__(f"interrupted by {signal_name(self.signum)}")


def signal_name(signum: int) -> str:
    """``"SIGINT"`` for 2, ``"SIGTERM"`` for 15, ``"signal N"`` otherwise.

    Parameters
    ----------
    signum : int
        A signal number.
    """
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def request(signum: int = signal.SIGINT) -> None:
    """Record that the run should stop (called from a signal handler).

    Parameters
    ----------
    signum : int
        The signal received.
    """
    global _pending
    _pending = int(signum)


def clear() -> None:
    """Forget a recorded request (at the start of a command)."""
    global _pending
    _pending = 0


def pending() -> int:
    """The signal number of a recorded request, or 0."""
    return _pending


def poll() -> int:
    """Called from compiled loops: the pending signal number, or 0 to go on."""
    return _pending


def deferring() -> bool:
    """True while a :func:`deferred` block is active (signal handlers must only record)."""
    return _depth > 0


def _record_only(signum: int, frame: object) -> None:
    request(signum)


@contextmanager
def deferred() -> Iterator[None]:
    """Run a call into compiled code with signals recorded, not raised; raise them after.

    Inside the block Python's default Ctrl-C handler (if it is the one installed) is replaced by
    one that only records the signal, which the compiled loop sees through :func:`poll`.  On
    leaving the block the handler is restored and a pending request raises :class:`Interrupted`.
    Handlers installed by the command line already defer while :func:`deferring` is true.
    """
    global _depth
    swapped = False
    # the C-level calls of the signal module (its Python wrappers convert to and from enums,
    # tens of microseconds per block: this runs around every MPC solve)
    if _depth == 0 and threading.current_thread() is threading.main_thread():
        try:
            if _signal.getsignal(_SIGINT) is signal.default_int_handler:
                _signal.signal(_SIGINT, _record_only)
                swapped = True
        except (ValueError, OSError):  # pragma: no cover - no signal support here
            swapped = False
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if swapped:
            _signal.signal(_SIGINT, signal.default_int_handler)
    if _pending and _depth == 0:
        signum = _pending
        clear()  # the request is consumed by raising it
        raise Interrupted(signum)
