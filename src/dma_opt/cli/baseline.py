"""CLI the paper's baseline: baseline run/table/design."""

from __future__ import annotations

import argparse

from dma_opt.cli import (
    CliError,
    _config_arg,
    _json_default,
    _load_config,
    print_json,
    subcommand,
)


# --- baseline controller (issue 4) ------------------------------------------------------------
@subcommand
def _add_baseline(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("baseline", help="the paper's SEA-observer controller with quantization")
    bsub = p.add_subparsers(dest="baseline_command", metavar="ACTION")
    bsub.required = True
    run = bsub.add_parser("run", help="closed loop on the exact plant; metrics, steps and a plot")
    _config_arg(run)
    run.add_argument("--method", choices=["I", "II"], default="II", help="quantization method")
    run.add_argument("--x0", type=float, default=None, help="initial position in m "
                     "(default 0.095 return spring, 0.090 antagonistic)")
    run.add_argument("--reference", type=float, default=None,
                     help="position reference in m (default [mpc] reference; antagonistic 0.095)")
    run.add_argument("--t-final", type=float, default=3.0, help="simulated time in s")
    run.add_argument("--disturbance", type=float, default=None,
                     help="constant disturbance in N (default [plant] disturbance)")
    run.add_argument("--estimate-disturbance", action="store_true",
                     help="add a disturbance state to the observer (not in the paper)")
    run.add_argument("--out", default=None, help="directory for metrics.json, steps.csv, phase.png")
    run.set_defaults(func=_cmd_baseline_run)
    tab = bsub.add_parser("table", help="build the Method II lookup table and save it (.npz)")
    _config_arg(tab)
    tab.add_argument("--points", type=int, default=1000, help="length grid points")
    tab.add_argument("--out", required=True, help="output .npz file")
    tab.set_defaults(func=_cmd_baseline_table)
    des = bsub.add_parser("design", help="print the SEA model, gains, poles and ranks as JSON")
    _config_arg(des)
    des.set_defaults(func=_cmd_baseline_design)


def _cmd_baseline_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from dma_opt.control.baseline import BaselineController, BaselineSettings
    from dma_opt.control.metrics import trajectory_metrics
    from dma_opt.sim.closed_loop import run_closed_loop

    cfg = _load_config(args)
    chains, load, plant = cfg.chains(), cfg.load(), cfg.plant
    anta = plant.load != "return_spring"
    ref = args.reference if args.reference is not None else (0.095 if anta else cfg.mpc.reference)
    x0 = args.x0 if args.x0 is not None else (0.090 if anta else 0.095)
    d = args.disturbance if args.disturbance is not None else plant.disturbance
    if not args.t_final > 0:
        raise CliError(f"--t-final must be > 0 (seconds) but is {args.t_final}")
    settings = BaselineSettings(
        method=args.method, reference=ref, control_period=plant.control_period,
        estimate_disturbance=args.estimate_disturbance,
        observer_poles=(-60.0, -70.0, -50.0) if args.estimate_disturbance else (-60.0, -70.0))
    ctl = BaselineController(chains, load, settings)
    traj = run_closed_loop(chains if anta else chains[0], load, ctl, x0, 0.0, args.t_final,
                           control_period=plant.control_period, disturbance=d,
                           switch_on_time=plant.switch_on_time,
                           switch_off_time=plant.switch_off_time, sample_dt=1e-3)
    m = trajectory_metrics(traj, ref)
    out = {"method": args.method, "reference": ref, "x0": x0, "disturbance": d,
           "metrics": m.to_dict(), "design": ctl.design.to_dict()}
    if args.out:
        from dma_opt.io import write_frame_atomic, write_json_atomic
        from dma_opt.plots import _plt, save_figure

        od = Path(args.out)
        od.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out, od / "metrics.json", indent=1, default=_json_default)
        write_frame_atomic(traj.steps_frame(), od / "steps.csv")
        fig, ax = _plt().subplots(figsize=(6, 4.5))
        ax.plot(traj.x * 1e3, traj.v * 1e3, lw=0.8)
        ax.plot([ref * 1e3], [0], "r+", ms=10, mew=2)
        ax.set_xlabel("position x (mm)")
        ax.set_ylabel("velocity (mm/s)")
        ax.set_title(f"baseline, Method {args.method}, d = {d:+g} N")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        save_figure(fig, od / "phase.png", dpi=120)
    print_json(out)
    return 0


def _cmd_baseline_table(args: argparse.Namespace) -> int:
    from dma_opt.control.quantize import LookupTable

    if args.points < 2:
        raise CliError(f"--points must be >= 2 but is {args.points}")
    cfg = _load_config(args)
    tab = LookupTable.build(cfg.chain(), n_points=args.points)
    path = tab.save(args.out)
    print(f"wrote {path} ({tab.patterns.shape[0]} patterns x {tab.grid.size} lengths, "
          f"interpolation error <= {tab.interpolation_error_bound():.3g} N)")
    return 0


def _cmd_baseline_design(args: argparse.Namespace) -> int:
    from dma_opt.control.baseline import BaselineSettings, design_baseline

    cfg = _load_config(args)
    s = BaselineSettings(control_period=cfg.plant.control_period, reference=cfg.mpc.reference)
    d = design_baseline(cfg.chains(), cfg.load(), s)
    print_json(d.to_dict() | {"sea_ranks": list(d.sea.ranks())})
    return 0
