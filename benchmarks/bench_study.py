"""Benchmark: a study of 200 closed-loop MPC runs on each engine, against a plain loop of the same runs.

Run:  .venv/bin/python benchmarks/bench_study.py [--quick] [--serial] [--dask-defaults] [--rounds N]
      [--out results/studies/bench_study.md]

The study: the default actuator (4 units of 6) on the return spring, the hybrid MPC of the
studies (horizon 10, exact search, no time limit so every engine computes the same plans), 40
start positions from 0.093 m to 0.097 m x 5 repeats with 10 um of position noise (each repeat
its own seed): 200 runs of 5 s of closed loop (500 control steps), about one second of
computation each on an idle core, the run length the overhead target is stated for.
Before any row, the whole study runs once in this process, untimed: it loads the compiled
kernels and leaves every table the runs meet (the MPC's cut tables and the search's tail tables
of each disturbance bin) in the disk cache, so every row starts from the same cache, as a study
does on a machine where the same actuator's MPC has run before.  Every other process (the
workers, the plain loops' halves) reads the stored tables in the first run that needs each, and
that counts in the runs' own times.  On a new machine the first study's workers build the tables
instead (0.7-1.5 s a tail table).

Rows, one after the other, in rounds (``--rounds``, default 4): forwards in this order, then
backwards, so that a machine whose speed drifts moves every row's mean alike:

* plain loop: :func:`dma_opt.studies.engine.plain_loop`, the same 200 runs called one after the
  other in a fresh process, after its own warm-up run (no pool, no store): the baseline.  Not
  in this process: the same runs here took 7-8 % more CPU each than in the local pool's
  fresh worker, in both rounds of the first run of this design (``bench_study_dask_defaults.md``), which made
  every engine look faster than no engine;
* serial (with ``--serial``): :func:`dma_opt.studies.engine.run_study` with
  ``engine="serial"`` (spec expansion, chunking, the store's atomic Parquet writes, progress; no
  other process);
* two plain loops at once: the runs split over two processes that each run their half as the
  plain loop does, started together after their own warm-up (no engine): what two CPUs of this
  machine give this workload, the ceiling of any engine at 2 workers;
* local pool and Dask LocalCluster at 1 and 2 workers (start-up of the workers included), and
  with ``--dask-defaults`` Dask at 2 workers with its servers' diagnostics at Dask's defaults
  (the engine slows them).

Columns: wall time, runs per second, speed-up over the same engine at 1 worker, the engine's
overhead per run ``(wall x workers - plain loop) / runs`` (everything a worker spends beyond the
run as the plain loop timed it: start-up, table loading, pickling, idle time at the end, and the
runs themselves going slower when two share the machine), also as a percentage of a run of one
second, and the part of it that is not the runs: ``(wall x workers - sum of the runs' own times
measured in the workers) / runs``.  Every engine's results are checked equal, bit for bit, to the
plain loop's (timing columns aside).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def spec_dict(n_x0: int, repeats: int, t_final: float) -> dict:
    """The benchmark's study (see the module docstring)."""
    return {
        "study": {"name": "bench", "seed": 5, "repeats": repeats, "t_final": t_final,
                  "window": t_final / 4, "steps": False},
        "config": {"mpc": {"horizon": 10}},
        "axes": [{"key": "scenario.x0", "linspace": [0.093, 0.097, n_x0]}],
        "scenarios": [{"name": "step", "reference": 0.090, "position_noise": 1e-5}],
        "controllers": [{"name": "MPC T=10", "type": "mpc"}],
    }


