r"""Run a study: every run of a spec, on one process, a local process pool or a Dask cluster.

One run (:func:`execute_run`) is a pure function of its :class:`~dma_opt.studies.spec.RunSpec`:

1. The configuration is rebuilt from the run's tables; the run's seed feeds three independent
   streams (``numpy.random.SeedSequence(seed).spawn(3)``): lobe spread, random failures,
   measurement noise.
2. The plant's chains are the nominal ones, or with spread the nominal lobe values times
   ``1 + s z`` (``z ~ N(0, 1)`` per lobe); the controllers are built on the nominal
   configuration (model mismatch).
3. The exact plant (:class:`dma_opt.sim.plant.Plant`) with the disturbance
   ``plant.disturbance + scenario.disturbance`` (piecewise constant with a schedule) is wrapped so
   that a failed motor unit never energises from its failure time on (a count ``k`` commanded on
   a unit with ``h`` healthy motor units gives ``min(k, h)``; the failed one releases after the
   switch-off delay) and the measured position carries the scenario's noise.  With
   ``inform_controller`` the controller is told (``set_chains``) at the failure time.
4. :func:`dma_opt.sim.run_loop` runs the closed loop for ``t_final``, with the configuration's
   ``[budget]`` in force (:func:`dma_opt.budget.use`) while the controller is built and run;
   :func:`dma_opt.control.metrics.trajectory_metrics` measures it over the final window, and the
   per-step records give the solve statistics (:data:`SOLVE_COLUMNS`).

A run that raises is recorded with ``status = "error"`` and the error; the study goes on.

Engines (:func:`run_study`): ``"serial"`` (this process), ``"local"`` (a
:class:`concurrent.futures.ProcessPoolExecutor`, the default) and ``"dask"``
(:mod:`distributed`: a ``LocalCluster`` it starts, or an existing scheduler by address).  The
runs are grouped by what their solver tables depend on (configuration, controller, reference) and
sent in small chunks, so a worker loads a group's tables once (the MPC's cut tables cost seconds
to build; they are also cached on disk, see :mod:`dma_opt.control.mpc.cache`)
and reuses them for the group's other runs.  Results come back to this process, which alone writes
the store (:mod:`dma_opt.studies.store`), so the workers need no shared file system.

Every result column except those in :data:`TIMING_COLUMNS` (wall-clock times, which worker ran
the run, how many tables it had to build) is bit-identical whichever engine or worker count runs
the study, as long as the MPC has no time limit (a deadline makes its plans depend on the clock).
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from dma_opt.errors import DmaOptError, ParameterError
from dma_opt.studies.spec import RunSpec, StudySpec, load_spec

__all__ = ["ENGINES", "SOLVE_COLUMNS", "TIMING_COLUMNS", "EngineError", "RunResult",
           "StudyOutcome", "execute_run", "execute_runs", "local_cluster", "plain_loop", "plan_chunks",
           "run_study"]

logger = logging.getLogger("dma_opt.studies")

ENGINES = ("local", "dask", "serial")
SOLVE_COLUMNS = ("steps", "step_ms_median", "step_ms_p95", "step_ms_max", "solve_ms_median",
                 "solve_ms_p95", "solve_ms_max", "nodes_median", "nodes_max", "gap_max",
                 "optimal_fraction", "fallbacks")
TIMING_COLUMNS = ("step_ms_median", "step_ms_p95", "step_ms_max", "solve_ms_median",
                  "solve_ms_p95", "solve_ms_max", "setup_s", "run_s", "cpu_s", "page_faults",
                  "preempted", "worker", "tables_loaded", "started_at")
"""Columns that depend on the machine and the moment, not on the run: wall-clock times (and
``started_at``, the Unix time the run started on its worker), the
process's CPU time over the run (``cpu_s``, user + system), its minor page faults
(``page_faults``) and how often the kernel took the CPU from it (``preempted``, involuntary
context switches), which worker ran it and how many tables it had to build.  A run whose
``setup_s + run_s`` is well above its ``cpu_s`` waited for a CPU."""


class EngineError(DmaOptError, RuntimeError):
    """The engine cannot run (an unreachable scheduler, a pool that died); the message says why."""


@dataclass
class RunResult:
    """What a worker sends back for one run.

    Attributes
    ----------
    run_id : str
    row : dict
        One row of the results table (identity, swept values, metrics, solve statistics, status).
    steps : pandas.DataFrame or None
        The per-step table (None when not recorded or the run failed before its loop ended).
    """

    run_id: str
    row: dict[str, Any]
    steps: Any = None


# --- one run ------------------------------------------------------------------------------------
_WORKER_CACHE: dict[Any, Any] = {}


def _tables_loaded() -> int:
    """The MPC search's cut and tail tables this process has built or read from the disk cache
    (its count of cache misses; 0 before the search is imported).  :func:`execute_run` adds
    its worker cache's entries (the other controllers' tables)."""
    search = sys.modules.get("dma_opt.control.mpc.search")
    return 0 if search is None else search.tables_loaded()


def _spread_chains(chains, sc, rng: np.random.Generator):
    """The plant's chains with each lobe's stiffness, active rest length, holding force spread."""
    from dma_opt.model.chain import Chain
    from dma_opt.model.unit import UnitParams

    n_c = len(chains)
    P = max(ch.n_units for ch in chains)
    N = max(u.n_motor_units for ch in chains for u in ch.units)
    z = rng.standard_normal((3, n_c, P, N))  # always drawn: a realisation per seed
    if not (sc.stiffness_spread or sc.rest_active_spread or sc.holding_force_spread):
        return tuple(chains)
    out = []
    for c, ch in enumerate(chains):
        units = []
        for i, u in enumerate(ch.units):
            n = u.n_motor_units
            vals = {}
            for f, (name, s) in enumerate((("stiffness", sc.stiffness_spread),
                                           ("rest_active", sc.rest_active_spread),
                                           ("holding_force", sc.holding_force_spread))):
                base = np.broadcast_to(np.asarray(getattr(u, name), dtype=float), (n,))
                v = base * (1.0 + s * z[f, c, i, :n])
                vals[name] = tuple(float(x) for x in v)
            units.append(UnitParams(**{**{fl.name: getattr(u, fl.name)
                                          for fl in fields(UnitParams)}, **vals}))
        out.append(Chain(units))
    return tuple(out)


def _failures(run: RunSpec, chains, rng: np.random.Generator) -> list[tuple[float, int, int, int]]:
    """Every failure of the run as ``(time, chain, unit, motor_unit)``, sorted by time."""
    sc = run.scenario
    listed = [(f.time, f.chain, f.unit, f.motor_unit) for f in sc.failures]
    taken = {(c, u, j) for _, c, u, j in listed}
    healthy = [(c, i, j) for c, ch in enumerate(chains) for i, u in enumerate(ch.units)
               for j in range(u.n_motor_units)
               if not u.failed_mask[j] and (c, i, j) not in taken]
    drawn = []
    if sc.failed_count:
        pick = rng.choice(len(healthy), size=sc.failed_count, replace=False)
        drawn = [(sc.failure_time, *healthy[k]) for k in sorted(int(p) for p in pick)]
    return sorted(listed + drawn)


class _StudyPlant:
    """The exact plant with motor-unit failures and measurement noise (a PlantInterface)."""

    def __init__(self, plant, failures, noise: float, rng: np.random.Generator) -> None:
        self.plant = plant
        self.failures = failures
        self.noise = float(noise)
        self.rng = rng
        self._broken: dict[int, tuple] = {}

    @property
    def t(self) -> float:
        return self.plant.t

    def n_active(self, t: float) -> int:
        """How many failures have happened by ``t``."""
        return sum(1 for f in self.failures if f[0] <= t + 1e-12)

    def broken_chains(self, n: int) -> tuple:
        """The chains with the first ``n`` failures marked failed."""
        if n not in self._broken:
            from dma_opt.model.chain import Chain

            chains = list(self.plant.chains)
            for _, c, i, j in self.failures[:n]:
                ch = chains[c]
                units = list(ch.units)
                mask = list(units[i].failed_mask)
                mask[j] = True
                units[i] = units[i].with_failed(mask)
                chains[c] = Chain(units)
            self._broken[n] = tuple(chains)
        return self._broken[n]

    def measure(self):
        m = self.plant.measure()
        if self.noise > 0:
            m = replace(m, position=float(m.position + self.noise * self.rng.standard_normal()))
        return m

    def command(self, patterns: Any, name: str = "pattern"):
        n = self.n_active(self.plant.t)
        if n == 0:
            return self.plant.command(patterns, name)
        masks = self.plant.normalize(patterns, name)
        broken = self.broken_chains(n)
        healthy = tuple(~np.stack([u.failed_mask for u in ch.units]) for ch in broken)
        return self.plant.command(tuple(m & h for m, h in zip(masks, healthy, strict=True)), name)

    def advance(self, t: float) -> None:
        self.plant.advance(t)

    def finish(self, steps=None):
        return self.plant.finish(steps)


class _Informed:
    """Tells the controller of each failure (``set_chains``) at the first step after it."""

    def __init__(self, controller, plant: _StudyPlant) -> None:
        self.controller = controller
        self.plant = plant
        self._known = 0

    @property
    def last_info(self):
        return getattr(self.controller, "last_info", None)

    def reset(self) -> None:
        self.controller.reset()

    def step(self, measurement):
        n = self.plant.n_active(float(measurement.t))
        if n > self._known:
            self.controller.set_chains(self.plant.broken_chains(n))
            self._known = n
        return self.controller.step(measurement)


def _usage() -> tuple[float, float, float]:
    """(CPU seconds, minor page faults, involuntary context switches) of this process so far."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not on Windows
        return (time.process_time(), math.nan, math.nan)
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return (ru.ru_utime + ru.ru_stime, float(ru.ru_minflt), float(ru.ru_nivcsw))


