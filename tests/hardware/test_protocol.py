"""The wire protocol: encode/decode, and a decoder that never crashes and never accepts garbage."""

from __future__ import annotations

import math
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("cobs", reason="the wire protocol needs the 'hardware' extra (cobs)")

from dma_opt.hardware.errors import FrameError
from dma_opt.hardware.formats import crc32
from dma_opt.hardware.protocol import (
    FrameReader,
    MsgType,
    decode_frame,
    encode_frame,
)

MB = 3  # mask bytes of 1 x 4 x 6


def _examples():
    return [
        encode_frame(MsgType.HELLO, 1),
        encode_frame(MsgType.SET_PATTERN, 2, step=7, t_us=70_000, mask=b"\x81\x00\x80"),
        encode_frame(MsgType.HEARTBEAT, 3),
        encode_frame(MsgType.MEASURE, 4, t_us=2**40),
        encode_frame(MsgType.ESTOP, 5),
        encode_frame(MsgType.RESET, 6),
        encode_frame(MsgType.ALL_OFF, 65535),
        encode_frame(MsgType.ACK, 9, acked_seq=2, acked_type=2, device_time_us=123, flags=8,
                     position=0.0951),
        encode_frame(MsgType.NACK, 9, acked_seq=2, acked_type=2, reason=1, device_time_us=5),
        encode_frame(MsgType.STATUS, 1, version=1, chains=1, units=4, motor_units=6,
                     watchdog_ms=100, flags=0, device_time_us=0, failed=b"\x02\x00\x00"),
        encode_frame(MsgType.FAULT, 11, code=2, chain=0, unit=3, motor_unit=5,
                     device_time_us=99),
    ]


def test_crc_matches_the_crc_package():
    """The wire CRC equals the pure-Python ``crc`` package's CRC-32/ISO-HDLC (an independent
    implementation), and the catalogue's check value."""
    crc = pytest.importorskip("crc", reason="the independent CRC needs the 'dev' extra (crc)")
    calc = crc.Calculator(crc.Crc32.CRC32)
    assert crc32(b"123456789") == 0xCBF43926 == calc.checksum(b"123456789")
    for f in _examples():
        assert crc32(f) == calc.checksum(f)


def test_round_trip_every_message():
    msgs = [decode_frame(f[:-1], MB) for f in _examples()]
    assert [m.type for m in msgs] == [MsgType.HELLO, MsgType.SET_PATTERN, MsgType.HEARTBEAT,
                                      MsgType.MEASURE, MsgType.ESTOP, MsgType.RESET,
                                      MsgType.ALL_OFF, MsgType.ACK, MsgType.NACK,
                                      MsgType.STATUS, MsgType.FAULT]
    assert msgs[1].fields == {"step": 7, "t_us": 70_000, "mask": b"\x81\x00\x80"}
    assert msgs[3]["t_us"] == 2**40
    assert msgs[6].seq == 65535
    assert msgs[7]["position"] == 0.0951 and msgs[7]["flags"] == 8
    assert msgs[9]["failed"] == b"\x02\x00\x00" and msgs[9]["watchdog_ms"] == 100
    assert msgs[10]["unit"] == 3 and msgs[10]["motor_unit"] == 5


def test_hand_built_frame():
    """A HEARTBEAT with seq 0x0102, built by hand from the specification."""
    payload = bytes([1, 0x03, 0x02, 0x01])
    payload += zlib.crc32(payload).to_bytes(4, "little")
    # COBS by hand: no zero in the payload unless the CRC has one; use the package to frame
    from cobs import cobs

    assert encode_frame(MsgType.HEARTBEAT, 0x0102) == cobs.encode(payload) + b"\x00"


def test_wrong_length_and_version_rejected():
    from cobs import cobs

    good = cobs.decode(_examples()[1][:-1])
    for bad in (good[:-5] + good[-4:],):  # one mask byte short, CRC recomputed below
        body = bad[:-4]
        fr = cobs.encode(body + zlib.crc32(body).to_bytes(4, "little"))
        with pytest.raises(FrameError, match="SET_PATTERN body"):
            decode_frame(fr, MB)
    body = bytes([2]) + good[1:-4]
    with pytest.raises(FrameError, match="version"):
        decode_frame(cobs.encode(body + zlib.crc32(body).to_bytes(4, "little")), MB)
    body = bytes([1, 0x55]) + good[2:-4]
    with pytest.raises(FrameError, match="unknown message type"):
        decode_frame(cobs.encode(body + zlib.crc32(body).to_bytes(4, "little")), MB)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(min_size=0, max_size=80))
def test_random_bytes_never_crash_never_accepted(data):
    """Random bytes either fail with FrameError or (astronomically unlikely) decode."""
    r = FrameReader(MB)
    out = r.feed(data + b"\x00")
    assert out == []  # 2^-32 chance per frame of a CRC match; never seen with this seed
    for chunk in data.split(b"\x00"):
        if chunk:
            with pytest.raises(FrameError):
                decode_frame(chunk, MB)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(idx=st.integers(0, 10), pos=st.integers(0, 10_000), burst=st.integers(1, 0xFFFFFFFF),
       width=st.integers(1, 4))
def test_corrupted_frames_never_accepted(idx, pos, burst, width):
    """Any burst of up to 32 bits flipped in a frame is detected (CRC-32 guarantees it), so a
    corrupted frame is never accepted; the reader resynchronises on the next delimiter."""
    frame = bytearray(_examples()[idx][:-1])
    p = pos % len(frame)
    flip = burst.to_bytes(4, "little")[:width]
    for i, b in enumerate(flip):
        if p + i < len(frame):
            frame[p + i] ^= b
    if bytes(frame) == _examples()[idx][:-1]:
        return
    r = FrameReader(MB)
    stream = bytes(frame)
    msgs = r.feed(stream + b"\x00" + _examples()[2])
    # the corrupted frame (possibly split at a new 0x00) yields nothing; the next one decodes
    assert [m.type for m in msgs] == [MsgType.HEARTBEAT]
    assert r.bad_frames >= 1


def test_reader_split_stream():
    stream = b"".join(_examples())
    r = FrameReader(MB)
    got = []
    for i in range(0, len(stream), 3):
        got += r.feed(stream[i:i + 3])
    assert len(got) == 11 and r.bad_frames == 0


def test_encode_rejects_bad_fields():
    with pytest.raises(FrameError):
        encode_frame(MsgType.HEARTBEAT, 70000)
    with pytest.raises(FrameError):
        encode_frame(MsgType.MEASURE, 1)
    with pytest.raises(FrameError):
        encode_frame(MsgType.HEARTBEAT, 1, t_us=3)
    assert math.isnan(decode_frame(encode_frame(
        MsgType.ACK, 1, acked_seq=1, acked_type=3, device_time_us=0, flags=0,
        position=math.nan)[:-1])["position"])
