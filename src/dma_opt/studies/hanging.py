"""The hanging mass (a load beyond the paper): lift and hold, hybrid MPC against the baseline.

A 0.1 kg mass hangs under gravity from the default actuator (four units of six), ``m x'' = m g -
F(x) + d - c x'`` (:class:`~dma_opt.model.loads.HangingLoad`).  With every motor unit off it rests
at 98.2 mm; the task is to lift it to 90 mm and hold it there, on the exact plant with the
solenoid delays (30 ms on, 15 ms off), 10 ms control period, 2 s.  Controllers: the hybrid MPC of
the MPC study (exact search, horizon 10, dwell 3, delay compensation, disturbance estimate) and
the paper's baseline (SEA observer, state feedback, Method II quantizer), both unchanged: the
load enters each only through its form.

Files (``results/hanging/``): ``fig_hanging.png`` (position over time, phase portrait and the
commanded activation level of both controllers), ``hanging.csv`` / ``hanging.md`` (metrics per
controller).  Run: ``python -m dma_opt.studies.make_results hanging``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dma_opt.control.baseline import BaselineController, BaselineSettings
from dma_opt.control.metrics import trajectory_metrics
from dma_opt.control.mpc import MPCSettings, make_mpc
from dma_opt.control.records import solve_stats
from dma_opt.io import write_frame_atomic, write_text_atomic
from dma_opt.model import default_chain
from dma_opt.model.loads import HangingLoad
from dma_opt.sim import run_closed_loop, static_equilibrium

logger = logging.getLogger(__name__)

LOAD = HangingLoad(mass=0.1)
REFERENCE = 0.090
T_FINAL = 2.0
WINDOW = 0.5


def run(t_final: float = T_FINAL) -> dict:
    """Both closed loops from the all-off rest position; ``{name: (trajectory, controller)}``.

    Parameters
    ----------
    t_final : float
        Length of each run in s.
    """
    chains = (default_chain(),)
    x0 = static_equilibrium(chains, LOAD, np.zeros(4, dtype=int))
    mpc = make_mpc(chains, LOAD, MPCSettings(reference=REFERENCE, min_dwell=3))
    base = BaselineController(chains, LOAD, BaselineSettings(method="II", reference=REFERENCE))
    out = {}
    for name, ctl in (("MPC", mpc), ("baseline II", base)):
        traj = run_closed_loop(chains, LOAD, ctl, x0, 0.0, t_final, sample_dt=1e-3)
        out[name] = (traj, ctl)
        logger.info("hanging: %s done (x(end) = %.2f mm)", name, traj.x[-1] * 1e3)
    return out


def main(out_dir: Path) -> list[Path]:
    """Run both controllers and write the figure and the metrics table.

    Parameters
    ----------
    out_dir : path-like
        Folder for ``fig_hanging.png``, ``hanging.csv`` and ``hanging.md``.
    """
    import pandas as pd

    from dma_opt.plots import _plt, save_figure

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = run()
    rows = []
    for name, (traj, ctl) in runs.items():
        m = trajectory_metrics(traj, REFERENCE, window=WINDOW)
        row = {"controller": name, **m.to_dict()}
        if name == "MPC":
            s = solve_stats(ctl.records)
            row.update({"solve_ms_median": s["solve_ms_median"], "solve_ms_max": s["solve_ms_max"],
                        "fallbacks": s["fallbacks"]})
        rows.append(row)
    files = [write_frame_atomic(pd.DataFrame(rows), out_dir / "hanging.csv")]
    md = ["# Hanging mass (0.1 kg, default actuator): lift from 98.2 mm to 90 mm and hold", "",
          ("Exact plant, solenoid delays 30/15 ms, 10 ms period, 2 s; metrics over the last 0.5 s "
          "(lengths in mm)."), "",
          ("| controller | position radius | offset | limit-cycle amplitude | settling (s) | "
          "toggles/s | pull-outs | solve ms median / max |"), "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        solve = (f"{r['solve_ms_median']:.1f} / {r['solve_ms_max']:.1f}" if "solve_ms_median" in r
                 else "-")
        md.append(f"| {r['controller']} | {r['position_radius'] * 1e3:.3f} | "
                  f"{r['offset'] * 1e3:+.3f} | {r['limit_cycle_amplitude'] * 1e3:.3f} | "
                  f"{r['settling_time']:.2f} | {r['toggles_per_second']:.1f} | {r['pullouts']} | "
                  f"{solve} |")
    files.append(write_text_atomic(out_dir / "hanging.md", "\n".join(md) + "\n"))

    plt = _plt()
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.2))
    for i, (name, (traj, _)) in enumerate(runs.items()):
        col = f"C{i}"
        axs[0].plot(traj.t, traj.x * 1e3, lw=0.8, color=col, label=name)
        axs[1].plot(traj.x * 1e3, traj.v * 1e3, lw=0.7, color=col, label=name)
        lv = [int(sum(int(np.sum(c)) for c in s.commanded)) for s in traj.steps]
        axs[2].step([s.t for s in traj.steps], lv, where="post", lw=0.7, color=col, label=name)
    axs[0].axhline(REFERENCE * 1e3, color="r", ls="--", lw=0.7, label="reference")
    axs[0].set_xlabel("time (s)")
    axs[0].set_ylabel("position x (mm, downwards)")
    axs[0].set_title("lift and hold", fontsize=10)
    axs[1].plot([REFERENCE * 1e3], [0], "r+", ms=10, mew=2)
    axs[1].set_xlabel("position x (mm)")
    axs[1].set_ylabel("velocity (mm/s)")
    axs[1].set_title("phase portrait", fontsize=10)
    axs[2].set_xlabel("time (s)")
    axs[2].set_ylabel("commanded activation level")
    axs[2].set_title("commanded level (motor units on)", fontsize=10)
    for ax in axs:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Hanging mass 0.1 kg on the default actuator: m x'' = m g - F(x) + d", fontsize=10)
    fig.tight_layout()
    files.append(save_figure(fig, out_dir / "fig_hanging.png", dpi=130))
    return files
