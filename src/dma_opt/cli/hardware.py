"""CLI hardware: schedule export/validate/convert/show, execute, run (closed loop on a device),
emulator.  Controllers are built here and handed to :mod:`dma_opt.hardware`."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from dma_opt.cli import (
    CliError,
    _config_arg,
    _float_arg,
    _json_arg,
    _length_arg,
    _load_config,
    _state_args,
    _t_final_arg,
    deprecated_alias,
    flag_names,
    print_json,
    subcommand,
)

_ASSIGNMENT_FLAGS = {"duty_limit": "--duty-limit", "duty_window": "--duty-window",
                     "force_tolerance": "--force-tolerance"}

_BACKENDS = "serial:PORT, nidaq:WIRING.toml, emulator or dry-run"

# the library's names for the settings of `execute` and `run` that are only checked once the
# device is open (the watchdog, hardware timing, the scheduler's permission): the flags a user
# typed, for flag_names
_EXECUTE_FLAGS = {"deadline": "--ack-deadline", "buffered output": "--buffered",
                  "realtime priority": "--realtime-priority"}
_RUN_FLAGS = {"deadline": "--compute-deadline", "command_latency": "--command-latency",
              "late_tolerance": "--late-tolerance", "overrun": "--overrun",
              "realtime priority": "--realtime-priority"}


# --- helpers --------------------------------------------------------------------------------------
def _assignment(args: argparse.Namespace, cfg: Any):
    from dma_opt.hardware import AssignmentSettings

    ft = args.force_tolerance
    if ft is not None and not (math.isfinite(ft) and ft >= 0):
        raise CliError(f"--force-tolerance must be a finite force >= 0 in N but is {ft:g}")
    with flag_names(_ASSIGNMENT_FLAGS):
        return AssignmentSettings(duty_limit=args.duty_limit, duty_window=args.duty_window,
                                  force_tolerance=args.force_tolerance,
                                  switch_on_time=cfg.plant.switch_on_time,
                                  switch_off_time=cfg.plant.switch_off_time)


def _assignment_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duty-limit", type=float, default=1.0, metavar="FRACTION",
                   help="largest on-fraction of any motor unit over the duty window (default 1)")
    p.add_argument("--duty-window", type=int, default=100, metavar="STEPS",
                   help="duty window in steps")
    p.add_argument("--force-tolerance", type=float, default=None, metavar="N",
                   help="per-lobe units: largest force deviation (N) from the planned pattern "
                        "(default: no limit)")


def _x0(args: argparse.Namespace, cfg: Any) -> float:
    if getattr(args, "x0", None) is not None:
        from dma_opt.model.ranges import check_position

        return check_position(cfg.chains(), cfg.load(), _length_arg(args.x0, "--x0", cfg),
                              "--x0")
    s = cfg.mpc
    return min(s.x_max, s.reference + 0.005)


def _v0(args: argparse.Namespace, cfg: Any) -> float:
    from dma_opt.model.ranges import check_velocity

    return check_velocity(cfg.chains(), cfg.load(), _float_arg(getattr(args, "v0", "0"), "--v0"),
                          "--v0")


def _check_link_args(args: argparse.Namespace, cfg: Any) -> None:
    """The link and timing flags of ``execute`` and ``run``, checked before any device opens."""
    if not (math.isfinite(args.ack_timeout) and args.ack_timeout > 0):
        raise CliError(f"--ack-timeout must be a finite time > 0 (s) but is {args.ack_timeout:g}")
    if args.retries < 0:
        raise CliError(f"--retries must be an integer >= 0 but is {args.retries}")
    for name in ("ack_deadline", "compute_deadline"):
        v = getattr(args, name, None)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise CliError(f"--{name.replace('_', '-')} must be a finite time > 0 (s) but is {v:g}")
    lt = getattr(args, "late_tolerance", None)
    cp = cfg.plant.control_period
    if lt is not None and not (math.isfinite(lt) and 0 <= lt < cp):
        raise CliError(f"--late-tolerance must be in [0, {cp:g}) s (below the control period) "
                       f"but is {lt:g}")


def _check_common(args: argparse.Namespace) -> None:
    """``--solver``, ``--realtime-priority`` and ``--mute-after``, where a command has them,
    before any work."""
    solver = getattr(args, "solver", None)
    if solver is not None:
        from dma_opt.control.mpc import solver_names

        if solver not in solver_names():
            raise CliError(f"--solver must be one of {', '.join(solver_names())} but is "
                           f"{solver!r}")
    prio = getattr(args, "realtime_priority", None)
    if prio is not None and not 1 <= prio <= 99:
        raise CliError(f"--realtime-priority must be an integer in [1, 99] but is {prio}")
    mute = getattr(args, "mute_after", None)
    if mute is not None and mute < 0:
        raise CliError(f"--mute-after must be a number of frames >= 0 but is {mute}")
    log = getattr(args, "log", None)
    if log:
        lp = Path(log)
        if lp.is_dir():
            raise CliError(f"--log {log!r} is a folder; give a file name (the log is a CSV file, "
                           "appended to when it exists)")
        if lp.exists() and not os.access(lp, os.W_OK):
            raise CliError(f"--log {log!r} cannot be written (permission denied)")
        par = lp.absolute().parent
        while not par.exists():
            par = par.parent
        if not par.is_dir() or not os.access(par, os.W_OK | os.X_OK):
            raise CliError(f"--log {log!r}: nothing can be written in {str(par)!r}")


def _log_error(log: str | None, exc: OSError) -> None:
    """Raise a :class:`CliError` naming ``--log`` when ``exc`` is the log file's (the checks
    before the run cannot foresee every path, e.g. one under /proc).  The executor opens the log
    right after the device and closes the device when the log fails, before any step."""
    if not log or exc.filename is None:
        return
    where = Path(os.path.abspath(os.fsdecode(exc.filename)))
    path = Path(os.path.abspath(log))
    if where == path or where in path.parents:  # the file, or a folder made for it
        at = "" if where == path else f" (at {str(where)!r})"
        raise CliError(f"--log {log!r} cannot be written: {exc.strerror or exc}{at}; no step "
                       "ran (the device was closed before any pattern was sent)") from None


def _n_steps(args: argparse.Namespace, cfg: Any) -> int:
    tf = _float_arg(args.t_final, "--t-final")
    if not tf > 0:
        raise CliError(f"--t-final must be > 0 (seconds) but is {args.t_final}")
    return max(1, round(tf / cfg.plant.control_period))


def _controller(name: str, cfg: Any, solver: str | None = None,
                time_limit: float | None = None, latency: float = 0.0):
    """Build the controller (the CLI builds optimizers; dma_opt.hardware never does); with
    ``time_limit``, the MPC's solves stop there at the latest; ``latency``: the MPC is told
    that its pattern reaches the plant that long after the measurement."""
    chains, load, pl = cfg.chains(), cfg.load(), cfg.plant
    if name == "mpc":
        from dma_opt.control.mpc.controller import HybridMPCOptions, make_mpc

        ms = cfg.mpc
        if time_limit is not None and (ms.time_limit is None or ms.time_limit > time_limit):
            ms = dataclasses.replace(ms, time_limit=time_limit)
        opts = HybridMPCOptions(solver=solver or cfg.mpc_solver, control_period=pl.control_period,
                                latency=latency)
        ctl = make_mpc(chains, load, ms, opts, switch_on_time=pl.switch_on_time,
                       switch_off_time=pl.switch_off_time)
        settings = {"solver": solver or cfg.mpc_solver, **dataclasses.asdict(ms)}
        return ctl, settings
    if name == "baseline":
        from dma_opt.control.baseline import BaselineController, BaselineSettings

        bs = BaselineSettings(reference=cfg.mpc.reference, control_period=pl.control_period)
        return BaselineController(chains, load, bs), {
            k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(bs).items()}
    raise CliError(f"--controller must be 'mpc' or 'baseline' but is {name!r}")


def jsonable(obj: Any) -> Any:
    """:func:`dma_opt.hardware.build.jsonable`, imported when used (keeps ``dma-opt`` start-up
    fast: the hardware package is imported only by the hardware commands).

    Parameters
    ----------
    obj : Any
        Settings or notes.
    """
    from dma_opt.hardware.build import jsonable as _j

    return _j(obj)


def _counts_cell(text: str, where: str) -> list[int]:
    parts = [p for p in text.replace(",", " ").split() if p]
    try:
        return [int(p) for p in parts]
    except ValueError:
        raise CliError(f"{where}: counts must be integers separated by ',' or ' ' but are "
                       f"{text!r}") from None


def _read_table(path: str, cfg: Any) -> tuple[np.ndarray | None, np.ndarray]:
    """A hand-written table: CSV with columns ``A`` (and ``B``), optional ``t``; ``#`` comments."""
    import csv

    from dma_opt.io import check_input_file

    p = check_input_file(path, "--table file", CliError)
    numbered = [(n, ln) for n, ln in enumerate(p.read_text(encoding="utf-8").splitlines(), start=1)
                if ln.strip() and not ln.lstrip().startswith("#")]
    reader = csv.DictReader([ln for _, ln in numbered])
    rows, row_no = [], []  # row_no: the file's line number of each row, for messages
    for r in reader:
        ln = numbered[reader.line_num - 1][0]
        header = reader.fieldnames or []
        if None in r or None in r.values():
            got = len(header) + len(r.get(None) or []) - sum(v is None for k, v in r.items() if k is not None)
            raise CliError(
                f"{path}: row {ln} has {got} field(s) but the header ({','.join(header)}) has "
                f"{len(header)}: a row gives one field per column, the counts of a chain in one field "
                f"separated by spaces (3 3 1 0) or quoted (\"3,3,1,0\")")
        rows.append(r)
        row_no.append(ln)
    if not rows:
        raise CliError(f"{path}: no rows")
    C = len(cfg.chains())
    need = ["A", "B"][:C]
    cols = set(rows[0])
    for c in need:
        if c not in cols:
            raise CliError(f"{path}: needs column {c!r} (counts per unit, e.g. \"4 0 1 3\")")
    unknown = cols - {"t", *need}
    if unknown:
        raise CliError(f"{path}: unknown column(s) {', '.join(sorted(unknown))}; known: t, "
                       + ", ".join(need))
    units = [ch.n_units for ch in cfg.chains()]
    cells = []
    for ln, r in zip(row_no, rows, strict=True):
        row = []
        for c, n in zip(need, units, strict=True):
            got = _counts_cell(r[c], f"{path}: row {ln} column {c}")
            if len(got) != n:
                raise CliError(f"{path}: row {ln} column {c} gives {len(got)} count(s) {got} "
                               f"but chain {c} has {n} units (one count per unit)")
            row.append(got)
        cells.append(row)
    counts = np.array(cells, dtype=np.int64)
    times = None
    if "t" in cols:
        times = np.array([_float_arg(r["t"], f"{path}: row {ln} column t")
                          for ln, r in zip(row_no, rows, strict=True)])
    return times, counts


