"""The results store of a study: Parquet files in one folder, resumable and safe against SIGKILL.

Layout of a store ``DIR``::

    DIR/spec.toml                       the spec as written (when it came from a file)
    DIR/study.json                      the spec resolved: axes, scenarios, controllers, run ids
    DIR/configs/<config_hash>.toml      every resolved configuration of the study
    DIR/runs/<run_id>.parquet           one row per finished run (ok or error)
    DIR/steps/run_id=<run_id>/part-0.parquet   the per-step table of a run (a partitioned dataset)
    DIR/runs.parquet                    the rows of the spec's runs in spec order (consolidated)

Every file is written atomically (:mod:`dma_opt.io`: a temporary file in the same folder, then
:func:`os.replace`), and a run's step table is written before its row: a run is finished exactly
when ``runs/<run_id>.parquet`` exists.  A process killed at any instant (SIGKILL included) leaves
finished runs intact, loses the runs in flight, and at worst a hidden ``.*.tmp`` file, removed
at the next open.  Only the process that runs the study writes (workers send results back), and
an exclusive lock on ``DIR/.lock`` keeps a second ``study run`` on the same folder out.

A store is resumable, so it is not an output folder that appears whole (it has no
``manifest.json``, and no other command's ``--out`` replaces it); it is opened only when it is
new, empty, or a study store already (it holds ``study.json``), never in a folder of other files.

Running a spec again skips every run whose id is in ``runs/`` (the id is a content hash: an
extended grid reuses the runs it shares with the old one); ``runs.parquet`` always holds the rows
of the current spec's runs that are finished.

Read it with pandas: ``pd.read_parquet(DIR / "runs.parquet")`` and
``pd.read_parquet(DIR / "steps", filters=[("run_id", "=", rid)])``, or :func:`load_runs` and
:func:`load_steps`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Self

from dma_opt.errors import ConfigError, DmaOptError, require
from dma_opt.io import write_frame_atomic, write_json_atomic, write_table_atomic, write_text_atomic

__all__ = ["StoreError", "StudyStore", "load_runs", "load_steps", "load_study"]


class StoreError(DmaOptError, OSError):
    """The store folder cannot be used (locked by another run, not a study store)."""


def _pd():
    require("pyarrow", "parquet", "the study store (Parquet)")
    import pandas as pd

    return pd


class StudyStore:
    """A study's results folder (see the module docstring); use :meth:`open` as a context.

    Parameters
    ----------
    path : pathlib.Path
        The folder.
    run_ids : list of str
        The current spec's runs, in order (what :meth:`consolidate` writes).
    """

    def __init__(self, path: Path, run_ids: list[str]) -> None:
        self.path = Path(path)
        self.run_ids = run_ids
        self._lock_fh: Any = None
        self._rows: dict[str, dict[str, Any]] = {}  # run_id -> its row, written here
        self.replaced: tuple[int, int] | None = None
        """When the folder held another spec of the study: (its runs, runs shared with this one)."""

    # --- opening ------------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | os.PathLike[str], spec, runs) -> StudyStore:
        """Create or reopen the store for ``spec`` (writing spec, study.json and configurations).

        Parameters
        ----------
        path : path-like
            The folder (created).
        spec : StudySpec
            The study.
        runs : list of RunSpec
            Its runs (``spec.runs()``).

        Raises
        ------
        StoreError
            ``path`` is a file, or another process holds the folder's lock.
        """
        from dma_opt.config import dumps_toml

        _pd()
        p = Path(path)
        if p.exists() and not p.is_dir():
            raise StoreError(f"--out {str(p)!r} exists and is not a folder")
        if p.is_dir() and not (p / "study.json").is_file():
            foreign = [e.name for e in p.iterdir() if not e.name.startswith(".")]
            if foreign:
                raise StoreError(
                    f"--out {str(p)!r} already holds {len(foreign)} file(s) and is not a study "
                    f"store (no study.json; e.g. {min(foreign)!r}); give a new or empty "
                    "folder, or an earlier study's folder to resume it")
        p.mkdir(parents=True, exist_ok=True)
        store = cls(p, [r.run_id for r in runs])
        store._lock()
        try:
            old = p / "study.json"
            if old.is_file():
                try:
                    old_info = json.loads(old.read_text())
                except (OSError, ValueError):
                    old_info = {}
                old_name = old_info.get("name")
                old_ids = [r.get("run_id") for r in old_info.get("runs", [])]
                if old_ids != store.run_ids:
                    store.replaced = (len(old_ids), len(set(old_ids) & set(store.run_ids)))
                if old_name is not None and old_name != spec.name:
                    raise StoreError(
                        f"--out {str(p)!r} holds the study {old_name!r}, not {spec.name!r}; a "
                        "store holds one study (the same study with an extended grid resumes "
                        "it): give another --out")
            for sub in ("runs", "steps", "configs"):
                (p / sub).mkdir(exist_ok=True)
            store._clean_tmp()
            if spec.text:
                write_text_atomic(p / "spec.toml", spec.text)
            info = spec.to_dict()
            info["runs"] = [{"run_id": r.run_id, "point": r.point, "scenario": r.scenario.name,
                             "controller": r.controller.name, "repeat": r.repeat,
                             "seed": str(r.seed), "config_hash": r.config_hash} for r in runs]
            write_json_atomic(info, p / "study.json", default=str)
            seen = set()
            for r in runs:
                if r.config_hash not in seen:
                    seen.add(r.config_hash)
                    f = p / "configs" / f"{r.config_hash}.toml"
                    if not f.exists():
                        write_text_atomic(f, dumps_toml(r.config))
        except BaseException:
            store.close()
            raise
        return store

    def _lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows: no advisory lock
            return
        fh = open(self.path / ".lock", "a+")  # noqa: SIM115 - held until close()
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            raise StoreError(f"{self.path} is in use by another 'study run' (its .lock is held); "
                             "wait for it or use another --out") from None
        self._lock_fh = fh

    def close(self) -> None:
        """Release the lock."""
        if self._lock_fh is not None:
            self._lock_fh.close()
            self._lock_fh = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _clean_tmp(self) -> None:
        for sub in ("runs", "steps", "configs", "."):
            for f in (self.path / sub).rglob(".*.tmp"):
                f.unlink(missing_ok=True)

    # --- runs ---------------------------------------------------------------------------------
    def statuses(self) -> dict[str, str]:
        """``run_id -> status`` of every finished run in the store (any spec)."""
        import pyarrow.parquet as pq

        out = {}
        for f in (self.path / "runs").glob("*.parquet"):
            try:
                t = pq.read_table(f, columns=["status"])
                out[f.stem] = str(t.column("status")[0].as_py())
            except Exception:  # noqa: BLE001 - an unreadable row counts as not finished
                f.unlink(missing_ok=True)
        return out

    def write(self, result) -> None:
        """Store one run: its step table first, then its row (which marks it finished).

        The row is written with pyarrow straight from its dict (a third of the time of a
        one-row DataFrame through pandas, in the study process that the workers share the
        machine with), and the dict is kept for :meth:`consolidate` (a dict, not the one-row
        table: about 50 KB of memory a row, 500 MB for a study of 10,000 runs).

        Parameters
        ----------
        result : RunResult
            What the worker sent back.
        """
        import pyarrow as pa

        rid = result.run_id
        if result.steps is not None:
            write_frame_atomic(result.steps, self.path / "steps" / f"run_id={rid}" /
                               "part-0.parquet", "parquet")
        write_table_atomic(pa.Table.from_pylist([result.row]),
                           self.path / "runs" / f"{rid}.parquet")
        self._rows[rid] = result.row

    def consolidate(self):
        """Write ``runs.parquet``: the finished runs of the current spec, in spec order.

        The rows this process wrote come from memory (each consecutive stretch of them one
        table, its columns the union of their keys in order of appearance), the others
        (finished before a resume) from their files; the columns are unified by name as
        :func:`pandas.concat` does (a column missing from a row is null there, an integer
        column with nulls becomes float), and the file read back equals the one the rows
        read with pandas and concatenated give.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        pd = _pd()
        tables: list[Any] = []
        stretch: list[dict[str, Any]] = []

        def flush() -> None:
            if stretch:
                names = list(dict.fromkeys(k for row in stretch for k in row))
                tables.append(pa.Table.from_pydict({k: [row.get(k) for row in stretch]
                                                    for k in names}))
                stretch.clear()

        for rid in self.run_ids:
            row = self._rows.get(rid)
            if row is not None:
                stretch.append(row)
                continue
            f = self.path / "runs" / f"{rid}.parquet"
            if f.exists():
                flush()
                tables.append(pq.read_table(f).replace_schema_metadata(None))  # no pandas index
        flush()
        if tables:
            df = pa.concat_tables(tables, promote_options="permissive").to_pandas()
        else:
            df = pd.DataFrame({"run_id": [], "status": []})
        write_frame_atomic(df, self.path / "runs.parquet", "parquet")
        return df


