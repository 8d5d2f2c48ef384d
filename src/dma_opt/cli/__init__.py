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
import math
import os
import shutil
import signal
import socket
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Self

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


_WARNINGS: list[str] = []  # this command's configuration warnings (also in its JSON output)
_DEPRECATED: list[str] = []  # deprecated flags used: a warning after the result, or in the error


def print_json(obj: object) -> None:
    """Print one strict JSON object on stdout (non-finite floats as ``null``, see ``dma_opt.io``).

    A dict gets a ``warnings`` entry when the configuration raised any (see
    :attr:`dma_opt.config.Config.warnings`), so the warning travels with the result.

    Parameters
    ----------
    obj : object
        The result; NumPy values are converted (:func:`dma_opt.io.to_jsonable`).
    """
    from dma_opt.io import dumps_json

    if isinstance(obj, dict) and _WARNINGS:
        obj = {**obj, "warnings": list(_WARNINGS)}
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
    """The configuration of ``--config``; its ``[budget]`` is in force for the command."""
    from dma_opt import budget
    from dma_opt.config import load_config

    cfg = load_config(args.config)
    budget._CURRENT.set(cfg.budget)
    for w in cfg.warnings:
        if w not in _WARNINGS:
            _WARNINGS.append(w)
            print(f"dma-opt: warning: {w}", file=sys.stderr)
    return cfg


_COMMAND_MODULES = ("model", "baseline", "simulate", "mpc", "study", "hardware", "design",
                    "serve")


