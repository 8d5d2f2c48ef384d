"""Closed-loop hybrid MPC on the exact plant, against the paper's baseline controller.

The plant is the exact event-driven simulator (solenoid delays 30 ms on / 15 ms off, pull-out
modelled), the default actuator (four units of six, assumed values of ``docs/actuator.md``),
control period 10 ms.  The MPC is :class:`~dma_opt.control.mpc.controller.HybridMPC` with the
exact search, horizon 10, the ``l1`` cost of ``docs/mpc.md``, a minimum dwell of 3 steps
(the 30 ms switch-on time), delay compensation of 2 steps, a disturbance estimate (offset-free)
and a 10 % pull-out margin.  The baseline rows are :mod:`dma_opt.studies.paper_baseline`'s runs
(Method II, as in the paper, and the tuned variant with a disturbance observer), simulated here
in the same process on the same plant.

Scenarios (the paper's Figures 10, 12 and 15): return spring from 0.095 m to 0.090 m; the same
with a -1.5 N disturbance (Fig. 12: the reference needs a push a tension-only chain cannot give,
so no controller reaches it) and with +0.5 N (offset-free); antagonistic pair from 0.090 m to
0.095 m, without and with -1.0 N (Fig. 15).

A last row runs the antagonistic pair with a -1.0 N disturbance in deadline mode (50 ms per step).

Files (``results/mpc/``): ``comparison.csv`` / ``comparison.md`` (metrics per controller and
scenario, per-step solve times, largest proven gap, fallbacks), ``solve_records.csv`` (every MPC step: status, objective, bound,
gap, nodes, solve time), ``fig10_mpc.png``, ``fig12_mpc.png``, ``fig15_mpc.png`` (phase portraits
MPC vs baseline), ``solve_times.png``.  Run: ``python -m dma_opt.studies.make_results mpc_study``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dma_opt.control.metrics import trajectory_metrics
from dma_opt.control.mpc.controller import HybridMPC, make_mpc
from dma_opt.control.mpc.problem import MPCSettings
from dma_opt.control.records import StepRecords, solve_stats
from dma_opt.io import (
    column_units,
    write_frame_atomic,
    write_json_atomic,
    write_text_atomic,
)
from dma_opt.model import default_chain
from dma_opt.model.chain import Chain
from dma_opt.model.loads import load_from_name

logger = logging.getLogger(__name__)

T_FINAL = 3.0
WINDOW = 0.75


@dataclass(frozen=True)
class MPCScenario:
    """One closed-loop MPC run and the baseline scenarios it is compared with."""

    name: str
    figure: str
    load: str  # a name of dma_opt.model.loads.LOADS
    disturbance: float
    x0: float
    reference: float
    baselines: tuple[str, ...]
    time_limit: float | None = None  # deadline mode (s per step)

    def describe(self) -> str:
        """The scenario in words for a legend: load, disturbance and deadline."""
        where = "return spring" if self.load == "return_spring" else (
            "antagonistic pair" if self.load == "antagonistic" else self.load.replace("_", " "))
        text = f"{where}, {self.disturbance:+.1f} N"
        if self.time_limit is not None:
            text += f", {self.time_limit * 1e3:.0f} ms deadline"
        return text


SCENARIOS = (
    MPCScenario("return", "fig10", "return_spring", 0.0, 0.095, 0.090,
                ("return_II", "return_II+tuned")),
    MPCScenario("return_dist", "fig12", "return_spring", -1.5, 0.095, 0.090,
                ("return_II_dist", "return_II_dist+tuned")),
    MPCScenario("return_dist+0.5", "", "return_spring", 0.5, 0.095, 0.090,
                ("return_II_dist+0.5", "return_II_dist+0.5+tuned")),
    MPCScenario("antag", "fig15a", "antagonistic", 0.0, 0.090, 0.095,
                ("antag_II", "antag_II+tuned")),
    MPCScenario("antag_dist", "fig15b", "antagonistic", -1.0, 0.090, 0.095,
                ("antag_II_dist", "antag_II_dist+tuned")),
    # deadline mode: 50 ms per step (the pair has 210 x 210 joint patterns per step)
    MPCScenario("antag_dist@50ms", "", "antagonistic", -1.0, 0.090, 0.095, (), 0.05),
)


def default_settings(reference: float, horizon: int = 10, time_limit: float | None = None,
                     **kw: Any) -> MPCSettings:
    """The study's MPC settings: ``l1``, dwell 3 (30 ms at 10 ms), the canonical weights."""
    base: dict[str, Any] = {"horizon": horizon, "reference": reference, "min_dwell": 3,
                                "time_limit": time_limit}
    base.update(kw)
    return MPCSettings(**base)


