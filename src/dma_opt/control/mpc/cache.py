r"""On-disk cache of the search's offline cut tables (:class:`~dma_opt.control.mpc.bounds.CutTable`).

Building the cuts of the default actuator at horizon 10 solves 12,285 small LPs (about 6 s); the
tables depend only on the actuator, the load, the prediction step, the
MPC settings that enter the relaxation, the sample grid and the reference interval, so they are
computed once per machine and reused by every later process.

Key
    The SHA-256 of a canonical text of everything the tables depend on: the ``repr`` of the
    chains and the load (dataclass reprs print every float exactly), the step ``dt`` (the tables
    are built at ``d = 0`` and are affine in the disturbance, which is data of each problem), the
    settings except the solver stopping criteria (``time_limit``, ``mip_gap``,
    which do not enter the tables), the candidate patterns of each chain, the grid, the
    interval, the cache format version :data:`CACHE_VERSION`, the dma_opt version, the HiGHS
    version and a hash of the source of :mod:`dma_opt.control.mpc.bounds` (the code that
    computes the tables), so a change of any of them is a different file and the stale one is
    never read.
Location
    ``$DMA_OPT_CACHE_DIR`` if set, else the user cache folder of :func:`platformdirs.user_cache_dir`
    (``~/.cache/dma_opt`` on Linux), sub-folder ``cuts-v<CACHE_VERSION>``.  ``DMA_OPT_CACHE=off``
    disables the disk cache (tables are then built in every process).
Concurrency
    A table is written to a temporary file in the cache folder and renamed over its name
    (:func:`os.replace`, atomic on one file system).  Two processes building the same table at
    once both write a complete file and the last rename wins; a reader sees either no file or a
    whole one.
Integrity
    The file stores its full key text next to the arrays.  A file that cannot be read (truncated,
    corrupt, not a NumPy archive), lacks a field, has arrays of inconsistent shapes or a key text
    that differs is not trusted: :func:`load_cut_table` returns None and the caller rebuilds and
    overwrites it.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from dma_opt.errors import ConfigError

from .bounds import CutTable

__all__ = ["CACHE_VERSION", "TAIL_CACHE_MB", "TAIL_CACHE_VERSION", "cache_dir", "cached_cut_table",
           "cached_tail_table", "cut_table_key", "evict_tail_tables", "load_cut_table",
           "load_tail_table", "save_cut_table", "save_tail_table", "tail_cache_bytes",
           "tail_cache_dir", "tail_table_key"]

CACHE_VERSION = 1
"""Format version of the cache files; bump it when :class:`CutTable` or the file layout changes."""

_IGNORED_SETTINGS = ("time_limit", "mip_gap", "window")  # window: not in the relaxation


def cache_dir() -> Path | None:
    """The folder holding the cut tables, or None when the disk cache is disabled.

    Returns
    -------
    pathlib.Path or None
        ``$DMA_OPT_CACHE_DIR/cuts-v<CACHE_VERSION>`` if the variable is set, else the same
        sub-folder of the user cache folder (:func:`platformdirs.user_cache_dir`, or
        ``$XDG_CACHE_HOME/dma_opt`` / ``~/.cache/dma_opt`` without platformdirs); None when
        ``DMA_OPT_CACHE`` is ``off``, ``0``, ``no`` or ``false``.

    Raises
    ------
    ConfigError
        ``DMA_OPT_CACHE`` has a value other than on/off words.
    """
    flag = os.environ.get("DMA_OPT_CACHE", "on").strip().lower()
    if flag in ("off", "0", "no", "false"):
        return None
    if flag not in ("on", "1", "yes", "true", ""):
        raise ConfigError(f"DMA_OPT_CACHE must be 'on' or 'off' but is {flag!r}")
    root = os.environ.get("DMA_OPT_CACHE_DIR")
    if root:
        base = Path(root).expanduser()
    else:
        try:
            from platformdirs import user_cache_dir

            base = Path(user_cache_dir("dma_opt", appauthor=False))
        except ImportError:  # platformdirs is a core dependency; stay usable without it
            xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
            base = Path(xdg) / "dma_opt"
    return base / f"cuts-v{CACHE_VERSION}"


def _sources_hash(*modules: Any) -> str:
    """16 hex digits of the SHA-256 of these modules' source files, in order."""
    h = hashlib.sha256()
    for mod in modules:
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()[:16]


