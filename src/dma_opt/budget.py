r"""The resource budget: every large allocation or long loop is estimated and checked first.

A request whose size grows combinatorially or with a user's number (patterns of a chain, joint
patterns of a pair, horizon times patterns of a search or MIP, samples of a simulation, points of
a lookup table) is estimated *before* anything is allocated, and refused with a
:class:`~dma_opt.errors.BudgetError` that says what was asked, the estimate, the limit and how to
raise it::

    chain 0 has 125970 candidate patterns (12 motor units, 8 units: C(20, 8)), over the budget
    of 50000 ([budget] max_patterns); ...

The defaults fit a machine with 24 GiB of memory and 2 cores shared with other work: no single
request is allowed more than ``memory_gib = 6`` GiB by its estimate, and counts are capped where
the work (not the memory) would run for minutes.  The limits are a :class:`Budget`; the one in
force is :func:`current`, set for a block with :func:`use`, and the command line takes it from the
``[budget]`` table of the configuration file.

Estimates (bytes, the dominant arrays only):

* pattern tables: ``n * (16 P N + 4 (P N + 1)) * 8`` for ``n`` patterns of ``P`` units of ``N``
  motor units (:meth:`dma_opt.model.chain.Chain.table`);
* the exact search: toggle tables ``sum_c n_c^2 * 8``, joint index ``J * n_chains * 8`` and the
  per-depth child arrays ``5 * T * J * 8`` for ``J = prod_c n_c`` joint patterns and horizon ``T``;
* a MIP: ``T * sum_c n_c`` binaries (hull and big-M formulations) at about 2 kB each while the
  model is built;
* a simulation: about 600 bytes per recorded row; rows are the samples ``t_final / sample_dt``,
  about three rows per control period, and about two per half-oscillation of the stiffest
  configuration (``t_final * omega / pi``, ``omega = sqrt(K_max / m)``) for the events;
* a lookup table: ``n_patterns * n_points * 8``.
"""

from __future__ import annotations

import contextvars
import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, fields

from dma_opt.errors import BudgetError, ParameterError

__all__ = [
    "Budget",
    "BuildLimit",
    "build_limit",
    "build_time_over",
    "check_lookup_table",
    "check_mip",
    "check_pattern_count",
    "check_search",
    "check_simulation",
    "current",
    "format_bytes",
    "use",
]

GiB = 1024**3


@dataclass(frozen=True)
class Budget:
    """Limits on what one request may allocate or loop over.

    Every field is also a key of the ``[budget]`` table of a configuration file.

    Parameters
    ----------
    memory_gib : float
        Largest estimated memory of one request, in GiB (default 6: a quarter of a 24 GiB
        machine).
    max_patterns : int
        Candidate patterns of one chain (pattern tables, ``dma-opt patterns``, the search and
        the MIPs); every enumeration is refused beyond it.
    max_joint_patterns : int
        Joint patterns (one pattern per chain) the exact search branches over per step.
    max_search_size : int
        Horizon times joint patterns of the exact search.
    max_mip_binaries : int
        Horizon times candidate patterns (summed over chains) of a MIP formulation.
    max_samples : int
        Recorded rows of one simulation (samples, control instants and events).
    max_table_points : int
        Patterns times length points of a Method II lookup table.
    solve_time_limit : float
        Time limit in s of every solve the command line starts whose settings give none
        (``[mpc] time_limit`` unset).
    mip_time_limit : float
        Time limit in s of a MIP backend's solve whose settings give none
        (``MPCSettings.time_limit = None``) in library use: long enough for any cross-check,
        short enough that no solve runs unbounded; reported as ``time_limit`` with its gap.
    """

    memory_gib: float = 6.0
    max_patterns: int = 50_000
    max_joint_patterns: int = 1_000_000
    max_search_size: int = 20_000_000
    max_mip_binaries: int = 100_000
    max_samples: int = 5_000_000
    max_table_points: int = 20_000_000
    solve_time_limit: float = 30.0
    mip_time_limit: float = 600.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("float",):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                        math.isfinite(v) and v > 0):
                    raise ParameterError(
                        f"budget.{f.name} must be a finite number > 0 but is {v!r}")
                object.__setattr__(self, f.name, float(v))
            else:
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise ParameterError(f"budget.{f.name} must be an integer >= 1 but is {v!r}")

    @property
    def memory_bytes(self) -> float:
        """``memory_gib`` in bytes."""
        return self.memory_gib * GiB


_DEFAULT = Budget()
_CURRENT: contextvars.ContextVar[Budget] = contextvars.ContextVar("dma_opt_budget", default=_DEFAULT)


def current() -> Budget:
    """The budget in force (the default :class:`Budget` unless inside :func:`use`)."""
    return _CURRENT.get()


