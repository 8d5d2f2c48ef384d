"""Closed loop: the hybrid MPC against its continuous-input peer and the paper's baseline.

Every run is on the exact plant (solenoid delays 30/15 ms, pull-out modelled), default actuator,
10 ms period, 3 s, in the same process:

* ``hybrid MPC``: :class:`~dma_opt.control.mpc.HybridMPC` as in the MPC study (exact search,
  horizon 10, dwell 3, delay compensation 2 steps, disturbance estimate, 10 % pull-out margin),
  with a 1 s limit per step (a step stopped by it applies its best plan);
* ``linear MPC + Method II``: :class:`~dma_opt.control.linear_mpc.LinearMPC` (the net force as
  a continuous input, OSQP, horizon 10, the same estimator, delay compensation and pull-out
  margin), its first force quantized by Method II;
* the paper's baseline (Method II) and its tuned variant (disturbance observer, dead band,
  pull-out look-ahead), from :mod:`dma_opt.studies.paper_baseline`.

Scenarios: the MPC study's (Fig. 10, 12, 15 of the paper and +0.5 N), and a moving reference
(90 mm, a step to 85 mm at 1 s and to 93 mm at 2 s; the baseline has a fixed reference and is
left out there).  Metrics (:mod:`dma_opt.control.metrics`) over the last 0.75 s (for the moving
reference: at 93 mm).

Files (``results/mpc/``): ``peer_comparison.md`` and ``peer_comparison.csv``.  Run:
``python -m dma_opt.studies.make_results peer_study``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dma_opt.control.linear_mpc import LinearMPC, LinearMPCSettings
from dma_opt.control.metrics import trajectory_metrics
from dma_opt.io import write_frame_atomic, write_text_atomic
from dma_opt.model import default_chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad

logger = logging.getLogger(__name__)

T_FINAL = 3.0
WINDOW = 0.75
STEP_LEVELS = (0.090, 0.085, 0.093)
# a real-time controller needs a limit: a step stopped by it applies its best plan (or falls back)
HYBRID_TIME_LIMIT = 1.0
HYBRID = "hybrid MPC (search, T=10, dwell 3, 1 s limit)"


def step_reference(t: float) -> float:
    """90 mm, 85 mm from 1 s, 93 mm from 2 s.

    Parameters
    ----------
    t : float
        Time in s.
    """
    return STEP_LEVELS[0] if t < 1.0 else (STEP_LEVELS[1] if t < 2.0 else STEP_LEVELS[2])


def _window(load) -> tuple[float, float, float]:
    """Reference and position window of the comparison: the pair's middle, or 90 mm."""
    if load.form.n_chains == 2:
        return 0.095, 0.084, 0.106
    return 0.090, 0.076, 0.100


def run_linear(chains, load, x0: float, disturbance: float, reference, t_final: float = T_FINAL):
    """One closed-loop run of the linear-MPC peer; ``(trajectory, controller)``.

    Parameters
    ----------
    chains : tuple of Chain
        Chain A, or chains A and B.
    load : ReturnSpringLoad or AntagonisticLoad
        The load (sets the window: [76, 100] mm or [84, 106] mm).
    x0 : float
        Initial position (m), at rest.
    disturbance : float
        Disturbance force (N) on the plant.
    reference : float or callable
        Position reference (m), or a function of time.
    t_final : float
        Duration (s).
    """
    from dma_opt.control.mpc.controller import delay_steps_for
    from dma_opt.sim.closed_loop import run_closed_loop
    from dma_opt.sim.protocol import SWITCH_OFF_TIME, SWITCH_ON_TIME

    ref0, lo, hi = _window(load)
    st = LinearMPCSettings(reference=ref0 if callable(reference) else reference, x_min=lo,
                           x_max=hi)
    ctl = LinearMPC(chains, load, st, reference=reference,
                    delay_steps=delay_steps_for(SWITCH_ON_TIME, SWITCH_OFF_TIME, 0.01))
    traj = run_closed_loop(chains if len(chains) > 1 else chains[0], load, ctl, x0, 0.0, t_final,
                           disturbance=disturbance, sample_dt=1e-3)
    return traj, ctl


def run_hybrid_step(t_final: float = T_FINAL, time_limit: float | None = None):
    """The hybrid MPC on the moving reference (cut tables prepared for its levels).

    Parameters
    ----------
    t_final : float
        Duration (s).
    time_limit : float or None
        Limit per solve (s).
    """
    from dma_opt.control.mpc import HybridMPCOptions, make_mpc
    from dma_opt.sim.closed_loop import run_closed_loop
    from dma_opt.studies.mpc_study import default_settings

    ch = default_chain()
    load = ReturnSpringLoad()
    ctl = make_mpc((ch,), load, default_settings(STEP_LEVELS[0], time_limit=time_limit),
                   HybridMPCOptions(reference_levels=tuple(STEP_LEVELS)),
                   reference=step_reference)
    traj = run_closed_loop(ch, load, ctl, 0.095, 0.0, t_final, sample_dt=1e-3)
    return traj, ctl