def _patterns_text(patterns: Sequence[np.ndarray]) -> str:
    """A short hash per chain of its candidate patterns (values and shape)."""
    return "|".join(hashlib.sha256(np.ascontiguousarray(p, dtype=np.int64).tobytes()
                                   + repr(np.shape(p)).encode()).hexdigest()[:16]
                    for p in patterns)


def cut_table_key(model: Any, settings: Any, patterns: Sequence[np.ndarray],
                  grid: tuple[int, int, int], interval: tuple[float, float] | None) -> str:
    """The canonical text of everything a cut table depends on (its cache key before hashing).

    Parameters
    ----------
    model : PredictionModel
        Prediction model (chains, load, ``dt``).
    settings : MPCSettings
        MPC settings; every field but ``time_limit``, ``mip_gap`` and ``window`` enters the key.
    patterns : sequence of ndarray
        Candidate patterns of each chain (they carry ``max_level`` and failed motor units).
    grid : tuple of int
        Sample grid (positions, velocities, previous levels).
    interval : tuple of float or None
        Reference interval of the table (None: reference-free).

    Returns
    -------
    str
        One line per ingredient; equal texts mean equal tables.
    """
    import dma_opt

    from . import bounds

    try:
        import highspy

        highs_version = getattr(highspy, "__version__", None) or "unknown"
    except ImportError:  # the tables need HiGHS; the key only records which one
        highs_version = "absent"
    kept = {f.name: getattr(settings, f.name) for f in fields(settings)
            if f.name not in _IGNORED_SETTINGS}
    pats = _patterns_text(patterns)
    lines = [
        f"cache_version={CACHE_VERSION}",
        f"dma_opt={dma_opt.__version__}",
        f"bounds_source={_sources_hash(bounds)}",
        f"highs={highs_version}",
        f"chains={model.chains!r}",
        f"load={model.load!r}",
        f"dt={float(model.dt)!r}",
        f"settings={kept!r}",
        f"patterns={pats}",
        f"grid={tuple(int(g) for g in grid)!r}",
        f"interval={None if interval is None else tuple(float(v) for v in interval)!r}",
    ]
    return "\n".join(lines)


def _path_for(key: str, folder: Path) -> Path:
    return folder / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.npz"


_ARRAYS = ("x_grid", "v_grid", "l_grid", "grad", "const")


