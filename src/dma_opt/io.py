"""Atomic file writes for every user-facing output (text, bytes, JSON, tables), strict JSON and
the one text encoding of patterns.

Each writer puts the content in a temporary file in the destination folder, flushes it to disk and
then renames it over the destination with :func:`os.replace`, which is atomic on POSIX and Windows
within one file system.  A crash, an exception or Ctrl-C part-way leaves either the previous file
or no file, never a partial one; the temporary file is removed.  Figures are saved the same way by
:func:`dma_opt.plots.save_figure`.

File modes follow the process umask, as with :func:`open`: ``0o666 & ~umask`` (``0o644`` under the
usual umask 022), not the ``0o600`` of :func:`tempfile.mkstemp`.

JSON is strict (RFC 8259): :func:`to_jsonable` turns NumPy scalars and arrays into Python
numbers and lists and every non-finite float (NaN, +-inf) into ``null``, and the writers call
:func:`json.dumps` with ``allow_nan=False``, so no file or printed object holds ``NaN`` or
``Infinity``.

Patterns are written one way everywhere (tables, JSON, messages): the counts of a chain joined
by commas, ``"4,0,1,3"``, and the chains of an antagonistic pair joined by ``+``,
``"3,3+1,1"`` (:func:`format_pattern`); the command line reads the same syntax.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dma_opt.errors import ParameterError

__all__ = [
    "TABLE_FORMAT",
    "column_units",
    "dumps_json",
    "file_mode",
    "format_pattern",
    "load_lookup_table",
    "save_lookup_table",
    "to_jsonable",
    "write_bytes_atomic",
    "write_frame_atomic",
    "write_json_atomic",
    "write_text_atomic",
]

_UMASK_LOCK = threading.Lock()


def file_mode() -> int:
    """The mode a new file gets from :func:`open` under the current umask: ``0o666 & ~umask``.

    Returns
    -------
    int
        Permission bits, e.g. ``0o644`` under umask ``0o022``.
    """
    with _UMASK_LOCK:  # the umask can only be read by setting it; restore it at once
        mask = os.umask(0o022)
        os.umask(mask)
    return 0o666 & ~mask


TABLE_FORMAT = "dma_opt.lookup_table/1"
"""Format tag stored in every lookup-table file (:func:`save_lookup_table`)."""


def _write_atomic(path: str | os.PathLike[str], write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a fresh temporary file next to ``path``, then rename it to ``path``.

    Parameters
    ----------
    path : path-like
        Destination; its parent folders are created.
    write : callable
        Writes the whole content to the temporary path it is given (it may reopen the file).

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        os.chmod(tmp, file_mode())  # mkstemp makes 0o600; a result file follows the umask
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return p


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (temporary file in the same folder, then rename).

    Parameters
    ----------
    path : path-like
        Destination; its parent folders are created.
    text : str
        The whole content.

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    return _write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then rename).

    Parameters
    ----------
    path : path-like
        Destination; its parent folders are created.
    data : bytes
        The whole content.

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    return _write_atomic(path, lambda tmp: tmp.write_bytes(data))


def to_jsonable(obj: Any) -> Any:
    """``obj`` with every value made strict-JSON serialisable.

    Parameters
    ----------
    obj : object
        Nested dicts, lists, tuples, dataclasses, NumPy arrays and scalars, numbers, strings,
        booleans and None.

    Returns
    -------
    object
        The same structure of dicts (string keys), lists, ``int``, ``float`` (finite only),
        ``str``, ``bool`` and None: NumPy values become Python ones, dataclasses dicts, and a
        non-finite float (NaN, +-inf: a value that is missing or unbounded) becomes None.
        Other objects are left for ``json.dumps`` to reject.
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def dumps_json(obj: Any, *, indent: int | None = None,
               default: Callable[[Any], Any] | None = None) -> str:
    """Strict JSON text of ``obj`` (see :func:`to_jsonable`; never ``NaN`` or ``Infinity``).

    Parameters
    ----------
    obj : object
        The value to serialise.
    indent : int, optional
        Indentation of :func:`json.dumps` (None: one line).
    default : callable, optional
        Converter for objects :func:`to_jsonable` leaves alone (as in :func:`json.dumps`); its
        result is made strict as well.

    Returns
    -------
    str
        The JSON text.

    Raises
    ------
    TypeError
        A value cannot be serialised.
    """
    dflt = None if default is None else (lambda o: to_jsonable(default(o)))
    return json.dumps(to_jsonable(obj), indent=indent, default=dflt, allow_nan=False)


