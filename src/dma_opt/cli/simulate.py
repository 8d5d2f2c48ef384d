"""CLI simulate: exact open- and closed-loop simulation."""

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
    _state_args,
    _t_final_arg,
    check_patterns,
    emit,
    subcommand,
)
from dma_opt.io import format_pattern


# --- simulate --------------------------------------------------------------------------------
def _sim_patterns(text: str, n_chains: int, name: str) -> object:
    """``"4,0,1,3"`` (one chain) or ``"4,0,1,3+0,0,2,2"`` (chains A and B)."""
    return _joint_pattern_arg(text, n_chains, name)


def _sim_switch(text: str, chains: list, load) -> object:
    """``velocity:EXT/RET``, ``position:X:LEFT/RIGHT``, ``time:T:FIRST/SECOND``; a position
    threshold must be a possible position of the load (:func:`check_position`)."""
    from dma_opt.model.ranges import check_position
    from dma_opt.sim import PositionSwitch, TimeSwitch, VelocitySwitch

    n_chains = len(chains)

    kind, _, rest = text.partition(":")
    usage = ("--switch must be velocity:EXTENDING/RETRACTING, position:X:LEFT/RIGHT or "
             f"time:T:FIRST/SECOND (patterns such as 3,3,3,3/5,1,0,0) but is {text!r}")
    def checked(t: str) -> object:
        pat = _sim_patterns(t, n_chains, "--switch")
        check_patterns(chains, pat, "--switch", text)
        return pat

    if kind == "velocity":
        pair = rest.split("/")
        if len(pair) != 2:
            raise CliError(usage)
        return VelocitySwitch(checked(pair[0]), checked(pair[1]))
    if kind in ("position", "time"):
        at, _, pats = rest.partition(":")
        pair = pats.split("/")
        if len(pair) != 2:
            raise CliError(usage)
        value = _float_arg(at, f"--switch {kind}")
        if kind == "position":
            value = check_position(chains, load, value, "--switch position threshold")
        elif value < 0:
            raise CliError(f"--switch time:T:FIRST/SECOND needs a switching time T >= 0 s but "
                           f"T is {at} in {text!r}")
        a, b = checked(pair[0]), checked(pair[1])
        return PositionSwitch(value, a, b) if kind == "position" else TimeSwitch([value], [a, b])
    raise CliError(usage)


@subcommand
def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="exact simulation of the load: trajectory table, events and phase-portrait plots",
        description="Simulate the configured load exactly (event-driven, closed form between "
        "events).  With --pattern only, the pattern is held from t = 0; with --switch a "
        "switching law runs every control period through the solenoid delays of the config.",
    )
    _config_arg(p)
    p.add_argument("--pattern", default=None,
                   help="pattern held from t = 0 (or the initial pattern with --switch), e.g. "
                   "4,0,1,3; antagonistic: A+B, e.g. 3,3,3,3+1,1,1,1")
    _state_args(p, "initial position in m (chain A length), e.g. 0.090", required=True)
    _t_final_arg(p, None)
    p.add_argument("--switch", default=None,
                   help="switching law: velocity:EXT/RET, position:X:LEFT/RIGHT or time:T:A/B, "
                   "e.g. velocity:3,3,3,3/5,1,0,0")
    p.add_argument("--disturbance", default=None, metavar="N",
                   help="constant disturbance in N (default: the configuration's)")
    p.add_argument("--ideal", action="store_true",
                   help="instant solenoids (no switch-on/off delay)")
    p.add_argument("--control-period", default=None, metavar="S",
                   help="control period in s (default: the configuration's)")
    p.add_argument("--sample-dt", default="0.001", metavar="S", help="output grid in s")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv", help="table format")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-plots", action="store_true", help="write the tables only")
    _json_arg(p)
    p.set_defaults(func=_cmd_simulate)


def _plant_from_args(args: argparse.Namespace) -> tuple:
    """``(cfg, chains, load, disturbance)`` from ``--config`` and ``--disturbance``.

    The disturbance is ``--disturbance`` when given, else the config's ``[plant] disturbance``.
    """
    from dma_opt.model.ranges import check_force

    cfg = _load_config(args)
    chains, load = cfg.chains(), cfg.load()
    d = cfg.plant.disturbance if args.disturbance is None else check_force(
        chains, load, _float_arg(args.disturbance, "--disturbance"), "--disturbance")
    return cfg, chains, load, d


def _control_period_arg(text: str) -> float:
    """``--control-period``: the same range as ``[plant] control_period``."""
    from dma_opt.config import MAX_CONTROL_PERIOD, MIN_CONTROL_PERIOD

    cp = _float_arg(text, "--control-period")
    if not MIN_CONTROL_PERIOD <= cp <= MAX_CONTROL_PERIOD:
        raise CliError(f"--control-period must lie in [{MIN_CONTROL_PERIOD:g}, "
                       f"{MAX_CONTROL_PERIOD:g}] s but is {text!r}")
    return cp


