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
  - the same under SCHED_FIFO (host loop and emulator process);
* closed loop, 100 Hz, ``--closed-seconds`` s: measure (MEASURE), hybrid MPC (horizon 10, exact
  search, in its own process, :class:`dma_opt.hardware.isolated.IsolatedController`), assign,
  write (SET_PATTERN), on the emulator process in real time, compute deadline 5 ms with the
  baseline as fallback:
  - ``previous`` (the baseline of this comparison): the MPC as ``dma-opt run`` ran it before,
    its solver limited to 3 ms from the solve's own start, the fallback's pattern on any late
    answer (the MPC is wrapped so that it takes no deadline and offers no plan ahead);
  - ``anytime``: as ``dma-opt run`` runs it now: the search stops a margin (1 ms) before the
    step's deadline, counted from the measurement, with its best plan and gap; a late answer
    applies the next step of the last plan in time; the fallback only without one;
  - the same under SCHED_FIFO (host loop, MPC's process just below it, emulator process);
  - the baseline controller alone.

Every variant of a comparison runs in this process, interleaved: each row is ``--rounds`` runs
of a ``1/rounds`` share of its length, in rotation with the other rows of its group, pooled, so
that a change in the machine's load during the run falls on every row alike.

Target: p99 lateness <= 1 ms and no missed deadline.  The table header prints the load average:
on a shared machine the scheduler, not the code, sets the tail.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from dma_opt.errors import DmaOptError
from dma_opt.hardware import schedule_from_counts
from dma_opt.hardware.backends import DryRunBackend, SerialBackend
from dma_opt.hardware.executor import execute_schedule, run_on_device
from dma_opt.hardware.isolated import IsolatedController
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
    n_open, n_closed = 3, 4
    est = (args.seconds * n_open + args.closed_seconds * n_closed) * 1.1 + 12 * R
    lines = [
        "# Hardware timing: open-loop playback and closed-loop MPC at 100 Hz",
        "",
        (f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python "
         f"{platform.python_version()}; load average at start {load0[0]:.2f} / {load0[1]:.2f} / "
         f"{load0[2]:.2f} (1 / 5 / 15 min)."),
        (f"Regenerate: `.venv/bin/python benchmarks/bench_hardware.py --seconds {args.seconds:g} "
         f"--closed-seconds {args.closed_seconds:g} --rounds {R} --ack-timeout "
         f"{args.ack_timeout:g}` (about {est:.0f} s)."),
        "",
        ("Lateness = send time - planned time (ms; closed loop: the step's start, its MEASURE "
         "request); ack = write sent to acknowledged (ms); missed = steps whose write was "
         "acknowledged more than one control period (10 ms) after their planned time; skipped "
         "(closed loop) = control instants the overrun policy skipped because the previous "
         "step ended more than 1 ms past them (nothing written for them; not in 'steps'); "
         "fell back = steps that applied the baseline's pattern; earlier plan = steps that "
         "applied the next step of the MPC's last plan in time. SCHED_FIFO rows: the host loop "
         f"under the real-time policy at priority {rt}, the MPC's process at {max(1, rt - 1)}, "
         f"the emulator process at {max(1, rt - 5)}. "
         f"Each row pools {R} interleaved runs of 1/{R} of its length (see the script)."),
        "",
        ("| run | steps | lateness median | p90 | p99 | p99.9 | max | ack median | ack p99 | "
         "missed | skipped | fell back | earlier plan |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(lines), flush=True)

    def emit(line: str) -> None:
        lines.append(line)
        print(line, flush=True)

    sched = _schedule(args.seconds / R)
    emu_prio = ("--realtime-priority", str(max(1, rt - 5)))

    def open_emu(prio=None):
        def run():
            emu = EmulatorProcess(*(() if prio is None else emu_prio))
            try:
                return execute_schedule(sched, SerialBackend(emu.port, CHAIN,
                                                             ack_timeout=args.ack_timeout),
                                        realtime_priority=prio)
            finally:
                emu.close()
        return run

    def open_dry(prio=None):
        return lambda: execute_schedule(sched, DryRunBackend(CHAIN), realtime_priority=prio)

    open_rows = [
        ("open loop, dry-run (host clock only)", open_dry()),
        ("open loop, serial -> emulator process", open_emu()),
        ("open loop, serial -> emulator process, SCHED_FIFO", open_emu(rt)),
    ]

    from dma_opt.control.baseline import BaselineController, BaselineSettings
    from dma_opt.studies.mpc_study import default_settings, make_mpc

    def baseline():
        return BaselineController((CHAIN,), LOAD, BaselineSettings(reference=0.09,
                                                                   control_period=DT))

    class Previous:
        """The MPC as ``dma-opt run`` drove it before: no ``deadline=`` (its solver's own
        3 ms limit from the solve's start) and no plan ahead (a late answer: the fallback)."""

        def __init__(self, mpc):
            self.mpc = mpc

        @property
        def last_info(self):
            return self.mpc.last_info

        def reset(self):
            self.mpc.reset()

        def step(self, m):
            return self.mpc.step(m)

    # built (and their kernels warmed) before the runs
    mpc_prev = make_mpc((CHAIN,), LOAD, default_settings(0.09, horizon=10, time_limit=0.003))
    mpc_any = make_mpc((CHAIN,), LOAD, default_settings(0.09, horizon=10, time_limit=0.005))
    mpc_fifo = make_mpc((CHAIN,), LOAD, default_settings(0.09, horizon=10, time_limit=0.005))
    solve: dict[str, list[float]] = {}
    gaps: dict[str, list[float]] = {}
    xs: dict[str, list[float]] = {}
    counts: dict[str, list[int]] = {}

    def closed(key, mpc=None, prio=None, wrap=None):
        def run():
            emu = EmulatorProcess("--x0", "0.095", *(() if prio is None else emu_prio))
            ctl = None
            if mpc is not None:  # under SCHED_FIFO the controller's process is too
                ctl = IsolatedController(mpc if wrap is None else wrap(mpc),
                                         realtime_priority=None if prio is None
                                         else max(1, prio - 1))
            try:
                run = run_on_device(
                    SerialBackend(emu.port, CHAIN, ack_timeout=args.ack_timeout), (CHAIN,),
                    baseline() if ctl is None else ctl, args.closed_seconds / R,
                    control_period=DT, fallback=None if ctl is None else baseline(),
                    deadline=None if ctl is None else 0.005, realtime_priority=prio)
            finally:
                emu.close()
                if ctl is not None:
                    ctl.close()
            c = counts.setdefault(key, [0, 0, 0])
            c[0] += len(run.fell_back)
            c[1] += len(run.from_plan)
            c[2] += len(run.steps)
            xs.setdefault(key, []).append(float(run.x[-1]))
            if ctl is not None:
                recs = [r for r in ctl.infos if r is not None]
                solve.setdefault(key, []).extend(r.solve_time_s * 1e3 for r in recs)
                gaps.setdefault(key, []).extend(r.gap for r in recs if math.isfinite(r.gap))
            return run
        return run

    closed_rows = [
        (("closed loop, MPC previous (solver limit 3 ms from its start; late: baseline) "
          "-> emulator process (baseline)"), "previous", closed("previous", mpc_prev,
                                                               wrap=Previous)),
        (("closed loop, MPC anytime (stops 1 ms before the 5 ms deadline; late: its earlier "
          "plan, else baseline) -> emulator process"), "anytime", closed("anytime", mpc_any)),
        ("closed loop, MPC anytime (as above), SCHED_FIFO", "anytime-fifo",
         closed("anytime-fifo", mpc_fifo, prio=rt)),
        ("closed loop, baseline controller -> emulator process", "baseline",
         closed("baseline")),
    ]

    def group(rows) -> None:
        """Run the rows interleaved, R rounds; emit each pooled."""
        got: dict[str, list] = {row[0]: [] for row in rows}
        failed: dict[str, str] = {}
        for _ in range(R):
            for name, *_key, fn in rows:
                if name in failed:
                    continue
                try:
                    got[name].append(fn())
                except DmaOptError as exc:  # e.g. the link is lost on a saturated machine
                    failed[name] = str(exc).splitlines()[0]
        for name, *key in rows:
            if name in failed:
                emit(f"| {name} | failed: {failed[name]} | | | | | | | | | | | |")
                continue
            reps = got[name]
            pooled = [r for rep in reps for r in rep.rows]
            closed_row = name.startswith("closed")
            skipped = sum(rep.timing.skipped for rep in reps) if closed_row else None
            line = _row(name, pooled, sum(rep.timing.missed for rep in reps), skipped)
            if closed_row and len(key) == 2:
                c = counts.get(key[0], [0, 0, 0])
                line += f" {c[0]} | {c[1]} |"
            else:
                line += " - | - |"
            emit(line)

    group(open_rows)
    group(closed_rows)
    load1 = os.getloadavg()
    emit("")
    for key, label in (("previous", "MPC previous"), ("anytime", "MPC anytime"),
                       ("anytime-fifo", "MPC anytime, SCHED_FIFO"),
                       ("baseline", "baseline controller")):
        if key not in counts:
            continue
        c = counts[key]
        text = (f"{label}: {c[0]} of {c[2]} steps fell back to the baseline, {c[1]} applied "
                f"the MPC's earlier plan; final position per run "
                f"{', '.join(f'{x * 1e3:.2f}' for x in xs[key])} mm (reference 90 mm)")
        if solve.get(key):
            a = np.array(solve[key])
            g = np.array(gaps[key]) if gaps.get(key) else np.array([np.nan])
            text += (f"; solve time median {np.median(a):.2f} ms, p99 {np.percentile(a, 99):.2f}"
                     f" ms, max {a.max():.2f} ms over {a.size} answers (late ones too); gap "
                     f"median {np.median(g):.2g}, p99 {np.percentile(g, 99):.2g}")
        emit(text + ".")
    emit(f"Load average at the end: {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f}.")
    out = Path(args.out)
    from dma_opt.io import write_text_atomic

    write_text_atomic(out, "\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
