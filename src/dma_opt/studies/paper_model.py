"""Reproduce the model side of the paper (Sections 2 and 4) in ``results/model/``.

Files written:

* ``counts.md``: pattern, level, ordered-pattern and solenoid-state counts for N=6, P=4 (210, 25,
  2401, 16.8 M), the paper's Eq. 2-3 value (126: the patterns with every unit active; the paper
  gives 210 with 0 included), and the patterns per level (13 at level 8).
* ``patterns.csv``: all 210 patterns with level, slack, critical and ultimate lengths.
* ``level8.md``: the 13 patterns of level 8: same level, different critical lengths (Sec. 2.4).
* ``fig17_model.png``: force and stiffness against length for [4 0 1 3] and [6 2 0 0] with their
  critical lengths (dotted) and ultimate lengths (dashed) and each unit's class (Figure 17, model).
* ``fig17_tables.csv``: the exact piecewise-linear tables (breakpoints) of those two patterns.

Run: ``python -m dma_opt.studies.make_results paper_model``.
"""

from __future__ import annotations

import io
from math import comb
from pathlib import Path

import numpy as np
import pandas as pd

from dma_opt.config import default_config, write_text_atomic
from dma_opt.model.patterns import activation_level, enumerate_patterns
from dma_opt.model.unit import UnitClass

FIG17 = ([4, 0, 1, 3], [6, 2, 0, 0])


def _fmt(p: np.ndarray) -> str:
    return "[" + " ".join(map(str, p)) + "]"


def main(out: Path) -> list[Path]:
    """Write the files listed in the module docstring under ``out``."""
    cfg = default_config()
    chain = cfg.chain()
    N, P = cfg.unit.n_motor_units, cfg.n_units
    pats = enumerate_patterns(N, P)
    levels = activation_level(pats)
    tab = chain.table(pats)
    crit = tab.critical_lengths()
    ult = tab.ultimate_length()
    files: list[Path] = []

    per_level = pd.Series(levels).value_counts().sort_index()
    lines = [
        "# Pattern counts of the default actuator (N = 6 motor units per unit, P = 4 units)",
        "",
        "| quantity | formula | value |",
        "|---|---|---|",
        f"| distinct patterns of identical units | C(N+P, P) | {len(pats)} (C = {comb(N + P, P)}) |",
        (f"| patterns with every unit active (paper's Eqs. 2-3) | C(N-1+P, N-1) | "
        f"{comb(N - 1 + P, N - 1)} (counted: {int((pats.min(axis=1) >= 1).sum())}) |"),
        f"| activation levels | N P + 1 | {len(per_level)} |",
        f"| ordered patterns | (N+1)^P | {len(enumerate_patterns(N, P, ordered=True))} |",
        f"| solenoid on/off states | 2^(N P) | {2 ** (N * P):,} |",
        "",
        ("The paper's two figures agree: its Eqs. 2-3 count the patterns in which every unit has "
         "at least one active motor unit, and it says 210 \"if 0 is included\" as a state."),
        "",
        "Distinct patterns per activation level:",
        "",
        "| level | " + " | ".join(str(i) for i in per_level.index) + " |",
        "|---|" + "---|" * len(per_level),
        "| patterns | " + " | ".join(str(v) for v in per_level.values) + " |",
        "",
    ]
    files.append(write_text_atomic(out / "counts.md", "\n".join(lines)))

    rows = []
    for b, p in enumerate(pats):
        row = {"pattern": _fmt(p), "level": int(levels[b]), "slack_length_m": tab.slack_length[b]}
        for i in range(P):
            row[f"critical_{i}_m"] = crit[b, i]
        row["ultimate_length_m"] = ult[b]
        row["ultimate_force_N"] = tab.ultimate_force[b]
        rows.append(row)
    df = pd.DataFrame(rows)
    buf = io.StringIO()
    df.to_csv(buf, index=False, float_format="%.9g")
    files.append(write_text_atomic(out / "patterns.csv", buf.getvalue()))

    l8 = df[df.level == 8]
    md = [
        "# The 13 patterns of activation level 8 (paper Sec. 2.4, Figure 6)",
        "",
        "Same number of active motor units, different hardening: the critical length (first",
        "Class II to III point) moves with the distribution. Lengths in mm; default actuator.",
        "",
        "| pattern | slack | critical lengths | ultimate (pull-out) | force at ultimate (N) |",
        "|---|---|---|---|---|",
    ]
    for _, r in l8.iterrows():
        cs = ", ".join(f"{r[f'critical_{i}_m'] * 1e3:.3f}" for i in range(P)
                       if np.isfinite(r[f"critical_{i}_m"]))
        md.append(f"| {r.pattern} | {r.slack_length_m * 1e3:.3f} | {cs} | "
                  f"{r.ultimate_length_m * 1e3:.3f} | {r.ultimate_force_N:.3f} |")
    md.append("")
    files.append(write_text_atomic(out / "level8.md", "\n".join(md)))

    from dma_opt.plots import force_length_figure, save_figure

    f17 = np.array(FIG17)
    fig = force_length_figure(chain, f17, np.linspace(0.078, 0.102, 2401), classes=True)
    fig.axes[0].set_title("Length-dependent hardening, model side of the paper's Figure 17")
    files.append(save_figure(fig, out / "fig17_model.png"))

    t17 = chain.table(f17)
    trows = []
    for b, p in enumerate(f17):
        for q in range(t17.breaks_length.shape[1]):
            L = t17.breaks_length[b, q]
            if not np.isfinite(L):
                continue
            cls = chain.table(p).unit_classes_at_force(np.array([t17.breaks_force[b, q] + 1e-12]))[0]
            trows.append({
                "pattern": _fmt(p), "breakpoint": q, "length_m": L,
                "force_N": t17.breaks_force[b, q], "stiffness_right_N_per_m": t17.slopes[b, q],
                "classes_right": " ".join(UnitClass(int(c)).name for c in cls),
            })
        trows.append({"pattern": _fmt(p), "breakpoint": "ultimate",
                      "length_m": t17.ultimate_length()[b], "force_N": t17.ultimate_force[b],
                      "stiffness_right_N_per_m": np.nan, "classes_right": ""})
    buf = io.StringIO()
    pd.DataFrame(trows).to_csv(buf, index=False, float_format="%.9g")
    files.append(write_text_atomic(out / "fig17_tables.csv", buf.getvalue()))
    return files
