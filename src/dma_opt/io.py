"""Atomic file writes for every user-facing output (text, bytes, JSON, tables), strict JSON,
the one text encoding of patterns, and whole output folders (:class:`OutputFolder`: a set of
files that appears together or not at all).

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
from typing import Any, Literal, Self

import numpy as np

from dma_opt.errors import ParameterError

__all__ = [
    "MANIFEST",
    "TABLE_FORMAT",
    "OutputFolder",
    "check_input_file",
    "check_output_folder",
    "column_units",
    "dumps_json",
    "file_mode",
    "format_pattern",
    "load_lookup_table",
    "save_lookup_table",
    "to_jsonable",
    "verify_output_folder",
    "write_bytes_atomic",
    "write_frame_atomic",
    "write_json_atomic",
    "write_table_atomic",
    "write_text_atomic",
]

_UMASK_LOCK = threading.Lock()


def check_input_file(path: str | os.PathLike[str], what: str,
                     error: type[Exception] = ParameterError) -> Path:
    """``path`` as a :class:`~pathlib.Path` if it names a readable file, else one clear error.

    Parameters
    ----------
    path : path-like
        What the user gave.
    what : str
        How to name it in the message (``"config file"``, ``"--table file"``).
    error : type
        The exception to raise (a :class:`dma_opt.errors.DmaOptError` subclass).

    Returns
    -------
    pathlib.Path

    Raises
    ------
    error
        It does not exist, is a folder, or cannot be read.
    """
    p = Path(path)
    if p.is_dir():
        raise error(f"{what} {str(p)!r} is a folder; give the file itself")
    if not p.exists():
        raise error(f"{what} {str(p)!r} does not exist")
    if not p.is_file():
        raise error(f"{what} {str(p)!r} is not a regular file")
    if not os.access(p, os.R_OK):
        raise error(f"{what} {str(p)!r} cannot be read (permission denied)")
    return p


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


def _write_atomic(path: str | os.PathLike[str], write: Callable[[Path], None],
                  fsync: bool = True) -> Path:
    """Call ``write(tmp)`` on a fresh temporary file next to ``path``, then rename it to ``path``.

    Parameters
    ----------
    path : path-like
        Destination; its parent folders are created.
    write : callable
        Writes the whole content to the temporary path it is given (it may reopen the file).
    fsync : bool
        Flush the file to the disk before the rename (default): it then survives a power cut
        as well as a crash.  False for a cache file, which a reader validates and rebuilds.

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
        if fsync:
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


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then rename).

    Parameters
    ----------
    path : path-like
        Destination; its parent folders are created.
    data : bytes
        The whole content.
    fsync : bool
        Flush to the disk before the rename (default; see :func:`_write_atomic`).

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    return _write_atomic(path, lambda tmp: tmp.write_bytes(data), fsync)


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


def write_table_atomic(table: Any, path: str | os.PathLike[str]) -> Path:
    """Write a pyarrow Table to ``path`` atomically as Parquet (no pandas in between).

    Parameters
    ----------
    table : pyarrow.Table
        The table.
    path : path-like
        Destination.

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    import pyarrow.parquet as pq

    return _write_atomic(path, lambda tmp: pq.write_table(table, tmp))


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


# units of the scalar results the command line prints and writes to JSON (metrics, designs)
_KEY_UNITS = {"reference": "m", "duration": "s", "window": "s", "radius": "m",
              "position_radius": "m", "offset": "m", "limit_cycle_amplitude": "m",
              "settling_time": "s", "band": "m", "final_centre": "m",
              "settling_time_neighbourhood": "s", "coil_on_time": "s",
              "energy_electrical": "J", "switch_work": "J", "x0": "m", "v0": "m_s",
              "disturbance": "N", "nominal_stiffness": "N_m", "stiffness": "N_m",
              "force": "N", "x_final": "m", "unit_lengths": "m", "critical_lengths": "m",
              "ultimate_length": "m"}


def keys_with_units(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` with the unit appended to every key that has one: ``radius`` -> ``radius_m``.

    The JSON counterpart of :func:`column_units`, for the scalar results the command line
    prints and writes (``metrics.json``): lengths ``_m``, times ``_s``, forces ``_N``,
    stiffnesses ``_N_m``, energies ``_J``; counts (``toggles``, ``pullouts``), rates whose name
    says the unit (``toggles_per_second``) and fractions keep their names, and a key that
    already ends in its unit is left alone.  Nested dicts are renamed the same way.

    Parameters
    ----------
    d : dict
        A result, e.g. :meth:`dma_opt.control.metrics.TrajectoryMetrics.to_dict`.

    Returns
    -------
    dict
        A renamed copy (the values are the same objects).
    """
    out: dict[str, Any] = {}
    for k, v in d.items():
        unit = _KEY_UNITS.get(k) or _UNIT_EXACT.get(k)
        if unit is None:
            unit = next((u for pre, u in _UNIT_PREFIX if str(k).startswith(pre)), None)
        key = f"{k}_{unit}" if unit and not str(k).endswith(f"_{unit}") else k
        out[key] = keys_with_units(v) if isinstance(v, dict) else v
    return out


