"""Benchmark: where the open loop's lateness tail to the emulator process comes from.

Run:  .venv/bin/python benchmarks/bench_hardware_tail.py [--seconds 10] [--rounds 3] [--seed 1]
      [--out results/hardware/bench_hardware_tail.md]

Open-loop playback at 100 Hz (the schedule of ``bench_hardware.py``) through pyserial over a
pseudo-terminal to a device in another process, in variants that differ from "emulator process"
(the device as ``dma-opt emulator`` runs it: its serving thread polls every 2 ms at most, its
plant thread integrates the exact plant every 1 ms, both with a 0.1 ms fair-scheduler slice and a
0.5 ms interpreter switch interval) in one thing at a time:

* ``dry-run``: no device at all (the host's wait and clock alone);
* ``echo device``: a device process that answers every request at once and does nothing else
  (no plant, no watchdog): the pseudo-terminal and the host's serial path alone;
* ``plant tick 10 ms``: the emulator's plant thread wakes up ten times less often;
* ``no slice``: the emulator's threads without the short fair-scheduler slice;
* ``emulator SCHED_FIFO``: the emulator process under the real-time policy (the host not);
* ``host SCHED_FIFO``: the host loop under the real-time policy (the emulator not);
* ``both SCHED_FIFO``.

Lateness = send time minus planned time of each SET_PATTERN on the host's clock; ack = write
sent to acknowledged.  Every variant runs ``--rounds`` times for ``--seconds`` s, in a shuffled
(seeded) order each round, and its rows are pooled, so a change of the machine's load falls on
every variant alike.  The device process also reports its CPU time per second of the run.  The
table header prints the load average.
"""

from __future__ import annotations

import argparse
import os
import platform
import random
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from dma_opt.errors import DmaOptError
from dma_opt.hardware.backends import DryRunBackend, SerialBackend
from dma_opt.hardware.executor import execute_schedule

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_hardware import CHAIN, DT, LOAD, _schedule