def _cpu_marks() -> tuple[float, float]:
    """(CPU seconds of this process and its reaped children, busy CPU seconds of the machine).

    The machine's from ``/proc/stat`` (user, nice, system, irq, softirq; Linux), NaN elsewhere.
    The workers of either pool are children of this process and are reaped when the pool
    closes, so after a row the difference of the two is what other processes used.
    """
    import resource

    own = sum(getattr(resource.getrusage(who), f) for who in
              (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN) for f in ("ru_utime", "ru_stime"))
    try:
        with open("/proc/stat") as fh:
            vals = [int(v) for v in fh.readline().split()[1:8]]
        busy = (vals[0] + vals[1] + vals[2] + vals[5] + vals[6]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        busy = float("nan")
    return own, busy


_LOOP = r"""
import json, sys, time
sys.path.insert(0, {bench!r})
from bench_study import spec_dict
from dma_opt.studies.engine import execute_run, plain_loop
from dma_opt.studies.spec import spec_from_dict

runs = spec_from_dict(spec_dict({n_x0}, {repeats}, {t_final})).runs()
start, step = int(sys.argv[1]), int(sys.argv[2])
execute_run(runs[start])  # warm: imports and tables, before the clock starts
sys.stdout.write("ready\n")
sys.stdout.flush()
sys.stdin.readline()  # the loops of one row start together
t0 = time.perf_counter()
res = plain_loop(runs[start::step])
wall = time.perf_counter() - t0
keep = ("started_at", "setup_s", "run_s", "cpu_s", "worker")
print(json.dumps([wall, [{{k: r.row[k] for k in keep}} for r in res]]))
"""


def _plain_loops(n_x0: int, repeats: int, t_final: float,
                 n: int) -> tuple[float, list[tuple[float, Any]]]:
    """The runs split over ``n`` fresh processes that each run their share (runs i, i + n,
    ...) as :func:`plain_loop` does, after their own warm-up run, started together: the Unix
    time of the start, and [(wall, DataFrame of the runs' timing columns)] per process."""
    import json
    import subprocess

    import pandas as pd

    code = _LOOP.format(bench=str(Path(__file__).resolve().parent), n_x0=n_x0, repeats=repeats,
                        t_final=t_final)
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(i), str(n)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
             for i in range(n)]
    for p in procs:
        if p.stdout.readline().strip() != "ready":
            raise RuntimeError("a plain-loop process did not start")
    go = time.time()
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    out = []
    for p in procs:
        text, _ = p.communicate(timeout=3600)
        if p.returncode:
            raise RuntimeError(f"a plain-loop process failed ({p.returncode})")
        wall, rows = json.loads(text.strip().splitlines()[-1])
        out.append((float(wall), pd.DataFrame(rows)))
    return go, out


def _split(df, u0: float, u1: float) -> dict:
    """Where the workers' time went in one row: per worker, start-up (study start to its first
    run), idle at the end (its last run's end to the study's end), and between runs (a run's
    end to the next run's start), in s, the last in ms per run; a worker's slowest run (its
    first, which loads what the plain loop loaded before its clock started) beyond the row's
    median run, mean over the workers, in s; and the mean run and CPU of a run in ms with each
    worker's first run left out."""
    import numpy as np

    startup, idle, gaps, own_rest, cpu_rest = [], [], 0.0, [], []
    for _, g in df.sort_values("started_at").groupby("worker"):
        st = g["started_at"].to_numpy()
        own = (g["setup_s"] + g["run_s"]).to_numpy()
        startup.append(st[0] - u0)
        idle.append(u1 - (st[-1] + own[-1]))
        gaps += float(np.sum(st[1:] - (st[:-1] + own[:-1])))
        own_rest.extend(own[1:])
        cpu_rest.extend(g["cpu_s"].to_numpy()[1:])
    own_all = df["setup_s"] + df["run_s"]
    first = float((own_all.groupby(df["worker"]).max() - own_all.median()).mean())
    return {"startup": float(np.mean(startup)), "idle": float(np.mean(idle)), "first": first,
            "gap": gaps / len(df) * 1e3, "run": float(np.mean(own_rest)) * 1e3,
            "cpu": float(np.mean(cpu_rest)) * 1e3}