# --- whole output folders -----------------------------------------------------------------------
MANIFEST = "manifest.json"
"""Name of the file an :class:`OutputFolder` writes last: the list of the folder's files."""

_LIVE: set[Path] = set()  # temporary folders of this process, removed on an emergency exit


def live_temporaries() -> list[Path]:
    """Temporary output folders this process is writing (for a last-moment cleanup)."""
    return sorted(_LIVE)


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - another user's process
        return True
    return True


def check_output_folder(path: str | os.PathLike[str] | None, option: str = "--out") -> Path:
    """Check, before any work, that ``path`` can become a whole output folder.

    The folder must be new, empty, or an earlier output of dma_opt (it holds a ``manifest.json``),
    so that replacing it never deletes anything else; its parent must be a writable folder (or
    creatable).

    Parameters
    ----------
    path : path-like
        The folder the user asked for.
    option : str
        How the user named it (``"--out"``), for the message.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ParameterError
        Empty name, an existing file, a folder with other content, or an unwritable parent.
    """
    if path is None or str(path).strip() == "":
        raise ParameterError(f"{option} must name an output folder but is empty")
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ParameterError(f"{option} {str(p)!r} is an existing file, not a folder")
    if p.is_dir():
        try:
            entries = [e for e in p.iterdir() if not e.name.startswith(".")]
        except OSError as exc:
            raise ParameterError(f"{option} {str(p)!r} cannot be read: {exc.strerror}") from None
        if entries and not (p / MANIFEST).is_file():
            raise ParameterError(
                f"{option} {str(p)!r} already holds {len(entries)} file(s) that are not a dma_opt "
                f"output (no {MANIFEST}); give a new or empty folder so nothing is overwritten")
        if p.resolve() == Path.cwd().resolve() or p.resolve() == Path(p.resolve().anchor):
            raise ParameterError(f"{option} {str(p)!r} is the current or root folder; give a "
                                 "new folder for the outputs")
    parent = p.absolute().parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise ParameterError(f"{option} {str(p)!r}: cannot write in {str(probe)!r} "
                             "(not a writable folder)")
    return p


