"""Closed loop on a device: the emulator matches the simulator; deadlines fall back; fail safe."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("serial", reason="the serial path needs the 'hardware' extra (pyserial)")
pytest.importorskip("cobs", reason="the wire protocol needs the 'hardware' extra (cobs)")

from dma_opt.control.baseline import BaselineController, BaselineSettings
from dma_opt.hardware.backends import EmulatorBackend
from dma_opt.hardware.emulator import DeviceEmulator
from dma_opt.hardware.executor import (
    AssignedController,
    DeadlineController,
    PositionOnlyPlant,
    run_on_device,
)
from dma_opt.model import default_chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad
from dma_opt.sim import Plant, run_loop

CHAIN = default_chain()
DT = 0.01


def _compare(chains, load, make_controller, x0, t_final, latency=None):
    ch = chains if len(chains) > 1 else chains[0]
    sim = run_loop(PositionOnlyPlant(Plant(ch, load, x0, 0.0), command_latency=latency,
                                     control_period=DT),
                   AssignedController(make_controller(), chains, DT), t_final, control_period=DT,
                   measure_velocity=False)
    # no deadline here: a slow step (busy CI machine) must not trip the watchdog, nor skip an
    # instant (the comparison needs every one: "run-late")
    emu = DeviceEmulator(ch, load, x0, lockstep=True, watchdog_timeout=30.0)
    dev = run_on_device(EmulatorBackend(emu, chains, ack_timeout=0.5), chains,
                        AssignedController(make_controller(), chains, DT), t_final,
                        control_period=DT, overrun="run-late", command_latency=latency)
    assert dev.skipped == []
    assert len(dev.steps) == len(sim.steps) == round(t_final / DT)
    xs = np.array([s.x for s in sim.steps])
    # the same loop: positions agree to rounding (t_us is whole microseconds on the wire)
    np.testing.assert_allclose(dev.x, xs, rtol=0, atol=1e-12)
    for a, b in zip(sim.steps, dev.steps, strict=True):
        for ca, cb in zip(a.commanded, b.commanded, strict=True):
            assert np.array_equal(ca, cb)
    # and the emulator's outputs were exactly the simulator's commanded masks
    _, _, hist = emu.snapshot()
    sim_masks = sim.command_masks_seq
    dev_masks = [h.masks for h in hist if h.cause == "set_pattern"]
    assert len(dev_masks) == len(sim_masks) - 1  # the simulator's first entry is its start state
    for m_sim, m_dev in zip(sim_masks[1:], dev_masks, strict=True):
        for c, mc in enumerate(m_sim):
            assert np.array_equal(m_dev[c, : mc.shape[0], : mc.shape[1]], mc)
    assert hist[-1].cause == "all_off" and not hist[-1].masks.any()
    return sim, dev


@pytest.mark.parametrize("latency", [None, 0.006])
def test_baseline_on_emulator_matches_simulator(latency):
    """Also with every pattern written 6 ms after its instant: the emulator applies it then
    (the frame's time), as the simulator's PositionOnlyPlant(command_latency=...) does."""
    load = ReturnSpringLoad()
    bs = BaselineSettings(reference=0.09, control_period=DT)
    sim, _ = _compare((CHAIN,), load, lambda: BaselineController((CHAIN,), load, bs), 0.095, 0.4,
                      latency)
    assert len({tuple(s.commanded[0]) for s in sim.steps}) > 3  # the loop really switched


def test_antagonistic_baseline_on_emulator_matches_simulator():
    load = AntagonisticLoad()
    bs = BaselineSettings(reference=0.095, control_period=DT)
    chains = (CHAIN, CHAIN)
    _compare(chains, load, lambda: BaselineController(chains, load, bs), 0.090, 0.25)


@pytest.mark.slow
@pytest.mark.parametrize("latency", [None, 0.006])
def test_mpc_on_emulator_matches_simulator(latency):
    from dma_opt.control.mpc.controller import HybridMPCOptions
    from dma_opt.studies.mpc_study import default_settings, make_mpc

    load = ReturnSpringLoad()
    s = default_settings(0.09, horizon=5)
    opts = HybridMPCOptions(control_period=DT, latency=latency or 0.0)
    _compare((CHAIN,), load, lambda: make_mpc((CHAIN,), load, s, opts), 0.095, 0.2, latency)


class _Counts:
    def __init__(self, pattern, hook=None):
        self.pattern = np.asarray(pattern)
        self.hook = hook
        self.k = 0

    def reset(self):
        self.k = 0

    def step(self, m):
        if self.hook is not None:
            self.hook(self.k)
        self.k += 1
        return self.pattern


def test_deadline_falls_back_and_records_the_steps():
    released = threading.Event()
    holder = {}

    def primary_hook(k):
        if k == 2:
            released.wait(10.0)  # the controller hangs at step 2

    def fallback_hook(k):
        if k == 4:  # let the hung call finish, and wait until it has
            released.set()
            while not holder["dc"]._busy.done():
                time.sleep(0.001)

    primary = _Counts([2, 0, 0, 0], primary_hook)
    fallback = _Counts([0, 1, 0, 0], fallback_hook)
    dc = DeadlineController(primary, fallback, deadline=0.5)
    holder["dc"] = dc
    emu = DeviceEmulator(CHAIN, ReturnSpringLoad(), 0.095, lockstep=True, watchdog_timeout=5.0)
    try:
        run = run_on_device(EmulatorBackend(emu, (CHAIN,), ack_timeout=0.5), (CHAIN,), dc, 0.08,
                            control_period=DT, overrun="run-late")  # every instant, however late
    finally:
        dc.close()
    assert dc.fell_back == [2, 3]
    got = [tuple(int(n) for n in s.commanded[0]) for s in run.steps]
    assert got == [(2, 0, 0, 0)] * 2 + [(0, 1, 0, 0)] * 2 + [(2, 0, 0, 0)] * 4
    assert not emu.snapshot()[0].any()


def test_fallback_marked_in_device_log(tmp_path):
    """run_on_device with fallback= wires the deadline controller to the log."""
    ev = threading.Event()
    primary = _Counts([1, 0, 0, 0], lambda k: ev.wait(10.0) if k == 1 else None)
    fallback = _Counts([0, 0, 0, 0], lambda k: ev.set() if k == 3 else None)
    emu = DeviceEmulator(CHAIN, ReturnSpringLoad(), 0.095, lockstep=True, watchdog_timeout=5.0)
    log = tmp_path / "loop.csv"
    run = run_on_device(EmulatorBackend(emu, (CHAIN,), ack_timeout=0.5), (CHAIN,), primary, 0.05,
                        control_period=DT, fallback=fallback, deadline=0.3, log=log,
                        overrun="run-late")
    assert 1 in run.fell_back and 2 in run.fell_back and 0 not in run.fell_back
    import pandas as pd

    df = pd.read_csv(log, comment="#")
    assert list(df.loc[df["fallback"] == 1, "step"]) == run.fell_back


def test_deadline_must_be_below_the_watchdog():
    from dma_opt.errors import ParameterError

    emu = DeviceEmulator(CHAIN, ReturnSpringLoad(), 0.095, watchdog_timeout=0.1)
    with pytest.raises(ParameterError, match="watchdog"):
        run_on_device(EmulatorBackend(emu, (CHAIN,), ack_timeout=0.5), (CHAIN,),
                      _Counts([1, 0, 0, 0]), 0.05, control_period=DT,
                      fallback=_Counts([0, 0, 0, 0]), deadline=0.08)
    assert not any(h.masks.any() for h in emu.history)


def test_exception_in_controller_leaves_everything_off():
    def boom(k):
        if k == 5:
            raise RuntimeError("controller crashed")

    emu = DeviceEmulator(CHAIN, ReturnSpringLoad(), 0.095, lockstep=True)
    with pytest.raises(RuntimeError, match="controller crashed"):
        run_on_device(EmulatorBackend(emu, (CHAIN,), ack_timeout=0.5), (CHAIN,), _Counts([3, 3, 0, 0], boom), 0.2,
                      control_period=DT)
    _, _, hist = emu.snapshot()
    assert hist[0].masks.any() and hist[-1].cause == "all_off" and not hist[-1].masks.any()


def test_no_sensor_is_refused_before_energising():
    from dma_opt.hardware.errors import LinkError

    emu = DeviceEmulator(CHAIN, ReturnSpringLoad(), 0.095, sensor=False)
    with pytest.raises(LinkError, match="no position"):
        run_on_device(EmulatorBackend(emu, (CHAIN,), ack_timeout=0.5), (CHAIN,), _Counts([3, 0, 0, 0]), 0.1,
                      control_period=DT)
    assert not any(h.masks.any() for h in emu.history)


class _HookedWrites(EmulatorBackend):
    def __init__(self, emu, hook):
        super().__init__(emu, (CHAIN,), ack_timeout=0.5)
        self.hook = hook

    def send_prepared(self, fields):
        ack = super().send_prepared(fields)
        self.hook(fields["step"])
        return ack


@pytest.mark.parametrize("when", ["during the controller", "after the write"])
def test_closed_loop_goes_on_after_a_motor_unit_fails(tmp_path, when):
    """The controller keeps its count; the failed motor unit is never energised again; a count
    above the unit's healthy motor units is clipped to them and recorded.

    "during the controller": the fault arrives between the measurement and the write, so the
    device refuses the write and the host re-assigns it; "after the write": it arrives with the
    next measurement and the next assignment already avoids it."""
    emu = DeviceEmulator(CHAIN, ReturnSpringLoad(), 0.095, lockstep=True, watchdog_timeout=5.0)

    def fail(k):
        if k == 5:
            emu.fail_motor_unit(0, 0, 0)
            t_end = time.monotonic() + 5.0
            while not emu.failed[0, 0, 0] and time.monotonic() < t_end:
                time.sleep(0.001)

    ctl = _Counts([6, 2, 0, 0], fail if when == "during the controller" else None)
    be = EmulatorBackend(emu, (CHAIN,), ack_timeout=0.5) if when == "during the controller" \
        else _HookedWrites(emu, fail)
    log = tmp_path / "loop.csv"
    run = run_on_device(be, (CHAIN,), ctl, 0.12, control_period=DT, overrun="run-late", log=log)
    first = 5 if when == "during the controller" else 6  # the first step without it
    assert [(f.chain, f.unit, f.motor_unit) for f in run.failures] == [(0, 0, 0)]
    got = [tuple(int(n) for n in s.commanded[0]) for s in run.steps]
    assert got == [(6, 2, 0, 0)] * first + [(5, 2, 0, 0)] * (12 - first)
    assert run.clipped == list(range(first, 12))
    hist = emu.snapshot()[2]
    k = next(n for n, h in enumerate(hist) if h.cause == "fault")
    assert not any(h.masks[0, 0, 0] for h in hist[k:])
    assert hist[-1].cause == "all_off" and not hist[-1].masks.any()
    import pandas as pd

    df = pd.read_csv(log, comment="#")
    assert list(df["clipped"]) == [0] * first + [1] * (12 - first)
    text = log.read_text()
    assert "motor unit failed: chain A unit 0 motor unit 0" in text
    assert f"step {first}: counts [6,2,0,0] clipped to [5,2,0,0]" in text


class _Planner:
    """A primary with a plan: pattern ``[k+1, 0, 0, 0]`` at its k-th answer and, as
    ``plan_ahead``, the next ``ahead`` instants ``[k+2, ...]``, ``[k+3, ...]`` (capped at 6);
    it hangs at the steps in ``hang`` until ``release`` is set; records the deadlines it got."""

    def __init__(self, hang, release, ahead=2):
        self.hang, self.release, self.ahead = set(hang), release, ahead
        self.k, self.deadlines, self.plan_ahead, self.last_info = 0, [], (), None
        self.applied = []

    def reset(self):
        self.k = 0

    def step(self, m, deadline=None, applied=None):
        self.deadlines.append(deadline)
        self.applied.append(None if applied is None else [int(n) for n in applied])
        if self.k in self.hang:
            self.release.wait(10.0)
        k, self.k = self.k, self.k + 1
        self.plan_ahead = tuple(np.array([min(k + 1 + i, 6), 0, 0, 0])
                                for i in range(1, self.ahead + 1))
        self.last_info = type("Rec", (), {"gap": 0.01 * (k + 1)})()
        return np.array([min(k + 1, 6), 0, 0, 0])


def test_a_late_primary_applies_its_earlier_plan_before_the_fallback(tmp_path):
    """The primary hangs at step 2 (and is busy at 3, 4, 5): steps 2 and 3 apply its plan of
    step 1 (patterns 3 and 4, plan ages 1 and 2, its gap 0.02), steps 4 and 5 find it used up
    and take the fallback's.  It is released at step 6; when its late answer is in is up to the
    machine, so only the first six steps are checked, and that whenever it is begun again it is
    told what was applied at the step before (the fallback's pattern)."""
    release = threading.Event()
    primary = _Planner({2}, release)
    fallback = _Counts([0, 1, 0, 0], lambda k: release.set() if k == 6 else None)
    emu = DeviceEmulator(CHAIN, ReturnSpringLoad(), 0.095, lockstep=True, watchdog_timeout=5.0)
    log = tmp_path / "loop.csv"
    run = run_on_device(EmulatorBackend(emu, (CHAIN,), ack_timeout=0.5), (CHAIN,), primary, 0.08,
                        control_period=DT, fallback=fallback, deadline=0.5, overrun="run-late",
                        log=log)
    got = [int(s.commanded[0][0]) for s in run.steps]
    assert got[:6] == [1, 2, 3, 4, 0, 0]
    assert [int(s.commanded[0][1]) for s in run.steps][:6] == [0, 0, 0, 0, 1, 1]
    assert run.from_plan == [2, 3] and run.fell_back[:2] == [4, 5]
    assert all(d is not None for d in primary.deadlines)  # it takes deadline=: given it
    assert primary.applied[:3] == [None, None, None]  # its own answers were applied
    assert all(a == [0, 1, 0, 0] for a in primary.applied[3:])  # begun after a fallback step
    import pandas as pd

    df = pd.read_csv(log, comment="#")
    assert list(df["fallback"])[:6] == [0, 0, 0, 0, 1, 1]
    assert list(df["plan_age"].fillna(-1).astype(int))[:6] == [0, 0, 1, 2, -1, -1]
    assert list(df["gap"].round(6).fillna(-1))[:4] == [0.01, 0.02, 0.02, 0.02]


def test_the_deadline_a_primary_gets_is_the_step_start_plus_the_deadline_less_the_margin():
    from dma_opt.sim.protocol import Measurement

    primary = _Planner((), threading.Event())
    dc = DeadlineController(primary, _Counts([0, 0, 0, 0]), deadline=0.25, margin=0.05)
    m = Measurement(t=0.0, position=0.09, velocity=None, commanded=(), effective=())
    try:
        t0 = time.perf_counter()
        dc.step(m)
        t1 = time.perf_counter()
    finally:
        dc.close()
    (due,) = primary.deadlines
    assert t0 + 0.2 <= due <= t1 + 0.2
    with pytest.raises(Exception, match="margin must be in"):
        DeadlineController(primary, _Counts([0, 0, 0, 0]), deadline=0.01, margin=0.01)


class _PlannerMissed(_Planner):
    """A :class:`_Planner` that also takes ``missed=`` (the instants it was busy at)."""

    def __init__(self, hang, release, ahead=2):
        super().__init__(hang, release, ahead)
        self.missed = []

    def step(self, m, deadline=None, applied=None, missed=()):
        self.missed.append([(round(t / DT), [int(n) for n in p]) for t, p in missed])
        return super().step(m, deadline=deadline, applied=applied)


def test_a_primary_that_takes_missed_is_told_each_instant_it_was_busy_at():
    """Hung at step 2 until step 6: told, when begun again, what was applied at its own late
    step (its plan's 3) and, instant by instant, what was applied while it was busy (plan 4,
    then the fallback's)."""
    release = threading.Event()
    primary = _PlannerMissed({2}, release)
    fallback = _Counts([0, 1, 0, 0], lambda k: release.set() if k == 6 else None)
    emu = DeviceEmulator(CHAIN, ReturnSpringLoad(), 0.095, lockstep=True, watchdog_timeout=5.0)
    # 30 steps: released at step 6, the primary is begun again once its late answer is in (step
    # 7 on an idle machine); a CI clone's loaded machine once ended a 12-step run before that
    run = run_on_device(EmulatorBackend(emu, (CHAIN,), ack_timeout=0.5), (CHAIN,), primary, 0.3,
                        control_period=DT, fallback=fallback, deadline=0.5, overrun="run-late")
    assert [int(s.commanded[0][0]) for s in run.steps][:6] == [1, 2, 3, 4, 0, 0]
    assert len(primary.applied) > 3, "the primary was never begun again after its release"
    assert primary.applied[:3] == [None, None, None]
    assert primary.applied[3] == [3, 0, 0, 0]  # at its own (late) step 2
    busy = primary.missed[3]  # the instants 3.. it missed, in order, before it was begun
    assert busy[:3] == [(3, [4, 0, 0, 0]), (4, [0, 1, 0, 0]), (5, [0, 1, 0, 0])]
    assert [k for k, _ in busy] == list(range(3, 3 + len(busy)))