# --- the device side (run as a subprocess of this script) ---------------------------------------
def _serve_echo() -> None:
    """Answer every request at once: STATUS to HELLO, ACK to everything else."""
    import tty

    from dma_opt.hardware.protocol import PROTOCOL_VERSION, FrameReader, MsgType, encode_frame
    from dma_opt.hardware.schedule import pack_masks

    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    print(os.ttyname(slave), flush=True)
    shape = (1, CHAIN.n_units, CHAIN.max_motor_units)
    reader = FrameReader(-(-int(np.prod(shape)) // 8))
    t0 = time.monotonic()
    stop = {"flag": False}
    signal.signal(signal.SIGTERM, lambda *a: stop.update(flag=True))
    while not stop["flag"]:
        r, _, _ = select.select([master], [], [], 0.05)
        if not r:
            continue
        try:
            data = os.read(master, 4096)
        except OSError:
            continue
        for m in reader.feed(data):
            us = int((time.monotonic() - t0) * 1e6)
            if m.type is MsgType.HELLO:
                out = encode_frame(MsgType.STATUS, m.seq, version=PROTOCOL_VERSION,
                                   chains=shape[0], units=shape[1], motor_units=shape[2],
                                   watchdog_ms=100, flags=0, device_time_us=us,
                                   failed=pack_masks(np.zeros(shape, dtype=bool)))
            else:
                out = encode_frame(MsgType.ACK, m.seq, acked_seq=m.seq, acked_type=int(m.type),
                                   device_time_us=us, flags=0, position=float("nan"))
            os.write(master, out)
    os.close(slave)
    os.close(master)


def _serve_emulator(plant_tick: float, latency_slice: bool, fifo: int | None) -> None:
    """The emulator as ``dma-opt emulator`` runs it, with the given plant tick, slice, policy."""
    from dma_opt.hardware.emulator import DeviceEmulator
    from dma_opt.hardware.executor import set_latency_slice, set_realtime_priority

    emu = DeviceEmulator(CHAIN, LOAD, 0.095, plant_tick=plant_tick)
    if fifo is not None:
        set_realtime_priority(fifo)
    elif latency_slice:
        set_latency_slice(1e-4)
    sys.setswitchinterval(0.0005)
    stop = {"flag": False}
    signal.signal(signal.SIGTERM, lambda *a: stop.update(flag=True))
    print(emu.start(), flush=True)
    while not stop["flag"]:
        time.sleep(0.05)
    emu.stop()


class Device:
    """This script in device mode in a subprocess; its port; its CPU seconds when closed."""

    def __init__(self, *extra: str) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1] / "src") + os.pathsep + \
            env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen([sys.executable, __file__, "--device", *extra],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=env)
        self.port = self.proc.stdout.readline().strip()
        if not self.port.startswith("/dev/"):
            raise RuntimeError(f"device did not start: {self.proc.stderr.read()}")
        self.cpu = 0.0
        self._cpu0 = self._cpu_seconds()  # after its start-up: only the run is counted

    def _cpu_seconds(self) -> float:
        with open(f"/proc/{self.proc.pid}/stat") as f:  # utime + stime, clock ticks
            parts = f.read().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")

    def close(self) -> None:
        self.cpu = self._cpu_seconds() - self._cpu0
        self.proc.send_signal(signal.SIGTERM)
        self.proc.communicate(timeout=30)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each run in s")
    ap.add_argument("--rounds", type=int, default=3, help="runs per variant (shuffled order)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the shuffles")
    ap.add_argument("--realtime-priority", type=int, default=10,
                    help="SCHED_FIFO priority of the host (the emulator gets 5 less)")
    ap.add_argument("--out", default="results/hardware/bench_hardware_tail.md")
    ap.add_argument("--device", choices=["echo", "emulator"], default=None,
                    help=argparse.SUPPRESS)  # device mode (a subprocess of this script)
    ap.add_argument("--plant-tick", type=float, default=0.001, help=argparse.SUPPRESS)
    ap.add_argument("--no-slice", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--fifo", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.device == "echo":
        _serve_echo()
        return 0
    if args.device == "emulator":
        _serve_emulator(args.plant_tick, not args.no_slice, args.fifo)
        return 0
    rt = args.realtime_priority
    sched = _schedule(args.seconds)
    emu_fifo = ("--fifo", str(max(1, rt - 5)))

    def serial(device: tuple[str, ...], host_prio: int | None = None):
        def run():
            dev = Device(*device)
            try:
                rep = execute_schedule(sched, SerialBackend(dev.port, CHAIN, ack_timeout=0.02),
                                       realtime_priority=host_prio)
            finally:
                dev.close()
            return rep, dev.cpu / args.seconds
        return run

    def dry():
        return execute_schedule(sched, DryRunBackend(CHAIN)), None

    emulator = ("emulator",)
    variants = [
        ("dry-run (no device)", dry),
        ("echo device process (answers at once, nothing else)", serial(("echo",))),
        ("emulator process (as dma-opt emulator)", serial(emulator)),
        ("emulator process, plant tick 10 ms", serial((*emulator, "--plant-tick", "0.01"))),
        ("emulator process, no slice request", serial((*emulator, "--no-slice"))),
        ("emulator process under SCHED_FIFO (host not)", serial((*emulator, *emu_fifo))),
        ("emulator process, host under SCHED_FIFO", serial(emulator, rt)),
        ("emulator process, both under SCHED_FIFO", serial((*emulator, *emu_fifo), rt)),
    ]
    load0 = os.getloadavg()
    rng = random.Random(args.seed)
    got: dict[str, list] = {name: [] for name, _ in variants}
    failed: dict[str, str] = {}
    loads = []
    for _ in range(max(1, args.rounds)):
        order = list(variants)
        rng.shuffle(order)
        for name, fn in order:
            try:
                got[name].append(fn())
            except DmaOptError as exc:
                failed[name] = str(exc).splitlines()[0]
        loads.append(os.getloadavg()[0])
    load1 = os.getloadavg()
    lines = [
        "# Open loop at 100 Hz to a device process: where the lateness tail comes from",
        "",
        (f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python "
         f"{platform.python_version()}; load average at start {load0[0]:.2f} / {load0[1]:.2f} / "
         f"{load0[2]:.2f}, after each round {', '.join(f'{v:.2f}' for v in loads)}, at the end "
         f"{load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f} (1 / 5 / 15 min)."),
        (f"Regenerate: `.venv/bin/python benchmarks/bench_hardware_tail.py --seconds "
         f"{args.seconds:g} --rounds {args.rounds} --seed {args.seed}` (about "
         f"{len(variants) * args.rounds * (args.seconds + 1.5):.0f} s)."),
        "",
        (f"Lateness = send time - planned time, ms; each row pools {args.rounds} runs of "
         f"{round(args.seconds / DT)} steps, run in a shuffled order with the other rows. "
         "'> 1 ms': steps more than 1 ms late. 'device CPU': the device process's CPU time per "
         "second of the run. SCHED_FIFO: host at priority "
         f"{rt}, emulator at {max(1, rt - 5)}."),
        "",
        ("| variant | steps | median | p90 | p99 | p99.9 | max | > 1 ms | ack median | ack p99 | "
         "device CPU |"),
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, _ in variants:
        if name in failed:
            lines.append(f"| {name} | failed: {failed[name]} | | | | | | | | | |")
            continue
        rows = [r for rep, _ in got[name] for r in rep.rows]
        late = np.array([r["lateness_s"] for r in rows]) * 1e3
        ack = np.array([r["ack_s"] for r in rows]) * 1e3
        cpu = [c for _, c in got[name] if c is not None]
        q = np.percentile(late, [50, 90, 99, 99.9])
        lines.append(
            f"| {name} | {late.size} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} | {q[3]:.3f} | "
            f"{late.max():.3f} | {int((late > 1.0).sum())} | {np.median(ack):.3f} | "
            f"{np.percentile(ack, 99):.3f} | "
            f"{f'{100 * np.mean(cpu):.0f} %' if cpu else '-'} |")
    text = "\n".join(lines) + "\n"
    print(text)
    from dma_opt.io import write_text_atomic

    write_text_atomic(Path(args.out), text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
