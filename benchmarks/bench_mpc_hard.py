"""Benchmark: the exact MPC search on hard instances, with MIP solvers as peers.

    .venv/bin/python benchmarks/bench_mpc_hard.py [--quick] [--seed 12] [--out FILE]

Instances (seeded; every draw comes from ``numpy.random.default_rng(seed)``), default actuator
(four units of six, 210 patterns), return spring, canonical weights, ``l1`` cost, proven relative
gap 1e-4, a per-solve time limit (1 s, ``--quick`` 0.3 s), no warm start:

* ``cold``: random cold states, ``x0`` uniform in [82, 98] mm, ``v0`` uniform in +-80 mm/s, a
  random previous pattern that is physically possible there (its ultimate length is at least
  ``x0``), held a random 1..3 steps, disturbance 0 or +-0.4 N; horizons 3, 5, 10, 20, 30,
  minimum dwell 1 (none) and 3.
* ``transient``: the states (measured position and velocity, commanded pattern, how long it was
  held) the paper's baseline controller passes through on the exact plant in its first 0.6 s
  from 95 mm at rest, without and with a -1.5 N disturbance (Fig. 10 and 12 of the paper).
* ``ref_step`` / ``ref_sine``: a moving reference over the horizon (a step between two random
  levels at a random step, or a 5 Hz sine of 4 mm amplitude about 90 mm); the cut tables for the
  reference levels (or the reference-free table for the sine) are prepared before the solve, as
  :class:`~dma_opt.control.mpc.controller.HybridMPC` does.
* ``failed``: one to three random motor units failed (the units differ, so patterns are ordered:
  up to 2,401 of them); ``failed_varied`` adds +-5 % lobe stiffness variation between units.
* ``pair`` / ``pair_dist``: the antagonistic pair (44,100 joint patterns) about 95 mm, without
  and with a -1 N disturbance.
* ``infeasible`` / ``infeasible_deep``: states from which the hard constraints cannot be met
  (moving fast towards a position bound; or, deep, the -1.5 N closed loop's situation where
  every plan leaves the window only after several steps); the time to prove infeasibility.
  ``infeasible_soft`` / ``infeasible_deep_soft``: the same states with the soft window
  (``MPCSettings.window = "soft"``): the time to the least-violating plan (``window_violated``).

Per cell: solve time median / p95 / max (ms), nodes, the largest proven gap, the statuses, how
many plans re-price exactly with :func:`~dma_opt.control.mpc.problem.evaluate_plan` (objective
within 1e-9 relative, feasible), and the cell's peak RSS (the process's resident high-water mark,
reset before each cell where Linux allows it, so solver builds count).  Cells at ``T <= 3`` are
checked against exhaustive enumeration (the test suite's independent NumPy enumerator, looped over
the first step at T = 3).

Peers in the same run: HiGHS and SCIP on the per-unit convex-hull MILP (the best formulation of
``results/mpc``), with a time limit (10 s, ``--quick`` 3 s), on the first instances of some cells;
their objectives are compared with the search's.

Instances per cell: 12 (``--quick`` 4), and 20 for the cells with targets (cold, T = 10 with
dwell 1 and 3, T = 20 with dwell 3).

First incumbents: on those three cells, the same instances with no first incumbent, the cheap
plans (default), a beam search of width 16 added, and the optimum as warm start (the ceiling).
Memory: the chain hull of two failed_varied chains built from every pattern's points (the
construction before) and from the per-level force envelope (now), peak traced allocation.

Tail value tables: on the three cells with targets, the same instances without the tables
(``tail_steps = 0``, the search before them) and with them (the default), interleaved; every
table the instances need is built before their solves and its build time reported (in the main
table too: each cell's solver builds its tables before its first solve, outside any solve time).

Anytime: the same cold instances solved with 2, 5 and 10 ms deadlines; the distribution of the
proven gap (and how many solves end with no plan at all).

Both cores: on the three cells with targets, the same instances solved in one thread and split
over two (``SearchSolver(threads=2)``), interleaved, with the process's CPU time over the wall time
(whether the second core was free).

Closed loop: :class:`HybridMPC` on the exact plant (the study's controller: dwell 3, delay
compensation, disturbance estimate) at T = 10 and 20 from 95 mm (T = 20 also without the tail
value tables, and with the search in two threads), each loop starting with no tail table in the
process: built in the loop (at construction for no disturbance, in the background for the other
disturbance bins: the first run on a machine), or, in the rows "from the disk cache", read from
it (the same loop run once before, untimed: every later run on a machine); the antagonistic pair with
a -1 N disturbance at T = 10, and the unreachable reference of Fig. 12 (-1.5 N, 3 s) with the
hard and the soft window (the hard one falls back on the steps it proves infeasible): per-step
solve time, statuses, fallbacks.

The targets are printed beside the measurements; a cell that misses one says by how much.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib.util
import math
import os
import platform
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# the tail tables' build times are part of what this benchmark reports: build them, do not read
# them from the disk cache that an earlier run (or any MPC of this machine) filled
os.environ["DMA_OPT_TAIL_CACHE_MB"] = "0"

from dma_opt.control.mpc.problem import MPCProblem, MPCResult, MPCSettings, evaluate_plan
from dma_opt.control.mpc.search import SearchSolver
from dma_opt.errors import MissingExtraError
from dma_opt.model import default_chain
from dma_opt.model.chain import Chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad
from dma_opt.model.pattern_sets import chain_patterns
from dma_opt.model.prediction import PredictionModel

ROOT = Path(__file__).resolve().parents[1]
DT = 0.01


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def reset_peak_rss() -> bool:
    """Reset the kernel's resident-memory high-water mark (Linux ``clear_refs``; False if not
    possible), so :func:`cell_peak_rss_mib` reports the peak of what runs after it."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def cell_peak_rss_mib() -> float:
    """Resident-memory high-water mark since :func:`reset_peak_rss` (``VmHWM``, MiB); the
    process's peak so far where ``/proc`` is not available."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return peak_rss_mib()


def _load_enumerator():
    """The test suite's exhaustive enumerator (independent of the search and the MIPs)."""
    path = ROOT / "tests" / "control" / "mpc" / "_enumerate.py"
    spec = importlib.util.spec_from_file_location("_bench_enumerate", path)
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod.enumerate_optimum


