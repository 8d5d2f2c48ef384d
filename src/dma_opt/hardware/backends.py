"""Device backends behind one interface: ``serial`` (pyserial), ``emulator`` (in process, over a
real pseudo-terminal and the serial path), ``dry-run``, and ``nidaq`` (:mod:`.nidaq`).

Every backend has :meth:`Backend.open` (connect and check the device matches the actuator,
before anything is energised), :meth:`Backend.write` (one step's solenoid state, acknowledged),
:meth:`Backend.measure` (the position now), :meth:`Backend.heartbeat`, :meth:`Backend.all_off`
(every solenoid off; retried, never raises while there is a chance it worked),
:meth:`Backend.emergency_stop` (off and latched on both sides until :meth:`Backend.reset`) and
:meth:`Backend.close`.  A backend may also split :meth:`Backend.write` into ``prepare_write(step,
t, masks)`` (checks and packing) and ``send_prepared(prepared)``: the open-loop executor then
prepares step ``k`` before waiting for its time, so that only the send is left at that time.

The serial host (:class:`SerialBackend`) numbers every request, waits ``ack_timeout`` for the ACK
with that number, retransmits up to ``retries`` times (the device answers a retransmission
without acting twice), and then raises :class:`~dma_opt.hardware.errors.LinkError` (a missed
acknowledgement is a lost link).  A NACK or a FAULT frame raises
:class:`~dma_opt.hardware.errors.DeviceFault`.
"""

from __future__ import annotations

import math
import select
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from dma_opt.errors import ParameterError, require
from dma_opt.hardware.errors import (
    DeviceFault,
    EmergencyStopLatched,
    LinkError,
    MotorUnitFailed,
)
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

__all__ = [
    "Ack",
    "Backend",
    "DeviceInfo",
    "DryRunBackend",
    "EmulatorBackend",
    "MotorUnitFailure",
    "SerialBackend",
    "actuator_shape",
    "check_masks",
    "healthy_mask",
]


def actuator_shape(chains: Chain | Sequence[Chain]) -> tuple[int, int, int]:
    """``(C, P, N)`` of an actuator: chains, units per chain, widest unit's motor units.

    Parameters
    ----------
    chains : Chain or sequence of Chain
        The actuator.
    """
    chs = (chains,) if isinstance(chains, Chain) else tuple(chains)
    return (len(chs), max(c.n_units for c in chs), max(c.max_motor_units for c in chs))


def healthy_mask(chains: Sequence[Chain], shape: tuple[int, int, int]) -> np.ndarray:
    """The motor units that may be energised: ``True`` where a unit has a motor unit that its
    configuration does not list as failed.

    Parameters
    ----------
    chains : sequence of Chain
        The actuator.
    shape : tuple of int
        ``(C, P, N)`` (:func:`actuator_shape`).

    Returns
    -------
    ndarray of bool, shape ``shape``
    """
    ok = np.zeros(shape, dtype=bool)
    for c, ch in enumerate(chains):
        for i, u in enumerate(ch.units):
            ok[c, i, : u.n_motor_units] = ~u.failed_mask
    return ok


def check_masks(step: int, masks: np.ndarray, healthy: np.ndarray,
                failures: Sequence[MotorUnitFailure] = ()) -> np.ndarray:
    """One step's (C, P, N) solenoid state, checked before it is sent: the actuator's shape,
    and no motor unit energised that is failed or missing (``~healthy``).

    Parameters
    ----------
    step : int
        Step index (named in the error).
    masks : array_like of bool, shape (C, P, N)
        The solenoid state.
    healthy : ndarray of bool, shape (C, P, N)
        The motor units that may be energised.
    failures : sequence of MotorUnitFailure
        Motor units reported failed during the run: energising one of them raises
        :class:`MotorUnitFailed` (the executor re-assigns) instead of :class:`DeviceFault`.

    Returns
    -------
    ndarray of bool
        ``masks`` as a boolean array (not copied when it is one).

    Raises
    ------
    ParameterError
        The shape is not ``healthy``'s.
    MotorUnitFailed
        It energises a motor unit in ``failures``.
    DeviceFault
        It energises another failed or missing motor unit.
    """
    m = np.asarray(masks, dtype=bool)
    if m.shape != healthy.shape:
        raise ParameterError(f"masks must have shape {healthy.shape} but have {m.shape}")
    bad = m & ~healthy
    if bad.any():
        named = tuple((g.chain, g.unit, g.motor_unit) for g in failures
                      if bad[g.chain, g.unit, g.motor_unit])
        if named:
            c, i, j = named[0]
            raise MotorUnitFailed(f"step {step}: chain {'AB'[c]} unit {i} motor unit {j} "
                                  "failed during the run; refusing to energise it", named)
        c, i, j = (int(v) for v in np.argwhere(bad)[0])
        raise DeviceFault(f"step {step}: chain {'AB'[c]} unit {i} motor unit {j} is failed or "
                          "missing; refusing to energise it")
    return m