def _stats(steps) -> dict[str, float]:
    wall = np.array([s.wall_time for s in steps], dtype=float) * 1e3
    # typed step records (the MPC's) as mappings; dicts (other controllers) as they are
    infos = [s.info.to_dict() if hasattr(s.info, "to_dict") else s.info for s in steps]
    infos = [i for i in infos if isinstance(i, dict) and "solve_time_s" in i]
    out = {"steps": float(len(steps)),
           "step_ms_median": float(np.median(wall)) if wall.size else math.nan,
           "step_ms_p95": float(np.percentile(wall, 95)) if wall.size else math.nan,
           "step_ms_max": float(wall.max()) if wall.size else math.nan}
    if infos:
        st = np.array([i["solve_time_s"] for i in infos], dtype=float) * 1e3
        nodes = np.array([i.get("nodes", math.nan) for i in infos], dtype=float)
        gaps = np.array([i.get("gap", math.nan) for i in infos], dtype=float)
        gaps = gaps[np.isfinite(gaps)]
        out.update(solve_ms_median=float(np.median(st)), solve_ms_p95=float(np.percentile(st, 95)),
                   solve_ms_max=float(st.max()), nodes_median=float(np.median(nodes)),
                   nodes_max=float(np.max(nodes)),
                   gap_max=float(gaps.max()) if gaps.size else math.nan,
                   optimal_fraction=float(np.mean([i.get("status") == "optimal" for i in infos])),
                   fallbacks=float(sum(1 for i in infos if i.get("fallback"))))
    else:
        out.update({k: math.nan for k in ("solve_ms_median", "solve_ms_p95", "solve_ms_max",
                                          "nodes_median", "nodes_max", "gap_max",
                                          "optimal_fraction", "fallbacks")})
    return out


