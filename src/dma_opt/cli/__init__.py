"""The ``dma-opt`` command line.  The edge: only here (and in config.py, plots.py) is user input
parsed.  Every error from dma_opt becomes one line on stderr and a non-zero exit, never a traceback.

Each subcommand is a ``_add_<name>(subparsers)`` function, decorated with :func:`subcommand`, that
registers a parser whose ``func`` takes the parsed arguments and returns an exit code.  The
subcommands live in one module per part of the tool (``cli/model.py``, ``cli/simulate.py``,
``cli/baseline.py``, ``cli/mpc.py``, ...); :data:`_COMMAND_MODULES` lists them in help order.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from dma_opt.errors import DmaOptError


class CliError(DmaOptError, ValueError):
    """A command-line argument is malformed."""


def _json_default(o: object) -> object:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def print_json(obj: object) -> None:
    """Print one strict JSON object on stdout (non-finite floats as ``null``, see ``dma_opt.io``).

    Parameters
    ----------
    obj : object
        The result; NumPy values are converted (:func:`dma_opt.io.to_jsonable`).
    """
    from dma_opt.io import dumps_json

    print(dumps_json(obj, default=_json_default), flush=True)


@contextlib.contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """Send everything written to file descriptor 1 to stderr while the block runs.

    Solver libraries (HiGHS, SCIP through cvxpy) print banners from C straight to fd 1, which
    :func:`contextlib.redirect_stdout` cannot catch; with ``--json`` stdout must hold the one
    result object alone, so the block's fd 1 is pointed at fd 2 and restored afterwards.
    """
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no real stdout (embedded): nothing to protect
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        try:
            sys.stdout.flush()
        except (OSError, ValueError):
            pass
        os.dup2(saved, 1)
        os.close(saved)


# --- registry ---------------------------------------------------------------------------------
_REGISTRARS: list[Callable[[argparse._SubParsersAction], None]] = []


def subcommand(fn: Callable[[argparse._SubParsersAction], None]) -> Callable[[argparse._SubParsersAction], None]:
    """Register a ``_add_<name>(subparsers)`` function."""
    _REGISTRARS.append(fn)
    return fn


def _config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML configuration file (default: the built-in default actuator)")


def _load_config(args: argparse.Namespace):
    from dma_opt.config import load_config

    return load_config(args.config)


_COMMAND_MODULES = ("model", "baseline", "simulate", "mpc")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser."""
    import importlib

    for mod in _COMMAND_MODULES:
        importlib.import_module(f"dma_opt.cli.{mod}")
    parser = argparse.ArgumentParser(
        prog="dma-opt",
        description="Model, simulate, control and design discrete muscle-like actuators.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for reg in _REGISTRARS:
        reg(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dma-opt`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # output piped into head & co.: not an error
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - silence the flush at exit
        except OSError:
            pass
        return 0
    except (DmaOptError, ValueError, OSError, KeyError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"dma-opt {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"dma-opt {args.command}: error: {exc}", file=sys.stderr)
        return 3


# --- argument helpers shared by the subcommand modules -------------------------------------
def _pattern_arg(text: str) -> np.ndarray:
    from dma_opt.model.patterns import parse_pattern

    return parse_pattern(text, "--pattern")


def _float_arg(text: str, name: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise CliError(f"{name} must be a number but is {text!r}") from None
    return v
