"""The baseline findings of ``results/README.md``, generated from the results files.

Numbers quoted in prose go stale when a study is re-run.  This module writes the findings block
of ``results/README.md`` (between the markers ``<!-- findings:baseline -->`` and
``<!-- /findings:baseline -->``) from ``results/baseline/metrics.csv`` and
``results/baseline/fig12_window.json``; a test checks that the block in the file is what these
functions produce from the files next to it, so a stale number fails CI.

``fig12_window.json`` is measured here: the paper's Fig. 12 runs (return spring, -1.5 N
disturbance, the paper's linear observer, Methods I and II) over their last 0.75 s: the position
range, the patterns the chain actually had, whether it was taut (chain force > 0), the
equilibrium of the fully-on chain under the disturbance, and the mean error of the observer's
velocity and position estimates.

Run: ``python -m dma_opt.studies.make_results findings`` (after ``paper_baseline``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from dma_opt.io import format_pattern, write_json_atomic, write_text_atomic

START = "<!-- findings:baseline -->"
END = "<!-- /findings:baseline -->"
WINDOW_S = 0.75


def fig12_window(window: float = WINDOW_S) -> dict[str, Any]:
    """Measure the last ``window`` seconds of the paper's Fig. 12 runs (Methods I and II).

    Parameters
    ----------
    window : float
        Length of the final window in s.

    Returns
    -------
    dict
        Per scenario: ``x_min_mm``, ``x_max_mm``, ``patterns`` (effective pattern -> share of
        the window), ``chain_force_min_N`` (> 0: taut throughout), ``v_hat_bias_mm_s`` and
        ``x_hat_bias_mm`` (mean estimate minus truth at the control instants); and the
        equilibrium ``x_eq_full_on_mm`` of the load with every motor unit on under the
        disturbance, and ``x_eq_all_off_mm`` with every motor unit off.
    """
    from scipy.optimize import brentq

    from dma_opt.studies.paper_baseline import SCENARIOS, run_scenario

    out: dict[str, Any] = {"window_s": window}
    for name in ("return_I_dist", "return_II_dist"):
        sc = next(s for s in SCENARIOS if s.name == name)
        traj, ctl = run_scenario(sc)
        w = traj.t >= traj.t[-1] - window
        eff = traj.effective_counts(0)[w]
        pats, counts = np.unique(eff, axis=0, return_counts=True)
        steps = [s for s in traj.steps if s.t >= traj.t[-1] - window]
        recs = [r for r in ctl.records if r.t >= traj.t[-1] - window]
        v_true = np.array([s.v for s in steps])
        x_true = np.array([s.x for s in steps])
        out[name] = {
            "x_min_mm": float(traj.x[w].min() * 1e3),
            "x_max_mm": float(traj.x[w].max() * 1e3),
            "patterns": {format_pattern(p): float(c / counts.sum()) for p, c in zip(pats, counts,
                                                                                strict=True)},
            "chain_force_min_N": float(traj.chain_force(0)[w].min()),
            "v_hat_bias_mm_s": float(np.mean(np.array([r.v_hat for r in recs])
                                             - v_true) * 1e3),
            "x_hat_bias_mm": float(np.mean(np.array([r.x_hat for r in recs])
                                           - x_true) * 1e3),
            "disturbance_N": sc.disturbance,
        }
        chain, load = traj.chains[0], traj.load
    d = out["return_II_dist"]["disturbance_N"]
    full = chain.n_healthy

    def net(x: float, pattern) -> float:
        return float(load.spring_force(x)) + d - float(chain.force(x, pattern))

    out["x_eq_full_on_mm"] = brentq(net, 0.05, 0.1, args=(full,)) * 1e3
    out["x_eq_all_off_mm"] = brentq(net, 0.05, 0.1, args=(np.zeros_like(full),)) * 1e3
    out["full_on_pattern"] = format_pattern(full)
    return out


def findings_markdown(metrics_csv: Path, fig12_json: Path) -> str:
    """The findings block (without its markers) from the two results files.

    Parameters
    ----------
    metrics_csv : pathlib.Path
        ``results/baseline/metrics.csv``.
    fig12_json : pathlib.Path
        ``results/baseline/fig12_window.json`` (:func:`fig12_window`).

    Returns
    -------
    str
        Markdown: the table of the paper's method as written next to the improved variant, and
        what the Fig. 12 runs do at the end.
    """
    import pandas as pd

    m = pd.read_csv(metrics_csv).set_index("scenario")
    f = json.loads(Path(fig12_json).read_text())
    rows = ["return_I", "return_II", "return_I_dist", "return_II_dist", "antag_II",
            "antag_II_dist"]
    lines = [
        ("The paper's method as written (a linear SEA observer that does not see the nonlinear "
        "force or a constant disturbance; Method I picks the available force nearest the "
        "command, Method II the nearest entry of its look-up table, ties broken only when "
        "exactly equal) next to the project's improved variant (`+tuned`: adds a disturbance "
        "state to the observer, a 50 mN dead band in the quantizer so near-ties go to the "
        "fewest toggles, and a 40 ms pull-out look-ahead).  Every number below is read from "
        "`metrics.csv` and `fig12_window.json` by `dma_opt.studies.findings`."),
        "",
        ("| scenario (figure) | variant | radius R (mm) | offset (mm) | limit-cycle amplitude (mm) "
        "| toggles/s | pull-outs |"),
        "|---|---|---|---|---|---|---|",
    ]
    for name in rows:
        for key, label in ((name, "paper as written"), (name + "+tuned", "+tuned")):
            if key not in m.index:
                continue
            r = m.loc[key]
            fig = m.loc[name, "figure"] if isinstance(m.loc[name, "figure"], str) else ""
            lines.append(
                f"| {name} ({fig}) | {label} | {r['position_radius'] * 1e3:.2f} | "
                f"{r['offset'] * 1e3:+.2f} | {r['limit_cycle_amplitude'] * 1e3:.2f} | "
                f"{r['toggles_per_second']:.0f} | {int(r['pullouts'])} |")
    f1, f2 = f["return_I_dist"], f["return_II_dist"]

    def pats(d: dict[str, float]) -> str:
        return ", ".join(f"`{p}` {share:.0%}" for p, share in sorted(d.items(),
                                                                       key=lambda kv: -kv[1]))

    lines += [
        "",
        (f"Fig. 12 (return spring, {f2['disturbance_N']:+.1f} N): the paper explains the final "
        "oscillation by the actuator sitting in Class Zero, where no pattern can pull.  That "
        "is not what these runs do.  Over their last "
        f"{f['window_s']:.2f} s the position stays within {f1['x_min_mm']:.1f}-"
        f"{f1['x_max_mm']:.1f} mm (Method I) and {f2['x_min_mm']:.1f}-{f2['x_max_mm']:.1f} mm "
        f"(Method II); the chain is taut throughout (least chain force "
        f"{min(f1['chain_force_min_N'], f2['chain_force_min_N']):.2f} N) and almost fully on "
        f"(Method I: {pats(f1['patterns'])}; Method II: {pats(f2['patterns'])}).  The state "
        f"oscillates, undamped, about the equilibrium of the fully-on chain under the "
        f"disturbance, {f['x_eq_full_on_mm']:.1f} mm (all off it would rest at "
        f"{f['x_eq_all_off_mm']:.1f} mm, short of the 90 mm reference, which would need the "
        "chain to push).  The controller keeps commanding full force because its velocity "
        f"estimate is biased by {f2['v_hat_bias_mm_s']:+.0f} mm/s on average (position "
        f"estimate {f2['x_hat_bias_mm']:+.2f} mm): the observer has no state for a constant "
        "disturbance, so the unexplained force shows up as velocity.  The `+tuned` rows add "
        "that state."),
        "",
        ("Fig. 15a (antagonistic pair, no disturbance): the paper as written does oscillate: "
        f"limit-cycle amplitude {m.loc['antag_II', 'limit_cycle_amplitude'] * 1e3:.2f} mm, "
        f"{m.loc['antag_II', 'toggles_per_second']:.0f} toggles/s and "
        f"{int(m.loc['antag_II', 'pullouts'])} pull-outs, from the exact-tie quantizer "
        "switching between patterns of nearly equal force; the dead band of `+tuned` "
        f"brings it to {m.loc['antag_II+tuned', 'limit_cycle_amplitude'] * 1e3:.2f} mm and "
        f"{m.loc['antag_II+tuned', 'toggles_per_second']:.0f} toggles/s."),
    ]
    return "\n".join(lines)


def replace_block(text: str, block: str) -> str:
    """``text`` with the findings block between the markers replaced by ``block``.

    Parameters
    ----------
    text : str
        The README.
    block : str
        The new block (without markers).

    Returns
    -------
    str
        The README with the block replaced.

    Raises
    ------
    ValueError
        The markers are missing or out of order.
    """
    i, j = text.find(START), text.find(END)
    if i < 0 or j < i:
        raise ValueError(f"results/README.md must hold {START} ... {END}")
    return text[: i + len(START)] + "\n" + block + "\n" + text[j:]


def main(out_dir: Path) -> list[Path]:
    """Measure the Fig. 12 window, then rewrite the findings block of ``results/README.md``.

    Parameters
    ----------
    out_dir : pathlib.Path
        ``results/baseline`` (holds ``metrics.csv`` from ``paper_baseline``).

    Returns
    -------
    list of pathlib.Path
        ``fig12_window.json`` and ``results/README.md``.
    """
    out_dir = Path(out_dir)
    fj = write_json_atomic(fig12_window(), out_dir / "fig12_window.json")
    readme = out_dir.parent / "README.md"
    block = findings_markdown(out_dir / "metrics.csv", fj)
    return [fj, write_text_atomic(readme, replace_block(readme.read_text(), block))]