def _field(record: Any, name: str) -> Any:
    """A field of a typed step record, ``None`` where that controller's records lack it (the
    linear MPC has no fallback)."""
    return getattr(record, name, None)


def _solve_ms(records: Sequence[Any]) -> tuple[float, float, float]:
    st = np.array([_field(r, "solve_time_s") for r in records]) * 1e3
    return float(np.median(st)), float(np.percentile(st, 95)), float(st.max())


def main(out_dir: Path) -> list[Path]:
    """Run every scenario with the three controllers; write the comparison table.

    Parameters
    ----------
    out_dir : pathlib.Path
        Folder of ``peer_comparison.md`` and ``peer_comparison.csv``.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    import pandas as pd

    from dma_opt.studies.mpc_study import SCENARIOS, run_scenario
    from dma_opt.studies.paper_baseline import SCENARIOS as BASE
    from dma_opt.studies.paper_baseline import run_scenario as run_base

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    load_avg = os.getloadavg()
    base = {b.name: b for b in BASE}
    ch = default_chain()
    rows = []

    def add(scenario: str, controller: str, traj, ref: float, records: Sequence[Any] | None) -> None:
        m = trajectory_metrics(traj, ref, window=WINDOW)
        row = {"scenario": scenario, "controller": controller, **m.to_dict()}
        if records is not None:
            med, p95, mx = _solve_ms(records)
            row.update(solve_ms_median=med, solve_ms_p95=p95, solve_ms_max=mx)
            row["fallbacks"] = sum(1 for r in records if _field(r, "fallback"))
            row["stopped"] = sum(1 for r in records if _field(r, "status") in ("time_limit",
                                                                          "node_limit"))
        rows.append(row)
        logger.info("peer_study: %s / %s: radius %.3f mm, toggles %.0f/s", scenario, controller,
                    m.position_radius * 1e3, m.toggles_per_second)

    for sc in SCENARIOS:
        if sc.time_limit is not None:
            continue
        load = ReturnSpringLoad() if sc.load == "return_spring" else AntagonisticLoad()
        chains = (ch,) if sc.load == "return_spring" else (ch, ch)
        traj, ctl = run_scenario(sc, time_limit=HYBRID_TIME_LIMIT)
        add(sc.name, HYBRID, traj, sc.reference, ctl.records)
        traj, lctl = run_linear(chains, load, sc.x0, sc.disturbance, sc.reference)
        add(sc.name, "linear MPC (OSQP, T=10) + Method II", traj, sc.reference, lctl.records)
        for bname in sc.baselines:
            bt, _ = run_base(base[bname])
            add(sc.name, f"baseline {bname}", bt, sc.reference, None)
    traj, ctl = run_hybrid_step(time_limit=HYBRID_TIME_LIMIT)
    add("reference steps", HYBRID, traj, STEP_LEVELS[2], ctl.records)
    traj, lctl = run_linear((ch,), ReturnSpringLoad(), 0.095, 0.0, step_reference)
    add("reference steps", "linear MPC (OSQP, T=10) + Method II", traj, STEP_LEVELS[2],
        lctl.records)

    files = [write_frame_atomic(pd.DataFrame(rows), out_dir / "peer_comparison.csv")]
    md = ["# Hybrid MPC against a continuous-input MPC and the paper's baseline", "",
          ("Exact plant, default actuator, 3 s per run; lengths in mm over the last 0.75 s, "
           "settling in s (1 mm band), solve time per control step in ms.  "
           f"`python -m dma_opt.studies.make_results peer_study`; load average at start "
           f"{load_avg[0]:.2f} (2 cores shared)."), "",
          ("| scenario | controller | position radius | offset | limit cycle | settling | "
           "toggles/s | coil on-time | pull-outs | solve ms median / p95 / max | stopped by "
           "the limit / fallbacks |"),
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        solve = (f"{r['solve_ms_median']:.2f} / {r['solve_ms_p95']:.2f} / {r['solve_ms_max']:.1f}"
                 if "solve_ms_median" in r else "-")
        stop = f"{r['stopped']} / {r['fallbacks']}" if "stopped" in r else "-"
        md.append(
            f"| {r['scenario']} | {r['controller']} | {r['position_radius'] * 1e3:.3f} | "
            f"{r['offset'] * 1e3:+.3f} | {r['limit_cycle_amplitude'] * 1e3:.3f} | "
            f"{r['settling_time']:.3g} | {r['toggles_per_second']:.1f} | "
            f"{r['coil_on_time']:.3g} | {r['pullouts']} | {solve} | {stop} |")
    md += ["", "Where the hybrid MPC does not win is stated in `results/README.md` (MPC section)."]
    files.append(write_text_atomic(out_dir / "peer_comparison.md", "\n".join(md) + "\n"))
    return files