def _write_schedule(sched: Any, out: str, fmt: str | None) -> Path:
    from dma_opt.hardware.formats import save_schedule

    _fmt_name = {"h": "header", "c": "header"}.get(fmt or "", fmt)
    return save_schedule(sched, out, _fmt_name)


# --- schedule ------------------------------------------------------------------------------------
@subcommand
def _add_schedule(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("schedule", help="pattern schedules: export, validate, convert, show")
    ssub = p.add_subparsers(dest="schedule_command", metavar="ACTION")
    ssub.required = True
    ex = ssub.add_parser("export", help="make a schedule from a closed-loop run, an MPC plan or a "
                         "hand-written table, and write it (.json .csv .parquet .h)")
    _config_arg(ex)
    ex.add_argument("--source", choices=["closed-loop", "plan", "table"], default="closed-loop",
                    help="closed-loop run on the simulator (default), one open-loop MPC plan, "
                         "or --table")
    ex.add_argument("--controller", choices=["mpc", "baseline"], default="mpc",
                    help="controller of the closed-loop run (default mpc)")
    _t_final_arg(ex, what="simulated time of the closed-loop run in s")
    _state_args(ex, "initial position in m (default: the reference + 5 mm)")
    ex.add_argument("--table", default=None, metavar="CSV",
                    help="CSV, one row per step: column A (and B) of counts per unit, space-"
                         "separated or quoted (3 3 1 0 or \"3,3,1,0\"), optionally a column t")
    ex.add_argument("--solver", default=None, help="MPC solver (default [mpc] solver)")
    ex.add_argument("--format", choices=["json", "csv", "parquet", "header"], default=None,
                    help="file format (default from the extension of --out)")
    ex.add_argument("--out", required=True, help="output file")
    _json_arg(ex)
    _assignment_args(ex)
    ex.set_defaults(func=_cmd_schedule_export)
    va = ssub.add_parser("validate", help="check a schedule file against the actuator and rules")
    _config_arg(va)
    va.add_argument("schedule", help="schedule file")
    va.add_argument("--json", action="store_true", help="print one JSON object")
    va.set_defaults(func=_cmd_schedule_validate)
    cv = ssub.add_parser("convert", help="convert a schedule between formats (exactly)")
    cv.add_argument("input", help="schedule file")
    cv.add_argument("output", help="output file (.json .csv .parquet .h)")
    _json_arg(cv)
    cv.set_defaults(func=_cmd_schedule_convert)
    sh = ssub.add_parser("show", help="summary of a schedule file and its first steps")
    sh.add_argument("schedule", help="schedule file")
    sh.add_argument("--rows", type=int, default=10, help="steps to list")
    sh.add_argument("--json", action="store_true", help="print one JSON object")
    sh.set_defaults(func=_cmd_schedule_show)


def _cmd_schedule_export(args: argparse.Namespace) -> int:
    from dma_opt.hardware import schedule_from_counts, schedule_from_plan, schedule_from_trajectory

    _check_common(args)
    cfg = _load_config(args)
    chains, load, pl = cfg.chains(), cfg.load(), cfg.plant
    asg = _assignment(args, cfg)
    notes = {"command": "dma-opt " + " ".join(sys.argv[1:]) if sys.argv else "", "config":
             cfg.source}
    if args.source == "table":
        if not args.table:
            raise CliError("--source table needs --table FILE")
        times, counts = _read_table(args.table, cfg)
        sched = schedule_from_counts(chains, load, counts, pl.control_period, times=times,
                                     switch_on_time=pl.switch_on_time,
                                     switch_off_time=pl.switch_off_time, controller="hand",
                                     source="table", assignment=asg,
                                     notes={**notes, "table": args.table})
    elif args.source == "plan":
        from dma_opt.control.mpc import make_solver
        from dma_opt.control.mpc.problem import MPCProblem
        from dma_opt.model.prediction import PredictionModel

        model = PredictionModel(chains, load, pl.control_period)
        prev = tuple(np.zeros(c.n_units, dtype=np.int64) for c in chains)
        solver = make_solver(args.solver or cfg.mpc_solver, model, cfg.mpc)
        res = solver.solve(MPCProblem(model, cfg.mpc, _x0(args, cfg), _v0(args, cfg), prev,
                                      disturbance=pl.disturbance))
        sched = schedule_from_plan(chains, load, res, pl.control_period,
                                   switch_on_time=pl.switch_on_time,
                                   switch_off_time=pl.switch_off_time,
                                   controller_settings=jsonable(dataclasses.asdict(cfg.mpc)),
                                   assignment=asg, notes=notes)
    else:
        from dma_opt.sim.closed_loop import run_closed_loop

        steps = _n_steps(args, cfg)
        ctl, settings = _controller(args.controller, cfg, args.solver)
        x0 = _x0(args, cfg)
        tf = (steps - 0.5) * pl.control_period
        traj = run_closed_loop(chains if len(chains) > 1 else chains[0], load, ctl, x0, _v0(args, cfg),
                               tf,
                               control_period=pl.control_period, disturbance=pl.disturbance,
                               switch_on_time=pl.switch_on_time,
                               switch_off_time=pl.switch_off_time)
        sched = schedule_from_trajectory(traj, pl.control_period,
                                         switch_on_time=pl.switch_on_time,
                                         switch_off_time=pl.switch_off_time,
                                         controller=args.controller,
                                         controller_settings=jsonable(settings), assignment=asg,
                                         notes={**notes, "x0": x0})
    from dma_opt.hardware import validate_schedule

    path = _write_schedule(sched, args.out, args.format)
    rep = validate_schedule(sched)
    if args.json:
        print_json({"file": str(path), "steps": sched.n_steps, "checksum": sched.checksum(),
                    "valid": rep.ok, "issues": [str(i) for i in rep.issues[:5]]})
    else:
        print(f"wrote {path}: {sched.n_steps} steps, checksum {sched.checksum()}, "
              f"{'valid' if rep.ok else f'breaks {len(rep.issues)} rule(s)'}")
    if not rep.ok:  # written for inspection, but no device will run it: say so in the exit code
        print(f"dma-opt schedule export: the schedule breaks {len(rep.issues)} rule(s), so "
              f"`execute` will refuse it (`dma-opt schedule validate {path}` lists them); first: "
              f"{rep.issues[0]}", file=sys.stderr)
        return 1
    return 0


def _cmd_schedule_validate(args: argparse.Namespace) -> int:
    from dma_opt.hardware import load_schedule, validate_schedule

    cfg = _load_config(args)
    sched = load_schedule(args.schedule)
    rep = validate_schedule(sched, cfg.chains(), cfg.load(),
                            switch_on_time=cfg.plant.switch_on_time,
                            switch_off_time=cfg.plant.switch_off_time)
    if args.json:
        print_json({"file": args.schedule, "ok": rep.ok, "checked": list(rep.checked),
                    "issues": [{"step": i.step, "rule": i.rule, "message": i.message}
                               for i in rep.issues]})
    elif rep.ok:
        print(f"ok: {args.schedule}: {sched.n_steps} steps, checksum {sched.checksum()}; rules "
              f"checked: {', '.join(rep.checked)}")
    else:
        for i in rep.issues:
            print(f"{args.schedule}: {i}")
    return 0 if rep.ok else 1


def _cmd_schedule_convert(args: argparse.Namespace) -> int:
    from dma_opt.hardware import load_schedule, save_schedule

    sched = load_schedule(args.input)
    path = save_schedule(sched, args.output)
    if args.json:
        print_json({"file": str(path), "input": args.input, "steps": sched.n_steps,
                    "checksum": sched.checksum()})
        return 0
    print(f"wrote {path} ({sched.n_steps} steps, checksum {sched.checksum()})")
    return 0


def _cmd_schedule_show(args: argparse.Namespace) -> int:
    from dma_opt.hardware import load_schedule

    if args.rows < 0:
        raise CliError(f"--rows must be a number of steps >= 0 but is {args.rows}")
    s = load_schedule(args.schedule)
    C, P, N = s.shape
    summary = {"file": args.schedule, "checksum": s.checksum(), "steps": s.n_steps,
               "control_period_s": s.control_period, "duration_s": float(
                   s.times[-1] - s.times[0] + s.control_period),
               "shape": [C, P, N], "controller": s.controller, "source": s.source,
               "tool_version": s.tool_version, "actuator_hash": s.actuator_hash,
               "predicted": s.has_predicted, "toggles": int(s.toggles().sum()),
               "controller_settings": s.controller_settings, "notes": s.notes}
    if args.json:
        print_json(summary)
        return 0
    for k in ("file", "checksum", "steps", "control_period_s", "duration_s", "shape",
              "controller", "source", "tool_version", "actuator_hash", "predicted", "toggles"):
        print(f"{k:>18}: {summary[k]}")
    print("  step       t (s)  " + "  ".join(f"chain {'AB'[c]} (counts)" for c in range(C))
          + ("   x (m)" if s.has_predicted else ""))
    for k in range(min(args.rows, s.n_steps)):
        cells = "  ".join(f"{','.join(str(int(n)) for n in s.masks[k, c].sum(-1)):>16}"
                          for c in range(C))
        x = f"  {s.predicted_x[k]:.6f}" if s.has_predicted else ""
        print(f"  {k:4d}  {s.times[k]:10.4f}  {cells}{x}")
    if s.n_steps > args.rows:
        print(f"  ... {s.n_steps - args.rows} more")
    return 0


# --- backends -----------------------------------------------------------------------------------
def _backend(spec: str, cfg: Any, args: argparse.Namespace, x0: float | None = None):
    from dma_opt.hardware.backends import DryRunBackend, EmulatorBackend, SerialBackend

    chains = cfg.chains()
    kind, _, rest = spec.partition(":")
    ack = args.ack_timeout
    if kind == "serial":
        if not rest:
            raise CliError(f"--backend serial needs a port, e.g. serial:/dev/ttyACM0; backends: "
                           f"{_BACKENDS}")
        return SerialBackend(rest, chains, ack_timeout=ack, retries=args.retries)
    if kind == "nidaq":
        from dma_opt.hardware.nidaq import NidaqBackend, parse_wiring

        p = Path(rest)
        if not rest or not p.is_file():
            raise CliError(f"--backend nidaq needs a wiring file, e.g. nidaq:wiring.toml "
                           f"({rest!r} does not exist)")
        return NidaqBackend(parse_wiring(p.read_text(encoding="utf-8"), chains, str(p)), chains)
    if kind == "emulator" and not rest:
        from dma_opt.hardware.emulator import DeviceEmulator

        pl = cfg.plant
        emu = DeviceEmulator(chains if len(chains) > 1 else chains[0], cfg.load(),
                             _x0(args, cfg) if x0 is None else x0, _v0(args, cfg),
                             disturbance=pl.disturbance,
                             switch_on_time=pl.switch_on_time,
                             switch_off_time=pl.switch_off_time)
        return EmulatorBackend(emu, chains, ack_timeout=ack, retries=args.retries)
    if kind == "dry-run" and not rest:
        return DryRunBackend(chains)
    raise CliError(f"--backend must be one of {_BACKENDS} but is {spec!r}")


def _backend_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", required=True, help=f"where to play it: {_BACKENDS}")
    p.add_argument("--ack-timeout", type=float, default=0.02, metavar="S",
                   help="seconds to wait for each acknowledgement (serial; default 0.02)")
    p.add_argument("--retries", type=int, default=2, metavar="N",
                   help="retransmissions before the link is lost (serial; default 2)")
    p.add_argument("--log", default=None, help="per-step CSV log (appended, flushed every step)")
    _realtime_arg(p, "the timed loop")


def _realtime_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                   help=f"run {what} under the SCHED_FIFO real-time policy at priority N "
                        "(1-99; Linux, needs root or CAP_SYS_NICE): on time even when other "
                        "programs keep the CPUs busy")


