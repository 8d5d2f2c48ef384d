"""Benchmark: wall time of ``dma-opt mpc step`` with and without the on-disk table caches.

    .venv/bin/python benchmarks/bench_cache.py [--repeat 3] [--out results/mpc/bench_cache.md]

Each row runs the command ``dma-opt mpc step --x0 0.095 --json`` (default actuator, horizon 10,
dwell 3) as a fresh process, as a user does, and reports the wall time of the whole process; two
rows run it with ``--server`` (the resident server, ``dma-opt serve``).
The baseline is the same command with the disk cache switched off (``DMA_OPT_CACHE=off``: the
12,285 cut LPs are solved and the tail value tables built in every process, as before the cache
existed), measured in the same run; one more row keeps the cut tables on disk but builds the tail
tables in every process (``DMA_OPT_TAIL_CACHE_MB=0``, as before their disk cache).  The numba kernels are compiled before the first row (their own on-disk cache), so every row
pays only loading them.  A second table times the cache read alone, in this process.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CMD = [sys.executable, "-m", "dma_opt", "mpc", "step", "--x0", "0.095", "--json", "--quiet"]


def _wall(env: dict[str, str], cmd: list[str] = CMD) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=600)
    return time.perf_counter() - t0


# the floors under any ``mpc step`` process: the interpreter with NumPy, and a process that
# calls one trivial cached numba function (numba's import and its first-dispatch set-up, which
# every process that runs a compiled kernel pays whatever the kernel)
_NUMBA_FLOOR = (
    "import numba, sys\n"
    "sys.path.insert(0, {d!r})\n"
    "import _floor_kernel\n"
    "_floor_kernel.f(1.0)\n"
)
_FLOOR_KERNEL = "import numba as nb\n@nb.njit(cache=True)\ndef f(x):\n    return x + 1.0\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per row")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "mpc" / "bench_cache.md")
    args = ap.parse_args()
    base_env = dict(os.environ)
    base_env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + base_env.get("PYTHONPATH", "")
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="dma_opt_bench_cache_") as tmp:
        warm_env = dict(base_env, DMA_OPT_CACHE_DIR=tmp)
        off_env = dict(base_env, DMA_OPT_CACHE="off")
        _wall(dict(off_env))  # compile / load the numba kernels once, outside every row
        rows = []
        off = [_wall(off_env) for _ in range(args.repeat)]
        rows.append(("disk cache off (baseline: tables built in every process)", off))
        first = [_wall(warm_env)]
        rows.append(("cache empty (first run: builds and stores the tables)", first))
        warm = [_wall(warm_env) for _ in range(args.repeat)]
        rows.append(("cache filled (every later run)", warm))
        tail_off = [_wall(dict(warm_env, DMA_OPT_TAIL_CACHE_MB="0")) for _ in range(args.repeat)]
        rows.append(("cut tables from the cache, tail tables built (`DMA_OPT_TAIL_CACHE_MB=0`)",
                     tail_off))
        # the resident server (``--server``): the first call starts it, later calls use it
        srv_env = dict(warm_env, DMA_OPT_SERVER_DIR=str(Path(tmp) / "srv"))
        srv_cmd = CMD + ["--server"]
        try:
            rows.append(("`--server`, first call (starts the resident server)",
                         [_wall(srv_env, srv_cmd)]))
            rows.append(("`--server`, every later call (the resident server answers)",
                         [_wall(srv_env, srv_cmd) for _ in range(args.repeat)]))
        finally:
            subprocess.run([sys.executable, "-m", "dma_opt", "serve", "--stop"], env=srv_env,
                           capture_output=True, timeout=60, check=False)
        kdir = Path(tmp) / "floor"
        kdir.mkdir()
        (kdir / "_floor_kernel.py").write_text(_FLOOR_KERNEL)
        numba_cmd = [sys.executable, "-c", _NUMBA_FLOOR.format(d=str(kdir))]
        _wall(base_env, numba_cmd)  # compile and cache the trivial kernel
        floors = [
            ("floor: `python -c 'import numpy'`",
             [_wall(base_env, [sys.executable, "-c", "import numpy"])
              for _ in range(args.repeat)]),
            ("floor: one trivial cached numba function (numba start-up)",
             [_wall(base_env, numba_cmd) for _ in range(args.repeat)]),
            ("floor: `dma-opt --version` (the CLI's imports)",
             [_wall(base_env, [sys.executable, "-m", "dma_opt", "--version"])
              for _ in range(args.repeat)]),
        ]
        rows += floors
        # the read alone, in this process
        sys.path.insert(0, str(ROOT / "src"))
        os.environ["DMA_OPT_CACHE_DIR"] = tmp
        from dma_opt.config import default_config
        from dma_opt.control.mpc.cache import cache_dir, cut_table_key, load_cut_table
        from dma_opt.control.mpc.search import SearchSolver
        from dma_opt.model.prediction import PredictionModel

        cfg = default_config()
        model = PredictionModel(cfg.chains(), cfg.load(), cfg.plant.control_period)
        solver = SearchSolver(model, cfg.mpc)
        key = cut_table_key(model, cfg.mpc, solver._pats, solver._grid,
                            (cfg.mpc.reference, cfg.mpc.reference))
        reads = []
        for _ in range(5):
            t0 = time.perf_counter()
            tab = load_cut_table(key, cache_dir())
            reads.append(time.perf_counter() - t0)
        assert tab is not None, "the table the command stored is not found under its key"
        size = sum(f.stat().st_size for f in cache_dir().glob("*.npz"))
        from dma_opt.control.mpc import search as search_mod

        tail_reads = []
        for _ in range(5):
            search_mod._TAIL_CACHE.clear()
            solver._tails.clear()
            t0 = time.perf_counter()
            solver.prepare_tail(cfg.mpc.reference, 0.0)
            tail_reads.append(time.perf_counter() - t0)
            assert solver.tail_origin == "disk", "the tail table the command stored is not read"
        tail_size = sum(f.stat().st_size for f in (cache_dir().parent / "tails-v1").glob("*.npz"))
    load1 = os.getloadavg()
    lines = [
        "# `dma-opt mpc step` with and without the on-disk table caches and the resident server",
        "",
        (f"Generated by `python benchmarks/bench_cache.py --repeat {args.repeat}` on "
        f"{platform.node()} ({platform.machine()}, Python {platform.python_version()}); load "
        f"average {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f} before and "
        f"{load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f} after (1/5/15 min; the machine is "
        "shared, so absolute times vary with it).  Command: `dma-opt mpc step --x0 0.095 "
        "--json` (default actuator, horizon 10, dwell 3), each a fresh process; wall time of "
        "the whole process (imports, kernel loading, tables, solve)."),
        "",
        "| run | processes | median wall s | min s | max s |",
        "|---|---|---|---|---|",
    ]
    for name, ts in rows:
        lines.append(f"| {name} | {len(ts)} | {statistics.median(ts):.2f} | {min(ts):.2f} | "
                     f"{max(ts):.2f} |")
    base = statistics.median(off)
    lines += [
        "",
        (f"Speed-up of a later run over the baseline: {base / statistics.median(warm):.1f}x.  "
        f"Reading the stored table alone: median {statistics.median(reads) * 1e3:.1f} ms "
        f"({size / 1e6:.2f} MB on disk, {tab.n_lp} LPs' cuts); reading the tail table "
        f"(reference, no disturbance): median {statistics.median(tail_reads) * 1e3:.1f} ms "
        f"({tail_size / 1e6:.1f} MB of tail tables on disk after the runs).  What remains of a later run is "
        "Python, NumPy and numba start-up and loading the compiled kernels: the floor rows "
        "measure the first two in the same run.  With `--server` a resident process (`dma-opt "
        "serve`) that has all of it loaded runs the command: a later call pays the "
        "interpreter's start-up, one round trip on a Unix socket and the solve."),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    from dma_opt.io import write_text_atomic

    write_text_atomic(args.out, text)


if __name__ == "__main__":
    main()