@dataclass(frozen=True)
class Ack:
    """A device's acknowledgement of one request.

    Attributes
    ----------
    device_time : float
        The device clock when it acted, in s.
    position : float
        Position sensor reading in m (NaN: no sensor).
    flags : int
        :class:`~dma_opt.hardware.protocol.Flag` bits.
    sent : float
        Host ``time.perf_counter()`` the request was (last) sent, in s.
    received : float
        Host ``time.perf_counter()`` the acknowledgement arrived, in s.
    retries : int
        Retransmissions needed.
    """

    device_time: float
    position: float
    flags: int = 0
    sent: float = 0.0
    received: float = 0.0
    retries: int = 0


@dataclass(frozen=True)
class MotorUnitFailure:
    """A motor unit the device reported failed during the run (a FAULT MOTOR_UNIT_FAILED).

    Attributes
    ----------
    chain, unit, motor_unit : int
        Which motor unit.
    device_time : float
        The device clock when it failed, in s.
    """

    chain: int
    unit: int
    motor_unit: int
    device_time: float

    def describe(self) -> str:
        """``chain A unit 0 motor unit 2 at device time 1.234567 s``."""
        return (f"chain {'AB'[self.chain]} unit {self.unit} motor unit {self.motor_unit} at "
                f"device time {self.device_time:.6f} s")


@dataclass(frozen=True)
class DeviceInfo:
    """What :meth:`Backend.open` learnt about the device.

    Attributes
    ----------
    name : str
        Backend and port.
    shape : tuple of int
        ``(C, P, N)`` the device drives.
    watchdog_timeout : float or None
        The device's watchdog in s (None: none, e.g. dry run).
    failed : ndarray of bool, shape (C, P, N)
        Motor units the device reports failed.
    """

    name: str
    shape: tuple[int, int, int]
    watchdog_timeout: float | None
    failed: np.ndarray = field(repr=False)


@runtime_checkable
class Backend(Protocol):
    """The interface every device backend implements (module docstring)."""

    name: str

    def open(self) -> DeviceInfo:
        """Connect; check the device matches the actuator; nothing is energised."""

    def write(self, step: int, t: float, masks: np.ndarray) -> Ack:
        """Drive one step's (C, P, N) solenoid state (planned time ``t`` s); acknowledged.

        Parameters
        ----------
        step : int
            Step index.
        t : float
            Planned time of the step, s since the run start.
        masks : ndarray of bool, shape (C, P, N)
            The solenoid state.
        """

    def measure(self, t: float) -> Ack:
        """Read the position at planned time ``t`` (s).

        Parameters
        ----------
        t : float
            Planned time of the reading, s since the run start.
        """

    def heartbeat(self) -> Ack:
        """Keep the device's watchdog fed."""

    def all_off(self) -> None:
        """Every solenoid off (best effort, retried)."""

    def emergency_stop(self) -> None:
        """Every solenoid off and latched until :meth:`reset`."""

    def reset(self) -> None:
        """Clear a latched emergency stop (explicit)."""

    def close(self) -> None:
        """Release the device (after :meth:`all_off`)."""