def enumerate_t3(problem: MPCProblem, enumerate_optimum) -> float:
    """Exact optimum by enumeration: directly for T <= 2, over the first pattern at T = 3."""
    s = problem.settings
    if s.horizon <= 2:
        return enumerate_optimum(problem, max_sequences=10_000_000)[0]
    if s.horizon != 3 or len(problem.model.chains) != 1:
        raise ValueError("enumeration only for one chain and T <= 3")
    chain = problem.model.chains[0]
    pats = chain_patterns(chain, s.max_level)
    sub_st = dataclasses.replace(s, horizon=2, time_limit=None)
    best = math.inf
    for p in pats:
        # first step by evaluate_plan on a T = 1 problem (the reference definition)
        one = MPCProblem(problem.model, dataclasses.replace(s, horizon=1, time_limit=None),
                         problem.x0, problem.v0, problem.previous, held=problem.held,
                         reference=problem.reference[:1], disturbance=problem.disturbance)
        ev = evaluate_plan(one, [p])
        if not ev.feasible:
            continue
        same = np.array_equal(np.sort(p), np.sort(problem.previous[0]))
        if s.min_dwell > 1 and not same and problem.held < s.min_dwell:
            continue
        held = problem.held + 1 if same else 1
        x1, v1 = ev.states[1]
        sub = MPCProblem(problem.model, sub_st, float(x1), float(v1), (p,), held=int(held),
                         reference=problem.reference[1:], disturbance=problem.disturbance)
        val, _ = enumerate_optimum(sub, max_sequences=10_000_000)
        best = min(best, ev.objective + val)
    return best


# --- instances ---------------------------------------------------------------------------------
@dataclass
class Instance:
    """One problem of a cell: the solver key, the problem and what the solver must prepare."""

    key: tuple
    problem: MPCProblem
    prepare: list = field(default_factory=list)


def _possible_previous(rng, chain: Chain, pats: np.ndarray, length: float) -> np.ndarray:
    """A random pattern that can be held at ``length`` (its ultimate length is not below it)."""
    ult = chain.table(pats).ultimate_length()
    ok = np.flatnonzero(ult >= length)
    return pats[rng.choice(ok)].copy()


def _failed_chain(rng, vary: bool = False) -> Chain:
    """The default chain with one to three random motor units failed (``vary``: lobe stiffness
    also differs by up to +-5 % between units, manufacturing variation)."""
    from dataclasses import replace

    u = default_chain().units[0]
    n_fail = int(rng.integers(1, 4))
    cells = {int(c) for c in rng.choice(4 * u.n_motor_units, size=n_fail, replace=False)}
    units = []
    for i in range(4):
        mask = [i * u.n_motor_units + j in cells for j in range(u.n_motor_units)]
        ui = u.with_failed(mask)
        if vary:
            ui = replace(ui, stiffness=float(105.0 * rng.uniform(0.95, 1.05)))
        units.append(ui)
    return Chain(units)


def make_cold(rng, n: int, T: int, dwell: int, tl: float, kind: str = "cold",
              n_chains: int = 1) -> list[Instance]:
    """Random cold states (module docstring), optionally with failed motor units or a moving ref.

    ``kind`` in {"cold", "ref_step", "ref_sine", "failed", "failed_varied"}; the failed kinds
    draw ``n_chains`` chains and spread the ``n`` states over them.
    """
    out = []
    chains = [_failed_chain(rng, kind == "failed_varied") if kind.startswith("failed")
              else default_chain() for _ in range(n_chains)]
    for i in range(n):
        chain = chains[i % n_chains]
        pats = chain_patterns(chain, None)
        x0 = float(rng.uniform(0.082, 0.098))
        v0 = float(rng.uniform(-0.08, 0.08))
        d = float(rng.choice([0.0, 0.4, -0.4]))
        prev = _possible_previous(rng, chain, pats, x0)
        held = int(rng.integers(1, 4))
        ref = None
        prep: list = []
        st = MPCSettings(horizon=T, min_dwell=dwell, time_limit=tl)
        if kind == "ref_step":
            a, b = (float(v) for v in np.round(rng.uniform(0.084, 0.096, 2), 4))
            k = int(rng.integers(1, T))
            ref = np.where(np.arange(T) < k, a, b)
            prep = [(a, a), (b, b), (a, b)]
        elif kind == "ref_sine":
            t0 = float(rng.uniform(0.0, 0.2))
            ref = 0.090 + 0.004 * np.sin(2 * np.pi * 5.0 * (t0 + DT * np.arange(1, T + 1)))
            prep = [None]
        model = PredictionModel(chain, ReturnSpringLoad(), DT)
        pr = MPCProblem(model, st, x0, v0, (prev,), held=held, reference=ref, disturbance=d)
        out.append(Instance(("spring", repr(chain), st), pr, prep))
    return out