@contextmanager
def use(budget: Budget) -> Iterator[Budget]:
    """Make ``budget`` the one in force inside the ``with`` block.

    Parameters
    ----------
    budget : Budget
        The limits.
    """
    if not isinstance(budget, Budget):
        raise ParameterError(f"budget must be a Budget but is {type(budget).__name__}")
    token = _CURRENT.set(budget)
    try:
        yield budget
    finally:
        _CURRENT.reset(token)


@dataclass(frozen=True)
class BuildLimit:
    """A wall-clock limit on one-off builds (the exact search's cut tables), and how to raise it.

    Parameters
    ----------
    seconds : float
        Longest build allowed, in s (> 0).
    how : str
        What the user does to raise it, for the message (``"give a longer --time-limit"``).
    """

    seconds: float
    how: str = "build it without a limit (outside dma_opt.budget.build_limit)"

    def __post_init__(self) -> None:
        v = self.seconds
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                math.isfinite(v) and v > 0):
            raise ParameterError(f"seconds must be a finite number > 0 but is {v!r}")


_BUILD_LIMIT: contextvars.ContextVar[BuildLimit | None] = contextvars.ContextVar(
    "dma_opt_build_limit", default=None)


@contextmanager
def build_limit(limit: BuildLimit | None) -> Iterator[BuildLimit | None]:
    """Put a wall-clock limit on the one-off builds started inside the ``with`` block.

    A build (:func:`dma_opt.control.mpc.bounds.build_cut_table`) asks :func:`build_time_over`
    as it goes and stops once the limit has passed, keeping what it has built: a cut table
    whose missing cuts are ``-inf`` is still a valid (weaker) bound, so the solve that needs
    it stays exact and within its own time limit, only slower to prune; such a table is never
    cached.  Library use has no limit (``None``); the command line sets its solve time limit.

    Parameters
    ----------
    limit : BuildLimit or None
        The limit (None: none).
    """
    if limit is not None and not isinstance(limit, BuildLimit):
        raise ParameterError(f"limit must be a BuildLimit or None but is {type(limit).__name__}")
    token = _BUILD_LIMIT.set(limit)
    try:
        yield limit
    finally:
        _BUILD_LIMIT.reset(token)


def build_time_over(elapsed: float) -> BuildLimit | None:
    """The :func:`build_limit` in force if a build running for ``elapsed`` s has passed it.

    Parameters
    ----------
    elapsed : float
        Seconds since the build started.

    Returns
    -------
    BuildLimit or None
        The limit passed, or None (within it, or no limit in force).
    """
    lim = _BUILD_LIMIT.get()
    return lim if lim is not None and elapsed > lim.seconds else None


def format_bytes(n: float) -> str:
    """``1536`` -> ``"1.5 KiB"``; binary units up to TiB, then powers of ten.

    Parameters
    ----------
    n : float
        A number of bytes.
    """
    n = float(n)
    for unit, size in (("TiB", 1024**4), ("GiB", GiB), ("MiB", 1024**2), ("KiB", 1024)):
        if n >= size:
            v = n / size
            if unit == "TiB" and v >= 1e4:
                return f"{v:.3g} TiB"
            return f"{v:.3g} {unit}"
    return f"{n:.0f} B"


def _how(key: str) -> str:
    return (f"raise [budget] {key} in the configuration file "
            f"(Python: dma_opt.budget.use(Budget({key}=...)))")


def _fail(what: str, asked: str, estimate: str, limit: str, key: str) -> BudgetError:
    est = f" (estimate: {estimate})" if estimate else ""
    return BudgetError(f"{what}: {asked} is over the limit of {limit}{est}; {_how(key)}",
                       key=key)


def _check_memory(what: str, nbytes: float, asked: str) -> None:
    b = current()
    if nbytes > b.memory_bytes:
        raise _fail(what, asked, f"{format_bytes(nbytes)} of memory",
                    f"{b.memory_gib:g} GiB", "memory_gib")


def _int_count(n: float) -> int:
    return int(n) if math.isfinite(n) else 2**63


def check_pattern_count(n_patterns: int, n_units: int, n_motor_units: int, what: str,
                        detail: str = "") -> None:
    """Refuse to enumerate or tabulate ``n_patterns`` patterns of ``n_units`` x ``n_motor_units``.

    Parameters
    ----------
    n_patterns : int
        Number of patterns asked for (computed without enumerating them).
    n_units, n_motor_units : int
        Shape of one pattern's activity mask ``(P, N)``.
    what : str
        What the patterns are, for the message (``"chain 0"``).
    detail : str
        How the count arises (``"C(20, 8)"``).
    """
    b = current()
    asked = f"{n_patterns} candidate patterns" + (f" ({detail})" if detail else "")
    nbytes = float(n_patterns) * (16 * n_units * n_motor_units + 4 * (n_units * n_motor_units + 1)) * 8
    if n_patterns > b.max_patterns:
        raise _fail(what, asked, f"{format_bytes(nbytes)} of pattern tables",
                    str(b.max_patterns), "max_patterns")
    _check_memory(what, nbytes, asked + " as pattern tables")


