"""The controller in its own process: same answers as in process, errors carried back, a dead
child named, and the deadline fallback working across the process boundary."""

from __future__ import annotations

import multiprocessing
import os
import signal

import numpy as np
import pytest

if "fork" not in multiprocessing.get_all_start_methods():
    pytest.skip("IsolatedController needs fork (POSIX)", allow_module_level=True)

from dma_opt.control.baseline import BaselineController, BaselineSettings
from dma_opt.errors import ParameterError
from dma_opt.hardware.executor import DeadlineController
from dma_opt.hardware.isolated import ControllerProcessError, IsolatedController
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.sim.protocol import Measurement

CHAIN = default_chain()
LOAD = ReturnSpringLoad()
DT = 0.01


def _measurements(n):
    # a position that falls past the reference and back: the baseline switches several times
    x = 0.095 - 0.006 * np.sin(np.linspace(0, 2 * np.pi, n))
    return [Measurement(t=k * DT, position=float(x[k]), velocity=None,
                        commanded=(np.zeros(CHAIN.n_units, dtype=np.int64),), effective=())
            for k in range(n)]


def _baseline():
    return BaselineController((CHAIN,), LOAD, BaselineSettings(reference=0.09, control_period=DT))


def test_isolated_answers_exactly_as_in_process():
    ms = _measurements(60)
    local = _baseline()
    local.reset()
    want = [np.asarray(local.step(m)).copy() for m in ms]
    assert len({tuple(w.tolist()) for w in want}) > 1  # the sequence is not trivial
    with IsolatedController(_baseline()) as iso:
        iso.reset()
        got = [np.asarray(iso.step(m)) for m in ms]
        assert len(iso.infos) == len(ms)
    for k, (a, b) in enumerate(zip(want, got, strict=True)):
        assert np.array_equal(a, b), f"step {k}: {a} in process, {b} isolated"


class _Pid:
    """Returns all off; its last_info is the process it ran in; raises on request."""

    def __init__(self, fail_at=None, exc=None):
        self.k, self.fail_at, self.exc, self.last_info = 0, fail_at, exc, None

    def reset(self):
        self.k = 0

    def step(self, m):
        k, self.k = self.k, self.k + 1
        if k == self.fail_at:
            raise self.exc
        self.last_info = os.getpid()
        return np.zeros(CHAIN.n_units, dtype=np.int64)


def test_isolated_runs_in_another_process_and_carries_errors_back():
    ms = _measurements(4)
    with IsolatedController(_Pid(fail_at=1, exc=ParameterError("reference must be > 0"))) as iso:
        iso.step(ms[0])
        assert iso.last_info == iso.pid != os.getpid()
        with pytest.raises(ParameterError, match="reference must be > 0"):
            iso.step(ms[1])
        iso.step(ms[2])  # the child goes on serving after an error
        assert iso.infos == [iso.pid, iso.pid]


class _Unpicklable(Exception):
    def __init__(self, lock):
        super().__init__("holds a lock")
        self.lock = lock

    def __reduce__(self):
        raise TypeError("cannot pickle")


def test_an_exception_that_does_not_pickle_is_named():
    import threading

    with IsolatedController(_Pid(fail_at=0, exc=_Unpicklable(threading.Lock()))) as iso, \
            pytest.raises(ControllerProcessError, match="_Unpicklable: holds a lock"):
        iso.step(_measurements(1)[0])


def test_a_dead_child_is_an_error_not_a_hang():
    iso = IsolatedController(_Pid())
    try:
        os.kill(iso.pid, signal.SIGKILL)
        iso._proc.join(5.0)
        with pytest.raises(ControllerProcessError, match="is gone"):
            iso.step(_measurements(1)[0])
    finally:
        iso.close()
    with pytest.raises(ControllerProcessError, match="closed"):
        iso.step(_measurements(1)[0])


class _Hangs:
    """Pattern (2, 0, 0, 0); step 2 waits for ``release`` (an event shared with the parent)."""

    def __init__(self, release):
        self.release, self.k = release, 0

    def reset(self):
        self.k = 0

    def step(self, m):
        if self.k == 2:
            self.release.wait(10.0)
        self.k += 1
        return np.array([2, 0, 0, 0])


