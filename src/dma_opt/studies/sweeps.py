"""The committed studies of ``results/studies/`` (``make results``): run each spec, write its report.

Every ``results/studies/<name>/spec.toml`` is run with the local engine (two worker processes,
or fewer on a smaller machine) into a store under ``out/studies/<name>/`` (not committed; a
second ``make results`` finds every run there and only rewrites the report), then
``results/studies/<name>/`` receives the study's ``runs.parquet`` and ``study.json`` (enough for
``dma-opt study report results/studies/<name>``) and ``report/`` (``report.md`` and figures, see
:mod:`dma_opt.studies.report`).  Run one: ``python -m dma_opt.studies.make_results sweeps``, or
``dma-opt study run results/studies/<name>/spec.toml --out DIR`` by hand.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

from dma_opt.studies.engine import run_study
from dma_opt.studies.report import write_report

logger = logging.getLogger(__name__)


def store_root(results: Path) -> Path:
    """Where the stores live: ``$DMA_OPT_STUDY_STORE`` or ``out/studies`` beside ``results/``.

    Parameters
    ----------
    results : pathlib.Path
        The ``results/studies`` folder.
    """
    env = os.environ.get("DMA_OPT_STUDY_STORE")
    return Path(env) if env else results.resolve().parent.parent / "out" / "studies"


def main(out_dir: Path) -> list[Path]:
    """Run every ``out_dir/*/spec.toml`` and write its results and report beside it.

    Parameters
    ----------
    out_dir : pathlib.Path
        The ``results/studies`` folder.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    out_dir = Path(out_dir)
    files: list[Path] = []
    workers = max(1, min(2, os.cpu_count() or 1))
    for spec in sorted(out_dir.glob("*/spec.toml")):
        name = spec.parent.name
        store = store_root(out_dir) / name
        o = run_study(spec, store, engine="local", workers=workers)
        logger.info("sweeps: %s: %d runs (%d now, %d failed) in %.0f s", name, o.n_runs, o.n_run,
                    o.n_failed, o.elapsed_s)
        for f in ("runs.parquet", "study.json"):
            tmp = spec.parent / f".{f}.tmp"
            shutil.copyfile(store / f, tmp)
            os.replace(tmp, spec.parent / f)
            files.append(spec.parent / f)
        files += write_report(store, spec.parent / "report")
    return files
