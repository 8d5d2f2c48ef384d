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
  - ``on answer`` (the baseline of this comparison): as ``dma-opt run`` ran it before: the
    pattern written as soon as the MPC answers (3-10 ms after the measurement; the MPC is not
    told), the search stopping 1 ms before the 5 ms deadline counted from the measurement;
  - ``fixed 6 ms``: as ``dma-opt run`` runs it now: every pattern written 6 ms after its
    instant and the MPC told (``HybridMPCOptions.latency``), the compute deadline 5.25 ms
    counted from the instant; a late answer applies the next step of the last plan in time,
    the MPC is told of the instants it missed; the fallback only without a plan;
  - the same under SCHED_FIFO (host loop, MPC's process just below it, emulator process);
  - the baseline controller alone.
  For every closed-loop row: the position over the second half of each run (min, max, standard
  deviation), and for the MPC rows the same controller on the exact simulator (position only,
  the same write latency, search limit 3 ms): the loop the emulator should match.

While everything runs, a sampler process reads ``/proc/stat`` every 2 ms (steal time: CPU time
the hypervisor gave to other virtual machines; the run queue); for every step more than 1 ms
late the steal time and the run queue in its window are reported, to tell whether the host was
waiting for a CPU the VM did not have.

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
import time
from pathlib import Path

import numpy as np

from dma_opt.errors import DmaOptError
from dma_opt.hardware import schedule_from_counts
from dma_opt.hardware.backends import DryRunBackend, SerialBackend
from dma_opt.hardware.executor import Clock, execute_schedule, run_on_device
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


def _steal_report(cpu: np.ndarray, windows: list, hz: int) -> str:
    """What the VM did while steps were late: steal time (CPU time the hypervisor gave to
    other VMs) and runnable tasks, in each late step's window, against the whole run."""
    if cpu.shape[0] < 2:
        return "CPU sampler: no samples."
    t, steal, busy, runq = cpu.T
    span = t[-1] - t[0]
    ncpu = os.cpu_count() or 1
    total = (steal[-1] - steal[0]) / hz / (span * ncpu)
    busy_share = (busy[-1] - busy[0]) / hz / (span * ncpu)
    gaps = np.diff(t)
    out = [(f"CPU sampler (every {1e3 * np.median(gaps):.1f} ms, jiffies of 1/{hz} s, "
           f"{ncpu} CPUs): over the whole benchmark steal was {100 * total:.1f} % of the CPU "
           f"time, guests busy {100 * busy_share:.0f} %; the sampler itself was more than 5 ms "
           f"late {int(np.sum(gaps > 0.007))} times (longest gap {1e3 * gaps.max():.0f} ms).")]
    if not windows:
        return out[0] + " No step was more than 1 ms late."
    with_steal = 0
    rows = []
    for name, a, b, late, missed in windows:
        i0 = max(0, int(np.searchsorted(t, a)) - 1)
        i1 = min(len(t) - 1, int(np.searchsorted(t, b)) + 1)
        st = (steal[i1] - steal[i0]) / hz
        rq = int(runq[i0:i1 + 1].max())
        gap = float(np.max(np.diff(t[i0:i1 + 1]))) if i1 > i0 else 0.0
        with_steal += st > 0
        rows.append((late, name, st, rq, gap, missed))
    rows.sort(reverse=True)
    out.append(f"Steps more than 1 ms late or missed: {len(rows)}; {with_steal} of them had "
               "steal time in their window (from the instant the step was due to its send, or "
               "to its acknowledgement when missed), the largest:")
    out.append("")
    out.append("| row | late (ms) | missed | steal in its window (ms, both CPUs) | most runnable "
               "tasks | longest sampler gap (ms) |")
    out.append("|---|---|---|---|---|---|")
    for late, name, st, rq, gap, missed in rows[:15]:
        out.append(f"| {name} | {late * 1e3:.1f} | {'yes' if missed else ''} | "
                   f"{st * 1e3:.0f} | {rq} | {gap * 1e3:.0f} |")
    return "\n".join(out)


def _row(name: str, rows: list[dict], missed: int, skipped: int | None = None) -> str:
    late = np.array([r["lateness_s"] for r in rows]) * 1e3
    ack = np.array([r["ack_s"] for r in rows]) * 1e3
    if not late.size:
        return f"| {name} | 0 | | | | | | | | {missed} | {'-' if skipped is None else skipped} |"
    q = np.percentile(late, [50, 90, 99, 99.9])
    return (f"| {name} | {len(rows)} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} | {q[3]:.3f} | "
            f"{late.max():.3f} | {np.median(ack):.3f} | {np.percentile(ack, 99):.3f} | "
            f"{missed} | {'-' if skipped is None else skipped} |")


class CpuSampler:
    """A child process that reads ``/proc/stat`` and ``/proc/loadavg`` every ``period`` s:
    monotonic time, steal and busy jiffies (all CPUs), runnable tasks."""

    CODE = (
        "import time,sys,signal\n"
        "out=[]\n"
        "def stop(*a):\n"
        "    sys.stdout.write(''.join(out)); sys.stdout.flush(); sys.exit(0)\n"
        "signal.signal(signal.SIGTERM, stop)\n"
        "p=float(sys.argv[1])\n"
        "while True:\n"
        "    with open('/proc/stat') as f: c=f.readline().split()\n"
        "    with open('/proc/loadavg') as f: r=f.read().split()[3].split('/')[0]\n"
        "    v=[int(x) for x in c[1:9]]\n"
        "    out.append(f'{time.monotonic()} {v[7]} {v[0]+v[1]+v[2]+v[5]+v[6]} {r}\\n')\n"
        "    time.sleep(p)\n")

    def __init__(self, period: float = 0.002) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", self.CODE, str(period)],
                                     stdout=subprocess.PIPE, text=True)
        self.hz = os.sysconf("SC_CLK_TCK")

    def stop(self) -> np.ndarray:
        """Stop it; rows (t, steal jiffies, busy jiffies, runnable)."""
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=30)
        rows = [[float(v) for v in line.split()] for line in out.splitlines() if line]
        return np.array(rows) if rows else np.zeros((0, 4))