def _check_store(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    if not (p / "study.json").is_file():
        raise ConfigError(f"{str(p)!r} is not a study store (no study.json); run "
                          "'dma-opt study run SPEC --out DIR' first")
    return p


def load_study(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The resolved spec of a store (``study.json``).

    Parameters
    ----------
    path : path-like
        The study's results folder.
    """
    return json.loads((_check_store(path) / "study.json").read_text(encoding="utf-8"))


def load_runs(path: str | os.PathLike[str]):
    """The results table of a store (``runs.parquet``), one row per finished run.

    Parameters
    ----------
    path : path-like
        The study's results folder.
    """
    pd = _pd()
    p = _check_store(path)
    f = p / "runs.parquet"
    if not f.is_file():
        raise ConfigError(f"{p}: no runs.parquet yet; the study has not finished a run")
    return pd.read_parquet(f)


def load_steps(path: str | os.PathLike[str], run_id: str | None = None):
    """The per-step table of one run (or of every run), with a ``run_id`` column.

    Parameters
    ----------
    path : path-like
        The study's results folder.
    run_id : str, optional
        One run (default: every run with a step table).
    """
    pd = _pd()
    p = _check_store(path) / "steps"
    if run_id is not None:
        f = p / f"run_id={run_id}" / "part-0.parquet"
        if not f.is_file():
            raise ConfigError(f"{p}: no step table for run {run_id!r}")
        df = pd.read_parquet(f)
        df.insert(0, "run_id", run_id)
        return df
    frames = []
    for d in sorted(p.glob("run_id=*")):
        f = d / "part-0.parquet"
        if f.is_file():
            df = pd.read_parquet(f)
            df.insert(0, "run_id", d.name.partition("=")[2])
            frames.append(df)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