class _HelpFormatter(argparse.HelpFormatter):
    """Help with the default of every option that has a meaningful one: ``(default: 0.001)``."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if ("%(default)" in text or "default" in text.lower() or d is None or d is False
                or d is argparse.SUPPRESS or action.required or not action.option_strings
                or (isinstance(d, (list, tuple)) and not d)):  # a repeatable option, not given
            return text
        return text + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """Every ``dma-opt`` parser: defaults in the help, a description, ``-q/--quiet``, and usage
    errors in one line on stderr (exit 2)."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _finish_parsers(parser: argparse.ArgumentParser, top: bool = True) -> None:
    """Give every subcommand its one-line help as description and a ``--quiet`` flag."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        # the whole command ("study report", not "study"), for error lines of the command
        parser.set_defaults(_command=parser.prog.removeprefix("dma-opt").strip())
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


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    if isinstance(exc, KeyError) and len(exc.args) == 1:
        text = f"missing key {exc.args[0]!r}"
    return text.splitlines()[0] if text else type(exc).__name__


class _SignalGuard:
    """SIGINT/SIGTERM during a command: one line on stderr, no traceback, no partial outputs.

    The Python handler records the signal (:func:`dma_opt.interrupt.request`) and raises
    :class:`~dma_opt.interrupt.Interrupted` unless compiled code is running (which polls the
    request and returns).  The handler only runs between Python bytecodes, so a watchdog thread,
    woken through :func:`signal.set_wakeup_fd` even while the main thread is inside a solver's C
    code, finishes the job after a grace period: it prints the line, removes the temporary
    output folders of :mod:`dma_opt.io` and ends the process.
    """

    GRACE_S = 0.6

    def __init__(self, command: str) -> None:
        self.command = command
        self.active = False
        self.reported = threading.Event()
        self.finished = threading.Event()

    def message(self, signum: int) -> str:
        from dma_opt.interrupt import signal_name

        who = f"dma-opt {self.command}" if self.command else "dma-opt"
        return f"{who}: interrupted by {signal_name(signum)}; no output was written"

    def _handler(self, signum: int, frame: object) -> None:
        from dma_opt import interrupt

        interrupt.request(signum)
        if not interrupt.deferring():
            raise interrupt.Interrupted(signum)

    def _watch(self) -> None:
        try:
            data = self._r.recv(1)
        except OSError:
            return
        if not data or self.finished.is_set():
            return
        signum = data[0]
        if self.finished.wait(self.GRACE_S):
            return
        # the main thread is stuck in C code: report, clean up and leave now
        if not self.reported.is_set():
            self.reported.set()
            from dma_opt.io import live_temporaries

            for tmp in live_temporaries():
                shutil.rmtree(tmp, ignore_errors=True)
            try:
                os.write(2, (self.message(signum) + "\n").encode())
            except OSError:
                pass
        os._exit(128 + signum)

    def __enter__(self) -> Self:
        from dma_opt import interrupt

        interrupt.clear()
        if threading.current_thread() is not threading.main_thread():
            return self
        try:
            self._old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
            self._r, self._w = socket.socketpair()
            self._w.setblocking(False)
            self._old_fd = signal.set_wakeup_fd(self._w.fileno(), warn_on_full_buffer=False)
            for s in self._old:
                signal.signal(s, self._handler)
        except (ValueError, OSError):  # pragma: no cover - no signals here
            return self
        # the handler's raise can land in a finaliser or a weakref callback (an import's
        # clean-up, a closing file), where Python prints "Exception ignored in ..." with a
        # traceback and goes on; the interrupt is already recorded and the watchdog ends the
        # command after its grace period with the one line, so that print is only noise
        self._old_unraisable = sys.unraisablehook
        sys.unraisablehook = self._unraisable
        self.active = True
        self._thread = threading.Thread(target=self._watch, name="dma-opt-signals", daemon=True)
        self._thread.start()
        return self

    def _unraisable(self, unraisable: object) -> None:
        from dma_opt.interrupt import Interrupted

        if isinstance(getattr(unraisable, "exc_value", None), Interrupted):
            return  # our own interrupt, recorded: the watchdog reports it
        self._old_unraisable(unraisable)

    def __exit__(self, *exc: object) -> None:
        self.finished.set()
        if not self.active:
            return
        sys.unraisablehook = self._old_unraisable
        for s, h in self._old.items():
            signal.signal(s, h)
        signal.set_wakeup_fd(self._old_fd)
        self._w.close()
        self._thread.join(timeout=1.0)
        self._r.close()
        self.active = False


_UNSET = object()


def _who(command: str) -> str:
    return f"dma-opt {command}" if command else "dma-opt"


def _interrupt_behind(exc: BaseException) -> int | None:
    """The signal number if ``exc`` was caused by an interrupt (:class:`Interrupted` or
    ``KeyboardInterrupt`` in its cause or context chain), else None."""
    from dma_opt.interrupt import Interrupted

    seen = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, Interrupted):
            return int(e.signum)
        if isinstance(e, KeyboardInterrupt):
            return int(signal.SIGINT)
        e = e.__cause__ or e.__context__
    return None


def _warning_line(message, category, filename, lineno, file=None, line=None) -> None:
    text = str(message).strip().splitlines()
    print(f"dma-opt: warning: {text[0] if text else category.__name__}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dma-opt`` console script.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit code (below).

    Notes
    -----
    Every outcome is an exit code: 0 success, 1 a result that is not a success (e.g. an
    infeasible solve, printed in full), 2 bad input or a refused request (one line on stderr),
    3 a missing optional package, 70 an internal error (one line; a bug to report), 130/143
    interrupted by SIGINT/SIGTERM.  Never a traceback.
    """
    import warnings

    from dma_opt import budget
    from dma_opt.interrupt import Interrupted

    guard = _SignalGuard("")  # first, so a signal while the commands load is handled too
    quiet_before: object = _UNSET
    command = ""
    _WARNINGS.clear()
    _DEPRECATED.clear()
    token = budget._CURRENT.set(budget.current())
    old_show = warnings.showwarning
    warnings.showwarning = _warning_line
    try:
        with guard:
            try:
                parser = build_parser()
                try:
                    args = parser.parse_args(argv)
                except SystemExit as exc:  # a one-line usage error; --help and --version exit
                    if not exc.code:
                        raise
                    return int(exc.code) if isinstance(exc.code, int) else 2
                command = str(getattr(args, "_command", args.command))
                guard.command = command
                if getattr(args, "quiet", False):
                    from dma_opt import progress

                    quiet_before = progress._OVERRIDE
                    progress.set_enabled(False)
                if _DEPRECATED:  # in the JSON result too
                    _WARNINGS.extend(w for w in _DEPRECATED if w not in _WARNINGS)
                code = int(args.func(args) or 0)
                for note in _DEPRECATED:  # after the result: stderr keeps one line on errors
                    print(f"{_who(command)}: warning: {note}", file=sys.stderr)
                return code
            except Interrupted as exc:
                signum = exc.signum
            except KeyboardInterrupt:
                signum = signal.SIGINT
            except SystemError as exc:
                # a signal handler that raised while compiled code (numba) was being called:
                # CPython reports "returned a result with an exception set", the interrupt as
                # its cause
                signum = _interrupt_behind(exc)
                if signum is None:
                    raise
        # interrupted: outputs were discarded on the way out
        if not guard.reported.is_set():
            guard.reported.set()
            print(guard.message(signum), file=sys.stderr)
        return 128 + int(signum)
    except BrokenPipeError:  # output piped into head & co.: not an error
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - silence the flush at exit
        except OSError:
            pass
        return 0
    except (DmaOptError, ValueError, OSError, KeyError) as exc:
        note = f" ({'; '.join(_DEPRECATED)})" if _DEPRECATED else ""
        print(f"{_who(command)}: error: {_one_line(exc)}{note}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"{_who(command)}: error: {_one_line(exc)}", file=sys.stderr)
        return 3
    except MemoryError:
        print(f"{_who(command)}: error: out of memory; the request is larger than this "
              "machine (lower [budget] memory_gib so such requests are refused up front)",
              file=sys.stderr)
        return 2
    except RecursionError:
        print(f"{_who(command)}: internal error: recursion too deep (please report)",
              file=sys.stderr)
        return 70
    except Exception as exc:  # a bug: still one line, never a traceback
        if os.environ.get("DMA_OPT_TRACEBACK"):
            raise
        print(f"{_who(command)}: internal error: {type(exc).__name__}: {_one_line(exc)} "
              "(please report it; set DMA_OPT_TRACEBACK=1 for the traceback)", file=sys.stderr)
        return 70
    finally:
        warnings.showwarning = old_show
        budget._CURRENT.reset(token)
        if quiet_before is not _UNSET:  # --quiet lasts one command (main may be called again)
            from dma_opt import progress

            progress.set_enabled(quiet_before)


# --- argument helpers shared by the subcommand modules -------------------------------------
def _pattern_arg(text: str) -> np.ndarray:
    from dma_opt.model.patterns import parse_pattern

    return parse_pattern(text, "--pattern")


def _float_arg(text: str, name: str, finite: bool = True) -> float:
    """A number given on the command line; ``nan``, ``inf`` and overflow are refused unless
    ``finite`` is False (the caller then says what kind of finite number it needs)."""
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise CliError(f"{name} must be a number but is {text!r}") from None
    if finite and not math.isfinite(v):
        raise CliError(f"{name} must be finite but is {text!r}")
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


@contextlib.contextmanager
def flag_names(names: dict[str, str]) -> Iterator[None]:
    """Name the command-line flag in an error raised for a setting inside the block.

    The library names its own arguments (``horizon must be >= 1 but is 0``); a user typed
    ``--horizon``.  An error whose message starts with one of ``names`` (a field name followed
    by a space, ``=``, ``:`` or ``[``) has that name replaced by its flag; with one name only,
    any other message is prefixed with the flag.

    Parameters
    ----------
    names : dict of str to str
        Field name -> flag, e.g. ``{"horizon": "--horizon"}``.

    Raises
    ------
    CliError
        The error of the block with the flag named (exit 2 like any bad input).
    """
    import re

    try:
        yield
    except (DmaOptError, ValueError) as exc:
        if isinstance(exc, CliError) and any(f in str(exc) for f in names.values()):
            raise
        text = _one_line(exc)
        for field, flag in names.items():
            m = re.match(rf"{re.escape(field)}(?=[\s=:\[])", text)
            if m:
                raise CliError(flag + text[m.end():]) from exc
        if len(names) == 1:
            raise CliError(f"{next(iter(names.values()))}: {text}") from exc
        raise


def check_patterns(chains: Sequence, pattern: object, flag: str, text: str) -> None:
    """Check a parsed pattern (one per chain) against the actuator, naming the flag.

    Parameters
    ----------
    chains : sequence of Chain
        The actuator's chains.
    pattern : ndarray or tuple of ndarray
        One pattern, or one per chain (from :func:`_joint_pattern_arg`).
    flag : str
        The flag the pattern came from, e.g. ``--pattern``.
    text : str
        What the user typed.

    Raises
    ------
    CliError
        ``--pattern 4,0,1,3,2: pattern has 5 entries but the chain has 4 units``.
    """
    from dma_opt.errors import PatternError

    pats = pattern if isinstance(pattern, tuple) else (pattern,)
    for c, (ch, p) in enumerate(zip(chains, pats, strict=False)):
        try:
            ch.active_masks(np.asarray(p))
        except PatternError as exc:
            which = f" (chain {'AB'[c]})" if len(chains) > 1 else ""
            raise CliError(f"{flag} {text}{which}: {_one_line(exc)}") from None


class _DeprecatedAlias(argparse.Action):
    """An old spelling of a flag: stores into the new flag's destination and warns once."""

    def __init__(self, option_strings: list[str], dest: str, new: str = "", **kwargs: object):
        self.new = new
        super().__init__(option_strings, dest, **kwargs)  # type: ignore[arg-type]

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        note = (f"{option_string} is deprecated (it meant different things in different "
                f"commands); use {self.new}")
        if note not in _DEPRECATED:
            _DEPRECATED.append(note)
        setattr(namespace, self.dest, values)


def deprecated_alias(p: argparse.ArgumentParser, old: str, new: str, dest: str,
                     type: Callable[[str], object] | None = None) -> None:
    """Accept ``old`` as a deprecated spelling of ``new`` (a warning on stderr when used).

    Parameters
    ----------
    p : argparse.ArgumentParser
        The command's parser.
    old, new : str
        The old and the current flag.
    dest : str
        The destination of ``new``.
    type : callable, optional
        The converter of ``new``.
    """
    p.add_argument(old, dest=dest, action=_DeprecatedAlias, new=new, type=type,
                   default=argparse.SUPPRESS, metavar="S",
                   help=f"deprecated spelling of {new} (still accepted, with a warning)")


def _json_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true",
                   help="print the result as one JSON object (default: readable text)")


