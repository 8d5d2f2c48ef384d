"""Per-step solve time of the MIP formulations and backends, against the straightforward baseline.

Baseline (run in the same process): the convex hull over *every pattern's* force segments (one
binary per pattern and chain-table segment, disaggregated lengths and forces), built in cvxpy and
solved by HiGHS afresh at every step.  Ours: the MIP built once per controller
(:mod:`dma_opt.control.mpc.formulations`), data updated per step, warm-started with the previous
plan shifted by one step.

Each configuration runs a short nominal closed loop (the plant is the prediction model itself) on
the default actuator (four units of six, ``docs/actuator.md``) from ``x0 = 0.095 m``, ``v0 = 0``,
previous all off (the reference instance of docs/mpc.md; its first objective is checked against the
known optima of docs/mpc.md), with a wall-clock limit per solve.  Prints a Markdown table and writes it to
``results/mpc/bench_mip.md``.

    python benchmarks/bench_mip.py [--quick] [--limit 60]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import cvxpy  # noqa: F401 - imported up front so the baseline is not charged for it
import numpy as np

from dma_opt.control.mpc.backends import BACKENDS
from dma_opt.control.mpc.problem import HELD_LONG, MPCProblem, MPCSettings, evaluate_plan
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.pattern_sets import chain_patterns
from dma_opt.model.prediction import PredictionModel

KNOWN = {1: 0.501100, 2: 1.003793, 3: 1.508491, 5: 2.507363, 10: 2.936849}
KNOWN_DWELL3 = {10: 2.969669}


# --- the baseline: pattern-level convex hull in cvxpy, rebuilt every step ------------------------
def baseline_solve(problem: MPCProblem, time_limit: float) -> tuple[str, float, np.ndarray | None]:
    """Convex hull over every pattern's chain-force segments, cvxpy + HiGHS, built afresh.

    Per step t and every pattern p with chain-table segments q (slack: L <= L0, F = 0; taut:
    L in [L_q, L_{q+1}], F = Phi_q + S_q (L - L_q)), binaries z_{t,p,q} with sum 1, disaggregated
    L_{t,p,q} in [a_q z, b_q z] (b_q cut at the ultimate length: no pull-out at x_t),
    F_{t,p,q} = Phi_q z + S_q (L_{t,p,q} - L_q z); sum_{p,q} L = x_t, F_t = sum F;
    x_{t+1} <= sum_p ult(p) w_{t,p}; counts = sum_p p w_{t,p} (canonical, sorted), toggles
    d >= |counts_t - counts_{t-1}|.  Return spring, l1 cost (the reference problem of docs/mpc.md).
    """
    import cvxpy as cp

    s = problem.settings
    m = problem.model
    chain = m.chains[0]
    load = m.load
    T = s.horizon
    pats = chain_patterns(chain, s.max_level)
    tab = chain.table(pats)
    lo, hi = 0.0, max(s.x_max, problem.x0) + 1e-3
    ult = np.minimum(tab.ultimate_length(), hi)
    rows = []  # (pattern index, a, b, Phi, S, Lq)
    for b in range(len(pats)):
        L0 = tab.breaks_length[b, 0]
        rows.append((b, lo, min(L0, ult[b]), 0.0, 0.0, 0.0))
        q_n = int(np.isfinite(tab.breaks_length[b]).sum())
        for q in range(q_n):
            a = tab.breaks_length[b, q]
            e = tab.breaks_length[b, q + 1] if q + 1 < q_n else hi
            e = min(e, ult[b])
            if a < e:
                rows.append((b, a, e, tab.breaks_force[b, q], tab.slopes[b, q], a))
    R = np.array(rows)
    pidx = R[:, 0].astype(int)
    nseg = len(R)
    W = np.zeros((len(pats), nseg))
    W[pidx, np.arange(nseg)] = 1.0
    z = cp.Variable((T, nseg), boolean=True)
    Ls = cp.Variable((T, nseg))
    x = cp.Variable(T + 1)
    v = cp.Variable(T + 1)
    d = cp.Variable((T, chain.n_units))
    cons = [x[0] == problem.x0, v[0] == problem.v0, cp.sum(z, axis=1) == 1,
            Ls >= z @ np.diag(R[:, 1]), Ls <= z @ np.diag(R[:, 2])]
    a = m.dt / load.mass
    J = 0
    prev = -np.sort(-problem.previous[0])
    for t in range(T):
        F = cp.sum(cp.multiply(R[:, 3] - R[:, 4] * R[:, 5], z[t]) + cp.multiply(R[:, 4], Ls[t]))
        w = W @ z[t]
        counts = pats.T @ w
        cons += [cp.sum(Ls[t]) == x[t],
                 v[t + 1] == v[t] + a * (load.return_stiffness * (load.return_length - x[t]) - F
                                         + problem.disturbance),
                 x[t + 1] == x[t] + m.dt * v[t + 1],
                 x[t + 1] >= s.x_min, x[t + 1] <= s.x_max,
                 x[t + 1] <= ult @ w,
                 d[t] >= counts - (prev if t == 0 else pats.T @ (W @ z[t - 1])),
                 d[t] >= -(counts - (prev if t == 0 else pats.T @ (W @ z[t - 1])))]
        J = J + s.q_x * cp.abs(x[t + 1] - problem.reference[t]) + s.q_v * cp.abs(v[t + 1])
        J = J + s.r_level * cp.sum(counts) + s.r_toggle * cp.sum(d[t])
    prob = cp.Problem(cp.Minimize(J), cons)
    prob.solve(solver="HIGHS", time_limit=time_limit, mip_rel_gap=s.mip_gap)
    if z.value is None:
        return prob.status, float("inf"), None
    plan = pats[np.argmax(W @ z.value.T, axis=0)][:, None, :]
    return prob.status, float(prob.value), plan


# --- a closed loop ---------------------------------------------------------------------------------
def run(name: str, model: PredictionModel, T: int, steps: int, limit: float, cost: str = "l1",
        dwell: int = 1) -> dict:
    st = MPCSettings(horizon=T, cost=cost, time_limit=limit, min_dwell=dwell)
    solver = None
    t0 = time.perf_counter()
    if name != "baseline":
        solver = BACKENDS[name](model, st)
    build = time.perf_counter() - t0
    x, v = 0.095, 0.0
    prev = np.zeros(4, dtype=np.int64)
    held = HELD_LONG
    warm = None
    times, statuses, gaps, first = [], [], [], None
    for k in range(steps):
        problem = MPCProblem(model, st, x, v, (prev,), held=held)
        if solver is None:
            t1 = time.perf_counter()
            status, obj, plan = baseline_solve(problem, limit)
            dt = time.perf_counter() - t1
            status = {"optimal": "optimal", "user_limit": "time_limit",
                      "optimal_inaccurate": "time_limit"}.get(status, status)
            if plan is not None:
                obj = evaluate_plan(problem, [tuple(p) for p in plan]).objective
            gap = float("nan")
        else:
            r = solver.solve(problem, warm_start=warm)
            dt, status, obj, plan, gap = r.solve_time_s, r.status, r.objective, r.plan, r.gap
            if plan.size == 0:
                plan = None
        times.append(dt)
        statuses.append(status)
        gaps.append(gap)
        if k == 0:
            first = obj
        if plan is None:
            break
        p0 = plan[0, 0]
        x, v = model.step(x, v, p0)
        held = held + 1 if np.array_equal(np.sort(p0), np.sort(prev)) else 1
        prev = p0
        warm = np.concatenate([plan[1:], plan[-1:]])
    return {"name": name, "T": T, "cost": cost, "dwell": dwell, "build": build, "times": times,
            "statuses": statuses, "gaps": gaps, "first": first}


def fmt(res: dict) -> str:
    t = np.array(res["times"])
    med = statistics.median(t)
    p95 = float(np.percentile(t, 95))
    st = {s: res["statuses"].count(s) for s in dict.fromkeys(res["statuses"])}
    sts = ", ".join(f"{k} {v}" for k, v in st.items())
    table = KNOWN if res["dwell"] == 1 else KNOWN_DWELL3 if res["dwell"] == 3 else {}
    known = table.get(res["T"]) if res["cost"] == "l1" else None
    first = res["first"]
    chk = "" if known is None or not np.isfinite(first) else (
        " (= known)" if abs(first - known) < 1e-6 else f" (known {known})")
    gap = np.nanmax(res["gaps"]) if np.any(np.isfinite(res["gaps"])) else float("nan")
    cost = res["cost"] + (f", dwell {res['dwell']}" if res["dwell"] > 1 else "")
    return (f"| {res['name']} | {cost} | {res['T']} | {len(t)} | {med:.3f} | {p95:.3f} | "
            f"{t.max():.3f} | {res['build']:.3f} | {sts} | {gap:.1e} | {first:.6f}{chk} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=float, default=60.0, help="wall-clock limit per solve (s)")
    ap.add_argument("--quick", action="store_true", help="horizon 2 only, two steps (smoke run)")
    ap.add_argument("--out", default="results/mpc/bench_mip.md")
    args = ap.parse_args()
    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    L = args.limit
    # (name, horizon, steps, limit, cost): the slow formulations get one solve at the longer
    # horizons (they time out there), the hull formulations a short loop
    plan = [("baseline", 2, 2, L, "l1"), ("highs-hull", 2, 5, L, "l1"), ("highs-bigm", 2, 3, L, "l1"),
            ("highs-log", 2, 3, L, "l1"), ("scip-hull", 2, 5, L, "l1"), ("scip-bigm", 2, 3, L, "l1"),
            ("scip-log", 2, 3, L, "l1"), ("cvxpy-hull", 2, 3, L, "l1"),
            ("scip-hull", 2, 3, L, "quadratic")]
    if not args.quick:
        plan += [("baseline", 5, 1, L, "l1"), ("highs-hull", 5, 2, L, "l1"),
                 ("highs-bigm", 5, 1, L / 2, "l1"), ("highs-log", 5, 1, L / 2, "l1"),
                 ("scip-hull", 5, 2, L, "l1"), ("cvxpy-hull", 5, 1, L, "l1"),
                 ("scip-hull", 5, 2, L, "quadratic"),
                 ("baseline", 10, 1, L, "l1"), ("highs-hull", 10, 1, L, "l1"),
                 ("scip-hull", 10, 1, L, "l1"), ("highs-hull", 10, 1, L, "l1", 3)]
    if args.quick:
        plan = [(row[0], row[1], 2, *row[3:]) for row in plan]
    head = ("| solver | cost | T | solves | median s | p95 s | max s | build s | status | max gap "
            "| first objective |\n|---|---|---|---|---|---|---|---|---|---|---|")
    lines = []
    print(head, flush=True)
    for name, T, steps, lim, cost, *dwell in plan:
        res = run(name, model, T, steps, lim, cost, *dwell)
        lines.append(fmt(res))
        print(lines[-1], flush=True)
    text = (
        "# MIP backends: per-step solve time (default actuator, four units of six)\n\n"
        f"Generated by `python benchmarks/bench_mip.py` on {platform.node()} "
        f"({platform.processor() or platform.machine()}), limit {L:g} s per solve.  Nominal closed "
        "loop from x0 = 0.095 m, v0 = 0, previous all off; l1 weights of the reference instance of docs/mpc.md; `baseline` = "
        "cvxpy + HiGHS convex hull over every pattern's force segments, built afresh each step; "
        "others built once, warm-started with the shifted plan.  `first objective` is the first "
        "step's optimum, checked against the known optima of docs/mpc.md.  Gap is (objective - bound) / "
        "objective as reported by the solver (nan for the baseline).\n\n" + head + "\n"
        + "\n".join(lines) + "\n")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
