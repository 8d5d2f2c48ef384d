"""Benchmark: timing of open-loop playback and of the closed-loop MPC through the serial path.

Run:  .venv/bin/python benchmarks/bench_hardware.py [--seconds 60] [--closed-seconds 20]
      [--quick] [--out results/hardware/bench_hardware.md]

What is timed (lateness = send time minus planned time, on the host's monotonic clock; a missed
deadline is a step acknowledged later than its planned time plus one control period):

* open loop, 100 Hz: a schedule of ``--seconds`` s (a 3-step dwell pattern cycle on the default
  actuator) played by :func:`dma_opt.hardware.executor.execute_schedule`
  - ``dry-run``: no device, the host loop and its clock alone (the baseline: what the serial path
    adds is the difference);
  - ``serial -> emulator process``: pyserial over a pseudo-terminal to ``dma-opt emulator`` in a
    separate process (COBS + CRC-32 frames, one acknowledged SET_PATTERN per step);
  - ``serial -> emulator thread``: the same with the emulator in this process (shares the GIL);
* closed loop, 100 Hz, ``--closed-seconds`` s: measure (MEASURE), hybrid MPC (horizon 10, exact
  search, deadline 5 ms with the baseline as fallback), assign, write (SET_PATTERN), on the
  emulator process in real time; and the baseline controller alone the same way.

Target: p99 lateness <= 1 ms and no missed deadline.  The table header prints the
load average: on a shared machine the scheduler, not the code, sets the tail.
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from dma_opt.errors import DmaOptError
from dma_opt.hardware import schedule_from_counts
from dma_opt.hardware.backends import DryRunBackend, EmulatorBackend, SerialBackend
from dma_opt.hardware.emulator import DeviceEmulator
from dma_opt.hardware.executor import execute_schedule, run_on_device
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad

CHAIN = default_chain()
LOAD = ReturnSpringLoad()
DT = 0.01


def _schedule(seconds: float):
    K = round(seconds / DT)
    cycle = np.array([[0, 0, 0, 0], [2, 1, 0, 0], [4, 2, 1, 0], [3, 3, 3, 0], [1, 0, 0, 0]])
    counts = np.repeat(cycle, 3, axis=0)  # 3-step dwell: 30 ms >= the 30 ms switch-on time
    counts = np.tile(counts, (K // len(counts) + 1, 1))[:K]
    return schedule_from_counts(CHAIN, LOAD, counts, DT)


def _row(name: str, rows: list[dict], missed: int, skipped: int | None = None) -> str:
    late = np.array([r["lateness_s"] for r in rows]) * 1e3
    ack = np.array([r["ack_s"] for r in rows]) * 1e3
    q = np.percentile(late, [50, 90, 99, 99.9])
    return (f"| {name} | {len(rows)} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} | {q[3]:.3f} | "
            f"{late.max():.3f} | {np.median(ack):.3f} | {np.percentile(ack, 99):.3f} | "
            f"{missed} | {'-' if skipped is None else skipped} |")


class EmulatorProcess:
    """``dma-opt emulator`` in a subprocess; its port; stopped with SIGTERM and waited for."""

    def __init__(self, *extra: str) -> None:
        env = dict(os.environ)
        src = str(Path(__file__).resolve().parents[1] / "src")
        env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen([sys.executable, "-m", "dma_opt", "emulator", *extra],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=env)
        self.port = self.proc.stdout.readline().strip()
        if not self.port.startswith("/dev/"):
            err = self.proc.stderr.read()
            raise RuntimeError(f"emulator did not start: {err}")

    def close(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.communicate(timeout=30)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="open-loop schedule length (60)")
    ap.add_argument("--closed-seconds", type=float, default=20.0,
                    help="closed-loop run length (20)")
    ap.add_argument("--quick", action="store_true", help="5 s and 3 s (smoke run)")
    ap.add_argument("--ack-timeout", type=float, default=0.02,
                    help="serial acknowledgement timeout in s (default 0.02, the CLI's)")
    ap.add_argument("--realtime-priority", type=int, default=10,
                    help="SCHED_FIFO priority of the extra rows (default 10)")
    ap.add_argument("--out", default="results/hardware/bench_hardware.md")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.closed_seconds = 5.0, 3.0
    load0 = os.getloadavg()
    lines = [
        "# Hardware timing: open-loop playback and closed-loop MPC at 100 Hz",
        "",
        (f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python "
         f"{platform.python_version()}; load average at start {load0[0]:.2f} / {load0[1]:.2f} / "
         f"{load0[2]:.2f} (1 / 5 / 15 min)."),
        (f"Regenerate: `.venv/bin/python benchmarks/bench_hardware.py --seconds {args.seconds:g} "
         f"--closed-seconds {args.closed_seconds:g} --ack-timeout {args.ack_timeout:g}` "
         f"(about {3.2 * args.seconds + 3 * args.closed_seconds + 20:.0f} s)."),
        "",
        ("Lateness = send time - planned time (ms; closed loop: the step's start, its MEASURE "
         "request); ack = write sent to acknowledged (ms); missed = steps whose write was "
         "acknowledged more than one control period (10 ms) after their planned time; skipped "
         "(closed loop) = control instants the overrun policy skipped because the previous "
         "step ended more than 1 ms past them (nothing written for them; not in 'steps')."
         " SCHED_FIFO rows: host loop and emulator process under the real-time policy "
         f"(--realtime-priority {args.realtime_priority})."),
        "",
        ("| run | steps | lateness median | p90 | p99 | p99.9 | max | ack median | ack p99 | "
         "missed | skipped |"),
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    sched = _schedule(args.seconds)
    print("\n".join(lines), flush=True)

    def emit(line: str) -> None:
        lines.append(line)
        print(line, flush=True)

    def attempt(name: str, fn) -> None:
        """One row; a run that fails (e.g. the link is lost on a saturated machine) says so."""
        try:
            emit(_row(name, *fn()))
        except DmaOptError as exc:
            emit(f"| {name} | failed: {str(exc).splitlines()[0]} | | | | | | | | | |")

    def open_loop(backend, prio=None):
        rep = execute_schedule(sched, backend, realtime_priority=prio)
        return rep.rows, rep.timing.missed

    rt = args.realtime_priority
    attempt("open loop, dry-run (baseline: host clock only)",
            lambda: open_loop(DryRunBackend(CHAIN)))
    for prio in (None, rt):
        emu = EmulatorProcess(*(() if prio is None else ("--realtime-priority", str(prio))))
        try:
            attempt("open loop, serial -> emulator process" + ("" if prio is None else
                                                               ", SCHED_FIFO"),
                    lambda: open_loop(SerialBackend(emu.port, CHAIN,
                                                    ack_timeout=args.ack_timeout), prio))
        finally:
            emu.close()
    attempt("open loop, serial -> emulator thread (same process)",
            lambda: open_loop(EmulatorBackend(DeviceEmulator(CHAIN, LOAD, 0.095), CHAIN,
                                              ack_timeout=args.ack_timeout)))

    from dma_opt.control.baseline import BaselineController, BaselineSettings
    from dma_opt.studies.mpc_study import default_settings, make_mpc

    mpc_settings = default_settings(0.09, horizon=10, time_limit=0.004)

    def baseline():
        return BaselineController((CHAIN,), LOAD, BaselineSettings(reference=0.09,
                                                                   control_period=DT))

    mpc = make_mpc((CHAIN,), LOAD, mpc_settings)  # built (and its kernels warmed) before the run
    runs: dict = {}

    def closed(key, controller, fallback=None, deadline=None, prio=None):
        emu = EmulatorProcess("--x0", "0.095",
                              *(() if prio is None else ("--realtime-priority", str(prio))))
        try:
            run = run_on_device(SerialBackend(emu.port, CHAIN, ack_timeout=args.ack_timeout),
                                (CHAIN,), controller, args.closed_seconds, control_period=DT,
                                fallback=fallback, deadline=deadline, realtime_priority=prio)
        finally:
            emu.close()
        runs[key] = run
        return run.rows, run.timing.missed, run.timing.skipped

    solve = np.array([np.nan])
    for prio in (None, rt):
        key = "mpc" if prio is None else "mpc-fifo"
        attempt("closed loop, MPC (T = 10, deadline 5 ms, fallback baseline) -> emulator "
                "process" + ("" if prio is None else ", SCHED_FIFO"),
                lambda: closed(key, mpc, baseline(), 0.005, prio))
        if key in runs:
            emit(f"| (MPC steps that fell back to the baseline: {len(runs[key].fell_back)} of "
                 f"{len(runs[key].steps)}) | | | | | | | | | | |")
        if prio is None and len(mpc.records):
            solve = mpc.records.column("solve_time_s") * 1e3
    attempt("closed loop, baseline controller -> emulator process",
            lambda: closed("baseline", baseline()))
    load1 = os.getloadavg()
    emit("")
    emit(f"MPC solve time per step: median {np.median(solve):.2f} ms, p99 "
         f"{np.percentile(solve, 99):.2f} ms, max {np.max(solve):.2f} ms over {solve.size} "
         "steps (time limit 4 ms).")
    emit(f"Load average at the end: {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f}.")
    out = Path(args.out)
    from dma_opt.io import write_text_atomic

    write_text_atomic(out, "\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