class _Fallback:
    def __init__(self, hook):
        self.hook, self.k = hook, 0

    def reset(self):
        self.k = 0

    def step(self, m):
        self.hook(self.k)
        self.k += 1
        return np.array([0, 1, 0, 0])


def test_deadline_falls_back_when_the_isolated_primary_is_late():
    release = multiprocessing.get_context("fork").Event()
    iso = IsolatedController(_Hangs(release))

    def hook(k):
        if k == 3:  # let the hung step finish in the child, and wait until its answer is in
            release.set()
            assert iso._conn.poll(10.0)

    dc = DeadlineController(iso, _Fallback(hook), deadline=0.3)
    try:
        got = [tuple(int(n) for n in np.asarray(dc.step(m))) for m in _measurements(7)]
    finally:
        dc.close()
        iso.close()
    # steps 2 and 3 fell back (2 hung, 3 found the child still busy); the late answer of step 2
    # was taken at step 4 and dropped; from step 4 the primary answers again
    assert dc.fell_back == [2, 3]
    assert got == [(2, 0, 0, 0)] * 2 + [(0, 1, 0, 0)] * 2 + [(2, 0, 0, 0)] * 3
    assert len(iso.infos) == 6  # every answer, the dropped one too
    assert not iso.busy


def test_begin_and_poll_step():
    release = multiprocessing.get_context("fork").Event()
    with IsolatedController(_Hangs(release)) as iso:
        ms = _measurements(4)
        iso.step(ms[0])
        iso.step(ms[1])
        iso.begin_step(ms[2])  # hangs in the child
        assert iso.poll_step(0.05) == (False, None) and iso.busy
        with pytest.raises(ControllerProcessError, match="busy"):
            iso.begin_step(ms[3])
        release.set()
        done, out = iso.poll_step(10.0)
        assert done and tuple(out) == (2, 0, 0, 0) and not iso.busy
        iso.reset()  # the child's controller starts over
        assert iso.infos == [] and tuple(iso.step(ms[0])) == (2, 0, 0, 0)


def test_a_refused_realtime_priority_is_an_error_at_construction():
    with pytest.raises(ParameterError, match="realtime priority must be an integer"):
        IsolatedController(_Pid(), realtime_priority=1000)


class _Timed:
    """Takes ``deadline=`` and has a plan: answers ``[k, 0, 0, 0]``, reports the deadline it got
    as its ``last_info`` and ``[k + 1, ...]``, ``[k + 2, ...]`` as its ``plan_ahead``."""

    def __init__(self):
        self.k, self.last_info, self.plan_ahead = 0, None, ()

    def reset(self):
        self.k = 0

    def step(self, m, deadline=None, applied=None):
        self.last_info = deadline if applied is None else (deadline, list(applied))
        self.plan_ahead = (np.array([self.k + 1, 0, 0, 0]), np.array([self.k + 2, 0, 0, 0]))
        self.k += 1
        return np.array([self.k - 1, 0, 0, 0])


def test_the_deadline_goes_to_the_child_and_its_plan_comes_back():
    ms = _measurements(3)
    with IsolatedController(_Timed()) as iso:
        assert iso.takes_deadline
        assert list(iso.step(ms[0], deadline=123.5)) == [0, 0, 0, 0]
        assert iso.last_info == 123.5
        assert [list(p) for p in iso.plan_ahead] == [[1, 0, 0, 0], [2, 0, 0, 0]]
        iso.step(ms[1])  # no deadline: the child's step gets none
        assert iso.last_info is None and list(iso.plan_ahead[0]) == [2, 0, 0, 0]
        iso.step(ms[2], deadline=7.0, applied=np.array([0, 1, 0, 0]))
        assert iso.takes_applied and iso.last_info == (7.0, [0, 1, 0, 0])
    with IsolatedController(_baseline()) as iso:  # a controller without deadline= or a plan
        assert not iso.takes_deadline and not iso.takes_applied
        iso.step(ms[0], deadline=1.0, applied=np.zeros(4, dtype=int))
        assert iso.plan_ahead == ()