def run_scenario(sc: MPCScenario, *, horizon: int = 10, t_final: float = T_FINAL,
                 time_limit: float | None = None, chain: Chain | None = None):
    """Run one MPC scenario on the exact plant; returns ``(trajectory, controller)``."""
    from dma_opt.sim.closed_loop import run_closed_loop

    chain = chain or default_chain()
    load = load_from_name(sc.load)
    chains = (chain,) * load.n_chains
    tl = time_limit if time_limit is not None else sc.time_limit
    ctl = make_mpc(chains, load, default_settings(sc.reference, horizon, tl))
    traj = run_closed_loop(chains, load, ctl, sc.x0, 0.0, t_final, disturbance=sc.disturbance,
                           sample_dt=1e-3)
    return traj, ctl


def records_frame(records: StepRecords):
    """The per-step solve records as a pandas DataFrame (``records.to_frame()``)."""
    return StepRecords(records).to_frame()


def legend_label(name: str) -> str:
    """What a run is, for a legend: ``"MPC"``, or a baseline scenario name made readable.

    Parameters
    ----------
    name : str
        ``"MPC"`` or a scenario name of :mod:`dma_opt.studies.paper_baseline` (``return_II``,
        ``antag_II_dist+tuned``, ...).

    Returns
    -------
    str
        ``"hybrid MPC (T = 10)"``, ``"baseline as in the paper (Method II)"`` or ``"baseline
        + disturbance observer, dead band, look-ahead (Method II)"``.
    """
    if name == "MPC":
        return "hybrid MPC (T = 10)"
    method = "I" if "_I" in name.replace("_II", "") else "II"
    if name.endswith("+tuned"):
        return f"baseline + disturbance observer, dead band, look-ahead (Method {method})"
    return f"baseline as in the paper (Method {method})"


def _phase(ax, traj, reference: float, label: str, color: str) -> None:
    ax.plot(traj.x * 1e3, traj.v * 1e3, lw=0.8, color=color, label=label)
    ax.plot([reference * 1e3], [0], "r+", ms=10, mew=2)
    ax.set_xlabel("position x (mm)")
    ax.set_ylabel("velocity (mm/s)")
    ax.grid(alpha=0.3)


