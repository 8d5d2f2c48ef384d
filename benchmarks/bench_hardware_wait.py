"""Benchmark: which setting of the open loop's timed section sets its lateness tail.

Run:  .venv/bin/python benchmarks/bench_hardware_wait.py [--seconds 4] [--rounds 6]
      [--out results/hardware/bench_hardware_wait.md]

The open loop's dry run (no device: the host's wait and clock alone) at 100 Hz, in variants of
the timed section that differ in one setting at a time from the loop as it was after the
previous round of timing work ("last"): the garbage collector frozen and off with young
collections while waiting (``gc``), the interpreter's switch interval at 0.5 ms (``switch``),
the spin before each deadline (``spin``), a short fair-scheduler slice requested with
``sched_setattr`` (``slice``), ``SCHED_FIFO``.  Every variant runs ``--rounds`` times for
``--seconds`` s, in a shuffled order each round (seeded), all in this process, and its rows are
pooled: a change of the machine's load during the run falls on every variant alike.  The table
header prints the load average.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import math
import os
import platform
import random
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from dma_opt.hardware import executor, schedule_from_counts
from dma_opt.hardware.backends import DryRunBackend
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad

CHAIN = default_chain()
DT = 0.01


def _schedule(seconds: float):
    K = round(seconds / DT)
    cycle = np.array([[0, 0, 0, 0], [2, 1, 0, 0], [4, 2, 1, 0], [3, 3, 3, 0], [1, 0, 0, 0]])
    counts = np.tile(np.repeat(cycle, 3, axis=0), (K // 15 + 1, 1))[:K]
    return schedule_from_counts(CHAIN, ReturnSpringLoad(), counts, DT)


@contextlib.contextmanager
def _section(gc_off: bool, switch: float | None, slice_s: float | None,
             fifo: int | None) -> Iterator[None]:
    """One variant of :func:`dma_opt.hardware.executor.realtime_section`."""
    old_sched = executor.set_realtime_priority(fifo) if fifo is not None else None
    old_slice = executor._sched_attr(round(slice_s * 1e9)) if slice_s is not None else None
    was, old_switch = gc.isenabled(), sys.getswitchinterval()
    if gc_off:
        gc.collect()
        gc.freeze()
        gc.disable()
    if switch is not None:
        sys.setswitchinterval(switch)
    try:
        yield
    finally:
        sys.setswitchinterval(old_switch)
        if gc_off:
            gc.unfreeze()
            if was:
                gc.enable()
        if old_slice is not None:
            executor._sched_attr(old_slice)
        if old_sched is not None:
            os.sched_setscheduler(0, *old_sched)


# name: (gc frozen and off, switch interval, slice, SCHED_FIFO priority, spin); collect young
# generations while waiting only with the gc off
LAST = (True, 0.0005, None, None, 0.002)
VARIANTS = {
    "last: gc off, switch 0.5 ms, spin 2 ms (the loop before this change)": LAST,
    "last without the gc handling": (False, 0.0005, None, None, 0.002),
    "last with the default switch interval (5 ms)": (True, None, None, None, 0.002),
    "last with spin 0.3 ms": (True, 0.0005, None, None, 0.0003),
    "last with spin 0 (sleep only)": (True, 0.0005, None, None, 0.0),
    "last with slice 0.1 ms and spin 0.3 ms (the loop now)": (True, 0.0005, 1e-4, None, 0.0003),
    "last with slice 0.1 ms and spin 0": (True, 0.0005, 1e-4, None, 0.0),
    "last under SCHED_FIFO (spin 2 ms)": (True, 0.0005, None, 10, 0.002),
    "last under SCHED_FIFO with spin 0.5 ms (the loop now, SCHED_FIFO)":
        (True, 0.0005, None, 10, 0.0005),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="length of one run in s (4)")
    ap.add_argument("--rounds", type=int, default=6, help="runs per variant (6)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the run order (1)")
    ap.add_argument("--out", default="results/hardware/bench_hardware_wait.md")
    args = ap.parse_args(argv)
    sched = _schedule(args.seconds)
    rng = random.Random(args.seed)
    load0 = os.getloadavg()
    late: dict[str, list[np.ndarray]] = {k: [] for k in VARIANTS}
    original = executor.realtime_section
    loads = []
    try:
        for r in range(args.rounds):
            names = list(VARIANTS)
            rng.shuffle(names)
            for name in names:
                g, sw, sl, fifo, spin = VARIANTS[name]
                executor.realtime_section = (lambda priority=None, g=g, sw=sw, sl=sl, f=fifo:
                                             _section(g, sw, sl, f))
                clock = executor.Clock(spin=spin, collect_slack=0.004 if g else math.inf)
                rep = executor.execute_schedule(sched, DryRunBackend(CHAIN), clock=clock)
                late[name].append(np.array([x["lateness_s"] for x in rep.rows]) * 1e3)
            loads.append(os.getloadavg()[0])
            print(f"round {r + 1}/{args.rounds}: load {loads[-1]:.2f}", file=sys.stderr,
                  flush=True)
    finally:
        executor.realtime_section = original
    load1 = os.getloadavg()
    lines = [
        "# Open-loop dry run at 100 Hz: which timed-section setting sets the lateness tail",
        "",
        (f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python "
         f"{platform.python_version()}; load average at start {load0[0]:.2f} / {load0[1]:.2f} / "
         f"{load0[2]:.2f}, after each round {', '.join(f'{v:.2f}' for v in loads)}, at the end "
         f"{load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f} (1 / 5 / 15 min)."),
        (f"Regenerate: `.venv/bin/python benchmarks/bench_hardware_wait.py --seconds "
         f"{args.seconds:g} --rounds {args.rounds} --seed {args.seed}` (about "
         f"{len(VARIANTS) * args.rounds * (args.seconds + 0.3):.0f} s)."),
        "",
        (f"Lateness = send time - planned time, ms; each row pools {args.rounds} runs of "
         f"{round(args.seconds / DT)} steps, run in a shuffled order with the other rows. "
         "'> 1 ms': steps more than 1 ms late. 'p99 per run': the median over the runs of each "
         "run's p99 (less sensitive to one bad run)."),
        "",
        "| variant | steps | median | p90 | p99 | p99.9 | max | > 1 ms | p99 per run |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, runs in late.items():
        a = np.concatenate(runs)
        q = np.percentile(a, [50, 90, 99, 99.9])
        per = np.median([np.percentile(x, 99) for x in runs])
        lines.append(f"| {name} | {a.size} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} | {q[3]:.3f} | "
                     f"{a.max():.3f} | {int((a > 1).sum())} | {per:.3f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    from dma_opt.io import write_text_atomic

    write_text_atomic(Path(args.out), text)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
