"""Reproduce the paper's baseline figures (9, 10a-b, 12a-b, 15a-b) and measure them.

Default actuator (four units of six, assumed values of ``docs/actuator.md``), exact plant with
solenoid delays (30 ms on, 15 ms off), control period 10 ms, the position measured alone.

* Return spring: from ``x0 = 0.095 m`` at rest to ``x_ref = 0.090 m`` (the MPC comparison's
  start and reference); with a disturbance of ``-1.5 N`` for Fig. 12 (it asks the chain to push,
  which a tension-only chain cannot: the state ends in the Class Zero oscillation).
* Antagonistic pair (fixtures 0.190 m apart): from 0.090 m to the symmetric point 0.095 m; with
  ``-1.0 N`` for Fig. 15b.

Writes ``fig*.png``, ``metrics.csv`` / ``metrics.json`` (one row per scenario: the baseline rows
of the MPC comparison; the ``+tuned`` rows are the same method with a disturbance observer, a 50 mN
force dead band and a 40 ms pull-out look-ahead, see :class:`Scenario`), ``fig_tuned.png``
(paper rule against tuned, Method II), ``fig_two_units.png`` (the paper's own two-unit actuator,
rows ``p2_*``) and ``design.json`` (nominal stiffness, gains, poles,
controllability ranks).
Run: ``python -m dma_opt.studies.make_results paper_baseline``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dma_opt.control.baseline import BaselineController, BaselineSettings
from dma_opt.control.metrics import trajectory_metrics
from dma_opt.control.quantize import LookupTable
from dma_opt.control.sea import (
    dma_points,
    linear_pair_points,
    stiffness_controllability,
    taut_stiffness,
)
from dma_opt.model import default_chain
from dma_opt.model.chain import Chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run.

    ``tuned`` adds what the paper's method lacks but costs nothing to add: a disturbance observer
    (constant-disturbance state), a 50 mN force dead band in Method II (forces within it of the
    nearest count as ties, so the fewest toggles win) and a pull-out look-ahead of 40 ms (switch-on
    time plus a period).  The paper rows use the literal rules.
    """

    name: str
    figure: str
    load: str  # "return_spring" or "antagonistic"
    method: str
    disturbance: float
    x0: float
    reference: float
    tuned: bool = False
    n_units: int = 4


T_FINAL = 3.0
# The paper's own simulations use two units of six (Sec. 3.2).  Its loads are not given; these
# scale ours so that the lengths relative to the all-off slack length (46 mm) match the four-unit
# runs: return spring unloaded at 54 mm, fixtures 95 mm apart.
P2_RETURN_LENGTH = 0.054
P2_FIXTURE_DISTANCE = 0.095
_BASE = (
    ("return_I", "fig10a", "return_spring", "I", 0.0, 0.095, 0.090),
    ("return_II", "fig10b", "return_spring", "II", 0.0, 0.095, 0.090),
    ("return_I_dist", "fig12a", "return_spring", "I", -1.5, 0.095, 0.090),
    ("return_II_dist", "fig12b", "return_spring", "II", -1.5, 0.095, 0.090),
    ("return_II_dist+0.5", "", "return_spring", "II", 0.5, 0.095, 0.090),
    ("antag_II", "fig15a", "antagonistic", "II", 0.0, 0.090, 0.095),
    ("antag_II_dist", "fig15b", "antagonistic", "II", -1.0, 0.090, 0.095),
    ("antag_I", "", "antagonistic", "I", 0.0, 0.090, 0.095),
    ("antag_I_dist", "", "antagonistic", "I", -1.0, 0.090, 0.095),
)
_P2 = (
    ("p2_return_I", "p2_10a", "return_spring", "I", 0.0, 0.049, 0.044),
    ("p2_return_II", "p2_10b", "return_spring", "II", 0.0, 0.049, 0.044),
    ("p2_return_I_dist", "p2_12a", "return_spring", "I", -1.5, 0.049, 0.044),
    ("p2_return_II_dist", "p2_12b", "return_spring", "II", -1.5, 0.049, 0.044),
    ("p2_antag_II", "p2_15a", "antagonistic", "II", 0.0, 0.045, 0.0475),
    ("p2_antag_II_dist", "p2_15b", "antagonistic", "II", -1.0, 0.045, 0.0475),
)
SCENARIOS = tuple(Scenario(*b) for b in _BASE) + tuple(
    Scenario(b[0] + "+tuned", "", *b[2:], tuned=True) for b in _BASE) + tuple(
    Scenario(*b, n_units=2) for b in _P2)


def scenario_settings(sc: Scenario) -> BaselineSettings:
    """The controller settings of a scenario."""
    if not sc.tuned:
        return BaselineSettings(method=sc.method, reference=sc.reference)  # type: ignore[arg-type]
    return BaselineSettings(method=sc.method, reference=sc.reference,  # type: ignore[arg-type]
                            estimate_disturbance=True, observer_poles=(-60.0, -70.0, -50.0),
                            tie_tol=0.05, pullout_horizon=0.04)


