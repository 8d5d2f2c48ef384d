"""The nidaqmx backend with the nidaqmx library replaced at its boundary (no device here), and the
wiring file's checks."""

from __future__ import annotations

import sys
import types
from enum import Enum

import numpy as np
import pytest

from dma_opt.hardware import WiringError, schedule_from_counts
from dma_opt.hardware.executor import execute_schedule
from dma_opt.hardware.nidaq import NidaqBackend, parse_wiring
from dma_opt.model.chain import Chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.unit import UnitParams

CHAIN = Chain(UnitParams(n_motor_units=3), n_units=2)  # 6 motor units, 6 lines


def _wiring(lines=None, extra=""):
    if lines is None:
        lines = [(i, j, f"Dev1/port0/line{3 * i + j}") for i in range(2) for j in range(3)]
    body = "".join(f'[[line]]\nchain = "A"\nunit = {i}\nmotor_unit = {j}\nline = "{ln}"\n\n'
                   for i, j, ln in lines)
    return extra + body


class FakeDAQ:
    """Records every call the backend makes into the nidaqmx library."""

    def __init__(self):
        self.calls: list[tuple] = []
        self.lines_state: dict[str, bool] = {}

    def module(self):
        daq = self

        class LineGrouping(Enum):
            CHAN_PER_LINE = 0
            CHAN_FOR_ALL_LINES = 1

        class AcquisitionType(Enum):
            FINITE = 10178

        class Level(Enum):
            LOW = 10214

        class SampleTimingType(Enum):
            ON_DEMAND = 10390

        class Timing:
            def cfg_samp_clk_timing(self, rate, sample_mode=None, samps_per_chan=None):
                daq.calls.append(("timing", rate, sample_mode, samps_per_chan))

        class Channels:
            def __init__(self, task):
                self.task = task

            def add_do_chan(self, lines, line_grouping=None):
                self.task.lines.append(lines)
                daq.calls.append(("add_do_chan", lines, line_grouping))

            def add_ai_voltage_chan(self, ch):
                daq.calls.append(("add_ai", ch))

        class Task:
            def __init__(self):
                self.lines: list[str] = []
                self.do_channels = Channels(self)
                self.ai_channels = Channels(self)
                self.timing = Timing()
                self.buffer = None

            def write(self, data, auto_start=True):
                daq.calls.append(("write", data, auto_start))
                if data and isinstance(data[0], list):
                    self.buffer = data
                else:
                    for ln, v in zip(self.lines, data, strict=True):
                        daq.lines_state[ln] = bool(v)

            def read(self):
                daq.calls.append(("read",))
                return 1.5

            def start(self):
                daq.calls.append(("start",))
                if self.buffer is not None:  # play the buffer to its last sample
                    for ln, col in zip(self.lines, self.buffer, strict=True):
                        daq.lines_state[ln] = bool(col[-1])

            def wait_until_done(self, timeout=None):
                daq.calls.append(("wait_until_done", timeout))

            def stop(self):
                daq.calls.append(("stop",))

            def close(self):
                daq.calls.append(("close",))

        class WatchdogTask:
            def __init__(self, device, timeout=10):
                daq.calls.append(("watchdog", device, timeout))

            def cfg_watchdog_do_expir_states(self, states):
                daq.calls.append(("expir_states", [(s.physical_channel, s.expiration_state)
                                                   for s in states]))

            def start(self):
                daq.calls.append(("wd_start",))

            def reset_timer(self):
                daq.calls.append(("wd_reset",))

            def close(self):
                daq.calls.append(("wd_close",))

        from collections import namedtuple

        root = types.ModuleType("nidaqmx")
        root.Task = Task
        consts = types.ModuleType("nidaqmx.constants")
        consts.LineGrouping = LineGrouping
        consts.AcquisitionType = AcquisitionType
        consts.Level = Level
        consts.SampleTimingType = SampleTimingType
        root.constants = consts
        system = types.ModuleType("nidaqmx.system")
        wd = types.ModuleType("nidaqmx.system.watchdog")
        wd.WatchdogTask = WatchdogTask
        wd.DOExpirationState = namedtuple("DOExpirationState",
                                          ["physical_channel", "expiration_state"])
        system.watchdog = wd
        root.system = system
        return {"nidaqmx": root, "nidaqmx.constants": consts, "nidaqmx.system": system,
                "nidaqmx.system.watchdog": wd}


@pytest.fixture
def daq(monkeypatch):
    fake = FakeDAQ()
    for name, mod in fake.module().items():
        monkeypatch.setitem(sys.modules, name, mod)
    return fake


def _schedule():
    counts = np.zeros((12, 2), dtype=int)
    counts[2:] = [2, 1]
    counts[7:] = [1, 0]
    return schedule_from_counts(CHAIN, ReturnSpringLoad(), counts, 0.01)


