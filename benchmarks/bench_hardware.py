"""Benchmark: timing of open-loop playback and of the closed-loop MPC through the serial path.

Run:  .venv/bin/python benchmarks/bench_hardware.py [--seconds 60] [--closed-seconds 20]
      [--rounds 3] [--quick] [--out results/hardware/bench_hardware.md]

What is timed (lateness = send time minus planned time, on the host's monotonic clock; a missed
deadline is a step acknowledged later than its planned time plus one control period):

* open loop, 100 Hz: a schedule of ``--seconds`` s (a 3-step dwell pattern cycle on the default
  actuator) played by :func:`dma_opt.hardware.executor.execute_schedule`
  - ``dry-run``: no device, the host loop and its clock alone (what the serial path adds is the
    difference);
  - ``serial -> emulator process``: pyserial over a pseudo-terminal to ``dma-opt emulator`` in a
    separate process (COBS + CRC-32 frames, one acknowledged SET_PATTERN per step);
  - ``serial -> emulator thread``: the same with the emulator in this process (shares the GIL);
  each with the executor's wait as it is (a 0.1 ms fair-scheduler slice requested; sleep, then
  spin the last 0.3 ms, 0.5 ms under SCHED_FIFO) and, as the baseline, the previous wait (no
  slice request; spin the last 2 ms whatever the policy);
* closed loop, 100 Hz, ``--closed-seconds`` s: measure (MEASURE), hybrid MPC (horizon 10, exact
  search with a solver time limit, deadline 5 ms with the baseline as fallback), assign, write
  (SET_PATTERN), on the emulator process in real time: the MPC in a worker thread of the loop's
  process with a 4 ms limit (with the previous wait: the baseline, what was run before; and
  with the wait as it is), and in its own process
  (:class:`dma_opt.hardware.isolated.IsolatedController`) with a 3 ms limit; and the baseline
  controller alone.

Every variant of a comparison runs in this process, interleaved: each row is ``--rounds`` runs
of a ``1/rounds`` share of its length, in rotation with the other rows of its group, pooled, so
that a change in the machine's load during the run falls on every row alike.

Target: p99 lateness <= 1 ms and no missed deadline.  The table header prints the load average:
on a shared machine the scheduler, not the code, sets the tail.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from dma_opt.errors import DmaOptError
from dma_opt.hardware import executor, schedule_from_counts
from dma_opt.hardware.backends import DryRunBackend, EmulatorBackend, SerialBackend
from dma_opt.hardware.emulator import DeviceEmulator
from dma_opt.hardware.executor import Clock, execute_schedule, run_on_device
from dma_opt.hardware.isolated import IsolatedController
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad

_section = executor.realtime_section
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
    if not late.size:
        return f"| {name} | 0 | | | | | | | | {missed} | {'-' if skipped is None else skipped} |"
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
    ap.add_argument("--seconds", type=float, default=60.0,
                    help="open-loop length of each row in s (default 60)")
    ap.add_argument("--closed-seconds", type=float, default=20.0,
                    help="closed-loop length of each row in s (default 20)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="interleaved runs per row (default 3)")
    ap.add_argument("--quick", action="store_true", help="6 s and 3 s (smoke run)")
    ap.add_argument("--ack-timeout", type=float, default=0.02,
                    help="serial acknowledgement timeout in s (default 0.02, the CLI's)")
    ap.add_argument("--realtime-priority", type=int, default=10,
                    help="SCHED_FIFO priority of the host loop in the SCHED_FIFO rows (default "
                         "10; the emulator process then gets 5 less)")
    ap.add_argument("--out", default="results/hardware/bench_hardware.md")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.closed_seconds = 6.0, 3.0
    R = max(1, int(args.rounds))
    rt = args.realtime_priority
    load0 = os.getloadavg()
    lines = [
        "# Hardware timing: open-loop playback and closed-loop MPC at 100 Hz",
        "",
        (f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python "
         f"{platform.python_version()}; load average at start {load0[0]:.2f} / {load0[1]:.2f} / "
         f"{load0[2]:.2f} (1 / 5 / 15 min)."),
        (f"Regenerate: `.venv/bin/python benchmarks/bench_hardware.py --seconds {args.seconds:g} "
         f"--closed-seconds {args.closed_seconds:g} --rounds {R} --ack-timeout "
         f"{args.ack_timeout:g}` (about {8.5 * args.seconds + 4.5 * args.closed_seconds + 30 * R:.0f} s)."),
        "",
        ("Lateness = send time - planned time (ms; closed loop: the step's start, its MEASURE "
         "request); ack = write sent to acknowledged (ms); missed = steps whose write was "
         "acknowledged more than one control period (10 ms) after their planned time; skipped "
         "(closed loop) = control instants the overrun policy skipped because the previous "
         "step ended more than 1 ms past them (nothing written for them; not in 'steps'). "
         "'previous wait' rows: the executor's wait before this change (no slice request, "
         "spin the last 2 ms whatever the policy), the baseline of the row below it; the "
         "others use the wait as it is (a 0.1 ms fair-scheduler slice requested, spin the last "
         "0.3 ms; 0.5 ms under SCHED_FIFO). SCHED_FIFO rows: the host loop "
         f"under the real-time policy at priority {rt}, the MPC's process at {max(1, rt - 1)}, "
         f"the emulator process at {max(1, rt - 5)}. "
         f"Each row pools {R} interleaved runs of 1/{R} of its length (see the script)."),
        "",
        ("| run | steps | lateness median | p90 | p99 | p99.9 | max | ack median | ack p99 | "
         "missed | skipped |"),
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(lines), flush=True)

    def emit(line: str) -> None:
        lines.append(line)
        print(line, flush=True)

    sched = _schedule(args.seconds / R)

    def previous(fn):
        """The executor as it was before: no fair-scheduler slice request in the timed loop
        (``realtime_section(latency_slice=None)``), and the 2 ms spin (``Clock(spin=0.002)``,
        given by the rows)."""
        def run():
            executor.realtime_section = functools.partial(_section, latency_slice=None)
            try:
                return fn()
            finally:
                executor.realtime_section = _section
        return run

    emu_prio = ("--realtime-priority", str(max(1, rt - 5)))
    old_wait = 0.002  # the previous Clock: spin the last 2 ms under any policy

    def open_emu(spin, prio=None):
        def run():
            emu = EmulatorProcess(*(() if prio is None else emu_prio))
            try:
                return execute_schedule(sched, SerialBackend(emu.port, CHAIN,
                                                             ack_timeout=args.ack_timeout),
                                        clock=Clock(spin=spin), realtime_priority=prio)
            finally:
                emu.close()
        return run

    def open_dry(spin, prio=None):
        return lambda: execute_schedule(sched, DryRunBackend(CHAIN), clock=Clock(spin=spin),
                                        realtime_priority=prio)

    def open_thread(spin):
        return lambda: execute_schedule(
            sched, EmulatorBackend(DeviceEmulator(CHAIN, LOAD, 0.095), CHAIN,
                                   ack_timeout=args.ack_timeout), clock=Clock(spin=spin))

    open_rows = [
        ("open loop, dry-run, previous wait (baseline)", previous(open_dry(old_wait))),
        ("open loop, dry-run (host clock only)", open_dry(None)),
        ("open loop, dry-run, SCHED_FIFO", open_dry(None, rt)),
        ("open loop, serial -> emulator process, previous wait (baseline)",
         previous(open_emu(old_wait))),
        ("open loop, serial -> emulator process", open_emu(None)),
        ("open loop, serial -> emulator process, SCHED_FIFO", open_emu(None, rt)),
        ("open loop, serial -> emulator thread (same process)", open_thread(None)),
    ]

    from dma_opt.control.baseline import BaselineController, BaselineSettings
    from dma_opt.studies.mpc_study import default_settings, make_mpc

    def baseline():
        return BaselineController((CHAIN,), LOAD, BaselineSettings(reference=0.09,
                                                                   control_period=DT))

    # built (and their kernels warmed) before the runs
    mpc_thread = make_mpc((CHAIN,), LOAD, default_settings(0.09, horizon=10, time_limit=0.004))
    mpc_proc = make_mpc((CHAIN,), LOAD, default_settings(0.09, horizon=10, time_limit=0.003))
    mpc_fifo = make_mpc((CHAIN,), LOAD, default_settings(0.09, horizon=10, time_limit=0.003))
    solve: dict[str, list[float]] = {}
    fell: dict[str, list[int]] = {}

    def closed(key, mpc=None, isolate=False, prio=None, clock=None):
        def run():
            emu = EmulatorProcess("--x0", "0.095", *(() if prio is None else emu_prio))
            ctl = mpc
            if isolate:  # under SCHED_FIFO the controller's process is too, just below the loop
                ctl = IsolatedController(mpc, realtime_priority=None if prio is None
                                         else max(1, prio - 1))
            try:
                run = run_on_device(
                    SerialBackend(emu.port, CHAIN, ack_timeout=args.ack_timeout), (CHAIN,),
                    baseline() if ctl is None else ctl, args.closed_seconds / R,
                    control_period=DT, fallback=None if ctl is None else baseline(),
                    deadline=None if ctl is None else 0.005, realtime_priority=prio,
                    clock=clock)
            finally:
                emu.close()
                if isolate:
                    ctl.close()
            if mpc is not None:
                recs = ctl.infos if isolate else list(mpc.records)  # reset at the run's start
                solve.setdefault(key, []).extend(r.solve_time_s * 1e3 for r in recs)
                f = fell.setdefault(key, [0, 0])
                f[0] += len(run.fell_back)
                f[1] += len(run.steps)
            return run
        return run

    closed_rows = [
        (("closed loop, MPC in a thread (time limit 4 ms, deadline 5 ms, fallback baseline) "
          "-> emulator process, previous wait (baseline)"),
         previous(closed("thread-previous", mpc_thread, clock=Clock(spin=old_wait)))),
        ("closed loop, MPC in a thread (as above)", closed("thread", mpc_thread)),
        (("closed loop, MPC in its own process (time limit 3 ms, deadline 5 ms, fallback "
         "baseline) -> emulator process"), closed("process", mpc_proc, isolate=True)),
        ("closed loop, MPC in its own process (as above), SCHED_FIFO",
         closed("process-fifo", mpc_fifo, isolate=True, prio=rt)),
        ("closed loop, baseline controller -> emulator process", closed("baseline")),
    ]

    def group(rows) -> None:
        """Run the rows interleaved, R rounds; emit each pooled."""
        got: dict[str, list] = {name: [] for name, _ in rows}
        failed: dict[str, str] = {}
        for _ in range(R):
            for name, fn in rows:
                if name in failed:
                    continue
                try:
                    got[name].append(fn())
                except DmaOptError as exc:  # e.g. the link is lost on a saturated machine
                    failed[name] = str(exc).splitlines()[0]
        for name, _ in rows:
            if name in failed:
                emit(f"| {name} | failed: {failed[name]} | | | | | | | | | |")
                continue
            reps = got[name]
            pooled = [r for rep in reps for r in rep.rows]
            skipped = sum(rep.timing.skipped for rep in reps) if name.startswith("closed") \
                else None
            emit(_row(name, pooled, sum(rep.timing.missed for rep in reps), skipped))

    group(open_rows)
    group(closed_rows)
    load1 = os.getloadavg()
    emit("")
    for key, label in (("thread-previous", "MPC in a thread, time limit 4 ms, previous wait"),
                       ("thread", "MPC in a thread, time limit 4 ms"),
                       ("process", "MPC in its own process, time limit 3 ms"),
                       ("process-fifo", "the same, SCHED_FIFO")):
        if solve.get(key):
            a = np.array(solve[key])
            emit(f"{label}: solve time median {np.median(a):.2f} ms, p99 "
                 f"{np.percentile(a, 99):.2f} ms, max {a.max():.2f} ms over {a.size} answered "
                 f"steps; {fell[key][0]} of {fell[key][1]} steps fell back to the baseline.")
    emit(f"Load average at the end: {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f}.")
    out = Path(args.out)
    from dma_opt.io import write_text_atomic

    write_text_atomic(out, "\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
