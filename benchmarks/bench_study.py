"""Benchmark: a study of 200 closed-loop runs on each engine, against a plain loop of the same runs.

Run:  .venv/bin/python benchmarks/bench_study.py [--quick] [--out results/studies/bench_study.md]

The study: the default actuator (4 units of 6) on the return spring, the tuned baseline
controller (disturbance observer, 50 mN dead band), 40 start positions from 0.093 m to 0.097 m x
5 repeats with 10 um of position noise (each repeat its own seed): 200 runs of 3 s of closed loop
(300 control steps, exact plant sampled every ms for the metrics).  The baseline is used rather
than the MPC so that the benchmark finishes in minutes on a shared machine; an MPC run costs
several times more, so the engine's overhead is a smaller fraction of it.

Rows, in one process, one after the other:

* plain loop: :func:`dma_opt.studies.engine.plain_loop`, the same 200 runs called one after the
  other in this process (no pool, no store): the baseline;
* serial: :func:`dma_opt.studies.engine.run_study` with ``engine="serial"`` (spec expansion,
  chunking, the store's atomic Parquet writes, progress; no other process);
* local pool and Dask LocalCluster at 1 and 2 workers (start-up of the workers included).

Columns: wall time, runs per second, speed-up over the same engine at 1 worker, and the engine's
overhead per run: ``(wall x workers - plain loop) / runs`` (the time a worker spends on a run
beyond the run itself, start-up included), also as a percentage of a run of one second.  Every
engine's results are checked equal, bit for bit, to the serial ones (timing columns aside).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def spec_dict(n_x0: int, repeats: int, t_final: float) -> dict:
    """The benchmark's study (see the module docstring)."""
    return {
        "study": {"name": "bench", "seed": 5, "repeats": repeats, "t_final": t_final,
                  "window": t_final / 4, "steps": False},
        "axes": [{"key": "scenario.x0", "linspace": [0.093, 0.097, n_x0]}],
        "scenarios": [{"name": "step", "reference": 0.090, "position_noise": 1e-5}],
        "controllers": [{"name": "baseline (tuned)", "type": "baseline",
                         "settings": {"estimate_disturbance": True,
                                      "observer_poles": [-60.0, -70.0, -50.0], "tie_tol": 0.05,
                                      "pullout_horizon": 0.04}}],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20 runs of 0.5 s (smoke run)")
    ap.add_argument("--out", default="results/studies/bench_study.md")
    args = ap.parse_args(argv)

    import pandas as pd

    from dma_opt.studies.engine import TIMING_COLUMNS, execute_run, plain_loop, run_study
    from dma_opt.studies.spec import spec_from_dict
    from dma_opt.studies.store import load_runs

    n_x0, repeats, t_final = (10, 2, 0.5) if args.quick else (40, 5, 3.0)
    spec = spec_from_dict(spec_dict(n_x0, repeats, t_final))
    runs = spec.runs()
    n = len(runs)
    load0 = os.getloadavg()
    # warm: imports, the Method II table and this process's caches
    execute_run(runs[0])
    try:
        import distributed  # noqa: F401

        have_dask = True
    except ImportError:
        have_dask = False
    tmp = Path(tempfile.mkdtemp(prefix="bench_study_"))
    rows = []
    results = {}
    try:
        t0 = time.perf_counter()
        plain = plain_loop(runs)
        t_plain = time.perf_counter() - t0
        run_mean = float(np.mean([r.row["setup_s"] + r.row["run_s"] for r in plain]))
        rows.append(("plain loop (baseline)", 1, t_plain))
        cases = [("serial", 1), ("local", 1), ("local", 2)]
        if have_dask:
            cases += [("dask", 1), ("dask", 2)]
        for engine, w in cases:
            out = tmp / f"{engine}{w}"
            t0 = time.perf_counter()
            o = run_study(spec, out, engine=engine, workers=w, progress=False)
            wall = time.perf_counter() - t0
            if o.n_run != n or o.n_failed:
                print(f"{engine} x{w}: {o.n_run} runs, {o.n_failed} failed", file=sys.stderr)
                return 1
            results[(engine, w)] = load_runs(out)
            rows.append((engine, w, wall))
        ref = results[("serial", 1)]
        drop = [c for c in TIMING_COLUMNS if c in ref.columns]
        identical = all(
            results[k].drop(columns=drop).sort_values("run_id").reset_index(drop=True).equals(
                ref.drop(columns=drop).sort_values("run_id").reset_index(drop=True))
            for k in results)
        plain_df = pd.DataFrame([r.row for r in plain]).drop(columns=drop)
        identical_plain = plain_df.sort_values("run_id").reset_index(drop=True).equals(
            ref.drop(columns=drop).sort_values("run_id").reset_index(drop=True)[plain_df.columns])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load1 = os.getloadavg()
    one = {e: wall for e, w, wall in rows if w == 1}
    lines = [
        f"# Study engines: {n} closed-loop runs of the tuned baseline ({t_final} s each)", "",
        (f"{platform.platform()}, Python {platform.python_version()}, {os.cpu_count()} CPUs; "
        f"load average before {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f}, "
        f"after {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f} (1 / 5 / 15 min)."), "",
        (f"Mean time of one run in the plain loop: {run_mean * 1e3:.0f} ms.  Overhead per run = "
        "(wall x workers - plain loop) / runs, start-up of the workers included; % of a 1 s run."),
        "",
        ("| engine | workers | wall (s) | runs/s | speed-up vs 1 worker | overhead per run (ms) |"
        " overhead per 1 s run |"),
        "|---|---|---|---|---|---|---|",
    ]
    for e, w, wall in rows:
        over = (wall * w - t_plain) / n
        sp = one.get(e, wall) / wall if e in one else float("nan")
        lines.append(f"| {e} | {w} | {wall:.1f} | {n / wall:.2f} | {sp:.2f}x | "
                     f"{over * 1e3:+.0f} | {over * 100:+.1f} % |")
    lines += ["", (f"Results identical across engines (every column but the timings): "
              f"{'yes' if identical else 'NO'}; identical to the plain loop: "
              f"{'yes' if identical_plain else 'NO'}."),
              "" if have_dask else "Dask rows skipped: distributed is not installed "
                                   "(pip install 'dma_opt[cluster]')."]
    text = "\n".join(lines).rstrip() + "\n"
    print(text)
    if not args.quick:
        from dma_opt.io import write_text_atomic

        write_text_atomic(args.out, text)
    return 0 if identical and identical_plain else 1


if __name__ == "__main__":
    raise SystemExit(main())
