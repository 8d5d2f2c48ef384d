"""The wire protocol between the host and a solenoid driver (specified in ``docs/hardware.md``).

Frame on the wire: ``COBS(payload) 0x00``.  Payload::

    version u8 (= 1) | type u8 | seq u16 LE | body ... | crc32 u32 LE

``crc32`` is CRC-32/ISO-HDLC (as ``zlib.crc32``) over ``version .. body``.  All integers are
little endian; floats are IEEE 754 binary64.  A frame whose COBS decoding, CRC, version, type or
body length is wrong is dropped (:class:`FrameError`), never acted on.

Host to device: HELLO, SET_PATTERN (step u32, t_us u64, packed masks), HEARTBEAT, MEASURE
(t_us u64), ESTOP, RESET, ALL_OFF.  Device to host: ACK (acked seq u16, acked type u8,
device_time_us u64, flags u8, position f64), NACK (acked seq u16, acked type u8, reason u8,
device_time_us u64), STATUS (protocol version u8, chains u8, units u8, motor units u8,
watchdog_ms u16, flags u8, device_time_us u64, failed mask), FAULT (code u8, chain u8, unit u8,
motor unit u8, device_time_us u64).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from dma_opt.errors import require
from dma_opt.hardware.errors import FrameError
from dma_opt.hardware.formats import crc32

__all__ = [
    "PROTOCOL_VERSION",
    "FaultCode",
    "Flag",
    "FrameReader",
    "Message",
    "MsgType",
    "NackReason",
    "decode_frame",
    "encode_frame",
    "mask_bytes",
]

PROTOCOL_VERSION = 1
MAX_FRAME = 512  # bytes of payload; longer frames are dropped


class MsgType(IntEnum):
    """Message types (host to device < 0x80 <= device to host)."""

    HELLO = 0x01
    SET_PATTERN = 0x02
    HEARTBEAT = 0x03
    MEASURE = 0x04
    ESTOP = 0x05
    RESET = 0x06
    ALL_OFF = 0x07
    ACK = 0x81
    NACK = 0x82
    STATUS = 0x83
    FAULT = 0x84


class Flag:
    """Bits of the ``flags`` byte of ACK and STATUS."""

    ESTOP = 0x01  # emergency stop latched (cleared only by RESET)
    WATCHDOG = 0x02  # watchdog tripped and latched (cleared only by RESET)
    FAULT = 0x04  # a motor unit has failed
    ENERGISED = 0x08  # at least one solenoid is driven on


class NackReason(IntEnum):
    """Why a device refused a command."""

    LATCHED = 1  # emergency stop or watchdog latched: RESET first
    BAD_BODY = 2  # reserved (a body of the wrong length fails the frame check and is dropped)
    BAD_MASK = 3  # the mask names a motor unit that does not exist or has failed
    UNKNOWN_TYPE = 4


class FaultCode(IntEnum):
    """Unsolicited FAULT codes."""

    WATCHDOG = 1  # no valid frame for watchdog_ms: every solenoid off
    MOTOR_UNIT_FAILED = 2  # a coil failed (open circuit, over-current): it is held off


def mask_bytes(n_chains: int, n_units: int, n_motor_units: int) -> int:
    """Bytes of a packed mask: ``ceil(C P N / 8)``.

    Parameters
    ----------
    n_chains, n_units, n_motor_units : int
        ``C, P, N``.
    """
    return (n_chains * n_units * n_motor_units + 7) // 8


@dataclass(frozen=True)
class Message:
    """One decoded message.

    Attributes
    ----------
    type : MsgType
        The message type.
    seq : int
        Sequence number (0..65535): the host numbers its requests, the device echoes it in
        ``acked_seq``; the device numbers its unsolicited frames itself.
    fields : dict
        The body's fields by name (see the module docstring).
    """

    type: MsgType
    seq: int
    fields: dict[str, Any]

    def __getitem__(self, key: str) -> Any:
        return self.fields[key]


_FIXED = {
    MsgType.HELLO: ("", ()),
    MsgType.HEARTBEAT: ("", ()),
    MsgType.ESTOP: ("", ()),
    MsgType.RESET: ("", ()),
    MsgType.ALL_OFF: ("", ()),
    MsgType.MEASURE: ("<Q", ("t_us",)),
    MsgType.ACK: ("<HBQBd", ("acked_seq", "acked_type", "device_time_us", "flags", "position")),
    MsgType.NACK: ("<HBBQ", ("acked_seq", "acked_type", "reason", "device_time_us")),
    MsgType.FAULT: ("<BBBBQ", ("code", "chain", "unit", "motor_unit", "device_time_us")),
}
_SET_HEAD = "<IQ"  # step, t_us, then the packed mask
_STATUS_HEAD = "<BBBBHBQ"  # version, chains, units, motor units, watchdog_ms, flags, time, mask


def _cobs() -> Any:
    return require("cobs.cobs", "hardware", "the wire protocol's COBS framing")


def encode_frame(mtype: MsgType | int, seq: int, **fields: Any) -> bytes:
    """Encode one message into a frame ``COBS(payload) 0x00``.

    Parameters
    ----------
    mtype : MsgType
        Message type.
    seq : int
        Sequence number, 0..65535.
    **fields
        The body's fields (names as in the module docstring); SET_PATTERN takes ``step``,
        ``t_us`` and ``mask`` (bytes); STATUS takes ``version, chains, units, motor_units,
        watchdog_ms, flags, device_time_us, failed`` (bytes).

    Returns
    -------
    bytes
    """
    mtype = MsgType(mtype)
    if not (0 <= int(seq) <= 0xFFFF):
        raise FrameError(f"seq must be in 0..65535 but is {seq!r}")
    try:
        if mtype is MsgType.SET_PATTERN:
            body = struct.pack(_SET_HEAD, fields["step"], fields["t_us"]) + bytes(fields["mask"])
        elif mtype is MsgType.STATUS:
            body = struct.pack(_STATUS_HEAD, fields["version"], fields["chains"], fields["units"],
                               fields["motor_units"], fields["watchdog_ms"], fields["flags"],
                               fields["device_time_us"]) + bytes(fields["failed"])
        else:
            fmt, names = _FIXED[mtype]
            extra = set(fields) - set(names)
            if extra:
                raise FrameError(f"{mtype.name} has no field(s) {sorted(extra)}")
            body = struct.pack(fmt, *(fields[n] for n in names)) if fmt else b""
    except (KeyError, struct.error) as exc:
        raise FrameError(f"cannot encode {mtype.name}: {exc}") from None
    head = struct.pack("<BBH", PROTOCOL_VERSION, int(mtype), int(seq))
    payload = head + body
    payload += struct.pack("<I", crc32(payload))
    return _cobs().encode(payload) + b"\x00"


def decode_frame(frame: bytes, n_mask_bytes: int | None = None) -> Message:
    """Decode one frame (without its 0x00 delimiter).

    Parameters
    ----------
    frame : bytes
        The COBS-encoded payload.
    n_mask_bytes : int, optional
        Packed-mask size of the actuator (needed to check SET_PATTERN; STATUS carries its own).

    Returns
    -------
    Message

    Raises
    ------
    FrameError
        Anything wrong: COBS, too short or long, CRC, version, type, body length.
    """
    if len(frame) == 0:
        raise FrameError("empty frame")
    if len(frame) > MAX_FRAME + 8:
        raise FrameError(f"frame of {len(frame)} bytes is longer than {MAX_FRAME}")
    cobs = _cobs()
    try:
        payload = cobs.decode(bytes(frame))
    except cobs.DecodeError as exc:
        raise FrameError(f"bad COBS encoding: {exc}") from None
    if len(payload) < 8:
        raise FrameError(f"payload of {len(payload)} bytes is shorter than the 8 of header + CRC")
    (crc_got,) = struct.unpack("<I", payload[-4:])
    if crc32(payload[:-4]) != crc_got:
        raise FrameError("CRC mismatch")
    version, t, seq = struct.unpack("<BBH", payload[:4])
    if version != PROTOCOL_VERSION:
        raise FrameError(f"protocol version {version} is not {PROTOCOL_VERSION}")
    try:
        mtype = MsgType(t)
    except ValueError:
        raise FrameError(f"unknown message type 0x{t:02X}") from None
    body = payload[4:-4]
    if mtype is MsgType.SET_PATTERN:
        head = struct.calcsize(_SET_HEAD)
        want = None if n_mask_bytes is None else head + n_mask_bytes
        if len(body) < head or (want is not None and len(body) != want):
            raise FrameError(f"SET_PATTERN body of {len(body)} bytes, expected {want}")
        step, t_us = struct.unpack(_SET_HEAD, body[:head])
        return Message(mtype, seq, {"step": step, "t_us": t_us, "mask": bytes(body[head:])})
    if mtype is MsgType.STATUS:
        head = struct.calcsize(_STATUS_HEAD)
        if len(body) < head:
            raise FrameError(f"STATUS body of {len(body)} bytes is shorter than {head}")
        vals = struct.unpack(_STATUS_HEAD, body[:head])
        names = ("version", "chains", "units", "motor_units", "watchdog_ms", "flags",
                 "device_time_us")
        f = dict(zip(names, vals, strict=True))
        nb = mask_bytes(f["chains"], f["units"], f["motor_units"])
        if len(body) != head + nb:
            raise FrameError(f"STATUS body of {len(body)} bytes, expected {head + nb}")
        f["failed"] = bytes(body[head:])
        return Message(mtype, seq, f)
    fmt, names = _FIXED[mtype]
    size = struct.calcsize(fmt) if fmt else 0
    if len(body) != size:
        raise FrameError(f"{mtype.name} body of {len(body)} bytes, expected {size}")
    vals = struct.unpack(fmt, body) if fmt else ()
    fields = dict(zip(names, vals, strict=True))
    if mtype is MsgType.ACK and not (math.isnan(fields["position"]) or
                                     math.isfinite(fields["position"])):
        raise FrameError("ACK position is infinite")
    return Message(mtype, seq, fields)


class FrameReader:
    """Split a byte stream at 0x00 delimiters and decode each frame; bad frames are counted and
    dropped.

    Parameters
    ----------
    n_mask_bytes : int, optional
        Passed to :func:`decode_frame`.
    """

    def __init__(self, n_mask_bytes: int | None = None) -> None:
        self.n_mask_bytes = n_mask_bytes
        self._buf = bytearray()
        self.bad_frames = 0
        self.last_error = ""

    def feed(self, data: bytes) -> list[Message]:
        """Add received bytes; return the messages completed by them (valid ones only).

        Parameters
        ----------
        data : bytes
            Bytes as received (any split).
        """
        self._buf += data
        out = []
        while True:
            i = self._buf.find(b"\x00")
            if i < 0:
                if len(self._buf) > 4 * MAX_FRAME:  # garbage without a delimiter: resync
                    self._buf.clear()
                    self.bad_frames += 1
                break
            frame = bytes(self._buf[:i])
            del self._buf[: i + 1]
            if not frame:
                continue  # back-to-back delimiters (resynchronisation) are allowed
            try:
                out.append(decode_frame(frame, self.n_mask_bytes))
            except FrameError as exc:
                self.bad_frames += 1
                self.last_error = str(exc)
        return out