def write_json_atomic(
    obj: Any,
    path: str | os.PathLike[str],
    *,
    indent: int | None = 2,
    default: Callable[[Any], Any] | None = None,
) -> Path:
    """Serialise ``obj`` as strict JSON (:func:`dumps_json`) and write it to ``path`` atomically.

    The object is serialised completely before the file is touched, so an unserialisable value
    raises ``TypeError`` and leaves ``path`` as it was.  A trailing newline is added.

    Parameters
    ----------
    obj : object
        The value; non-finite floats are written as ``null``.
    path : path-like
        Destination.
    indent : int, optional
        Indentation (default 2; None: one line).
    default : callable, optional
        Converter for other objects, as in :func:`json.dumps`.

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    text = dumps_json(obj, indent=indent, default=default) + "\n"
    return write_text_atomic(path, text)


def format_pattern(pattern: Any) -> str:
    """The one text form of a pattern: ``"4,0,1,3"``; several chains ``"3,3+1,1"``.

    Parameters
    ----------
    pattern : array_like or tuple of array_like
        Counts of one chain (shape (P,)), a tuple or list of such (one per chain), or an array of
        shape (n_chains, P).

    Returns
    -------
    str
        Counts joined by ``,``, chains joined by ``+``.  :func:`dma_opt.model.parse_pattern`
        reads one chain back; the command line reads the ``+`` form.
    """
    if isinstance(pattern, (tuple, list)) and pattern and np.ndim(pattern[0]) >= 1:
        return "+".join(format_pattern(p) for p in pattern)
    arr = np.asarray(pattern)
    if arr.ndim == 2:
        return "+".join(format_pattern(row) for row in arr)
    return ",".join(str(int(v)) for v in arr.ravel())


def write_frame_atomic(
    df: Any,
    path: str | os.PathLike[str],
    fmt: Literal["csv", "parquet"] = "csv",
    *,
    index: bool = False,
    float_format: str | None = None,
) -> Path:
    """Write a pandas DataFrame to ``path`` atomically as CSV or Parquet.

    Parameters
    ----------
    df : pandas.DataFrame
        The table.
    path : path-like
        Destination.
    fmt : {"csv", "parquet"}
        File format (``DataFrame.to_csv`` or ``DataFrame.to_parquet``).
    index : bool
        Write the row index (default no).
    float_format : str, optional
        ``float_format`` of ``to_csv``; only with ``fmt="csv"``.

    Returns
    -------
    pathlib.Path
        The destination path.

    Raises
    ------
    ParameterError
        ``fmt`` is not "csv" or "parquet", or ``float_format`` is given for Parquet.
    """
    if fmt == "csv":
        return _write_atomic(path, lambda tmp: df.to_csv(tmp, index=index, float_format=float_format))
    if fmt == "parquet":
        if float_format is not None:
            raise ParameterError(f"write_frame_atomic: float_format applies to csv only, got fmt={fmt!r}")
        return _write_atomic(path, lambda tmp: df.to_parquet(tmp, index=index))
    raise ParameterError(f"write_frame_atomic: fmt must be 'csv' or 'parquet', got {fmt!r}")


_UNIT_EXACT = {"t": "s", "x": "m", "v": "m_s", "d": "N", "x0": "m", "v0": "m_s",
               "measured_velocity": "m_s", "wall_time": "s", "solve_time_s": None,
               "x_hat": "m", "v_hat": "m_s", "d_hat": "N", "x_pred": "m", "v_pred": "m_s",
               "reference": "m", "motor_position": "m", "command": "N", "force": "N",
               "error": "N"}
_UNIT_PREFIX = (("force_", "N"), ("energy_", "J"), ("work_", "J"))


def column_units(df: Any) -> Any:
    """``df`` with the unit appended to every column that has one: ``x`` -> ``x_m``.

    Time ``_s``, lengths ``_m``, velocities ``_m_s``, forces ``_N``, energies and work ``_J``;
    counts, patterns, classes and text are unitless and keep their names, and a name that already
    ends in its unit is left alone.  Every table the command line and
    :meth:`dma_opt.loop.ClosedLoopResult.save` write goes through this, so a file's columns say
    their units; the in-memory frames keep the short names.

    Parameters
    ----------
    df : pandas.DataFrame
        The table.

    Returns
    -------
    pandas.DataFrame
        A renamed copy.
    """
    ren = {}
    for c in df.columns:
        unit = _UNIT_EXACT.get(c)
        if unit is None:
            unit = next((u for pre, u in _UNIT_PREFIX if str(c).startswith(pre)), None)
        if unit and not str(c).endswith(f"_{unit}"):
            ren[c] = f"{c}_{unit}"
    return df.rename(columns=ren)


# --- lookup tables (Method II quantizer) -----------------------------------------------------
def save_lookup_table(table: Any, path: str | os.PathLike[str]) -> Path:
    """Write a :class:`~dma_opt.control.quantize.LookupTable` as an ``.npz`` (no pickle).

    The file holds the arrays ``patterns``, ``grid``, ``forces``, ``ultimate_length`` and
    ``meta``, a JSON text ``{"format": TABLE_FORMAT, "config": <the actuator>}``; it is written
    atomically (never a partial table).  A path without the ``.npz`` suffix gets it.

    Parameters
    ----------
    table : LookupTable
        The table to write.
    path : path-like
        Destination file.

    Returns
    -------
    pathlib.Path
        The path written.
    """
    import io

    p = Path(path)
    if p.suffix != ".npz":
        p = p.with_suffix(".npz")
    meta = json.dumps({"format": TABLE_FORMAT, "config": table.config})
    buf = io.BytesIO()  # whole file in memory, then an atomic write
    np.savez_compressed(
        buf, patterns=table.patterns, grid=table.grid, forces=table.forces,
        ultimate_length=table.ultimate_length, meta=np.array(meta),
    )
    return write_bytes_atomic(p, buf.getvalue())


def load_lookup_table(path: str | os.PathLike[str], chain: Any) -> Any:
    """Read a table written by :func:`save_lookup_table` and check it belongs to ``chain``.

    Parameters
    ----------
    path : path-like
        The ``.npz`` file.
    chain : Chain
        The actuator the table must have been built for.

    Raises
    ------
    TableMismatchError
        If it was built for another actuator.
    ParameterError
        If the file is not a lookup table.
    """
    from dma_opt.control.quantize import LookupTable

    p = Path(path)
    with np.load(p, allow_pickle=False) as z:
        try:
            meta = json.loads(str(z["meta"]))
            tab = LookupTable(z["patterns"].astype(np.int64), z["grid"].astype(float),
                              z["forces"].astype(float), z["ultimate_length"].astype(float),
                              meta["config"])
        except KeyError as exc:
            raise ParameterError(f"{p} is not a dma_opt lookup table (missing {exc})") from None
    if meta.get("format") != TABLE_FORMAT:
        raise ParameterError(f"{p}: format {meta.get('format')!r} but {TABLE_FORMAT!r} was expected")
    tab.check(chain)
    return tab
