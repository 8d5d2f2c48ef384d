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
    """Register a ``_add_<name>(subparsers)`` function.

    Parameters
    ----------
    fn : callable
        Adds one subcommand's parser to the subparsers action it is given.

    Returns
    -------
    callable
        ``fn`` itself (a decorator).
    """
    _REGISTRARS.append(fn)
    return fn


def _config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML configuration file (default: the built-in default actuator)")


def _load_config(args: argparse.Namespace):
    from dma_opt.config import load_config

    return load_config(args.config)


_COMMAND_MODULES = ("model", "baseline", "simulate", "mpc", "study")


class _HelpFormatter(argparse.HelpFormatter):
    """Help with the default of every option that has a meaningful one: ``(default: 0.001)``."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if ("%(default)" in text or "default" in text.lower() or d is None or d is False
                or d is argparse.SUPPRESS or action.required or not action.option_strings):
            return text
        return text + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """Every ``dma-opt`` parser: defaults in the help, a description, ``-q/--quiet``."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]


def _finish_parsers(parser: argparse.ArgumentParser, top: bool = True) -> None:
    """Give every subcommand its one-line help as description and a ``--quiet`` flag."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        if not any("--quiet" in a.option_strings for a in parser._actions):
            parser.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                                help="no progress bars on stderr")
        return
    for sp in subs:
        helps = {a.dest: a.help for a in sp._choices_actions}
        for name, child in sp.choices.items():
            if child.description is None and helps.get(name):
                child.description = helps[name][0].upper() + helps[name][1:] + "."
            _finish_parsers(child, top=False)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser.

    Returns
    -------
    argparse.ArgumentParser
        The ``dma-opt`` parser with every registered subcommand.
    """
    import importlib

    from dma_opt import __version__

    for mod in _COMMAND_MODULES:
        importlib.import_module(f"dma_opt.cli.{mod}")
    parser = _Parser(
        prog="dma-opt",
        description="Model, simulate, control and design discrete muscle-like actuators.  "
        "Lengths and positions are in m, forces in N, times in s.  Patterns are counts of "
        "active motor units per unit, 4,0,1,3; an antagonistic pair gives both chains, "
        "3,3,3,3+1,1,1,1.",
    )
    parser.add_argument("--version", action="version", version=f"dma-opt {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", default=False,
                        help="no progress bars on stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for reg in _REGISTRARS:
        reg(sub)
    _finish_parsers(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dma-opt`` console script.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit code: 0 on success, 2 for bad input (one line on stderr), 3 for a missing
        optional package.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "quiet", False):
        from dma_opt.progress import set_enabled

        set_enabled(False)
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


def _joint_pattern_arg(text: str, n_chains: int, name: str) -> object:
    """``"4,0,1,3"`` (one chain) or ``"4,0,1,3+0,0,2,2"`` (chains A and B): the one syntax."""
    from dma_opt.model.patterns import parse_pattern

    if ";" in text:
        raise CliError(f"{name} joins the patterns of two chains with '+', e.g. 3,3,3,3+1,1,1,1, "
                       f"but is {text!r}")
    parts = text.split("+")
    if len(parts) != n_chains:
        example = ("A+B, e.g. 3,3,3,3+1,1,1,1" if n_chains == 2
                   else "one chain, e.g. 4,0,1,3")
        raise CliError(f"{name} must give {n_chains} pattern(s) ({example}) but is {text!r}")
    pats = [parse_pattern(p, name) for p in parts]
    return pats[0] if n_chains == 1 else tuple(pats)


def _json_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true",
                   help="print the result as one JSON object (default: readable text)")


def _state_args(p: argparse.ArgumentParser, x0_help: str, required: bool = False) -> None:
    """``--x0`` and ``--v0``: the initial (or current) load position and velocity."""
    p.add_argument("--x0", required=required, default=None, metavar="M", help=x0_help)
    p.add_argument("--v0", default="0", metavar="M/S", help="velocity in m/s")


def _t_final_arg(p: argparse.ArgumentParser, default: str | None) -> None:
    p.add_argument("--t-final", required=default is None, default=default, metavar="S",
                   help="simulated time in s")