class RecordingClock(Clock):
    """The executor's clock, remembering its first reading (a run's time origin is that plus
    the executor's settle time: 0.05 s open loop, ``DevicePlant.SETTLE`` closed loop)."""

    def __init__(self) -> None:
        super().__init__()
        self.first: float | None = None

    def now(self) -> float:  # type: ignore[override]
        t = time.perf_counter()  # CLOCK_MONOTONIC, as the sampler's time.monotonic()
        if self.first is None:
            self.first = t
        return t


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
    n_open, n_closed = 3, 4  # (plus the simulator's loops, about 20 s)
    sampler = CpuSampler()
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
         "request; closed loop written at a fixed 6 ms: the write's send time - (its instant + "
         "6 ms)); ack = write sent to acknowledged (ms); missed = steps whose write was "
         "acknowledged more than one control period (10 ms) after their planned time (closed "
         "loop: after their control instant, also when written at 6 ms); skipped "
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

    windows: list[tuple[str, float, float, float, bool]] = []  # (row, start, end, late, missed)

    def note_late(name, clock, settle, rep, latency=None) -> None:
        """Steps more than 1 ms late or missed: their windows on the monotonic clock."""
        if clock.first is None:
            return
        origin = clock.first + settle
        dl = rep.timing.deadline
        for r in rep.rows:
            late = float(r["lateness_s"])
            missed = float(r["acked_s"]) - float(r["planned_s"]) > dl
            if late <= 1e-3 and not missed:
                continue
            end = float(r["started_s"]) if "started_s" in r and latency is None \
                else float(r["sent_s"])
            t_end = float(r["acked_s"]) if missed else end
            windows.append((name, origin + end - late, origin + t_end, late, missed))

    def open_emu(name, prio=None):
        def run():
            emu = EmulatorProcess(*(() if prio is None else emu_prio))
            clock = RecordingClock()
            try:
                rep = execute_schedule(sched, SerialBackend(emu.port, CHAIN,
                                                            ack_timeout=args.ack_timeout),
                                       realtime_priority=prio, clock=clock)
            finally:
                emu.close()
            note_late(name, clock, 0.05, rep)
            return rep
        return run

    def open_dry(name, prio=None):
        def run():
            clock = RecordingClock()
            rep = execute_schedule(sched, DryRunBackend(CHAIN), realtime_priority=prio,
                                   clock=clock)
            note_late(name, clock, 0.05, rep)
            return rep
        return run

    open_rows = [
        ("open loop, dry-run (host clock only)", open_dry("dry-run")),
        ("open loop, serial -> emulator process", open_emu("open loop")),
        ("open loop, serial -> emulator process, SCHED_FIFO", open_emu("open loop FIFO", rt)),
    ]

    from dma_opt.control.baseline import BaselineController, BaselineSettings
    from dma_opt.control.mpc.controller import HybridMPCOptions
    from dma_opt.hardware.executor import AssignedController, PositionOnlyPlant
    from dma_opt.sim import Plant, run_loop
    from dma_opt.studies.mpc_study import default_settings, make_mpc

    TAU = 0.006  # s: `dma-opt run`'s default write time for the MPC (0.6 of the period)

    def baseline():
        return BaselineController((CHAIN,), LOAD, BaselineSettings(reference=0.09,
                                                                   control_period=DT))

    def mpc_for(latency: float, time_limit: float = 0.005):
        return make_mpc((CHAIN,), LOAD, default_settings(0.09, horizon=10,
                                                         time_limit=time_limit),
                        HybridMPCOptions(control_period=DT, latency=latency))

    # built (and their kernels warmed) before the runs
    mpc_before = mpc_for(0.0)
    mpc_after = mpc_for(TAU)
    mpc_fifo = mpc_for(TAU)
    solve: dict[str, list[float]] = {}
    gaps: dict[str, list[float]] = {}
    band: dict[str, list[np.ndarray]] = {}  # positions over the second half of each run
    counts: dict[str, list[int]] = {}

    def closed(key, mpc=None, prio=None, latency=None):
        def run():
            emu = EmulatorProcess("--x0", "0.095", *(() if prio is None else emu_prio))
            ctl = None
            if mpc is not None:  # under SCHED_FIFO the controller's process is too
                ctl = IsolatedController(mpc, realtime_priority=None if prio is None
                                         else max(1, prio - 1))
            clock = RecordingClock()
            try:
                run = run_on_device(
                    SerialBackend(emu.port, CHAIN, ack_timeout=args.ack_timeout), (CHAIN,),
                    baseline() if ctl is None else ctl, args.closed_seconds / R,
                    control_period=DT, fallback=None if ctl is None else baseline(),
                    deadline=None if ctl is None or latency is not None else 0.005,
                    realtime_priority=prio, clock=clock, command_latency=latency)
            finally:
                emu.close()
                if ctl is not None:
                    ctl.close()
            note_late(key, clock, 0.01, run, latency)
            c = counts.setdefault(key, [0, 0, 0])
            c[0] += len(run.fell_back)
            c[1] += len(run.from_plan)
            c[2] += len(run.steps)
            band.setdefault(key, []).append(run.x[run.t >= 0.5 * run.t[-1]])
            if ctl is not None:
                recs = [r for r in ctl.infos if r is not None]
                solve.setdefault(key, []).extend(r.solve_time_s * 1e3 for r in recs)
                gaps.setdefault(key, []).extend(r.gap for r in recs if math.isfinite(r.gap))
            return run
        return run

    def simulated(key, latency):
        """The same MPC on the exact simulator: position only, the same write latency, its
        search limited to 3 ms (about what the device's deadline leaves it)."""
        def run():
            mpc = mpc_for(latency, time_limit=0.003)
            plant = PositionOnlyPlant(Plant(CHAIN, LOAD, 0.095, 0.0),
                                      command_latency=latency or None, control_period=DT)
            tr = run_loop(plant, AssignedController(mpc, (CHAIN,), DT), args.closed_seconds / R,
                          control_period=DT, measure_velocity=False)
            x = np.array([st.x for st in tr.steps])
            t = np.array([st.t for st in tr.steps])
            band.setdefault(key, []).append(x[t >= 0.5 * t[-1]])
        return run

    closed_rows = [
        (("closed loop, MPC, pattern written on answer (3-10 ms after the measurement, not "
          "told) -> emulator process"), "on answer", closed("on answer", mpc_before)),
        (("closed loop, MPC, pattern written 6 ms after its instant, MPC told -> emulator "
          "process"), "fixed 6 ms", closed("fixed 6 ms", mpc_after, latency=TAU)),
        ("closed loop, MPC, written 6 ms after its instant (as above), SCHED_FIFO",
         "fixed 6 ms, SCHED_FIFO", closed("fixed 6 ms, SCHED_FIFO", mpc_fifo, prio=rt,
                                          latency=TAU)),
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
    for _ in range(R):  # the simulator's loops (no timing: after the device runs)
        simulated("sim, no latency", 0.0)()
        simulated("sim, 6 ms", TAU)()
    baseline_sim = []
    for _ in range(R):
        tr = run_loop(PositionOnlyPlant(Plant(CHAIN, LOAD, 0.095, 0.0)), baseline(),
                      args.closed_seconds / R, control_period=DT, measure_velocity=False)
        x = np.array([st.x for st in tr.steps])
        t = np.array([st.t for st in tr.steps])
        baseline_sim.append(x[t >= 0.5 * t[-1]])
    band["sim, baseline"] = baseline_sim
    load1 = os.getloadavg()
    cpu = sampler.stop()
    emit("")
    emit("Position over the second half of each run (mm; reference 90 mm; pooled over the "
         "runs), on the emulator and, for the same controller, on the exact simulator:")
    emit("")
    emit("| loop | min | max | mean | standard deviation |")
    emit("|---|---|---|---|---|")
    for key, label in (("on answer", "MPC written on answer -> emulator"),
                       ("sim, no latency", "MPC on the simulator, no latency"),
                       ("fixed 6 ms", "MPC written at 6 ms, told -> emulator"),
                       ("fixed 6 ms, SCHED_FIFO", "the same, SCHED_FIFO"),
                       ("sim, 6 ms", "MPC on the simulator, written at 6 ms, told"),
                       ("baseline", "baseline -> emulator"),
                       ("sim, baseline", "baseline on the simulator")):
        if key not in band:
            continue
        x = np.concatenate(band[key]) * 1e3
        emit(f"| {label} | {x.min():.2f} | {x.max():.2f} | {x.mean():.2f} | {x.std():.3f} |")
    emit("")
    for key, label in (("on answer", "MPC written on answer"), ("fixed 6 ms",
                                                                "MPC written at 6 ms"),
                       ("fixed 6 ms, SCHED_FIFO", "MPC written at 6 ms, SCHED_FIFO"),
                       ("baseline", "baseline controller")):
        if key not in counts:
            continue
        c = counts[key]
        text = (f"{label}: {c[0]} of {c[2]} steps fell back to the baseline, {c[1]} applied "
                f"the MPC's earlier plan")
        if solve.get(key):
            a = np.array(solve[key])
            g = np.array(gaps[key]) if gaps.get(key) else np.array([np.nan])
            text += (f"; solve time median {np.median(a):.2f} ms, p99 {np.percentile(a, 99):.2f}"
                     f" ms, max {a.max():.2f} ms over {a.size} answers (late ones too); gap "
                     f"median {np.median(g):.2g}, p99 {np.percentile(g, 99):.2g}")
        emit(text + ".")
    emit("")
    emit(_steal_report(cpu, windows, sampler.hz))
    emit(f"Load average at the end: {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f}.")
    out = Path(args.out)
    from dma_opt.io import write_text_atomic

    write_text_atomic(out, "\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
