"""Benchmark: the exact event-driven simulator against scipy's solve_ivp, and batched throughput.

Run:  .venv/bin/python benchmarks/bench_sim.py [--quick] [--out results/sim/bench_sim.md]

Trajectories: two units of six motor units (docs/actuator.md defaults: k = 105 N/m, l_a = 19 mm,
l_o = 23 mm, F_hold = 0.5 N), mass 0.1 kg on a return spring of 20 N/m unloaded at 40 mm, 10 s,
constant patterns chosen to cross the slack length and the critical lengths every cycle (tens of
class changes per second).  Every method is compared with a high-precision reference (solve_ivp
DOP853, rtol 1e-13, atol 1e-16, restarted at every kink) on a 10 ms grid.

Methods:
* exact: :func:`dma_opt.sim.simulate` (closed form between exactly located events);
* solve_ivp RK45 / DOP853 with rtol 1e-9, atol 1e-12, restarted at every kink by terminal events
  (the best one can do with solve_ivp on a piecewise-linear force);
* solve_ivp RK45 rtol 1e-9 straight through the kinks (no events: the naive baseline);
* batched: :func:`dma_opt.sim.simulate_batch` on 10^4 trajectories (random patterns and initial
  states), against the scalar exact simulator on the same trajectories (time extrapolated from a
  sample) and checked against it on a subset.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from dma_opt.model import default_chain, enumerate_patterns
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.sim import simulate, simulate_batch
from dma_opt.sim.reference import reference_simulate

CHAIN = default_chain(2)
LOAD = ReturnSpringLoad(mass=0.1, return_stiffness=20.0, return_length=0.040)
CASES = [  # pattern, x0, v0 (no pull-out within 10 s: the oscillation stays below ult)
    ([4, 2], 0.031, 0.0),
    ([3, 3], 0.0305, 0.0),
    ([2, 1], 0.030, 0.0),
    ([5, 1], 0.032, 0.05),
    ([0, 0], 0.036, 0.12),
]


def timed(fn, repeat: int = 1):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer trajectories (smoke run)")
    ap.add_argument("--out", default="results/sim/bench_sim.md")
    args = ap.parse_args(argv)
    tf = 10.0
    te = np.arange(1, round(tf / 0.01)) * 0.01
    cases = CASES[:2] if args.quick else CASES
    rows = []
    for pattern, x0, v0 in cases:
        t_ref, ref = timed(lambda p=pattern, a=x0, b=v0: reference_simulate(
            CHAIN, LOAD, p, a, b, tf, te, rtol=1e-13, atol=1e-16))
        t_ex, tr = timed(lambda p=pattern, a=x0, b=v0: simulate(CHAIN, LOAD, p, a, b, tf,
                                                              sample_dt=0.01), 3)
        sel = tr.row_kind == "sample"
        n_ev = sum(1 for e in tr.events if e.kind in ("class", "taut", "slack"))
        n_po = len(tr.events_of("pullout"))
        err_ex = np.abs(tr.x[sel] - ref.x).max()
        res = {"pattern": pattern, "events": n_ev, "pullouts": n_po, "exact_s": t_ex,
               "exact_err": err_ex, "ref_s": t_ref}
        for name, kw in (("rk45_ev", {"method": "RK45"}), ("dop853_ev", {"method": "DOP853"}),
                         ("rk45_noev", {"method": "RK45", "restart_at_events": False})):
            t_i, r = timed(lambda kw=kw, p=pattern, a=x0, b=v0: reference_simulate(
                CHAIN, LOAD, p, a, b, tf, te, rtol=1e-9, atol=1e-12, **kw))
            res[name + "_s"] = t_i
            res[name + "_err"] = np.abs(r.x - ref.x).max()
        rows.append(res)

    # batched
    B = 2000 if args.quick else 10_000
    rng = np.random.default_rng(2024)
    pats = enumerate_patterns(6, 2)
    P = pats[rng.integers(0, len(pats), B)]
    x0s = rng.uniform(0.030, 0.036, B)
    v0s = rng.uniform(-0.1, 0.1, B)
    t_b, res_b = timed(lambda: simulate_batch(CHAIN, LOAD, P, x0s, v0s, tf, sample_dt=0.01))
    n_s = 20
    t0 = time.perf_counter()
    err_b = 0.0
    for i in range(n_s):
        tr = simulate(CHAIN, LOAD, P[i], x0s[i], v0s[i], tf, sample_dt=0.01)
        sel = tr.row_kind == "sample"
        err_b = max(err_b, float(np.abs(tr.x[sel] - res_b.x[i, 1:-1]).max()))
    t_scalar_each = (time.perf_counter() - t0) / n_s

    lines = [
        "# Exact simulator vs solve_ivp (10 s trajectories, two units of six, return spring)",
        "",
        (f"Machine: {platform.processor() or platform.machine()}, Python {platform.python_version()},"
        f" NumPy {np.__version__}.  Regenerate: `.venv/bin/python benchmarks/bench_sim.py`."),
        "",
        ("Max error: max |x - x_ref| (m) on a 10 ms grid against solve_ivp DOP853 rtol 1e-13 "
        "atol 1e-16 restarted at every kink.  Times: seconds per 10 s trajectory (best of 3 for "
        "the exact simulator, one run for solve_ivp).  solve_ivp: rtol 1e-9, atol 1e-12."),
        "",
        ("| pattern | class changes | exact: time | exact: error | RK45+events: time | error "
        "| DOP853+events: time | error | RK45 no events: time | error | speed-up vs best "
        "solve_ivp at <= error | reference (DOP853 1e-13) time |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cands = [r[k + "_s"] for k in ("rk45_ev", "dop853_ev", "rk45_noev")
                 if r[k + "_err"] >= r["exact_err"]]
        best = min(cands) if cands else float("nan")
        lines.append(
            f"| {r['pattern']} | {r['events']} | {r['exact_s']:.4f} | {r['exact_err']:.1e} | "
            f"{r['rk45_ev_s']:.3f} | {r['rk45_ev_err']:.1e} | {r['dop853_ev_s']:.3f} | "
            f"{r['dop853_ev_err']:.1e} | {r['rk45_noev_s']:.3f} | {r['rk45_noev_err']:.1e} | "
            f"{best / r['exact_s']:.0f}x | {r['ref_s']:.3f} |"
        )
    lines += [
        "",
        ("Speed-up: the fastest solve_ivp variant whose error is not smaller than the exact "
        "simulator's, divided by the exact simulator's time (every solve_ivp variant is less "
        "accurate here, so this is the fastest of the three).  The exact simulator's error is "
        "at the level of the reference's own accuracy (rtol 1e-13 over 10 s): the column bounds "
        "the reference as much as the simulator."),
        "",
        (f"## Batched: {B} trajectories of 10 s (random patterns of two units of six, random "
        "initial states, 10 ms output grid)"),
        "",
        "| method | wall time (s) | per trajectory (ms) | max deviation from scalar exact (m) |",
        "|---|---|---|---|",
        (f"| simulate_batch (NumPy, vectorised over trajectories) | {t_b:.2f} | "
        f"{1e3 * t_b / B:.3f} | {err_b:.1e} (on {n_s} trajectories) |"),
        (f"| scalar exact simulate, one by one (extrapolated from {n_s}) | "
        f"{t_scalar_each * B:.1f} | {1e3 * t_scalar_each:.3f} | - |"),
        "",
        (f"Batched run: {res_b.n_iterations} vectorised iterations, "
        f"{int(res_b.n_crossings.sum())} class changes and {int(res_b.n_pullouts.sum())} "
        "pull-outs in total."),
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
