"""The ``dma-opt`` command line.  The edge: only here (and in config.py, plots.py) is user input
parsed.  Every error from dma_opt becomes one line on stderr and a non-zero exit, never a traceback.

Each subcommand is a ``_add_<name>(subparsers)`` function that registers a parser whose
``func`` takes the parsed arguments and returns an exit code; :data:`_REGISTRARS` lists them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence

import numpy as np

from dma_opt.errors import DmaOptError


class CliError(DmaOptError, ValueError):
    """A command-line argument is malformed."""


def _json_default(o: object) -> object:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def print_json(obj: object) -> None:
    """Print one JSON object on stdout (non-finite floats as null-free strings are avoided)."""
    def clean(v: object) -> object:
        if isinstance(v, float) and not np.isfinite(v):
            return None if np.isnan(v) else ("inf" if v > 0 else "-inf")
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, np.ndarray):
            return clean(v.tolist())
        if isinstance(v, np.floating):
            return clean(float(v))
        if isinstance(v, np.integer):
            return int(v)
        return v

    print(json.dumps(clean(obj), default=_json_default))


# --- registry ---------------------------------------------------------------------------------
_REGISTRARS: list[Callable[[argparse._SubParsersAction], None]] = []


def subcommand(fn: Callable[[argparse._SubParsersAction], None]) -> Callable[[argparse._SubParsersAction], None]:
    """Register a ``_add_<name>(subparsers)`` function."""
    _REGISTRARS.append(fn)
    return fn


def _config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML configuration file (default: the built-in default actuator)")


def _load_config(args: argparse.Namespace):
    from dma_opt.config import load_config

    return load_config(args.config)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser."""
    parser = argparse.ArgumentParser(
        prog="dma-opt",
        description="Model, simulate, control and design discrete muscle-like actuators.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for reg in _REGISTRARS:
        reg(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dma-opt`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # output piped into head & co.: not an error
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - silence the flush at exit
        except OSError:
            pass
        return 0
    except (DmaOptError, ValueError, OSError, KeyError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"dma-opt {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"dma-opt {args.command}: error: {exc}", file=sys.stderr)
        return 3


# =============================================================================================
# subcommands (each helper adds its own block below; keep blocks independent)
# =============================================================================================


# --- model (issue 2) --------------------------------------------------------------------------
def _pattern_arg(text: str) -> np.ndarray:
    from dma_opt.model.patterns import parse_pattern

    return parse_pattern(text, "--pattern")


def _float_arg(text: str, name: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise CliError(f"{name} must be a number but is {text!r}") from None
    return v


@subcommand
def _add_config(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="show or check a configuration")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION")
    csub.required = True
    show = csub.add_parser("show", help="print the configuration as TOML")
    _config_arg(show)
    show.set_defaults(func=_cmd_config_show)


def _cmd_config_show(args: argparse.Namespace) -> int:
    cfg = _load_config(args)
    print(f"# dma_opt configuration from {cfg.source}")
    print(cfg.to_toml(), end="")
    return 0


@subcommand
def _add_force(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("force", help="force, unit lengths, classes, stiffness at a chain length")
    _config_arg(p)
    p.add_argument("--pattern", required=True, help="active motor units per unit, e.g. 4,0,1,3")
    p.add_argument("--length", required=True, help="chain length in m, e.g. 0.095")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_force)


def _cmd_force(args: argparse.Namespace) -> int:
    from dma_opt.model.unit import UnitClass

    cfg = _load_config(args)
    chain = cfg.chain()
    pattern = _pattern_arg(args.pattern)
    length = _float_arg(args.length, "--length")
    tab = chain.table(pattern)
    out = {
        "force": float(tab.force(length)[0]),
        "unit_lengths": tab.unit_lengths(length)[0].tolist(),
        "classes": [UnitClass(int(c)).name for c in tab.unit_classes(length)[0]],
        "stiffness": float(tab.stiffness(length)[0]),
        "critical_lengths": [float(v) for v in chain.critical_lengths(pattern)],
        "ultimate_length": float(tab.ultimate_length()[0]),
    }
    beyond = length > out["ultimate_length"]
    warning = (
        f"warning: {length:.6g} m is beyond this pattern's ultimate length "
        f"{out['ultimate_length']:.6g} m: active motor units would pull out (model.md section 3)"
    )
    if beyond:  # on stderr in both modes, so stdout stays the result alone
        print(warning, file=sys.stderr)
    if args.json:
        print_json(out)
        return 0
    print(f"pattern {pattern.tolist()} at chain length {length:.6g} m")
    print(f"  force            {out['force']:.6g} N")
    print(f"  stiffness        {out['stiffness']:.6g} N/m")
    print("  unit lengths     " + ", ".join(f"{v:.6g}" for v in out["unit_lengths"]) + " m")
    print("  classes          " + ", ".join(out["classes"]))
    crit = ", ".join(f"{v:.6g}" for v in out["critical_lengths"]) or "none"
    print(f"  critical lengths {crit} m")
    print(f"  ultimate length  {out['ultimate_length']:.6g} m")
    return 0


@subcommand
def _add_patterns(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("patterns", help="list patterns with levels, critical and ultimate lengths")
    _config_arg(p)
    p.add_argument("--level", type=int, default=None, help="only this activation level")
    p.add_argument("--csv", action="store_true", help="CSV instead of a table")
    p.set_defaults(func=_cmd_patterns)


def _cmd_patterns(args: argparse.Namespace) -> int:
    from dma_opt.model.pattern_sets import chain_patterns

    cfg = _load_config(args)
    chain = cfg.chain()
    pats = chain_patterns(chain)
    if args.level is not None:
        if args.level < 0:
            raise CliError(f"--level must be >= 0 but is {args.level}")
        pats = pats[pats.sum(axis=1) == args.level]
    if len(pats) == 0:
        raise CliError(f"no pattern has activation level {args.level} on this actuator")
    tab = chain.table(pats)
    crit = tab.critical_lengths()
    ult = tab.ultimate_length()
    slack = tab.slack_length
    P = chain.n_units
    if args.csv:
        head = ["pattern", "level", "slack_length"] + [f"critical_{i}" for i in range(P)]
        print(",".join(head + ["ultimate_length"]))
        for b, p in enumerate(pats):
            cells = [" ".join(map(str, p)), str(int(p.sum())), f"{slack[b]:.9g}"]
            cells += ["" if np.isnan(c) else f"{c:.9g}" for c in crit[b]]
            cells.append(f"{ult[b]:.9g}")
            print(",".join(cells))
        return 0
    print(f"{len(pats)} patterns" + (f" of level {args.level}" if args.level is not None else ""))
    print(f"{'pattern':<{3 * P + 2}} level  slack (mm)  critical lengths (mm){'':<{max(0, 9 * P - 21)}}  ultimate (mm)")
    for b, p in enumerate(pats):
        cs = " ".join(f"{c * 1e3:8.3f}" for c in crit[b] if not np.isnan(c))
        print(f"{'[' + ' '.join(map(str, p)) + ']':<{3 * P + 2}} {int(p.sum()):5d}  {slack[b] * 1e3:10.3f}  "
              f"{cs:<{9 * P}}  {ult[b] * 1e3:12.3f}")
    return 0


@subcommand
def _add_plot(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="draw figures")
    psub = p.add_subparsers(dest="plot_command", metavar="FIGURE")
    psub.required = True
    fl = psub.add_parser("force-length", help="force and stiffness against length")
    _config_arg(fl)
    fl.add_argument("--pattern", required=True, action="append",
                    help="pattern such as 4,0,1,3 (repeat for several)")
    fl.add_argument("--out", required=True, help="output image file (.png, .pdf, .svg)")
    fl.add_argument("--classes", action="store_true", help="add a unit-class strip per pattern")
    fl.set_defaults(func=_cmd_plot_force_length)


def _cmd_plot_force_length(args: argparse.Namespace) -> int:
    from dma_opt.plots import force_length_figure, save_figure

    cfg = _load_config(args)
    chain = cfg.chain()
    pats = [_pattern_arg(t) for t in args.pattern]
    lens = {len(p) for p in pats}
    if lens != {chain.n_units}:
        raise CliError(f"--pattern must have {chain.n_units} entries each but has {sorted(lens)}")
    for p in pats:
        chain.active_masks(p)  # validate before drawing
    fig = force_length_figure(chain, np.array(pats), classes=args.classes)
    out = save_figure(fig, args.out)
    print(f"wrote {out}")
    return 0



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


# --- simulate (issue 3) -----------------------------------------------------------------------
def _sim_patterns(text: str, n_chains: int, name: str) -> object:
    """``"4,0,1,3"`` (one chain) or ``"4,0,1,3+0,0,2,2"`` (chains A and B)."""
    from dma_opt.model.patterns import parse_pattern

    parts = text.split("+")
    if len(parts) != n_chains:
        example = "A+B, e.g. 3,3+1,1" if n_chains == 2 else "e.g. 3,3"
        raise CliError(f"{name} must give {n_chains} pattern(s) ({example}) but is {text!r}")
    pats = [parse_pattern(p, name) for p in parts]
    return pats[0] if n_chains == 1 else tuple(pats)


def _sim_switch(text: str, n_chains: int) -> object:
    """``velocity:EXT/RET``, ``position:X:LEFT/RIGHT``, ``time:T:FIRST/SECOND``."""
    from dma_opt.sim import PositionSwitch, TimeSwitch, VelocitySwitch

    kind, _, rest = text.partition(":")
    usage = ("--switch must be velocity:EXTENDING/RETRACTING, position:X:LEFT/RIGHT or "
             f"time:T:FIRST/SECOND (patterns such as 3,3/5,1) but is {text!r}")
    if kind == "velocity":
        pair = rest.split("/")
        if len(pair) != 2:
            raise CliError(usage)
        return VelocitySwitch(_sim_patterns(pair[0], n_chains, "--switch"),
                              _sim_patterns(pair[1], n_chains, "--switch"))
    if kind in ("position", "time"):
        at, _, pats = rest.partition(":")
        pair = pats.split("/")
        if len(pair) != 2:
            raise CliError(usage)
        value = _float_arg(at, f"--switch {kind}")
        a = _sim_patterns(pair[0], n_chains, "--switch")
        b = _sim_patterns(pair[1], n_chains, "--switch")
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
                   help="pattern held from t = 0 (or initial pattern with --switch), e.g. 3,3; "
                   "antagonistic: A+B, e.g. 3,3+1,1")
    p.add_argument("--x0", required=True, help="initial position in m (chain A length)")
    p.add_argument("--v0", default="0", help="initial velocity in m/s (default 0)")
    p.add_argument("--t-final", required=True, help="final time in s")
    p.add_argument("--switch", default=None,
                   help="switching law: velocity:EXT/RET, position:X:LEFT/RIGHT, time:T:A/B")
    p.add_argument("--disturbance", default=None,
                   help="constant disturbance in N (default: config)")
    p.add_argument("--ideal", action="store_true",
                   help="instant solenoids (no switch-on/off delay)")
    p.add_argument("--control-period", default=None,
                   help="override the config's control period (s)")
    p.add_argument("--sample-dt", default="0.001", help="output grid in s (default 0.001)")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-plots", action="store_true", help="write the tables only")
    p.set_defaults(func=_cmd_simulate)


def _plant_from_args(args: argparse.Namespace) -> tuple:
    """``(cfg, chains, load, disturbance)`` from ``--config`` and ``--disturbance``.

    The disturbance is ``--disturbance`` when given, else the config's ``[plant] disturbance``.
    """
    cfg = _load_config(args)
    d = cfg.plant.disturbance if args.disturbance is None else _float_arg(
        args.disturbance, "--disturbance")
    return cfg, cfg.chains(), cfg.load(), d


def _cmd_simulate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from dma_opt.errors import require
    from dma_opt.io import write_frame_atomic
    from dma_opt.sim import run_closed_loop, simulate

    cfg, chains, load, d = _plant_from_args(args)
    n = len(chains)
    x0 = _float_arg(args.x0, "--x0")
    v0 = _float_arg(args.v0, "--v0")
    tf = _float_arg(args.t_final, "--t-final")
    dt = _float_arg(args.sample_dt, "--sample-dt")
    cp = cfg.plant.control_period if args.control_period is None else _float_arg(
        args.control_period, "--control-period")
    pattern = None if args.pattern is None else _sim_patterns(args.pattern, n, "--pattern")
    if args.switch is None and pattern is None:
        raise CliError("give --pattern (held from t = 0) or --switch (a switching law)")
    if args.switch is None:
        traj = simulate(chains, load, pattern, x0, v0, tf, disturbance=d, sample_dt=dt)
        what = f"pattern {args.pattern}"
    else:
        law = _sim_switch(args.switch, n)
        delays = ((0.0, 0.0) if args.ideal
                  else (cfg.plant.switch_on_time, cfg.plant.switch_off_time))
        traj = run_closed_loop(chains, load, law, x0, v0, tf, control_period=cp, disturbance=d,
                               switch_on_time=delays[0], switch_off_time=delays[1],
                               initial_pattern=pattern, sample_dt=dt)
        what = f"switch {args.switch}"
    od = Path(args.out)
    od.mkdir(parents=True, exist_ok=True)
    frames = {"trajectory": traj.to_frame(), "events": traj.events_frame()}
    if traj.steps:
        frames["steps"] = traj.steps_frame()
    written = []
    if args.format == "parquet":
        require("pyarrow", "parquet", "writing Parquet files")
    for name, df in frames.items():
        path = write_frame_atomic(df, od / f"{name}.{args.format}", fmt=args.format)
        written.append(str(path))
    if not args.no_plots:
        from dma_opt.plots import save_figure
        from dma_opt.studies.sim_plots import phase_portrait, time_plot

        fig = phase_portrait([(traj, what)], title=f"dma-opt simulate: {what}")
        written.append(str(save_figure(fig, od / "phase.png")))
        written.append(str(save_figure(time_plot(traj, title=what), od / "time.png")))
    kinds: dict[str, int] = {}
    for e in traj.events:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    e_tot = traj.total_energy()
    print_json({
        "t_final": float(traj.t[-1]), "x_final": float(traj.x[-1]), "v_final": float(traj.v[-1]),
        "events": kinds,
        "energy_start_J": float(e_tot[0]), "energy_end_J": float(e_tot[-1]),
        "work_switch_J": float(traj.work_switch[-1]),
        "work_pullout_J": float(traj.work_pullout[-1]),
        "final_pattern": [traj.effective_counts(c)[-1].tolist() for c in range(n)],
        "files": written,
    })
    return 0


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
            print(f"  step {t}: {' / '.join(str(list(q)) for q in p)}  ->  x = {x_t:.6f} m, "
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