def write_run(out_dir: Path, traj, ctl: HybridMPC, reference: float, title: str,
              plots: bool = True) -> list[Path]:
    """Trajectory, per-step solve records, metrics and plots of one closed-loop MPC run.

    The files have the names :meth:`dma_opt.loop.ClosedLoopResult.save` gives the same tables
    (``trajectory.csv``, ``records.csv``, ``metrics.json``, ``closed_loop.png``, ``phase.png``).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    files.append(write_frame_atomic(column_units(traj.to_frame()), out_dir / "trajectory.csv"))
    files.append(write_frame_atomic(column_units(ctl.records.to_frame()),
                                    out_dir / "records.csv"))
    m = trajectory_metrics(traj, reference, window=min(WINDOW, 0.25 * float(traj.t[-1]) or 0.01))
    from dma_opt.io import keys_with_units

    summary = {"metrics": keys_with_units(m.to_dict()), "solver": solve_stats(ctl.records),
               "settings": {k: getattr(ctl.settings, k) for k in ctl.settings.__dataclass_fields__}}
    files.append(write_json_atomic(summary, out_dir / "metrics.json", default=str))
    if plots:
        from dma_opt.plots import closed_loop_figure, phase_portrait, save_figure

        s = ctl.settings
        fig = closed_loop_figure(traj, reference=reference, bounds=(s.x_min, s.x_max),
                                 records=ctl.records, title=title)
        files.append(save_figure(fig, out_dir / "closed_loop.png", dpi=120))
        fig = phase_portrait([(traj, "MPC")], origin=0.0, title=title)
        files.append(save_figure(fig, out_dir / "phase.png", dpi=120))
    return files


def demo(out_dir: Path, t_final: float = T_FINAL) -> list[Path]:
    """The main job (``make demo``): closed-loop MPC on the default actuator, against the baseline.

    Regulation from 0.095 m to 0.090 m and the same with a +0.5 N disturbance (offset-free), each
    next to the paper's Method II baseline on the same plant.  Writes one folder per run
    (trajectory, per-step solve records, metrics, plot) and ``summary.md``.
    """
    from dma_opt.studies.paper_baseline import SCENARIOS as BASE
    from dma_opt.studies.paper_baseline import run_scenario as run_base

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    lines = ["# dma-opt demo: hybrid MPC in closed loop on the default actuator", "",
             ("Exact plant (solenoid delays 30/15 ms, pull-out modelled), 10 ms period, "
             "horizon 10, dwell 3, exact search to a proven gap of 1e-4."), "",
             ("| run | controller | position radius (mm) | offset (mm) | settling (s) | "
             "toggles/s | pull-outs | solve ms median / p95 / max |"),
             "|---|---|---|---|---|---|---|---|"]
    base = {b.name: b for b in BASE}
    for sc in (SCENARIOS[0], SCENARIOS[2]):
        t0 = time.perf_counter()
        traj, ctl = run_scenario(sc, t_final=t_final)
        files += write_run(out_dir / sc.name, traj, ctl, sc.reference,
                           f"MPC, {sc.name}: x0 = {sc.x0} m, reference {sc.reference} m, "
                           f"disturbance {sc.disturbance:+.1f} N")
        m = trajectory_metrics(traj, sc.reference, window=min(WINDOW, 0.25 * t_final))
        s = solve_stats(ctl.records)
        lines.append(f"| {sc.name} | MPC | {m.position_radius * 1e3:.3f} | {m.offset * 1e3:+.3f} | "
                     f"{m.settling_time:.2f} | {m.toggles_per_second:.1f} | {m.pullouts} | "
                     f"{s['solve_ms_median']:.1f} / {s['solve_ms_p95']:.1f} / "
                     f"{s['solve_ms_max']:.1f} |")
        bt, _ = run_base(base[sc.baselines[0]], t_final=t_final)
        mb = trajectory_metrics(bt, sc.reference, window=min(WINDOW, 0.25 * t_final))
        lines.append(f"| {sc.name} | baseline ({sc.baselines[0]}) | {mb.position_radius * 1e3:.3f} | "
                     f"{mb.offset * 1e3:+.3f} | {mb.settling_time:.2f} | "
                     f"{mb.toggles_per_second:.1f} | {mb.pullouts} | - |")
        logger.info("demo: %s done in %.1f s", sc.name, time.perf_counter() - t0)
    files.append(write_text_atomic(out_dir / "summary.md", "\n".join(lines) + "\n"))
    return files


def main(out_dir: Path) -> list[Path]:
    """Every scenario, MPC and baseline rows, figures and the solve records."""
    import pandas as pd

    from dma_opt.plots import _plt, figure_legend_below, save_figure

    plt = _plt()

    from dma_opt.studies.paper_baseline import SCENARIOS as BASE
    from dma_opt.studies.paper_baseline import run_scenario as run_base

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    base = {b.name: b for b in BASE}
    rows = []
    recs = []
    runs = {}
    for sc in SCENARIOS:
        traj, ctl = run_scenario(sc)
        m = trajectory_metrics(traj, sc.reference, window=WINDOW)
        s = solve_stats(ctl.records)
        label = "MPC (search, T=10)" + (f", deadline {sc.time_limit * 1e3:.0f} ms"
                                         if sc.time_limit else "")
        rows.append({"scenario": sc.name, "figure": sc.figure, "controller": label,
                     "disturbance_N": sc.disturbance, **m.to_dict(),
                     **{k: v for k, v in s.items() if k != "statuses"},
                     "statuses": json.dumps(s["statuses"])})
        recs.append(ctl.records.to_frame().assign(scenario=sc.name))
        runs[sc.name] = {"MPC": traj}
        for bname in sc.baselines:
            bt, _ = run_base(base[bname])
            mb = trajectory_metrics(bt, sc.reference, window=WINDOW)
            rows.append({"scenario": sc.name, "figure": sc.figure,
                         "controller": f"baseline {bname}", "disturbance_N": sc.disturbance,
                         **mb.to_dict()})
            runs[sc.name][bname] = bt
        logger.info("mpc_study: %s: MPC radius %.3f mm, solve median %.1f ms", sc.name,
                    m.position_radius * 1e3, s["solve_ms_median"])
    files = []
    files.append(write_frame_atomic(pd.DataFrame(rows), out_dir / "comparison.csv"))
    rec_df = pd.concat(recs, ignore_index=True)
    rec_df = rec_df[["scenario", *[c for c in rec_df.columns if c != "scenario"]]]
    files.append(write_frame_atomic(rec_df, out_dir / "solve_records.csv"))
    cols = ["scenario", "controller", "position_radius", "offset", "limit_cycle_amplitude",
            "settling_time", "toggles_per_second", "coil_on_time", "switch_work", "pullouts"]
    extra = ["solve ms median / p95 / max", "largest gap", "fallbacks", "statuses"]
    md = ["# Hybrid MPC against the paper's baseline (exact plant, default actuator)", "",
          ("Lengths in mm, settling in s (1 mm band), coil on-time in coil-seconds over 3 s, "
          "switch work in mJ.  Solve times are per control step (ms) over the closed loop."), "",
          "| " + " | ".join(cols + extra) + " |",
          "|" + "---|" * (len(cols) + len(extra))]
    for r in rows:
        vals = []
        for c in cols:
            v = r[c]
            if c in ("position_radius", "offset", "limit_cycle_amplitude"):
                vals.append(f"{v * 1e3:.3f}")
            elif c == "switch_work":
                vals.append(f"{v * 1e3:.2f}")
            elif isinstance(v, float):
                vals.append(f"{v:.3g}")
            else:
                vals.append(str(v))
        if "solve_ms_median" in r:
            vals.append(f"{r['solve_ms_median']:.1f} / {r['solve_ms_p95']:.1f} / "
                        f"{r['solve_ms_max']:.1f}")
            vals.append(f"{r['gap_max']:.2g}")
            vals.append(str(r["fallbacks"]))
            vals.append(r["statuses"])
        else:
            vals += ["-"] * len(extra)
        md.append("| " + " | ".join(vals) + " |")
    files.append(write_text_atomic(out_dir / "comparison.md", "\n".join(md) + "\n"))
    for fig_name, names in (("fig10", ["return"]), ("fig12", ["return_dist"]),
                            ("fig15", ["antag", "antag_dist"])):
        fig, axs = plt.subplots(1, len(names), figsize=(6 * len(names), 4.5), squeeze=False)
        for ax, name in zip(axs[0], names, strict=True):
            sc = next(s for s in SCENARIOS if s.name == name)
            for i, (lab, tr) in enumerate(runs[name].items()):
                _phase(ax, tr, sc.reference, legend_label(lab), f"C{i}")
            where = "return spring" if sc.load == "return_spring" else "antagonistic pair"
            ax.set_title(f"Fig. {sc.figure[3:]}: {where}, disturbance {sc.disturbance:+.1f} N",
                         fontsize=10)
        fig.tight_layout()
        figure_legend_below(fig, axs[0])  # one legend under the panels, never over the data
        files.append(save_figure(fig, out_dir / f"{fig_name}_mpc.png", dpi=130))
    fig, ax = plt.subplots(figsize=(6, 4))
    described = {sc.name: sc.describe() for sc in SCENARIOS}
    for name, g in rec_df.groupby("scenario", sort=False):
        ax.hist(g["solve_time_s"] * 1e3, bins=np.logspace(-1, 3, 50), histtype="step",
                label=described.get(name, name))
    ax.set_xscale("log")
    ax.set_xlabel("solve time per step (ms)")
    ax.set_ylabel("steps")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    files.append(save_figure(fig, out_dir / "solve_times.png", dpi=130))
    return files
