"""Benchmark: quantization Methods I and II, the lookup-table build, and the pair search.

    .venv/bin/python benchmarks/bench_quantize.py [--steps 20000] [--repeat 5] [--out FILE]

Workload: the default actuator (four units of six, 210 distinct patterns), commands uniform in
[0, 3] N at chain lengths uniform in [0.077, 0.101] m, previous pattern random (it only matters for
ties).  Rows, each against a baseline measured in the same run:

* table build, 1000-point grid: ``LookupTable.build`` (one batched ``Chain.table(all).force(grid)``)
  against a per-pattern loop of ``Chain.force(grid, p)`` (210 single-pattern tables).
* Method II look-up per step: ``TableQuantizer.quantize`` (interpolate in length, nearest force among
  the patterns that hold at the length, ties by toggles then level) against the naive exact route
  (``ChainTable.force(L)`` of all 210 patterns, ``np.lexsort`` over (error, toggles, level)), and
  the two must agree whenever the exact nearest is unique by more than the interpolation bound.
* Method I per step (``LinearQuantizer.quantize``).
* Antagonistic pair search (Method II, 210 x 210 pairs) per step.

Target: Method II <= 20 us per step; table build for 1000 points < 1 s.  Best of
``--repeat``; other jobs may share the two cores.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from dma_opt.control.quantize import LinearQuantizer, LookupTable, PairQuantizer, TableQuantizer
from dma_opt.model import default_chain
from dma_opt.model.loads import AntagonisticLoad
from dma_opt.model.pattern_sets import chain_patterns, toggle_matrix

ROOT = Path(__file__).resolve().parents[1]


def best_of(fn, repeat: int) -> float:
    """Best wall time of ``repeat`` calls of ``fn`` (s)."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "baseline" / "bench_quantize.md")
    args = ap.parse_args()

    chain = default_chain()
    pats = chain_patterns(chain)
    rows: list[tuple[str, str, str, str]] = []

    # --- table build --------------------------------------------------------------------------
    grid = np.linspace(0.076, 0.102, 1000)

    def build_batched() -> None:
        chain._cache.clear()
        LookupTable.build(chain, grid=grid)

    def build_loop() -> None:
        chain._cache.clear()
        np.array([chain.force(grid, p) for p in pats])

    tb = best_of(build_batched, args.repeat)
    tl = best_of(build_loop, args.repeat)
    rows.append(("table build, 210 patterns x 1000 lengths", f"{tb * 1e3:.1f} ms",
                 f"per-pattern loop {tl * 1e3:.1f} ms", f"{tl / tb:.1f}x; target < 1 s"))

    # --- Method II per step -------------------------------------------------------------------
    table = LookupTable.build(chain)
    q2 = TableQuantizer(chain, table)
    rng = np.random.default_rng(0)
    n = args.steps
    U = rng.uniform(0.0, 3.0, n)
    L = rng.uniform(0.077, 0.101, n)
    prev = rng.integers(0, len(pats), n)
    cmds = list(zip(U.tolist(), L.tolist(), prev.tolist(), strict=True))

    def run_q2() -> None:
        for u, ell, p in cmds:
            q2.quantize(u, ell, p)

    tab = chain.table(pats)
    ult = tab.ultimate_length()
    lev = pats.sum(axis=1)
    tog = toggle_matrix(chain, pats)
    n_naive = min(n, 2000)

    def naive(u: float, ell: float, p: int) -> int:
        F = tab.force(ell)
        err = np.where(ult >= ell, np.abs(F - u), np.inf)
        err = np.round(err, 9)  # ties within 1e-9 N
        return int(np.lexsort((np.arange(len(pats)), lev, tog[p], err))[0])

    def run_naive() -> None:
        for u, ell, p in cmds[:n_naive]:
            naive(u, ell, p)

    t2 = best_of(run_q2, args.repeat) / n
    tn = best_of(run_naive, max(1, args.repeat // 2)) / n_naive
    # agreement where the exact nearest is unambiguous
    bound = table.interpolation_error_bound()
    agree = checked = 0
    for u, ell, p in cmds[:n_naive]:
        F = tab.force(ell)
        err = np.sort(np.abs(F[ult >= ell] - u))
        if err.size > 1 and err[1] - err[0] > 2 * bound:
            checked += 1
            agree += int(q2.quantize(u, ell, p).index == naive(u, ell, p))
    rows.append(("Method II look-up per step (210 patterns)", f"{t2 * 1e6:.1f} us",
                 f"exact evaluation + lexsort {tn * 1e6:.1f} us",
                 f"{tn / t2:.1f}x; target <= 20 us; same choice {agree}/{checked}"))

    # --- the same through the Quantizer protocol (what the baseline controller calls) ----------
    from dma_opt.control.quantize import ChainQuantizer
    from dma_opt.model.loads import ReturnSpringLoad

    qp = ChainQuantizer(q2, ReturnSpringLoad().form)
    prevs = [(pats[p],) for p in prev[:n].tolist()]
    net_cmds = [(-u, ell, pp) for (u, ell, _), pp in zip(cmds, prevs, strict=True)]
    q2_pat = [(u, ell, pp[0]) for (u, ell, _), pp in zip(cmds, prevs, strict=True)]

    def run_proto() -> None:
        for g, x, pp in net_cmds:
            qp.quantize_net(g, x, pp)

    def run_q2_pat() -> None:
        for u, ell, pp in q2_pat:
            q2.quantize(u, ell, pp)

    tq = best_of(run_proto, args.repeat) / n
    tqd = best_of(run_q2_pat, args.repeat) / n
    rows.append(("Method II via the Quantizer protocol (quantize_net, return spring)",
                 f"{tq * 1e6:.1f} us", f"TableQuantizer.quantize, same calls {tqd * 1e6:.1f} us",
                 f"{tq / tqd:.2f}x"))

    # --- Method I ------------------------------------------------------------------------------
    q1 = LinearQuantizer(chain)

    def run_q1() -> None:
        for u, ell, _ in cmds:
            q1.quantize(u, ell)

    t1 = best_of(run_q1, args.repeat) / n
    rows.append(("Method I per step", f"{t1 * 1e6:.1f} us", f"Method II {t2 * 1e6:.1f} us",
                 f"{t2 / t1:.2f}x"))

    # --- pairs ---------------------------------------------------------------------------------
    pq = PairQuantizer((chain, chain), AntagonisticLoad(), "II", tables=(table, table))
    n_pair = min(n, 2000)
    X = rng.uniform(0.088, 0.100, n_pair).tolist()
    UP = rng.uniform(-2, 2, n_pair).tolist()

    def run_pair() -> None:
        for u, x in zip(UP, X, strict=True):
            pq.quantize(u, x)

    tp = best_of(run_pair, args.repeat) / n_pair
    rows.append(("antagonistic pair search per step (44100 pairs)", f"{tp * 1e6:.1f} us",
                 f"single chain {t2 * 1e6:.1f} us", f"{tp / t2:.1f}x the single chain"))

    import os

    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    head = (f"# Quantization benchmark\n\nMachine: {platform.processor() or platform.machine()}, "
            f"load average {load}, "
            f"Python {platform.python_version()}, NumPy {np.__version__}; best of {args.repeat}; "
            f"{n} Method II steps, interpolation bound {bound:.2e} N.\n"
            "Regenerate: `.venv/bin/python benchmarks/bench_quantize.py`\n\n")
    lines = ["| workload | this code | baseline (same run) | ratio / target |",
             "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    text = head + "\n".join(lines) + "\n"
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)


if __name__ == "__main__":
    main()
