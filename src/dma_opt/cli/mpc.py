"""CLI hybrid MPC: mpc step/run, demo."""

from __future__ import annotations

import argparse

import numpy as np

from dma_opt.cli import (
    CliError,
    _config_arg,
    _float_arg,
    _joint_pattern_arg,
    _json_arg,
    _length_arg,
    _load_config,
    _mpc_args,
    _mpc_settings,
    _state_args,
    _t_final_arg,
    emit,
    print_json,
    stdout_to_stderr,
    subcommand,
)
from dma_opt.cli.simulate import _plant_from_args
from dma_opt.control.mpc.problem import HELD_LONG
from dma_opt.io import format_pattern


# --- mpc and demo (hybrid MPC: control/mpc, studies/mpc_study) --------------------------------
def _mpc_previous(text: str | None, chains: tuple) -> tuple:
    """``--previous 0,0,0,0`` (one chain) or ``0,0,0,0+1,0,0,0`` (chains A and B)."""
    if text is None:
        return tuple(np.zeros(c.n_units, dtype=np.int64) for c in chains)
    pats = _joint_pattern_arg(text, len(chains), "--previous")
    return pats if isinstance(pats, tuple) else (pats,)


@subcommand
def _add_mpc(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mpc", help="hybrid (mixed-integer) MPC: one solve, or a closed loop")
    msub = p.add_subparsers(dest="mpc_command", metavar="ACTION")
    msub.required = True
    st = msub.add_parser(
        "step", help="solve the canonical MPC problem once from a state",
        description="Solve the canonical MPC problem (docs/mpc.md) once from the state --x0, "
        "--v0 with the pattern --previous applied now; print the plan, its predicted states, "
        "the objective, a proven lower bound and the status.")
    _config_arg(st)
    _state_args(st, "load position x in m, e.g. 0.095", required=True)
    st.add_argument("--previous", default=None, metavar="PATTERN",
                    help="pattern applied now, e.g. 0,0,0,0 (antagonistic: A+B); default all off")
    st.add_argument("--held", type=int, default=HELD_LONG, metavar="STEPS",
                    help="steps the previous pattern has been held (dwell); default: long enough")
    st.add_argument("--disturbance", default=None, metavar="N",
                    help="assumed disturbance in N (default: the configuration's)")
    _mpc_args(st)
    _json_arg(st)
    st.set_defaults(func=_cmd_mpc_step)
    run = msub.add_parser(
        "run", help="closed loop on the exact plant; trajectory, records, metrics, plots",
        description="Run the hybrid MPC in closed loop on the exact plant (solenoid delays, "
        "pull-out) and write trajectory.csv, solve_records.csv, metrics.json and "
        "closed_loop.png to --out.")
    _config_arg(run)
    _state_args(run, "initial position in m (default: the reference + 5 mm)")
    _t_final_arg(run, "1.0")
    run.add_argument("--disturbance", default=None, metavar="N",
                     help="disturbance force in N (default: the configuration's)")
    _mpc_args(run)
    run.add_argument("--out", required=True, help="output folder")
    run.add_argument("--no-plots", action="store_true", help="skip the figures")
    _json_arg(run)
    run.set_defaults(func=_cmd_mpc_run)


def _cmd_mpc_step(args: argparse.Namespace) -> int:
    from dma_opt.control.mpc import make_solver
    from dma_opt.control.mpc.problem import MPCProblem
    from dma_opt.model.prediction import PredictionModel

    cfg, chains, load, d = _plant_from_args(args)
    x = _length_arg(args.x0, "--x0", cfg)
    v = _float_arg(args.v0, "--v0")
    settings = _mpc_settings(cfg, args)
    model = PredictionModel(chains, load, cfg.plant.control_period)
    prev = _mpc_previous(args.previous, chains)
    if args.held < 0:
        raise CliError(f"--held must be >= 0 but is {args.held}")
    with stdout_to_stderr():  # solver banners (HiGHS, SCIP) must not mix with the result
        solver = make_solver(args.solver or cfg.mpc_solver, model, settings)
        res = solver.solve(MPCProblem(model, settings, x, v, prev, held=args.held,
                                      disturbance=d))
    out = res.to_dict()
    if args.json:
        print_json(out)
    else:
        print(f"status {res.status}  objective {res.objective:.6g}  bound {res.bound:.6g}  "
              f"gap {res.gap:.3g}  nodes {res.nodes}  solve {res.solve_time_s * 1e3:.2f} ms")
        if res.message:
            print(res.message)
        for t, p in enumerate(res.plan):
            x_t, v_t = res.states[t + 1]
            print(f"  step {t}: {format_pattern(p)}  ->  x = {x_t:.6f} m, "
                  f"v = {v_t:+.5f} m/s")
    return 0 if res.status != "error" else 1


def _last_solve(ctl) -> str:
    return f"solve {ctl.records[-1].solve_time_s * 1e3:.1f} ms" if ctl.records else ""


def _cmd_mpc_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from dma_opt.control.mpc import HybridMPCOptions, make_mpc
    from dma_opt.control.records import solve_stats
    from dma_opt.progress import ProgressController, progress
    from dma_opt.sim.closed_loop import run_closed_loop
    from dma_opt.studies.mpc_study import write_run

    cfg = _load_config(args)
    chains = cfg.chains()
    load = cfg.load()
    s = _mpc_settings(cfg, args)
    pl = cfg.plant
    tf = _float_arg(args.t_final, "--t-final")
    if not tf > 0:
        raise CliError(f"--t-final must be > 0 (seconds) but is {args.t_final}")
    x0 = (min(s.x_max, s.reference + 0.005) if args.x0 is None
          else _length_arg(args.x0, "--x0", cfg))
    v0 = _float_arg(args.v0, "--v0")
    d = pl.disturbance if args.disturbance is None else _float_arg(args.disturbance,
                                                                   "--disturbance")
    with stdout_to_stderr():
        opts = HybridMPCOptions(solver=args.solver or cfg.mpc_solver,
                                control_period=pl.control_period)
        ctl = make_mpc(chains, load, s, opts, switch_on_time=pl.switch_on_time,
                       switch_off_time=pl.switch_off_time)
        n_steps = int(np.ceil(tf / pl.control_period - 1e-9))
        with progress(n_steps, "mpc run", unit="step") as bar:
            traj = run_closed_loop(
                chains, load, ProgressController(ctl, bar, _last_solve),
                x0, v0, tf, control_period=pl.control_period, disturbance=d,
                switch_on_time=pl.switch_on_time, switch_off_time=pl.switch_off_time,
                sample_dt=1e-3)
    files = write_run(Path(args.out), traj, ctl, s.reference,
                      f"dma-opt mpc run: {tf:g} s from x0 = {x0} m, "
                      f"disturbance {d:+.2f} N", plots=not args.no_plots)
    emit(args, {"steps": len(ctl.records), "x_final_m": float(traj.x[-1]),
                "solver": solve_stats(ctl.records), "files": [str(f) for f in files]},
         title=f"dma-opt mpc run: {len(ctl.records)} steps, horizon {s.horizon}")
    return 0


@subcommand
def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="the main job: closed-loop MPC study on the default actuator",
        description="The main job (make demo): hybrid MPC against the paper's baseline on the "
        "built-in default actuator (it takes no --config: the study's scenarios are defined "
        "for that actuator).  Writes summary.md and one folder per run to --out.")
    p.add_argument("--out", default="out/demo", help="output folder")
    _json_arg(p)
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    from dma_opt.studies.mpc_study import demo

    # progress lines (one per run, several seconds apart) on stderr; stdout stays the result
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    files = demo(Path(args.out))
    if args.json:
        print_json({"summary": str(Path(args.out) / "summary.md"),
                    "files": [str(f) for f in files]})
        return 0
    print((Path(args.out) / "summary.md").read_text())
    print("files written:")
    for f in files:
        print(f"  {f}")
    return 0