def _mpc_args(p: argparse.ArgumentParser) -> None:
    """Overrides of the configuration's ``[mpc]`` settings (unset: the configuration's value)."""
    g = p.add_argument_group("MPC settings (override the configuration's [mpc] table)")
    g.add_argument("--horizon", default=None, metavar="T", help="prediction horizon in steps")
    g.add_argument("--reference", default=None, metavar="M", help="position reference in m")
    g.add_argument("--min-dwell", default=None, metavar="STEPS",
                   help="least steps a pattern is held before it changes")
    g.add_argument("--time-limit", default=None, metavar="S",
                   help="solver deadline per step in s (best plan so far, with its gap)")
    g.add_argument("--solver", default=None,
                   help="'search' (exact, milliseconds; the configuration's default) or a MIP "
                   "backend such as highs-hull (a cross-check: tens of seconds per step at T = 10)")


def _int_arg(text: str, name: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise CliError(f"{name} must be an integer but is {text!r}") from None


def _mpc_settings(cfg, args: argparse.Namespace):
    """The configuration's MPC settings with the command line's overrides applied (validated)."""
    from dataclasses import replace

    changes: dict[str, object] = {}
    if getattr(args, "horizon", None) is not None:
        changes["horizon"] = _int_arg(args.horizon, "--horizon")
    if getattr(args, "reference", None) is not None:
        changes["reference"] = _length_arg(args.reference, "--reference", cfg)
    if getattr(args, "min_dwell", None) is not None:
        changes["min_dwell"] = _int_arg(args.min_dwell, "--min-dwell")
    if getattr(args, "time_limit", None) is not None:
        changes["time_limit"] = _float_arg(args.time_limit, "--time-limit")
    return replace(cfg.mpc, **changes) if changes else cfg.mpc


def _length_arg(text: str, name: str, cfg) -> float:
    """A length or position in m; a value no actuator of ``cfg`` can reach suggests mm for m.

    The plausible range is ``0 < value <= 10 * L_max``, ``L_max`` the largest fixture distance
    or fully stretched chain length of the configuration (``P * l_o`` per chain plus the stroke,
    and the antagonistic fixture distance).  A value beyond it that is plausible once divided by
    1000 gets the hint ``did you mean 0.095 m (95 mm)?``.
    """
    v = _float_arg(text, name)
    if not np.isfinite(v):
        raise CliError(f"{name} must be a finite length in m but is {text!r}")
    scale = max(sum(float(np.max(np.atleast_1d(u.rest_inactive))) for u in ch.units)
                for ch in cfg.chains())
    scale = max(scale, float(getattr(cfg.load(), "fixture_distance", 0.0) or 0.0))
    hi = 10.0 * scale
    if v > hi:
        hint = ""
        if 0.0 < v / 1000.0 <= hi:
            hint = f"; did you mean {v / 1000.0:g} m ({text} mm)? lengths are in metres"
        raise CliError(f"{name} = {text} m is beyond any length of this actuator (at most "
                       f"{hi:.3g} m){hint}")
    if v < 0.0:
        raise CliError(f"{name} must be a length >= 0 in m but is {text}")
    return v


def emit(args: argparse.Namespace, result: dict, title: str | None = None) -> None:
    """Print ``result`` as one JSON object (``--json``) or as readable ``key  value`` lines.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments; ``args.json`` selects JSON.
    result : dict
        The result (nested dicts become indented blocks, lists one line).
    title : str, optional
        A first line in text mode.
    """
    if getattr(args, "json", False):
        print_json(result)
        return
    from dma_opt.io import to_jsonable

    def show(d: dict, indent: int) -> None:
        width = max((len(str(k)) for k in d), default=0)
        for k, v in d.items():
            if isinstance(v, dict):
                print(" " * indent + f"{k}")
                show(v, indent + 2)
            else:
                if isinstance(v, list):
                    v = ", ".join(str(x) for x in v) if len(v) <= 12 else f"{len(v)} items"
                elif isinstance(v, float):
                    v = f"{v:.6g}"
                elif v is None:
                    v = "-"
                print(" " * indent + f"{k!s:<{width}}  {v}")

    if title:
        print(title)
    show(to_jsonable(result), 2 if title else 0)

