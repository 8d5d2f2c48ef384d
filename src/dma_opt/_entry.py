"""The first code the ``dma-opt`` command runs: signal handling before any heavy import.

Importing the command line (NumPy, SciPy, numba...) takes about half a second.  A Ctrl-C in that
window would otherwise end in a ``KeyboardInterrupt`` traceback, or worse, in an ``ImportError``
that NumPy makes of the interrupt.  :func:`main` therefore installs, before importing anything
heavy, a handler that writes one line and ends the process at once (exit ``128 + signal``); no
output file exists yet at that stage.  The command line's own handlers
(:class:`dma_opt.cli._SignalGuard`) replace it while a command runs, and this module stays free
of every import but the standard library's ``os``, ``signal`` and ``sys``.

A command the resident server runs (``dma-opt mpc step --server``, see :mod:`dma_opt._client`)
is sent there from here, before the heavy imports, so a call through a running server never pays
them.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Sequence

_NAMES = {int(signal.SIGINT): "SIGINT", int(signal.SIGTERM): "SIGTERM"}


_GROUPS = frozenset({"config", "baseline", "mpc", "plot", "study", "schedule"})
"""Commands whose first argument is an action (``mpc run``): named with it in messages."""

_command = "dma-opt"  # what the early handler names: the command as the command line names it


def command_name(args: Sequence[str]) -> str:
    """``"dma-opt mpc run"`` for ``["mpc", "run", "--out", "x"]``: the command and, for the
    commands of :data:`_GROUPS`, its action, as :func:`dma_opt.cli.main` names them in errors.

    Parameters
    ----------
    args : sequence of str
        The command line's arguments.

    Returns
    -------
    str
    """
    words = ["dma-opt"]
    if args and not args[0].startswith("-"):
        words.append(args[0])
        if args[0] in _GROUPS and len(args) > 1 and not args[1].startswith("-"):
            words.append(args[1])
    return " ".join(words)


def _interrupted_early(signum: int, frame: object) -> None:
    """One line on stderr and an immediate exit: nothing has been written yet."""
    try:
        os.write(2, f"{_command}: interrupted by {_NAMES.get(signum, signum)}; no output was "
                    "written\n".encode())
    except OSError:
        pass
    os._exit(128 + signum)


_SERVER_ON = ("1", "on", "yes", "true")


def _served(args: list[str]) -> list[str] | None:
    """The arguments to send to the resident server (``--server`` removed), or None to run here.

    A command of :data:`dma_opt._client.SERVED_COMMANDS` goes to the server with ``--server``, or
    with ``DMA_OPT_SERVER=1`` unless ``--no-server`` is given; help requests never do.
    """
    if args[:2] != ["mpc", "step"] or "--no-server" in args:
        return None
    if any(a in ("-h", "--help") for a in args):
        return None
    if "--server" in args or os.environ.get("DMA_OPT_SERVER", "").strip().lower() in _SERVER_ON:
        return [a for a in args if a != "--server"]
    return None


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
    global _command
    args = list(sys.argv[1:] if argv is None else argv)
    _command = command_name(args)
    for s in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(s, _interrupted_early)
        except (ValueError, OSError):  # not the main thread: nothing to protect
            pass
    served = _served(args)
    if served is not None:
        from dma_opt import _client  # standard library only

        rc = _client.run_via_server(served)
        if rc is not None:
            return rc
        argv = served  # no server: run here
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
