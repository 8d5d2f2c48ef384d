"""Benchmark: exact chain-force evaluation against root finding, in one run on this machine.

    .venv/bin/python benchmarks/bench_model.py [--lengths 10000] [--repeat 5] [--out FILE]

Workload: the default actuator (docs/actuator.md), all 210 distinct patterns of
P = 4 units with N = 6 motor units, 10^4 chain lengths spanning slack to beyond every critical
length (0.07 m .. 0.11 m).  Rows:

* ``exact: ChainTable.force``: the model's evaluation, ``Chain.table(all_patterns).force(L)``;
  table build time and first call (which prepares per-pattern interpolation rows) reported
  separately, steady-state evaluation = best of ``--repeat``.
* ``max-of-lines (same table)``: the model's previous evaluation, ``F = max(0, max_q (Phi_q +
  S_q (L - L_q)))`` by broadcasting over (B, n, Q), on the same table arrays (a second exact method).
* ``root finding: nested brentq``: the test oracle (``tests/model/oracles.py``): brentq on the
  chain length ``L(F) - L``, each unit length by brentq on ``f_i(l) - F``.  Scalar Python, so it
  runs on a random subsample of (pattern, length) pairs; its rate is extrapolated per evaluation.
* ``root finding: vectorised bisection``: the same nested root finding done by NumPy bisection on
  all sampled pairs at once (64 outer x 64 inner halvings, to ~1e-16 relative) -- the strongest
  root-finding baseline we could write without the table; also on a subsample, extrapolated.

Each row also reports the largest force difference from the exact evaluation on the points it ran.
Timing noise: other jobs may share the 2 cores; best-of-N is reported.
"""

from __future__ import annotations

import argparse
import importlib.util
import platform
import sys
import time
from pathlib import Path

import numpy as np

from dma_opt.model import default_chain, enumerate_patterns

ROOT = Path(__file__).resolve().parents[1]


def _load_oracles():  # returns the oracle module
    name = "dma_opt_tests_model_oracles"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / "model" / "oracles.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _best(fn, repeat: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def max_of_lines(tab, lengths: np.ndarray) -> np.ndarray:
    """F(L) = max(0, max_q Phi_q + S_q (L - L_q)) broadcast over (B, n, Q) (padding: L_q = inf)."""
    x = lengths.reshape(1, -1, 1)
    lines = tab.breaks_force[:, None] + tab.slopes[:, None] * (x - tab.breaks_length[:, None])
    return np.maximum(lines.max(axis=-1), 0.0)


def vectorised_bisection(
    k: np.ndarray, rest: np.ndarray, lengths: np.ndarray, n_outer: int = 64, n_inner: int = 64
) -> np.ndarray:
    """Chain force by nested bisection, vectorised over pairs.

    ``k``, ``rest``: (S, P, N) lobe stiffness and rest length for each sampled pair; ``lengths``
    (S,).  Inner: unit length ``l`` with ``sum_j k_j max(0, l - r_j) = F`` on
    ``[min r, max r + F / sum k]``; outer: ``F`` with ``sum_i l_i(F) = L`` on ``[0, F_hi]``.
    """
    ktot = k.sum(-1)  # (S, P)
    rmin, rmax = rest.min(-1), rest.max(-1)
    l0 = rmin.sum(-1)
    f_lo = np.zeros_like(lengths)
    f_hi = np.maximum(lengths - l0, 0.0) / (1.0 / ktot).sum(-1) * (1 + 1e-9) + 1e-12

    def unit_lengths(f: np.ndarray) -> np.ndarray:
        lo = rmin.copy()
        hi = rmax + f[:, None] / ktot
        for _ in range(n_inner):
            mid = 0.5 * (lo + hi)
            fm = (k * np.maximum(0.0, mid[..., None] - rest)).sum(-1)
            below = fm < f[:, None]
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        return 0.5 * (lo + hi)

    for _ in range(n_outer):
        mid = 0.5 * (f_lo + f_hi)
        short = unit_lengths(mid).sum(-1) < lengths
        f_lo = np.where(short, mid, f_lo)
        f_hi = np.where(short, f_hi, mid)
    return np.where(lengths <= l0, 0.0, 0.5 * (f_lo + f_hi))


