"""Regenerate every file in ``results/`` (``make results``).

Each study module in :data:`STUDIES` has a ``main(out_dir: pathlib.Path) -> list[Path]`` that writes
its files under ``results/`` and returns their paths.  Run one with
``python -m dma_opt.studies.make_results NAME``.
"""

from __future__ import annotations

import importlib
import logging
import sys
import time
from pathlib import Path

# module name -> sub-folder of results/
STUDIES: dict[str, str] = {
    "paper_model": "model",
    "paper_baseline": "baseline",
    "paper_sim": "sim",
    "mpc_study": "mpc",
    "findings": "baseline",  # after paper_baseline: reads its metrics.csv, rewrites README.md
    "peer_study": "mpc",
    "hanging": "hanging",
    "hardware_study": "hardware",
    "sweeps": "studies",
}


def results_dir() -> Path:
    """The repository's ``results/`` folder (two levels above ``src/dma_opt``)."""
    return Path(__file__).resolve().parents[3] / "results"


def main(argv: list[str] | None = None) -> int:
    """Run all studies, or those named on the command line."""
    names = list(argv if argv is not None else sys.argv[1:]) or list(STUDIES)
    logging.basicConfig(level=logging.INFO, format="%(message)s")  # progress on stderr
    root = results_dir()
    for name in names:
        if name not in STUDIES:
            print(f"unknown study {name!r}; known: {', '.join(STUDIES)}", file=sys.stderr)
            return 2
        mod = importlib.import_module(f"dma_opt.studies.{name}")
        out = root / STUDIES[name]
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        files = mod.main(out)
        print(f"{name}: {len(files)} files in {time.perf_counter() - t0:.1f} s -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