DASK_DEFAULTS = "dask, Dask's default intervals"
"""The row of the Dask engine with its servers' diagnostics at Dask's defaults (tick 20 ms,
system monitor 0.5 s) instead of the engine's (:data:`dma_opt.studies.engine.DASK_CONFIG`)."""


@contextlib.contextmanager
def _dask_default_intervals(on: bool):
    """While on: the engine's LocalCluster keeps Dask's default diagnostics intervals."""
    if not on:
        yield
        return
    from dma_opt.studies import engine

    saved = engine.DASK_CONFIG
    engine.DASK_CONFIG = {k: v for k, v in saved.items()
                          if k not in ("distributed.admin.tick.interval",
                                       "distributed.admin.system-monitor.interval")}
    try:
        yield
    finally:
        engine.DASK_CONFIG = saved


def _schedule(rows: list, rounds: int) -> list[tuple[int, Any]]:
    """(round, row) in the order they run: every row once per round, odd rounds backwards.

    Forwards then backwards (ABC CBA ABC ...) puts every row's mean over an even number of
    rounds at the same mean time: a machine whose speed drifts linearly over the benchmark
    slows every row's mean alike, and the neighbours compared in a ratio (1 and 2 workers of
    one engine, the plain loop and its two halves at once) run next to each other each round.
    """
    return [(k, row) for k in range(rounds) for row in (rows if k % 2 == 0 else rows[::-1])]