class OutputFolder:
    """Write a set of output files so that it appears as a whole or not at all.

    Inside the ``with`` block every file goes into a fresh hidden temporary folder next to the
    destination (``.NAME.tmp-PID-XXXX``).  On success a ``manifest.json`` listing every file with
    its size and SHA-256 is written last, and the temporary folder replaces the destination by
    renames (an earlier output there is moved aside first and then removed).  On an exception,
    Ctrl-C or SIGTERM the temporary folder is removed and the destination is untouched, so stale
    files of an earlier run are never mixed with new ones.  A ``SIGKILL`` can leave the hidden
    temporary folder (never a partial destination); the next run into the same place removes it.

    Parameters
    ----------
    path : path-like
        The destination folder (checked by :func:`check_output_folder`).
    option : str
        How the user named it, for messages.

    Examples
    --------
    >>> with OutputFolder("out/run") as out:          # doctest: +SKIP
    ...     write_text_atomic(out / "a.txt", "...")
    ...     files = [out.final(p) for p in written]
    """

    def __init__(self, path: str | os.PathLike[str], option: str = "--out") -> None:
        self.path = check_output_folder(path, option)
        self.option = option
        self.tmp: Path | None = None

    # --- use --------------------------------------------------------------------------------
    def __truediv__(self, name: str) -> Path:
        if self.tmp is None:
            raise ParameterError("OutputFolder: use it inside its with block")
        return self.tmp / name

    def final(self, p: str | os.PathLike[str]) -> Path:
        """Where a file written under the temporary folder will be once committed.

        Parameters
        ----------
        p : path-like
            A path inside the temporary folder.

        Returns
        -------
        pathlib.Path
        """
        q = Path(p)
        if self.tmp is not None:
            try:
                return self.path / q.relative_to(self.tmp)
            except ValueError:
                return q
        return q

    def _clear_stale(self) -> None:
        parent = self.path.absolute().parent
        if not parent.is_dir():
            return
        prefix = f".{self.path.name}."
        import shutil

        for e in parent.iterdir():
            if not (e.name.startswith(prefix) and e.is_dir()):
                continue
            rest = e.name[len(prefix):]
            kind, _, tail = rest.partition("-")
            if kind not in ("tmp", "old"):
                continue
            pid = tail.split("-", 1)[0]
            if pid.isdigit() and not _pid_alive(int(pid)):
                shutil.rmtree(e, ignore_errors=True)

    def __enter__(self) -> Self:
        parent = self.path.absolute().parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self._clear_stale()
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.tmp-{os.getpid()}-",
                                             dir=parent))
        except OSError as exc:  # a folder that refuses new entries (/proc, a read-only mount)
            raise ParameterError(f"{self.option} {str(self.path)!r}: nothing can be written in "
                                 f"{str(parent)!r} ({exc.strerror or exc})") from None
        _LIVE.add(self.tmp)
        return self

    def _manifest(self) -> dict[str, Any]:
        import hashlib

        if self.tmp is None:
            raise ParameterError("OutputFolder: nothing to list outside its with block")
        files = []
        for f in sorted(self.tmp.rglob("*")):
            if f.is_file() and f.name != MANIFEST and not f.name.endswith(".tmp"):
                h = hashlib.sha256(f.read_bytes()).hexdigest()
                files.append({"path": f.relative_to(self.tmp).as_posix(),
                              "bytes": f.stat().st_size, "sha256": h})
        return {"complete": True, "files": files}

    def commit(self) -> Path:
        """Write the manifest and move the folder into place (called by a clean exit)."""
        import shutil

        from dma_opt import interrupt

        if self.tmp is None:
            raise ParameterError("OutputFolder: commit() outside its with block, or twice")
        write_json_atomic(self._manifest(), self.tmp / MANIFEST)
        with interrupt.deferred():  # a signal now waits until the folder is in place
            old = None
            if self.path.exists():
                old = self.path.absolute().parent / f".{self.path.name}.old-{os.getpid()}-" \
                    f"{os.urandom(4).hex()}"
                os.replace(self.path, old)
            os.replace(self.tmp, self.path)
            _LIVE.discard(self.tmp)
            self.tmp = None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.path

    def discard(self) -> None:
        """Remove the temporary folder (called on an exception)."""
        import shutil

        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            _LIVE.discard(self.tmp)
            self.tmp = None

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()


def verify_output_folder(path: str | os.PathLike[str]) -> list[str]:
    """Problems of an output folder against its manifest (empty list: complete and unchanged).

    Parameters
    ----------
    path : path-like
        A folder written by :class:`OutputFolder`.

    Returns
    -------
    list of str
        One line per missing manifest, missing, changed or unlisted file.
    """
    import hashlib

    p = Path(path)
    m = p / MANIFEST
    if not m.is_file():
        return [f"{p}: no {MANIFEST} (not a complete dma_opt output)"]
    data = json.loads(m.read_text(encoding="utf-8"))
    listed = {f["path"]: f for f in data.get("files", [])}
    out = []
    for rel, f in listed.items():
        q = p / rel
        if not q.is_file():
            out.append(f"{rel}: missing")
        elif hashlib.sha256(q.read_bytes()).hexdigest() != f["sha256"]:
            out.append(f"{rel}: changed since it was written")
    for q in p.rglob("*"):
        rel = q.relative_to(p).as_posix()
        if q.is_file() and rel != MANIFEST and rel not in listed:
            out.append(f"{rel}: not listed in the manifest")
    return out


TABLE_FORMAT = "dma_opt.lookup_table/1"
"""Format tag stored in every lookup-table file (:func:`save_lookup_table`)."""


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