def run_scenario(sc: Scenario, chain: Chain | None = None, table: LookupTable | None = None,
                 t_final: float = T_FINAL):
    """Run one scenario; returns ``(trajectory, controller)``."""
    from dma_opt.sim.closed_loop import run_closed_loop

    chain = chain or default_chain(sc.n_units)
    if chain.n_units != sc.n_units:
        raise ValueError(f"chain has {chain.n_units} units but scenario {sc.name} needs {sc.n_units}")
    p2 = sc.n_units == 2
    if sc.load == "return_spring":
        load: ReturnSpringLoad | AntagonisticLoad = (
            ReturnSpringLoad(return_length=P2_RETURN_LENGTH) if p2 else ReturnSpringLoad())
        chains: tuple[Chain, ...] = (chain,)
    else:
        load = AntagonisticLoad(fixture_distance=P2_FIXTURE_DISTANCE) if p2 else AntagonisticLoad()
        chains = (chain, chain)
    ctl = BaselineController(chains, load, scenario_settings(sc), tables=table)
    traj = run_closed_loop(chains, load, ctl, sc.x0, 0.0,
                           t_final, disturbance=sc.disturbance, sample_dt=1e-3)
    return traj, ctl


def _phase_plot(ax, traj, ctl, sc: Scenario, metrics, show_estimate: bool = False,
                radius_in_label: bool = True) -> None:
    x_mm = traj.x * 1e3
    v_mm = traj.v * 1e3
    ax.plot(x_mm, v_mm, lw=0.8, color="C0", label="true state")
    if show_estimate:
        h = ctl.history()
        ax.plot(h["x_hat"] * 1e3, h["v_hat"] * 1e3, ".", ms=2, color="C1", label="observer estimate")
    ax.plot([sc.x0 * 1e3], [0], "ko", ms=4, label="start")
    ax.plot([sc.reference * 1e3], [0], "r+", ms=10, mew=2, label="reference")
    chains = traj.chains
    if sc.load == "return_spring":
        from dma_opt.model.pattern_sets import chain_patterns

        slack = chains[0].table(chain_patterns(chains[0])).slack_length
        lo, off = float(slack.min()), float(slack[0])
        if traj.x.min() < lo + 2e-3:  # only where the state gets near it
            ax.axvspan(min(traj.x.min(), lo) * 1e3 - 1.0, lo * 1e3, color="0.85", zorder=0,
                       label="no pattern can pull (Class Zero)")
        ax.axvline(off * 1e3, color="0.6", ls=":", lw=0.8, label="all-off slack length")
    R = metrics.radius
    if math.isfinite(R) and R > 0:
        omega = math.sqrt((traj.load.spring_stiffness + sum(taut_stiffness(c) for c in chains))
                          / traj.load.mass)
        th = np.linspace(0, 2 * np.pi, 200)
        ax.plot((sc.reference + R * np.cos(th)) * 1e3, R * omega * np.sin(th) * 1e3, "r--",
                lw=0.7, label=f"final neighbourhood R = {R * 1e3:.2f} mm" if radius_in_label
                else "final neighbourhood (R in the title)")
    ax.set_xlabel("position x (mm)")
    ax.set_ylabel("velocity (mm/s)")
    ax.grid(alpha=0.3)


def _title(sc: Scenario) -> str:
    load = "return spring" if sc.load == "return_spring" else "antagonistic pair"
    d = f", disturbance {sc.disturbance:+.1f} N" if sc.disturbance else ""
    fig = sc.figure.split("_")[-1].lstrip("fig")
    return f"Fig. {fig.lstrip('0')}: Method {sc.method}, {load}{d}"


