"""Atomic file writes for every user-facing output (text, bytes, JSON, tables).

Each writer puts the content in a temporary file in the destination folder, flushes it to disk and
then renames it over the destination with :func:`os.replace`, which is atomic on POSIX and Windows
within one file system.  A crash, an exception or Ctrl-C part-way leaves either the previous file
or no file, never a partial one; the temporary file is removed.  Figures are saved the same way by
:func:`dma_opt.plots.save_figure`.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from dma_opt.errors import ParameterError

__all__ = ["write_bytes_atomic", "write_frame_atomic", "write_json_atomic", "write_text_atomic"]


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
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return p


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (temporary file in the same folder, then rename)."""
    return _write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    return _write_atomic(path, lambda tmp: tmp.write_bytes(data))


def write_json_atomic(
    obj: Any,
    path: str | os.PathLike[str],
    *,
    indent: int | None = 2,
    default: Callable[[Any], Any] | None = None,
) -> Path:
    """Serialise ``obj`` with :func:`json.dumps` and write it to ``path`` atomically.

    The object is serialised completely before the file is touched, so an unserialisable value
    raises ``TypeError`` and leaves ``path`` as it was.  A trailing newline is added.
    """
    text = json.dumps(obj, indent=indent, default=default) + "\n"
    return write_text_atomic(path, text)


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