def _cmd_simulate(args: argparse.Namespace) -> int:
    from dma_opt.errors import require
    from dma_opt.io import OutputFolder, column_units, write_frame_atomic
    from dma_opt.model.ranges import check_position, check_velocity
    from dma_opt.sim import run_closed_loop, simulate

    out_folder = OutputFolder(args.out)  # checked before any work
    cfg, chains, load, d = _plant_from_args(args)
    n = len(chains)
    x0 = check_position(chains, load, _length_arg(args.x0, "--x0", cfg), "--x0")
    v0 = check_velocity(chains, load, _float_arg(args.v0, "--v0"), "--v0")
    tf = _float_arg(args.t_final, "--t-final")
    dt = _float_arg(args.sample_dt, "--sample-dt")
    cp = cfg.plant.control_period if args.control_period is None else _control_period_arg(
        args.control_period)
    if args.format == "parquet":
        require("pyarrow", "parquet", "writing Parquet files")
    pattern = None if args.pattern is None else _sim_patterns(args.pattern, n, "--pattern")
    if pattern is not None:
        check_patterns(chains, pattern, "--pattern", args.pattern)
    if args.switch is None and pattern is None:
        raise CliError("give --pattern (held from t = 0) or --switch (a switching law)")
    if pattern is not None:
        _warn_beyond_ultimate(chains, load, pattern, x0)
    if not tf >= 0:
        raise CliError(f"--t-final must be >= 0 (seconds) but is {args.t_final!r}")
    if not dt > 0:
        raise CliError(f"--sample-dt must be > 0 (seconds) but is {args.sample_dt!r}")
    if tf > 0 and dt > tf:
        raise CliError(f"--sample-dt = {args.sample_dt} s is longer than the run (--t-final = "
                       f"{args.t_final} s): the output grid would have no point between the "
                       "start and the end; give a grid step of at most --t-final")
    law = None if args.switch is None else _sim_switch(args.switch, chains, load)  # before work
    from dma_opt.budget import check_simulation
    from dma_opt.model.ranges import omega_max

    check_simulation(tf, sample_dt=dt, control_period=None if args.switch is None else cp,
                     omega_max=omega_max(chains, load))  # before any loop or progress bar
    if args.switch is None:
        traj = simulate(chains, load, pattern, x0, v0, tf, disturbance=d, sample_dt=dt)
        what = f"pattern {args.pattern}"
    else:
        from dma_opt.progress import ProgressController, progress

        delays = ((0.0, 0.0) if args.ideal
                  else (cfg.plant.switch_on_time, cfg.plant.switch_off_time))
        with progress(int(np.ceil(tf / cp)), "simulate", unit="step") as bar:
            traj = run_closed_loop(chains, load, ProgressController(law, bar), x0, v0, tf,
                                   control_period=cp, disturbance=d,
                                   switch_on_time=delays[0], switch_off_time=delays[1],
                                   initial_pattern=pattern, sample_dt=dt)
        what = f"switch {args.switch}"
    full = traj.to_frame()
    grid = full[full["kind"].isin(("start", "sample", "end"))].drop_duplicates("t")
    # trajectory: every recorded instant (column kind); trajectory_grid: the uniform grid alone
    frames = {"trajectory": full, "trajectory_grid": grid, "events": traj.events_frame()}
    if traj.steps:
        frames["steps"] = traj.steps_frame()
    written = []
    with out_folder as od:  # the whole folder appears at once, or nothing
        for name, df in frames.items():
            path = write_frame_atomic(column_units(df), od / f"{name}.{args.format}",
                                      fmt=args.format)
            written.append(str(od.final(path)))
        if not args.no_plots:
            from dma_opt.plots import save_figure
            from dma_opt.studies.sim_plots import phase_portrait, time_plot

            fig = phase_portrait([(traj, what)], title=f"dma-opt simulate: {what}")
            written.append(str(od.final(save_figure(fig, od / "phase.png"))))
            written.append(str(od.final(save_figure(time_plot(traj, title=what),
                                                    od / "time.png"))))
    kinds: dict[str, int] = {}
    for e in traj.events:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    e_tot = traj.total_energy()
    emit(args, {
        "t_final_s": float(traj.t[-1]), "x_final_m": float(traj.x[-1]),
        "v_final_m_s": float(traj.v[-1]),
        "events": kinds,
        "energy_start_J": float(e_tot[0]), "energy_end_J": float(e_tot[-1]),
        "work_switch_J": float(traj.work_switch[-1]),
        "work_pullout_J": float(traj.work_pullout[-1]),
        "final_pattern": format_pattern([traj.effective_counts(c)[-1] for c in range(n)]),
        "files": written,
    }, title=f"dma-opt simulate: {what}, {tf:g} s from x0 = {x0:g} m")
    return 0


def _warn_beyond_ultimate(chains: tuple, load, pattern, x0: float) -> None:
    """Say on stderr when the start lies beyond the initial pattern's ultimate length."""
    import sys

    pats = pattern if isinstance(pattern, tuple) else (pattern,)
    lengths = load.chain_lengths(x0)
    for c, (ch, p) in enumerate(zip(chains, pats, strict=True)):
        ell = float(lengths[c])
        ult = float(ch.ultimate_length(p))
        if ell > ult:
            name = f"chain {'AB'[c]}" if len(chains) > 1 else "the chain"
            print(f"warning: {name} starts at {ell:.6g} m, beyond the ultimate length "
                  f"{ult:.6g} m of pattern {format_pattern(p)}: active motor units pull out at "
                  "t = 0 (see docs/actuator.md, 'Pull-out')", file=sys.stderr)
