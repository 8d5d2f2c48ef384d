"""Benchmark: what telling the hybrid MPC of failed motor units costs (``HybridMPC.set_chains``).

Run:  .venv/bin/python benchmarks/bench_failure_replan.py [--out results/studies/bench_failure_replan.md]

The study engine tells a controller of a failure (``inform_controller = true``) by calling
``set_chains`` with the broken chain.  Its units then differ, so the search enumerates ordered
patterns (the product of healthy motor units + 1 over the units: 6 x 7^3 = 2058 for one failed
motor unit of the default 4 x 6 actuator, against the 210 multisets of the healthy chain) and
rebuilds its prediction model, pattern and toggle tables, the compiled kernels' warm-up and the
offline cut tables (one LP per pattern, unit and bound, at each reference level).  What is reused:
the cut tables are cached in the process and on disk (:mod:`dma_opt.control.mpc.cache`), keyed by
the actuator, so the same failure costs its tables once per machine, not once per run.

Rows, one process, the default actuator on the return spring, the studies' MPC (horizon 10,
exact search, delay compensation, reference 0.090 m), a fresh disk cache in a temporary folder:

* build of the healthy controller (cold: tables built; then warm from the disk cache, a new
  process's case; then from this process's memory);
* ``set_chains`` after 1 failed motor unit (unit 0) and after 2 (units 0 and 1), cold, disk-warm
  and memory-warm;
* per-step solve time over 1 s of closed loop (100 steps) from 0.095 m with each controller.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/studies/bench_failure_replan.md")
    args = ap.parse_args(argv)
    os.environ["DMA_OPT_CACHE_DIR"] = tempfile.mkdtemp(prefix="bench_replan_")  # cold disk cache

    import numpy as np

    from dma_opt.config import default_config
    from dma_opt.control.mpc import search
    from dma_opt.control.mpc.controller import HybridMPCOptions, make_mpc
    from dma_opt.model.chain import Chain
    from dma_opt.model.pattern_sets import chain_patterns
    from dma_opt.sim.closed_loop import run_closed_loop

    cfg = default_config()
    (chain,) = cfg.chains()
    load = cfg.load()
    p = cfg.plant
    settings = dataclasses.replace(cfg.mpc, horizon=10, reference=0.090)
    opts = HybridMPCOptions(control_period=p.control_period)

    def broken(units_failed: list[int]) -> Chain:
        units = list(chain.units)
        for i in units_failed:
            mask = [False] * units[i].n_motor_units
            mask[0] = True
            units[i] = units[i].with_failed(mask)
        return Chain(units)

    def build():
        return make_mpc((chain,), load, settings, opts, switch_on_time=p.switch_on_time,
                        switch_off_time=p.switch_off_time)

    load0 = os.getloadavg()
    rows = []
    ctls = {}

    def timed(label, fn, n_pat):
        t0 = time.perf_counter()
        out = fn()
        rows.append((label, n_pat, time.perf_counter() - t0))
        print(f"{label}: {rows[-1][2]:.1f} s", file=sys.stderr, flush=True)
        return out

    n0 = len(chain_patterns(chain))
    ctls["healthy"] = timed("healthy: build, cold (tables built)", build, n0)
    search._CUT_CACHE.clear()
    timed("healthy: build, disk cache warm (a new process)", build, n0)
    timed("healthy: build, memory warm (same process)", build, n0)
    for fails in ([0], [0, 1]):
        ch = broken(fails)
        n = len(chain_patterns(ch))
        name = f"{len(fails)} failed"
        c = build()
        ctls[name] = timed(f"{name}: set_chains, cold (tables built)",
                           lambda c=c, ch=ch: (c.set_chains((ch,)), c)[1], n)
        search._CUT_CACHE.clear()
        c2 = build()
        timed(f"{name}: set_chains, disk cache warm", lambda c2=c2, ch=ch: c2.set_chains((ch,)), n)
        c3 = build()
        timed(f"{name}: set_chains, memory warm", lambda c3=c3, ch=ch: c3.set_chains((ch,)), n)
    solve = []
    for name, ctl in ctls.items():
        plant_chain = chain if name == "healthy" else broken([0] if name == "1 failed" else [0, 1])
        ctl.reset()
        run_closed_loop((plant_chain,), load, ctl, 0.095, 0.0, 1.0,
                        control_period=p.control_period, switch_on_time=p.switch_on_time,
                        switch_off_time=p.switch_off_time)
        st = np.array([r.solve_time_s for r in ctl.records]) * 1e3
        solve.append((name, len(st), np.median(st), np.percentile(st, 95), st.max()))
    load1 = os.getloadavg()
    lines = [
        "# Telling the MPC of failed motor units: the cost of `HybridMPC.set_chains`", "",
        (f"{platform.platform()}, Python {platform.python_version()}, {os.cpu_count()} CPUs; "
         f"load average before {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f}, after "
         f"{load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f} (1 / 5 / 15 min)."), "",
        ("Default actuator (4 units of 6), return spring, horizon 10, exact search, reference "
         "0.090 m; the failed motor unit is motor unit 0 of unit 0 (and of unit 1)."), "",
        "| what | patterns per step | wall (s) |", "|---|---|---|",
    ]
    lines += [f"| {lab} | {n} | {w:.2f} |" for lab, n, w in rows]
    lines += ["", "Closed loop afterwards (1 s from 0.095 m, the plant has the same failures):", "",
              "| controller | steps | solve median (ms) | p95 (ms) | max (ms) |",
              "|---|---|---|---|---|"]
    lines += [f"| {n} | {k} | {a:.1f} | {b:.1f} | {c:.1f} |" for n, k, a, b, c in solve]
    text = "\n".join(lines) + "\n"
    print(text)
    from dma_opt.io import write_text_atomic

    write_text_atomic(args.out, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