def _steps_frame(traj) -> Any:
    import pandas as pd

    rows = []
    for k, s in enumerate(traj.steps):
        info = s.info.to_dict() if hasattr(s.info, "to_dict") else s.info
        info = info if isinstance(info, dict) else {}
        rows.append({
            "k": k, "t": float(s.t), "x": float(s.x), "v": float(s.v),
            "level": int(sum(int(np.sum(c)) for c in s.commanded)),
            "level_effective": int(sum(int(np.sum(c)) for c in s.effective)),
            "commanded": json.dumps([np.asarray(c).tolist() for c in s.commanded]),
            "wall_time_s": float(s.wall_time),
            "x_hat": float(info.get("x_hat", math.nan)),
            "v_hat": float(info.get("v_hat", math.nan)),
            "d_hat": float(info.get("d_hat", math.nan)),
            "solve_time_s": float(info.get("solve_time_s", math.nan)),
            "status": str(info.get("status", "")),
            "objective": float(info.get("objective", math.nan)),
            "gap": float(info.get("gap", math.nan)),
            "nodes": float(info.get("nodes", math.nan)),
            "fallback": bool(info.get("fallback", "")),
            "rearmed": int(info.get("rearmed", 0) or 0),  # dropped motor units re-fired (MPC)
        })
    return pd.DataFrame(rows)


