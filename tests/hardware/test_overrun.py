"""The closed loop's overrun policy on a virtual clock: a slow step costs exactly the instants it
overran, and the grid never drifts.

The clock is virtual (it moves only when a step "spends" time or the loop waits), so every
count and lateness below is exact and independent of the machine running the test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dma_opt.errors import ParameterError
from dma_opt.hardware.backends import Ack, DeviceInfo, actuator_shape
from dma_opt.hardware.executor import Clock, DevicePlant, run_on_device
from dma_opt.model import default_chain

CHAIN = default_chain()
DT = 0.01


class VirtualClock(Clock):
    """Time moves only by :meth:`spend` and by waiting."""

    def __init__(self) -> None:
        super().__init__()
        self.t = 100.0

    def now(self) -> float:
        return self.t

    def wait_until(self, t, idle=None, idle_every=math.inf):
        self.t = max(self.t, t)

    def spend(self, dt: float) -> None:
        self.t += dt


class SensorBackend:
    """A device with a position sensor that answers instantly on the virtual clock."""

    def __init__(self, clock: VirtualClock) -> None:
        self.name = "virtual"
        self.clock = clock
        self.shape = actuator_shape(CHAIN)
        self.writes: list[tuple[int, float]] = []

    def open(self):
        return DeviceInfo(self.name, self.shape, None, np.zeros(self.shape, dtype=bool))

    def _ack(self) -> Ack:
        return Ack(device_time=self.clock.t, position=0.09, sent=self.clock.t,
                   received=self.clock.t)

    def write(self, step, t, masks):
        self.writes.append((step, t))
        return self._ack()

    def measure(self, t):
        return self._ack()

    def heartbeat(self):
        return self._ack()

    def all_off(self):
        pass

    def emergency_stop(self):
        pass

    def reset(self):
        pass

    def close(self):
        pass


class Spender:
    """A controller whose step ``k`` takes ``cost(k)`` seconds of the virtual clock."""

    def __init__(self, clock: VirtualClock, cost) -> None:
        self.clock = clock
        self.cost = cost
        self.k = 0

    def reset(self):
        self.k = 0

    def step(self, m):
        self.clock.spend(self.cost(self.k))
        self.k += 1
        return np.array([1, 0, 0, 0])


def _run(cost, t_final=0.1, **kw):
    clock = VirtualClock()
    be = SensorBackend(clock)
    run = run_on_device(be, (CHAIN,), Spender(clock, cost), t_final, control_period=DT,
                        clock=clock, **kw)
    return run, be


def test_one_slow_step_costs_exactly_the_instants_it_overran(tmp_path):
    # step 3 (instant 3, t = 30 ms) takes 25 ms: it ends at 55 ms, so instants 4 (40 ms) and
    # 5 (50 ms) have passed by more than the 1 ms tolerance; the loop goes on at instant 6
    log = tmp_path / "loop.csv"
    run, be = _run(lambda k: 0.025 if k == 3 else 0.0, log=log)
    assert "# overrun: instant(s) 4..5 skipped (the clock was 15.000 ms past instant 4); " \
           "next instant 6" in log.read_text()
    assert run.skipped == [4, 5]
    assert run.timing.skipped == 2
    instants = [r["instant"] for r in run.rows]
    assert instants == [0, 1, 2, 3, 6, 7, 8, 9]
    assert [r["skipped"] for r in run.rows] == [0, 0, 0, 0, 2, 0, 0, 0]
    # no drift: every step starts on its grid instant, the ones after the overrun too
    np.testing.assert_allclose(run.t, np.array(instants) * DT, rtol=0, atol=1e-12)
    assert all(r["lateness_s"] == pytest.approx(0.0, abs=1e-12) for r in run.rows)
    assert [round(t / DT) for _, t in be.writes] == instants
    # the slow step itself was acknowledged 25 ms after its instant: one missed deadline
    assert run.timing.missed == 1 and run.timing.steps == 8


def test_run_late_policy_runs_every_instant_late():
    run, _ = _run(lambda k: 0.025 if k == 3 else 0.0, overrun="run-late")
    assert run.skipped == [] and len(run.rows) == 10
    late = [r["lateness_s"] for r in run.rows]
    # instants 4 and 5 start when step 3 ends (55 ms): 15 and 5 ms late; then on time again
    np.testing.assert_allclose(late, [0, 0, 0, 0, 0.015, 0.005, 0, 0, 0, 0], atol=1e-12)


def test_a_loop_slightly_slower_than_its_period_stays_on_the_grid():
    # every step takes 1.06 periods: the old loop fell 0.6 ms further behind at every step.
    # Now instant k+1 is run 0.6 ms late (within the 1 ms tolerance), and the one after that,
    # 1.2 ms late, is skipped: the loop runs two instants out of three, forever on the grid
    run, _ = _run(lambda k: 1.06 * DT)
    assert run.skipped == [2, 5, 8]
    assert [r["instant"] for r in run.rows] == [0, 1, 3, 4, 6, 7, 9]
    late = np.array([r["lateness_s"] for r in run.rows])
    np.testing.assert_allclose(late, [0, 0.0006, 0, 0.0006, 0, 0.0006, 0], atol=1e-12)
    assert late.max() <= 0.1 * DT


def test_late_tolerance_sets_what_is_skipped():
    # with a 0.5 ms tolerance the 0.6 ms late instant is skipped too
    run, _ = _run(lambda k: 1.06 * DT, late_tolerance=0.0005)
    assert run.skipped == [1, 3, 5, 7, 9]
    assert [r["instant"] for r in run.rows] == [0, 2, 4, 6, 8]


def test_skip_past_the_end_counts_only_instants_of_the_run():
    run, _ = _run(lambda k: 0.5 if k == 8 else 0.0)  # step 8 runs 0.5 s past the end
    assert run.skipped == [9]
    assert [r["instant"] for r in run.rows] == list(range(9))


def test_bad_policy_settings_are_refused():
    clock = VirtualClock()
    with pytest.raises(ParameterError, match="overrun must be one of skip, run-late"):
        DevicePlant(SensorBackend(clock), CHAIN, DT, clock=clock, overrun="catch-up")
    with pytest.raises(ParameterError, match=r"late_tolerance must be in \[0, control_period"):
        DevicePlant(SensorBackend(clock), CHAIN, DT, clock=clock, late_tolerance=DT)


def test_realtime_section_restores_the_process_settings():
    import gc
    import os
    import sys

    from dma_opt.hardware.executor import realtime_section

    switch = sys.getswitchinterval()
    assert gc.isenabled()
    with realtime_section(switch_interval=0.0007):
        assert not gc.isenabled() and sys.getswitchinterval() == pytest.approx(0.0007)
        assert gc.get_freeze_count() > 0
    assert gc.isenabled() and sys.getswitchinterval() == switch
    assert gc.get_freeze_count() == 0
    with pytest.raises(ParameterError, match=r"realtime priority must be an integer in \[1, 99\]"), \
            realtime_section(priority=0):
        pass
    assert gc.isenabled()
    if not hasattr(os, "sched_setscheduler"):
        pytest.skip("no real-time scheduling policies on this system")
    before = os.sched_getscheduler(0)
    try:
        with realtime_section(priority=3):
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            assert os.sched_getparam(0).sched_priority == 3
            from dma_opt.hardware.executor import Clock

            assert Clock().spin_for() == Clock.SPIN_REALTIME
    except ParameterError as exc:
        assert "does not permit" in str(exc)
        pytest.skip("SCHED_FIFO is not permitted to this process")
    assert os.sched_getscheduler(0) == before


def test_realtime_section_asks_for_a_short_slice_and_gives_it_back():
    from dma_opt.hardware.executor import Clock, _sched_attr, realtime_section

    with pytest.raises(ParameterError, match=r"latency_slice must be in \[0.0001, 0.1\] s"), \
            realtime_section(latency_slice=0.5):
        pass
    before = _sched_attr()
    if before is None:
        pytest.skip("sched_getattr is not available here (not Linux x86_64/aarch64)")
    with realtime_section(latency_slice=0.0002):
        assert _sched_attr() == 200_000
        assert Clock().spin_for() == Clock.SPIN_FAIR  # the normal policy: the short spin
    assert _sched_attr() == before
    with realtime_section(latency_slice=None):
        assert _sched_attr() == before
    assert Clock(spin=0.001).spin_for() == 0.001  # given explicitly: under any policy
    from dma_opt.hardware.executor import set_latency_slice

    with pytest.raises(ParameterError, match="latency slice must be in"):
        set_latency_slice(1.0)
    try:
        assert set_latency_slice(0.0003) == pytest.approx(before * 1e-9)
        assert _sched_attr() == 300_000
    finally:
        _sched_attr(before)
    with pytest.raises(ParameterError, match="spin must be >= 0"):
        Clock(spin=-1.0)


def test_a_command_latency_writes_every_pattern_that_long_after_its_instant():
    """command_latency = 6 ms: every write is sent at t_k + 6 ms exactly, whatever the
    controller took (1 or 4 ms), and its lateness is counted from there."""
    clock = VirtualClock()
    be = SensorBackend(clock)
    run = run_on_device(be, (CHAIN,), Spender(clock, lambda k: 0.004 if k % 2 else 0.001), 0.1,
                        control_period=DT, clock=clock, command_latency=0.006)
    assert [t for _, t in be.writes] == pytest.approx([k * DT + 0.006 for k in range(10)],
                                                      abs=1e-12)
    sent = np.array([r["sent_s"] for r in run.rows])
    np.testing.assert_allclose(sent, 0.006 + DT * np.arange(10), atol=1e-9)
    assert all(abs(r["lateness_s"]) < 1e-9 for r in run.rows)
    assert run.timing.missed == 0 and run.skipped == []
    # a step whose controller takes 8 ms writes at once, 2 ms late; still no missed deadline
    clock = VirtualClock()
    be = SensorBackend(clock)
    run = run_on_device(be, (CHAIN,), Spender(clock, lambda k: 0.008 if k == 3 else 0.001),
                        0.1, control_period=DT, clock=clock, command_latency=0.006)
    assert run.rows[3]["lateness_s"] == pytest.approx(0.002, abs=1e-9)
    assert run.timing.missed == 0 and run.skipped == []
    assert [r["lateness_s"] for r in run.rows[4:]] == pytest.approx([0.0] * 6, abs=1e-9)


def test_a_command_latency_outside_the_period_is_refused():
    clock = VirtualClock()
    for bad in (-0.001, DT, math.nan):
        with pytest.raises(ParameterError, match="command_latency must be in"):
            DevicePlant(SensorBackend(clock), CHAIN, DT, clock=clock, command_latency=bad)