def _state_args(p: argparse.ArgumentParser, x0_help: str, required: bool = False) -> None:
    """``--x0`` and ``--v0``: the initial (or current) load position and velocity."""
    p.add_argument("--x0", required=required, default=None, metavar="M", help=x0_help)
    p.add_argument("--v0", default="0", metavar="M/S", help="velocity in m/s")


T_FINAL_DEFAULT = "3.0"
"""Default run length (s) of every closed-loop command: the length of the paper's Fig. 10, 12
and 15 runs, so a command run without ``--t-final`` reproduces a figure's time span."""


def _t_final_arg(p: argparse.ArgumentParser, default: str | None = T_FINAL_DEFAULT,
                 what: str = "simulated time in s") -> None:
    if default is None:
        p.add_argument("--t-final", required=True, metavar="S", help=what)
        return
    p.add_argument("--t-final", default=default, metavar="S",
                   help=f"{what} (default: {default} s, the length of the paper's Fig. 10, 12 "
                   "and 15 runs, in every closed-loop command)")


def _mpc_args(p: argparse.ArgumentParser) -> None:
    """Overrides of the configuration's ``[mpc]`` settings (unset: the configuration's value)."""
    g = p.add_argument_group("MPC settings (override the configuration's [mpc] table)")
    g.add_argument("--horizon", default=None, metavar="T", help="prediction horizon in steps")
    g.add_argument("--reference", default=None, metavar="M", help="position reference in m")
    g.add_argument("--min-dwell", default=None, metavar="STEPS",
                   help="least steps a pattern is held before it changes")
    g.add_argument("--time-limit", default=None, metavar="S",
                   help="solver deadline per step in s (best plan so far, with its gap)")
    g.add_argument("--window", default=None, choices=("hard", "soft"),
                   help="position window [x_min, x_max]: 'hard' (a constraint: a state that "
                   "cannot keep it is infeasible) or 'soft' (the least-violating plan, then the "
                   "cheapest; the same plan as 'hard' wherever that is feasible)")
    g.add_argument("--solver", default=None,
                   help="'search' (exact, milliseconds; the configuration's default) or a MIP "
                   "backend such as highs-hull (a cross-check: tens of seconds per step at T = 10)")


