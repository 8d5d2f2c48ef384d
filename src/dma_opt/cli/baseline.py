"""CLI the paper's baseline: baseline run/table/design."""

from __future__ import annotations

import argparse

import numpy as np

from dma_opt.cli import (
    CliError,
    _config_arg,
    _float_arg,
    _json_arg,
    _json_default,
    _length_arg,
    _load_config,
    _state_args,
    _t_final_arg,
    emit,
    print_json,
    subcommand,
)


# --- baseline controller ---------------------------------------------------------------------
@subcommand
def _add_baseline(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("baseline", help="the paper's SEA-observer controller with quantization")
    bsub = p.add_subparsers(dest="baseline_command", metavar="ACTION")
    bsub.required = True
    run = bsub.add_parser("run", help="closed loop on the exact plant; metrics, steps and a plot")
    _config_arg(run)
    run.add_argument("--method", choices=["I", "II"], default="II", help="quantization method")
    _state_args(run, "initial position in m (default: 0.095 return spring, 0.090 antagonistic)")
    run.add_argument("--reference", default=None, metavar="M",
                     help="position reference in m (default: [mpc] reference; antagonistic 0.095)")
    _t_final_arg(run)
    run.add_argument("--disturbance", default=None, metavar="N",
                     help="constant disturbance in N (default: the configuration's)")
    run.add_argument("--estimate-disturbance", action="store_true",
                     help="add a disturbance state to the observer (not in the paper)")
    run.add_argument("--out", default=None,
                     help="folder for metrics.json, trajectory.csv, steps.csv, phase.png and "
                     "closed_loop.png (the names `mpc run` and ClosedLoopResult.save give them)")
    _json_arg(run)
    run.set_defaults(func=_cmd_baseline_run)
    tab = bsub.add_parser("table", help="build the Method II lookup table and save it (.npz)")
    _config_arg(tab)
    tab.add_argument("--points", type=int, default=1000, help="length grid points")
    tab.add_argument("--out", required=True, help="output .npz file")
    _json_arg(tab)
    tab.set_defaults(func=_cmd_baseline_table)
    des = bsub.add_parser("design", help="the SEA model, gains, poles and ranks")
    _config_arg(des)
    _json_arg(des)
    des.set_defaults(func=_cmd_baseline_design)


def _cmd_baseline_run(args: argparse.Namespace) -> int:
    from dma_opt.control.baseline import BaselineController, BaselineSettings, paper_scenario
    from dma_opt.control.metrics import trajectory_metrics
    from dma_opt.io import OutputFolder
    from dma_opt.model.ranges import check_force, check_in_window, check_position, check_velocity
    from dma_opt.sim.closed_loop import run_closed_loop

    out_folder = OutputFolder(args.out) if args.out is not None else None  # before the work
    cfg = _load_config(args)
    chains, load, plant = cfg.chains(), cfg.load(), cfg.plant
    x0_paper, ref_paper = paper_scenario(len(chains), cfg.mpc.reference)
    ref = (_length_arg(args.reference, "--reference", cfg) if args.reference is not None
           else ref_paper)
    check_in_window(ref, cfg.mpc.x_min, cfg.mpc.x_max, "--reference")
    x0 = _length_arg(args.x0, "--x0", cfg) if args.x0 is not None else x0_paper
    check_position(chains, load, x0, "--x0")
    v0 = check_velocity(chains, load, _float_arg(args.v0, "--v0"), "--v0")
    d = (_float_arg(args.disturbance, "--disturbance") if args.disturbance is not None
         else plant.disturbance)
    check_force(chains, load, d, "--disturbance")
    tf = _float_arg(args.t_final, "--t-final")
    if not tf > 0:
        raise CliError(f"--t-final must be > 0 (seconds) but is {args.t_final}")
    from dma_opt.budget import check_simulation
    from dma_opt.model.ranges import omega_max

    check_simulation(tf, sample_dt=1e-3, control_period=plant.control_period,
                     omega_max=omega_max(chains, load))  # before any loop or progress bar
    settings = BaselineSettings(
        method=args.method, reference=ref, control_period=plant.control_period,
        estimate_disturbance=args.estimate_disturbance,
        observer_poles=(-60.0, -70.0, -50.0) if args.estimate_disturbance else (-60.0, -70.0))
    ctl = BaselineController(chains, load, settings)
    from dma_opt.progress import ProgressController, progress

    with progress(int(np.ceil(tf / plant.control_period)), "baseline run", unit="step") as bar:
        traj = run_closed_loop(chains, load, ProgressController(ctl, bar),
                               x0, v0, tf, control_period=plant.control_period, disturbance=d,
                               switch_on_time=plant.switch_on_time,
                               switch_off_time=plant.switch_off_time, sample_dt=1e-3)
    m = trajectory_metrics(traj, ref)
    from dma_opt.io import keys_with_units

    out = {"method": args.method, "reference_m": ref, "x0_m": x0, "disturbance_N": d,
           "metrics": keys_with_units(m.to_dict()),
           "design": keys_with_units(ctl.design.to_dict())}
    if out_folder is not None:
        from dma_opt.io import column_units, write_frame_atomic, write_json_atomic
        from dma_opt.plots import closed_loop_figure, phase_portrait, save_figure

        with out_folder as od:  # the whole folder appears at once, or nothing
            files = [write_json_atomic(out, od / "metrics.json", indent=1,
                                       default=_json_default),
                     write_frame_atomic(column_units(traj.to_frame()), od / "trajectory.csv"),
                     write_frame_atomic(column_units(traj.steps_frame()), od / "steps.csv")]
            title = f"baseline, Method {args.method}, d = {d:+g} N"
            files.append(save_figure(phase_portrait([(traj, f"Method {args.method}")],
                                                    title=title), od / "phase.png", dpi=120))
            files.append(save_figure(closed_loop_figure(traj, reference=ref, title=title),
                                     od / "closed_loop.png", dpi=120))
            files = [od.final(f) for f in files]
        out["files"] = [str(f) for f in files]
    emit(args, out, title=f"dma-opt baseline run: Method {args.method}, {tf:g} s")
    return 0


def _cmd_baseline_table(args: argparse.Namespace) -> int:
    from pathlib import Path

    from dma_opt.control.quantize import LookupTable
    from dma_opt.io import save_lookup_table

    if args.points < 2:
        raise CliError(f"--points must be >= 2 but is {args.points}")
    out = Path(args.out)
    if out.suffix != ".npz":
        raise CliError(f"--out must be a file name ending in .npz but is {args.out!r}")
    if out.is_dir():
        raise CliError(f"--out {args.out!r} is a folder; give a file name ending in .npz")
    cfg = _load_config(args)
    tab = LookupTable.build(cfg.chain(), n_points=args.points)
    path = save_lookup_table(tab, args.out)
    if args.json:
        print_json({"file": str(path), "patterns": int(tab.patterns.shape[0]),
                    "lengths": int(tab.grid.size),
                    "interpolation_error_bound_N": float(tab.interpolation_error_bound())})
        return 0
    print(f"wrote {path} ({tab.patterns.shape[0]} patterns x {tab.grid.size} lengths, "
          f"interpolation error <= {tab.interpolation_error_bound():.3g} N)")
    return 0


def _cmd_baseline_design(args: argparse.Namespace) -> int:
    from dma_opt.control.baseline import BaselineSettings, design_baseline

    cfg = _load_config(args)
    s = BaselineSettings(control_period=cfg.plant.control_period, reference=cfg.mpc.reference)
    d = design_baseline(cfg.chains(), cfg.load(), s)
    from dma_opt.io import keys_with_units

    emit(args, keys_with_units(d.to_dict()) | {"sea_ranks": list(d.sea.ranks())},
         title="baseline design")
    return 0