def _interrupted(name: str, exc: BaseException) -> int:
    """One line and the exit status of a stop: 130 for Ctrl-C (SIGINT), 143 for SIGTERM."""
    import signal

    from dma_opt.interrupt import signal_name

    signum = int(getattr(exc, "signum", signal.SIGINT))
    print(f"dma-opt {name}: interrupted by {signal_name(signum)}; every solenoid was switched "
          "off", file=sys.stderr)
    return 128 + signum


@subcommand
def _add_execute(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("execute", help="play a schedule open loop on a device (fail safe)")
    _config_arg(p)
    _backend_args(p)
    p.add_argument("schedule", help="schedule file (.json .csv .parquet .h)")
    _state_args(p, "emulator: initial position in m (default: the schedule's first predicted "
                "position, else the reference + 5 mm)")
    _json_arg(p)
    p.add_argument("--ack-deadline", type=float, default=None, metavar="S",
                   help="a step acknowledged later than this many seconds after its planned "
                        "time is a missed deadline (default one control period)")
    deprecated_alias(p, "--deadline", "--ack-deadline", "ack_deadline", float)
    p.add_argument("--reset", action="store_true",
                   help="serial: clear a latched emergency stop on the device first")
    p.add_argument("--buffered", action="store_true",
                   help="nidaq: hardware-timed buffered output instead of on-demand writes")
    p.set_defaults(func=_cmd_execute)


def _cmd_execute(args: argparse.Namespace) -> int:
    from dma_opt.hardware import load_schedule
    from dma_opt.hardware.executor import execute_schedule

    _check_common(args)
    cfg = _load_config(args)
    _check_link_args(args, cfg)
    sched = load_schedule(args.schedule)
    x0 = float(sched.predicted_x[0]) if sched.has_predicted and args.x0 is None else None
    be = _backend(args.backend, cfg, args, x0)
    if args.reset:
        from dma_opt.hardware.backends import SerialBackend

        if not isinstance(be, SerialBackend):
            raise CliError("--reset applies to serial backends")
        be.reset_device()
    try:
        with flag_names(_EXECUTE_FLAGS):
            rep = execute_schedule(sched, be, chains=cfg.chains(), load=cfg.load(),
                                   log=args.log, deadline=args.ack_deadline,
                                   buffered=args.buffered,
                                   switch_on_time=cfg.plant.switch_on_time,
                                   switch_off_time=cfg.plant.switch_off_time,
                                   realtime_priority=args.realtime_priority)
    except KeyboardInterrupt as exc:
        return _interrupted("execute", exc)
    except OSError as exc:
        _log_error(args.log, exc)
        raise
    if args.json:
        print_json({"backend": rep.backend, "schedule": sched.checksum(),
                    "motor_unit_failures": [vars(f) for f in rep.failures],
                    "clipped_steps": rep.clipped,
                    "timing_ms": {k: (v * 1e3 if isinstance(v, float) else v)
                                  for k, v in rep.timing.to_dict().items()}})
    else:
        print(f"{rep.backend}: {sched.checksum()}: {rep.timing.describe()}")
        _print_failures(rep.failures, rep.clipped)
    return 0 if rep.timing.missed == 0 else 1


def _print_failures(failures: list, clipped: list[int]) -> None:
    """The motor units that failed during a run, and the steps clipped because of them."""
    for f in failures:
        print(f"motor unit failed: {f.describe()}; the run went on without it")
    if clipped:
        print(f"{len(clipped)} step(s) asked for more motor units than were healthy and were "
              f"clipped (first: step {clipped[0]})")


@subcommand
def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="closed loop on a device: measure, control, assign, write")
    _config_arg(p)
    _backend_args(p)
    p.add_argument("--controller", choices=["mpc", "baseline"], default="mpc",
                   help="controller (default mpc)")
    p.add_argument("--fallback", choices=["baseline", "all-off", "none"], default="baseline",
                   help="used when the controller misses its deadline and has no earlier plan "
                        "to go on with (default baseline)")
    p.add_argument("--compute-deadline", type=float, default=None, metavar="S",
                   help="seconds the controller may take per step, from the measurement; the "
                        "MPC stops its search shortly before with its best plan, a late answer "
                        "is replaced by its earlier plan, else the fallback's (default half the "
                        "control period; with a command latency 7/8 of it, counted from the "
                        "instant)")
    deprecated_alias(p, "--deadline", "--compute-deadline", "compute_deadline", float)
    p.add_argument("--command-latency", default="auto", metavar="S|auto|none",
                   help="write every step's pattern this many seconds after its instant, the "
                        "same at every step, and tell the MPC (its model then matches the "
                        "device); the compute deadline then counts from the instant. 'auto' "
                        f"(default): {COMMAND_LATENCY_SHARE:g} of the control period for the "
                        "MPC with a fallback, else 'none': write as soon as the controller "
                        "answers")
    p.add_argument("--overrun", choices=["skip", "run-late"], default="skip",
                   help="after a step that ends late: skip the instants it overran and go on "
                        "on the period grid (default), or run every instant late")
    p.add_argument("--late-tolerance", type=float, default=None, metavar="S",
                   help="seconds an instant may start late before it is skipped (default a "
                        "tenth of the control period)")
    _t_final_arg(p, what="time to run on the device in s")
    _state_args(p, "emulator: initial position in m (default: the reference + 5 mm)")
    _json_arg(p)
    p.add_argument("--solver", default=None, help="MPC solver (default [mpc] solver)")
    _assignment_args(p)
    p.set_defaults(func=_cmd_run)