def _identity(run: RunSpec) -> dict[str, Any]:
    from dma_opt import __version__

    row: dict[str, Any] = {"run_id": run.run_id, "study": run.study,
                           "controller": run.controller.name,
                           "controller_type": run.controller.type, "scenario": run.scenario.name,
                           "repeat": run.repeat, "seed": str(run.seed),
                           "config_hash": run.config_hash, "version": __version__}
    for k, v in run.point.items():
        row[k] = json.dumps(v) if isinstance(v, (list, dict)) else v
    return row


def execute_run(run: RunSpec, cache: dict | None = None) -> RunResult:
    """Run one closed loop of a study (module docstring, steps 1-4); never raises for the run.

    Parameters
    ----------
    run : RunSpec
        The run.
    cache : dict, optional
        Tables shared between runs of one worker (default: this process's cache).

    Returns
    -------
    RunResult
        ``row["status"]`` is ``"ok"`` or ``"error"`` (then ``row["error"]`` says what happened).
    """
    from dma_opt import budget
    from dma_opt.config import config_from_dict
    from dma_opt.control.metrics import TrajectoryMetrics, trajectory_metrics
    from dma_opt.sim import run_loop
    from dma_opt.sim.disturbance import PiecewiseConstantDisturbance
    from dma_opt.sim.plant import Plant
    from dma_opt.studies.controllers import build_controller

    cache = _WORKER_CACHE if cache is None else cache
    row = _identity(run)
    row.update({f.name: math.nan for f in fields(TrajectoryMetrics)})
    row.update({k: math.nan for k in SOLVE_COLUMNS})
    row.update(status="error", error="", n_failed=math.nan, failures="[]",
               worker=f"{socket.gethostname()}:{os.getpid()}", setup_s=math.nan,
               run_s=math.nan, cpu_s=math.nan, page_faults=math.nan, preempted=math.nan,
               tables_loaded=math.nan, started_at=time.time())
    steps_df = None
    t0 = time.perf_counter()
    use0 = _usage()
    n_tables = _tables_loaded() + len(cache)
    try:
        cfg = config_from_dict(run.config, f"run {run.run_id}")
        sc = run.scenario
        ss_spread, ss_fail, ss_noise = np.random.SeedSequence(run.seed).spawn(3)
        nominal = cfg.chains()
        load = cfg.load()
        plant_chains = _spread_chains(nominal, sc, np.random.default_rng(ss_spread))
        fails = _failures(run, nominal, np.random.default_rng(ss_fail))
        row["n_failed"] = float(len(fails))
        row["failures"] = json.dumps([list(f) for f in fails])
        d0 = cfg.plant.disturbance + sc.disturbance
        if sc.disturbance_schedule:
            ts = tuple(t for t, _ in sc.disturbance_schedule)
            vs = (d0,) + tuple(cfg.plant.disturbance + f for _, f in sc.disturbance_schedule)
            dist: Any = PiecewiseConstantDisturbance(ts, vs)
        else:
            dist = d0
        with budget.use(cfg.budget):
            ctl = build_controller(run.controller, cfg, sc, nominal, load, cache)
            p = cfg.plant
            plant = Plant(plant_chains if len(plant_chains) > 1 else plant_chains[0], load,
                          sc.x0, sc.v0, disturbance=dist, switch_on_time=p.switch_on_time,
                          switch_off_time=p.switch_off_time,
                          sample_dt=run.sample_dt if run.sample_dt > 0 else None)
            splant = _StudyPlant(plant, fails, sc.position_noise,
                                 np.random.default_rng(ss_noise))
            if fails and sc.inform_controller and hasattr(ctl, "set_chains"):
                ctl = _Informed(ctl, splant)
            t1 = time.perf_counter()
            row["setup_s"] = t1 - t0
            traj = run_loop(splant, ctl, run.t_final, control_period=p.control_period)
            row["run_s"] = time.perf_counter() - t1
        m = trajectory_metrics(traj, sc.reference, window=run.window)
        row.update({k: float(v) for k, v in m.to_dict().items()})
        row.update(_stats(traj.steps))
        if run.record_steps:
            steps_df = _steps_frame(traj)
        row["status"] = "ok"
    except Exception as exc:  # noqa: BLE001 - a failing run is recorded, the study goes on
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
        row["error"] = f"{type(exc).__name__}: {exc}{where}"
        steps_df = None
    row["tables_loaded"] = float(_tables_loaded() + len(cache) - n_tables)
    use1 = _usage()
    row.update(cpu_s=use1[0] - use0[0], page_faults=use1[1] - use0[1],
               preempted=use1[2] - use0[2])
    return RunResult(run.run_id, row, steps_df)