def main(out_dir: Path) -> list[Path]:
    """Run every scenario, write figures and tables; returns the files written."""
    from dma_opt.io import write_frame_atomic, write_json_atomic
    from dma_opt.plots import _plt, figure_legend_below, legend_outside, save_figure

    plt = _plt()

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    chain = default_chain()
    table = LookupTable.build(chain)
    chain2 = default_chain(2)
    table2 = LookupTable.build(chain2)
    files: list[Path] = []
    rows = []
    runs = {}
    for sc in SCENARIOS:
        if sc.n_units == 2:
            traj, ctl = run_scenario(sc, chain2, table2)
        else:
            traj, ctl = run_scenario(sc, chain, table)
        m = trajectory_metrics(traj, sc.reference, window=0.75)
        runs[sc.name] = (traj, ctl, m)
        row = {"scenario": sc.name, "figure": sc.figure, "n_units": sc.n_units, "load": sc.load,
               "method": sc.method,
               "disturbance_N": sc.disturbance, "tuned": sc.tuned, "x0": sc.x0, **m.to_dict()}
        rows.append(row)
        if sc.figure and sc.n_units == 4:
            fig, ax = plt.subplots(figsize=(8.4, 4.5))  # axes 6 in wide, legend beside
            _phase_plot(ax, traj, ctl, sc, m)
            ax.set_title(_title(sc), fontsize=10)
            legend_outside(ax)  # beside the axes: inside, it covered the trajectory or R
            fig.tight_layout()
            files.append(save_figure(fig, out_dir / f"{sc.figure}_{sc.name}.png", dpi=130))
    # Figure 9: the observer's estimate against the true state (Method II, return spring)
    sc = SCENARIOS[1]
    traj, ctl, m = runs[sc.name]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    _phase_plot(axes[0], traj, ctl, sc, m, show_estimate=True)
    axes[0].set_title("Fig. 9a: phase portrait with the SEA observer (Method II)", fontsize=10)
    axes[0].legend(fontsize=7)
    h = ctl.history()
    steps = traj.steps
    tv = np.array([s.t for s in steps])
    xv = np.array([s.x for s in steps])
    vv = np.array([s.v for s in steps])
    axes[1].plot(tv, (h["x_hat"] - xv) * 1e3, label="x_hat - x (mm)")
    axes[1].plot(tv, (h["v_hat"] - vv) * 1e3 / 10, label="(v_hat - v) / 10 (mm/s)")
    axes[1].set_xlabel("time (s)")
    axes[1].set_title("Fig. 9b: observer error from the position alone", fontsize=10)
    axes[1].grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    files.append(save_figure(fig, out_dir / "fig09_observer.png", dpi=130))
    # the paper's own two-unit setup, all six panels in one figure
    p2 = [sc for sc in SCENARIOS if sc.n_units == 2]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for ax, sc in zip(axes.T.ravel(), p2, strict=True):
        traj, ctl, m = runs[sc.name]
        _phase_plot(ax, traj, ctl, sc, m, radius_in_label=False)
        ax.set_title(_title(sc).replace(": ", " (two units): ", 1)
                     + f"\nR = {m.radius * 1e3:.2f} mm", fontsize=9)
    fig.tight_layout()
    figure_legend_below(fig, axes.ravel(), ncol=6)  # one legend under the panels, off the data
    files.append(save_figure(fig, out_dir / "fig_two_units.png", dpi=110))
    # paper rule against the tuned baseline (Method II, return spring and antagonistic)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, base in zip(axes, ("return_II", "antag_II"), strict=True):
        for name, col in ((base, "C0"), (base + "+tuned", "C2")):
            traj, _, m = runs[name]
            ax.plot(traj.x * 1e3, traj.v * 1e3, lw=0.7, color=col,
                    label=f"{name}: R = {m.radius * 1e3:.2f} mm, "
                          f"{m.toggles_per_second:.0f} toggles/s")
        sc0 = next(x for x in SCENARIOS if x.name == base)
        ax.plot([sc0.reference * 1e3], [0], "r+", ms=10, mew=2)
        ax.set_xlabel("position x (mm)")
        ax.set_ylabel("velocity (mm/s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_title("Method II, return spring: paper rule vs tuned", fontsize=10)
    axes[1].set_title("Method II, antagonistic pair: paper rule vs tuned", fontsize=10)
    fig.tight_layout()
    files.append(save_figure(fig, out_dir / "fig_tuned.png", dpi=130))
    # tables
    import pandas as pd

    files.append(write_frame_atomic(pd.DataFrame(rows), out_dir / "metrics.csv",
                                    float_format="%.6g"))
    files.append(write_json_atomic(
        [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()}
         for r in rows], out_dir / "metrics.json", indent=1))
    # design: gains, poles, ranks
    ret = runs["return_II"][1].design
    ant = runs["antag_II"][1].design
    lin = stiffness_controllability(
        linear_pair_points(0.095, taut_stiffness(chain), np.linspace(0.07, 0.09, 9),
                           np.linspace(0.10, 0.12, 9)), mass=0.5)
    dma = stiffness_controllability(dma_points((chain, chain), AntagonisticLoad(), 0.095), 0.5)
    dma2 = stiffness_controllability(dma_points((chain, chain), AntagonisticLoad(), 0.090), 0.5)
    cz = stiffness_controllability(dma_points(chain, ReturnSpringLoad(), 0.074), 0.5)
    design = {
        "return_spring": ret.to_dict() | {"sea_ranks": list(ret.sea.ranks())},
        "antagonistic": ant.to_dict() | {"sea_ranks": list(ant.sea.ranks())},
        "stiffness_controllability_rank_of_3": {
            "two_linear_springs": lin.rank,
            "dma_pair_at_0.095m": dma.rank,
            "dma_pair_at_0.090m": dma2.rank,
            "return_spring_dma_at_0.074m_class_zero": cz.rank,
        },
        "lookup_table": {"patterns": int(table.patterns.shape[0]), "grid_points": int(table.grid.size),
                         "grid_m": [float(table.grid[0]), float(table.grid[-1])],
                         "interpolation_error_bound_N": table.interpolation_error_bound()},
    }
    files.append(write_json_atomic(design, out_dir / "design.json", indent=1))
    return files


if __name__ == "__main__":  # pragma: no cover
    import sys

    from dma_opt.studies.make_results import results_dir

    out = Path(sys.argv[1]) if len(sys.argv) > 1 else results_dir() / "baseline"
    for f in main(out):
        print(f)