COMMAND_LATENCY_SHARE = 0.6  # of the control period: `run`'s default write time for the MPC
# (6 ms at 10 ms: its compute deadline 7/8 of it from the instant leaves the search about 3
# to 4 ms; results/hardware/bench_hardware.md)

RUN_TIME_SHARE = 1.0  # of the controller's deadline, the MPC solver's time limit in `run` (a
# cap: the solve stops by the step's own deadline, counted from the measurement; see
# DeadlineController)


class _AllOff:
    """The simplest fallback: every motor unit off."""

    def __init__(self, chains: tuple) -> None:
        self.chains = chains

    def reset(self) -> None:
        """Nothing to reset."""

    def step(self, measurement: Any) -> Any:
        """All off."""
        pats = tuple(np.zeros(c.n_units, dtype=np.int64) for c in self.chains)
        return pats if len(pats) > 1 else pats[0]


def _command_latency(text: str, bounded: bool, control_period: float) -> float | None:
    """``--command-latency``: seconds, or None (write as soon as the controller answers)."""
    if text == "auto":
        return COMMAND_LATENCY_SHARE * control_period if bounded else None
    if text == "none":
        return None
    tau = _float_arg(text, "--command-latency")
    if not (math.isfinite(tau) and 0 <= tau < control_period):
        raise CliError(f"--command-latency must be 'auto', 'none' or seconds in [0, the control "
                       f"period {control_period:g}) but is {text}")
    return tau