def _positive_arg(text: str, name: str, unit: str) -> float:
    """A finite number > 0 given on the command line (a time, a tolerance)."""
    v = _float_arg(text, name)
    if not v > 0:
        raise CliError(f"{name} must be > 0 ({unit}) but is {text}")
    return v


def _int_arg(text: str, name: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise CliError(f"{name} must be an integer but is {text!r}") from None


def _mpc_settings(cfg, args: argparse.Namespace):
    """The configuration's MPC settings with the command line's overrides applied (validated).

    Each override is applied on its own, so an error names the flag that caused it
    (``--horizon must be >= 1 but is 0``)."""
    from dataclasses import replace

    s = cfg.mpc
    for flag, field, parse in (
            ("--horizon", "horizon", lambda t: _int_arg(t, "--horizon")),
            ("--reference", "reference", lambda t: _length_arg(t, "--reference", cfg)),
            ("--min-dwell", "min_dwell", lambda t: _int_arg(t, "--min-dwell")),
            ("--time-limit", "time_limit", lambda t: _positive_arg(t, "--time-limit", "s")),
            ("--window", "window", str)):
        text = getattr(args, field, None)
        if text is None:
            continue
        with flag_names({field: flag}):
            s = replace(s, **{field: parse(text)})
    return s


def _length_arg(text: str, name: str, cfg) -> float:
    """A length or position in m; a value no actuator of ``cfg`` can reach suggests mm for m.

    A value more than ten times the largest rest length (or antagonistic fixture distance) of
    the configuration is refused here, naming the actuator's range ``0`` to ``2 x`` the longest
    rest length; when the value read in mm (or cm) lies between the shortest fully contracted
    chain and that bound, the error says so (``did you give millimetres? 95 mm = 0.095 m``).
    Values closer to the range are left to the model's own checks (:mod:`dma_opt.model.ranges`),
    which know whether a length or a position is meant.
    """
    from dma_opt.model.ranges import STRETCH, chain_scales, unit_hint

    v = _float_arg(text, name, finite=False)
    if not np.isfinite(v):
        raise CliError(f"{name} must be a finite length in m but is {text!r}")
    chains = cfg.chains()
    rest = max(sum(float(np.max(np.atleast_1d(u.rest_inactive))) for u in ch.units)
               for ch in chains)
    fixture = float(getattr(cfg.load(), "fixture_distance", 0.0) or 0.0)
    longest = max(STRETCH * rest, fixture)  # no chain is longer, no position farther
    if v > 10.0 * max(rest, fixture):
        # the hint only where the value, read in mm or cm, is a length a chain can have
        shortest = min(chain_scales(ch)[0] for ch in chains)
        where = (f"the fixture distance {fixture:.4g} m" if fixture > STRETCH * rest
                 else f"{STRETCH:g} x the longest rest length {rest:.4g} m")
        raise CliError(f"{name} = {text} m is beyond any length of this actuator (0 to "
                       f"{longest:.4g} m: {where}){unit_hint(v, shortest, longest, 'metre')}")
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

