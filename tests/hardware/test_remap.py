"""Open-loop re-assignment after a motor unit fails uses the schedule's own assignment settings
(its duty limit), carried in its provenance through every file format, and continues the duty
history of the states already written."""

from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest

from dma_opt.hardware import (
    AssignmentSettings,
    ScheduleError,
    dumps_schedule,
    loads_schedule,
    schedule_from_counts,
)
from dma_opt.hardware.backends import DryRunBackend, MotorUnitFailure
from dma_opt.hardware.executor import execute_schedule, schedule_assignment
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad

CHAIN = default_chain()
LOAD = ReturnSpringLoad()
DT = 0.01
DUTY = AssignmentSettings(duty_limit=0.5, duty_window=12)


def _schedule(assignment=DUTY, K=60):
    counts = np.zeros((K, 4), dtype=int)
    counts[2:] = [2, 1, 0, 0]  # unit 0 holds 2 of 6 motor units on: the duty limit rotates them
    return schedule_from_counts(CHAIN, LOAD, counts, DT, assignment=assignment)


class _FailsAfter(DryRunBackend):
    """A dry run whose motor unit ``unit`` fails once step ``step`` has been written."""

    def __init__(self, step, unit):
        super().__init__(CHAIN)
        self.step, self.unit, self._new = step, unit, []

    def send_prepared(self, prepared):
        ack = super().send_prepared(prepared)
        if prepared[0] == self.step:
            self._healthy[self.unit] = False
            self._new = [MotorUnitFailure(*self.unit, device_time=0.0)]
        return ack

    def take_failures(self):
        out, self._new = self._new, []
        return out


def _max_on_in_window(masks, W):
    """Largest number of steps any motor unit is on within any W consecutive steps."""
    m = np.asarray(masks, dtype=int)
    c = np.concatenate([np.zeros((1, *m.shape[1:]), dtype=int), np.cumsum(m, axis=0)])
    return int((c[W:] - c[:-W]).max())


@pytest.mark.parametrize("fmt", ["json", "csv", "parquet", "header"])
def test_the_assignment_settings_round_trip_in_every_format(fmt):
    if fmt == "parquet" and importlib.util.find_spec("pyarrow") is None:
        pytest.skip("Parquet needs the 'parquet' extra (pyarrow)")
    s = _schedule(AssignmentSettings(duty_limit=0.5, duty_window=12, force_tolerance=0.25))
    back = loads_schedule(dumps_schedule(s, fmt), fmt)  # the checksum is checked on load
    assert back.checksum() == s.checksum()
    got = schedule_assignment(back)
    assert (got.duty_limit, got.duty_window, got.force_tolerance) == (0.5, 12, 0.25)
    act = s.actuator
    assert (got.switch_on_time, got.switch_off_time) == (act["switch_on_time"],
                                                         act["switch_off_time"])


def test_a_schedule_without_them_gets_the_defaults_and_bad_ones_are_refused():
    old = dataclasses.replace(_schedule(), notes={})  # a file from before they were carried
    got = schedule_assignment(old)
    assert (got.duty_limit, got.duty_window, got.force_tolerance) == (1.0, 100, None)
    for notes, match in [({"assignment": {"duty_limit": 2.0}}, "duty_limit must be in"),
                         ({"assignment": {"duty_cycle": 0.5}}, "unknown key 'duty_cycle'"),
                         ({"assignment": [0.5]}, "must be a table")]:
        bad = dataclasses.replace(_schedule(), notes=notes)
        with pytest.raises(ScheduleError, match=match):
            schedule_assignment(bad)
        be = DryRunBackend(CHAIN)
        with pytest.raises(ScheduleError, match=match):
            execute_schedule(bad, be)
        assert be.writes == []  # refused before anything was written


def test_reassignment_after_a_failure_keeps_the_schedules_duty_limit():
    s = _schedule()
    W, cap = DUTY.duty_window, 6  # at most 6 of any 12 consecutive steps on
    assert _max_on_in_window(s.masks, W) <= cap  # the schedule itself keeps it
    be = _FailsAfter(9, (0, 0, 0))
    rep = execute_schedule(s, be)
    written = np.array([m for _, _, m in be.writes])
    assert len(written) == s.n_steps and [(f.unit, f.motor_unit) for f in rep.failures] == [(0, 0)]
    assert not written[10:, 0, 0, 0].any()  # the failed motor unit is never energised again
    assert np.array_equal(written.sum(axis=-1), s.masks.sum(axis=-1))  # the counts kept
    # the duty limit holds across the failure, over every window of 12 written steps
    assert _max_on_in_window(written, W) <= cap
    # without the schedule's settings (a file from before they were carried) the re-assignment
    # keeps the same two motor units on to the end: that is what carrying them changes
    old = dataclasses.replace(s, notes={})
    be_old = _FailsAfter(9, (0, 0, 0))
    execute_schedule(old, be_old)
    written_old = np.array([m for _, _, m in be_old.writes])
    assert _max_on_in_window(written_old, W) > cap