def _cmd_run(args: argparse.Namespace) -> int:
    from dma_opt.hardware.executor import run_on_device

    _check_common(args)
    cfg = _load_config(args)
    _check_link_args(args, cfg)
    steps = _n_steps(args, cfg)
    pl = cfg.plant
    # with a fallback, the MPC answers within its deadline: its anytime search stops shortly
    # before the step's deadline (counted from the measurement) with the best plan found, and
    # it runs in its own process, so that a solve that is late all the same finishes there
    # without holding the loop's interpreter (the step then applies its earlier plan)
    bounded = args.controller == "mpc" and args.fallback != "none"
    latency = _command_latency(args.command_latency, bounded, pl.control_period)
    if args.compute_deadline is not None:
        deadline = args.compute_deadline
    else:
        deadline = 0.5 * pl.control_period if latency is None else 0.875 * latency
    if latency is not None and args.fallback != "none" and not deadline < latency:
        raise CliError(f"--compute-deadline = {deadline:g} s must be below --command-latency "
                       f"= {latency:g} s (the pattern is written then)")
    ctl, _ = _controller(args.controller, cfg, args.solver,
                         time_limit=RUN_TIME_SHARE * deadline if bounded else None,
                         latency=0.0 if latency is None or args.controller != "mpc"
                         else latency)
    fb = None
    if args.fallback == "baseline":
        fb, _ = _controller("baseline", cfg)
    elif args.fallback == "all-off":
        fb = _AllOff(cfg.chains())
    be = _backend(args.backend, cfg, args)
    iso = None
    try:
        with flag_names(_RUN_FLAGS):
            if bounded:
                from dma_opt.errors import ParameterError
                from dma_opt.hardware.isolated import IsolatedController

                rp = args.realtime_priority
                try:
                    ctl = iso = IsolatedController(ctl, realtime_priority=None if rp is None
                                                   else max(1, rp - 1))
                except ParameterError as exc:
                    if rp is None:
                        raise
                    # the child's own message names its priority, one below the user's
                    raise CliError(f"--realtime-priority {rp}: the MPC's process runs one "
                                   f"below the loop, at {max(1, rp - 1)}, and was refused "
                                   f"({exc}); no step ran") from None
            run = run_on_device(be, cfg.chains(), ctl, (steps - 0.5) * pl.control_period,
                                control_period=pl.control_period,
                                assignment=_assignment(args, cfg), fallback=fb,
                                deadline=args.compute_deadline, log=args.log,
                                overrun=args.overrun, late_tolerance=args.late_tolerance,
                                realtime_priority=args.realtime_priority,
                                command_latency=latency)
    except KeyboardInterrupt as exc:
        return _interrupted("run", exc)
    except OSError as exc:
        _log_error(args.log, exc)
        raise
    finally:
        if iso is not None:
            iso.close()
    if args.json:
        print_json({"backend": be.name, "steps": len(run.steps), "x_final_m": float(run.x[-1]),
                    "fell_back": run.fell_back, "from_plan": run.from_plan,
                    "skipped_instants": run.skipped,
                    "motor_unit_failures": [vars(f) for f in run.failures],
                    "clipped_steps": run.clipped,
                    "timing_ms": {k: (v * 1e3 if isinstance(v, float) else v)
                                  for k, v in run.timing.to_dict().items()}})
    else:
        print(f"{be.name}: {len(run.steps)} steps, final position {run.x[-1] * 1e3:.3f} mm, "
              f"{len(run.fell_back)} fell back, {len(run.from_plan)} applied the controller's "
              f"earlier plan; {run.timing.describe()}")
        _print_failures(run.failures, run.clipped)
    if run.timing.missed:
        print(f"dma-opt run: {run.timing.missed} of {len(run.steps)} steps missed their deadline "
              f"(acknowledged more than {run.timing.deadline * 1e3:g} ms after their instant); "
              "exit 1", file=sys.stderr)
        return 1
    return 0