def _mean(xs) -> float:
    return sum(xs) / len(xs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="12 runs of 0.5 s (smoke run, not written)")
    ap.add_argument("--serial", action="store_true", help="also time the serial engine")
    ap.add_argument("--dask-defaults", action="store_true",
                    help="also time Dask at 2 workers with its servers' default diagnostics "
                    "intervals")
    ap.add_argument("--rounds", type=int, default=4,
                    help="times every row runs, forwards then backwards (default 4: an even "
                    "number puts every row's mean at the same mean time)")
    ap.add_argument("--out", default="results/studies/bench_study.md")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error(f"--rounds must be an integer >= 1 but is {args.rounds}")

    import resource

    import pandas as pd

    from dma_opt.studies.engine import TIMING_COLUMNS, plain_loop, run_study
    from dma_opt.studies.spec import spec_from_dict
    from dma_opt.studies.store import load_runs

    n_x0, repeats, t_final = (6, 2, 0.5) if args.quick else (40, 5, 5.0)
    spec = spec_from_dict(spec_dict(n_x0, repeats, t_final))
    runs = spec.runs()
    n = len(runs)
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    # warm: imports, this process's tables, and every table the study's runs meet on disk (the
    # whole study once, untimed), so that every row starts from the same disk cache: the first
    # row to meet a disturbance bin would otherwise pay its build and the later ones not
    t0 = time.perf_counter()
    warm = plain_loop(runs)  # also the results every engine's must equal
    t_warm = time.perf_counter() - t0
    try:
        import distributed  # noqa: F401

        have_dask = True
    except ImportError:
        have_dask = False
    tmp = Path(tempfile.mkdtemp(prefix="bench_study_"))
    PLAIN, CEIL = "plain loop (baseline)", "two plain loops at once"
    order = [(PLAIN, "plain", 1), (CEIL, "ceiling", 2)]
    order += ([("serial", "serial", 1)] if args.serial else []) + [
        ("local", "local", 1), ("local", "local", 2)]
    if have_dask:
        order += [("dask", "dask", 1), ("dask", "dask", 2)]
        if args.dask_defaults:
            order.append((DASK_DEFAULTS, "dask", 2))
    # per (label, workers), one dict per round: wall, own (sum of the runs' own times), cpu
    # (their CPU), study (CPU of this process; NaN for the plain loops), others (cores), split
    rec: dict = {(lab, w): [] for lab, _, w in order}
    results = {}
    plain_df = pd.DataFrame([x.row for x in warm])
    drop = list(TIMING_COLUMNS)
    try:
        for k, (label, engine, w) in _schedule(order, args.rounds):
            c0 = _cpu_marks()
            s0 = resource.getrusage(resource.RUSAGE_SELF)
            u0 = time.time()
            t0 = time.perf_counter()
            r: dict = {"round": k}
            if engine in ("plain", "ceiling"):
                u0, loops = _plain_loops(n_x0, repeats, t_final, w)
                wall = max(lw for lw, _ in loops)
                df = pd.concat([d for _, d in loops], ignore_index=True)
                if engine == "ceiling":
                    r["halves"] = [lw for lw, _ in loops]
            else:
                out = tmp / f"{k}{engine}{w}{len(rec[(label, w)])}"
                with _dask_default_intervals(label == DASK_DEFAULTS):
                    o = run_study(spec, out, engine=engine, workers=w, progress=False)
                wall = time.perf_counter() - t0
                if o.n_run != n or o.n_failed:
                    print(f"{label} x{w}: {o.n_run} runs, {o.n_failed} failed", file=sys.stderr)
                    return 1
                df = load_runs(out)
                results.setdefault((label, w), []).append(df)
                shutil.rmtree(out, ignore_errors=True)
            u1 = u0 + wall if engine in ("plain", "ceiling") else time.time()
            s1 = resource.getrusage(resource.RUSAGE_SELF)
            c1 = _cpu_marks()
            r["wall"] = wall
            r["others"] = ((c1[1] - c0[1]) - (c1[0] - c0[0])) / wall
            r["study"] = (float("nan") if engine in ("plain", "ceiling") else
                          (s1.ru_utime + s1.ru_stime) - (s0.ru_utime + s0.ru_stime))
            if df is not None:
                r["own"] = float((df["setup_s"] + df["run_s"]).sum())
                r["cpu"] = float(df["cpu_s"].sum())
                r["split"] = _split(df, u0, u1)
            rec[(label, w)].append(r)
            print(f"round {k + 1}: {label} x{w}: {wall:.1f} s", file=sys.stderr, flush=True)

        def canon(df):
            cols = [c for c in df.columns if c not in drop]
            return df[cols].sort_values("run_id").reset_index(drop=True)

        ref = canon(plain_df)
        identical = {key: all(canon(df)[ref.columns].equals(ref) for df in dfs)
                     for key, dfs in results.items()}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load1 = os.getloadavg()
    total = time.perf_counter() - t_start

    def m(key, field):
        return _mean([r[field] for r in rec[key]])

    def msplit(key, field):
        return _mean([r["split"][field] for r in rec[key]])

    t_plain = m((PLAIN, 1), "wall")
    c_wall = m((CEIL, 2), "wall")
    run_mean = m((PLAIN, 1), "own") / n
    rounds = args.rounds
    lines = [
        f"# Study engines: {n} closed-loop runs of the hybrid MPC (T = 10, {t_final} s each)", "",
        (f"{platform.platform()}, Python {platform.python_version()}, {os.cpu_count()} CPUs; "
         f"load average before {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f}, "
         f"after {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f} (1 / 5 / 15 min).  "
         f"Whole benchmark {total / 60:.1f} min; warm-up (the study once in this process, "
         f"untimed: every table on disk) {t_warm:.1f} s."), "",
        (f"Every row ran {rounds} time(s), in {rounds} round(s): forwards in the order of the "
         "table, then backwards, and so on (a machine whose speed drifts steadily over the "
         "benchmark moves every row's mean alike, and the rows a ratio compares run next to "
         "each other in every round).  Each figure is the mean over the rounds; the second "
         "table gives each round's wall time and CPU of a run, the spread to read the means "
         "against."), "",
        (f"Mean time of one run in the plain loop: {run_mean * 1e3:.0f} ms (setup + closed loop, "
         "as `execute_run` times it).  Overhead per run = (wall x workers - plain loop) / runs; "
         "against no engine at this worker count, the plain loop is replaced at 2 workers by "
         "the two plain loops at once (the same runs split over two processes started "
         "together, each after its own warm-up run; no engine, no store), so the runs' slowing "
         "down when two share the machine is not counted against the engine; "
         "its engine part = (wall x workers - the runs' own times in the workers) / runs; all "
         "three include the workers' start-up and first table load.  % of a run of 1 s.  *Other "
         "processes*: CPU the rest of the machine used during the row (busy CPU seconds of the "
         "machine minus this process tree's, over the row's wall time, in cores of the "
         f"{os.cpu_count()}): the engines cannot use what they take.  *CPU of a run*: the "
         "worker process's CPU time over the run (its `cpu_s`), mean; a run whose time is well "
         "above it waited for a CPU (or, in a Dask worker, for the GIL).  *Study process*: CPU "
         "of the process that called `run_study` (the store's writes, the pool's or the "
         "client's threads, and for Dask the scheduler and the nannies), per run.  *A worker's "
         "first run beyond the median run*: each worker's slowest run (its first, which loads "
         "the imports, the compiled kernels and the tables that the plain loop loaded before "
         "its clock started) minus the row's median run, mean over the workers."),
        "",
        ("| engine | workers | wall (s) | runs/s | speed-up vs 1 worker | overhead per run (ms) |"
         " overhead per 1 s run | overhead per 1 s run vs no engine at this worker count |"
         " engine part per run (ms) | mean run in the workers (ms) |"
         " CPU of a run (ms) | study process CPU per run (ms) | other processes (cores) |"
         " a worker's first run beyond the median run (s) |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    one = {lab: m((lab, w), "wall") for lab, _, w in order if w == 1}
    for lab, engine, w in order:
        key = (lab, w)
        wall = m(key, "wall")
        own, cpu, study_cpu = m(key, "own"), m(key, "cpu"), m(key, "study")
        over = (wall * w - t_plain) / n
        # against what the same number of processes do without an engine: the plain loop at 1,
        # the two plain loops at once at 2
        base = {1: t_plain, 2: 2 * c_wall}.get(w)
        plainish = engine in ("plain", "ceiling")
        vs = "-" if base is None or plainish else f"{(wall * w - base) / n * 100:+.1f} %"
        eng = (wall * w - own) / n
        sp = (f"{one[lab] / wall:.2f}x" if lab in one else
              f"{t_plain / wall:.2f}x (vs the plain loop)" if engine == "ceiling" else "-")
        first = f"{msplit(key, 'first'):.2f}" if not plainish else "-"
        lines.append(f"| {lab} | {w} | {wall:.1f} | {n / wall:.3f} | {sp} | {over * 1e3:+.0f} | "
                     f"{over * 100:+.1f} % | {vs} | {eng * 1e3:+.0f} | {own / n * 1e3:.0f} | "
                     f"{cpu / n * 1e3:.0f} | "
                     + ("-" if math.isnan(study_cpu) else f"{study_cpu / n * 1e3:.1f}")
                     + f" | {m(key, 'others'):.2f} | {first} |")
    lines += ["", ("**Each round.** Wall time in s / CPU of a run in ms, and the speed-up from 1 "
                   "to 2 workers within the round (the ratio of two neighbours), per round in "
                   "the order the rounds ran."), "",
              "| engine | workers | " + " | ".join(f"round {k + 1}" for k in range(rounds))
              + " |", "|---|---|" + "---|" * rounds]
    for lab, engine, w in order:
        cells = []
        for k, r in enumerate(rec[(lab, w)]):
            cell = f"{r['wall']:.1f} / {r['cpu'] / n * 1e3:.0f}"
            if w == 2 and lab in one:
                cell += f" ({rec[(lab, 1)][k]['wall'] / r['wall']:.2f}x)"
            elif engine == "ceiling":
                cell += f" ({rec[(PLAIN, 1)][k]['wall'] / r['wall']:.2f}x)"
            cells.append(cell)
        lines.append(f"| {lab} | {w} | " + " | ".join(cells) + " |")
    pl = {f: msplit((PLAIN, 1), f) for f in ("startup", "idle", "gap", "run", "cpu")}
    lines += ["", ("**Where the time of a worker goes** (from each run's `started_at`, `setup_s + "
              "run_s` and `worker`; means over the rounds): *start-up*, from the study's start "
              "to the worker's first run; "
              "*first run beyond the median run*, as above; *between runs*, from the end of a run's "
              "own time to the start of the worker's next run (the run's metrics, the result's "
              "trip to the study process, the next task's arrival), per run, and beyond the plain "
              "loop's between-runs time (its metrics alone): the engine's cost that grows with the "
              "number of runs; *idle at the end*, from the worker's last run to the study's end; "
              "*runs beyond the plain loop's*, the mean run (first runs left out) minus the plain "
              "loop's, with the CPU of a run likewise: the runs themselves going slower, where the "
              "CPU column tells a run that did more work (or ran on a slower moment of a shared "
              "machine) from one that waited."), "",
              ("| engine | workers | start-up per worker (s) | first run beyond the median (s) "
               "| idle at the end per worker (s) | between runs (ms per run) | between runs "
               "beyond the plain loop's (ms per run; % of a 1 s run) | runs beyond the plain "
               "loop's (ms) | CPU of a run beyond the plain loop's (ms) | fixed cost of the "
               "study per worker (s) |"),
              "|---|---|---|---|---|---|---|---|---|---|",
              (f"| {PLAIN} | 1 | {pl['startup']:.2f} | - | {pl['idle']:.2f} | "
               f"{pl['gap']:.1f} | - | - | - | - |")]
    for lab, engine, w in order:
        if engine in ("plain", "ceiling"):
            continue
        sp = {f: msplit((lab, w), f) for f in ("startup", "first", "idle", "gap", "run", "cpu")}
        extra = sp["gap"] - pl["gap"]
        lines.append(f"| {lab} | {w} | {sp['startup']:.2f} | {sp['first']:.2f} | "
                     f"{sp['idle']:.2f} | {sp['gap']:.1f} | {extra:+.1f} ({extra / 10:+.1f} %) | "
                     f"{sp['run'] - pl['run']:+.0f} | {sp['cpu'] - pl['cpu']:+.0f} | "
                     f"{sp['startup'] + sp['first'] + sp['idle']:.1f} |")
    ceil = rec[(CEIL, 2)]
    lines += ["", ("**The machine's ceiling.** The two plain loops at once (runs 0, 2, 4, ... and "
                   "1, 3, 5, ...): the slower half took "
                   + ", ".join(f"{r['wall']:.1f} s (halves {' and '.join(f'{h:.1f}' for h in r['halves'])})"
                               for r in ceil)
                   + f" in the rounds, a mean run of {m((CEIL, 2), 'own') / n * 1e3:.0f} ms "
                   f"(CPU {m((CEIL, 2), 'cpu') / n * 1e3:.0f} ms).  Speed-up over the plain loop "
                   f"{t_plain / c_wall:.2f}x: what two CPUs of this machine give this workload, "
                   "the most any engine at 2 workers can reach.")]
    ok = all(identical.values())
    lines += ["", ("Results identical to the plain loop's, bit for bit (every column but the "
                   "timings), in every round: " + ", ".join(f"{e} x{w} {'yes' if v else 'NO'}"
                                                           for (e, w), v in identical.items())
                   + "."),
              "" if have_dask else ("Dask rows skipped: distributed is not installed "
                                    "(pip install 'dma_opt[cluster]').")]
    text = "\n".join(lines).rstrip() + "\n"
    print(text)
    if not args.quick:
        from dma_opt.io import write_text_atomic

        write_text_atomic(args.out, text)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