def save_cut_table(table: CutTable, key: str, folder: Path) -> Path:
    """Write ``table`` under ``folder`` atomically (temporary file, then rename).

    Parameters
    ----------
    table : CutTable
        The table to store.
    key : str
        Its key text (:func:`cut_table_key`), stored in the file and hashed into its name.
    folder : pathlib.Path
        The cache folder; created if missing.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    import io as _io

    from dma_opt.io import write_bytes_atomic

    buf = _io.BytesIO()
    iv = np.array([np.nan, np.nan]) if table.interval is None else np.asarray(table.interval, float)
    np.savez(buf, key=np.array(key), version=np.array(CACHE_VERSION),
             n_chains=np.array(table.n_chains), n_lp=np.array(table.n_lp), interval=iv,
             build_time_s=np.array(table.build_time_s),
             **{name: getattr(table, name) for name in _ARRAYS})
    return write_bytes_atomic(_path_for(key, folder), buf.getvalue())


def load_cut_table(key: str, folder: Path) -> CutTable | None:
    """Read the table stored for ``key``, or None if there is none or it cannot be trusted.

    Parameters
    ----------
    key : str
        Key text (:func:`cut_table_key`).
    folder : pathlib.Path
        The cache folder.

    Returns
    -------
    CutTable or None
        The stored table; None when the file is missing, unreadable (truncated, corrupt), of
        another format version, stored for another key, or has arrays of inconsistent shapes.
    """
    path = _path_for(key, folder)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["version"]) != CACHE_VERSION or str(z["key"]) != key:
                return None
            arrs = {name: np.array(z[name], dtype=float) for name in _ARRAYS}
            n_chains = int(z["n_chains"])
            n_lp = int(z["n_lp"])
            iv = np.array(z["interval"], dtype=float)
            build = float(z["build_time_s"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    grad, const = arrs["grad"], arrs["const"]
    n_s = arrs["x_grid"].size * arrs["v_grid"].size * arrs["l_grid"].size ** n_chains
    if (grad.ndim != 3 or const.ndim != 2 or grad.shape[:2] != const.shape
            or const.shape[1] != n_s or grad.shape[2] != 2 + n_chains + 3
            or iv.shape != (2,) or np.isnan(const).any() or not np.isfinite(grad).all()):
        return None
    interval = None if np.isnan(iv).all() else (float(iv[0]), float(iv[1]))
    return CutTable(grad=grad, const=const, x_grid=arrs["x_grid"], v_grid=arrs["v_grid"],
                    l_grid=arrs["l_grid"], n_chains=n_chains, n_lp=n_lp, interval=interval,
                    build_time_s=build)


def cached_cut_table(key: str, build: Callable[[], CutTable]) -> tuple[CutTable, str]:
    """The table for ``key`` from the disk cache, else ``build()`` stored for the next process.

    Parameters
    ----------
    key : str
        Key text (:func:`cut_table_key`).
    build : callable
        Builds the table when the cache has no trustworthy copy.

    Returns
    -------
    table : CutTable
        The table.
    origin : {"disk", "built", "built-uncached", "built-partial"}
        Read from the cache; built and stored; built with the cache disabled or not writable;
        built only in part (stopped at a build time limit, not stored).
    """
    return _cached(cache_dir(), key, build, load_cut_table, save_cut_table,
                   lambda tab: tab.complete)


def _cached(folder: Path | None, key: str, build: Callable[[], Any],
            load: Callable[[str, Path], Any], save: Callable[[Any, str, Path], Any],
            complete: Callable[[Any], bool]) -> tuple[Any, str]:
    """The table for ``key`` read from ``folder``, else ``build()`` and, if ``complete``,
    stored there (the body of :func:`cached_cut_table` and :func:`cached_tail_table`)."""
    if folder is None:
        tab = build()
        return tab, "built-uncached" if complete(tab) else "built-partial"
    tab = load(key, folder)
    if tab is not None:
        return tab, "disk"
    tab = build()
    if not complete(tab):  # stopped at a build time limit: valid but weaker, never kept
        return tab, "built-partial"
    try:
        save(tab, key, folder)
    except OSError:  # read-only or full cache folder: the table is still correct, just not kept
        return tab, "built-uncached"
    return tab, "built"


# --- tail value tables ---------------------------------------------------------------------
# The search's tail tables (:class:`~dma_opt.control.mpc._kernels_tail.KTail`, 0.7-1.5 s and
# about 30 MB each for the default actuator) are kept on disk too, beside the cut tables, so
# that a new process (a study's worker, a `dma-opt mpc run`) reads them instead of building
# them.  They are larger than the cut tables and one is built per reference and disturbance bin,
# so their folder is bounded: after each write the least recently used files (by modification
# time, which a read refreshes) are removed until the folder holds at most
# ``$DMA_OPT_TAIL_CACHE_MB`` megabytes (default :data:`TAIL_CACHE_MB`); ``0`` turns the tail
# tables' disk cache off (``DMA_OPT_CACHE=off`` turns off both).

TAIL_CACHE_VERSION = 1
"""Format version of the tail-table files."""

TAIL_CACHE_MB = 512
"""Default bound of the tail tables' disk folder in MB (about 16 tables of the default
actuator); ``$DMA_OPT_TAIL_CACHE_MB`` overrides it."""


def tail_cache_bytes() -> int:
    """The size bound of the tail tables' disk folder in bytes (0: that cache is off).

    Raises
    ------
    ConfigError
        ``DMA_OPT_TAIL_CACHE_MB`` is not a non-negative number.
    """
    raw = os.environ.get("DMA_OPT_TAIL_CACHE_MB")
    if raw is None or not raw.strip():
        return TAIL_CACHE_MB << 20
    try:
        mb = float(raw)
    except ValueError:
        mb = float("nan")
    if not (mb >= 0.0) or mb == float("inf"):
        raise ConfigError(f"DMA_OPT_TAIL_CACHE_MB must be a number of megabytes >= 0 "
                          f"(0 turns the tail tables' disk cache off) but is {raw!r}")
    return int(mb * (1 << 20))


def tail_cache_dir() -> Path | None:
    """The folder of the tail tables, or None when their disk cache is off.

    Returns
    -------
    pathlib.Path or None
        The sub-folder ``tails-v<TAIL_CACHE_VERSION>`` next to :func:`cache_dir`; None when
        ``DMA_OPT_CACHE`` is off or ``DMA_OPT_TAIL_CACHE_MB`` is 0.
    """
    cuts = cache_dir()
    if cuts is None or tail_cache_bytes() == 0:
        return None
    return cuts.parent / f"tails-v{TAIL_CACHE_VERSION}"


def tail_table_key(model: Any, settings: Any, patterns: Sequence[np.ndarray], steps: int,
                   grid: tuple[int, int], v_max: float, d_step: float,
                   key: tuple[float, int]) -> str:
    """The canonical text of everything a tail table depends on (its cache key before hashing).

    Parameters
    ----------
    model : PredictionModel
        Prediction model (chains, load, ``dt``).
    settings : MPCSettings
        MPC settings; every field but ``time_limit`` and ``mip_gap`` enters the key.
    patterns : sequence of ndarray
        Candidate patterns of each chain.
    steps : int
        Tail steps ``K`` of the table.
    grid : tuple of int
        Cells in position and velocity.
    v_max : float
        Velocity half-range of the grid (m/s).
    d_step : float
        Width of a disturbance bin (N).
    key : tuple
        ``(reference, disturbance bin)``.

    Returns
    -------
    str
        One line per ingredient; equal texts mean equal tables.  The source of the modules that
        compute a table (the tail kernel, the search kernels and the search, which assembles
        their inputs) is hashed in, so a code change is a different file.
    """
    import dma_opt

    from . import _kernels, _kernels_tail, search

    kept = {f.name: getattr(settings, f.name) for f in fields(settings)
            if f.name not in ("time_limit", "mip_gap")}
    pats = _patterns_text(patterns)
    lines = [
        f"tail_cache_version={TAIL_CACHE_VERSION}",
        f"dma_opt={dma_opt.__version__}",
        f"sources={_sources_hash(_kernels_tail, _kernels, search)}",
        f"numpy={np.__version__}",
        f"chains={model.chains!r}",
        f"load={model.load!r}",
        f"dt={float(model.dt)!r}",
        f"settings={kept!r}",
        f"patterns={pats}",
        f"steps={int(steps)}",
        f"grid={tuple(int(g) for g in grid)!r}",
        f"v_max={float(v_max)!r}",
        f"d_step={float(d_step)!r}",
        f"key={(float(key[0]), int(key[1]))!r}",
    ]
    return "\n".join(lines)


_TAIL_FIELDS = ("x0", "dx", "v0", "dv")


def save_tail_table(table: Any, key: str, folder: Path) -> Path:
    """Write a tail table under ``folder`` atomically, then bound the folder's size.

    Parameters
    ----------
    table : KTail
        The table (its ``from_step`` is not stored: the search sets it per problem).
    key : str
        Its key text (:func:`tail_table_key`).
    folder : pathlib.Path
        The tail tables' folder; created if missing.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    import io as _io

    from dma_opt.io import write_bytes_atomic

    buf = _io.BytesIO()
    np.savez(buf, key=np.array(key), version=np.array(TAIL_CACHE_VERSION),
             W=np.ascontiguousarray(table.W, dtype=np.float32),
             **{name: np.array(float(getattr(table, name))) for name in _TAIL_FIELDS})
    # no fsync: 30 MB flushed at once stalls the disk for other processes (a real-time loop's
    # log on the same machine), and a file a crash leaves damaged fails load_tail_table's checks
    # and is rebuilt
    path = write_bytes_atomic(_path_for(key, folder), buf.getvalue(), fsync=False)
    evict_tail_tables(folder, tail_cache_bytes(), keep=path)
    return path