@subcommand
def _add_emulator(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("emulator", help="a device emulator on a pseudo-terminal (prints its port)")
    _config_arg(p)
    _state_args(p, "initial position in m (default: the reference + 5 mm)")
    p.add_argument("--watchdog", type=float, default=0.1, metavar="S", help="watchdog timeout in s")
    p.add_argument("--lockstep", action="store_true",
                   help="plant time from the frames' t_us instead of the clock")
    p.add_argument("--no-sensor", action="store_true", help="report no position")
    p.add_argument("--drop-every", type=int, default=0, metavar="N", help="drop every n-th received frame")
    p.add_argument("--corrupt-every", type=int, default=0, metavar="N", help="corrupt every n-th reply")
    p.add_argument("--delay", type=float, default=0.0, metavar="S", help="delay every reply by s")
    p.add_argument("--mute-after", type=int, default=None, metavar="N",
                   help="stop answering after n frames (default: never)")
    p.add_argument("--fail-motor-unit", action="append", default=[], metavar="T:UNIT:MU",
                   help="T:UNIT:MU (chain A) or T:B:UNIT:MU: that motor unit fails T seconds "
                        "after the first command, e.g. 2.0:0:3; repeatable")
    p.add_argument("--plant-work", type=float, default=0.0, metavar="S",
                   help="extra seconds of computation in every integration of the plant (a "
                        "slow simulation; the answers must not wait for it)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="exit after this many seconds (default: until Ctrl-C or SIGTERM)")
    _realtime_arg(p, "the emulator's threads")
    p.set_defaults(func=_cmd_emulator)


def _parse_failures(specs: list[str], chains: list) -> list[tuple[float, int, int, int]]:
    """``T:UNIT:MU`` (chain A) or ``T:B:UNIT:MU`` into (t, chain, unit, motor unit)."""
    out = []
    for spec in specs:
        parts = spec.split(":")
        try:
            if len(parts) == 3:
                t, c, i, j = float(parts[0]), 0, int(parts[1]), int(parts[2])
            elif len(parts) == 4 and parts[1].upper() in ("A", "B"):
                t, c, i, j = float(parts[0]), "AB".index(parts[1].upper()), int(parts[2]), \
                    int(parts[3])
            else:
                raise ValueError
        except ValueError:
            raise CliError(f"--fail-motor-unit {spec!r}: expected T:UNIT:MU or T:CHAIN:UNIT:MU "
                           "(seconds, then indices), e.g. 2.0:0:3") from None
        if not (math.isfinite(t) and t >= 0):
            raise CliError(f"--fail-motor-unit {spec!r}: the time must be >= 0 s")
        if c >= len(chains) or not (0 <= i < chains[c].n_units) or \
                not (0 <= j < chains[c].units[i].n_motor_units):
            raise CliError(f"--fail-motor-unit {spec!r}: chain {'AB'[c]} has no unit {i} motor "
                           f"unit {j}")
        out.append((t, c, i, j))
    return sorted(out)


def _cmd_emulator(args: argparse.Namespace) -> int:
    from dma_opt.hardware.emulator import DeviceEmulator, EmulatorFaults

    _check_common(args)
    cfg = _load_config(args)
    pl = cfg.plant
    chains = cfg.chains()
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration >= 0):
        raise CliError(f"--duration must be a finite time >= 0 (s) but is {args.duration:g}")
    with flag_names({"drop_rx_every": "--drop-every", "corrupt_tx_every": "--corrupt-every",
                     "delay_tx": "--delay", "mute_after": "--mute-after",
                     "plant_work": "--plant-work", "watchdog_timeout": "--watchdog"}):
        faults = EmulatorFaults(drop_rx_every=args.drop_every,
                                corrupt_tx_every=args.corrupt_every, delay_tx=args.delay,
                                mute_after=args.mute_after, plant_work=args.plant_work)
        failures = _parse_failures(args.fail_motor_unit, chains)
        emu = DeviceEmulator(chains if len(chains) > 1 else chains[0], cfg.load(),
                             _x0(args, cfg), _v0(args, cfg), disturbance=pl.disturbance,
                             switch_on_time=pl.switch_on_time,
                             switch_off_time=pl.switch_off_time, watchdog_timeout=args.watchdog,
                             lockstep=args.lockstep, faults=faults, sensor=not args.no_sensor)
    if args.realtime_priority is not None:  # the threads started below inherit the policy
        from dma_opt.hardware.executor import set_realtime_priority

        set_realtime_priority(args.realtime_priority)
    else:  # a short fair-scheduler slice, inherited too: the device answers a busy machine fast
        from dma_opt.hardware.executor import set_latency_slice

        set_latency_slice(1e-4)
    stop = {"flag": False}

    def _term(signum: int, frame: Any) -> None:
        stop["flag"] = True

    old = signal.signal(signal.SIGTERM, _term)
    # this process is the device: its serving thread must get the interpreter lock back from
    # the plant thread within 0.5 ms (default 5 ms) to answer promptly
    sys.setswitchinterval(0.0005)
    port = emu.start()
    print(port, flush=True)
    print(f"dma-opt emulator: serving on {port} (watchdog {args.watchdog:g} s"
          f"{', lockstep' if args.lockstep else ''}); Ctrl-C to stop", file=sys.stderr,
          flush=True)
    t_end = math.inf if args.duration is None else time.monotonic() + args.duration
    # the serving thread fails them at their time (before it handles a frame that arrives
    # later), not this thread: a busy machine may wake this one late
    for t_fail, c, i, j in failures:
        emu.fail_motor_unit_at(t_fail, c, i, j)
    told = 0

    def tell() -> int:
        done = list(emu.failures_applied)
        for c, i, j, t_dev in done[told:]:
            print(f"dma-opt emulator: chain {'AB'[c]} unit {i} motor unit {j} failed (device "
                  f"time {t_dev:.6f} s)", file=sys.stderr, flush=True)
        return len(done)

    try:
        while not stop["flag"] and time.monotonic() < t_end:
            time.sleep(0.01 if failures else 0.05)
            if emu.error is not None:
                raise CliError(f"emulator failed: {emu.error}")
            told = tell()
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
        signal.signal(signal.SIGTERM, old)
        tell()
    print(f"dma-opt emulator: stopped after {emu.rx_frames} frames, {emu.watchdog_trips} "
          "watchdog trip(s)", file=sys.stderr)
    return 0