class SerialBackend:
    """The host end of the wire protocol on a serial port (pyserial).

    Parameters
    ----------
    port : str
        Serial port (``/dev/ttyACM0``, ``COM3``, an emulator's ``/dev/pts/N``).
    chains : Chain or sequence of Chain
        The actuator the device must drive (checked against its STATUS).
    baudrate : int
        Baud rate (ignored by USB CDC devices and pseudo-terminals).
    ack_timeout : float
        Seconds to wait for each acknowledgement (> 0).
    retries : int
        Retransmissions before the link is declared lost (>= 0).
    """

    def __init__(self, port: str, chains: Chain | Sequence[Chain], *, baudrate: int = 115200,
                 ack_timeout: float = 0.02, retries: int = 2) -> None:
        if not (math.isfinite(ack_timeout) and ack_timeout > 0):
            raise ParameterError(f"ack_timeout must be > 0 (s) but is {ack_timeout!r}")
        if isinstance(retries, bool) or int(retries) != retries or retries < 0:
            raise ParameterError(f"retries must be an integer >= 0 but is {retries!r}")
        self.port = str(port)
        self.name = f"serial:{self.port}"
        self.chains = (chains,) if isinstance(chains, Chain) else tuple(chains)
        self.shape = actuator_shape(self.chains)
        self.n_mask_bytes = mask_bytes(*self.shape)
        self._healthy = healthy_mask(self.chains, self.shape)
        self.baudrate = int(baudrate)
        self.ack_timeout = float(ack_timeout)
        self.retries = int(retries)
        self._ser: Any = None
        self._fd: int | None = None
        self._reader = FrameReader(None)
        self._seq = 0
        self.estop_latched = False
        self.faults: list[Message] = []  # safety faults: raised by the next request
        self.motor_unit_failures: list[MotorUnitFailure] = []  # all, in order
        self._new_failures: list[MotorUnitFailure] = []  # not yet taken (take_failures)
        self.retransmissions = 0
        self.watchdog_timeout: float | None = None

    # --- link -------------------------------------------------------------------------------
    def open(self) -> DeviceInfo:
        """Open the port (exclusive), say HELLO and check the STATUS against the actuator.

        Raises
        ------
        LinkError
            The port does not exist, is busy, or the device does not answer.
        DeviceFault
            The device drives another shape, speaks another protocol version, or reports a
            failed motor unit the actuator does not know about, or a latched stop.
        """
        self._connect()
        try:
            self._ser.reset_input_buffer()
            reply = self._request(MsgType.HELLO, {}, want=MsgType.STATUS)
            return self._check_status(reply)
        except BaseException:
            self.close()  # never leave the port open behind a refusal
            raise

    def _connect(self) -> None:
        serial = require("serial", "hardware", "the serial backend")
        try:
            self._ser = serial.Serial(self.port, self.baudrate, timeout=0, write_timeout=1.0,
                                      exclusive=True)
        except serial.SerialException as exc:
            msg = str(exc)
            why = "is busy (open in another program)" if ("busy" in msg.lower()
                                                         or "lock" in msg.lower()) else \
                "cannot be opened (does it exist?)"
            raise LinkError(f"serial port {self.port!r} {why}: {msg}") from None
        try:
            self._fd = int(self._ser.fileno())
        except (AttributeError, OSError, TypeError, ValueError):  # pragma: no cover - Windows
            self._fd = None

    def reset_device(self) -> None:
        """Open the port, send RESET (clears a latched stop or watchdog trip), close it."""
        self._connect()
        try:
            self._request(MsgType.RESET, {})
        finally:
            self.close()

    def _check_status(self, reply: Message) -> DeviceInfo:
        f = reply.fields
        shape = (f["chains"], f["units"], f["motor_units"])
        if f["version"] != PROTOCOL_VERSION:
            self.close()
            raise DeviceFault(f"device on {self.port} speaks protocol version {f['version']} but "
                              f"this host speaks {PROTOCOL_VERSION}")
        if shape != self.shape:
            self.close()
            raise DeviceFault(f"device on {self.port} drives (chains, units, motor units) = "
                              f"{shape} but the actuator has {self.shape}")
        failed = unpack_masks(f["failed"], shape)
        unknown = failed & self._healthy
        if unknown.any():
            c, i, j = (int(v) for v in np.argwhere(unknown)[0])
            self.close()
            raise DeviceFault(f"device reports chain {'AB'[c]} unit {i} motor unit {j} failed but "
                              "the actuator's configuration has it healthy; update the "
                              "configuration (failed = [...]) first")
        if f["flags"] & (Flag.ESTOP | Flag.WATCHDOG):
            self.close()
            raise DeviceFault(f"device on {self.port} has a latched "
                              f"{'emergency stop' if f['flags'] & Flag.ESTOP else 'watchdog trip'}"
                              "; reset it explicitly (dma-opt execute --reset) first")
        self.watchdog_timeout = f["watchdog_ms"] * 1e-3
        return DeviceInfo(self.name, shape, self.watchdog_timeout, failed)

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def _read_messages(self, deadline: float) -> list[Message]:
        """Wait until bytes arrive or ``deadline`` passes; decode what arrived.

        The port stays non-blocking (``timeout=0``): on POSIX the wait is a ``select`` on the
        port's descriptor (setting pyserial's ``timeout`` reconfigures the terminal with
        ``tcsetattr`` every time); elsewhere pyserial's own timed read.
        """
        ser = self._ser
        remaining = deadline - time.perf_counter()
        if remaining > 0:
            if self._fd is not None:
                ready, _, _ = select.select([self._fd], [], [], remaining)
                if not ready:
                    return []
            else:  # pragma: no cover - Windows: no selectable descriptor
                ser.timeout = remaining
                data = ser.read(1)
                ser.timeout = 0
                if not data:
                    return []
                n = ser.in_waiting
                return self._reader.feed(data + ser.read(n) if n else data)
        n = ser.in_waiting
        data = ser.read(n) if n else b""
        return self._reader.feed(data) if data else []

    def _request(self, mtype: MsgType, fields: dict[str, Any], *,
                 want: MsgType = MsgType.ACK) -> Message:
        if self._ser is None:
            raise LinkError(f"{self.name}: not open")
        seq = self._next_seq()
        frame = encode_frame(mtype, seq, **fields)
        for attempt in range(self.retries + 1):
            sent = time.perf_counter()
            try:
                self._ser.write(frame)
            except Exception as exc:  # noqa: BLE001 - pyserial raises several kinds
                raise LinkError(f"{self.name}: write failed: {exc}") from None
            deadline = sent + self.ack_timeout
            while True:
                msgs = self._read_messages(deadline)
                for m in msgs:
                    if m.type is MsgType.FAULT:
                        self._on_fault(m)
                        continue
                    if want is MsgType.STATUS and m.type is MsgType.STATUS and m.seq == seq:
                        return m
                    if m.type in (MsgType.ACK, MsgType.NACK) and m["acked_seq"] == seq:
                        if m.type is MsgType.NACK:
                            self._raise_faults()  # a fault explains the refusal best
                            reason = NackReason(m["reason"]) if m["reason"] in \
                                NackReason._value2member_map_ else m["reason"]
                            if reason is NackReason.BAD_MASK and mtype is MsgType.SET_PATTERN:
                                self._raise_if_failed(fields["mask"], seq)
                                # a motor unit may have failed without its FAULT having reached
                                # this host (a frame lost or corrupted on the wire, or a device
                                # that refuses first and reports after): its STATUS says which
                                self._learn_failures_from_status()
                                self._raise_if_failed(fields["mask"], seq)
                            raise DeviceFault(f"{self.name}: device refused {mtype.name} "
                                              f"(seq {seq}): {getattr(reason, 'name', reason)}")
                        self._last_sent, self._last_attempts = sent, attempt
                        return m
                    # stale acknowledgements of earlier requests are ignored
                if time.perf_counter() >= deadline:
                    break
            if attempt < self.retries:
                self.retransmissions += 1
        raise LinkError(f"{self.name}: no acknowledgement of {mtype.name} (seq {seq}) within "
                        f"{self.ack_timeout * 1e3:.0f} ms after {self.retries + 1} attempt(s); "
                        "the link is lost")

    def _ack(self, m: Message) -> Ack:
        self._raise_faults()
        return Ack(device_time=m["device_time_us"] * 1e-6, position=float(m["position"]),
                   flags=int(m["flags"]), sent=self._last_sent, received=time.perf_counter(),
                   retries=self._last_attempts)

    def _on_fault(self, f: Message) -> None:
        """A FAULT frame: a failed motor unit is recorded (and never energised again by this
        host); any other fault is a safety fault, raised by the request that received it."""
        if f["code"] == FaultCode.MOTOR_UNIT_FAILED:
            c, i, j = int(f["chain"]), int(f["unit"]), int(f["motor_unit"])
            if c < self.shape[0] and i < self.shape[1] and j < self.shape[2]:
                self._record_failure(c, i, j, f["device_time_us"] * 1e-6)
                return
        self.faults.append(f)

    def _record_failure(self, c: int, i: int, j: int, device_time: float) -> None:
        """A motor unit the device reports failed: recorded once, never energised again."""
        if not any((g.chain, g.unit, g.motor_unit) == (c, i, j)
                   for g in self.motor_unit_failures):
            fail = MotorUnitFailure(c, i, j, device_time)
            self.motor_unit_failures.append(fail)
            self._new_failures.append(fail)
        self._healthy[c, i, j] = False

    def _learn_failures_from_status(self) -> None:
        """Ask the device for its STATUS (HELLO) and record every motor unit it reports failed
        that this host still took for healthy (with the STATUS's device time)."""
        st = self._request(MsgType.HELLO, {}, want=MsgType.STATUS)
        failed = unpack_masks(st["failed"], self.shape) & self._healthy
        for c, i, j in np.argwhere(failed):
            self._record_failure(int(c), int(i), int(j), st["device_time_us"] * 1e-6)

    def take_failures(self) -> list[MotorUnitFailure]:
        """The motor units reported failed since the last call (the executor re-assigns)."""
        out, self._new_failures = self._new_failures, []
        return out

    def _raise_if_failed(self, packed: bytes, seq: int) -> None:
        """A refused SET_PATTERN that names a motor unit failed during the run."""
        m = unpack_masks(packed, self.shape)
        named = [(g.chain, g.unit, g.motor_unit) for g in self.motor_unit_failures
                 if m[g.chain, g.unit, g.motor_unit]]
        if named:
            c, i, j = named[0]
            raise MotorUnitFailed(f"{self.name}: device refused SET_PATTERN (seq {seq}): chain "
                                  f"{'AB'[c]} unit {i} motor unit {j} failed during the run",
                                  tuple(named))

    def _raise_faults(self) -> None:
        if self.faults:
            f = self.faults[0]
            code = FaultCode(f["code"]) if f["code"] in FaultCode._value2member_map_ else f["code"]
            raise DeviceFault(f"{self.name}: device fault {getattr(code, 'name', code)} at device "
                              f"time {f['device_time_us'] * 1e-6:.6f} s (every solenoid is off)")

    # --- the backend interface --------------------------------------------------------------
    def write(self, step: int, t: float, masks: np.ndarray) -> Ack:
        """Send SET_PATTERN for step ``step`` (planned time ``t``) and wait for its ACK.

        Parameters
        ----------
        step : int
            Step index (sent modulo 2^32).
        t : float
            Planned time in s (sent as whole microseconds).
        masks : ndarray of bool, shape (C, P, N)
            The solenoid state.
        """
        return self.send_prepared(self.prepare_write(step, t, masks))

    def prepare_write(self, step: int, t: float, masks: np.ndarray) -> dict[str, Any]:
        """Check and pack one step's state ahead of its time (see :meth:`send_prepared`).

        Parameters
        ----------
        step : int
            Step index (sent modulo 2^32).
        t : float
            Planned time in s (sent as whole microseconds).
        masks : ndarray of bool, shape (C, P, N)
            The solenoid state.

        Returns
        -------
        dict
            The SET_PATTERN fields.

        Raises
        ------
        DeviceFault
            The state energises a motor unit that is failed or missing.
        """
        m = check_masks(step, masks, self._healthy, self.motor_unit_failures)
        return {"step": int(step) & 0xFFFFFFFF, "t_us": max(0, round(t * 1e6)),
                "mask": pack_masks(m)}

    def send_prepared(self, fields: dict[str, Any]) -> Ack:
        """Send a SET_PATTERN made by :meth:`prepare_write` and wait for its ACK: at the
        planned time only the framing (sequence number, CRC, COBS) and the write remain.

        Parameters
        ----------
        fields : dict
            From :meth:`prepare_write`.
        """
        if self.estop_latched:
            raise EmergencyStopLatched(f"{self.name}: emergency stop latched; call reset() first")
        return self._ack(self._request(MsgType.SET_PATTERN, fields))

    def measure(self, t: float) -> Ack:
        """Send MEASURE (planned time ``t``) and return the ACK with the position.

        Parameters
        ----------
        t : float
            Planned time in s (sent as whole microseconds).
        """
        return self._ack(self._request(MsgType.MEASURE, {"t_us": max(0, round(t * 1e6))}))

    def heartbeat(self) -> Ack:
        """Send HEARTBEAT."""
        return self._ack(self._request(MsgType.HEARTBEAT, {}))

    def all_off(self) -> None:
        """ALL_OFF, retried; raises LinkError only if no attempt was acknowledged."""
        if self._ser is None:
            return
        self._request(MsgType.ALL_OFF, {})

    def emergency_stop(self) -> None:
        """ESTOP: the device switches off and latches; the host latches too."""
        self.estop_latched = True
        if self._ser is not None:
            self._request(MsgType.ESTOP, {})

    def reset(self) -> None:
        """RESET: clear the latched stop on the device and the host (explicit only)."""
        self._request(MsgType.RESET, {})
        self.estop_latched = False
        self.faults.clear()

    def close(self) -> None:
        """Close the port."""
        if self._ser is not None:
            try:
                self._ser.close()
            finally:
                self._ser = None
                self._fd = None


