"""Benchmark: per-step solve time of the exact MPC search in closed loop, against a plain MIP.

    .venv/bin/python benchmarks/bench_mpc.py [--steps 150] [--horizons 5,10,20] [--out FILE]

Part 1, closed loop (its target): :class:`~dma_opt.control.mpc.controller.HybridMPC`
with the exact search (``l1`` cost, canonical weights, minimum dwell 3 = 30 ms switch-on at
10 ms, proven relative gap 1e-4) on the exact plant (solenoid delays 30/15 ms, pull-out
modelled), from rest 5 mm from the reference; per-step solve time median, p95 and max over the
run (the JIT compile and the offline cut tables are built before the loop and reported
separately), nodes, statuses, the largest gap, peak memory.  Four units of six (the default
actuator, 210 patterns) and two units of six (28 patterns; return spring unloaded at 54 mm, bounds
[38, 54] mm, reference 44 mm).  A time limit of 1 s per step keeps the run finite; any step that
hits it is counted as ``time_limit``.

Part 2, same problems, same process: the straightforward baseline, the convex hull
over every pattern's force segments (one binary per pattern and force-law segment, disaggregated
positions), built in cvxpy and solved by HiGHS afresh each step, against the search on the same
instances (the default actuator from x0 = 0.095 m at rest, previous all off, no dwell), objectives
compared.  It is slow (seconds per solve), so it runs only at horizons 1 to 3 and a few steps.

Part 3: the reference instances of docs/mpc.md with their known optima (T = 5 and 10 without dwell, T = 10 with
dwell 3), search objective, proven gap, nodes and time.

Target: default actuator, horizon 10, proven gap <= 1e-4, median <= 20 ms and p95 <= 50
ms per step, memory < 1 GiB.  Other jobs may share the two cores.
"""

from __future__ import annotations

import argparse
import platform
import resource
import time
from pathlib import Path

import numpy as np

from dma_opt.control.mpc.problem import MPCProblem, MPCSettings
from dma_opt.control.mpc.search import SearchSolver
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.pattern_sets import chain_patterns
from dma_opt.model.prediction import PredictionModel

ROOT = Path(__file__).resolve().parents[1]


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def closed_loop_row(n_units: int, horizon: int, steps: int) -> dict:
    """One closed-loop run of HybridMPC with the search; solve-time statistics."""
    from dma_opt.control.mpc.controller import HybridMPC, HybridMPCOptions
    from dma_opt.sim.closed_loop import run_closed_loop

    chain = default_chain(n_units)
    if n_units == 4:
        load = ReturnSpringLoad()
        st = MPCSettings(horizon=horizon, min_dwell=3, time_limit=1.0)
        x0 = 0.095
    else:
        load = ReturnSpringLoad(return_length=0.054)
        st = MPCSettings(horizon=horizon, min_dwell=3, time_limit=1.0, reference=0.044,
                         x_min=0.038, x_max=0.054)
        x0 = 0.049
    t0 = time.perf_counter()
    ctl = HybridMPC(chain, load, st, HybridMPCOptions(delay_steps=2))
    ctl.solver._warmup()  # JIT (cached on disk after the first run) outside the loop
    build = time.perf_counter() - t0
    run_closed_loop(chain, load, ctl, x0, 0.0, steps * 0.01 - 0.005)
    t = np.array([r.solve_time_s for r in ctl.records]) * 1e3
    nodes = np.array([r.nodes for r in ctl.records])
    gaps = np.array([r.gap for r in ctl.records if np.isfinite(r.gap)])
    stat: dict[str, int] = {}
    for r in ctl.records:
        stat[r.status] = stat.get(r.status, 0) + 1
    return {"units": n_units, "T": horizon, "steps": len(t), "median": np.median(t),
            "p95": np.percentile(t, 95), "max": t.max(), "nodes_med": np.median(nodes),
            "nodes_max": nodes.max(), "gap_max": gaps.max() if gaps.size else np.nan,
            "status": stat, "build_s": build, "rss": peak_rss_mib()}