def execute_runs(runs: Sequence[RunSpec]) -> list[RunResult]:
    """Run a chunk of runs in order in this process (what a worker does with one task).

    Parameters
    ----------
    runs : sequence of RunSpec
        The chunk.

    Returns
    -------
    list of RunResult
    """
    return [execute_run(r) for r in runs]


WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""Environment of the local pool's worker processes (where the caller has not set these): one
thread per math library, as Dask's nanny does for its workers.  A worker is one process per core;
a BLAS thread pool in each oversubscribes the cores (on two cores shared by two such processes
and one other job, a 1.2 s MPC run took 2.7-3.0 s with the default threads, 2.4-2.5 s with one)."""


class _ChildEnv:
    """Set :data:`WORKER_ENV` in ``os.environ`` while the pool spawns, restore it afterwards.

    A spawned child copies the parent's environment when it starts, before it imports anything;
    an initializer would run too late (the child imports NumPy while unpickling it).
    """

    def __enter__(self) -> None:
        self.saved = {k: os.environ.get(k) for k in WORKER_ENV}
        for k, v in WORKER_ENV.items():
            os.environ.setdefault(k, v)

    def __exit__(self, *exc: object) -> None:
        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# --- scheduling ---------------------------------------------------------------------------------
def plan_chunks(runs: Sequence[RunSpec], workers: int, per_worker: int = 4,
                max_chunk: int = 4) -> list[list[RunSpec]]:
    """Split runs into tasks: each task holds runs of one table group (see :attr:`RunSpec.group`).

    Groups keep the order of their first run and are cut into tasks of
    ``min(max_chunk, ceil(remaining / (workers * per_worker)))`` runs, ``remaining`` the runs not
    yet in a task (guided self-scheduling): every worker gets work, results (which come back per
    task) arrive steadily, a task's runs are what a SIGKILL can lose, and the tasks shrink to
    single runs at the end, so no worker idles long while another finishes a large last task.  A group split over workers still builds its tables once per machine (the
    MPC's cut tables are cached on disk) unless two workers start it at the same instant.

    Parameters
    ----------
    runs : sequence of RunSpec
        The runs to do.
    workers : int
        Worker processes.
    per_worker : int
        Tasks per worker to aim for (smaller tasks balance better, larger ones share tables).
    max_chunk : int
        Most runs in one task.

    Returns
    -------
    list of list of RunSpec
    """
    if not runs:
        return []
    groups: dict[Any, list[RunSpec]] = {}
    for r in runs:
        groups.setdefault(r.group, []).append(r)
    chunks = []
    remaining = len(runs)
    per = max(1, workers) * max(1, per_worker)
    for g in groups.values():
        i = 0
        while i < len(g):
            size = max(1, min(max_chunk, math.ceil(remaining / per)))
            chunks.append(g[i:i + size])
            i += len(chunks[-1])
            remaining -= len(chunks[-1])
    return chunks


class _Progress:
    """Runs done / failed / skipped, throughput and ETA on the study logger (stderr)."""

    def __init__(self, name: str, total: int, skipped: int, interval: float = 2.0) -> None:
        self.name, self.total, self.skipped = name, total, skipped
        self.done = 0
        self.failed = 0
        self.t0 = time.perf_counter()
        self.last = -math.inf
        self.interval = interval

    def update(self, ok: bool, force: bool = False) -> None:
        self.done += 1
        self.failed += 0 if ok else 1
        now = time.perf_counter()
        if force or now - self.last >= self.interval or self.done == self.total:
            self.last = now
            el = now - self.t0
            rate = self.done / el if el > 0 else math.nan
            eta = (self.total - self.done) / rate if rate > 0 else math.nan
            logger.info("study %s: %d/%d runs done (%d failed, %d skipped as finished), "
                        "%.2f runs/s, elapsed %.0f s, ETA %.0f s", self.name, self.done,
                        self.total, self.failed, self.skipped, rate, el, eta)


def _serial(chunks: list[list[RunSpec]], workers: int, scheduler: str | None) -> Iterator[RunResult]:
    for ch in chunks:
        yield from execute_runs(ch)


PARENT_POLL_S = 0.5
"""How often a local-pool worker checks that the study's process is still alive."""


def _parent_watch(parent: int) -> None:
    """Initializer of a local-pool worker: exit as soon as the study's process is gone.

    A worker blocked on the pool's task queue never sees its parent die (every worker holds both
    ends of the queue's pipe), so a study killed with SIGKILL would leave its idle workers, each
    holding its solver tables, running for ever.  A daemon thread polls the parent's pid instead.
    """
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(3)

    threading.Thread(target=watch, name="dma-opt-parent-watch", daemon=True).start()


def _local(chunks: list[list[RunSpec]], workers: int, scheduler: str | None) -> Iterator[RunResult]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_parent_watch,
                             initargs=(os.getpid(),)) as pool:
        with _ChildEnv():  # the workers start on the first submissions
            pending = {pool.submit(execute_runs, ch) for ch in chunks}
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    yield from fut.result()
        except BrokenProcessPool as exc:
            raise EngineError(
                f"a worker process of the local pool died ({exc}); the runs finished so far are "
                "stored: run the study again to resume.  A script that calls run_study must "
                "do so under `if __name__ == \"__main__\":` (the pool's workers are spawned and "
                "import the script again)") from None
        finally:
            for fut in pending:
                fut.cancel()