class EmulatorBackend(SerialBackend):
    """An in-process :class:`~dma_opt.hardware.emulator.DeviceEmulator` on a pseudo-terminal,
    driven through the serial path (pyserial, COBS, CRC) exactly like a device.

    Parameters
    ----------
    emulator : DeviceEmulator
        The emulator (started by :meth:`open` if needed, stopped by :meth:`close`).
    chains : Chain or sequence of Chain
        The actuator the host believes it drives.
    ack_timeout : float
        Seconds to wait for each acknowledgement.
    retries : int
        Retransmissions before the link is declared lost.
    """

    def __init__(self, emulator: Any, chains: Chain | Sequence[Chain], *,
                 ack_timeout: float = 0.02, retries: int = 2) -> None:
        self.emulator = emulator
        super().__init__("<emulator>", chains, ack_timeout=ack_timeout, retries=retries)
        self.name = "emulator"

    def open(self) -> DeviceInfo:
        """Start the emulator, then open its port like a device."""
        self.port = self.emulator.start()
        try:
            return super().open()
        except BaseException:
            self.emulator.stop()  # its thread joined, its pseudo-terminal closed
            raise

    def close(self) -> None:
        """Close the port and stop the emulator (its thread joined, its pty closed)."""
        try:
            super().close()
        finally:
            self.emulator.stop()