# --- the baseline: pattern-segment convex hull in cvxpy, solved by HiGHS afresh ----------------
def pattern_hull_solve(problem: MPCProblem) -> tuple[float, float]:
    """Solve ``problem`` (one chain, no dwell) by the pattern-segment hull MILP; (objective, s).

    Per step ``t``, pattern ``p`` and segment ``s`` of its force law ``F = Phi + S (L - L_s)`` on
    ``[L_s, L_{s+1}]`` (plus the slack piece below ``L_0``): binary ``z``, disaggregated length
    ``y`` with ``L_s z <= y <= L_{s+1} z``; ``x_t = sum y``, ``F_t = sum (Phi - S L_s) z + S y``,
    one-hot ``sum z = 1``; levels and sorted-count toggles linear in the pattern one-hot;
    ``x_{t+1} <= ult(p)`` and ``x_t <= ult(p)`` through the pattern one-hot (``x_max`` caps an
    infinite ultimate length).
    """
    import cvxpy as cp

    t0 = time.perf_counter()
    s = problem.settings
    model = problem.model
    chain = model.chains[0]
    load = model.load
    pats = chain_patterns(chain, s.max_level)
    tab = chain.table(pats)
    ult = np.minimum(tab.ultimate_length(), s.x_max + 1.0) if s.pullout else np.full(len(pats),
                                                                                    s.x_max + 1)
    lev = pats.sum(axis=1).astype(float)
    srt = np.sort(pats, axis=1).astype(float)
    prev_s = np.sort(np.asarray(problem.previous[0])).astype(float)
    lo_all = min(s.x_min, problem.x0) - 0.01
    hi_all = max(s.x_max, problem.x0) + 0.01
    # segments: (pattern, lower length, upper length, intercept, slope)
    segs = []
    for b in range(len(pats)):
        q = int(np.isfinite(tab.breaks_length[b]).sum())
        bl = tab.breaks_length[b, :q]
        bf = tab.breaks_force[b, :q]
        sl = tab.slopes[b, :q]
        segs.append((b, lo_all, bl[0], 0.0, 0.0))  # slack
        for i in range(q):
            up = bl[i + 1] if i + 1 < q else hi_all
            if up > bl[i]:
                segs.append((b, bl[i], up, bf[i] - sl[i] * bl[i], sl[i]))
    segs = np.array(segs)
    pid = segs[:, 0].astype(int)
    S = len(segs)
    B = len(pats)
    T = s.horizon
    M = np.zeros((B, S))
    M[pid, np.arange(S)] = 1.0
    cons = []
    x = cp.Variable(T + 1)
    v = cp.Variable(T + 1)
    cost = 0
    cons += [x[0] == problem.x0, v[0] == problem.v0]
    prev_sorted = prev_s
    for t in range(T):
        z = cp.Variable(S, boolean=True)
        y = cp.Variable(S)
        w = M @ z  # pattern one-hot
        cons += [cp.sum(z) == 1, y >= cp.multiply(segs[:, 1], z), y <= cp.multiply(segs[:, 2], z),
                 cp.sum(y) == x[t]]
        F = segs[:, 3] @ z + cp.multiply(segs[:, 4], y) @ np.ones(S)
        acc = (load.return_stiffness * (load.return_length - x[t]) - F + problem.disturbance
               - load.damping * v[t]) / load.mass
        cons += [v[t + 1] == v[t] + model.dt * acc, x[t + 1] == x[t] + model.dt * v[t + 1]]
        cons += [x[t + 1] >= s.x_min, x[t + 1] <= s.x_max]
        if s.pullout:
            cons += [x[t] <= ult @ w, x[t + 1] <= ult @ w]
        cur = srt.T @ w
        tg = cp.Variable(chain.n_units)
        cons += [tg >= cur - prev_sorted, tg >= prev_sorted - cur]
        cost += s.r_level * (lev @ w) + s.r_toggle * cp.sum(tg)
        cost += s.q_x * cp.abs(x[t + 1] - problem.reference[t]) + s.q_v * cp.abs(v[t + 1])
        prev_sorted = cur
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver=cp.HIGHS)
    return float(prob.value), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150, help="closed-loop steps per row")
    ap.add_argument("--horizons", default="5,10,20")
    ap.add_argument("--baseline-horizons", default="1,2,3")
    ap.add_argument("--out", default=str(ROOT / "results" / "mpc" / "bench_mpc.md"))
    args = ap.parse_args()
    horizons = [int(h) for h in args.horizons.split(",")]
    lines = ["# Benchmark: exact MPC search per control step", "",
             (f"Machine: {platform.processor() or platform.machine()}, Python "
             f"{platform.python_version()}; `benchmarks/bench_mpc.py --steps {args.steps}`."), "",
             "## Closed loop on the exact plant (HybridMPC, search, dwell 3, gap 1e-4)", "",
             ("| units | T | steps | median ms | p95 ms | max ms | nodes median / max | "
             "largest gap | statuses | build s (cuts + JIT) | peak RSS MiB |"),
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for units in (4, 2):
        for T in horizons:
            r = closed_loop_row(units, T, args.steps)
            lines.append(
                f"| {units} | {T} | {r['steps']} | {r['median']:.2f} | {r['p95']:.2f} | "
                f"{r['max']:.1f} | {r['nodes_med']:.0f} / {r['nodes_max']} | {r['gap_max']:.2g} | "
                f"{r['status']} | {r['build_s']:.1f} | {r['rss']:.0f} |")
            print(lines[-1], flush=True)
    lines += ["", ("## Same instances, same process: pattern-segment hull in cvxpy + HiGHS "
              "(afresh each solve) vs the search"), "",
              "Default actuator, x0 = 0.095 m at rest, previous all off, no dwell.", "",
              ("| T | baseline objective | baseline s | search objective | search ms | "
              "nodes | speed-up |"), "|---|---|---|---|---|---|---|"]
    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    for T in [int(h) for h in args.baseline_horizons.split(",")]:
        st = MPCSettings(horizon=T)
        pr = MPCProblem(model, st, 0.095, 0.0, (np.zeros(4, dtype=int),))
        solver = SearchSolver(model, st)
        solver.solve(pr)  # warm the JIT
        res = min((solver.solve(pr) for _ in range(5)), key=lambda r: r.solve_time_s)
        bval, bt = pattern_hull_solve(pr)
        lines.append(f"| {T} | {bval:.6f} | {bt:.2f} | {res.objective:.6f} | "
                     f"{res.solve_time_s * 1e3:.2f} | {res.nodes} | {bt / res.solve_time_s:.0f}x |")
        print(lines[-1], flush=True)
    lines += ["", "## The reference instances of docs/mpc.md (default actuator, x0 = 0.095 m, previous all off)", "",
              ("| T | dwell | search objective | known optimum (docs/mpc.md reference instance) | proven gap | nodes | "
               "ms |"), "|---|---|---|---|---|---|---|"]
    known = {(5, 1): 2.507363, (10, 1): 2.936849, (10, 3): 2.969669}
    for (T, dw), opt in known.items():
        st = MPCSettings(horizon=T, min_dwell=dw)
        pr = MPCProblem(model, st, 0.095, 0.0, (np.zeros(4, dtype=int),))
        solver = SearchSolver(model, st)
        res = solver.solve(pr)
        lines.append(f"| {T} | {dw} | {res.objective:.6f} | {opt:.6f} | {res.gap:.1e} | "
                     f"{res.nodes} | {res.solve_time_s * 1e3:.1f} |")
        print(lines[-1], flush=True)
    lines += ["", f"Peak RSS of the whole benchmark: {peak_rss_mib():.0f} MiB."]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
