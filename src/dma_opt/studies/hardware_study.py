"""The hardware part's results: an example schedule in every format, and the closed loop on the
emulator against the same loop on the simulator (``results/hardware/``).

* ``mpc_schedule.json`` / ``.csv`` / ``.h``: the hybrid MPC (horizon 10) on the default actuator
  from 95 mm to the 90 mm reference, 150 steps at 10 ms, exported from the closed loop on the
  exact simulator, validated; the three files carry the same content checksum;
* ``emulator_vs_simulator.md`` and ``.png``: the baseline and the MPC in closed loop through the
  serial path to the emulator (lockstep clock) and on the simulator with the same information
  (position only) and the same motor-unit assignment: the largest position difference and the
  number of steps whose solenoid states differ.

The timing of the serial path is a benchmark (``benchmarks/bench_hardware.py``), not part of this
study, so these files do not depend on how busy the machine is.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad

log = logging.getLogger(__name__)

DT = 0.01


def _loops(make_controller, x0: float, t_final: float):
    from dma_opt.hardware.backends import EmulatorBackend
    from dma_opt.hardware.emulator import DeviceEmulator
    from dma_opt.hardware.executor import AssignedController, PositionOnlyPlant, run_on_device
    from dma_opt.sim import Plant, run_loop

    chain, load = default_chain(), ReturnSpringLoad()
    sim = run_loop(PositionOnlyPlant(Plant(chain, load, x0, 0.0)),
                   AssignedController(make_controller(), chain, DT), t_final, control_period=DT,
                   measure_velocity=False)
    emu = DeviceEmulator(chain, load, x0, lockstep=True, watchdog_timeout=30.0)  # no deadline
    dev = run_on_device(EmulatorBackend(emu, (chain,), ack_timeout=0.5), (chain,),
                        AssignedController(make_controller(), chain, DT), t_final,
                        control_period=DT, overrun="run-late")  # every instant, as simulated
    xs = np.array([s.x for s in sim.steps])
    differ = sum(not np.array_equal(a.commanded[0], b.commanded[0])
                 for a, b in zip(sim.steps, dev.steps, strict=True))
    return xs, dev.x, differ


def main(out_dir: Path) -> list[Path]:
    """Write the files of the module docstring into ``out_dir``.

    Parameters
    ----------
    out_dir : pathlib.Path
        The folder (``results/hardware``).

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    from dma_opt.control.baseline import BaselineController, BaselineSettings
    from dma_opt.hardware import save_schedule, schedule_from_trajectory, validate_schedule
    from dma_opt.hardware.build import jsonable
    from dma_opt.io import write_text_atomic
    from dma_opt.plots import _plt, save_figure
    from dma_opt.sim.closed_loop import run_closed_loop
    from dma_opt.studies.mpc_study import default_settings, make_mpc

    chain, load = default_chain(), ReturnSpringLoad()
    settings = default_settings(0.09, horizon=10)
    files: list[Path] = []
    ctl = make_mpc((chain,), load, settings)
    traj = run_closed_loop(chain, load, ctl, 0.095, 0.0, 1.495, control_period=DT)
    sched = schedule_from_trajectory(
        traj, DT, controller="mpc", controller_settings=jsonable(settings),
        notes={"made_by": "python -m dma_opt.studies.make_results hardware_study"})
    rep = validate_schedule(sched, chain, load)
    for ext in ("json", "csv", "h"):
        files.append(save_schedule(sched, out_dir / f"mpc_schedule.{ext}"))
    log.info("hardware: schedule %s (%d steps, valid %s)", sched.checksum(), sched.n_steps,
             rep.ok)

    bs = BaselineSettings(reference=0.09, control_period=DT)
    rows = []
    fig, ax = _plt().subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for name, make, tf in (
        ("baseline (SEA observer, Method II)", lambda: BaselineController((chain,), load, bs),
         1.0),
        ("hybrid MPC (T = 10, exact search)", lambda: make_mpc((chain,), load, settings), 1.0),
    ):
        xs, xd, differ = _loops(make, 0.095, tf)
        t = np.arange(xs.size) * DT
        rows.append(f"| {name} | {xs.size} | {np.max(np.abs(xs - xd)):.3g} | {differ} |")
        ax[0].plot(t, xs * 1e3, lw=2.5, alpha=0.4, label=f"{name}, simulator")
        ax[0].plot(t, xd * 1e3, lw=0.9, ls="--", label=f"{name}, emulator (serial)")
        ax[1].semilogy(t, np.maximum(np.abs(xs - xd), 1e-18), lw=0.9, label=name)
        log.info("hardware: %s: max |dx| %.3g m, %d differing steps", name,
                 np.max(np.abs(xs - xd)), differ)
    ax[0].axhline(90.0, color="k", lw=0.6, ls=":")
    ax[0].set_ylabel("position (mm)")
    ax[0].legend(fontsize=7)
    ax[1].set_ylabel("|x_emulator - x_simulator| (m)\n(0 drawn at 1e-18)")
    ax[1].set_xlabel("time (s)")
    ax[1].legend(fontsize=7)
    ax[0].set_title("closed loop through the serial path to the emulator vs the simulator")
    fig.tight_layout()
    files.append(save_figure(fig, out_dir / "emulator_vs_simulator.png", dpi=120))
    text = "\n".join([
        "# Closed loop on the emulator (serial path, lockstep clock) vs on the simulator",
        "",
        "Default actuator, return spring, from 95 mm to the 90 mm reference, 10 ms period; both",
        "loops see the position only and get the same motor-unit assignment. The emulator's",
        "plant time comes from the frames (whole microseconds), so the two loops are the same",
        "computation up to that rounding. The trajectories are the controllers' behaviour",
        "with position-only measurement (a device senses neither the velocity nor the effective",
        "solenoid state), not an artefact of the emulator: the simulator shows the same.",
        "",
        ("| controller | steps | max abs position difference (m) | steps with different "
         "solenoid states |"),
        "|---|---|---|---|",
        *rows,
        "",
        (f"Example schedule `mpc_schedule.*`: {sched.n_steps} steps, checksum "
         f"`{sched.checksum()}`, {int(sched.toggles().sum())} solenoid toggles, validation "
         f"{'passed' if rep.ok else 'FAILED: ' + str(rep.issues[0])} (rules "
         f"{', '.join(rep.checked)})."),
        "",
    ])
    files.append(write_text_atomic(out_dir / "emulator_vs_simulator.md", text))
    return files
