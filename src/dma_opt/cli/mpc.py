"""CLI hybrid MPC: mpc step/run, demo."""

from __future__ import annotations

import argparse

import numpy as np

from dma_opt.cli import (
    CliError,
    _config_arg,
    _float_arg,
    _load_config,
    _pattern_arg,
    print_json,
    stdout_to_stderr,
    subcommand,
)
from dma_opt.cli.simulate import _plant_from_args
from dma_opt.io import format_pattern


# --- mpc and demo (hybrid MPC: control/mpc, studies/mpc_study) --------------------------------
def _mpc_previous(text: str | None, chains: tuple) -> tuple:
    """``--previous 0,0,0,0`` (one chain) or ``0,0,0,0;1,0,0,0`` (chains A and B)."""
    if text is None:
        return tuple(np.zeros(c.n_units, dtype=np.int64) for c in chains)
    parts = text.split(";")
    if len(parts) != len(chains):
        raise CliError(f"--previous must give {len(chains)} pattern(s) separated by ';' but "
                       f"gives {len(parts)}: {text!r}")
    return tuple(_pattern_arg(p) for p in parts)


@subcommand
def _add_mpc(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mpc", help="hybrid (mixed-integer) MPC: one solve, or a closed loop")
    msub = p.add_subparsers(dest="mpc_command", metavar="ACTION")
    msub.required = True
    st = msub.add_parser("step", help="solve the canonical MPC problem once from a state")
    _config_arg(st)
    st.add_argument("--position", required=True, help="load position x in m")
    st.add_argument("--velocity", default="0", help="velocity in m/s (default 0)")
    st.add_argument("--previous", default=None,
                    help="pattern applied now, e.g. 0,0,0,0 (antagonistic: A;B); default all off")
    st.add_argument("--held", type=int, default=10**9,
                    help="steps the previous pattern has been held (dwell); default: long enough")
    st.add_argument("--disturbance", default=None, help="assumed disturbance in N")
    st.add_argument("--solver", default=None, help="'search' (default) or a MIP backend name")
    st.add_argument("--json", action="store_true", help="print one JSON object")
    st.set_defaults(func=_cmd_mpc_step)
    run = msub.add_parser("run", help="closed loop on the exact plant; trajectory, records, plots")
    _config_arg(run)
    run.add_argument("--steps", type=int, required=True, help="number of control steps")
    run.add_argument("--out", required=True, help="output folder")
    run.add_argument("--x0", default=None, help="initial position in m (default reference + 5 mm)")
    run.add_argument("--disturbance", default=None, help="disturbance force in N")
    run.add_argument("--solver", default=None, help="'search' (default) or a MIP backend name")
    run.add_argument("--no-plots", action="store_true", help="skip the figures")
    run.set_defaults(func=_cmd_mpc_run)


def _cmd_mpc_step(args: argparse.Namespace) -> int:
    from dma_opt.control.mpc import make_solver
    from dma_opt.control.mpc.problem import MPCProblem
    from dma_opt.model.prediction import PredictionModel

    cfg, chains, load, d = _plant_from_args(args)
    x = _float_arg(args.position, "--position")
    v = _float_arg(args.velocity, "--velocity")
    model = PredictionModel(chains, load, cfg.plant.control_period, d)
    prev = _mpc_previous(args.previous, chains)
    if args.held < 0:
        raise CliError(f"--held must be >= 0 but is {args.held}")
    with stdout_to_stderr():  # solver banners (HiGHS, SCIP) must not mix with the result
        solver = make_solver(args.solver or cfg.mpc_solver, model, cfg.mpc)
        res = solver.solve(MPCProblem(model, cfg.mpc, x, v, prev, held=args.held))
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


def _cmd_mpc_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from dma_opt.sim.closed_loop import run_closed_loop
    from dma_opt.studies.mpc_study import make_mpc, write_run

    cfg = _load_config(args)
    if args.steps < 1:
        raise CliError(f"--steps must be >= 1 but is {args.steps}")
    chains = cfg.chains()
    load = cfg.load()
    s = cfg.mpc
    pl = cfg.plant
    x0 = (min(s.x_max, s.reference + 0.005) if args.x0 is None
          else _float_arg(args.x0, "--x0"))
    d = pl.disturbance if args.disturbance is None else _float_arg(args.disturbance,
                                                                   "--disturbance")
    ctl = make_mpc(chains, load, s, control_period=pl.control_period,
                   switch_on_time=pl.switch_on_time, switch_off_time=pl.switch_off_time,
                   solver=args.solver or cfg.mpc_solver)
    tf = args.steps * pl.control_period
    traj = run_closed_loop(chains if len(chains) > 1 else chains[0], load, ctl, x0, 0.0,
                           tf - 0.5 * pl.control_period, control_period=pl.control_period,
                           disturbance=d, switch_on_time=pl.switch_on_time,
                           switch_off_time=pl.switch_off_time, sample_dt=1e-3)
    files = write_run(Path(args.out), traj, ctl, s.reference,
                      f"dma-opt mpc run: {args.steps} steps from x0 = {x0} m, "
                      f"disturbance {d:+.2f} N", plots=not args.no_plots)
    from dma_opt.studies.mpc_study import solve_stats

    print_json({"steps": len(ctl.records), "x_final": float(traj.x[-1]),
                "solver": solve_stats(ctl.records), "files": [str(f) for f in files]})
    return 0


@subcommand
def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the main job: closed-loop MPC study on the default actuator")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    from dma_opt.studies.mpc_study import demo

    # progress lines (one per run, several seconds apart) on stderr; stdout stays the result
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    files = demo(Path(args.out))
    print((Path(args.out) / "summary.md").read_text())
    print_json({"files": [str(f) for f in files]})
    return 0
