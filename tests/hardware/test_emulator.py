"""The emulator and the serial path end to end, and every way a run can end leaving all off.

Every check of "all off" is made on the emulator's side (its outputs and its output history).
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

pytest.importorskip("serial", reason="the serial path needs the 'hardware' extra (pyserial)")
pytest.importorskip("cobs", reason="the wire protocol needs the 'hardware' extra (cobs)")

from dma_opt.hardware import ScheduleError, schedule_from_counts
from dma_opt.hardware.backends import EmulatorBackend, SerialBackend
from dma_opt.hardware.emulator import DeviceEmulator, EmulatorFaults
from dma_opt.hardware.errors import (
    DeviceFault,
    EmergencyStopLatched,
    LinkError,
)
from dma_opt.hardware.executor import Terminated, execute_schedule
from dma_opt.model import default_chain
from dma_opt.model.chain import Chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.unit import UnitParams

CHAIN = default_chain()
LOAD = ReturnSpringLoad()
ACK = 0.5  # s: generous, so that a busy CI machine cannot fail a test that is not about timeouts


def _schedule(K=24):
    counts = np.zeros((K, 4), dtype=int)
    counts[2:] = [2, 1, 0, 0]
    counts[8:] = [3, 3, 1, 0]
    counts[16:] = [1, 0, 0, 0]
    return schedule_from_counts(CHAIN, LOAD, counts, 0.01)


def _emu(**kw):
    return DeviceEmulator(CHAIN, LOAD, 0.095, **kw)


def _assert_all_off(emu):
    outs, _, hist = emu.snapshot()
    assert not outs.any()
    assert hist and not hist[-1].masks.any()
    return hist


class _Hooked(EmulatorBackend):
    """Runs ``hook(step)`` after the device acknowledged that step."""

    def __init__(self, emu, hook, **kw):
        kw.setdefault("ack_timeout", ACK)
        super().__init__(emu, CHAIN, **kw)
        self.hook = hook

    def send_prepared(self, fields):  # write() and the executor both send through here
        ack = super().send_prepared(fields)
        self.hook(fields["step"])
        return ack


def test_execute_end_to_end(tmp_path):
    s = _schedule()
    emu = _emu()
    log = tmp_path / "run.csv"
    rep = execute_schedule(s, EmulatorBackend(emu, CHAIN, ack_timeout=ACK), log=log)
    hist = _assert_all_off(emu)
    # the device saw exactly the schedule's changes, in order, then the final all-off
    changes = [k for k in range(s.n_steps) if k == 0 and s.masks[0].any()
               or k > 0 and not np.array_equal(s.masks[k], s.masks[k - 1])]
    assert [h.cause for h in hist] == ["set_pattern"] * len(changes) + ["all_off"]
    for h, k in zip(hist, changes):
        assert np.array_equal(h.masks, s.masks[k])
    assert rep.timing.steps == s.n_steps
    import pandas as pd

    df = pd.read_csv(log, comment="#")
    assert list(df["step"]) == list(range(s.n_steps))
    assert df["position_m"].between(0.05, 0.12).all()
    assert emu._thread is None  # joined


def test_other_actuator_refused_before_anything_is_energised():
    s = _schedule()
    emu = _emu()
    other = Chain(UnitParams(stiffness=110.0), n_units=4)
    with pytest.raises(ScheduleError, match="actuator"):
        execute_schedule(s, EmulatorBackend(emu, other, ack_timeout=ACK), chains=other, load=LOAD)
    assert emu.rx_frames == 0 and emu.history == []


def test_device_of_other_shape_refused_at_open():
    emu = DeviceEmulator(Chain(UnitParams(), n_units=3), LOAD, 0.095)
    with pytest.raises(DeviceFault, match=r"\(1, 3, 6\) but the actuator has \(1, 4, 6\)"):
        execute_schedule(_schedule(), EmulatorBackend(emu, CHAIN, ack_timeout=ACK))
    assert emu.history == []
    assert emu._thread is None and emu._master is None  # stopped and closed: no leaked port


def test_port_missing_or_busy():
    with pytest.raises(LinkError, match="cannot be opened"):
        SerialBackend("/dev/dma-opt-no-such-port", CHAIN).open()
    import serial

    with _emu() as emu:
        held = serial.Serial(emu.port, exclusive=True)
        try:
            with pytest.raises(LinkError, match="busy|cannot be opened"):
                SerialBackend(emu.port, CHAIN, ack_timeout=ACK).open()
        finally:
            held.close()
        assert emu.history == []


def test_watchdog_turns_everything_off_when_host_goes_silent():
    timeout = 0.05
    with _emu(watchdog_timeout=timeout) as emu:
        be = SerialBackend(emu.port, CHAIN, ack_timeout=ACK)
        be.open()
        on = np.zeros((1, 4, 6), dtype=bool)
        on[0, 0, :3] = True
        be.write(0, 0.0, on)
        assert emu.snapshot()[0].any()
        t_end = time.monotonic() + 5.0
        while emu.watchdog_trips == 0 and time.monotonic() < t_end:
            time.sleep(0.01)
        hist = _assert_all_off(emu)
        assert hist[-1].cause == "watchdog"
        silent_for = hist[-1].device_time - emu.last_rx_time
        # never early; late only by the emulator's poll interval and scheduling
        assert timeout <= silent_for <= timeout + 1.0
        # latched: the device refuses to energise until an explicit reset
        with pytest.raises(DeviceFault, match="WATCHDOG|LATCHED"):
            be.write(1, 0.01, on)
        assert not emu.snapshot()[0].any()
        be.faults.clear()
        be.reset()
        be.write(2, 0.02, on)
        assert emu.snapshot()[0].any()
        be.all_off()
        be.close()
        _assert_all_off(emu)


def test_emergency_stop_latches_on_host_and_device():
    with _emu() as emu:
        be = SerialBackend(emu.port, CHAIN, ack_timeout=ACK)
        be.open()
        on = np.zeros((1, 4, 6), dtype=bool)
        on[0, 1, :2] = True
        be.write(0, 0.0, on)
        be.emergency_stop()
        assert _assert_all_off(emu)[-1].cause == "estop"
        with pytest.raises(EmergencyStopLatched):
            be.write(1, 0.01, on)
        be.estop_latched = False  # a host that forgot: the device still refuses
        with pytest.raises(DeviceFault, match="LATCHED"):
            be.write(2, 0.02, on)
        assert not emu.snapshot()[0].any()
        be.reset()
        be.write(3, 0.03, on)
        assert emu.snapshot()[0].any()
        be.all_off()
        be.close()


@pytest.mark.parametrize("how", ["exception", "sigint", "sigterm"])
def test_interrupted_run_leaves_everything_off(tmp_path, how):
    def hook(step):
        if step == 10:
            if how == "exception":
                raise RuntimeError("boom in the loop")
            signal.raise_signal(signal.SIGINT if how == "sigint" else signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    emu = _emu()
    exc = {"exception": RuntimeError, "sigint": KeyboardInterrupt, "sigterm": Terminated}[how]
    log = tmp_path / "log.csv"
    with pytest.raises(exc):
        execute_schedule(_schedule(), _Hooked(emu, hook), log=log)
    hist = _assert_all_off(emu)
    assert hist[-2].masks.any() and hist[-1].cause == "all_off"
    text = log.read_text()
    assert "fail-safe: every solenoid off after" in text
    import pandas as pd

    # every step before the one in flight (10, written but not yet logged) is in the log
    assert list(pd.read_csv(log, comment="#")["step"]) == list(range(10))
    assert signal.getsignal(signal.SIGTERM) is before  # the handler was restored


def test_missed_acknowledgement_is_a_lost_link():
    emu = _emu(faults=EmulatorFaults(mute_after=12), watchdog_timeout=5.0)  # the host acts
    with pytest.raises(LinkError, match="no acknowledgement"):
        execute_schedule(_schedule(), EmulatorBackend(emu, CHAIN, ack_timeout=0.1, retries=1))
    # the device still obeyed the host's ALL_OFF (its answers were lost)
    assert _assert_all_off(emu)[-1].cause == "all_off"


def test_delayed_frames_beyond_timeout_fail_safe():
    emu = _emu(faults=EmulatorFaults(delay_tx=2.0))
    with pytest.raises(LinkError):
        execute_schedule(_schedule(), EmulatorBackend(emu, CHAIN, ack_timeout=0.1, retries=0))
    # nothing was energised (the first SET_PATTERN is all off and then the link was lost), and
    # the host's ALL_OFF reached the device before the emulator was stopped
    assert [h.cause for h in emu.history] in ([], ["all_off"])
    assert not emu.snapshot()[0].any()


def test_dropped_and_corrupted_frames_are_retransmitted_once_applied():
    s = _schedule()
    emu = _emu(faults=EmulatorFaults(drop_rx_every=5, corrupt_tx_every=7), watchdog_timeout=5.0)
    be = EmulatorBackend(emu, CHAIN, ack_timeout=0.2, retries=3)
    execute_schedule(s, be)
    assert be.retransmissions >= 4
    hist = _assert_all_off(emu)
    changes = [k for k in range(1, s.n_steps) if not np.array_equal(s.masks[k], s.masks[k - 1])]
    assert len([h for h in hist if h.cause == "set_pattern"]) == len(changes)


def _fail_at(emu, step, units):
    """A hook: after step ``step`` was acknowledged, these motor units fail on the device (and
    the hook returns once the device has acted on it, so its FAULT precedes the next reply)."""
    from dma_opt.hardware.protocol import Flag

    def hook(k):
        if k == step:
            for u in units:
                emu.fail_motor_unit(*u)
            t_end = time.monotonic() + 5.0
            while (not emu.snapshot()[1] & Flag.FAULT or not all(emu.failed[u] for u in units)) \
                    and time.monotonic() < t_end:
                time.sleep(0.001)

    return hook


def _set_patterns_after_fault(emu):
    hist = emu.snapshot()[2]
    first = next(n for n, h in enumerate(hist) if h.cause == "fault")
    return hist[first], [h for h in hist[first + 1:] if h.cause == "set_pattern"]


def test_failed_motor_unit_is_assigned_around_and_the_run_goes_on(tmp_path):
    s = _schedule()
    emu = _emu()
    log = tmp_path / "run.csv"
    # after step 9 motor unit 0 of unit 0 fails; step 10 was prepared with it on (the schedule
    # has [3, 3, 1, 0] from step 8): the device refuses it, the host re-assigns and goes on
    rep = execute_schedule(s, _Hooked(emu, _fail_at(emu, 9, [(0, 0, 0)])), log=log)
    assert [(f.chain, f.unit, f.motor_unit) for f in rep.failures] == [(0, 0, 0)]
    assert rep.timing.steps == s.n_steps and rep.clipped == []
    fault, later = _set_patterns_after_fault(emu)
    assert not fault.masks[0, 0, 0] and later  # held off by the device
    for h in later:
        assert not h.masks[0, 0, 0]  # never energised again
    # every step kept the schedule's counts: the device's outputs have them
    assert [r["counts"] for r in rep.rows] == [
        " ".join(",".join(str(int(n)) for n in ch) for ch in m.sum(axis=-1)) for m in s.masks]
    final = [h.masks for h in later][-1]
    assert np.array_equal(final.sum(axis=-1), s.masks[-1].sum(axis=-1))
    assert "motor unit failed: chain A unit 0 motor unit 0" in log.read_text()
    _assert_all_off(emu)


def test_a_failure_whose_fault_frame_was_lost_is_learnt_from_the_status_and_the_run_goes_on():
    """The device fails motor unit 0 of unit 0 after step 9 but its FAULT frame never reaches
    the host (lost or corrupted on the wire; a device may also refuse first and report after):
    step 10 names the motor unit, the device refuses it (NACK BAD_MASK), the host asks for the
    device's STATUS, learns the failure from its failed mask, re-assigns step 10 and goes on,
    as it does when the FAULT arrives."""
    from dma_opt.hardware.protocol import FaultCode

    s = _schedule()
    emu = _emu()
    real_fault = emu._fault

    def lossy(code, *a):  # the MOTOR_UNIT_FAILED frame is lost on the wire
        if code is not FaultCode.MOTOR_UNIT_FAILED:
            real_fault(code, *a)

    emu._fault = lossy
    be = _Hooked(emu, _fail_at(emu, 9, [(0, 0, 0)]))
    rep = execute_schedule(s, be)
    assert [(f.chain, f.unit, f.motor_unit) for f in rep.failures] == [(0, 0, 0)]
    assert rep.timing.steps == s.n_steps and rep.clipped == [] and be.retransmissions == 0
    _, later = _set_patterns_after_fault(emu)
    assert later and not any(h.masks[0, 0, 0] for h in later)
    assert [r["counts"] for r in rep.rows] == [
        " ".join(",".join(str(int(n)) for n in ch) for ch in m.sum(axis=-1)) for m in s.masks]
    _assert_all_off(emu)


def test_a_refusal_the_status_does_not_explain_is_a_device_fault():
    """BAD_MASK with no failed motor unit in the device's STATUS: not a failure the run can go
    around, so the run stops (every solenoid off) with the refusal."""
    emu = _emu()
    real_handle = emu._handle

    def refuses_step_3(msg):  # a device that refuses step 3 for no reason it reports
        from dma_opt.hardware.protocol import MsgType, NackReason

        if msg.type is MsgType.SET_PATTERN and msg["step"] == 3:
            emu._send(emu._nack(msg, NackReason.BAD_MASK))
            return
        real_handle(msg)

    emu._handle = refuses_step_3
    with pytest.raises(DeviceFault, match="BAD_MASK"):
        execute_schedule(_schedule(), EmulatorBackend(emu, CHAIN, ack_timeout=ACK))
    _assert_all_off(emu)


def test_a_timed_failure_is_applied_before_the_first_frame_after_its_time():
    """``fail_motor_unit_at``: the serving thread fails the motor unit before it handles any
    frame that arrives at or after its time, so every step planned after it finds it failed."""
    s = _schedule()
    emu = _emu()
    emu.fail_motor_unit_at(0.045, 0, 0, 0)
    rep = execute_schedule(s, EmulatorBackend(emu, CHAIN, ack_timeout=ACK))
    assert [(f.chain, f.unit, f.motor_unit) for f in rep.failures] == [(0, 0, 0)]
    ((c, i, j, t_dev),) = emu.failures_applied
    assert (c, i, j) == (0, 0, 0)
    assert t_dev - emu._origin >= 0.045  # not before its time (after the first command)
    # no state driven after it has the motor unit on; the schedule's counts were all kept
    later = [h for h in emu.snapshot()[2] if h.cause == "set_pattern" and h.device_time > t_dev]
    assert later and not any(h.masks[0, 0, 0] for h in later)
    assert [r["counts"] for r in rep.rows] == [
        " ".join(",".join(str(int(n)) for n in ch) for ch in m.sum(axis=-1)) for m in s.masks]
    with pytest.raises(Exception, match="after must be >= 0"):
        emu.fail_motor_unit_at(-1.0, 0, 0, 0)
    _assert_all_off(emu)


def test_counts_above_the_healthy_motor_units_are_clipped_and_recorded():
    s = _schedule()  # unit 1 asks for 3 motor units in steps 8..15
    emu = _emu()
    dead = [(0, 1, j) for j in range(4)]  # unit 1 keeps 2 healthy motor units
    rep = execute_schedule(s, _Hooked(emu, _fail_at(emu, 9, dead)))
    assert sorted((f.unit, f.motor_unit) for f in rep.failures) == [(1, j) for j in range(4)]
    assert rep.clipped == list(range(10, 16))
    _, later = _set_patterns_after_fault(emu)
    for h in later:
        assert not h.masks[0, 1, :4].any()
    counts = [r["counts"] for r in rep.rows]
    assert counts[10:16] == ["3,2,1,0"] * 6 and counts[16:] == ["1,0,0,0"] * (s.n_steps - 16)
    _assert_all_off(emu)


def test_safety_faults_still_stop_the_run():
    """A watchdog trip reported mid-run is a safety fault: all off, then the error."""
    emu = _emu(watchdog_timeout=0.05)

    def hook(step):
        if step == 9:
            time.sleep(0.3)  # the host goes silent past the watchdog

    with pytest.raises(DeviceFault, match="WATCHDOG"):
        execute_schedule(_schedule(), _Hooked(emu, hook, ack_timeout=ACK))
    _assert_all_off(emu)
    assert emu.watchdog_trips == 1


def test_acknowledges_while_the_plant_integration_is_slow():
    """Answer first, simulate after: with 0.3 s of injected work in every integration of the
    plant (holding the interpreter lock), every request is still acknowledged at the first
    attempt within a 0.15 s bound, and the commands still reach the plant in order."""
    emu = _emu(faults=EmulatorFaults(plant_work=0.3), watchdog_timeout=5.0)
    with emu:
        be = SerialBackend(emu.port, CHAIN, ack_timeout=0.15, retries=0)
        be.open()
        on = np.zeros((1, 4, 6), dtype=bool)
        on[0, 0, :2] = True
        for k in range(6):
            be.write(k, 0.01 * k, on if k % 2 else ~on & emu.valid)
            ack = be.measure(0.01 * k)
            assert 0.05 < ack.position < 0.12
        be.all_off()
        assert be.retransmissions == 0
        # the plant thread was busy all along: at most one integration per 0.3 s of work
        assert emu.plant.t < emu.device_time() - emu._origin
        be.close()
    hist = _assert_all_off(emu)
    assert [h.cause for h in hist] == ["set_pattern"] * 6 + ["all_off"]


def test_real_time_plant_gets_every_output_change_at_its_time():
    """The plant thread applies the outputs at the device time they changed: the plant's
    command history is the device's output history."""
    emu = _emu(watchdog_timeout=5.0)
    with emu:
        be = SerialBackend(emu.port, CHAIN, ack_timeout=ACK)
        be.open()
        on = np.zeros((1, 4, 6), dtype=bool)
        for k in range(5):
            on[0, k % 4, k % 6] = True
            be.write(k, 0.01 * k, on)
            time.sleep(0.005)
        be.all_off()
        be.close()
    hist = _assert_all_off(emu)
    plant = emu.plant
    # the plant's commands, after its start state, are the device's outputs at their times
    assert len(plant._cmd_seq) - 1 == len(hist)
    for h, t_cmd, m in zip(hist, plant._cmd_times[1:], plant._cmd_seq[1:], strict=True):
        assert t_cmd == pytest.approx(h.device_time - emu._origin, abs=1e-9)
        assert np.array_equal(m[0], h.masks[0])
