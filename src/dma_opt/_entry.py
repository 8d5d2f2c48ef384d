"""The first code the ``dma-opt`` command runs: signal handling before any heavy import.

Importing the command line (NumPy, SciPy, numba...) takes about half a second.  A Ctrl-C in that
window would otherwise end in a ``KeyboardInterrupt`` traceback, or worse, in an ``ImportError``
that NumPy makes of the interrupt.  :func:`main` therefore installs, before importing anything
heavy, a handler that writes one line and ends the process at once (exit ``128 + signal``); no
output file exists yet at that stage.  The command line's own handlers
(:class:`dma_opt.cli._SignalGuard`) replace it while a command runs, and this module stays free
of every import but the standard library's ``os``, ``signal`` and ``sys``.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Sequence

_NAMES = {int(signal.SIGINT): "SIGINT", int(signal.SIGTERM): "SIGTERM"}


def _interrupted_early(signum: int, frame: object) -> None:
    """One line on stderr and an immediate exit: nothing has been written yet."""
    try:
        os.write(2, f"dma-opt: interrupted by {_NAMES.get(signum, signum)}; no output was "
                    "written\n".encode())
    except OSError:
        pass
    os._exit(128 + signum)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dma-opt`` console script and of ``python -m dma_opt``.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit code of :func:`dma_opt.cli.main`.
    """
    for s in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(s, _interrupted_early)
        except (ValueError, OSError):  # not the main thread: nothing to protect
            pass
    from dma_opt.cli import main as cli_main  # the heavy imports, now interruptible

    try:
        return cli_main(argv)
    finally:
        # the command has finished (its output is complete): a late signal must not claim
        # that nothing was written, and the interpreter's shutdown is quick
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                signal.signal(s, signal.SIG_IGN)
            except (ValueError, OSError):
                pass


if __name__ == "__main__":  # pragma: no cover - python -m dma_opt goes through __main__
    sys.exit(main())
