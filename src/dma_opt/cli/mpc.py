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
    check_patterns,
    emit,
    print_json,
    stdout_to_stderr,
    subcommand,
)
from dma_opt.cli.simulate import _plant_from_args
from dma_opt.control.mpc.problem import HELD_LONG
from dma_opt.io import format_pattern

# --- mpc and demo (hybrid MPC: control/mpc, studies/mpc_study) --------------------------------
MAX_HELD = HELD_LONG
"""Largest ``--held`` (steps): any longer hold satisfies every dwell constraint."""


def _solver_name(args: argparse.Namespace, cfg) -> str:
    """``--solver`` if given (an empty name is an error, not the default), else the config's."""
    if args.solver is None:
        return cfg.mpc_solver
    if not args.solver.strip():
        from dma_opt.control.mpc import solver_names

        raise CliError(f"--solver must name a solver ({', '.join(solver_names())}) but is empty")
    from dma_opt.control.mpc import solver_names

    if args.solver not in solver_names():
        raise CliError(f"--solver must be one of {', '.join(solver_names())} but is "
                       f"{args.solver!r}")
    return args.solver


def _with_time_limit(cfg, settings):
    """``settings`` with the budget's default time limit if neither the configuration nor
    ``--time-limit`` set one: no solve the command line starts runs unbounded."""
    import dataclasses

    if settings.time_limit is not None:
        return settings
    return dataclasses.replace(settings, time_limit=cfg.budget.solve_time_limit)


def _build_limit(cfg, settings):
    """The solve time limit (at least ``[budget] solve_time_limit``) also bounds the one-off
    build of the search's cut tables: a build that reaches it stops there and the solve goes
    on with the cuts built so far (exact, slower to prune), with a warning saying how to build
    the whole table once."""
    from dma_opt.budget import BuildLimit, build_limit

    return build_limit(BuildLimit(
        max(float(settings.time_limit), float(cfg.budget.solve_time_limit)),
        "give a longer --time-limit (or [mpc] time_limit, or [budget] solve_time_limit, in the "
        "configuration file) once to build and cache the whole table"))


def _mpc_previous(text: str | None, chains: tuple) -> tuple:
    """``--previous 0,0,0,0`` (one chain) or ``0,0,0,0+1,0,0,0`` (chains A and B)."""
    if text is None:
        return tuple(np.zeros(c.n_units, dtype=np.int64) for c in chains)
    pats = _joint_pattern_arg(text, len(chains), "--previous")
    check_patterns(chains, pats, "--previous", text)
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
    srv = st.add_mutually_exclusive_group()
    srv.add_argument("--server", action="store_true",
                     help="run in the resident `dma-opt serve` process, started in the background "
                     "if none is running (same output and exit code; later calls skip the "
                     "~1.5 s start-up of a fresh process); also DMA_OPT_SERVER=1")
    srv.add_argument("--no-server", action="store_true",
                     help="run in this process even if DMA_OPT_SERVER=1")
    st.set_defaults(func=_cmd_mpc_step)
    run = msub.add_parser(
        "run", help="closed loop on the exact plant; trajectory, records, metrics, plots",
        description="Run the hybrid MPC in closed loop on the exact plant (solenoid delays, "
        "pull-out) and write trajectory.csv, records.csv (one row per step: status, objective, "
        "bound, gap, solve time), metrics.json, closed_loop.png and phase.png to --out (the "
        "names ClosedLoopResult.save gives them).")
    _config_arg(run)
    _state_args(run, "initial position in m (default: the reference + 5 mm)")
    _t_final_arg(run)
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
    from dma_opt.model.ranges import check_position, check_velocity

    cfg, chains, load, d = _plant_from_args(args)
    x = check_position(chains, load, _length_arg(args.x0, "--x0", cfg), "--x0")
    v = check_velocity(chains, load, _float_arg(args.v0, "--v0"), "--v0")
    model = PredictionModel(chains, load, cfg.plant.control_period)
    prev = _mpc_previous(args.previous, chains)
    if not 0 <= args.held <= MAX_HELD:
        raise CliError(f"--held must be a number of steps in [0, {MAX_HELD}] but is {args.held}")
    settings = _with_time_limit(cfg, _mpc_settings(cfg, args))
    with stdout_to_stderr(), _build_limit(cfg, settings):  # banners (HiGHS, SCIP) stay off stdout
        solver = make_solver(_solver_name(args, cfg), model, settings)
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
    import sys

    if res.status in ("optimal", "time_limit", "node_limit") and len(res.plan):
        return 0
    if res.status == "window_violated" and len(res.plan):  # the soft window's answer: a plan
        print(f"dma-opt mpc step: {res.reason}", file=sys.stderr)
        return 0

    print(f"dma-opt mpc step: {res.reason}", file=sys.stderr)
    return 1


