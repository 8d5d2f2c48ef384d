"""Schedules: round trips of every format, checksums refusing tampered files, validation rules."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dma_opt.hardware import (
    ScheduleError,
    ScheduleFileError,
    schedule_from_counts,
    validate_schedule,
)
from dma_opt.hardware.formats import dumps_schedule, json_schema, loads_schedule
from dma_opt.hardware.schedule import Schedule, pack_masks, unpack_masks
from dma_opt.model import default_chain
from dma_opt.model.chain import Chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad
from dma_opt.model.unit import UnitParams

jsonschema = pytest.importorskip("jsonschema", reason="JSON schedules need the 'hardware' extra")

FORMATS = ["json", "csv", "parquet", "header"]


def _fmts():
    out = []
    for f in FORMATS:
        if f == "parquet":
            out.append(pytest.param(f, marks=pytest.mark.skipif(
                __import__("importlib").util.find_spec("pyarrow") is None,
                reason="Parquet needs the 'parquet' extra (pyarrow)")))
        else:
            out.append(f)
    return out


def _schedule(pred: bool = True, antagonistic: bool = False) -> Schedule:
    rng = np.random.default_rng(3)
    K = 30
    if antagonistic:
        ch = default_chain()
        counts = np.zeros((K, 2, 4), dtype=int)
        counts[::5] = rng.integers(0, 3, size=(6, 2, 4))
        counts = np.maximum.accumulate(counts, axis=0)
        return schedule_from_counts((ch, ch), AntagonisticLoad(), counts, 0.01,
                                    controller="test", controller_settings={"a": 1.5},
                                    predicted_x=np.linspace(0.09, 0.1, K) if pred else None,
                                    predicted_v=np.full(K, 1 / 3) if pred else None)
    ch = default_chain()
    counts = np.repeat(rng.integers(0, 4, size=(6, 4)), 5, axis=0)
    # awkward floats: not representable in short decimal
    return schedule_from_counts(ch, ReturnSpringLoad(), counts, 0.01, times=np.arange(K) * 0.01,
                                controller="mpc", controller_settings={"horizon": 10, "q": 0.1},
                                predicted_x=0.085 + np.arange(K) / 3e4 if pred else None,
                                predicted_v=np.sin(np.arange(K)) if pred else None,
                                notes={"command": "test ü"})


@pytest.mark.parametrize("fmt", _fmts())
@pytest.mark.parametrize("pred", [True, False])
@pytest.mark.parametrize("anta", [False, True])
def test_round_trip_exact(fmt, pred, anta):
    s = _schedule(pred, anta)
    data = dumps_schedule(s, fmt)
    back = loads_schedule(data, fmt, "mem")
    assert back.canonical_bytes() == s.canonical_bytes()
    assert np.array_equal(back.masks, s.masks)
    assert back.times.tobytes() == s.times.tobytes()
    if pred:
        assert back.predicted_x.tobytes() == s.predicted_x.tobytes()
        assert back.predicted_v.tobytes() == s.predicted_v.tobytes()
    # and again: the bytes themselves are reproduced
    assert dumps_schedule(back, fmt) == data


def _flip_mask_char(text: str, fmt: str) -> str:
    if fmt == "json":
        doc = json.loads(text)
        m = doc["steps"][7]["masks"][0][1]
        doc["steps"][7]["masks"][0][1] = ("0" if m[0] == "1" else "1") + m[1:]
        return json.dumps(doc)
    if fmt == "csv":
        lines = text.splitlines()
        cells = lines[4 + 7].split(",")
        cells[3] = ("0" if cells[3][0] == "1" else "1") + cells[3][1:]
        lines[4 + 7] = ",".join(cells)
        return "\n".join(lines) + "\n"
    raise AssertionError(fmt)


@pytest.mark.parametrize("fmt", ["json", "csv"])
def test_tampered_text_file_refused(fmt):
    s = _schedule()
    text = dumps_schedule(s, fmt).decode()
    bad = _flip_mask_char(text, fmt)
    assert bad != text
    with pytest.raises(ScheduleFileError, match="does not match its checksum"):
        loads_schedule(bad.encode(), fmt, "tampered")


def test_tampered_time_refused_csv():
    s = _schedule()
    text = dumps_schedule(s, "csv").decode()
    bad = text.replace("\n5,0.05,", "\n5,0.051,")
    assert bad != text
    with pytest.raises(ScheduleFileError, match="checksum"):
        loads_schedule(bad.encode(), "csv")


def test_tampered_header_refused():
    s = _schedule()
    text = dumps_schedule(s, "header").decode()
    lines = text.splitlines()
    i = next(n for n, ln in enumerate(lines) if ln.strip().endswith("/* 7 */"))
    old = lines[i]
    lines[i] = old.replace("{0x", "{0x", 1)
    b0 = int(old.split("{")[1][2:4], 16)
    lines[i] = old.replace(f"{{0x{b0:02X}", f"{{0x{b0 ^ 0x01:02X}", 1)
    assert lines[i] != old
    with pytest.raises(ScheduleFileError, match="CRC-32"):
        loads_schedule(("\n".join(lines) + "\n").encode(), "header")
    # with the CRC define fixed up too, the SHA-256 content checksum still refuses it
    from dma_opt.hardware.formats import crc32

    arr = []
    for ln in lines:
        if ln.strip().startswith("{0x"):
            arr.append(bytes(int(v, 16) for v in ln.split("{")[1].split("}")[0].split(", ")))
    crc = crc32(b"".join(arr))
    lines = [f"#define DMA_SCHEDULE_CRC32 0x{crc:08X}u" if ln.startswith(
        "#define DMA_SCHEDULE_CRC32") else ln for ln in lines]
    with pytest.raises(ScheduleFileError, match="checksum"):
        loads_schedule(("\n".join(lines) + "\n").encode(), "header")


@pytest.mark.parametrize(("old", "new", "what"), [
    ("#define DMA_CONTROL_PERIOD_US 10000u", "#define DMA_CONTROL_PERIOD_US 20000u", "PERIOD"),
    ("#define DMA_FIRST_STEP_US 0u", "#define DMA_FIRST_STEP_US 500000u", "FIRST_STEP"),
    ("  0u, 1u, 2u,", "  0u, 2u, 3u,", "0u, 2u, 3u"),  # ticks out of order
    ("#include <stdint.h>", "#include <stdint.h>\n#define DMA_SPEED_UP 2", "DMA_SPEED_UP"),
])
def test_header_whose_played_code_was_edited_is_refused(old: str, new: str, what: str) -> None:
    """The firmware plays the #defines and the tick array, which the checksums do not cover:
    the reader writes the code again from the schedule it read and refuses any difference."""
    s = _schedule()
    text = dumps_schedule(s, "header").decode()
    assert loads_schedule(text.encode(), "header").checksum() == s.checksum()
    assert old in text
    bad = text.replace(old, new, 1)
    with pytest.raises(ScheduleFileError, match=rf"line \d+ reads .*{what}.*refusing it"):
        loads_schedule(bad.encode(), "header", "tampered.h")


@pytest.mark.skipif(__import__("importlib").util.find_spec("pyarrow") is None,
                    reason="Parquet needs the 'parquet' extra (pyarrow)")
def test_tampered_parquet_refused():
    import pyarrow as pa
    import pyarrow.parquet as pq

    s = _schedule()
    table = pq.read_table(pa.BufferReader(dumps_schedule(s, "parquet")))
    col = table.column("A1").to_pylist()
    col[3] = "111111" if col[3] != "111111" else "000000"
    t2 = table.set_column(table.column_names.index("A1"), "A1", pa.array(col))
    t2 = t2.replace_schema_metadata(table.schema.metadata)
    sink = pa.BufferOutputStream()
    pq.write_table(t2, sink)
    with pytest.raises(ScheduleFileError, match="checksum"):
        loads_schedule(sink.getvalue().to_pybytes(), "parquet")


def test_json_follows_published_schema():
    s = _schedule()
    doc = json.loads(dumps_schedule(s, "json"))
    jsonschema.Draft202012Validator.check_schema(json_schema())
    jsonschema.validate(doc, json_schema())
    doc["steps"][0]["masks"][0][0] = "10x000"
    with pytest.raises(ScheduleFileError, match="JSON Schema"):
        loads_schedule(json.dumps(doc).encode(), "json")
    doc = json.loads(dumps_schedule(s, "json"))
    doc["surprise"] = 1
    with pytest.raises(ScheduleFileError, match="JSON Schema"):
        loads_schedule(json.dumps(doc).encode(), "json")


def test_pack_layout_hand_derived():
    m = np.zeros((1, 4, 6), dtype=bool)
    m[0, 0, 0] = True  # bit 0
    m[0, 1, 1] = True  # bit 7
    m[0, 3, 5] = True  # bit 23
    assert pack_masks(m) == bytes([0x81, 0x00, 0x80])
    assert np.array_equal(unpack_masks(bytes([0x81, 0x00, 0x80]), (1, 4, 6)), m)
    with pytest.raises(ScheduleError):
        unpack_masks(bytes([0, 0]), (1, 4, 6))
    with pytest.raises(ScheduleError, match="beyond"):
        unpack_masks(bytes([0x40]), (1, 1, 6))


# --- validation ---------------------------------------------------------------------------------
def _hand(masks, times=None, period=0.01, pred=None, chain=None):
    chain = chain or default_chain()
    from dma_opt.hardware.schedule import describe_actuator

    K = len(masks)
    return Schedule(times=np.arange(K) * period if times is None else np.asarray(times),
                    masks=np.asarray(masks, dtype=bool), control_period=period,
                    actuator=describe_actuator(chain, ReturnSpringLoad(), 0.030, 0.015),
                    predicted_x=None if pred is None else np.asarray(pred),
                    predicted_v=None if pred is None else np.zeros(K))


def _m(*counts_per_unit):
    """A (1, 4, 6) mask with the first n motor units of each unit on."""
    m = np.zeros((1, 4, 6), dtype=bool)
    for i, n in enumerate(counts_per_unit):
        m[0, i, :n] = True
    return m


def test_valid_schedule_passes():
    s = _hand([_m(0, 0, 0, 0), _m(1, 0, 0, 0), _m(1, 0, 0, 0), _m(1, 0, 0, 0), _m(1, 0, 0, 0)])
    r = validate_schedule(s, default_chain(), ReturnSpringLoad())
    assert r.ok, r.issues


def test_failed_motor_unit_rule_names_step():
    u = UnitParams(failed=(False, True, False, False, False, False))
    chain = Chain(u, n_units=4)
    s = _hand([_m(0, 0, 0, 0), _m(1, 0, 0, 0), _m(2, 0, 0, 0)], chain=chain)
    r = validate_schedule(s)
    assert [(i.step, i.rule) for i in r.issues] == [(2, "healthy")]
    assert "motor unit 1 is on but has failed" in r.issues[0].message


def test_times_rule():
    s = _hand([_m(0, 0, 0, 0)] * 4, times=[0.0, 0.01, 0.025, 0.03])
    r = validate_schedule(s)
    assert [(i.step, i.rule) for i in r.issues] == [(2, "times")]
    s = _hand([_m(0, 0, 0, 0)] * 3, times=[0.0, 0.02, 0.02])
    r = validate_schedule(s)
    assert (2, "times") in [(i.step, i.rule) for i in r.issues]
    # gaps of whole periods are allowed
    assert validate_schedule(_hand([_m(0, 0, 0, 0)] * 3, times=[0.0, 0.03, 0.05])).ok


def test_switching_rule_hand_derived():
    # on at step 1 (t = 0.01); the on-switch needs 30 ms: off at 0.03 is too soon, 0.04 is fine
    base = [_m(0, 0, 0, 0), _m(1, 0, 0, 0), _m(1, 0, 0, 0)]
    r = validate_schedule(_hand(base + [_m(0, 0, 0, 0)]))
    assert [(i.step, i.rule) for i in r.issues] == [(3, "switching")]
    assert validate_schedule(_hand(base + [_m(1, 0, 0, 0), _m(0, 0, 0, 0)])).ok
    # off needs 15 ms: on again 10 ms after an off is too soon, 20 ms is fine
    s = [_m(1, 0, 0, 0)] * 4 + [_m(0, 0, 0, 0), _m(1, 0, 0, 0)]
    assert [(i.step, i.rule) for i in validate_schedule(_hand(s)).issues] == [(5, "switching")]
    s = [_m(1, 0, 0, 0)] * 4 + [_m(0, 0, 0, 0)] * 2 + [_m(1, 0, 0, 0)]
    assert validate_schedule(_hand(s)).ok


def test_pullout_rule():
    ch = default_chain()
    ult = float(ch.ultimate_length([6, 6, 6, 6]))
    s = _hand([_m(6, 6, 6, 6)] * 4, pred=[ult - 1e-3, ult - 5e-4, ult + 1e-4, ult - 1e-3])
    r = validate_schedule(s)
    # step 1 ends beyond (x_2), step 2 starts beyond
    assert [(i.step, i.rule) for i in r.issues] == [(1, "pullout"), (2, "pullout")]
    assert "pullout" in r.checked


def test_other_actuator_refused():
    s = _hand([_m(0, 0, 0, 0)])
    other = Chain(UnitParams(stiffness=110.0), n_units=4)
    r = validate_schedule(s, other, ReturnSpringLoad())
    assert [(i.step, i.rule) for i in r.issues] == [(None, "actuator")]
    assert "stiffness" in r.issues[0].message
    with pytest.raises(ScheduleError, match="actuator"):
        r.raise_if_failed()


def test_shape_mismatch_refused():
    from dma_opt.hardware.schedule import describe_actuator

    with pytest.raises(ScheduleError, match="shape"):
        Schedule(times=[0.0], masks=np.zeros((1, 1, 3, 6), dtype=bool), control_period=0.01,
                 actuator=describe_actuator(default_chain(), ReturnSpringLoad(), 0.03, 0.015))