def test_wiring_errors_name_the_entry():
    parse_wiring(_wiring(), CHAIN)
    lines = [(i, j, f"Dev1/port0/line{3 * i + j}") for i in range(2) for j in range(3)]
    twice = lines[:-1] + [(1, 2, "Dev1/port0/line0")]
    with pytest.raises(WiringError, match="line 'Dev1/port0/line0' already drives chain A unit 0 "
                                          "motor unit 0"):
        parse_wiring(_wiring(twice), CHAIN, "w.toml")
    with pytest.raises(WiringError, match="chain A unit 1 motor unit 2 is not mapped"):
        parse_wiring(_wiring(lines[:-1]), CHAIN, "w.toml")
    with pytest.raises(WiringError, match="already mapped"):
        parse_wiring(_wiring(lines + [(0, 0, "Dev1/port1/line0")]), CHAIN)
    with pytest.raises(WiringError, match="motor_unit = 3"):
        parse_wiring(_wiring(lines + [(0, 3, "Dev1/port1/line0")]), CHAIN)
    with pytest.raises(WiringError, match="unknown key 'colour'"):
        parse_wiring('colour = "red"\n' + _wiring(), CHAIN, "w.toml")
    with pytest.raises(WiringError, match="w.toml"):
        parse_wiring("[[line]\n", CHAIN, "w.toml")


def test_on_demand_execution_and_all_off(daq, tmp_path):
    w = parse_wiring(_wiring(extra='device = "Dev1"\nwatchdog_timeout = 0.1\n'), CHAIN)
    s = _schedule()
    execute_schedule(s, NidaqBackend(w, CHAIN), log=tmp_path / "log.csv")
    writes = [c[1] for c in daq.calls if c[0] == "write"]
    # first all-off at open, then one write per step in wiring order, then all-off at the end
    assert writes[0] == [False] * 6
    assert len(writes) == 1 + s.n_steps + 1
    for k in range(s.n_steps):
        flat = s.masks[k].reshape(-1)
        assert writes[1 + k] == [bool(b) for b in flat]
    assert writes[-1] == [False] * 6
    assert not any(daq.lines_state.values())
    assert ("watchdog", "Dev1", 0.1) in daq.calls
    exp = next(c for c in daq.calls if c[0] == "expir_states")[1]
    assert [ch for ch, _ in exp] == [f"Dev1/port0/line{b}" for b in range(6)]


def test_wiring_order_maps_bits_to_lines(daq):
    # lines listed in reverse: bit b must still go to the line wired to its motor unit
    lines = [(i, j, f"Dev1/port0/line{5 - (3 * i + j)}") for i in range(2) for j in range(3)]
    w = parse_wiring(_wiring(lines[::-1]), CHAIN)
    be = NidaqBackend(w, CHAIN)
    be.open()
    m = np.zeros((1, 2, 3), dtype=bool)
    m[0, 0, 1] = True  # bit 1 -> line 4
    be.write(0, 0.0, m)
    assert daq.lines_state == {f"Dev1/port0/line{b}": b == 4 for b in range(6)}
    be.all_off()
    be.close()


def test_buffered_playback(daq):
    w = parse_wiring(_wiring(), CHAIN)
    s = _schedule()
    execute_schedule(s, NidaqBackend(w, CHAIN), buffered=True)
    t = next(c for c in daq.calls if c[0] == "timing")
    assert t[1] == pytest.approx(100.0) and t[3] == s.n_steps + 1
    buf = next(c for c in daq.calls if c[0] == "write" and not c[2])[1]
    assert len(buf) == 6 and all(len(col) == s.n_steps + 1 for col in buf)
    for k in range(s.n_steps):
        assert [col[k] for col in buf] == [bool(b) for b in s.masks[k].reshape(-1)]
    assert [col[-1] for col in buf] == [False] * 6  # ends all off
    assert not any(daq.lines_state.values())


def test_exception_during_run_leaves_lines_low(daq):
    w = parse_wiring(_wiring(), CHAIN)

    class Boom(NidaqBackend):
        def write(self, step, t, masks):
            ack = super().write(step, t, masks)
            if step == 4:
                raise RuntimeError("boom")
            return ack

    with pytest.raises(RuntimeError):
        execute_schedule(_schedule(), Boom(w, CHAIN))
    assert any(daq.lines_state.values()) is False


def test_position_channel(daq):
    w = parse_wiring(_wiring(extra='[position]\nchannel = "Dev1/ai0"\nmetres_per_volt = 0.01\n'
                                   'offset = 0.08\n\n'), CHAIN)
    be = NidaqBackend(w, CHAIN)
    be.open()
    assert be.measure(0.0).position == pytest.approx(0.08 + 0.01 * 1.5)
    be.close()


def test_missing_library_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "nidaqmx", None)
    from dma_opt.errors import MissingExtraError

    with pytest.raises(MissingExtraError, match=r"dma_opt\[hardware\]"):
        NidaqBackend(parse_wiring(_wiring(), CHAIN), CHAIN).open()