def _connect(scheduler: str) -> Any:
    from dma_opt.errors import require

    distributed = require("distributed", "cluster", "the dask study engine")
    try:
        return distributed.Client(scheduler, timeout="5s")
    except (OSError, TimeoutError) as exc:
        raise EngineError(f"--scheduler {scheduler!r}: no Dask scheduler answered within 5 s "
                          f"({type(exc).__name__}: {exc})") from None
    except ValueError as exc:  # not an address: "missing port number in address 'foo'"
        raise EngineError(f"--scheduler must be a Dask scheduler's address such as "
                          f"tcp://10.0.0.1:8786 but is {scheduler!r} ({exc})") from None


def _check_scheduler(scheduler: str) -> None:
    """Raise EngineError within about 5 s if no Dask scheduler answers at ``scheduler``."""
    _connect(scheduler).close()


DASK_CONFIG = {"distributed.worker.profile.enabled": False,
               "distributed.admin.tick.interval": "1s",
               "distributed.admin.system-monitor.interval": "5s"}
"""The Dask configuration under which :func:`local_cluster` starts its cluster (see there)."""


def local_cluster(workers: int) -> Any:
    """The Dask ``LocalCluster`` that ``engine="dask"`` starts when no scheduler is given.

    One single-threaded worker process per ``workers``, set up for closed-loop runs:

    * no dashboard, and the scheduler's HTTP server (health and metrics routes) on a free port:
      its default 8787 is taken whenever another cluster runs (a notebook's), and Dask then
      warns on the user's stderr;
    * the workers' statistical profiler off: it walks the task's stack every 10 ms, 10-15 % of a
      run's time (``results/studies/bench_dask_worker.md``), and nobody reads its profiles;
    * the nanny's ``MALLOC_TRIM_THRESHOLD_=65536`` removed from the workers' environment (its
      math-library thread limits stay): setting it also turns off glibc's adaptive mmap
      threshold, so every array over 128 KiB is mapped and unmapped again, and a run takes
      8,000-10,000 page faults instead of about 700 (same benchmark).
    * the event-loop diagnostics of every Dask server (scheduler, nannies, workers) run less
      often (:data:`DASK_CONFIG`): each wakes its loop every 20 ms to time itself and every
      0.5 s to read the process's CPU and memory with psutil.  At two workers on two cores
      the study's process, which hosts the scheduler and the nannies, used 26 ms of CPU per run
      of about 0.9 s with Dask's defaults and 12 ms with the engine's settings (means of two
      rounds, ``results/studies/bench_study_dask_defaults.md``): CPU the workers cannot use.
      They only feed the dashboard (off) and the "event loop was unresponsive" warnings,
      which still fire.

    Parameters
    ----------
    workers : int
        Worker processes.

    Returns
    -------
    distributed.LocalCluster
    """
    from dma_opt.errors import require

    distributed = require("distributed", "cluster", "the dask study engine")
    import dask

    environ = {k: v for k, v in dask.config.get("distributed.nanny.pre-spawn-environ",
                                                {}).items() if k != "MALLOC_TRIM_THRESHOLD_"}
    with dask.config.set({**DASK_CONFIG, "distributed.nanny.pre-spawn-environ": environ}):
        return distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                        dashboard_address=None,
                                        scheduler_kwargs={"dashboard_address": ":0"})