class DryRunBackend:
    """No device: checks and records every write (for rehearsing a schedule's timing).

    Parameters
    ----------
    chains : Chain or sequence of Chain
        The actuator.
    """

    def __init__(self, chains: Chain | Sequence[Chain]) -> None:
        self.name = "dry-run"
        self.chains = (chains,) if isinstance(chains, Chain) else tuple(chains)
        self.shape = actuator_shape(self.chains)
        self._healthy = healthy_mask(self.chains, self.shape)
        self.outputs = np.zeros(self.shape, dtype=bool)
        self.writes: list[tuple[int, float, np.ndarray]] = []
        self.estop_latched = False
        self._t0 = time.perf_counter()

    def open(self) -> DeviceInfo:
        """Nothing to connect."""
        self._t0 = time.perf_counter()
        return DeviceInfo(self.name, self.shape, None, ~self._healthy & False)

    def _ack(self) -> Ack:
        now = time.perf_counter()
        return Ack(device_time=now - self._t0, position=math.nan, flags=0, sent=now,
                   received=now)

    def write(self, step: int, t: float, masks: np.ndarray) -> Ack:
        """Check and record the state.

        Parameters
        ----------
        step : int
            Step index.
        t : float
            Planned time in s.
        masks : ndarray of bool, shape (C, P, N)
            The solenoid state.
        """
        return self.send_prepared(self.prepare_write(step, t, masks))

    def prepare_write(self, step: int, t: float, masks: np.ndarray) -> tuple[int, float,
                                                                              np.ndarray]:
        """Check one step's state ahead of its time.

        Parameters
        ----------
        step : int
            Step index.
        t : float
            Planned time in s.
        masks : ndarray of bool, shape (C, P, N)
            The solenoid state.
        """
        return int(step), float(t), check_masks(step, masks, self._healthy).copy()

    def send_prepared(self, prepared: tuple[int, float, np.ndarray]) -> Ack:
        """Record a state checked by :meth:`prepare_write` (the send time is now).

        Parameters
        ----------
        prepared : tuple
            From :meth:`prepare_write`.
        """
        if self.estop_latched:
            raise EmergencyStopLatched("dry-run: emergency stop latched; call reset() first")
        now = time.perf_counter()
        step, t, m = prepared
        self.outputs = m
        self.writes.append((step, t, m))
        return Ack(device_time=now - self._t0, position=math.nan, flags=0, sent=now,
                   received=time.perf_counter())

    def measure(self, t: float) -> Ack:
        """No sensor: position NaN.

        Parameters
        ----------
        t : float
            Planned time (unused).
        """
        return self._ack()

    def heartbeat(self) -> Ack:
        """Nothing to feed."""
        return self._ack()

    def all_off(self) -> None:
        """Record all off."""
        self.outputs = np.zeros(self.shape, dtype=bool)

    def emergency_stop(self) -> None:
        """Off and latched."""
        self.all_off()
        self.estop_latched = True

    def reset(self) -> None:
        """Unlatch."""
        self.estop_latched = False

    def close(self) -> None:
        """Nothing to release."""