def load_tail_table(key: str, folder: Path) -> Any | None:
    """Read the tail table stored for ``key``, or None if there is none or it cannot be trusted.

    A read refreshes the file's modification time (the folder's least-recently-used order).

    Parameters
    ----------
    key : str
        Key text (:func:`tail_table_key`).
    folder : pathlib.Path
        The tail tables' folder.

    Returns
    -------
    KTail or None
        The table (``from_step`` 0); None when the file is missing, unreadable, of another
        format version or key, or its values are not a float32 array of four dimensions with
        entries in ``[0, inf]`` (``inf``: no pattern is feasible from the cell) and ``W[0] = 0``.
    """
    from ._kernels_tail import KTail

    path = _path_for(key, folder)
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["version"]) != TAIL_CACHE_VERSION or str(z["key"]) != key:
                return None
            W = np.array(z["W"])
            vals = {name: float(z[name]) for name in _TAIL_FIELDS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    # one pass: a nan or a negative value fails W >= 0 (+inf, an infeasible cell, passes)
    if (W.dtype != np.float32 or W.ndim != 4 or min(W.shape) < 1 or not (W >= 0).all()
            or W[0].any()
            or not all(np.isfinite(v) for v in vals.values())
            or not (vals["dx"] > 0 and vals["dv"] > 0)):
        return None
    try:
        os.utime(path)
    except OSError:  # removed meanwhile by another process's eviction, or read-only: still valid
        pass
    return KTail(W, vals["x0"], vals["dx"], vals["v0"], vals["dv"], 0, True)


def evict_tail_tables(folder: Path, max_bytes: int, keep: Path | None = None) -> list[Path]:
    """Remove the least recently used tail tables until ``folder`` holds at most ``max_bytes``.

    Parameters
    ----------
    folder : pathlib.Path
        The tail tables' folder.
    max_bytes : int
        The bound.
    keep : pathlib.Path, optional
        A file never removed (the one just written), even if it alone exceeds the bound.

    Returns
    -------
    list of pathlib.Path
        The files removed, oldest first.  Files another process removes meanwhile are skipped.
    """
    entries = []
    for p in folder.glob("*.npz"):
        try:
            st = p.stat()
        except OSError:
            continue
        entries.append((st.st_mtime, p.name, p, st.st_size))
    entries.sort()
    total = sum(e[3] for e in entries)
    removed = []
    for _, _, p, size in entries:
        if total <= max_bytes:
            break
        if keep is not None and p == keep:
            continue
        try:
            p.unlink()
        except OSError:
            continue
        total -= size
        removed.append(p)
    return removed


def cached_tail_table(key: str, build: Callable[[], Any]) -> tuple[Any, str]:
    """The tail table for ``key`` from the disk cache, else ``build()`` stored for later processes.

    Parameters
    ----------
    key : str
        Key text (:func:`tail_table_key`).
    build : callable
        Builds the table when the cache has no trustworthy copy.

    Returns
    -------
    table : KTail
        The table.
    origin : {"disk", "built", "built-uncached"}
        Read from the cache; built and stored; built with the cache off or not writable.
    """
    return _cached(tail_cache_dir(), key, build, load_tail_table, save_tail_table,
                   lambda tab: True)
