r"""The executor: play a schedule open loop, or run a controller closed loop, on a backend; fail safe.

Open loop (:func:`execute_schedule`): step ``k`` is checked and packed ahead of its time and
written at ``t_0 + times[k]`` on the host's monotonic clock (sleep, then spin the last ``spin``
seconds).  For every step the log records the planned time, the actual send time, the
acknowledgement time and the device time; the :class:`TimingSummary` gives the lateness
``send - planned`` (median, p99, max) and the missed deadlines (steps acknowledged later than
``planned + deadline``, default one control period).  One control period after the last step
every solenoid is switched off.

Closed loop (:class:`DevicePlant`, :func:`run_on_device`): the device is a
:class:`~dma_opt.sim.protocol.PlantInterface` for :func:`dma_opt.sim.run_loop`: ``advance(t)``
goes to the next control instant and waits for it (heartbeats while waiting), ``measure()``
reads the position, ``command`` assigns motor units and writes.  Overrun policy (class
:class:`DevicePlant`): a step that ends late does not shift the period grid; the instants it
overran by more than ``late_tolerance`` are skipped, counted and logged, and the loop goes on at
the next instant on the grid.  :class:`DeadlineController` gives the controller a deadline per
step and uses a fallback controller's pattern when it passes, recording which steps fell back.

The timed loops run inside :func:`realtime_section`: the garbage collector frozen and off
(young generations collected while waiting with time to spare), a 0.5 ms thread switch
interval, a short fair-scheduler slice (0.1 ms), and optionally the ``SCHED_FIFO`` real-time
policy.

A motor unit the device reports failed during a run (FAULT MOTOR_UNIT_FAILED) does not stop it:
the counts are assigned to the unit's healthy motor units from then on (a write the device
refused because it named the unit is re-assigned and sent again), counts above the healthy
motor units are clipped, and both are recorded (``failures``, ``clipped``).

Safety (:func:`safe_session`): on any exception, Ctrl-C (``KeyboardInterrupt``), SIGTERM (turned
into :class:`Terminated`), a lost link, a missed acknowledgement or a safety fault (watchdog,
emergency stop), every solenoid is switched off (ALL_OFF, retried; if the link is gone the
device's watchdog does it) and then the error is raised.  Logs (:class:`StepLog`) are written
through after every step, so a crash loses at most the step in flight.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import numpy as np

from dma_opt.errors import ParameterError
from dma_opt.hardware.assign import Assigner, AssignmentSettings
from dma_opt.hardware.backends import Backend, actuator_shape
from dma_opt.hardware.errors import DeviceFault, LinkError, MotorUnitFailed
from dma_opt.hardware.schedule import Schedule, check_schedule
from dma_opt.interrupt import Interrupted
from dma_opt.model.chain import Chain
from dma_opt.sim.protocol import Measurement

__all__ = [
    "AssignedController",
    "DeadlineController",
    "DevicePlant",
    "DeviceRun",
    "ExecutionReport",
    "PositionOnlyPlant",
    "StepLog",
    "Terminated",
    "TimingSummary",
    "execute_schedule",
    "realtime_section",
    "run_on_device",
    "safe_session",
    "schedule_assignment",
    "set_latency_slice",
    "set_realtime_priority",
]


class Terminated(Interrupted):
    """The process received SIGTERM during a run (every solenoid was switched off).

    An :class:`dma_opt.interrupt.Interrupted` with ``signum = SIGTERM`` (so a
    ``KeyboardInterrupt``): a batch system or service manager that stops a run gets the exit
    status of a stop (143), not of bad input.
    """

    def __init__(self) -> None:
        super().__init__(signal.SIGTERM)


# --- logs ---------------------------------------------------------------------------------------
class StepLog:
    """A CSV log appended and flushed one row at a time (``fsync`` optional).

    Every row is formatted into one line and handed to the operating system with a single
    ``os.write`` on a descriptor opened with ``O_APPEND`` (no Python buffer to flush): a crash
    loses at most the row in flight, and a row costs one system call.

    Parameters
    ----------
    path : path-like or None
        The file (appended to; the header is written when the file is new or empty).  None keeps
        rows in memory only.
    columns : sequence of str
        Column names.
    fsync : bool
        Also ``os.fsync`` after every row (survives a power cut, costs a disk flush per step).
    """

    def __init__(self, path: str | os.PathLike[str] | None, columns: Sequence[str], *,
                 fsync: bool = False) -> None:
        self.columns = list(columns)
        self.rows: list[dict[str, Any]] = []
        self.path = None if path is None else Path(path)
        self._fd: int | None = None
        self._fsync = bool(fsync)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            new = not self.path.exists() or self.path.stat().st_size == 0
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            if new:
                self._write(",".join(_csv_field(c) for c in self.columns) + "\n")

    def _write(self, line: str) -> None:
        if self._fd is None:
            return
        data = line.encode("utf-8")
        while data:  # a regular file takes it whole; loop for the rare short write
            n = os.write(self._fd, data)
            data = data[n:]
        if self._fsync:
            os.fsync(self._fd)

    def append(self, row: dict[str, Any]) -> None:
        """Add one row (missing columns empty) and write it through.

        Parameters
        ----------
        row : dict
            Values by column name.
        """
        self.rows.append(row)
        if self._fd is not None:
            self._write(",".join([_csv_field(row.get(c)) for c in self.columns]) + "\n")

    def note(self, text: str) -> None:
        """A comment line (``# ...``), e.g. the fail-safe event; written through.

        Parameters
        ----------
        text : str
            The comment (one line).
        """
        self._write("# " + text.replace("\n", " ") + "\n")

    def close(self) -> None:
        """Close the file."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _csv_field(v: Any) -> str:
    """One CSV field: empty for None, ``repr`` for floats (exact), quoted when needed."""
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    t = str(v)
    if any(ch in t for ch in ',"\n\r'):
        return '"' + t.replace('"', '""') + '"'
    return t


# sched_setattr / sched_getattr system call numbers (Linux), by machine
_SCHED_ATTR_SYSCALLS = {"x86_64": (314, 315), "aarch64": (274, 275)}
_SCHED_ATTR_FORMAT = "IIQiIQQQII"  # struct sched_attr (SCHED_ATTR_SIZE_VER1, 56 bytes)


def _sched_attr(new_slice_ns: int | None = None) -> int | None:
    """The calling thread's fair-scheduler slice request in ns (``sched_attr.sched_runtime``);
    with ``new_slice_ns``, set it first (0: the kernel's default) and return the previous.
    None where it cannot be read or set (not Linux x86_64/aarch64, or refused)."""
    import ctypes
    import struct

    nums = _SCHED_ATTR_SYSCALLS.get(os.uname().machine) if hasattr(os, "uname") else None
    if nums is None or not hasattr(os, "sched_getscheduler"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        size = struct.calcsize(_SCHED_ATTR_FORMAT)
        buf = ctypes.create_string_buffer(size)
        if libc.syscall(nums[1], 0, buf, size, 0) != 0:
            return None
        f = list(struct.unpack(_SCHED_ATTR_FORMAT, buf.raw))
        if f[1] != getattr(os, "SCHED_OTHER", 0):  # only a time-sharing thread has a slice
            return None
        old = int(f[5])
        if new_slice_ns is not None:
            f[0], f[2], f[5] = size, 0, int(new_slice_ns)
            if libc.syscall(nums[0], 0, ctypes.c_char_p(struct.pack(_SCHED_ATTR_FORMAT, *f)),
                            0) != 0:
                return None
        return old
    except (OSError, AttributeError, ValueError):  # pragma: no cover - no libc, odd system
        return None


def set_latency_slice(seconds: float) -> float | None:
    """Ask the fair scheduler for a slice of ``seconds`` for the calling thread (threads it
    starts afterwards inherit it); see :func:`realtime_section`.

    Parameters
    ----------
    seconds : float
        In [0.1 ms, 100 ms].

    Returns
    -------
    float or None
        The previous slice in s; None where the system does not support the request (not
        Linux x86_64/aarch64, a real-time policy, or refused), and then nothing changed.

    Raises
    ------
    ParameterError
        ``seconds`` is out of range.
    """
    if not (1e-4 <= seconds <= 0.1):
        raise ParameterError(f"latency slice must be in [0.0001, 0.1] s but is {seconds!r}")
    old = _sched_attr(round(seconds * 1e9))
    return None if old is None else old * 1e-9


@contextlib.contextmanager
def realtime_section(switch_interval: float = 0.0005, priority: int | None = None,
                     latency_slice: float | None = 0.0001) -> Iterator[None]:
    """The timed loop's process settings, restored on exit.

    * The garbage collector: one full collection, then the surviving objects frozen
      (``gc.freeze``, so later collections never scan them) and automatic collection disabled;
      :class:`Clock` collects the young generations while it waits with time to spare.  A
      full collection of a large heap otherwise pauses the loop for milliseconds at a moment
      chosen by the allocator.
    * The interpreter's thread switch interval (``sys.setswitchinterval``, default 5 ms) is
      shortened, so that a thread holding the interpreter lock (the controller's worker thread
      still busy with a late answer, an in-process emulator) gives it up to the loop within
      ``switch_interval`` s.

    * Under the normal policy, the calling thread asks the fair scheduler for a short slice,
      ``latency_slice`` s (``sched_setattr``'s ``sched_runtime``; Linux 6.12 and later honour
      it for the normal policy, earlier kernels ignore it; threads started inside inherit it).
      The scheduler (EEVDF) gives a task a virtual deadline one slice after it becomes
      eligible and runs the earliest deadline first, so a loop that wakes with a short slice
      preempts a program that is busy computing instead of waiting for that program's slice to
      end (the default slice is 1.4 ms here): measured on a busy 2-CPU machine, the open
      loop's p99 lateness fell from 4 ms to 0.5 ms (``docs/hardware.md``).  It costs nothing
      while the loop sleeps; it makes the loop easier to preempt when it computes, which a
      timed loop seldom does for long.
    * With ``priority``, the calling thread runs under the real-time policy ``SCHED_FIFO`` at
      that priority (Linux; needs root, ``CAP_SYS_NICE`` or an ``rtprio`` limit): the kernel
      then wakes the loop at its time even when other programs keep every CPU busy, instead of
      sharing the CPU with them (a sleep then wakes up milliseconds late).  The loop sleeps
      most of every period, so it does not starve the machine.

    Parameters
    ----------
    switch_interval : float
        Seconds (> 0).
    priority : int, optional
        ``SCHED_FIFO`` priority (1-99); None keeps the normal policy.
    latency_slice : float, optional
        The slice asked for under the normal policy, in s (0.1 ms; the kernel accepts 0.1 to
        100 ms); None leaves the slice as it is.

    Raises
    ------
    ParameterError
        ``priority`` is out of range, or the system does not permit it; ``latency_slice`` is
        outside [0.1 ms, 100 ms].
    """
    if latency_slice is not None and not (1e-4 <= latency_slice <= 0.1):
        raise ParameterError(f"latency_slice must be in [0.0001, 0.1] s but is "
                             f"{latency_slice!r}")
    old_sched = set_realtime_priority(priority) if priority is not None else None
    old_slice = None
    if priority is None and latency_slice is not None:
        old_slice = _sched_attr(round(latency_slice * 1e9))
    was_enabled = gc.isenabled()
    old_switch = sys.getswitchinterval()
    gc.collect()
    gc.freeze()
    gc.disable()
    sys.setswitchinterval(switch_interval)
    try:
        yield
    finally:
        sys.setswitchinterval(old_switch)
        gc.unfreeze()
        if was_enabled:
            gc.enable()
        if old_slice is not None:
            _sched_attr(old_slice)
        if old_sched is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, *old_sched)


def set_realtime_priority(priority: int) -> tuple[int, Any]:
    """Switch the calling thread to the real-time policy ``SCHED_FIFO`` at ``priority``
    (threads it starts afterwards inherit it).

    Parameters
    ----------
    priority : int
        1-99 on Linux.

    Returns
    -------
    tuple
        The previous ``(policy, param)``, for ``os.sched_setscheduler(0, *old)``.

    Raises
    ------
    ParameterError
        Out of range, not Linux, or not permitted.
    """
    if not hasattr(os, "sched_setscheduler"):
        raise ParameterError("a real-time priority needs Linux (os.sched_setscheduler); leave "
                             "it unset on this system")
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if isinstance(priority, bool) or int(priority) != priority or not lo <= priority <= hi:
        raise ParameterError(f"realtime priority must be an integer in [{lo}, {hi}] but is "
                             f"{priority!r}")
    old = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except PermissionError:
        raise ParameterError(f"realtime priority {priority}: the system does not permit "
                             "SCHED_FIFO to this process (needs root, CAP_SYS_NICE, or an "
                             "rtprio limit: see `ulimit -r`)") from None
    return old


# --- timing -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TimingSummary:
    """Lateness of the writes (send time minus planned time) and acknowledgement latency.

    Attributes
    ----------
    steps : int
        Steps written.
    lateness_median, lateness_p99, lateness_max : float
        Seconds late of the sends (open loop) or of the step starts, i.e. the measurement
        requests (closed loop).
    ack_median, ack_p99, ack_max : float
        Seconds from send to acknowledgement.
    missed : int
        Steps acknowledged after their deadline.
    deadline : float
        The deadline after the planned time, in s.
    skipped : int
        Closed loop: control instants skipped by the overrun policy (nothing was written for
        them; they are not among ``steps`` nor ``missed``).
    """

    steps: int
    lateness_median: float
    lateness_p99: float
    lateness_max: float
    ack_median: float
    ack_p99: float
    ack_max: float
    missed: int
    deadline: float
    skipped: int = 0

    @classmethod
    def from_rows(cls, planned: np.ndarray, sent: np.ndarray, acked: np.ndarray,
                  deadline: float, started: np.ndarray | None = None,
                  skipped: int = 0) -> TimingSummary:
        """From per-step planned, write-send and acknowledgement times (s, same clock).

        ``started`` (closed loop): when the step began (its measurement was sent); the lateness
        is then ``started - planned`` (the controller's time is not lateness).

        Parameters
        ----------
        planned, sent, acked : ndarray
            Per step: planned time, write sent, write acknowledged (s).
        deadline : float
            A step acknowledged later than ``planned + deadline`` is missed.
        started : ndarray, optional
            Per step: when the step began (closed loop).
        skipped : int
            Control instants skipped (closed loop).
        """
        late = np.asarray(sent if started is None else started) - np.asarray(planned)
        ack = np.asarray(acked) - np.asarray(sent)

        def q(a: np.ndarray, p: float) -> float:
            return float(np.percentile(a, p)) if a.size else math.nan

        return cls(steps=int(late.size), lateness_median=q(late, 50), lateness_p99=q(late, 99),
                   lateness_max=float(late.max()) if late.size else math.nan,
                   ack_median=q(ack, 50), ack_p99=q(ack, 99),
                   ack_max=float(ack.max()) if ack.size else math.nan,
                   missed=int(np.sum(np.asarray(acked) - np.asarray(planned) > deadline)),
                   deadline=float(deadline), skipped=int(skipped))

    def to_dict(self) -> dict[str, Any]:
        """As plain data (seconds)."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def describe(self) -> str:
        """One line in milliseconds."""
        return (f"{self.steps} steps; lateness median {self.lateness_median * 1e3:.3f} ms, p99 "
                f"{self.lateness_p99 * 1e3:.3f} ms, max {self.lateness_max * 1e3:.3f} ms; ack "
                f"median {self.ack_median * 1e3:.3f} ms, p99 {self.ack_p99 * 1e3:.3f} ms; "
                f"missed deadlines {self.missed}"
                + (f"; skipped instants {self.skipped}" if self.skipped else ""))


def _realtime_policy() -> bool:
    """Whether the calling thread runs under a real-time policy (``SCHED_FIFO``/``SCHED_RR``)."""
    get = getattr(os, "sched_getscheduler", None)
    if get is None:  # pragma: no cover - not Linux
        return False
    try:
        return get(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except OSError:  # pragma: no cover
        return False


class Clock:
    """The host's monotonic clock with a precise wait: sleep until ``spin`` s before the target,
    then spin on ``time.perf_counter()``.

    How long to spin depends on the scheduling policy, because the spin is CPU time the
    scheduler accounts for (measured in one process with the benchmark's dry run on a busy
    2-CPU machine; ``docs/hardware.md``):

    * under the normal (time-sharing) policy it spins the last :attr:`SPIN_FAIR` (0.3 ms).
      A spin longer than the task's slice uses the slice up, and when other programs keep the
      CPUs busy the kernel preempts the loop in the middle of its spin, just before the
      deadline: with the short slice :func:`realtime_section` asks for, a 2 ms spin left one
      step in ten more than 2.7 ms late, a 0.3 ms spin one in a hundred more than 0.5 ms;
    * under ``SCHED_FIFO`` nothing of lower priority preempts the spin, which then only has to
      cover the wake-up of a sleeping (virtual) CPU: :attr:`SPIN_REALTIME` (0.5 ms; p99 0.1 ms,
      against 0.2 ms with 2 ms, which also keeps a CPU from the other real-time threads, and
      1.4 ms with 0.1 ms).

    Parameters
    ----------
    spin : float, optional
        Seconds before the target during which the wait spins instead of sleeping (>= 0);
        None (default): chosen per wait from the calling thread's policy (above).
    collect_slack : float
        While waiting with more than this many seconds to spare, collect the garbage collector's
        young generations once per wait (inside :func:`realtime_section` automatic collection is
        off); ``math.inf``: never.
    """

    SPIN_FAIR = 0.0003
    SPIN_REALTIME = 0.0005

    def __init__(self, spin: float | None = None, collect_slack: float = 0.004) -> None:
        if spin is not None and not (math.isfinite(spin) and spin >= 0):
            raise ParameterError(f"spin must be >= 0 (s) or None but is {spin!r}")
        self.spin = None if spin is None else float(spin)
        self.collect_slack = float(collect_slack)

    @staticmethod
    def now() -> float:
        """Monotonic seconds."""
        return time.perf_counter()

    def spin_for(self) -> float:
        """The spin of the next wait in s (:attr:`spin`, or chosen from the policy)."""
        if self.spin is not None:
            return self.spin
        return self.SPIN_REALTIME if _realtime_policy() else self.SPIN_FAIR

    def wait_until(self, t: float, idle: Any = None, idle_every: float = math.inf) -> None:
        """Return at ``t`` (perf-counter seconds); call ``idle()`` at most every ``idle_every``
        seconds while waiting (heartbeats).

        Parameters
        ----------
        t : float
            Target ``time.perf_counter()`` in s.
        idle : callable, optional
            Called while waiting (a heartbeat).
        idle_every : float
            Least time between two ``idle()`` calls in s.
        """
        pc = time.perf_counter
        last_idle = pc()
        if t - last_idle <= 0:
            return
        spin = self.spin_for()
        if t - last_idle > self.collect_slack and not gc.isenabled():
            gc.collect(1)
        while True:
            now = pc()
            rem = t - now
            if rem <= 0:
                return
            if idle is not None and now - last_idle >= idle_every:
                idle()
                last_idle = pc()
                continue
            if rem > spin:
                time.sleep(min(rem - spin, idle_every, 0.05))


# --- safety -------------------------------------------------------------------------------------
@contextlib.contextmanager
def safe_session(backend: Backend, log: StepLog | None = None) -> Iterator[None]:
    """Run the body; on any exception (or Ctrl-C, or SIGTERM) switch every solenoid off, then
    re-raise.  On normal exit every solenoid is switched off too.

    SIGTERM is turned into :class:`Terminated` while the body runs (main thread only; the previous
    handler is restored).

    Parameters
    ----------
    backend : Backend
        The open backend.
    log : StepLog, optional
        Gets a comment line when the session ends on an error.
    """
    old = None
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        def _term(signum: int, frame: Any) -> None:
            raise Terminated()

        old = signal.signal(signal.SIGTERM, _term)
    try:
        yield
    except BaseException as exc:
        err = _all_off(backend)
        if log is not None:
            log.note(f"fail-safe: every solenoid off{'' if err is None else ' FAILED: ' + err} "
                     f"after {type(exc).__name__}: {exc}")
        raise
    else:
        err = _all_off(backend)
        if err is not None:
            raise LinkError(f"{backend.name}: could not switch every solenoid off at the end: "
                            f"{err} (the device's watchdog will)")
    finally:
        if in_main and old is not None:
            signal.signal(signal.SIGTERM, old)


def _all_off(backend: Backend) -> str | None:
    """Switch everything off, retrying; the error text if every attempt failed."""
    last = None
    for _ in range(3):
        try:
            backend.all_off()
            return None
        except BaseException as exc:  # noqa: BLE001 - keep trying, even on a second Ctrl-C
            last = f"{type(exc).__name__}: {exc}"
    return last


# --- open loop ----------------------------------------------------------------------------------
def _counts_list(counts: Sequence[np.ndarray]) -> str:
    """``[2,1,0,0]`` (chains space-separated)."""
    return " ".join("[" + ",".join(str(int(n)) for n in ch) + "]" for ch in counts)


def _counts_text(masks: np.ndarray) -> str:
    """Counts per unit of a (C, P, N) mask, for the log: ``"2,1,0,0"`` (chains space-separated)."""
    return " ".join(",".join(str(int(n)) for n in ch) for ch in np.asarray(masks).sum(axis=-1))


@dataclass(frozen=True)
class ExecutionReport:
    """What :func:`execute_schedule` did.

    Attributes
    ----------
    backend : str
        The backend's name.
    schedule_checksum : str
        The content checksum of the schedule played.
    timing : TimingSummary
        Lateness and deadlines.
    rows : list of dict
        The per-step log rows.
    failures : list of MotorUnitFailure
        Motor units the device reported failed during the run; from the step after each
        report the schedule's counts were assigned to the healthy motor units.
    clipped : list of int
        Steps whose counts exceeded a unit's healthy motor units and were clipped to them.
    """

    backend: str
    schedule_checksum: str
    timing: TimingSummary
    rows: list[dict[str, Any]] = field(repr=False)
    failures: list[Any] = field(default_factory=list)
    clipped: list[int] = field(default_factory=list)


_OPEN_COLUMNS = ("step", "planned_s", "sent_s", "acked_s", "device_s", "lateness_s", "ack_s",
                 "retries", "position_m", "counts")


def execute_schedule(
    schedule: Schedule,
    backend: Backend,
    *,
    chains: Chain | Sequence[Chain] | None = None,
    load: Any = None,
    log: str | os.PathLike[str] | None = None,
    deadline: float | None = None,
    clock: Clock | None = None,
    heartbeat_interval: float | None = None,
    fsync: bool = False,
    buffered: bool = False,
    switch_on_time: float | None = None,
    switch_off_time: float | None = None,
    realtime_priority: int | None = None,
) -> ExecutionReport:
    """Validate, then play ``schedule`` open loop on ``backend`` (module docstring).

    Parameters
    ----------
    schedule : Schedule
        The schedule.
    backend : Backend
        Not yet open: :meth:`Backend.open` is called after validation and before any write.
    chains, load : optional
        The actuator the schedule must be for (its hash must match); default its own.
    log : path-like, optional
        CSV log, appended and flushed per step.
    deadline : float, optional
        A step is missed when acknowledged later than ``planned + deadline`` (default one control
        period).
    clock : Clock, optional
        The clock (default :class:`Clock`: sleep, then spin the last 0.3 ms, 0.5 ms under
        ``SCHED_FIFO``).
    heartbeat_interval : float, optional
        Heartbeat while waiting longer than this (default a quarter of the device's watchdog).
    fsync : bool
        ``os.fsync`` the log after every row.
    switch_on_time, switch_off_time : float, optional
        The actuator's solenoid delays (s), part of the actuator the schedule must be for
        (default: the schedule's own).
    buffered : bool
        Hardware-timed buffered output (backends with ``play_buffered``, e.g. nidaq): the whole
        schedule is handed to the device's sample clock; the log then holds the planned times
        and the wall time of the whole playback.
    realtime_priority : int, optional
        Run the timed loop under ``SCHED_FIFO`` at this priority (:func:`realtime_section`).

    Returns
    -------
    ExecutionReport

    Raises
    ------
    ScheduleError
        The schedule fails validation (nothing was energised).
    LinkError, DeviceFault, Terminated, KeyboardInterrupt
        After every solenoid was switched off.
    """
    check_schedule(schedule, chains, load, switch_on_time=switch_on_time,
                   switch_off_time=switch_off_time)
    chs, _ = schedule.chains_and_load()
    if actuator_shape(chs) != schedule.shape:
        raise ParameterError(f"schedule shape {schedule.shape} is not the actuator's "
                             f"{actuator_shape(chs)}")
    asg = schedule_assignment(schedule)  # a bad provenance is refused before anything runs
    clock = clock or Clock()
    dl = schedule.control_period if deadline is None else float(deadline)
    if buffered and not hasattr(backend, "play_buffered"):
        raise ParameterError(f"buffered output needs a backend with hardware timing (nidaq), "
                             f"not {backend.name}")
    info = backend.open()  # before the log: a backend that cannot be opened leaves no log file
    slog = _open_log(backend, log, _OPEN_COLUMNS, fsync)
    slog.note(f"execute {schedule.checksum()} on {backend.name}: {schedule.n_steps} steps at "
              f"{schedule.control_period * 1e3:g} ms")
    if buffered:
        try:
            with safe_session(backend, slog):
                wall = backend.play_buffered(schedule)  # type: ignore[attr-defined]
            for k in range(schedule.n_steps):
                slog.append({"step": k, "planned_s": float(schedule.times[k] - schedule.times[0]),
                             "counts": _counts_text(schedule.masks[k])})
            slog.note(f"done: buffered playback took {wall:.6f} s (hardware-timed)")
        finally:
            slog.close()
            backend.close()
        nan = np.full(schedule.n_steps, np.nan)
        return ExecutionReport(backend.name, schedule.checksum(),
                               TimingSummary.from_rows(nan, nan, nan, dl), slog.rows)
    try:
        hb = heartbeat_interval if heartbeat_interval is not None else (
            info.watchdog_timeout / 4 if info.watchdog_timeout else math.inf)
        planned, sent, acked = [], [], []
        # everything a step needs is prepared before the timed loop: it only waits, writes, logs
        rel = [float(t) for t in schedule.times - schedule.times[0]]
        times = [float(t) for t in schedule.times]
        masks = [np.ascontiguousarray(m) for m in schedule.masks]
        counts = [_counts_text(m) for m in schedule.masks]
        prepare = getattr(backend, "prepare_write", None)
        send = getattr(backend, "send_prepared", None)
        if send is None:
            prepare = None
        remap = _Remap(schedule, chs, backend, slog, asg)
        with safe_session(backend, slog), realtime_section(priority=realtime_priority):
            t0 = clock.now() + 0.05  # time to settle before step 0
            for k in range(schedule.n_steps):
                tk = t0 + rel[k]
                remap.take(k, masks)  # a motor unit failed: its counts move to healthy ones
                if remap.assigner is not None:
                    masks[k] = remap.mask(k)
                    counts[k] = _counts_text(masks[k])
                try:
                    if prepare is not None:  # checked and packed before its time, sent at it
                        ready = prepare(k, times[k], masks[k])
                        clock.wait_until(tk, backend.heartbeat, hb)
                        ack = send(ready)
                    else:
                        clock.wait_until(tk, backend.heartbeat, hb)
                        ack = backend.write(k, times[k], masks[k])
                except MotorUnitFailed as exc:  # failed since the last step: remap, send late
                    remap.take(k, masks, exc.units)
                    masks[k] = remap.mask(k)
                    counts[k] = _counts_text(masks[k])
                    ack = backend.write(k, times[k], masks[k])
                ps, ss, rs = rel[k], ack.sent - t0, ack.received - t0
                planned.append(ps)
                sent.append(ss)
                acked.append(rs)
                slog.append({"step": k, "planned_s": ps, "sent_s": ss, "acked_s": rs,
                             "device_s": ack.device_time, "lateness_s": ss - ps,
                             "ack_s": rs - ss, "retries": ack.retries,
                             "position_m": ack.position, "counts": counts[k]})
            clock.wait_until(t0 + rel[-1] + schedule.control_period, backend.heartbeat, hb)
        timing = TimingSummary.from_rows(np.array(planned), np.array(sent), np.array(acked), dl)
        slog.note("done: " + timing.describe())
    finally:
        slog.close()
        backend.close()
    return ExecutionReport(backend.name, schedule.checksum(), timing, slog.rows,
                           failures=list(remap.failures), clipped=list(remap.clipped))


def _open_log(backend: Any, log: str | os.PathLike[str] | None, columns: Sequence[str],
              fsync: bool) -> StepLog:
    """The step log, created once the backend is open; the backend is closed if it fails."""
    try:
        return StepLog(log, columns, fsync=fsync)
    except BaseException:
        backend.close()
        raise


def schedule_assignment(schedule: Schedule) -> AssignmentSettings:
    """The assignment settings a schedule was made with, from its provenance
    (``notes["assignment"]``: duty limit, duty window, force tolerance) and its actuator's
    switching times; the defaults for what a file does not say (files made before the
    provenance carried them).  The executor re-assigns with them after a motor unit fails.

    Parameters
    ----------
    schedule : Schedule
        The schedule.

    Returns
    -------
    AssignmentSettings

    Raises
    ------
    ScheduleError
        ``notes["assignment"]`` is not a table, has an unknown key, or a value out of range.
    """
    from dma_opt.hardware.errors import ScheduleError

    act = schedule.actuator
    kw: dict[str, Any] = {"switch_on_time": float(act["switch_on_time"]),
                          "switch_off_time": float(act["switch_off_time"])}
    got = schedule.notes.get("assignment")
    if got is not None:
        if not isinstance(got, dict):
            raise ScheduleError(f"schedule notes['assignment'] must be a table of assignment "
                                f"settings but is {got!r}")
        known = ("duty_limit", "duty_window", "force_tolerance")
        for key, v in got.items():
            if key not in known:
                raise ScheduleError(f"schedule notes['assignment'] has unknown key {key!r} "
                                    f"(known: {', '.join(known)})")
            kw[key] = float(v) if key == "duty_limit" and isinstance(v, str) else v
    try:
        return AssignmentSettings(**kw)
    except (ParameterError, TypeError, ValueError) as exc:
        raise ScheduleError(f"schedule notes['assignment']: {exc}") from None


class _Remap:
    """Open loop after a motor unit failed: from the step about to be written on, the
    schedule's counts are assigned again (:class:`Assigner` with the schedule's own assignment
    settings, continuing the duty and toggle history of the states written so far) onto the
    healthy motor units, one step at a time, clipped to them where a count exceeds them."""

    def __init__(self, schedule: Schedule, chains: Sequence[Chain], backend: Backend,
                 log: StepLog, settings: AssignmentSettings) -> None:
        self.schedule, self.chains, self.backend, self.log = schedule, chains, backend, log
        self.settings = settings
        self.assigner: Assigner | None = None
        self.failed = np.zeros(schedule.shape, dtype=bool)
        self.failures: list[Any] = []
        self.clipped: list[int] = []
        self._noted = False

    def take(self, k: int, written: Sequence[np.ndarray],
             named: Sequence[tuple[int, int, int]] = ()) -> bool:
        """Take the failures reported (or ``named`` by a refusal) before step ``k``; if there
        are any, start assigning afresh, continuing from ``written[:k]``, the states written
        (the last duty window of them is replayed into the new assigner).  True if so."""
        take = getattr(self.backend, "take_failures", None)
        new = list(take()) if take is not None else []
        units = [(f.chain, f.unit, f.motor_unit) for f in new] + list(named)
        if not units:
            return False
        for f in new:
            self.failures.append(f)
            self.log.note(f"motor unit failed: {f.describe()}, reported before step {k}; the "
                          "schedule's counts from this step on are assigned to the healthy "
                          "motor units")
        for c, i, j in units:
            self.failed[c, i, j] = True
        start = max(0, k - self.settings.duty_window)
        initial = None if start == 0 else [written[start - 1][c] for c in range(len(self.chains))]
        asg = Assigner(self.chains, self.schedule.control_period, self.settings, initial=initial)
        asg.k = start  # the duty window's ring is indexed by step
        times = self.schedule.times
        for j in range(start, k):
            asg.record(written[j], float(times[j]))
        asg.failed |= self.failed
        self.assigner = asg
        self._noted = False
        return True

    def mask(self, k: int) -> np.ndarray:
        """Step ``k``'s state, re-assigned (call for every step in order once active)."""
        if self.assigner is None:
            raise RuntimeError("no motor unit has failed")
        mk = self.schedule.masks[k]
        want = [mk[c, : ch.n_units].sum(axis=-1) for c, ch in enumerate(self.chains)]
        healthy = self.assigner.healthy_counts()
        cut = [np.minimum(n, h) for n, h in zip(want, healthy, strict=True)]
        if any((n != m).any() for n, m in zip(want, cut, strict=True)):
            self.clipped.append(k)
            if not self._noted:
                self.log.note(f"step {k}: counts {_counts_list(want)} clipped to "
                              f"{_counts_list(cut)} (more than the healthy motor units); so is "
                              "every later step that asks for more (ExecutionReport.clipped)")
                self._noted = True
        return self.assigner.step(cut, float(self.schedule.times[k]))


# --- closed loop --------------------------------------------------------------------------------
@dataclass(frozen=True)
class DeviceRun:
    """What a closed loop on a device returns (``DevicePlant.finish``).

    Attributes
    ----------
    steps : list of ControlStep
        One per controller call (as in a simulated trajectory).
    rows : list of dict
        The per-step log rows (planned / sent / acknowledged times, position, masks).
    timing : TimingSummary
        Lateness of the writes.
    fell_back : list of int
        Steps where the controller missed its deadline without a plan to go on with, and the
        fallback's pattern was used.
    t : ndarray
        Measurement times (s).
    x : ndarray
        Measured positions (m).
    skipped : list of int
        Control instants (grid indices ``k`` of ``t_k = k * control_period``) skipped by the
        overrun policy (:class:`DevicePlant`).
    failures : list of MotorUnitFailure
        Motor units the device reported failed during the run (the run went on without them).
    clipped : list of int
        Steps whose counts exceeded the healthy motor units of a unit and were clipped.
    from_plan : list of int
        Steps where the controller missed its deadline and the next step of its last plan in
        time was applied (:class:`DeadlineController`; the log's ``plan_age`` column).
    """

    steps: list[Any] = field(repr=False)
    rows: list[dict[str, Any]] = field(repr=False)
    timing: TimingSummary
    fell_back: list[int]
    t: np.ndarray = field(repr=False)
    x: np.ndarray = field(repr=False)
    skipped: list[int] = field(default_factory=list)
    failures: list[Any] = field(default_factory=list)
    clipped: list[int] = field(default_factory=list)
    from_plan: list[int] = field(default_factory=list)


_CLOSED_COLUMNS = ("step", "instant", "skipped", "planned_s", "started_s", "sent_s", "acked_s",
                   "device_s", "lateness_s", "ack_s", "position_m", "counts", "fallback", "clipped",
                   "plan_age", "gap")


OVERRUN_POLICIES = ("skip", "run-late")


def _check_latency(latency: float | None, control_period: float) -> float | None:
    """``command_latency``: None or a number in [0, control_period)."""
    if latency is None:
        return None
    tau = float(latency)
    if not (math.isfinite(tau) and 0.0 <= tau < control_period):
        raise ParameterError(f"command_latency must be in [0, control_period = "
                             f"{control_period}) s but is {latency!r}")
    return tau


class DevicePlant:
    """A device as a :class:`~dma_opt.sim.protocol.PlantInterface` for :func:`dma_opt.sim.run_loop`.

    Control instants lie on the grid ``t_k = k * control_period`` after the run's start (host
    monotonic clock).  Overrun policy (``overrun``), applied when the loop asks for the next
    instant (:meth:`advance`):

    * ``"skip"`` (default; what real-time control loops do): a step that ends late does not
      shift the grid.  If the clock is already more than ``late_tolerance`` past the next
      instant, that instant is skipped -- and every later one the clock has passed by more than
      ``late_tolerance`` -- and the loop goes on at the first instant it can still start within
      ``late_tolerance``, waiting for it if it lies ahead.  Nothing is written for a skipped
      instant (the device holds the last state and is kept fed by heartbeats).  So a started
      step is never more than ``late_tolerance`` late (plus the time to send its MEASURE) and a
      slow step costs exactly the instants it overran, never a lasting delay.  Skipped instants
      are listed in :attr:`skipped` (grid indices), counted in the log row of the step after
      them (columns ``instant`` and ``skipped``) with a comment line, and in
      :class:`TimingSummary` (``skipped``).
    * ``"run-late"``: every instant runs, as soon as the previous step is done; one slow step
      delays the following ones until the loop has caught up (a loop slower than its period
      never does).  For comparisons that need every instant (the emulator in lockstep against
      the simulator) on a machine that may be slow.

    When a step's pattern is written (``command_latency``): ``None`` (default) as soon as the
    controller answers -- a varying part of the period after the measurement, which no
    discrete-time model contains (the hybrid MPC, which holds 90 mm within 0.1 mm on the
    simulator, limit-cycled between 86 and 94 mm on the emulator with its 3-10 ms answers);
    a number ``tau`` in [0, control_period): at ``t_k + tau`` exactly (the host waits for it),
    the same latency at every step, which a controller can be told of
    (:class:`~dma_opt.control.mpc.controller.HybridMPCOptions` ``latency``; the same loop on
    the simulator is :class:`PositionOnlyPlant` with ``command_latency=tau``).  A write that
    is ready only after ``t_k + tau`` goes at once and its lateness is logged.

    Parameters
    ----------
    backend : Backend
        Open backend with a position sensor.
    chains : Chain or sequence of Chain
        The actuator.
    control_period : float
        Step in s (the assigner's time step).
    assignment : AssignmentSettings, optional
        How counts become motor units (when the controller returns counts).
    log : StepLog, optional
        Per-step log (appended and flushed).
    clock : Clock, optional
        The clock.
    heartbeat_interval : float
        Heartbeat while waiting longer than this (s).
    deadline : float, optional
        Missed-deadline threshold after the planned time (default the control period).
    overrun : {"skip", "run-late"}
        The overrun policy (above).
    late_tolerance : float, optional
        Seconds an instant may be late and still run under ``"skip"`` (default a tenth of the
        control period; in [0, control_period)).
    t_final : float, optional
        The run's end (s): instants at or after it are never counted as skipped, and waiting
        for it is not a control instant.
    command_latency : float, optional
        Seconds after each instant at which its pattern is written (above; default: as soon
        as the controller answers).  The log's ``lateness_s`` is then the write's lateness
        after ``t_k + command_latency``; a missed deadline is still counted from ``t_k``.
    """

    def __init__(self, backend: Backend, chains: Chain | Sequence[Chain], control_period: float,
                 *, assignment: AssignmentSettings | None = None, log: StepLog | None = None,
                 clock: Clock | None = None, heartbeat_interval: float = 0.025,
                 deadline: float | None = None, overrun: str = "skip",
                 late_tolerance: float | None = None, t_final: float = math.inf,
                 command_latency: float | None = None) -> None:
        if overrun not in OVERRUN_POLICIES:
            raise ParameterError(f"overrun must be one of {', '.join(OVERRUN_POLICIES)} but is "
                                 f"{overrun!r}")
        self.command_latency = _check_latency(command_latency, control_period)
        if not (math.isfinite(control_period) and control_period > 0):
            raise ParameterError(f"control_period must be > 0 (s) but is {control_period!r}")
        tol = 0.1 * control_period if late_tolerance is None else late_tolerance
        if not (math.isfinite(tol) and 0 <= tol < control_period):
            raise ParameterError(f"late_tolerance must be in [0, control_period = "
                                 f"{control_period}) s but is {late_tolerance!r}")
        self.backend = backend
        self.chains = (chains,) if isinstance(chains, Chain) else tuple(chains)
        self.shape = actuator_shape(self.chains)
        self.assigner = Assigner(self.chains, control_period, assignment)
        self.control_period = float(control_period)
        self.overrun = overrun
        self.late_tolerance = float(tol)
        self.t_final = float(t_final)
        self.log = log or StepLog(None, _CLOSED_COLUMNS)
        self.clock = clock or Clock()
        self.heartbeat_interval = float(heartbeat_interval)
        self.deadline = self.control_period if deadline is None else float(deadline)
        self._t = 0.0
        self._instant = 0
        self._skipped_now = 0
        self.skipped: list[int] = []
        self._t0_value: float | None = None  # the run starts at the first measurement
        self._k = 0
        self._commanded = tuple(np.zeros(c.n_units, dtype=np.int64) for c in self.chains)
        self._pending: dict[str, Any] = {}
        self._planned: list[float] = []
        self._sent: list[float] = []
        self._acked: list[float] = []
        self._started: list[float] = []
        self.fallback_flags: list[bool] = []
        self.failures: list[Any] = []  # MotorUnitFailure, in the order reported
        self.clipped: list[int] = []  # steps whose counts exceeded the healthy motor units
        self.from_plan: list[int] = []  # steps that applied an earlier plan of the controller
        self._assigner_state = self.assigner.state()
        self._last_clip: tuple[str, str] | None = None

    @property
    def _t0(self) -> float:
        """Clock time of instant 0: settle time after the first call that needs it (so that the
        run's set-up -- a controller's reset, the loop's garbage collection -- is not lateness)."""
        if self._t0_value is None:
            self._t0_value = self.clock.now() + self.SETTLE
        return self._t0_value

    SETTLE = 0.01  # s between the first call and instant 0

    @property
    def t(self) -> float:
        """The current control instant (s since the run start)."""
        return self._t

    def instant_clock(self) -> float:
        """The clock's time (:meth:`Clock.now`) of the current control instant."""
        return self._t0 + self._t

    def advance(self, t: float) -> None:
        """Go to the control instant ``t``: under ``"skip"`` a later instant on the grid if
        ``t`` has passed by more than ``late_tolerance`` (class docstring); then wait on the
        clock for it (heartbeats while waiting).  :attr:`t` is the instant reached.

        Parameters
        ----------
        t : float
            Time since the run start in s, >= the current time.
        """
        if t < self._t:
            raise ParameterError(f"t = {t} s is before the current time {self._t} s")
        cp = self.control_period
        k = round(t / cp)
        on_grid = abs(k * cp - t) <= 1e-9 * cp and t < self.t_final
        if on_grid and self.overrun == "skip":
            late = self.clock.now() - self._t0 - k * cp
            if late > self.late_tolerance:
                # the first instant k + m that can still start within the tolerance
                m = math.ceil((late - self.late_tolerance) / cp - 1e-12)
                lost = [i for i in range(k, k + m) if i * cp < self.t_final]
                self.skipped.extend(lost)
                self._skipped_now += len(lost)
                self.log.note(f"overrun: instant(s) {k}..{k + m - 1} skipped (the clock was "
                              f"{late * 1e3:.3f} ms past instant {k}); next instant {k + m}")
                k += m
            t = k * cp
        if on_grid:
            self._instant = k
        self._t = float(t)
        self.clock.wait_until(self._t0 + self._t, self.backend.heartbeat, self.heartbeat_interval)

    def measure(self) -> Measurement:
        """Read the position now (the device's sensor).

        Raises
        ------
        LinkError
            The backend has no position sensor (NaN).
        """
        # the first instant has no advance() before it: wait for the run's start here
        self.clock.wait_until(self._t0 + self._t, self.backend.heartbeat, self.heartbeat_interval)
        ack = self.backend.measure(self._t)
        if not math.isfinite(ack.position):
            raise LinkError(f"{self.backend.name} gives no position; the closed loop needs a "
                            "position sensor")
        self._pending = {"position_m": ack.position, "started": ack.sent - self._t0}
        return Measurement(t=self._t, position=float(ack.position), velocity=None,
                           commanded=self._commanded, effective=())

    def command(self, patterns: Any, name: str = "pattern") -> tuple[np.ndarray, ...]:
        """Assign (counts) or take (masks) the pattern(s), write them and wait for the ACK.

        Parameters
        ----------
        patterns : pattern or tuple of patterns
            Counts per unit (assigned here) or boolean masks (taken as they are), one per chain.
        name : str
            What to call ``patterns`` in an error message.
        """
        from dma_opt.sim.plant import normalize_patterns

        given = normalize_patterns(self.chains, patterns, name)
        raw = patterns if isinstance(patterns, (tuple, list)) and len(self.chains) > 1 \
            else (patterns,)
        is_mask = all(np.asarray(p).dtype == bool for p in raw)
        self._take_failures()
        full = np.zeros(self.shape, dtype=bool)
        for c, m in enumerate(given):
            full[c, : m.shape[0], : m.shape[1]] = m
        counts = [m.sum(axis=-1) for m in given]
        if is_mask and not (full & self.assigner.failed).any():
            self._assigner_state = self.assigner.state()
            self.assigner.mask = full.copy()
            clipped = 0
        else:  # counts, or masks naming a motor unit that failed: assigned here
            full, clipped = self._assign(counts)
        planned = self._t0 + self._t
        t_write = self._t
        if self.command_latency is not None:  # the same latency at every step: wait for it
            t_write = self._t + self.command_latency
            self.clock.wait_until(self._t0 + t_write, self.backend.heartbeat,
                                  self.heartbeat_interval)
        for _ in range(int(self.assigner.valid.sum()) + 1):  # each retry has one more failure
            try:
                ack = self.backend.write(self._k, t_write, full)
                break
            except MotorUnitFailed as exc:  # failed since the measurement: re-assign, again
                self._take_failures(exc.units)
                self.assigner.restore(self._assigner_state)
                full, clipped = self._assign(counts)
        else:  # pragma: no cover - bounded by the number of motor units
            raise DeviceFault(f"{self.backend.name}: step {self._k} refused again and again")
        if clipped:
            self.clipped.append(self._k)
        sent, rec = ack.sent - self._t0, ack.received - self._t0
        started = float(self._pending.get("started", sent))
        # lateness: of the write after t_k + latency, or without one of the step's start
        late = started - self._t if self.command_latency is None else sent - t_write
        self._planned.append(self._t)
        self._sent.append(sent)
        self._acked.append(rec)
        self._started.append(self._t + late)
        fb = bool(self._pending.pop("fallback", False))
        self.fallback_flags.append(fb)
        age, gap = self._pending.pop("source", (None, None))
        if age:
            self.from_plan.append(self._k)
        self.log.append({"step": self._k, "instant": self._instant,
                         "skipped": self._skipped_now, "planned_s": planned - self._t0,
                         "started_s": started,
                         "sent_s": sent, "acked_s": rec, "device_s": ack.device_time,
                         "lateness_s": late, "ack_s": rec - sent,
                         "position_m": self._pending.get("position_m"),
                         "counts": _counts_text(full), "fallback": int(fb),
                         "clipped": clipped, "plan_age": age, "gap": gap})
        self._k += 1
        self._skipped_now = 0
        self._commanded = tuple(full[c, : ch.n_units].sum(axis=-1)
                                for c, ch in enumerate(self.chains))
        return tuple(full[c, : ch.n_units, : ch.max_motor_units]
                     for c, ch in enumerate(self.chains))

    def _take_failures(self, named: Sequence[tuple[int, int, int]] = ()) -> None:
        """Motor units the device reported failed: never assigned again, logged."""
        take = getattr(self.backend, "take_failures", None)
        new = list(take()) if take is not None else []
        for f in new:
            self.assigner.mark_failed(f.chain, f.unit, f.motor_unit)
            self.failures.append(f)
            self.log.note(f"motor unit failed: {f.describe()}, reported before step {self._k}; "
                          "its count moves onto the unit's healthy motor units")
        for c, i, j in named:  # named by a refusal but not (yet) reported: failed all the same
            if not self.assigner.failed[c, i, j]:
                self.assigner.mark_failed(c, i, j)
                self.log.note(f"motor unit failed: chain {'AB'[c]} unit {i} motor unit {j}, "
                              f"refused at step {self._k}")

    def _assign(self, counts: list[np.ndarray]) -> tuple[np.ndarray, int]:
        """Counts clipped to the healthy motor units, assigned; and how many were clipped."""
        healthy = self.assigner.healthy_counts()
        cut = [np.minimum(np.asarray(n, dtype=np.int64), h) for n, h in zip(counts, healthy,
                                                                            strict=True)]
        clipped = int(sum(int(np.sum(np.asarray(n) - m)) for n, m in zip(counts, cut,
                                                                         strict=True)))
        key = (_counts_list(counts), _counts_list(cut)) if clipped else None
        if key is not None and key != self._last_clip:  # noted when it starts or changes
            self.log.note(f"step {self._k}: counts {key[0]} clipped to {key[1]} (more than "
                          "the healthy motor units; the log's column 'clipped' counts them)")
        self._last_clip = key
        self._assigner_state = self.assigner.state()
        return self.assigner.step(cut, self._t), clipped

    def mark_fallback(self) -> None:
        """The pattern about to be commanded came from the fallback controller."""
        self._pending["fallback"] = True

    def mark_source(self, source: str, plan_age: int, gap: float | None) -> None:
        """Where the pattern about to be commanded came from (:class:`DeadlineController`):
        logged as ``plan_age`` (0: the controller's answer for this step; n >= 1: the step of
        its plan made n steps earlier; empty: the fallback's) and ``gap`` (the relative gap of
        the plan applied, empty if unknown).

        Parameters
        ----------
        source : {"primary", "plan", "fallback"}
            As :class:`DeadlineController` reports it.
        plan_age : int
            Steps since the plan applied was made.
        gap : float or None
            Its relative optimality gap.
        """
        if source == "fallback":
            self._pending["source"] = (None, None)
        else:
            self._pending["source"] = (int(plan_age), gap)

    def finish(self, steps: list[Any]) -> DeviceRun:
        """Switch every solenoid off and return the :class:`DeviceRun`.

        Parameters
        ----------
        steps : list of ControlStep
            One per controller call (from the harness).
        """
        self.backend.all_off()
        timing = TimingSummary.from_rows(np.array(self._planned), np.array(self._sent),
                                         np.array(self._acked), self.deadline,
                                         started=np.array(self._started),
                                         skipped=len(self.skipped))
        self.log.note("done: " + timing.describe())
        fell = [k for k, f in enumerate(self.fallback_flags) if f]
        return DeviceRun(steps=list(steps), rows=list(self.log.rows), timing=timing,
                         fell_back=fell, t=np.array([s.t for s in steps]),
                         x=np.array([s.x for s in steps]), skipped=list(self.skipped),
                         failures=list(self.failures), clipped=list(self.clipped),
                         from_plan=list(self.from_plan))


class PositionOnlyPlant:
    """Wrap a plant so that it measures what a device measures: the position only.

    ``measure()`` returns the wrapped plant's measurement without the velocity and without the
    effective patterns (a device senses neither), so the same controller can be run on the
    simulator and on a device with the same information (the emulator-vs-simulator check).
    With ``command_latency = tau`` a pattern commanded at ``t_k`` reaches the wrapped plant at
    ``t_k + tau``, as :class:`DevicePlant` with the same ``command_latency`` writes it.

    Parameters
    ----------
    plant : PlantInterface
        Usually :class:`dma_opt.sim.Plant`.
    command_latency : float, optional
        Seconds from the measurement to the command (default 0), in [0, control_period).
    control_period : float, optional
        The control period in s; required with ``command_latency``.
    """

    def __init__(self, plant: Any, command_latency: float | None = None,
                 control_period: float | None = None) -> None:
        if command_latency is not None:
            if control_period is None:
                raise ParameterError("command_latency needs control_period (s)")
            command_latency = _check_latency(command_latency, float(control_period))
        self.plant = plant
        self.command_latency = command_latency
        self._instant = float(plant.t)

    @property
    def t(self) -> float:
        """The current control instant (the wrapped plant may be ``command_latency`` past it)."""
        return self._instant

    def measure(self) -> Measurement:
        """Position and commanded counts only."""
        m = self.plant.measure()
        return Measurement(t=m.t, position=m.position, velocity=None, commanded=m.commanded,
                           effective=())

    def command(self, patterns: Any, name: str = "pattern") -> tuple[np.ndarray, ...]:
        """As the wrapped plant, ``command_latency`` after the instant.

        Parameters
        ----------
        patterns : pattern or tuple of patterns
            As the wrapped plant's.
        name : str
            What to call ``patterns`` in an error message.
        """
        if self.command_latency:
            self.plant.advance(self._instant + self.command_latency)
        return self.plant.command(patterns, name)

    def advance(self, t: float) -> None:
        """As the wrapped plant.

        Parameters
        ----------
        t : float
            Target time in s.
        """
        self._instant = float(t)
        self.plant.advance(max(float(t), float(self.plant.t)))

    def finish(self, steps: list[Any]) -> Any:
        """As the wrapped plant.

        Parameters
        ----------
        steps : list of ControlStep
            One per controller call.
        """
        return self.plant.finish(steps)


class AssignedController:
    """A controller whose counts are turned into motor-unit masks by an :class:`Assigner`, so
    a simulator and a device receive exactly the same solenoid states.

    Parameters
    ----------
    controller : Controller
        Returns counts (or masks, passed through).
    chains : Chain or sequence of Chain
        The actuator.
    control_period : float
        Step in s.
    assignment : AssignmentSettings, optional
        See :class:`Assigner`.
    """

    def __init__(self, controller: Any, chains: Chain | Sequence[Chain], control_period: float,
                 assignment: AssignmentSettings | None = None) -> None:
        self.controller = controller
        self.chains = (chains,) if isinstance(chains, Chain) else tuple(chains)
        self.assigner = Assigner(self.chains, control_period, assignment)
        self.control_period = float(control_period)

    @property
    def last_info(self) -> Any:
        """The wrapped controller's ``last_info``."""
        return getattr(self.controller, "last_info", None)

    def reset(self) -> None:
        """Reset the controller and the assignment."""
        self.controller.reset()
        self.assigner.reset()

    def step(self, measurement: Measurement) -> Any:
        """The controller's pattern as masks (one (P, N) per chain).

        Parameters
        ----------
        measurement : Measurement
            Passed to the wrapped controller.
        """
        from dma_opt.sim.plant import normalize_patterns

        out = self.controller.step(measurement)
        counts = [m.sum(axis=-1) for m in normalize_patterns(self.chains, out, "controller output")]
        full = self.assigner.step(counts, measurement.t)
        masks = tuple(full[c, : ch.n_units, : ch.max_motor_units]
                      for c, ch in enumerate(self.chains))
        return masks if len(masks) > 1 else masks[0]


class DeadlineController:
    """Run ``primary`` with a deadline per step; when it passes, apply the primary's earlier
    plan, or the ``fallback``'s pattern when it has none.

    The primary runs in one worker thread (or, when it has ``begin_step``/``poll_step``, as
    :class:`~dma_opt.hardware.isolated.IsolatedController` has, in its own process, begun
    before the fallback's step); at each step this waits at most ``deadline`` s for its
    answer.  A primary whose ``step`` takes ``deadline=`` (the hybrid MPC: its search is
    anytime) is told to finish ``margin`` s before the deadline (a :func:`time.perf_counter`
    time, counted from the start of this step, so the time the measurement took to reach it
    counts too): it then answers in time with its best plan so far and that plan's gap.

    When the answer is late all the same (the primary's process was preempted on a busy
    machine, or it is still busy with an earlier late answer, which is then dropped), the step
    applies the next pattern of the plan of the primary's last answer that was in time
    (``plan_ahead``: the plan's step for this instant, made one or more steps earlier; every
    step applied since came from it), recorded in :attr:`from_plan`; only when there is none
    (no plan yet, the last answer had none, or it is used up) the fallback's pattern is used,
    recorded in :attr:`fell_back`.  The fallback is stepped at every step (so its observer sees
    every measurement).  A primary whose ``step`` takes ``applied=`` is told, at its next step,
    what was applied instead of its answer, and continues from it; one whose ``step`` takes
    ``missed=`` is told the instants it was not stepped at (still busy), each with the
    pattern applied there (:meth:`~dma_opt.control.mpc.controller.HybridMPC.step`).  Call :meth:`close` (or use
    it as a context manager) to join the worker.

    Parameters
    ----------
    primary, fallback : Controller
        ``reset()`` / ``step(measurement)``.
    deadline : float
        Seconds the primary may take (> 0).
    on_fallback : callable, optional
        Called with no argument just before a fallback pattern is returned
        (:meth:`DevicePlant.mark_fallback`).
    margin : float, optional
        Seconds before the deadline by which a primary that takes ``deadline=`` is to finish
        its solve, so that its answer (the rest of its step, the pipe from its process) is in
        by the deadline (default a fifth of the deadline, at most 1 ms; in [0, deadline)).
    on_source : callable, optional
        Called every step with ``(source, plan_age, gap)`` just before the pattern is
        returned: ``source`` is ``"primary"`` (its answer for this step), ``"plan"`` (step
        ``plan_age`` of its plan made ``plan_age`` steps earlier) or ``"fallback"``; ``gap``
        is the relative gap of the plan applied (None if unknown)
        (:meth:`DevicePlant.mark_source`).
    step_start : callable, optional
        Returns the :func:`time.perf_counter` time each step's ``deadline`` counts from
        (default: when :meth:`step` is called).  A loop that writes at a fixed time after its
        control instant counts from the instant (:func:`run_on_device` with
        ``command_latency``), so that the time the measurement took is within the budget.

    Attributes
    ----------
    fell_back : list of int
        Steps (from 0) whose pattern came from the fallback.
    from_plan : list of int
        Steps whose pattern came from an earlier plan of the primary.
    """

    def __init__(self, primary: Any, fallback: Any, deadline: float,
                 on_fallback: Any = None, *, margin: float | None = None,
                 on_source: Any = None, step_start: Any = None) -> None:
        if not (math.isfinite(deadline) and deadline > 0):
            raise ParameterError(f"deadline must be > 0 (s) but is {deadline!r}")
        mg = min(0.2 * deadline, 0.001) if margin is None else margin
        if not (math.isfinite(mg) and 0 <= mg < deadline):
            raise ParameterError(f"margin must be in [0, deadline = {deadline}) s but is "
                                 f"{margin!r}")
        from dma_opt.hardware.isolated import takes_deadline, takes_keyword

        self.primary = primary
        self.fallback = fallback
        self.deadline = float(deadline)
        self.margin = float(mg)
        self.on_fallback = on_fallback
        self.on_source = on_source
        self.step_start = step_start
        split = hasattr(primary, "begin_step")
        self._timed = bool(getattr(primary, "takes_deadline", False)) if split \
            else takes_deadline(primary)
        self._told = bool(getattr(primary, "takes_applied", False)) if split \
            else takes_keyword(primary, "applied")
        self._told_missed = bool(getattr(primary, "takes_missed", False)) if split \
            else takes_keyword(primary, "missed")
        self._missed: list[tuple[float, Any]] = []  # (t, pattern) while the primary was busy
        self._other: Any = None  # the last step's pattern when it was not the primary's
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dma-controller")
        self._busy: Any = None
        self.fell_back: list[int] = []
        self.from_plan: list[int] = []
        self._k = 0
        self._ahead: list[Any] = []
        self._ahead_gap: float | None = None
        self._ahead_age = 0
        self.last_info: Any = None

    def reset(self) -> None:
        """Reset both controllers."""
        self.primary.reset()
        self.fallback.reset()
        self.fell_back = []
        self.from_plan = []
        self._ahead, self._ahead_gap, self._ahead_age = [], None, 0
        self._other = None
        self._missed = []
        self._k = 0

    def _keywords(self, due: float) -> dict[str, Any]:
        """``deadline=`` and ``applied=`` for a primary that takes them (``applied`` once)."""
        kw: dict[str, Any] = {}
        if self._timed:
            kw["deadline"] = due
        if self._told and self._other is not None:
            kw["applied"] = self._other
        if self._told_missed and self._missed:
            kw["missed"] = list(self._missed)
        self._other = None
        self._missed = []
        return kw

    def _primary_step(self, measurement: Measurement, kw: dict[str, Any]) -> Any:
        return self.primary.step(measurement, **kw)

    def step(self, measurement: Measurement) -> Any:
        """The primary's pattern if it answers within the deadline, else its earlier plan's
        step for now, else the fallback's.

        Parameters
        ----------
        measurement : Measurement
            Given to both controllers.
        """
        t_start = time.perf_counter() if self.step_start is None else float(self.step_start())
        due = t_start + self.deadline - self.margin
        if hasattr(self.primary, "begin_step"):  # in its own process: no worker thread
            return self._step_split(measurement, t_start, due)
        fb = self.fallback.step(measurement)
        pattern = None
        began = self._busy is None or self._busy.done()
        if began:
            self._busy = self._pool.submit(self._primary_step, measurement,
                                           self._keywords(due))
            remaining = self.deadline - (time.perf_counter() - t_start)
            try:
                pattern = self._busy.result(timeout=max(0.0, remaining))
                self._busy = None
            except TimeoutError:
                pattern = None
        return self._finish(pattern, fb, float(measurement.t), began)

    def _step_split(self, measurement: Measurement, t_start: float, due: float) -> Any:
        """A primary with ``begin_step``/``poll_step`` (:class:`IsolatedController`): begin it,
        step the fallback meanwhile, wait for what is left of the deadline."""
        prim = self.primary
        if prim.busy:  # still on a late answer: taken (and dropped) if it is in by now
            prim.poll_step(0.0)
        began = not prim.busy
        if began:
            kw = self._keywords(due)
            prim.begin_step(measurement, kw.get("deadline"), kw.get("applied"),
                            kw.get("missed", ()))
        fb = self.fallback.step(measurement)
        pattern = None
        if began:
            done, out = prim.poll_step(self.deadline - (time.perf_counter() - t_start))
            if done:
                pattern = out
        return self._finish(pattern, fb, float(measurement.t), began)

    def _finish(self, pattern: Any, fb: Any, t: float, began: bool) -> Any:
        info = getattr(self.primary, "last_info", None)
        if pattern is not None:  # in time: its plan is the one to go on with if it is late
            self._ahead = list(getattr(self.primary, "plan_ahead", ()) or ())
            self._ahead_gap = _gap_of(info)
            self._ahead_age = 0
            source, age, gap = "primary", 0, self._ahead_gap
        elif self._ahead:
            self._ahead_age += 1
            pattern = self._ahead.pop(0)
            self.from_plan.append(self._k)
            source, age, gap = "plan", self._ahead_age, self._ahead_gap
            info = {"fallback": "earlier plan", "plan_age": age, "gap": gap,
                    "primary_info": info}
        else:
            self.fell_back.append(self._k)
            if self.on_fallback is not None:
                self.on_fallback()
            pattern = fb
            source, age, gap = "fallback", 0, None
            info = {"fallback": "deadline", "primary_info": info}
        if not began and self._told_missed:  # the primary was busy: told of this instant
            self._missed.append((t, pattern))
        elif source != "primary":  # told at its next step (without missed=: the latest)
            self._other = pattern
        if self.on_source is not None:
            self.on_source(source, age, gap)
        self.last_info = info
        self._k += 1
        return pattern

    def close(self) -> None:
        """Wait for the worker to finish and join it."""
        self._pool.shutdown(wait=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _gap_of(info: Any) -> float | None:
    """The relative gap a controller's ``last_info`` reports (an MPC record), else None."""
    gap = getattr(info, "gap", None)
    try:
        return None if gap is None else float(gap)
    except (TypeError, ValueError):
        return None


def run_on_device(
    backend: Backend,
    chains: Chain | Sequence[Chain],
    controller: Any,
    t_final: float,
    *,
    control_period: float = 0.01,
    assignment: AssignmentSettings | None = None,
    fallback: Any = None,
    deadline: float | None = None,
    log: str | os.PathLike[str] | None = None,
    clock: Clock | None = None,
    fsync: bool = False,
    overrun: str = "skip",
    late_tolerance: float | None = None,
    realtime_priority: int | None = None,
    command_latency: float | None = None,
) -> DeviceRun:
    """Closed loop on a device: :func:`dma_opt.sim.run_loop` over a :class:`DevicePlant`.

    The loop runs inside :func:`realtime_section`; a step that overruns costs the instants it
    overran (``overrun="skip"``, :class:`DevicePlant`), and with ``fallback`` the controller's
    share of a step is bounded by ``deadline`` (:class:`DeadlineController`), so the loop
    normally keeps to its grid.

    Parameters
    ----------
    backend : Backend
        Not yet open (opened here, closed at the end).
    chains : Chain or sequence of Chain
        The actuator.
    controller : Controller
        Built by the caller (this package never builds an optimizer).
    t_final : float
        Run length in s.
    control_period : float
        Step in s.
    assignment : AssignmentSettings, optional
        Counts to motor units.
    fallback : Controller, optional
        Used when ``controller`` misses ``deadline`` (requires ``deadline``).
    deadline : float, optional
        Seconds the controller may take per step (default: no deadline without a fallback,
        half the control period with one, ``7/8 command_latency`` with a ``command_latency``),
        counted from its call, or with a ``command_latency`` from the control instant (so the
        measurement's round trip is within it); it must end before ``command_latency``.
    log : path-like, optional
        Per-step CSV log, appended and flushed.
    clock : Clock, optional
        The clock.
    fsync : bool
        ``os.fsync`` the log after every row.
    overrun : {"skip", "run-late"}
        What a late step does to the following instants (:class:`DevicePlant`).
    late_tolerance : float, optional
        How late an instant may start under ``"skip"`` (default a tenth of the period).
    realtime_priority : int, optional
        Run the loop's thread under ``SCHED_FIFO`` at this priority (:func:`realtime_section`).
    command_latency : float, optional
        Write each step's pattern this many seconds after its instant (:class:`DevicePlant`),
        the same at every step, after the controller's ``deadline``; tell the controller
        (the hybrid MPC's ``HybridMPCOptions(latency=...)``).  Default: as soon as it answers.

    Returns
    -------
    DeviceRun
    """
    from dma_opt.sim.closed_loop import run_loop

    info = backend.open()  # before the log: a backend that cannot be opened leaves no log file
    slog = _open_log(backend, log, _CLOSED_COLUMNS, fsync)
    dc = None
    try:
        hb = info.watchdog_timeout / 4 if info.watchdog_timeout else 0.025
        plant = DevicePlant(backend, chains, control_period, assignment=assignment, log=slog,
                            clock=clock, heartbeat_interval=hb, overrun=overrun,
                            late_tolerance=late_tolerance, t_final=t_final,
                            command_latency=command_latency)
        ctl = controller
        if fallback is not None:
            dl = deadline if deadline is not None else (
                0.5 * control_period if command_latency is None else 0.875 * command_latency)
            if command_latency is not None and dl >= command_latency:
                raise ParameterError(
                    f"deadline = {dl} s but it must be below command_latency = "
                    f"{command_latency} s: the pattern is written then, the answer must be in")
            if info.watchdog_timeout and dl >= 0.5 * info.watchdog_timeout:
                raise ParameterError(
                    f"deadline = {dl} s but it must be below half the device's watchdog "
                    f"({info.watchdog_timeout} s): a controller that takes that long would trip "
                    "the watchdog before the fallback acts")
            dc = DeadlineController(controller, fallback, dl, on_fallback=plant.mark_fallback,
                                    on_source=plant.mark_source,
                                    step_start=None if command_latency is None
                                    else plant.instant_clock)
            ctl = dc
        with safe_session(backend, slog), realtime_section(priority=realtime_priority):
            run = run_loop(plant, ctl, t_final, control_period=control_period,
                           measure_velocity=False)
    finally:
        if dc is not None:
            dc.close()
        slog.close()
        backend.close()
    return run