DASK_TASKS_PER_WORKER = 3
"""Tasks the dask engine keeps submitted per worker thread: one running, the next ones ready."""


def _dask(chunks: list[list[RunSpec]], workers: int, scheduler: str | None) -> Iterator[RunResult]:
    from dma_opt.errors import require

    distributed = require("distributed", "cluster", "the dask study engine")
    cluster = None
    if scheduler:
        client = _connect(scheduler)
    else:
        cluster = local_cluster(workers)
        client = distributed.Client(cluster)
    try:
        # A window of tasks in flight, DASK_TASKS_PER_WORKER per worker thread the cluster has
        # now (a cluster that scales up gets more), each future dropped once its results are
        # here: the scheduler then releases the result from the worker's memory (a future held
        # to the end keeps every finished run's tables on the workers for the whole study).
        todo = iter(chunks)
        running = distributed.as_completed()
        in_flight = 0

        def fill() -> None:
            nonlocal in_flight
            window = DASK_TASKS_PER_WORKER * max(1, sum(client.nthreads().values()))
            while in_flight < window:
                nxt = next(todo, None)
                if nxt is None:
                    return
                running.add(client.submit(execute_runs, nxt, pure=False))
                in_flight += 1

        fill()
        for fut in running:
            results = fut.result()
            fut.release()
            del fut
            in_flight -= 1
            fill()
            yield from results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


_ENGINE_FUNCS: dict[str, Callable[..., Iterator[RunResult]]] = {
    "serial": _serial, "local": _local, "dask": _dask}


@dataclass(frozen=True)
class StudyOutcome:
    """What :func:`run_study` did.

    Attributes
    ----------
    out : pathlib.Path
        The store.
    n_runs : int
        Runs of the spec.
    n_run : int
        Runs executed now.
    n_skipped : int
        Runs found finished in the store.
    n_failed : int
        Runs of the spec whose status is ``error`` (now or before).
    elapsed_s : float
        Wall time of this call.
    n_left : int
        Runs neither finished before nor run now (left for a later call by ``max_runs``).
    """

    out: Path
    n_runs: int
    n_run: int
    n_skipped: int
    n_failed: int
    elapsed_s: float
    n_left: int = 0


