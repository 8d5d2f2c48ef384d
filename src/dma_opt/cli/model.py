"""CLI model commands: config, force, patterns, plot."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from dma_opt.cli import (
    CliError,
    _config_arg,
    _json_arg,
    _length_arg,
    _load_config,
    _pattern_arg,
    check_patterns,
    emit,
    print_json,
    subcommand,
)
from dma_opt.io import format_pattern


# --- model -----------------------------------------------------------------------------------
@subcommand
def _add_config(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="show or check a configuration")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION")
    csub.required = True
    show = csub.add_parser("show", help="print the configuration as TOML")
    _config_arg(show)
    show.set_defaults(func=_cmd_config_show)
    check = csub.add_parser("check", help="validate a configuration file and say what it builds")
    _config_arg(check)
    _json_arg(check)
    check.set_defaults(func=_cmd_config_check)


def _cmd_config_show(args: argparse.Namespace) -> int:
    cfg = _load_config(args)
    print(f"# dma_opt configuration from {cfg.source}")
    print(cfg.to_toml(), end="")
    return 0


def _cmd_config_check(args: argparse.Namespace) -> int:
    cfg = _load_config(args)
    chains = cfg.chains()
    emit(args, {
        "source": str(cfg.source), "valid": True, "load": cfg.plant.load,
        "chains": len(chains), "units_per_chain": [c.n_units for c in chains],
        "motor_units_per_unit": [int(c.max_motor_units) for c in chains],
        "healthy_motor_units": [format_pattern(c.n_healthy) for c in chains],
        "mpc_horizon": cfg.mpc.horizon, "mpc_reference_m": cfg.mpc.reference,
        "solver": cfg.mpc_solver,
    }, title=f"configuration {cfg.source}: valid")
    return 0


@subcommand
def _add_force(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("force", help="force, unit lengths, classes, stiffness at a chain length")
    _config_arg(p)
    p.add_argument("--pattern", required=True, help="active motor units per unit, e.g. 4,0,1,3")
    p.add_argument("--length", required=True, metavar="M", help="chain length in m, e.g. 0.095")
    _json_arg(p)
    p.set_defaults(func=_cmd_force)


def _cmd_force(args: argparse.Namespace) -> int:
    from dma_opt.model.unit import UnitClass

    cfg = _load_config(args)
    chain = cfg.chain()
    from dma_opt.model.ranges import check_length

    pattern = _pattern_arg(args.pattern)
    check_patterns([chain], pattern, "--pattern", args.pattern)
    length = check_length(chain, _length_arg(args.length, "--length", cfg), "--length")
    tab = chain.table(pattern)
    out = {
        "force_N": float(tab.force(length)[0]),
        "unit_lengths_m": tab.unit_lengths(length)[0].tolist(),
        "classes": [UnitClass(int(c)).name for c in tab.unit_classes(length)[0]],
        "stiffness_N_m": float(tab.stiffness(length)[0]),
        "critical_lengths_m": [float(v) for v in chain.critical_lengths(pattern)],
        "ultimate_length_m": float(tab.ultimate_length()[0]),
    }
    beyond = length > out["ultimate_length_m"]
    warning = (
        f"warning: {length:.6g} m is beyond this pattern's ultimate length "
        f"{out['ultimate_length_m']:.6g} m: active motor units would pull out (docs/actuator.md)"
    )
    if beyond:  # on stderr in both modes, so stdout stays the result alone
        print(warning, file=sys.stderr)
    if args.json:
        print_json(out)
        return 0
    print(f"pattern {format_pattern(pattern)} at chain length {length:.6g} m")
    print(f"  force            {out['force_N']:.6g} N")
    print(f"  stiffness        {out['stiffness_N_m']:.6g} N/m")
    print("  unit lengths     " + ", ".join(f"{v:.6g}" for v in out["unit_lengths_m"]) + " m")
    print("  classes          " + ", ".join(out["classes"]))
    crit = ", ".join(f"{v:.6g}" for v in out["critical_lengths_m"]) or "none"
    print(f"  critical lengths {crit} m")
    print(f"  ultimate length  {out['ultimate_length_m']:.6g} m")
    return 0


@subcommand
def _add_patterns(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("patterns", help="list patterns with levels, critical and ultimate lengths")
    _config_arg(p)
    p.add_argument("--level", type=int, default=None, help="only this activation level")
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument("--csv", action="store_true", help="CSV instead of a table")
    _json_arg(fmt)
    p.set_defaults(func=_cmd_patterns)


def _cmd_patterns(args: argparse.Namespace) -> int:
    from dma_opt.model.pattern_sets import chain_patterns

    cfg = _load_config(args)
    chain = cfg.chain()
    pats = chain_patterns(chain)
    if args.level is not None:
        top = int(pats.sum(axis=1).max()) if len(pats) else 0
        if not 0 <= args.level <= top:
            raise CliError(f"--level must be an activation level from 0 to {top} (the motor "
                           f"units this chain can activate) but is {args.level}")
        pats = pats[pats.sum(axis=1) == args.level]
    if len(pats) == 0:
        raise CliError(f"no pattern has activation level {args.level} on this actuator")
    tab = chain.table(pats)
    crit = tab.critical_lengths()
    ult = tab.ultimate_length()
    slack = tab.slack_length
    P = chain.n_units
    if args.json:
        print_json({"patterns": [
            {"pattern": format_pattern(p), "level": int(p.sum()), "slack_length_m": slack[b],
             "critical_lengths_m": [float(c) for c in crit[b] if not np.isnan(c)],
             "ultimate_length_m": ult[b]} for b, p in enumerate(pats)]})
        return 0
    if args.csv:
        import pandas as pd

        df = pd.DataFrame({"pattern": [format_pattern(p) for p in pats],
                           "level": pats.sum(axis=1), "slack_length_m": slack})
        for i in range(P):
            df[f"critical_{i}_m"] = crit[:, i]
        df["ultimate_length_m"] = ult
        print(df.to_csv(index=False, float_format="%.9g"), end="")
        return 0
    print(f"{len(pats)} patterns" + (f" of level {args.level}" if args.level is not None else ""))
    print(f"{'pattern':<{3 * P + 2}} level  slack (mm)  critical lengths (mm){'':<{max(0, 9 * P - 21)}}  ultimate (mm)")
    for b, p in enumerate(pats):
        cs = " ".join(f"{c * 1e3:8.3f}" for c in crit[b] if not np.isnan(c))
        print(f"{format_pattern(p):<{3 * P + 2}} {int(p.sum()):5d}  {slack[b] * 1e3:10.3f}  "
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
    from pathlib import Path

    from dma_opt.plots import force_length_figure, save_figure

    cfg = _load_config(args)
    chain = cfg.chain()
    pats = [_pattern_arg(t) for t in args.pattern]
    for t, p in zip(args.pattern, pats, strict=True):
        check_patterns([chain], p, "--pattern", t)  # validate before drawing
    if Path(args.out).suffix.lower() not in (".png", ".pdf", ".svg"):
        raise CliError(f"--out must end in .png, .pdf or .svg but is {args.out!r}")
    if Path(args.out).is_dir():
        raise CliError(f"--out {args.out!r} is a folder; give an image file name")
    fig = force_length_figure(chain, np.array(pats), classes=args.classes)
    out = save_figure(fig, args.out)
    print(f"wrote {out}")
    return 0
