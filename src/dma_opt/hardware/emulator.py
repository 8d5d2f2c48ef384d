"""A device emulator: speaks the wire protocol over a pseudo-terminal and drives the exact plant.

:class:`DeviceEmulator` opens a pseudo-terminal pair (``os.openpty``); the host opens the slave
side (:attr:`DeviceEmulator.port`, e.g. ``/dev/pts/7``) with pyserial exactly as it would a USB
serial device.  One thread serves the master side: it decodes frames, drives the solenoid outputs,
answers, and runs the watchdog.  The solenoid outputs drive an exact
:class:`~dma_opt.sim.plant.Plant` (with its switching delays and pull-outs), whose position is
the device's position sensor.

Clocks:

* ``lockstep=False`` (real time): the device time is the monotonic clock since :meth:`start`;
  the load is held at ``x0`` until the first SET_PATTERN or MEASURE, and from then on the plant
  runs in real time (a command acts when it arrives);
* ``lockstep=True``: the plant's time is the ``t_us`` carried by SET_PATTERN and MEASURE frames,
  so a closed loop through the emulator is the same loop as on the simulator, bit for bit up to
  the microsecond rounding of ``t_us`` (tests use this).  The watchdog still runs in real time.

Answer first, simulate after (real time).  The serving thread never integrates the plant: it
decodes a frame, changes the outputs, answers, and hands the new outputs with their time of
arrival to a second thread, which integrates the exact plant up to each command's time, applies
it, and keeps integrating to the present every ``plant_tick`` s.  The position a MEASURE reports
is that thread's latest sample (one tick plus one integration old, typically about a
millisecond), as a sensor sampled by a device's own loop would be.  So an acknowledgement waits
for decoding, one CRC and the interpreter lock only -- not for the plant: in the ``dma-opt
emulator`` process (which sets the interpreter's switch interval to 0.5 ms) about a
millisecond however long the integration takes (tested with injected plant work,
:attr:`EmulatorFaults.plant_work`).  In lockstep the plant is integrated to ``t_us`` before the
answer (the answer carries the position at ``t_us``).

Watchdog: armed while any solenoid is on; when no valid frame arrives for ``watchdog_timeout`` s
while armed, every solenoid is switched off, the WATCHDOG flag latches and a FAULT frame is sent; SET_PATTERN
is refused (NACK LATCHED) until RESET.  ESTOP likewise latches until RESET.

Faults to inject (:class:`EmulatorFaults` and the methods :meth:`DeviceEmulator.mute`,
:meth:`DeviceEmulator.fail_motor_unit`): drop every n-th received frame, corrupt every n-th
reply, delay every reply, stop answering after n frames (commands are still obeyed), extra work in every
integration of the plant (a slow simulation), or a motor unit that fails (held off, FAULT sent,
masks naming it refused).
"""

from __future__ import annotations

import collections
import math
import os
import select
import threading
import time
import tty
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Self

import numpy as np

from dma_opt.errors import ParameterError
from dma_opt.hardware.protocol import (
    PROTOCOL_VERSION,
    FaultCode,
    Flag,
    FrameReader,
    Message,
    MsgType,
    NackReason,
    encode_frame,
    mask_bytes,
)
from dma_opt.hardware.schedule import pack_masks, unpack_masks
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load

__all__ = ["DeviceEmulator", "EmulatorFaults", "OutputChange"]