def _last_solve(ctl) -> str:
    return f"solve {ctl.records[-1].solve_time_s * 1e3:.1f} ms" if ctl.records else ""


def _cmd_mpc_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from dma_opt.budget import check_simulation
    from dma_opt.control.mpc import HybridMPCOptions, make_mpc
    from dma_opt.control.records import solve_stats
    from dma_opt.io import OutputFolder
    from dma_opt.model.ranges import check_force, check_in_window, check_velocity
    from dma_opt.progress import ProgressController, progress
    from dma_opt.sim.closed_loop import run_closed_loop
    from dma_opt.studies.mpc_study import write_run

    out_folder = OutputFolder(args.out)  # checked before any work
    cfg = _load_config(args)
    chains = cfg.chains()
    load = cfg.load()
    s = _with_time_limit(cfg, _mpc_settings(cfg, args))
    pl = cfg.plant
    tf = _float_arg(args.t_final, "--t-final")
    if not tf > 0:
        raise CliError(f"--t-final must be > 0 (seconds) but is {args.t_final}")
    check_simulation(tf, sample_dt=1e-3, control_period=pl.control_period)  # before the loop
    x0 = (min(s.x_max, s.reference + 0.005) if args.x0 is None
          else check_in_window(_length_arg(args.x0, "--x0", cfg), s.x_min, s.x_max, "--x0"))
    v0 = check_velocity(chains, load, _float_arg(args.v0, "--v0"), "--v0")
    d = pl.disturbance if args.disturbance is None else check_force(
        chains, load, _float_arg(args.disturbance, "--disturbance"), "--disturbance")
    with stdout_to_stderr():
        opts = HybridMPCOptions(solver=_solver_name(args, cfg),
                                control_period=pl.control_period)
        with _build_limit(cfg, s):
            ctl = make_mpc(chains, load, s, opts, switch_on_time=pl.switch_on_time,
                           switch_off_time=pl.switch_off_time)
        n_steps = int(np.ceil(tf / pl.control_period - 1e-9))
        with progress(n_steps, "mpc run", unit="step") as bar:
            traj = run_closed_loop(
                chains, load, ProgressController(ctl, bar, _last_solve),
                x0, v0, tf, control_period=pl.control_period, disturbance=d,
                switch_on_time=pl.switch_on_time, switch_off_time=pl.switch_off_time,
                sample_dt=1e-3)
    with out_folder as od:  # the whole folder appears at once, or nothing
        files = [od.final(f) for f in write_run(
            Path(od.tmp), traj, ctl, s.reference,
            f"dma-opt mpc run: {tf:g} s from x0 = {x0} m, disturbance {d:+.2f} N",
            plots=not args.no_plots)]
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

    from dma_opt.io import OutputFolder
    from dma_opt.studies.mpc_study import demo

    out_folder = OutputFolder(args.out)  # checked before any work
    # progress lines (one per run, several seconds apart) on stderr; stdout stays the result
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    with out_folder as od:  # the whole folder appears at once, or nothing
        files = [od.final(f) for f in demo(Path(od.tmp))]
    if args.json:
        print_json({"summary": str(Path(args.out) / "summary.md"),
                    "files": [str(f) for f in files]})
        return 0
    print((Path(args.out) / "summary.md").read_text())
    print("files written:")
    for f in files:
        print(f"  {f}")
    return 0
