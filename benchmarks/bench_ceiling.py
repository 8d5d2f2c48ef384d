"""Benchmark: the machine's own 2-process ceiling for the study benchmark's runs.

    .venv/bin/python benchmarks/bench_ceiling.py

The same 20 closed-loop MPC runs of ``bench_study.py`` (one warm-up run first) in one process,
then in two independent processes at once: no engine, no pickling, no store.  The throughput
ratio is the most any study engine can reach from 1 to 2 workers on this machine.  Prints one
line (its reading is in results/README.md, under bench_study.md).
"""
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

def child(n):
    from bench_study import spec_dict
    from dma_opt.studies.spec import spec_from_dict
    from dma_opt.studies.engine import execute_run
    spec = spec_from_dict(spec_dict(n, 1, 2.5))
    runs = spec.runs()
    execute_run(runs[0])  # warm: tables, kernels
    t0 = time.perf_counter()
    for r in runs:
        execute_run(r)
    print(f"{time.perf_counter() - t0:.3f}", flush=True)

if __name__ == "__main__":
    if len(sys.argv) > 1:
        child(int(sys.argv[1])); sys.exit()
    n = 20
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    def run(k):
        ps = [subprocess.Popen([sys.executable, __file__, str(n)], stdout=subprocess.PIPE, text=True, env=env) for _ in range(k)]
        return [float(p.communicate()[0].strip().splitlines()[-1]) for p in ps]
    one = run(1)[0]
    two = run(2)
    print(f"one process: {n} runs in {one:.1f} s ({one / n * 1e3:.0f} ms/run); two at once: {two[0]:.1f} s and {two[1]:.1f} s ({max(two) / n * 1e3:.0f} ms/run); throughput ratio {2 * one / max(two):.2f}x; load {os.getloadavg()}")