def check_search(pattern_counts: Sequence[int], horizon: int) -> None:
    """Refuse an exact search over ``prod(pattern_counts)`` joint patterns for ``horizon`` steps.

    Parameters
    ----------
    pattern_counts : sequence of int
        Candidate patterns of each chain.
    horizon : int
        Steps ``T``.
    """
    b = current()
    J = math.prod(int(n) for n in pattern_counts)
    T = int(horizon)
    nc = len(pattern_counts)
    nbytes = sum(float(n) ** 2 for n in pattern_counts) * 8 + J * nc * 8.0 + 5.0 * T * J * 8
    what = "the exact search"
    if J > b.max_joint_patterns:
        parts = " x ".join(str(int(n)) for n in pattern_counts)
        raise _fail(what, f"{J} joint patterns per step ({parts})",
                    f"{format_bytes(nbytes)}", str(b.max_joint_patterns),
                    "max_joint_patterns")
    if T * J > b.max_search_size:
        raise _fail(what, f"horizon {T} x {J} joint patterns = {T * J}",
                    f"{format_bytes(nbytes)}", str(b.max_search_size), "max_search_size")
    _check_memory(what, nbytes, f"horizon {T} x {J} joint patterns")


def check_mip(pattern_counts: Sequence[int], horizon: int) -> None:
    """Refuse a MIP with ``horizon * sum(pattern_counts)`` binaries beyond the budget.

    Parameters
    ----------
    pattern_counts : sequence of int
        Candidate patterns of each chain.
    horizon : int
        Steps ``T``.
    """
    b = current()
    n_bin = int(horizon) * sum(int(n) for n in pattern_counts)
    nbytes = 2048.0 * n_bin
    asked = f"horizon {int(horizon)} x {sum(int(n) for n in pattern_counts)} patterns = {n_bin} binaries"
    if n_bin > b.max_mip_binaries:
        raise _fail("the MIP", asked, f"{format_bytes(nbytes)} while building",
                    str(b.max_mip_binaries), "max_mip_binaries")
    _check_memory("the MIP", nbytes, asked)


def check_simulation(t_final: float, *, sample_dt: float | None = None,
                     control_period: float | None = None, omega_max: float = 0.0) -> None:
    """Refuse a simulation whose recorded rows (and so its run time) exceed the budget.

    Parameters
    ----------
    t_final : float
        Simulated time in s.
    sample_dt : float, optional
        Output grid in s.
    control_period : float, optional
        Controller period in s (closed loop).
    omega_max : float
        Largest natural angular frequency of the plant in rad/s (events while it oscillates).
    """
    b = current()
    tf = float(t_final)
    rows = 2.0
    parts = []
    if sample_dt is not None and sample_dt > 0:
        n = tf / float(sample_dt)
        rows += n
        parts.append(f"{n:.3g} samples (t_final {tf:g} s / sample_dt {float(sample_dt):g} s)")
    if control_period is not None and control_period > 0:
        n = 3.0 * tf / float(control_period)
        rows += n
        parts.append(f"{n:.3g} control rows (3 x t_final {tf:g} s / control period "
                     f"{float(control_period):g} s)")
    if omega_max > 0 and math.isfinite(omega_max):
        n = tf * omega_max / math.pi
        rows += n
        parts.append(f"{n:.3g} events (t_final x omega / pi, omega = {omega_max:.3g} rad/s)")
    asked = " + ".join(parts) or f"{rows:.3g} rows"
    if rows > b.max_samples:
        raise _fail("the simulation", f"{rows:.3g} rows: {asked}",
                    f"{format_bytes(600.0 * rows)}", str(b.max_samples), "max_samples")
    _check_memory("the simulation", 600.0 * rows, f"{rows:.3g} rows")


def check_lookup_table(n_patterns: int, n_points: int) -> None:
    """Refuse a lookup table of ``n_patterns x n_points`` forces beyond the budget.

    Parameters
    ----------
    n_patterns, n_points : int
        Rows (patterns) and columns (lengths) of the table.
    """
    b = current()
    n = int(n_patterns) * int(n_points)
    asked = f"{int(n_patterns)} patterns x {int(n_points)} points = {n}"
    if n > b.max_table_points:
        raise _fail("the lookup table", asked, f"{format_bytes(8.0 * n)}",
                    str(b.max_table_points), "max_table_points")
    _check_memory("the lookup table", 8.0 * n, asked)
