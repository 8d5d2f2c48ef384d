"""Worked designs to their certified optimum, against scipy peers on the same problems; fit speed.

For each worked design of ``results/design/specs`` this runs, in one process:

- **ours**: ``optimize_design`` (multistart IPOPT on the fixed-order NLP, exact re-check) followed
  by the certificate (interval branch and bound), or the exact enumeration of the stiffness-range
  problem; the time is to the *certified* optimum;
- **differential_evolution** (``scipy.optimize``) on the same variables and bounds, the objective
  and the constraints evaluated with the exact model (``evaluate_exact`` / ``evaluate_range``),
  constraints as ``NonlinearConstraint``; several seeds;
- **multistart SLSQP** (``scipy.optimize.minimize``) on the same problem in epigraph form
  (``min s`` with ``-s <= e_j(k) <= s``) with finite-difference gradients of the exact model;
  random log-uniform starts.

A peer *reaches* the certified objective when its best exactly-evaluated feasible objective is
within ``1e-6 * max(1, J*)`` (the certificate's tolerance); the looser ``1e-3`` relative is also
counted.  The table gives the time to the first reach (median over the runs that reach it) and
how often the peer reaches it.  Then the fit of 1000 synthetic points is timed.

    python benchmarks/bench_design.py [--quick] [--budget 60]

Writes ``results/design/bench_design.md``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from scipy import optimize

from dma_opt.design import (
    certify_design,
    evaluate_exact,
    evaluate_range,
    fit_parameters,
    optimize_design,
    spec_from_dict,
    stiffness_range_design,
    synthesize,
)
from dma_opt.design.optimize import Architecture, Design, _l_req
from dma_opt.model import Chain, UnitParams

ROOT = Path(__file__).resolve().parents[1]
SPECS = ROOT / "results" / "design" / "specs"
OURS_RUNS = 3  # our method is deterministic: the median of 3 runs damps the machine's noise
RANGE_RUNS = 21  # the stiffness-range enumeration takes milliseconds: a median of more runs


class _Tracker:
    """Exact-model objective of a design vector with the time of the first reach."""

    def __init__(self, fn, target: float, t0: float) -> None:
        self.fn, self.target, self.t0 = fn, target, t0
        self.best = np.inf
        self.t_tight = None
        self.t_loose = None
        self.evals = 0

    def __call__(self, x: np.ndarray) -> tuple[float, bool]:
        obj, feasible = self.fn(x)
        self.evals += 1
        if feasible and obj < self.best:
            self.best = obj
            now = time.perf_counter() - self.t0
            if self.t_tight is None and obj <= self.target + 1e-6 * max(1.0, abs(self.target)):
                self.t_tight = now
            if self.t_loose is None and obj <= self.target + 1e-3 * max(1.0, abs(self.target)):
                self.t_loose = now
        return obj, feasible


def _target_problem(spec, arch: Architecture):
    """Objective/feasibility of stiffness vectors (one per unit, or one shared) for a target spec."""
    P, N = arch.n_units, arch.n_motor_units
    n = 1 if spec.stiffness == "shared" else P

    def design(x):
        per_unit = np.broadcast_to(np.asarray(x, float), (P,))
        return Design(arch, np.repeat(per_unit[:, None], N, axis=1),
                      np.full(P, spec.rest_active), np.full(P, spec.stroke), spec.holding_force)

    def fn(x):
        ev = evaluate_exact(spec, design(x))
        return ev.objective, ev.feasible

    def errors(x):
        ev = evaluate_exact(spec, design(x))
        return ev.errors.ravel()

    def pull(x):
        ev = evaluate_exact(spec, design(x))
        lreq = _l_req(spec)
        return np.array([lu - lreq for s in range(len(ev.ultimate))  # every checked pattern
                         for lu in ev.ultimate[s].values()]) * 1e3

    return fn, errors, pull, n


def _de_runs(fn_track, bounds, n_runs: int, budget: float, constraints=()):
    out = []
    for seed in range(n_runs):
        tr = fn_track()
        deadline = tr.t0 + budget

        def f(x, tr=tr):
            obj, feas = tr(x)
            return obj if feas else obj + 1e3

        def stop(*_a, deadline=deadline, **_k):
            return time.perf_counter() > deadline

        optimize.differential_evolution(f, bounds, seed=seed, maxiter=100000, tol=1e-12,
                                        atol=0.0, polish=True, callback=stop, updating="deferred",
                                        constraints=constraints)
        out.append(tr)
    return out


def _slsqp_runs(fn_track, errors, pull, lo, hi, n_starts: int, budget: float, seed: int = 0):
    """One multistart SLSQP run (seeded starts) until the first start that reaches the certified
    objective, ``n_starts`` starts or the budget; returns the tracker, reaching starts, starts run."""
    rng = np.random.default_rng(seed)
    tr = fn_track()
    reached = 0
    n_done = 0
    for _ in range(n_starts):
        if time.perf_counter() - tr.t0 > budget or reached:
            break
        x0 = np.exp(rng.uniform(np.log(lo), np.log(hi)))
        e0 = errors(x0)
        z0 = np.concatenate([x0, [np.max(np.abs(e0))]])
        n = x0.size
        cons = [{"type": "ineq", "fun": lambda z, n=n: np.concatenate([z[n] - errors(z[:n]), z[n] + errors(z[:n])])}]
        if pull is not None:
            cons.append({"type": "ineq", "fun": lambda z, n=n: pull(z[:n])})
        res = optimize.minimize(lambda z, n=n: z[n], z0, method="SLSQP", constraints=cons,
                                bounds=[(a, b) for a, b in zip(lo, hi, strict=True)] + [(0, None)],
                                options={"maxiter": 200, "ftol": 1e-12})
        obj, feas = tr(res.x[:n])
        n_done += 1
        if feas and obj <= tr.target + 1e-6 * max(1.0, abs(tr.target)):
            reached += 1
    return tr, reached, n_done


def _median_reach(times: list[float | None]) -> float:
    """Median time to reach over seeds, a seed that never reaches counting as infinitely slow
    (``nan`` when half or more never reach)."""
    vals = sorted(np.inf if t is None else t for t in times)
    med = statistics.median(vals) if vals else np.inf
    return float(med) if np.isfinite(med) else float("nan")


def bench_target(name: str, spec, budget: float, de_runs: int, slsqp_starts: int,
                 slsqp_seeds: int) -> list[dict]:
    from dma_opt.design import optimize as op

    rows = []
    times = []
    for _ in range(OURS_RUNS):  # each from scratch: the compiled NLP is dropped between runs
        op._NLP_CACHE.clear()
        t0 = time.perf_counter()
        res = optimize_design(spec, certify_time=budget)  # as `dma-opt design` runs it
        res = certify_design(res, time_limit=budget)  # a no-op when the starts were already certified
        times.append(time.perf_counter() - t0)
    cert = res.certificate
    t_ours = statistics.median(times)
    target = res.evaluation.objective
    rows.append({"design": name, "method": "ours: IPOPT multistart + B&B certificate",
                 "objective": target, "time_s": t_ours,
                 "reach": f"certified {cert.kind} (gap {cert.gap:.1e})",
                 "note": (f"{res.n_solves} IPOPT solves from {res.n_starts} of {spec.starts} starts "
                          f"(stopped when certified), last certificate {cert.time_s:.2f} s")})
    arch = res.design.arch
    fn, errors, pull, P = _target_problem(spec, arch)
    lo = np.full(P, spec.stiffness_bounds[0])
    hi = np.full(P, spec.stiffness_bounds[1])

    def track():
        return _Tracker(fn, target, time.perf_counter())

    des = _de_runs(track, list(zip(lo, hi, strict=True)), de_runs, budget)
    tt = [d.t_tight for d in des if d.t_tight is not None]
    tl = [d.t_loose for d in des if d.t_loose is not None]
    rows.append({"design": name, "method": "scipy differential_evolution (exact model)",
                 "objective": min(d.best for d in des),
                 "time_s": statistics.median(tt) if tt else float("nan"),
                 "reach": f"{len(tt)}/{len(des)} to 1e-6, {len(tl)}/{len(des)} to 1e-3",
                 "note": (f"budget {budget:.0f} s per run, median {statistics.median(d.evals for d in des):.0f} evaluations; "
                          f"median time to 1e-3: {statistics.median(tl) if tl else float('nan'):.2f} s")})
    runs = [_slsqp_runs(track, errors, pull if spec.pullout_patterns() else None, lo, hi,
                        slsqp_starts, budget, seed=seed) for seed in range(slsqp_seeds)]
    firsts = [tr.t_tight for tr, _, _ in runs]
    hits = sum(1 for t in firsts if t is not None)
    n_hit, n_run = sum(r for _, r, _ in runs), sum(n for _, _, n in runs)
    ok = [t for t in firsts if t is not None]
    rows.append({"design": name, "method": "multistart SLSQP (exact model, FD gradients)",
                 "objective": min(tr.best for tr, _, _ in runs),
                 "time_s": _median_reach(firsts),
                 "reach": f"{hits}/{len(runs)} seeds; {n_hit}/{n_run} starts to 1e-6",
                 "note": (f"each seed's starts until the first reach (at most {slsqp_starts}, {budget:.0f} s); "
                          f"time = median over seeds; fastest seed {min(ok) if ok else float('nan'):.3g} s, "
                          f"slowest {max(ok) if ok else float('nan'):.3g} s")})
    return rows


def bench_shared(name: str, spec, budget: float, de_runs: int, slsqp_starts: int,
                 slsqp_seeds: int) -> list[dict]:
    """A spec solved exactly in one shared stiffness (a level envelope): the peers search k for
    every integer choice in turn (DE: one run per choice; SLSQP: starts cycling over the choices)."""
    from dma_opt.design.optimize import architectures

    rows, times = [], []
    for _ in range(OURS_RUNS):
        t0 = time.perf_counter()
        res = optimize_design(spec)
        times.append(time.perf_counter() - t0)
    target = res.evaluation.objective
    rows.append({"design": name, "method": "ours: exact in the shared stiffness (LP per integer choice)",
                 "objective": target, "time_s": statistics.median(times),
                 "reach": f"certified {res.certificate.kind} (convexity)",
                 "note": f"{len(res.candidates)} integer choices, no NLP"})
    archs = architectures(spec)
    probs = [_target_problem(spec, a) for a in archs]
    lo, hi = spec.stiffness_bounds
    pulls = bool(spec.pullout_patterns()) or (spec.envelopes() and spec.constraints.operating_max is not None)
    des = []
    for seed in range(de_runs):
        tr = _Tracker(probs[0][0], target, time.perf_counter())
        for pr in probs:  # the budget shared evenly by the integer choices
            tr.fn = pr[0]
            deadline = time.perf_counter() + budget / len(probs)

            def f(x, tr=tr):
                obj, feas = tr(x)
                return obj if feas else obj + 1e3

            def stop(*_a, deadline=deadline, **_k):
                return time.perf_counter() > deadline

            optimize.differential_evolution(f, [(lo, hi)], seed=seed, maxiter=100000, tol=1e-12,
                                            atol=0.0, polish=True, callback=stop, updating="deferred")
        des.append(tr)
    tt = [d.t_tight for d in des]
    rows.append({"design": name, "method": "scipy differential_evolution (exact model)",
                 "objective": min(d.best for d in des), "time_s": _median_reach(tt),
                 "reach": f"{sum(t is not None for t in tt)}/{len(des)} runs to 1e-6",
                 "note": f"one run per integer choice in turn; median {statistics.median(d.evals for d in des):.0f} evaluations"})
    firsts, n_hit, n_run, best = [], 0, 0, np.inf
    for seed in range(slsqp_seeds):
        rng = np.random.default_rng(seed)
        t1 = time.perf_counter()
        first = None
        for i in range(slsqp_starts):
            if first is not None or time.perf_counter() - t1 > budget:
                break
            fn, errors, pull, _ = probs[i % len(probs)]
            x0 = np.array([np.exp(rng.uniform(np.log(lo), np.log(hi)))])
            z0 = np.concatenate([x0, [np.max(np.abs(errors(x0)))]])
            cons = [{"type": "ineq", "fun": lambda z, errors=errors: np.concatenate([z[1] - errors(z[:1]), z[1] + errors(z[:1])])}]
            if pulls:
                cons.append({"type": "ineq", "fun": lambda z, pull=pull: pull(z[:1])})
            r = optimize.minimize(lambda z: z[1], z0, method="SLSQP", constraints=cons,
                                  bounds=[(lo, hi), (0, None)], options={"maxiter": 200, "ftol": 1e-12})
            obj, feas = fn(r.x[:1])
            n_run += 1
            if feas:
                best = min(best, obj)
            if feas and obj <= target + 1e-6 * max(1.0, abs(target)):
                n_hit += 1
                first = time.perf_counter() - t1
        firsts.append(first)
    ok = [t for t in firsts if t is not None]
    rows.append({"design": name, "method": "multistart SLSQP (exact model, FD gradients)",
                 "objective": best, "time_s": _median_reach(firsts),
                 "reach": f"{len(ok)}/{slsqp_seeds} seeds; {n_hit}/{n_run} starts to 1e-6",
                 "note": (f"starts cycle over the integer choices, each seed until its first reach (at most "
                          f"{slsqp_starts}); fastest seed {min(ok) if ok else float('nan'):.3g} s")})
    return rows


def _lex(ratio: float, gap: float) -> tuple[float, float]:
    """Sort key of a (ratio, largest ln-gap) pair, both rounded to 9 decimals (as ours ranks them)."""
    return (-round(ratio, 9), round(gap, 9))


def bench_range(name: str, spec, budget: float, de_runs: int, slsqp_starts: int,
                slsqp_seeds: int) -> list[dict]:
    rows = []
    times = []
    for _ in range(RANGE_RUNS):
        t0 = time.perf_counter()
        res = stiffness_range_design(spec)
        times.append(time.perf_counter() - t0)
    t_ours = statistics.median(times)
    t_check = []  # the exact re-check alone: one evaluation of the exact model, as a peer's
    for _ in range(RANGE_RUNS):
        t0 = time.perf_counter()
        evaluate_range(spec, res.design.arch, float(res.design.lobe_k[0, 0]))
        t_check.append(time.perf_counter() - t0)
    t_eval = statistics.median(t_check)
    n_enum = sum(1 for c in res.candidates if c["status"] in ("feasible", "infeasible"))
    rows.append({"design": name, "method": "ours: exact breakpoint enumeration",
                 "objective": res.evaluation.ratio, "time_s": t_ours,
                 "reach": "global (complete enumeration)",
                 "note": (f"{res.breakpoints} intervals over the {n_enum} of {len(res.candidates)} integer "
                          "choices whose bound could beat the best (the others ruled out by it); "
                          f"ratio {res.evaluation.ratio:.6g}, then largest ln-gap {res.evaluation.max_gap:.4f}; "
                          f"of it the exact re-check (one exact-model evaluation) {t_eval * 1e3:.1f} ms")})
    archs = [c["architecture"] for c in res.candidates]
    lo, hi = spec.stiffness_bounds
    R, G = res.evaluation.ratio, res.evaluation.max_gap
    # the same objective as ours: the widest ratio, then the smallest largest ln-gap between
    # neighbouring stiffness values (lexicographic; the gap is below ln R, so 0.01 gap never
    # trades against a ratio step)

    def value(a, x):
        ev = evaluate_range(spec, a, float(x))
        return -ev.ratio + 0.01 * ev.max_gap, ev.ratio, ev.max_gap

    def reached(ratio, gap):
        return ratio >= R * (1 - 1e-9) and gap <= G + 1e-9

    # peers: one run per architecture (the integers enumerated as for us), k continuous
    de_t, de_hits, de_ratio_t, de_best = [], 0, [], (0.0, np.inf)
    for seed in range(de_runs):
        t1 = time.perf_counter()
        first = first_ratio = None
        for a in archs:
            seen = {}

            def f(x, a=a, seen=seen, t1=t1):
                v, ratio, gap = value(a, x[0])
                nonlocal first, first_ratio
                now = time.perf_counter() - t1
                if first_ratio is None and ratio >= R * (1 - 1e-9):
                    first_ratio = now
                if first is None and reached(ratio, gap):
                    first = now
                if v < seen.get("v", np.inf):
                    seen.update(v=v, ratio=ratio, gap=gap)
                return v

            deadline = t1 + budget

            def stop(*_a, deadline=deadline, **_k):
                return time.perf_counter() > deadline

            optimize.differential_evolution(f, [(lo, hi)], seed=seed, maxiter=200, tol=1e-12,
                                            polish=False, callback=stop)
            if _lex(seen["ratio"], seen["gap"]) < _lex(*de_best):
                de_best = (seen["ratio"], seen["gap"])
        if first is not None:
            de_hits += 1
            de_t.append(first)
        if first_ratio is not None:
            de_ratio_t.append(first_ratio)
    rows.append({"design": name, "method": "scipy differential_evolution (exact model)",
                 "objective": de_best[0], "time_s": statistics.median(de_t) if de_t else float("nan"),
                 "reach": f"{de_hits}/{de_runs} runs",
                 "note": (f"one run per integer choice, maxiter 200; best largest ln-gap {de_best[1]:.4f} "
                          f"(ours {G:.4f}); median time to the ratio alone "
                          f"{statistics.median(de_ratio_t) if de_ratio_t else float('nan'):.3g} s")})
    # SLSQP: each seed a multistart of random (architecture, k) starts, run in full to count how
    # often a start reaches the optimum
    firsts, n_hit, n_run, best = [], 0, 0, (0.0, np.inf)
    evals_first = []  # exact evaluations each seed made up to its first reach
    for seed in range(slsqp_seeds):
        rng = np.random.default_rng(seed)
        t1 = time.perf_counter()
        first = None
        count = [0]

        def counted(a, x, count=count):
            count[0] += 1
            return value(a, x)

        i = 0
        # at least slsqp_starts starts (to count how often a start reaches), then on until the
        # first reach or the budget (a rare reach must still be timed)
        while (i < slsqp_starts or first is None) and time.perf_counter() - t1 < budget:
            i += 1
            a = archs[int(rng.integers(len(archs)))]
            x0 = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
            r = optimize.minimize(lambda x, a=a: counted(a, x[0])[0], [x0], method="SLSQP", bounds=[(lo, hi)])
            _, ratio, gap = counted(a, r.x[0])
            n_run += 1
            if _lex(ratio, gap) < _lex(*best):
                best = (ratio, gap)
            if reached(ratio, gap):
                n_hit += 1
                if first is None:
                    first = time.perf_counter() - t1
                    evals_first.append(count[0])
        firsts.append(first)
    ok = [t for t in firsts if t is not None]
    rows.append({"design": name, "method": "multistart SLSQP (exact model, FD gradients)",
                 "objective": best[0], "time_s": _median_reach(firsts),
                 "reach": f"{len(ok)}/{slsqp_seeds} seeds; {n_hit}/{n_run} starts",
                 "note": (f"{slsqp_starts} starts per seed (more until the first reach, within {budget:.0f} s), "
                          f"time = median over seeds of the first reach; "
                          f"piecewise-constant objective: zero gradient, SLSQP stays at its start (a random "
                          f"search); fastest seed {min(ok) if ok else float('nan'):.3g} s; best largest "
                          f"ln-gap {best[1]:.4f}; exact evaluations to the first reach per seed "
                          f"{sorted(evals_first)} (median {statistics.median(evals_first) if evals_first else float('nan'):g})")})
    return rows


def _warm_up() -> None:
    """Load the libraries once (the casadi import and the IPOPT plugin, ~50 ms, paid once per
    process by every caller) on a problem of its own, then drop its cached NLP, so that the
    timed runs measure building, solving and certifying each design."""
    from dma_opt.design import optimize as op

    spec = spec_from_dict({"design": {"n_units": 1, "stiffness": "shared", "starts": 1},
                           "critical": [{"pattern": [3], "targets": [0.0225]}]}, "<warm-up>")
    optimize_design(spec)
    op._NLP_CACHE.clear()


def bench_fit(n_points: int = 1000, repeats: int = 3) -> dict:
    true = [UnitParams(stiffness=k, rest_active=0.0191, rest_inactive=0.0191 + t)
            for k, t in [(98, 0.0041), (110, 0.0039), (104, 0.0040), (95, 0.0042)]]
    chain = Chain(true)
    pats = [[4, 0, 1, 3], [6, 2, 0, 0], [3, 3, 1, 1], [2, 2, 2, 2], [0, 0, 0, 0], [5, 1, 0, 2]]
    per = int(np.ceil(n_points / len(pats) * 1.3))
    data = synthesize(chain, pats, np.linspace(0.075, 0.100, per), noise=0.003, seed=1)
    idx = np.arange(min(n_points, data.n_points))
    from dma_opt.design import Measurements

    data = Measurements(data.length[idx], data.force[idx], data.masks[idx], data.repeat[idx])
    base = [UnitParams()] * 4
    fit_parameters(data, base)  # warm-up (imports)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fit = fit_parameters(data, base)
        times.append(time.perf_counter() - t0)
    return {"points": data.n_points, "median_s": statistics.median(times), "nfev": fit.nfev,
            "max_rel_err": float(np.max(np.abs(fit.values / np.array([98, 110, 104, 95, 0.0191, 0.0041, 0.0039, 0.004, 0.0042]) - 1)))}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer peer runs (a smoke test)")
    ap.add_argument("--budget", type=float, default=30.0, help="time budget per peer run in s")
    ap.add_argument("--de-runs", type=int, default=3, help="differential_evolution seeds per design")
    ap.add_argument("--starts", type=int, default=20, help="most SLSQP starts per seed")
    ap.add_argument("--slsqp-seeds", type=int, default=5, help="SLSQP multistart seeds per design")
    args = ap.parse_args(argv)
    de_runs, starts = (2, 10) if args.quick else (args.de_runs, args.starts)
    seeds = 2 if args.quick else args.slsqp_seeds
    load0 = os.getloadavg()
    _warm_up()
    rows: list[dict] = []
    for name in ("critical_level8", "stiffness_range", "stiffness_range_full", "robust_level8", "level_envelope"):
        data = tomllib.loads((SPECS / f"{name}.toml").read_text())
        spec = spec_from_dict(data, f"results/design/specs/{name}.toml")
        print(f"running {name} ...", file=sys.stderr, flush=True)
        if spec.stiffness_range is not None:
            rows += bench_range(name, spec, args.budget, de_runs, starts, seeds)
        elif spec.envelopes():
            rows += bench_shared(name, spec, args.budget, de_runs, starts, seeds)
        else:
            rows += bench_target(name, spec, args.budget, de_runs, starts, seeds)
    fit = bench_fit()
    lines = [
        "# Design benchmark: worked designs to their certified optimum, against scipy peers",
        "",
        (f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
         f"load average at start {load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f}, at end "
         f"{os.getloadavg()[0]:.1f} (run under the shared CPU lock; a load near 1 is this benchmark)."),
        (f"Peers: {de_runs} differential_evolution runs (seeds 0..{de_runs - 1}) and {seeds} multistart "
         f"SLSQP runs (seeds 0..{seeds - 1}, up to {starts} starts each), {args.budget:.0f} s budget per run; "
         "reach = best feasible exact objective within 1e-6 (relative to max(1, J*)) of the certified "
         "optimum. A peer's time is the median over its seeds of the time to the first reach (a seed "
         "that never reaches counts as slowest; nan when half or more never reach). Ours: the median "
         f"of {OURS_RUNS} runs from scratch ({RANGE_RUNS} for the millisecond stiffness-range enumeration), after a warm-up on another problem that loads casadi and the IPOPT plugin once (~50 ms)."),
        "",
        "| design | method | objective | time to certified objective (s) | reached | note |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['design']} | {r['method']} | {r['objective']:.9g} | {r['time_s']:.3g} | "
                     f"{r['reach']} | {r['note']} |")
    lines += ["", ("Targets (every worked design to its certified optimum in under 60 s, and at least 10x "
                   "faster than the best peer to the same objective):"), ""]
    for name in dict.fromkeys(r["design"] for r in rows):
        ours = next(r for r in rows if r["design"] == name and r["method"].startswith("ours"))
        peers = [r["time_s"] for r in rows if r["design"] == name and not r["method"].startswith("ours")
                 and np.isfinite(r["time_s"])]
        best = min(peers) if peers else float("nan")
        speed = best / ours["time_s"] if peers else float("inf")
        lines.append(
            f"- {name}: ours {ours['time_s']:.3g} s ({'met' if ours['time_s'] < 60 else 'NOT met'} < 60 s); "
            + (f"best peer {best:.3g} s, {speed:.1f}x ({'met' if speed >= 10 else 'NOT met'} >= 10x)"
               if peers else "no peer reached the certified objective within its budget (10x met)"))
    lines += ["", ("Objectives: critical and robust designs, the largest critical-length error in mm "
                   "(lower is better); level envelope, the largest force error in N; stiffness range, the ratio max K / min K (higher is better), "
                   "then the largest ln-gap between neighbouring stiffness values (lower is better): "
                   "a peer reaches it when it matches both."), ""]
    lines += [(f"Fit of {fit['points']} synthetic points (four units, nine parameters, 3 mN noise): "
               f"median {fit['median_s']:.3f} s over 3 runs, {fit['nfev']} model evaluations, largest "
               f"relative parameter error {fit['max_rel_err']:.1e}."), ""]
    text = "\n".join(lines)
    print(text)
    out = ROOT / "results" / "design" / "bench_design.md"
    from dma_opt.io import write_text_atomic

    write_text_atomic(out, text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