def run_study(
    spec: StudySpec | str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    engine: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    retry_failed: bool = False,
    max_runs: int | None = None,
    progress: bool = True,
) -> StudyOutcome:
    """Run every run of ``spec`` not yet in the store ``out`` and write the results there.

    Parameters
    ----------
    spec : StudySpec or path-like
        The study (a path is read with :func:`~dma_opt.studies.spec.load_spec`).
    out : path-like
        The store folder (created); see :mod:`dma_opt.studies.store`.
    engine : {"local", "dask", "serial"}
        A local process pool (default), Dask, or this process.
    workers : int, optional
        Worker processes (default: the CPU count; ignored with ``scheduler``).
    scheduler : str, optional
        Address of a running Dask scheduler (``engine="dask"`` only).
    retry_failed : bool
        Run again the runs stored with ``status = "error"``.
    max_runs : int, optional
        Run at most this many of the missing runs (the rest stay for the next call).
    progress : bool
        Log progress (runs done/failed, runs/s, ETA) on the ``dma_opt.studies`` logger; a stderr
        handler is attached for the call when logging is not configured.

    Returns
    -------
    StudyOutcome

    Raises
    ------
    ConfigError
        An invalid spec (before anything runs).
    ParameterError
        Bad engine, workers or scheduler arguments.
    EngineError
        The engine cannot run (e.g. no scheduler at the address, within 5 s).
    """
    from dma_opt.studies.store import StudyStore

    t0 = time.perf_counter()
    if engine not in ENGINES:
        raise ParameterError(f"engine must be one of {', '.join(ENGINES)} but is {engine!r}")
    if scheduler is not None and engine != "dask":
        raise ParameterError(f"scheduler = {scheduler!r} needs engine = 'dask' but engine is "
                             f"{engine!r}")
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ParameterError(f"workers must be an integer >= 1 but is {workers!r}")
    if max_runs is not None and max_runs < 0:
        raise ParameterError(f"max_runs must be >= 0 but is {max_runs!r}")
    if not isinstance(spec, StudySpec):
        spec = load_spec(spec)
    runs = spec.runs()
    if scheduler:
        _check_scheduler(scheduler)  # before the store exists: an unreachable one leaves nothing
    handler = None
    if progress and not logger.hasHandlers():
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    try:
        with StudyStore.open(out, spec, runs) as store:
            if store.replaced is not None and progress:
                logger.info("study %s: %s held another spec of this study (%d runs, %d shared "
                            "with this one); the store now follows this spec, and the other "
                            "runs stay in runs/", spec.name, out, *store.replaced)
            status = store.statuses()
            todo = [r for r in runs if r.run_id not in status
                    or (retry_failed and status[r.run_id] != "ok")]
            skipped = len(runs) - len(todo)  # finished before (and not to be retried)
            n_left = 0
            if max_runs is not None:
                n_left = max(0, len(todo) - max_runs)
                todo = todo[:max_runs]
            prog = _Progress(spec.name, len(todo), skipped)
            if progress:
                logger.info("study %s: %d runs (%d points x %d scenarios x %d controllers x %d "
                            "repeats), %d to run%s, engine %s with %s worker(s)", spec.name,
                            len(runs), spec.n_points, len(spec.scenarios), len(spec.controllers),
                            spec.repeats, len(todo),
                            f" ({n_left} left for later by max_runs)" if n_left else "", engine,
                            "the scheduler's" if scheduler else (1 if engine == "serial" else workers))
            chunks = plan_chunks(todo, workers if engine != "serial" else 1)
            n_run = 0
            results = _ENGINE_FUNCS[engine](chunks, workers, scheduler) if chunks else iter(())
            for res in results:  # nothing to run: no pool or cluster is started
                store.write(res)
                n_run += 1
                if progress:
                    prog.update(res.row["status"] == "ok")
                if res.row["status"] != "ok":
                    logger.warning("study %s: run %s (%s, %s) failed: %s", spec.name, res.run_id,
                                   res.row["controller"], res.row["scenario"], res.row["error"])
            table = store.consolidate()
            n_failed = int((table["status"] != "ok").sum()) if len(table) else 0
    finally:
        if handler is not None:
            logger.removeHandler(handler)
    return StudyOutcome(Path(out), len(runs), n_run, skipped, n_failed,
                        time.perf_counter() - t0, n_left)


def plain_loop(runs: Iterable[RunSpec]) -> list[RunResult]:
    """The same runs one after the other in this process, without engine or store (benchmarks).

    Parameters
    ----------
    runs : iterable of RunSpec
        The runs.

    Returns
    -------
    list of RunResult
    """
    return [execute_run(r) for r in runs]

