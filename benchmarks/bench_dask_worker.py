"""Benchmark: the same closed-loop runs inside a local-pool worker and inside a Dask worker.

Run:  .venv/bin/python benchmarks/bench_dask_worker.py [--runs 8] [--repeats 2] [--label TEXT]
                                                        [--out results/studies/bench_dask_worker.md]

``bench_study.py`` found the study's runs about 1.8x slower per run inside a Dask worker than
inside a local-pool worker, with the engine's own work (start-up, pickling, the store) a few
percent.  This benchmark isolates where a run's time goes: one worker process of each kind runs
the same ``--runs`` closed-loop MPC runs of 1 s (the study benchmark's runs: horizon 10, the
default actuator), after one warm-up run, and reports per run

* the wall time,
* the CPU time of the thread that ran them (``time.thread_time``), and
* the difference, time the run's thread was not running: waiting for the GIL (a Dask worker's
  task runs in a thread beside the worker's event loop, which takes the GIL for heartbeats, its
  statistical profiler every 10 ms and the like) or for a CPU.

Rows, one after the other in one process, ``--repeats`` rounds: a local-pool worker (one spawned
process, the study engine's default), the same with the environment variable that Dask's nanny
sets for its workers (``MALLOC_TRIM_THRESHOLD_=65536``), a Dask ``LocalCluster`` worker with
Dask's defaults, the same with the worker's statistical profiler off
(``distributed.worker.profile.enabled``), and the worker the study engine starts
(:func:`dma_opt.studies.engine.local_cluster`: profiler off and the nanny's
``MALLOC_TRIM_THRESHOLD_`` removed).  Each row also counts the minor page faults of the worker
process per run (``getrusage``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r'''
import json, os, resource, sys, time
sys.path.insert(0, {bench!r})


def job(n):
    from bench_study import spec_dict
    from dma_opt.studies.engine import execute_runs
    from dma_opt.studies.spec import spec_from_dict

    runs = spec_from_dict(spec_dict(n, 1, 1.0)).runs()
    execute_runs(runs[:1])  # warm: imports, tables
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t0, c0 = time.perf_counter(), time.thread_time()
    execute_runs(runs)
    return ((time.perf_counter() - t0) / n, (time.thread_time() - c0) / n,
            (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / n)


if __name__ == "__main__":
    kind, n = sys.argv[1], int(sys.argv[2])
    if kind.startswith("pool"):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
            res = pool.submit(job, n).result()
    else:
        import dask
        import distributed

        from dma_opt.studies.engine import local_cluster

        dask.config.set({{"distributed.worker.profile.enabled": kind == "dask"}})
        if kind == "engine":  # what engine="dask" starts: profiler off, no MALLOC_TRIM_THRESHOLD_
            cl = local_cluster(1)
        else:
            cl = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                          dashboard_address=None,
                                          scheduler_kwargs={{"dashboard_address": ":0"}})
        with cl, distributed.Client(cl) as c:
            res = c.submit(job, n, pure=False).result()
    print(json.dumps(res))
'''

KINDS = (("pool", "local-pool worker"),
         ("pool-trim", "local-pool worker, MALLOC_TRIM_THRESHOLD_=65536 (the nanny's setting)"),
         ("dask", "Dask worker (defaults)"),
         ("dask-noprofile", "Dask worker, profiler off"),
         ("engine", "the study engine's Dask worker: profiler off, MALLOC_TRIM_THRESHOLD_ removed"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=8, help="timed runs per row and round")
    ap.add_argument("--repeats", type=int, default=2, help="rounds over the rows")
    ap.add_argument("--label", default="", help="a line under the title (what code was measured)")
    ap.add_argument("--out", default=str(ROOT / "results" / "studies" / "bench_dask_worker.md"))
    args = ap.parse_args(argv)
    try:
        import distributed  # noqa: F401
    except ImportError:
        print("bench_dask_worker: needs the cluster extra (pip install 'dma_opt[cluster]')",
              file=sys.stderr)
        return 3
    import tempfile

    load0 = os.getloadavg()
    res: dict[str, list[tuple[float, float, float]]] = {k: [] for k, _ in KINDS}
    with tempfile.TemporaryDirectory() as tmp:
        child = Path(tmp) / "child.py"
        child.write_text(_CHILD.format(bench=str(ROOT / "benchmarks")))
        env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep
                   + os.environ.get("PYTHONPATH", ""))
        env.pop("MALLOC_TRIM_THRESHOLD_", None)
        for _ in range(args.repeats):
            for kind, _name in KINDS:
                kenv = dict(env, MALLOC_TRIM_THRESHOLD_="65536") if kind == "pool-trim" else env
                p = subprocess.run([sys.executable, str(child), kind, str(args.runs)], env=kenv,
                                   capture_output=True, text=True, timeout=1800, check=True)
                res[kind].append(tuple(json.loads(p.stdout.strip().splitlines()[-1])))
                print(kind, res[kind][-1], file=sys.stderr, flush=True)
    load1 = os.getloadavg()
    lines = [
        "# Closed-loop runs inside a local-pool worker and inside a Dask worker", "",
        *([args.label, ""] if args.label else []),
        (f"`python benchmarks/bench_dask_worker.py --runs {args.runs} --repeats "
         f"{args.repeats}` on {platform.node()} ({os.cpu_count()} CPUs, Python "
         f"{platform.python_version()}); load average {load0[0]:.2f} / {load0[1]:.2f} / "
         f"{load0[2]:.2f} before, {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f} after.  "
         f"{args.runs} MPC runs of 1 s (horizon 10, default actuator) per row and round, after "
         "a warm-up run; medians over the rounds.  *Not running* = wall - the run thread's CPU "
         "time: waiting for the GIL or a CPU."), "",
        ("| worker | wall per run (ms) | run thread CPU per run (ms) | not running per run (ms) |"
         " minor page faults per run | wall vs local pool |"),
        "|---|---|---|---|---|---|",
    ]
    base = statistics.median(r[0] for r in res["pool"])
    for kind, name in KINDS:
        w = statistics.median(r[0] for r in res[kind])
        c = statistics.median(r[1] for r in res[kind])
        f = statistics.median(r[2] for r in res[kind])
        lines.append(f"| {name} | {w * 1e3:.0f} | {c * 1e3:.0f} | {(w - c) * 1e3:.0f} | "
                     f"{f:.0f} | {w / base:.2f}x |")
    text = "\n".join(lines) + "\n"
    print(text)
    from dma_opt.io import write_text_atomic

    write_text_atomic(args.out, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