@dataclass(frozen=True)
class EmulatorFaults:
    """Faults the emulator injects.

    Attributes
    ----------
    drop_rx_every : int
        Drop every n-th valid received frame before acting on it (0: never).
    corrupt_tx_every : int
        Flip a byte of every n-th reply (0: never); the host must see a CRC error.
    delay_tx : float
        Delay every reply by this many seconds.
    mute_after : int or None
        Stop sending anything after this many received frames (still obeying commands).
    plant_work : float
        Seconds of extra computation (holding the interpreter lock, like a slow integration)
        in every integration of the plant.
    """

    drop_rx_every: int = 0
    corrupt_tx_every: int = 0
    delay_tx: float = 0.0
    mute_after: int | None = None
    plant_work: float = 0.0

    def __post_init__(self) -> None:
        for name in ("drop_rx_every", "corrupt_tx_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 0:
                raise ParameterError(f"{name} must be an integer >= 0 but is {v!r}")
        for name in ("delay_tx", "plant_work"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"{name} must be a finite time >= 0 (s) but is {v!r}")
        if self.mute_after is not None and (int(self.mute_after) != self.mute_after
                                            or self.mute_after < 0):
            raise ParameterError(f"mute_after must be an integer >= 0 or None but is "
                                 f"{self.mute_after!r}")


@dataclass(frozen=True)
class OutputChange:
    """One change of the solenoid outputs, as the device saw it.

    Attributes
    ----------
    device_time : float
        Device time in s.
    masks : ndarray of bool, shape (C, P, N)
        The outputs after the change.
    cause : str
        ``"set_pattern"``, ``"all_off"``, ``"estop"``, ``"watchdog"``, ``"fault"``, ``"stop"``.
    """

    device_time: float
    masks: np.ndarray = field(repr=False)
    cause: str = ""


class DeviceEmulator:
    """An emulated solenoid driver with a position sensor on a pseudo-terminal.

    Parameters
    ----------
    chains : Chain or sequence of Chain
        The actuator (failed motor units are refused like a device's dead coils).
    load : ReturnSpringLoad or AntagonisticLoad
        The load.
    x0, v0 : float
        Initial state of the load (m, m/s).
    disturbance : float
        Constant disturbance force (N).
    switch_on_time, switch_off_time : float
        Solenoid delays of the emulated plant (s).
    watchdog_timeout : float
        Seconds without a valid frame after which every solenoid goes off (> 0).
    lockstep : bool
        Take the plant's time from the frames (see the module docstring).
    faults : EmulatorFaults, optional
        Faults to inject.
    sensor : bool
        Report the position (else NaN: a driver without a sensor).
    plant_tick : float
        Real time: seconds between two integrations of the plant to the present (> 0).
    """

    def __init__(
        self,
        chains: Chain | Sequence[Chain],
        load: Load,
        x0: float,
        v0: float = 0.0,
        *,
        disturbance: float = 0.0,
        switch_on_time: float = 0.030,
        switch_off_time: float = 0.015,
        watchdog_timeout: float = 0.1,
        lockstep: bool = False,
        faults: EmulatorFaults | None = None,
        sensor: bool = True,
        plant_tick: float = 0.001,
    ) -> None:
        from dma_opt.sim.plant import Plant

        self.chains = (chains,) if isinstance(chains, Chain) else tuple(chains)
        if not (math.isfinite(watchdog_timeout) and watchdog_timeout > 0):
            raise ParameterError(f"watchdog_timeout must be a finite time > 0 (s) but is {watchdog_timeout!r}")
        self.watchdog_timeout = float(watchdog_timeout)
        if not (math.isfinite(plant_tick) and plant_tick > 0):
            raise ParameterError(f"plant_tick must be > 0 (s) but is {plant_tick!r}")
        self.plant_tick = float(plant_tick)
        self.lockstep = bool(lockstep)
        self.faults = faults or EmulatorFaults()
        self.sensor = bool(sensor)
        self.plant = Plant(self.chains if len(self.chains) > 1 else self.chains[0], load, x0, v0,
                           disturbance=disturbance, switch_on_time=switch_on_time,
                           switch_off_time=switch_off_time)
        C = len(self.chains)
        self.P = max(c.n_units for c in self.chains)
        self.N = max(c.max_motor_units for c in self.chains)
        self.shape = (C, self.P, self.N)
        self.n_mask_bytes = mask_bytes(*self.shape)
        self.valid = np.zeros(self.shape, dtype=bool)
        self.failed = np.zeros(self.shape, dtype=bool)
        for c, ch in enumerate(self.chains):
            for i, u in enumerate(ch.units):
                self.valid[c, i, : u.n_motor_units] = True
                self.failed[c, i, : u.n_motor_units] = u.failed_mask
        self.outputs = np.zeros(self.shape, dtype=bool)
        self.history: list[OutputChange] = []
        self.flags = 0
        self.rx_frames = 0
        self.tx_frames = 0
        self.watchdog_trips = 0
        self.last_rx_time: float | None = None
        self.error: BaseException | None = None
        self._lock = threading.Lock()  # the device's state: outputs, flags, history, failures
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # real time: the plant thread's inbox (output changes with their device time), its lock
        # (held while integrating; the serving thread never takes it) and its latest sample
        self._plant_thread: threading.Thread | None = None
        self._plant_lock = threading.Lock()
        self._inbox_lock = threading.Lock()
        self._plant_inbox: collections.deque[tuple[float, tuple[np.ndarray, ...]]] = \
            collections.deque()
        self._plant_wake = threading.Event()
        # (device time, position, velocity), replaced whole
        self._sample: tuple[float | None, float, float] = (None, float(self.plant.x), 0.0)
        self._master: int | None = None
        self._slave: int | None = None
        self._port = ""
        self._t0 = 0.0
        self._origin: float | None = None
        self._reader = FrameReader(self.n_mask_bytes)
        self._tx_queue: list[tuple[float, bytes]] = []
        self._tx_count = 0
        self._dev_seq = 0
        self._last_req: tuple[int, int] | None = None
        self._last_reply = b""
        self._muted = False
        self._pending_failures: list[tuple[int, int, int]] = []
        self._timed_failures: list[tuple[float, int, int, int]] = []  # (run time, c, i, j)
        #: Motor units failed during the run, in order: (chain, unit, motor unit, device time).
        self.failures_applied: list[tuple[int, int, int, float]] = []

    # --- lifecycle ------------------------------------------------------------------------------
    @property
    def port(self) -> str:
        """The serial port name the host opens (after :meth:`start`)."""
        return self._port

    def start(self) -> str:
        """Open the pseudo-terminal and start serving it; returns :attr:`port`."""
        if self._thread is not None:
            return self._port
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._port = os.ttyname(slave)
        self._t0 = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name=f"dma-emulator {self._port}",
                                        daemon=True)
        if not self.lockstep:
            self._plant_thread = threading.Thread(target=self._integrate,
                                                  name=f"dma-emulator plant {self._port}",
                                                  daemon=True)
            self._plant_thread.start()
        self._thread.start()
        return self._port

    def stop(self) -> None:
        """Switch every output off, stop the thread (joined) and close the pseudo-terminal."""
        self._stop.set()
        self._plant_wake.set()
        for th in (self._thread, self._plant_thread):
            if th is not None:
                th.join(timeout=5.0)
        self._thread = self._plant_thread = None
        with self._lock:
            if self.outputs.any():
                self._drive(np.zeros(self.shape, dtype=bool), "stop")
        if not self.lockstep and self.error is None:
            try:  # the plant thread is gone: the last changes reach the plant too
                self._plant_pass()
            except Exception as exc:  # noqa: BLE001 - reported, the outputs are already off
                self.error = exc
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- observation and fault injection (any thread) ------------------------------------------
    def device_time(self) -> float:
        """Seconds since :meth:`start`."""
        return time.monotonic() - self._t0

    def run_time(self) -> float | None:
        """Seconds since the first SET_PATTERN or MEASURE (None before it)."""
        origin = self._origin
        return None if origin is None else self._now() - origin

    def snapshot(self) -> tuple[np.ndarray, int, list[OutputChange]]:
        """The outputs, the flags and a copy of the history, consistently."""
        with self._lock:
            return self.outputs.copy(), self.flags, list(self.history)

    def mute(self, on: bool = True) -> None:
        """Stop (or resume) answering; commands are still obeyed.

        Parameters
        ----------
        on : bool
            True: stop answering; False: answer again.
        """
        self._muted = bool(on)

    def fail_motor_unit(self, chain: int, unit: int, motor_unit: int) -> None:
        """Make a motor unit fail now: held off, FAULT sent, later masks naming it refused.

        Parameters
        ----------
        chain, unit, motor_unit : int
            Which motor unit fails.
        """
        if not self.valid[chain, unit, motor_unit]:
            raise ParameterError(f"chain {chain} unit {unit} has no motor unit {motor_unit}")
        with self._lock:
            self._pending_failures.append((chain, unit, motor_unit))

    def fail_motor_unit_at(self, after: float, chain: int, unit: int, motor_unit: int) -> None:
        """Make a motor unit fail ``after`` s after the first SET_PATTERN or MEASURE
        (:meth:`run_time`): the serving thread applies it before it handles the first frame
        that arrives at or after that time (or in its first pass after it, at most a couple of
        milliseconds later), so a frame planned after that time always finds it failed, however
        busy the machine.

        Parameters
        ----------
        after : float
            Seconds after the first command (>= 0).
        chain, unit, motor_unit : int
            Which motor unit fails.
        """
        if not (math.isfinite(after) and after >= 0):
            raise ParameterError(f"after must be >= 0 (s) but is {after!r}")
        if not self.valid[chain, unit, motor_unit]:
            raise ParameterError(f"chain {chain} unit {unit} has no motor unit {motor_unit}")
        with self._lock:
            self._timed_failures.append((float(after), chain, unit, motor_unit))
            self._timed_failures.sort()

    # --- the device ------------------------------------------------------------------------------
    def _now(self) -> float:
        return time.monotonic() - self._t0

    def _advance_plant(self, t_plant: float | None) -> None:
        """Lockstep only: integrate the plant to the frame's time ``t_plant`` (s)."""
        if self.lockstep and t_plant is not None and t_plant > self.plant.t:
            self.plant.advance(t_plant)

    def _position(self) -> float:
        """The sensor, sampled now: lockstep, the plant's position; real time, the plant
        thread's latest sample carried to now with its velocity (it is at most a plant tick
        old: without this the position read was on average half a tick, 0.5 ms, in the
        past, a latency the host's controller is not told of)."""
        if not self.sensor:
            return math.nan
        if self.lockstep:
            return float(self.plant.x)
        t_s, x, v = self._sample
        return x if t_s is None else x + v * max(0.0, self._now() - t_s)

    def _drive(self, masks: np.ndarray, cause: str) -> None:
        """Set the outputs (caller holds the lock); the plant gets them now (lockstep, after
        the caller advanced it) or from the plant thread at this device time (real time)."""
        masks = masks & self.valid & ~self.failed
        if np.array_equal(masks, self.outputs):
            return
        self.outputs = masks.copy()
        pats = tuple(masks[c, : ch.n_units, : ch.max_motor_units].copy()
                     for c, ch in enumerate(self.chains))
        if self.lockstep:
            now = self._now()
            self.plant.command(pats if len(pats) > 1 else pats[0], "device outputs")
        else:
            with self._inbox_lock:  # stamped and posted at once: the plant never passes it
                now = self._now()
                self._plant_inbox.append((now, pats))
            self._plant_wake.set()
        if masks.any():
            self.flags |= Flag.ENERGISED
        else:
            self.flags &= ~Flag.ENERGISED
        self.history.append(OutputChange(now, masks.copy(), cause))

    def _integrate(self) -> None:
        """Real time: the plant thread (module docstring)."""
        try:
            while not self._stop.is_set():
                self._plant_wake.wait(self.plant_tick)
                self._plant_wake.clear()
                self._plant_pass()
        except BaseException as exc:  # noqa: BLE001 - the device fails safe, then reports
            self.error = exc
            with self._lock:
                self.outputs[:] = False
                self.flags &= ~Flag.ENERGISED
                self.history.append(OutputChange(self._now(), self.outputs.copy(), "fault"))
            self._stop.set()

    def _plant_pass(self) -> None:
        """Apply the output changes posted so far at their times, then integrate to now."""
        origin = self._origin
        if origin is None:
            return
        with self._inbox_lock:  # every change stamped before `now` is in the inbox
            now = self._now()
            todo = list(self._plant_inbox)
            self._plant_inbox.clear()
        with self._plant_lock:
            plant = self.plant
            for t_cmd, pats in todo:
                tp = t_cmd - origin
                if tp > plant.t:
                    plant.advance(tp)
                plant.command(pats if len(pats) > 1 else pats[0], "device outputs")
            if now - origin > plant.t:
                plant.advance(now - origin)
            if self.faults.plant_work:
                end = time.perf_counter() + self.faults.plant_work
                while time.perf_counter() < end:  # a slow integration, holding the GIL
                    pass
            self._sample = (origin + plant.t, float(plant.x), float(plant.v))

    def _send(self, frame: bytes) -> None:
        f = self.faults
        if self._muted or (f.mute_after is not None and self.rx_frames > f.mute_after):
            return
        self._tx_count += 1
        if f.corrupt_tx_every and self._tx_count % f.corrupt_tx_every == 0 and len(frame) > 2:
            b = bytearray(frame)
            b[len(b) // 2] ^= 0x5A if b[len(b) // 2] ^ 0x5A else 0xA5  # never make a 0x00
            frame = bytes(b)
        self._tx_queue.append((self._now() + f.delay_tx, frame))

    def _next_seq(self) -> int:
        self._dev_seq = (self._dev_seq + 1) & 0xFFFF
        return self._dev_seq

    def _ack(self, msg: Message) -> bytes:
        return encode_frame(MsgType.ACK, msg.seq, acked_seq=msg.seq, acked_type=int(msg.type),
                            device_time_us=int(self._now() * 1e6), flags=self.flags,
                            position=self._position())

    def _nack(self, msg: Message, reason: NackReason) -> bytes:
        return encode_frame(MsgType.NACK, msg.seq, acked_seq=msg.seq, acked_type=int(msg.type),
                            reason=int(reason), device_time_us=int(self._now() * 1e6))

    def _fault(self, code: FaultCode, c: int = 0, i: int = 0, j: int = 0) -> None:
        self._send(encode_frame(MsgType.FAULT, self._next_seq(), code=int(code), chain=c, unit=i,
                                motor_unit=j, device_time_us=int(self._now() * 1e6)))

    def _handle(self, msg: Message) -> None:
        self.rx_frames += 1
        f = self.faults
        if f.drop_rx_every and self.rx_frames % f.drop_rx_every == 0:
            return  # lost on the wire: it does not feed the watchdog either
        self.last_rx_time = self._now()
        key = (msg.seq, int(msg.type))
        if key == self._last_req and msg.type is not MsgType.HELLO:
            self._send(self._last_reply)  # a retransmission: answer again, do not act again
            return
        t = msg.type
        reply: bytes
        if t is MsgType.HELLO:
            reply = encode_frame(MsgType.STATUS, msg.seq, version=PROTOCOL_VERSION,
                                 chains=self.shape[0], units=self.P, motor_units=self.N,
                                 watchdog_ms=round(self.watchdog_timeout * 1e3),
                                 flags=self.flags, device_time_us=int(self._now() * 1e6),
                                 failed=pack_masks(self.failed))
        elif t is MsgType.SET_PATTERN:
            if self._origin is None:
                self._origin = self._now()
            self._advance_plant(msg["t_us"] * 1e-6)
            if self.flags & (Flag.ESTOP | Flag.WATCHDOG):
                reply = self._nack(msg, NackReason.LATCHED)
            else:
                try:
                    m = unpack_masks(msg["mask"], self.shape)
                except ValueError:
                    m = None
                if m is None or (m & ~(self.valid & ~self.failed)).any():
                    reply = self._nack(msg, NackReason.BAD_MASK)
                else:
                    self._drive(m, "set_pattern")
                    reply = self._ack(msg)
        elif t is MsgType.MEASURE:
            if self._origin is None:
                self._origin = self._now()
            self._advance_plant(msg["t_us"] * 1e-6)
            reply = self._ack(msg)
        elif t is MsgType.HEARTBEAT:
            reply = self._ack(msg)
        elif t in (MsgType.ESTOP, MsgType.ALL_OFF):
            if t is MsgType.ESTOP:
                self.flags |= Flag.ESTOP
            self._drive(np.zeros(self.shape, dtype=bool), "estop" if t is MsgType.ESTOP
                        else "all_off")
            reply = self._ack(msg)
        elif t is MsgType.RESET:
            self.flags &= ~(Flag.ESTOP | Flag.WATCHDOG)
            reply = self._ack(msg)
        else:
            reply = self._nack(msg, NackReason.UNKNOWN_TYPE)
        self._last_req = key
        self._last_reply = reply
        self._send(reply)

    def _serve(self) -> None:
        master = self._master
        if master is None:  # not started
            return
        try:
            while not self._stop.is_set():
                now = self._now()
                timeout = 0.002
                if self._tx_queue:
                    timeout = max(0.0, min(timeout, min(d for d, _ in self._tx_queue) - now))
                r, _, _ = select.select([master], [], [], timeout)
                data = b""
                if r:
                    try:
                        data = os.read(master, 4096)
                    except (BlockingIOError, InterruptedError):
                        data = b""
                    except OSError:
                        data = b""
                with self._lock:
                    if self._timed_failures and self._origin is not None:
                        rt = self._now() - self._origin
                        while self._timed_failures and self._timed_failures[0][0] <= rt:
                            _, c, i, j = self._timed_failures.pop(0)
                            self._pending_failures.append((c, i, j))
                    for c, i, j in self._pending_failures:
                        self.failures_applied.append((c, i, j, self._now()))
                        self.failed[c, i, j] = True
                        self.flags |= Flag.FAULT
                        self._drive(self.outputs & ~self.failed, "fault")
                        self._fault(FaultCode.MOTOR_UNIT_FAILED, c, i, j)
                    self._pending_failures.clear()
                    if data:
                        for msg in self._reader.feed(data):
                            self._handle(msg)
                    # the watchdog
                    now = self._now()
                    if (self.last_rx_time is not None and self.outputs.any()
                            and now - self.last_rx_time > self.watchdog_timeout):
                        self.flags |= Flag.WATCHDOG
                        self.watchdog_trips += 1
                        self._drive(np.zeros(self.shape, dtype=bool), "watchdog")
                        self._fault(FaultCode.WATCHDOG)
                    # due replies
                    due = [fr for d, fr in self._tx_queue if d <= now]
                    self._tx_queue = [(d, fr) for d, fr in self._tx_queue if d > now]
                for fr in due:
                    try:
                        os.write(master, fr)
                        self.tx_frames += 1
                    except (BlockingIOError, OSError):
                        pass  # nobody reading: the frame is lost, as on a real link
        except BaseException as exc:  # noqa: BLE001 - the device fails safe, then reports
            self.error = exc
            with self._lock:
                try:
                    self._drive(np.zeros(self.shape, dtype=bool), "fault")
                except Exception:  # noqa: BLE001
                    self.outputs[:] = False