class _Recorder:
    """Wraps a controller and keeps every measurement it is given (to harvest transient states)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.seen: list = []

    def reset(self) -> None:
        self.inner.reset()
        self.seen = []

    def step(self, measurement):
        self.seen.append(measurement)
        return self.inner.step(measurement)


def make_transient(n: int, T: int, dwell: int, tl: float) -> list[Instance]:
    """States the paper's baseline passes through (module docstring)."""
    from dma_opt.control.baseline import BaselineController
    from dma_opt.sim.closed_loop import run_closed_loop

    chain = default_chain()
    load = ReturnSpringLoad()
    st = MPCSettings(horizon=T, min_dwell=dwell, time_limit=tl)
    out: list[Instance] = []
    per = max(1, n // 2)
    for d in (0.0, -1.5):
        rec = _Recorder(BaselineController(chain, load))
        run_closed_loop(chain, load, rec, 0.095, 0.0, 0.6, disturbance=d)
        meas = rec.seen
        idx = np.unique(np.linspace(1, len(meas) - 1, per).astype(int))
        model = PredictionModel(chain, load, DT)
        for i in idx:
            m = meas[i]
            prev = np.asarray(m.commanded[0], dtype=np.int64)
            held = 1
            for j in range(i - 1, 0, -1):
                if np.array_equal(np.sort(meas[j].commanded[0]), np.sort(prev)):
                    held += 1
                else:
                    break
            pr = MPCProblem(model, st, float(m.position), float(m.velocity), (prev,), held=held,
                            disturbance=d)
            out.append(Instance(("spring", repr(chain), st), pr))
    return out[:n]


def make_pair(rng, n: int, T: int, dwell: int, tl: float, d: float) -> list[Instance]:
    """The antagonistic pair about 95 mm (reference), cold states."""
    chain = default_chain()
    load = AntagonisticLoad()
    pats = chain_patterns(chain, None)
    st = MPCSettings(horizon=T, min_dwell=dwell, time_limit=tl, reference=0.095,
                     x_min=0.084, x_max=0.106)
    model = PredictionModel((chain, chain), load, DT)
    out = []
    for _ in range(n):
        x0 = float(rng.uniform(0.089, 0.099))
        v0 = float(rng.uniform(-0.05, 0.05))
        pa = _possible_previous(rng, chain, pats, x0)
        pb = _possible_previous(rng, chain, pats, load.fixture_distance - x0)
        pr = MPCProblem(model, st, x0, v0, (pa, pb), held=int(rng.integers(1, 4)),
                         disturbance=d)
        out.append(Instance(("pair", st), pr))
    return out


def make_infeasible(rng, n: int, T: int, dwell: int, tl: float, deep: bool = False
                    ) -> list[Instance]:
    """States from which no plan keeps the window.

    Shallow: moving fast towards a bound, no pattern can stop the mass in one step.  ``deep``: the
    situation of the -1.5 N closed loop (Fig. 12), moving at 160-190 mm/s towards the lower bound
    8-10 mm away with a -1.0 to -1.2 N disturbance: a tension-only chain cannot push, so every
    plan leaves the window, but only after several steps.
    """
    chain = default_chain()
    pats = chain_patterns(chain, None)
    st = MPCSettings(horizon=T, min_dwell=dwell, time_limit=tl)
    out = []
    for i in range(n):
        d = 0.0
        if deep:
            x0, v0 = float(rng.uniform(0.0835, 0.0845)), float(rng.uniform(-0.19, -0.17))
            d = float(rng.uniform(-1.2, -1.0))
        elif i % 2 == 0:
            x0, v0 = float(rng.uniform(0.097, 0.0995)), float(rng.uniform(0.2, 0.4))
        else:
            x0, v0 = float(rng.uniform(0.0765, 0.079)), float(rng.uniform(-0.4, -0.2))
        model = PredictionModel(chain, ReturnSpringLoad(), DT)
        prev = _possible_previous(rng, chain, pats, x0)
        pr = MPCProblem(model, st, x0, v0, (prev,), held=int(rng.integers(1, 4)), disturbance=d)
        out.append(Instance(("spring", repr(chain), st), pr))
    return out


# --- solving -----------------------------------------------------------------------------------
class Solvers:
    """One SearchSolver per (load, chain, settings); build times recorded, never in a solve."""

    def __init__(self) -> None:
        self._cache: dict = {}
        self.build_s: dict = {}
        self.tail_s: list = []  # (cell, T, dwell, s) per tail table built

    def get(self, inst: Instance, label: str = "") -> SearchSolver:
        key = inst.key
        if key not in self._cache:
            t0 = time.perf_counter()
            s = SearchSolver(inst.problem.model, inst.problem.settings)
            s.warmup()
            self._cache[key] = s
            st = inst.problem.settings
            self.build_s[(label, st.horizon, st.min_dwell, len(self.build_s))] = \
                time.perf_counter() - t0
        s = self._cache[key]
        if inst.prepare:
            s.prepare(inst.prepare)
        pr = inst.problem
        ref = np.asarray(pr.reference, dtype=float)
        built = s.prepare_tail(float(ref[-1]), float(pr.disturbance))
        if built > 0.0:
            self.tail_s.append((label, pr.settings.horizon, pr.settings.min_dwell, built))
        return s

    def clear(self) -> None:
        """Drop every solver and the search's process-wide cut-table cache (memory per cell)."""
        from dma_opt.control.mpc import search

        self._cache.clear()
        search._CUT_CACHE.clear()


def with_limit(solver: SearchSolver, settings: MPCSettings) -> SearchSolver:
    """The same solver (same cut tables) for settings that differ only in the time limit."""
    other = copy.copy(solver)
    other.settings = settings
    return other


def reprice_ok(problem: MPCProblem, res: MPCResult) -> bool:
    """The plan's cost and feasibility by :func:`evaluate_plan` agree with the solver's."""
    if res.plan.shape[0] == 0:
        return True
    plan = [tuple(row) for row in res.plan] if len(problem.model.chains) > 1 else \
        [row[0] for row in res.plan]
    ev = evaluate_plan(problem, plan)
    same_violation = abs(ev.window_violation - res.window_violation) <= 1e-12
    return (ev.feasible and same_violation
            and abs(ev.objective - res.objective) <= 1e-9 * max(1.0, abs(ev.objective)))


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else math.nan


@dataclass
class CellResult:
    name: str
    T: int
    dwell: int
    n: int
    times_ms: np.ndarray
    nodes: np.ndarray
    gap_max: float
    statuses: dict
    reprice: str
    enum: str
    rss: float
    objectives: list


def run_cell(name: str, insts: list[Instance], solvers: Solvers, enum=None) -> CellResult:
    times, nodes, gaps, stat, objs = [], [], [], {}, []
    ok = 0
    enum_ok = enum_n = 0
    for inst in insts:
        solver = solvers.get(inst, name)
        res = solver.solve(inst.problem)
        times.append(res.solve_time_s * 1e3)
        nodes.append(res.nodes)
        if math.isfinite(res.gap):
            gaps.append(res.gap)
        stat[res.status] = stat.get(res.status, 0) + 1
        ok += reprice_ok(inst.problem, res)
        objs.append(res.objective)
        if enum is not None:
            val = enumerate_t3(inst.problem, enum)
            enum_n += 1
            if res.status == "optimal":
                enum_ok += (abs(val - res.objective) <= 1e-4 * max(abs(val), 1e-9) + 1e-9) and \
                    res.bound <= val + 1e-9
            elif res.status == "infeasible":
                enum_ok += not math.isfinite(val)
    st = insts[0].problem.settings
    return CellResult(name, st.horizon, st.min_dwell, len(insts), np.array(times),
                      np.array(nodes), max(gaps) if gaps else math.nan, stat,
                      f"{ok}/{len(insts)}", f"{enum_ok}/{enum_n}" if enum is not None else "",
                      cell_peak_rss_mib(), objs)


def soft_copies(insts: list[Instance]) -> list[Instance]:
    """The same instances with the soft window (``MPCSettings.window = "soft"``)."""
    out = []
    for inst in insts:
        st = dataclasses.replace(inst.problem.settings, window="soft")
        out.append(Instance((*inst.key[:-1], st), dataclasses.replace(inst.problem, settings=st),
                            inst.prepare))
    return out


def infeasibility_rows(cells: list[tuple[str, list[Instance]]]) -> list[str]:
    """Time to prove infeasibility with and without the up-front reachability check.

    The same solver's cut tables serve both (``reachability=False`` leaves the proof to the
    whole-horizon relaxation LP, the cutoff and the search, as before the check existed).
    """
    rows = []
    for name, insts in cells:
        base = insts[0].problem
        on = SearchSolver(base.model, base.settings)
        off = SearchSolver(base.model, base.settings, reachability=False)
        for s in (on, off):
            s.warmup()
            s.prepare_root()
        t_on, t_off, agree = [], [], 0
        for inst in insts:
            a = on.solve(inst.problem)
            b = off.solve(inst.problem)
            t_on.append(a.solve_time_s * 1e3)
            t_off.append(b.solve_time_s * 1e3)
            agree += a.status == b.status
        ton, toff = np.array(t_on), np.array(t_off)
        rows.append(f"| {name} | {len(insts)} | {np.median(toff):.3f} | {toff.max():.2f} | "
                    f"{np.median(ton):.3f} | {ton.max():.2f} | {agree}/{len(insts)} | "
                    f"{'met' if ton.max() <= 10 else f'missed by {ton.max() - 10:.1f} ms'} |")
        print(rows[-1], flush=True)
    return rows


def peer_rows(insts: list[Instance], objs: list[float], names: list[str], tl: float) -> list[str]:
    """HiGHS/SCIP on the per-unit hull for the given instances (time limit ``tl``)."""
    from dma_opt.control.mpc import make_solver

    rows = []
    for name in names:
        try:
            base = insts[0].problem
            st = dataclasses.replace(base.settings, time_limit=tl)
            solver = make_solver(name, base.model, st)
        except MissingExtraError as exc:  # a missing extra: say so in the table
            rows.append(f"| {name} | - | - | - | not available: {exc} |")
            continue
        for inst, sv in zip(insts, objs, strict=False):
            pr = dataclasses.replace(inst.problem, settings=dataclasses.replace(
                inst.problem.settings, time_limit=tl))
            res = solver.solve(pr)
            same = (math.isfinite(res.objective) and math.isfinite(sv)
                    and abs(res.objective - sv) <= 1e-4 * max(abs(sv), 1e-9))
            rows.append(
                f"| {name} | T={pr.horizon} dwell={pr.settings.min_dwell} | "
                f"{res.solve_time_s:.2f} | {res.objective:.6f} ({res.status}, gap "
                f"{res.gap:.2g}) | search {sv:.6f}; {'same' if same else 'differs'}; "
                f"re-priced {'ok' if reprice_ok(pr, res) else 'MISMATCH'} |")
            print(rows[-1], flush=True)
    return rows


def anytime_rows(insts: list[Instance], solvers: Solvers, deadlines: list[float]) -> list[str]:
    rows = []
    for dl in deadlines:
        gaps, noplan, times = [], 0, []
        for inst in insts:
            base = solvers.get(inst, "cold")
            st = dataclasses.replace(inst.problem.settings, time_limit=dl)
            solver = with_limit(base, st)
            pr = dataclasses.replace(inst.problem, settings=st)
            res = solver.solve(pr)
            times.append(res.solve_time_s * 1e3)
            if res.status == "infeasible":
                gaps.append(0.0)
            elif res.plan.shape[0] == 0:
                noplan += 1
            else:
                gaps.append(res.gap)
        g = np.array(gaps)
        st0 = insts[0].problem.settings
        rows.append(
            f"| T={st0.horizon} dwell={st0.min_dwell} | {dl * 1e3:.0f} | {len(insts)} | "
            f"{_pct(g, 50):.2g} | {_pct(g, 95):.2g} | {g.max() if g.size else math.nan:.2g} | "
            f"{int(np.sum(g <= 1e-4))} | {noplan} | {max(times):.1f} |")
        print(rows[-1], flush=True)
    return rows


def closed_loop_rows(steps: int, quick: bool, only_return: bool = False,
                     peaks: list | None = None) -> list[str]:
    from dma_opt.control.mpc import HybridMPCOptions, make_mpc
    from dma_opt.control.records import solve_stats
    from dma_opt.sim.closed_loop import run_closed_loop
    from dma_opt.studies.mpc_study import default_settings

    rows = []
    chain = default_chain()
    cases = [("return 95->90 mm", ReturnSpringLoad(), (chain,), 0.095, 0.090, 0.0, 10, "hard"),
             ("return 95->90 mm", ReturnSpringLoad(), (chain,), 0.095, 0.090, 0.0, 20, "hard"),
             ("return 95->90 mm, without tail tables", ReturnSpringLoad(), (chain,), 0.095,
              0.090, 0.0, 20, "hard"),
             ("return 95->90 mm, search in 2 threads", ReturnSpringLoad(), (chain,), 0.095,
              0.090, 0.0, 20, "hard"),
             ("return 95->90 mm, tail tables from the disk cache", ReturnSpringLoad(), (chain,),
              0.095, 0.090, 0.0, 20, "hard"),
             ("return 95->90 mm, tail tables from the disk cache, search in 2 threads",
              ReturnSpringLoad(), (chain,), 0.095, 0.090, 0.0, 20, "hard"),
             ("pair 90->95 mm, d = -1 N", AntagonisticLoad(), (chain, chain), 0.090, 0.095,
              -1.0, 5 if quick else 10, "hard"),
             ("Fig. 12 95->90 mm, d = -1.5 N, hard window", ReturnSpringLoad(), (chain,), 0.095,
              0.090, -1.5, 10, "hard"),
             ("Fig. 12 95->90 mm, d = -1.5 N, soft window", ReturnSpringLoad(), (chain,), 0.095,
              0.090, -1.5, 10, "soft")]
    if only_return:
        cases = cases[:6]
    from dma_opt.control.mpc import search as search_mod

    saved_dir = os.environ.get("DMA_OPT_CACHE_DIR")
    disk = _tail_disk_cache()
    try:
        for name, load, chains, x0, ref, d, T, window in cases:
            from_disk = "from the disk cache" in name

            def loop(load=load, chains=chains, x0=x0, ref=ref, d=d, T=T, window=window,
                     name=name):
                # every loop starts with no tail table in this process (the rows before must
                # not hand it theirs): built in the loop, or read from the disk cache
                search_mod._TAIL_CACHE.clear()
                t0 = time.perf_counter()
                opts = HybridMPCOptions(solver_options={"threads": 2}) if "2 threads" in name \
                    else (HybridMPCOptions(solver_options={"tail_steps": 0})
                          if "without tail" in name else None)
                ctl = make_mpc(chains, load, default_settings(ref, T, 1.0, window=window), opts)
                build = time.perf_counter() - t0
                n_steps = 300 if name.startswith("Fig. 12") else steps  # the study's 3 s
                run_closed_loop(chains if len(chains) > 1 else chains[0], load, ctl, x0, 0.0,
                                n_steps * DT - DT / 2, disturbance=d)
                return ctl, build

            if from_disk:
                os.environ["DMA_OPT_TAIL_CACHE_MB"] = str(TAIL_DISK_MB)
                loop()  # the same loop once, untimed: every table it meets is stored
            reset_peak_rss()
            try:
                ctl, build = loop()
            finally:
                os.environ["DMA_OPT_TAIL_CACHE_MB"] = "0"
            s = solve_stats(ctl.records)
            rows.append(f"| {name} | {T} | {s['steps']} | {s['solve_ms_median']:.2f} | "
                        f"{s['solve_ms_p95']:.2f} | {s['solve_ms_max']:.1f} | "
                        f"{s['nodes_median']:.0f} | {s['gap_max']:.2g} | {s['statuses']} | "
                        f"{s['fallbacks']} | {build:.1f} | {cell_peak_rss_mib():.0f} | "
                        f"{_loop_note(name, T, s['solve_ms_median'], s['solve_ms_p95'])} |")
            if peaks is not None:
                peaks.append(cell_peak_rss_mib())
            print(rows[-1], flush=True)
    finally:
        disk.cleanup()
        if saved_dir is None:
            os.environ.pop("DMA_OPT_CACHE_DIR", None)
        else:
            os.environ["DMA_OPT_CACHE_DIR"] = saved_dir
    return rows


TAIL_DISK_MB = 512


def _tail_disk_cache():
    """A temporary cache folder for the "from the disk cache" rows: its cut tables are the
    user's (a link to the same folder), its tail tables start empty (this benchmark builds them
    everywhere else).  Returns the TemporaryDirectory; while it lives, DMA_OPT_CACHE_DIR names
    it."""
    import tempfile

    from dma_opt.control.mpc.cache import cache_dir

    tmp = tempfile.TemporaryDirectory(prefix="bench_mpc_hard_tails_")
    cuts = cache_dir()
    if cuts is not None:
        cuts.mkdir(parents=True, exist_ok=True)
        os.symlink(cuts, Path(tmp.name) / cuts.name)
    os.environ["DMA_OPT_CACHE_DIR"] = tmp.name
    return tmp


INCUMBENT_VARIANTS = ("dive only", "cheap plans (default)", "cheap + beam 16",
                      "ceiling: the optimum as warm start")


def incumbent_rows(insts: list[Instance], solvers: Solvers) -> list[str]:
    """The first-incumbent lever on the same cold instances, interleaved per instance.

    ``dive only``: no first incumbent (``first_incumbent=False``), the search's first dive
    finds one; ``cheap plans``: the held, constant and PD-rollout plans (the default);
    ``cheap + beam 16``: and a beam search of width 16 over the search's own bounds
    (``beam_width=16``); ``ceiling``: the default solve's optimum given as the warm start, the
    least any incumbent can leave to prove (only where that solve was proven optimal).  Every
    variant shares the solver's cut tables.
    """
    base = solvers.get(insts[0], "cold")
    dive = copy.copy(base)
    dive.first_incumbent = False
    beam = copy.copy(base)
    beam.beam_width = 16
    times = {v: [] for v in INCUMBENT_VARIANTS}
    nodes = {v: [] for v in INCUMBENT_VARIANTS}
    proven = {v: 0 for v in INCUMBENT_VARIANTS}
    differ = 0
    for inst in insts:
        pr = inst.problem
        ref = base.solve(pr)
        got = {"cheap plans (default)": ref, "dive only": dive.solve(pr),
               "cheap + beam 16": beam.solve(pr)}
        if ref.status == "optimal":
            got["ceiling: the optimum as warm start"] = base.solve(pr, warm_start=ref.plan)
        for v, r in got.items():
            times[v].append(r.solve_time_s * 1e3)
            nodes[v].append(r.nodes)
            proven[v] += r.status in ("optimal", "infeasible")
        opts = [r.objective for r in got.values() if r.status == "optimal"]
        if opts and max(opts) - min(opts) > 2e-4 * max(abs(min(opts)), 1e-9):
            differ += 1
    st = insts[0].problem.settings
    rows = []
    for v in INCUMBENT_VARIANTS:
        t = np.array(times[v])
        if not t.size:
            continue
        rows.append(f"| T={st.horizon} dwell={st.min_dwell} | {v} | {t.size} | "
                    f"{np.median(t):.2f} | {_pct(t, 95):.2f} | {t.max():.1f} | "
                    f"{int(np.sum(nodes[v]))} | {proven[v]} | "
                    f"{'all equal' if differ == 0 else f'{differ} differ'} |")
        print(rows[-1], flush=True)
    return rows


def _without_with(insts: list[Instance], off, on) -> tuple[dict[str, list], int]:
    """Each instance solved without, then with, a search feature (interleaved, so both see the
    same machine): the results per side and how many proven optima differ by more than the gap."""
    res: dict[str, list] = {"without": [], "with": []}
    differ = 0
    for inst in insts:
        b = off.solve(inst.problem)
        a = on.solve(inst.problem)
        res["without"].append(b)
        res["with"].append(a)
        if a.status == b.status == "optimal" and \
                abs(a.objective - b.objective) > 2e-4 * max(abs(b.objective), 1e-9):
            differ += 1
    return res, differ


def hold_rows(insts: list[Instance], solvers: Solvers) -> list[str]:
    """The same instances without and with the hold lookahead (``hold_lookahead``), interleaved
    per instance, sharing the solver's cut tables."""
    on = solvers.get(insts[0], "cold")
    off = copy.copy(on)
    off.hold_lookahead = False
    res, differ = _without_with(insts, off, on)
    st = insts[0].problem.settings
    rows = []
    for name, rs in res.items():
        t = np.array([r.solve_time_s * 1e3 for r in rs])
        rows.append(f"| T={st.horizon} dwell={st.min_dwell} | {name} | {len(rs)} | "
                    f"{np.median(t):.2f} | {_pct(t, 95):.2f} | {t.max():.1f} | "
                    f"{sum(r.nodes for r in rs)} | "
                    f"{sum(r.status in ('optimal', 'infeasible') for r in rs)} | "
                    f"{'all equal' if differ == 0 else f'{differ} differ'} |")
        print(rows[-1], flush=True)
    return rows


def tail_rows(insts: list[Instance], solvers: Solvers) -> list[str]:
    """The same instances without and with the tail value tables (``tail_steps``), interleaved
    per instance, sharing the solver's cut tables; the tables of every instance's disturbance
    bin are built before (their build time is a column, never part of a solve)."""
    on = solvers.get(insts[0], "cold")
    for inst in insts:
        pr = inst.problem
        on.prepare_tail(float(np.asarray(pr.reference)[-1]), float(pr.disturbance))
    t_build = on.tail_build_s
    off = copy.copy(on)
    off.tail_steps = 0
    res, differ = _without_with(insts, off, on)
    st = insts[0].problem.settings
    n_tab = len(on._tails)
    rows = []
    for name, rs in res.items():
        t = np.array([r.solve_time_s * 1e3 for r in rs])
        gaps = [r.gap for r in rs if math.isfinite(r.gap)]
        tables = (f"K = {on.tail_steps}, {n_tab} tables, {t_build:.1f} s" if name == "with"
                  else "")
        rows.append(f"| T={st.horizon} dwell={st.min_dwell} | {name} | {tables} | {len(rs)} | "
                    f"{np.median(t):.2f} | {_pct(t, 95):.2f} | {t.max():.1f} | "
                    f"{sum(r.nodes for r in rs)} | "
                    f"{sum(r.status in ('optimal', 'infeasible') for r in rs)} | "
                    f"{max(gaps, default=math.nan):.2g} | "
                    f"{'all equal' if differ == 0 else f'{differ} differ'} |")
        print(rows[-1], flush=True)
    return rows


def thread_rows(insts: list[Instance], solvers: Solvers) -> list[str]:
    """The same instances in one thread and split over two (``threads=2``), interleaved per
    instance, sharing the solver's cut tables.  The CPU column is the process's CPU time over
    the wall time of the solves: near 2 only when the second core was free for the search."""
    one = solvers.get(insts[0], "cold")
    two = copy.copy(one)
    two.threads = 2
    two._pool = None  # its own worker thread
    res: dict[str, list] = {"1 thread": [], "2 threads": []}
    cpu: dict[str, float] = {"1 thread": 0.0, "2 threads": 0.0}
    differ = 0
    for inst in insts:
        for name, solver in (("1 thread", one), ("2 threads", two)):
            c0 = time.process_time()
            r = solver.solve(inst.problem)
            cpu[name] += time.process_time() - c0
            res[name].append(r)
        a, b = res["1 thread"][-1], res["2 threads"][-1]
        if a.status == b.status == "optimal" and \
                abs(a.objective - b.objective) > 2e-4 * max(abs(a.objective), 1e-9):
            differ += 1
    st = insts[0].problem.settings
    rows = []
    base = None
    for name, rs in res.items():
        t = np.array([r.solve_time_s * 1e3 for r in rs])
        base = t if base is None else base
        gaps = [r.gap for r in rs if math.isfinite(r.gap)]
        rows.append(f"| T={st.horizon} dwell={st.min_dwell} | {name} | {len(rs)} | "
                    f"{np.median(t):.2f} | {_pct(t, 95):.2f} | {t.max():.1f} | "
                    f"{t.sum() and base.sum() / t.sum():.2f} | "
                    f"{sum(r.nodes for r in rs)} | {cpu[name] * 1e3 / max(t.sum(), 1e-9):.2f} | "
                    f"{sum(r.status in ('optimal', 'infeasible') for r in rs)} | "
                    f"{max(gaps, default=math.nan):.2g} | "
                    f"{'all equal' if differ == 0 else f'{differ} differ'} |")
        print(rows[-1], flush=True)
    return rows


def hull_memory_rows(chains: list[Chain]) -> list[str]:
    """Memory of the chain hull (the largest transient of a solver build) before and after.

    ``all points``: every feasible pattern at every grid position (the construction before the
    per-level force envelope, reproduced here for the comparison); ``envelope``: the least and
    largest feasible force per (position, level), what :func:`chain_hull` does now.  Peak
    traced allocation (``tracemalloc``) and time, the hull with the position error of the
    default reference (the larger of the two a solver builds); and whether both give the same
    facets.
    """
    import tracemalloc

    from dma_opt.control.mpc import bounds

    def all_points(tab, ult, levels, g, lengths):
        F = tab.force(lengths)
        feas = ult[:, None] >= lengths[None, :]
        lv = np.asarray(levels, dtype=float)
        X = np.broadcast_to(g, F.shape)[feas]
        return np.column_stack([X, F[feas], np.broadcast_to(lv[:, None], F.shape)[feas]])

    st = MPCSettings()
    load = ReturnSpringLoad()
    envelope = bounds._envelope_points
    rows = []
    for i, ch in enumerate(chains):
        pats = chain_patterns(ch, None)
        out = {}
        for name, fn in (("all points", all_points), ("envelope", envelope)):
            bounds._envelope_points = fn
            try:
                tracemalloc.start()
                t0 = time.perf_counter()
                h = bounds.chain_hull(ch, pats, load, 0, st.x_min, st.x_max, st.pullout,
                                      error=(st.cost, st.reference, st.reference))
                dt_s = time.perf_counter() - t0
                peak = tracemalloc.get_traced_memory()[1] / 2**20
            finally:
                tracemalloc.stop()
                bounds._envelope_points = envelope
            out[name] = (h, dt_s, peak)
        (ha, ta, pa), (hb, tb, pb) = out["all points"], out["envelope"]
        fa = np.column_stack([ha.A, ha.b])
        fb = np.column_stack([hb.A, hb.b])
        same = fa.shape == fb.shape and np.allclose(
            fa[np.lexsort(np.round(fa, 9).T[::-1])], fb[np.lexsort(np.round(fb, 9).T[::-1])],
            rtol=1e-9, atol=1e-9)
        rows.append(f"| failed_varied chain {i} | {len(pats)} | {pa:.0f} | {ta:.1f} | {pb:.0f} | "
                    f"{tb:.1f} | {'same facets' if same else 'facets differ'} |")
        print(rows[-1], flush=True)
    return rows


TARGETS = {
    ("cold", 10, 3): (5.0, 20.0, 50.0),
    ("cold", 10, 1): (None, 50.0, 200.0),
    ("cold", 20, 3): (None, None, 200.0),
}


def _met(label: str, limit: float, value: float) -> str:
    return f"{label} <= {limit:g}: " + ("met" if value <= limit else
                                        f"missed by {value - limit:.0f} ms ({value / limit:.1f}x)")


def _loop_note(name: str, T: int, median: float, p95: float) -> str:
    """The closed-loop targets: T = 20 on the return spring (median 20 ms, p95 50 ms per step)
    and the antagonistic pair with a disturbance (median 10 ms)."""
    if name.startswith("return") and T == 20:
        return f"{_met('median', 20.0, median)}; {_met('p95', 50.0, p95)}"
    if name.startswith("pair") and "d =" in name:
        return _met("median", 10.0, median)
    return ""


def _target_note(r: CellResult) -> str:
    tg = TARGETS.get((r.name, r.T, r.dwell))
    notes = []
    if r.name.startswith("infeasible"):
        mx = r.times_ms.max()
        notes.append(f"target max 10 ms: {'met' if mx <= 10 else f'missed by {mx - 10:.0f} ms'}")
    if tg:
        labels = ("median", "p95", "max")
        vals = (np.median(r.times_ms), _pct(r.times_ms, 95), r.times_ms.max())
        for lab, lim, val in zip(labels, tg, vals, strict=True):
            if lim is None:
                continue
            notes.append(f"{lab} <= {lim:g}: " + ("met" if val <= lim else
                                                  f"missed by {val - lim:.0f} ms ({val / lim:.1f}x)"))
        unproven = sum(v for k, v in r.statuses.items() if k != "optimal" and k != "infeasible")
        if unproven:
            notes.append(f"{unproven} not proven")
    return "; ".join(notes)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few instances, short limits (development)")
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--out", default=None, help="markdown table (default results/mpc/...)")
    ap.add_argument("--main", action="store_true",
                    help=("only the cells with targets (cold T = 10 dwell 1 and 3, T = 20 dwell "
                          "3, 20 instances each), the failed-unit cells with stiffness spread "
                          "(memory) and the closed loops of the return spring; default output "
                          "results/mpc/bench_mpc_hard_main.md"))
    args = ap.parse_args()
    quick = args.quick
    rng = np.random.default_rng(args.seed)
    n = 4 if quick else 12
    n_main = 4 if quick else 20  # cold T = 10 (dwell 1, 3) and T = 20 (dwell 3): the targets
    tl = 0.3 if quick else 1.0
    peer_tl = 3.0 if quick else 10.0
    horizons = [5, 10] if quick else [5, 10, 20, 30]
    out = Path(args.out) if args.out else ROOT / "results" / "mpc" / (
        "bench_mpc_hard_quick.md" if quick else
        "bench_mpc_hard_main.md" if args.main else "bench_mpc_hard.md")
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    enum = _load_enumerator()
    solvers = Solvers()
    results: list[CellResult] = []
    cold_sets: dict = {}

    anytime: list[str] = []
    peer_lines: list[str] = []
    loop_lines: list[str] = []
    proof_lines: list[str] = []
    proof_cells: list = []
    incumbent_lines: list[str] = []
    hold_lines: list[str] = []
    tail_lines: list[str] = []
    thread_lines: list[str] = []
    peaks: list[float] = []  # every cell's and closed loop's own peak RSS
    memory_lines: list[str] = []
    varied_chains: list = []
    tail_built: list = []  # tail tables of cleared solvers (solvers.tail_s is per cell)

    def write(done: bool) -> list[str]:
        """The tables so far (rewritten after every part, so a stopped run keeps its results)."""
        lines = [
            "# Benchmark: the exact MPC search on hard instances", "",
            (f"`benchmarks/bench_mpc_hard.py{' --quick' if quick else ''}"
             f"{' --main' if args.main else ''} --seed {args.seed}`; "
             f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
             f"load average at start {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f} (2 cores "
             "shared with other jobs)."), "",
            (f"Search: exact branch and bound, proven relative gap 1e-4, time limit {tl:g} s per "
             "solve, no warm start; times exclude the offline cut tables and JIT (build "
             "list)."), "",
            ("| cell | T | dwell | n | median ms | p95 ms | max ms | nodes median / max | largest "
             "gap | statuses | re-priced | enumeration | cell peak RSS MiB | target |"),
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in results:
            lines.append(
                f"| {r.name} | {r.T} | {r.dwell} | {r.n} | {np.median(r.times_ms):.2f} | "
                f"{_pct(r.times_ms, 95):.2f} | {r.times_ms.max():.1f} | "
                f"{np.median(r.nodes):.0f} / {r.nodes.max()} | {r.gap_max:.2g} | {r.statuses} | "
                f"{r.reprice} | {r.enum} | {r.rss:.0f} | {_target_note(r)} |")
        lines += ["", ("Solver builds (cut tables + kernel warm-up, once per actuator and "
                       "settings; not part of any solve time):"), ""]
        lines.append("; ".join(f"{k[0]} T={k[1]} dwell={k[2]}: {b:.1f} s"
                               for k, b in solvers.build_s.items()))
        tails = solvers.tail_s + tail_built
        if tails:
            tb = np.array([b for *_, b in tails])
            lines += ["", (f"Tail value tables (one per actuator, settings, reference and "
                           f"disturbance bin; not part of any solve time): {len(tb)} built, "
                           f"median {np.median(tb):.2f} s, max {tb.max():.2f} s, total "
                           f"{tb.sum():.1f} s.")]
        lines += ["", "## Anytime: proven gap at a deadline (cold states)", "",
                  ("| cell | deadline ms | n | gap median | gap p95 | gap max | proven (gap <= "
                   "1e-4) | no plan | max ms |"), "|---|---|---|---|---|---|---|---|---|"]
        lines += anytime
        lines += ["", "## First incumbents on cold states (same instances, interleaved)", "",
                  ("Each instance solved by the same solver with four first incumbents: none "
                   "(the search's first dive finds one), the cheap plans (held, constant, "
                   "PD rollouts; the default), those and a beam search of width 16 over the "
                   "search's bounds, and the optimum itself as the warm start (the ceiling of "
                   "any incumbent: what is left is the proof)."), "",
                  ("| cell | first incumbent | n | median ms | p95 ms | max ms | nodes (sum) | "
                   "proven | optima |"), "|---|---|---|---|---|---|---|---|---|"]
        lines += incumbent_lines
        lines += ["", "## The hold lookahead: without and with (same instances, interleaved)", "",
                  ("With a minimum dwell, the search prices the holds the dwell forces after "
                   "each child into its bound (and drops a child whose hold leaves the window "
                   "or pulls out); `hold_lookahead=False` is the search before it, the same "
                   "solver and cut tables otherwise."), "",
                  ("| cell | hold lookahead | n | median ms | p95 ms | max ms | nodes (sum) | "
                   "proven | optima |"), "|---|---|---|---|---|---|---|---|---|"]
        lines += hold_lines
        lines += ["", "## Tail value tables: without and with (same instances, interleaved)", "",
                  ("`tail_steps = K` (the default, see the solver builds): the last K steps of "
                   "every tail are bounded also by exact tail value tables, the cost-to-go over "
                   "the finitely many patterns bounded below per cell of a state grid by interval "
                   "arithmetic (docs/mpc.md); `tail_steps = 0` is the search before them, the "
                   "same solver and cut tables otherwise. The tables of every instance's "
                   "disturbance bin are built before the solves (build column: all of them)."),
                  "",
                  ("| cell | tail tables | build | n | median ms | p95 ms | max ms | nodes (sum) | "
                   "proven | largest gap | optima |"), "|---|---|---|---|---|---|---|---|---|---|---|"]
        lines += tail_lines
        lines += ["", ("## Both cores: the search in one thread and split over two (same "
                       "instances, interleaved)"), "",
                  ("`threads=2`: after 200 node expansions in one thread (most solves end "
                   "there), the search restarts from its best plan in two parts that share "
                   "their incumbents and claim the subtrees below the first two free choices. "
                   "Speed-up: total time of 1 thread over that of this row. CPU: process CPU "
                   "time over wall time (2 = both cores busy with the search; a busy machine "
                   "gives the second thread little)."), "",
                  ("| cell | search | n | median ms | p95 ms | max ms | speed-up (sum) | nodes "
                   "(sum) | CPU / wall | proven | largest gap | optima |"),
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        lines += thread_lines
        lines += ["", "## Memory of the chain hull: before and after (same chains)", "",
                  ("The chains with failed units and stiffness spread of the failed_varied "
                   "cells; the hull with the position error to the reference, built from every "
                   "feasible pattern's point (before) and from the per-level force envelope "
                   "(now)."), "",
                  ("| chain | patterns | all points: peak MiB | s | envelope: peak MiB | s | "
                   "hull |"), "|---|---|---|---|---|---|---|"]
        lines += memory_lines
        lines += ["", "## Infeasibility proofs: with and without the reachability check", "",
                  ("The infeasible states above, each solved by the same solver with the "
                   "up-front reachability check (default) and without it (reachability=False: "
                   "the relaxation LP, the cutoff and the search prove it, as before)."), "",
                  ("| states | n | without: median ms | without: max ms | with: median ms | "
                   "with: max ms | same status | target max 10 ms |"),
                  "|---|---|---|---|---|---|---|---|"]
        lines += proof_lines
        lines += ["", (f"## Peers: MIP solvers on the per-unit hull, time limit {peer_tl:g} s "
                       "(same instances, same process)"), "",
                  "| solver | instance | s | objective | vs search |", "|---|---|---|---|---|"]
        lines += peer_lines
        lines += ["", "## Closed loop on the exact plant (HybridMPC as in the MPC study)", "",
                  ("| scenario | T | steps | median ms | p95 ms | max ms | nodes median | largest "
                   "gap | statuses | fallbacks | build s | peak RSS MiB | target |"),
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        lines += loop_lines
        lines += ["", (f"{'Whole run' if done else 'Partial run (still going)'}: "
                       f"{time.perf_counter() - t_start:.0f} s, largest cell peak RSS "
                       f"{max(peaks, default=math.nan):.0f} MiB (the memory comparison's "
                       "deliberate build of the old hull excluded), "
                       f"load average now {os.getloadavg()[0]:.2f}.")]
        from dma_opt.io import write_text_atomic

        out.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out, "\n".join(lines) + "\n")
        return lines


    def cell(name, insts, enum_=None):
        reset_peak_rss()  # the cell's own peak (solver builds included)
        r = run_cell(name, insts, solvers, enum_)
        results.append(r)
        peaks.append(r.rss)
        key = (r.T, r.dwell)
        if name == "cold" and key in ((10, 3), (10, 1), (20, 3)):
            anytime.extend(anytime_rows(insts, solvers, [0.002, 0.005, 0.010]))
            incumbent_lines.extend(incumbent_rows(insts, solvers))
            if r.dwell > 1:
                hold_lines.extend(hold_rows(insts, solvers))
            tail_lines.extend(tail_rows(insts, solvers))
            thread_lines.extend(thread_rows(insts, solvers))
        tail_built.extend(solvers.tail_s)
        solvers.tail_s = []
        solvers.clear()
        write(False)
        print(f"{name} T={r.T} dwell={r.dwell}: median {np.median(r.times_ms):.1f} ms, "
              f"max {r.times_ms.max():.1f} ms, {r.statuses}", file=sys.stderr, flush=True)
        return r

    if args.main:
        for dw in (1, 3):
            cell("cold", make_cold(rng, 3 if quick else 6, 3, dw, tl), enum)
        for T, dw in ((10, 1), (10, 3), (20, 3)):
            cell("cold", make_cold(rng, n_main, T, dw, tl))
        for dw in (1, 3):
            insts = make_cold(rng, n, 10, dw, tl, "failed_varied", n_chains=2)
            seen = {repr(c) for c in varied_chains}
            for i in insts:
                if repr(i.problem.model.chains[0]) not in seen:
                    seen.add(repr(i.problem.model.chains[0]))
                    varied_chains.append(i.problem.model.chains[0])
            cell("failed_varied", insts)
        memory_lines.extend(hull_memory_rows(varied_chains[:2]))
        write(False)
        loop_lines.extend(closed_loop_rows(40 if quick else 150, quick, only_return=True,
                                            peaks=peaks))
        print("\n".join(write(True)))
        return
    for dw in (1, 3):
        cell("cold", make_cold(rng, 3 if quick else 6, 3, dw, tl), enum)
    for T in horizons:
        for dw in (1, 3):
            insts = make_cold(rng, n_main if (T, dw) in ((10, 1), (10, 3), (20, 3)) else n, T,
                              dw, tl)
            cold_sets[(T, dw)] = insts
            cell("cold", insts)
    for T in ([10] if quick else [10, 20]):
        for dw in (1, 3):
            cell("transient", make_transient(n, T, dw, tl))
    for kind in ("ref_step", "ref_sine", "failed", "failed_varied"):
        for dw in (1, 3):
            insts = make_cold(rng, n, 10, dw, tl, kind,
                              n_chains=1 if kind.startswith("ref") else (2 if quick else 4))
            if kind == "failed_varied":
                seen = {repr(c) for c in varied_chains}
                varied_chains.extend(i.problem.model.chains[0] for i in insts
                                     if repr(i.problem.model.chains[0]) not in seen
                                     and not seen.add(repr(i.problem.model.chains[0])))
            cell(kind, insts)
    memory_lines.extend(hull_memory_rows(varied_chains[:2]))
    pair_T = 5 if quick else 10
    for d, name in ((0.0, "pair"), (-1.0, "pair_dist")):
        cell(name, make_pair(rng, max(2, n // 2), pair_T, 3, tl, d))
    for dw in (1, 3):
        shallow = make_infeasible(rng, n, 10, dw, tl)
        deep = make_infeasible(rng, n, 10, dw, tl, deep=True)
        cell("infeasible", shallow)
        cell("infeasible_deep", deep)
        cell("infeasible_soft", soft_copies(shallow))
        cell("infeasible_deep_soft", soft_copies(deep))
        proof_cells += [(f"shallow, dwell {dw}", shallow), (f"deep, dwell {dw}", deep)]
    proof_lines.extend(infeasibility_rows(proof_cells))

    write(False)
    peers = ["highs-hull", "scip-hull"]
    n_peer = 1 if quick else 3
    for key in ((5, 1), (10, 3)):
        insts = cold_sets[key][:n_peer]
        objs = next(r.objectives for r in results
                    if r.name == "cold" and (r.T, r.dwell) == key)[:n_peer]
        peer_lines.extend(peer_rows(insts, objs, peers, peer_tl))
        write(False)
    loop_lines.extend(closed_loop_rows(40 if quick else 150, quick, peaks=peaks))
    print("\n".join(write(True)))


if __name__ == "__main__":
    main()
