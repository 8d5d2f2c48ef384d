"""Figures of simulated trajectories: phase portraits with the critical lengths as vertical lines
(as in the paper's Figure 8), time histories and energy ledgers.  Every function returns a
matplotlib Figure (drawing is the caller's business: see :func:`dma_opt.plots.save_figure`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dma_opt.plots import _plt
from dma_opt.sim.trajectory import CHAIN_NAMES, Trajectory


def _pattern_lines(traj: Trajectory, chain: int = 0) -> dict[str, list[float]]:
    """Critical, slack and ultimate lengths of every effective pattern, as positions x."""
    ch = traj.chains[chain]
    form = traj.load.form
    a, b = form.alpha[chain], form.beta[chain]
    out: dict[str, list[float]] = {"critical": [], "slack": [], "ultimate": []}
    for masks in traj.effective_masks:
        mk = masks[chain]
        tab = ch.table(mk)
        crit = tab.critical_lengths()[0]
        out["critical"] += [(L - a) * b for L in crit[np.isfinite(crit)]]
        out["slack"].append((float(tab.slack_length[0]) - a) * b)
        u = float(tab.ultimate_length()[0])
        if np.isfinite(u):
            out["ultimate"].append((u - a) * b)
    return {k: sorted(set(np.round(v, 12))) for k, v in out.items()}


def phase_portrait(
    trajs: Sequence[tuple[Trajectory, str]],
    *,
    origin: float = 0.0,
    title: str = "",
    lines_from: int = 0,
    draw_ultimate: bool = True,
    extra: Sequence[tuple[np.ndarray, np.ndarray, str, str]] = (),
    ax: Any = None,
) -> Any:
    """Velocity against position (mm, mm/s, relative to ``origin``) for one or more trajectories.

    Vertical lines: the critical lengths (Class II -> III, solid grey) of the effective patterns of
    trajectory ``lines_from``, its slack lengths (dotted) and ultimate lengths (red dashed).
    Pull-out events are marked with a red x.  ``extra`` adds curves ``(x, v, label, style)`` in m.
    """
    plt = _plt()
    if ax is None:
        fig, ax = plt.subplots(figsize=(8.6, 4.6))
    else:
        fig = ax.figure
    for k, (tr, label) in enumerate(trajs):
        ax.plot(1e3 * (tr.x - origin), 1e3 * tr.v, lw=1.0, label=label, color=f"C{k}")
        po = tr.events_of("pullout") + tr.events_of("latch_failed")
        if po:
            ax.plot([1e3 * (e.x - origin) for e in po], [1e3 * e.v for e in po], "rx", ms=8,
                    mew=2, label="pull-out" if k == 0 else None)
    for x, v, label, style in extra:
        ax.plot(1e3 * (np.asarray(x) - origin), 1e3 * np.asarray(v), style, lw=1.0, label=label)
    if trajs:
        ln = _pattern_lines(trajs[lines_from][0])
        for i, xc in enumerate(ln["critical"]):
            ax.axvline(1e3 * (xc - origin), color="0.45", lw=0.9,
                       label="critical lengths" if i == 0 else None)
        for i, xs in enumerate(ln["slack"]):
            ax.axvline(1e3 * (xs - origin), color="0.45", lw=0.9, ls=":",
                       label="slack length" if i == 0 else None)
        if draw_ultimate:
            for i, xu in enumerate(ln["ultimate"]):
                ax.axvline(1e3 * (xu - origin), color="tab:red", lw=0.9, ls="--",
                           label="ultimate length (pull-out)" if i == 0 else None)
    ax.axhline(0.0, color="0.8", lw=0.6, zorder=0)
    ax.set_xlabel(f"position x - {1e3 * origin:.1f} mm  [mm]")
    ax.set_ylabel("velocity [mm/s]")
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.grid(alpha=0.25)
    fig.tight_layout()
    return fig


def time_plot(traj: Trajectory, *, title: str = "") -> Any:
    """Position, effective counts per unit and the energy ledger against time."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(7.0, 7.0), sharex=True)
    ax = axes[0]
    ax.plot(traj.t, 1e3 * traj.x, lw=1.0)
    ax.set_ylabel("x [mm]")
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.25)
    ax = axes[1]
    for c in range(traj.n_chains):
        eff = traj.effective_counts(c)
        for i in range(eff.shape[1]):
            ax.step(traj.t, eff[:, i], where="post", lw=1.0,
                    label=f"chain {CHAIN_NAMES[c]} unit {i}")
    ax.set_ylabel("active motor units")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.25)
    ax = axes[2]
    ax.plot(traj.t, 1e3 * traj.total_energy(), label="total stored + kinetic", lw=1.0)
    ax.plot(traj.t, 1e3 * traj.kinetic_energy(), label="kinetic", lw=0.7)
    ax.plot(traj.t, 1e3 * traj.work_switch, label="work of pattern switches", lw=1.0)
    if np.any(traj.work_pullout):
        ax.plot(traj.t, 1e3 * traj.work_pullout, label="lost at pull-outs", lw=1.0)
    if np.any(traj.work_disturbance):
        ax.plot(traj.t, 1e3 * traj.work_disturbance, label="work of the disturbance", lw=1.0)
    if np.any(traj.work_damping):
        ax.plot(traj.t, -1e3 * traj.work_damping, label="lost to damping", lw=1.0)
    ax.set_ylabel("energy [mJ]")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.25)
    fig.tight_layout()
    return fig