def run(n_lengths: int, repeat: int, n_brentq: int, n_bisect: int, seed: int) -> dict:
    O = _load_oracles()
    chain = default_chain()
    pats = enumerate_patterns(6, 4)
    L = np.linspace(0.07, 0.11, n_lengths)
    B = len(pats)
    n_eval = B * L.size
    res: dict = {"B": B, "n": L.size, "n_eval": n_eval}

    t_build, tab = _best(lambda: chain.table(pats), repeat)
    res["build_s"] = t_build
    t0 = time.perf_counter()
    f_exact = tab.force(L)  # first call: prepares the per-pattern rows
    res["first_s"] = time.perf_counter() - t0
    res["exact_s"], _ = _best(lambda: tab.force(L), repeat)
    res["exact_cold_s"], _ = _best(lambda: chain.table(pats).force(L), max(1, repeat // 2))

    res["lines_s"], f_lines = _best(lambda: max_of_lines(tab, L), max(1, repeat // 2))
    res["lines_err"] = float(np.abs(f_lines - f_exact).max())

    # the other batched queries on the same workload (informational; no target)
    res["queries"] = {}
    for q in ("stiffness", "unit_lengths", "unit_classes", "lobe_forces"):
        res["queries"][q], _ = _best(lambda q=q: getattr(tab, q)(L), max(1, repeat // 2))

    # per-call latency of the single-pattern API on one scalar length (table cached per pattern)
    p1 = [4, 0, 1, 3]
    chain.force(0.09, p1)
    n_calls = 2000
    t_call, _ = _best(lambda: [chain.force(0.09, p1) for _ in range(n_calls)], 3)
    res["scalar_call_s"] = t_call / n_calls

    rng = np.random.default_rng(seed)
    # sampled (pattern, length) pairs for the root finders
    bi = rng.integers(0, B, n_brentq)
    li = rng.integers(0, L.size, n_brentq)
    u = chain.units[0]
    ochains = {}

    def oracle_chain(b: int):
        if b not in ochains:
            ous = []
            for m in pats[b]:
                act = tuple(bool(j < m) for j in range(u.n_motor_units))
                ous.append(O.OUnit(tuple(u.k), tuple(u.l_a), tuple(u.l_o), tuple(u.f_hold), act))
            ochains[b] = O.OChain(ous)
        return ochains[b]

    for b in set(bi.tolist()):
        oracle_chain(b)
    t0 = time.perf_counter()
    fb = np.array([oracle_chain(b).force(L[i]) for b, i in zip(bi, li)])
    t_b = time.perf_counter() - t0
    res["brentq_pairs"] = n_brentq
    res["brentq_per_eval_s"] = t_b / n_brentq
    res["brentq_err"] = float(np.abs(fb - f_exact[bi, li]).max())

    bi2 = rng.integers(0, B, n_bisect)
    li2 = rng.integers(0, L.size, n_bisect)
    masks = chain.active_masks(pats[bi2])[0]
    k = np.broadcast_to(u.k, masks.shape).copy()
    rest = np.where(masks, u.l_a, u.l_o)
    t_v, fv = _best(lambda: vectorised_bisection(k, rest, L[li2]), max(1, repeat // 2))
    res["bisect_pairs"] = n_bisect
    res["bisect_per_eval_s"] = t_v / n_bisect
    res["bisect_err"] = float(np.abs(fv - f_exact[bi2, li2]).max())
    return res


def table_md(r: dict) -> str:
    ne = r["n_eval"]
    rate_exact = ne / r["exact_s"]
    rows = [
        ("exact: ChainTable.force (steady)", r["exact_s"], rate_exact, "measured", 0.0),
        (
            "exact: Chain.table + force (cold)",
            r["exact_cold_s"],
            ne / r["exact_cold_s"],
            "measured",
            0.0,
        ),
        (
            "exact: max-of-lines, same table",
            r["lines_s"],
            ne / r["lines_s"],
            "measured",
            r["lines_err"],
        ),
        (
            "root finding: nested brentq (oracle)",
            r["brentq_per_eval_s"] * ne,
            1.0 / r["brentq_per_eval_s"],
            f"extrapolated from {r['brentq_pairs']} pairs",
            r["brentq_err"],
        ),
        (
            "root finding: vectorised bisection",
            r["bisect_per_eval_s"] * ne,
            1.0 / r["bisect_per_eval_s"],
            f"extrapolated from {r['bisect_pairs']} pairs",
            r["bisect_err"],
        ),
    ]
    out = [
        (
            f"Workload: {r['B']} patterns x {r['n']} lengths = {ne:.3g} pattern-length "
            "evaluations (default actuator, N=6, P=4, L in [0.07, 0.11] m)."
        ),
        "",
        (
            f"Table build (Chain.table of all {r['B']} patterns): {r['build_s'] * 1e3:.2f} ms; "
            "first force call in the process (one-time warm-up and per-pattern interpolation "
            f"rows): {r['first_s'] * 1e3:.1f} ms. One scalar call "
            f"`Chain.force(0.09, [4, 0, 1, 3])` (cached table): {r['scalar_call_s'] * 1e6:.1f} us."
        ),
        "",
        (
            "| method | time for the workload (s) | evaluations / s | speed-up of exact | how | "
            "max abs diff from exact (N) |"
        ),
        "|---|---:|---:|---:|---|---:|",
    ]
    for name, t, rate, how, err in rows:
        out.append(
            f"| {name} | {t:.4g} | {rate:.3g} | {rate_exact / rate:.3g}x | {how} | {err:.2g} |"
        )
    out += [
        "",
        "Other batched queries on the same table and workload (no target; informational):",
        "",
        "| query | time for the workload (s) | evaluations / s |",
        "|---|---:|---:|",
    ]
    for q, t in r["queries"].items():
        out.append(f"| ChainTable.{q} | {t:.4g} | {ne / t:.3g} |")
    tgt1 = rate_exact >= 1e7
    tgt2 = min(rate_exact * r["brentq_per_eval_s"], rate_exact * r["bisect_per_eval_s"]) >= 100
    out += [
        "",
        (
            f"Targets: >= 1e7 evaluations/s: {'met' if tgt1 else 'NOT met'} "
            f"({rate_exact:.3g}/s); >= 100x root finding: {'met' if tgt2 else 'NOT met'} "
            f"({rate_exact * r['brentq_per_eval_s']:.3g}x the brentq oracle, "
            f"{rate_exact * r['bisect_per_eval_s']:.3g}x vectorised bisection)."
        ),
    ]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--brentq-pairs", type=int, default=300)
    ap.add_argument("--bisect-pairs", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "model" / "bench_model.md")
    a = ap.parse_args(argv)
    r = run(a.lengths, a.repeat, a.brentq_pairs, a.bisect_pairs, a.seed)
    body = table_md(r)
    print(body)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        head = (
            "# Benchmark: exact chain force vs root finding\n\n"
            "Regenerate: `.venv/bin/python benchmarks/bench_model.py` "
            "(writes this file).\n\n"
            f"Machine: {platform.processor() or platform.machine()}, Python "
            f"{platform.python_version()}, NumPy {np.__version__}; "
            f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n\n"
        )
        a.out.write_text(head + body + "\n")
        print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
