"""A controller in its own process, so that its computation never holds the loop's interpreter.

A controller stepped in a thread of the timed loop's process shares the interpreter lock with
it: a solver that runs late keeps the lock for most of its time (compiled search code gives it up
only where it polls its clock), and the loop's waits, heartbeats and serial reads queue behind
it.  :class:`IsolatedController` moves the controller into a child process (``fork``: the child
starts with the controller exactly as built, its compiled kernels warm).  ``step`` sends the
measurement down a pipe and waits for the pattern; while it waits the parent's interpreter is
free.  :class:`~dma_opt.hardware.executor.DeadlineController` drives it without a worker
thread: it sends the measurement (:meth:`IsolatedController.begin_step`), steps the fallback
meanwhile, waits on the pipe for what is left of the deadline (:meth:`~IsolatedController.poll_step`)
and otherwise uses the fallback's pattern, while the late answer finishes on the other CPU
without slowing the loop.  A late answer is taken at a later step and dropped (the controller's
state in the child has already moved on with it, exactly as with a thread); until it is in, the
fallback answers at once.

What crosses the pipe is pickled: the :class:`~dma_opt.sim.protocol.Measurement` (and the
step's deadline, for a controller whose ``step`` takes ``deadline=``), the pattern, the
controller's ``last_info``, collected in :attr:`IsolatedController.infos`, and its
``plan_ahead`` (the patterns its plan commands at the next instants, if it has one), kept in
:attr:`IsolatedController.plan_ahead` for the deadline controller.
"""

from __future__ import annotations

import contextlib
import inspect
import multiprocessing
import os
from typing import Any, Self

from dma_opt.errors import DmaOptError, ParameterError

__all__ = ["ControllerProcessError", "IsolatedController"]


class ControllerProcessError(DmaOptError, RuntimeError):
    """The controller's process failed: it died, or its controller raised an error that could
    not be sent back as it was (the message names it)."""


def takes_keyword(controller: Any, name: str) -> bool:
    """Whether ``controller.step`` accepts the keyword ``name``: ``deadline`` (a
    :func:`time.perf_counter` time by which its answer is due) or ``applied`` (what was applied
    at the previous instant instead of its answer), as
    :meth:`dma_opt.control.mpc.controller.HybridMPC.step` does.

    Parameters
    ----------
    controller : Controller
        Any object with ``step``.
    name : str
        The keyword.
    """
    try:
        return name in inspect.signature(controller.step).parameters
    except (TypeError, ValueError):  # pragma: no cover - a builtin without a signature
        return False


def takes_deadline(controller: Any) -> bool:
    """Whether ``controller.step`` accepts ``deadline=`` (:func:`takes_keyword`).

    Parameters
    ----------
    controller : Controller
        Any object with ``step``.
    """
    return takes_keyword(controller, "deadline")


def _serve(controller: Any, conn: Any, priority: int | None) -> None:
    """The child: answer ``("step", m, deadline, applied)``, ``("reset",)``, ``("close",)``
    until closed; a step's answer is ``("ok", pattern, (last_info, plan_ahead))``."""
    keys = [k for k in ("deadline", "applied", "missed") if takes_keyword(controller, k)]
    if priority is not None:
        from dma_opt.hardware.executor import set_realtime_priority

        try:
            set_realtime_priority(priority)
        except ParameterError as exc:
            conn.send(("error", exc, None))
            return
    conn.send(("ok", None, None))  # started
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        op = msg[0]
        try:
            if op == "step":
                given = dict(zip(("deadline", "applied", "missed"), msg[2:], strict=False))
                kw = {k: given[k] for k in keys if given.get(k) is not None
                      and not (k == "missed" and not given[k])}
                out = controller.step(msg[1], **kw)
                conn.send(("ok", out, (getattr(controller, "last_info", None),
                                       tuple(getattr(controller, "plan_ahead", ())))))
            elif op == "reset":
                controller.reset()
                conn.send(("ok", None, None))
            elif op == "close":
                conn.send(("ok", None, None))
                return
            else:  # pragma: no cover - the parent sends nothing else
                conn.send(("error", ParameterError(f"unknown request {op!r}"), None))
        except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent
            try:
                conn.send(("error", exc, None))
            except Exception:  # noqa: BLE001 - an exception that does not pickle
                conn.send(("error", ControllerProcessError(
                    f"the controller raised {type(exc).__name__}: {exc}"), None))
            if isinstance(exc, KeyboardInterrupt | SystemExit):
                return


class IsolatedController:
    """Run ``controller`` in a child process (module docstring); the controller protocol.

    Parameters
    ----------
    controller : Controller
        ``reset()`` / ``step(measurement)``; built (and warmed up) by the caller.  The child
        gets a copy of it at construction (``fork``); the parent's object is not stepped.
    start_method : {"fork"}
        How the child is made.  Only ``fork`` is offered: it copies the built controller
        without pickling it (a solver's compiled kernels and caches do not pickle) and needs a
        POSIX system.
    realtime_priority : int, optional
        Run the child under ``SCHED_FIFO`` at this priority
        (:func:`~dma_opt.hardware.executor.set_realtime_priority`): when the loop runs under
        it, a controller under the normal policy waits behind every real-time thread of the
        machine.  Keep it below the loop's, so the loop preempts a late solve.

    Attributes
    ----------
    infos : list
        The controller's ``last_info`` after every answered step, in order.
    last_info : Any
        The latest of them (None before the first).
    plan_ahead : tuple
        The controller's ``plan_ahead`` after the latest answered step (empty if it has none).
    takes_deadline, takes_applied, takes_missed : bool
        The controller's ``step`` accepts ``deadline=`` / ``applied=`` / ``missed=`` (passed
        on to the child).

    Raises
    ------
    ParameterError
        ``start_method`` is not available on this system, or the priority is not permitted.
    """

    def __init__(self, controller: Any, *, start_method: str = "fork",
                 realtime_priority: int | None = None) -> None:
        if start_method != "fork" or "fork" not in multiprocessing.get_all_start_methods():
            raise ParameterError(f"start_method must be 'fork' on a POSIX system but is "
                                 f"{start_method!r} (available here: "
                                 f"{', '.join(multiprocessing.get_all_start_methods())})")
        ctx = multiprocessing.get_context("fork")
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_serve, args=(controller, child, realtime_priority),
                                 daemon=True, name="dma-controller")
        self._proc.start()
        child.close()
        self.infos: list[Any] = []
        self.last_info: Any = None
        self.plan_ahead: tuple = ()
        self.takes_deadline = takes_deadline(controller)
        self.takes_applied = takes_keyword(controller, "applied")
        self.takes_missed = takes_keyword(controller, "missed")
        self._closed = False
        self._pending = False
        try:
            status, out, _ = self._conn.recv()  # started, or why not
        except EOFError:
            self.close()
            raise ControllerProcessError("the controller's process died at its start") from None
        if status == "error":
            self.close()
            raise out

    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self._proc.pid

    def _gone(self) -> ControllerProcessError:
        code = self._proc.exitcode
        return ControllerProcessError(f"the controller's process (pid {self._proc.pid}) is gone"
                                      + ("" if code is None else f" (exit code {code})"))

    def _send(self, *msg: Any) -> None:
        if self._closed:
            raise ControllerProcessError("the controller's process is closed")
        if self._pending:
            raise ControllerProcessError("the controller's process is busy with a step whose "
                                         "answer was not taken (poll_step first)")
        try:
            self._conn.send(msg)
        except (OSError, BrokenPipeError):
            raise self._gone() from None
        self._pending = True

    def _receive(self, timeout: float | None) -> tuple[bool, Any, Any]:
        try:
            if timeout is not None and not self._conn.poll(max(0.0, timeout)):
                return False, None, None
            status, out, info = self._conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            self._pending = False
            raise self._gone() from None
        self._pending = False
        if status == "error":
            raise out
        return True, out, info

    def reset(self) -> None:
        """Reset the controller in the child (after the answer of a step it is busy with)."""
        if self._pending:
            self._receive(None)
        self._send("reset")
        self._receive(None)
        self.infos = []
        self.last_info = None
        self.plan_ahead = ()

    def begin_step(self, measurement: Any, deadline: float | None = None,
                   applied: Any = None, missed: Any = ()) -> None:
        """Send ``measurement`` to the child and return at once (:meth:`poll_step` takes the
        answer): the deadline controller does its fallback's step meanwhile.

        Parameters
        ----------
        measurement : Measurement
            Sent to the child.
        deadline : float, optional
            A :func:`time.perf_counter` time (the clock is the machine's monotonic clock, the
            same in both processes) by which the answer is due; passed to the child
            controller's ``step`` if it takes ``deadline=`` (:attr:`takes_deadline`).
        applied : pattern, optional
            What was applied at the previous instant instead of the controller's answer;
            passed on if its ``step`` takes ``applied=`` (:attr:`takes_applied`).
        missed : sequence of (t, pattern), optional
            The instants the controller was not stepped at, with what was applied there;
            passed on if its ``step`` takes ``missed=`` (:attr:`takes_missed`).
        """
        self._send("step", measurement, deadline, applied, tuple(missed))

    def poll_step(self, timeout: float | None = 0.0) -> tuple[bool, Any]:
        """``(True, pattern)`` once the answer of :meth:`begin_step` is in (waiting at most
        ``timeout`` s for it; None: until it is), else ``(False, None)``.

        Parameters
        ----------
        timeout : float or None
            Seconds to wait.
        """
        done, out, info = self._receive(timeout)
        if done:
            self.last_info, ahead = info
            self.plan_ahead = ahead
            self.infos.append(self.last_info)
        return done, out

    @property
    def busy(self) -> bool:
        """A step was begun and its answer not yet taken."""
        return self._pending

    def step(self, measurement: Any, deadline: float | None = None, applied: Any = None,
             missed: Any = ()) -> Any:
        """The child controller's pattern for ``measurement`` (waits for it).

        Parameters
        ----------
        measurement : Measurement
            Sent to the child.
        deadline, applied, missed : optional
            As :meth:`begin_step`.
        """
        self.begin_step(measurement, deadline, applied, missed)
        return self.poll_step(None)[1]

    def close(self, timeout: float = 5.0) -> None:
        """Stop the child (waits for a step it is busy with, then for it to exit; killed after
        ``timeout`` s).

        Parameters
        ----------
        timeout : float
            Seconds to wait for the child.
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._conn.send(("close",))
        except (OSError, BrokenPipeError):
            pass
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout)
        self._conn.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        if not getattr(self, "_closed", True) and getattr(self, "_proc", None) is not None \
                and self._proc.pid != os.getpid():
            with contextlib.suppress(Exception):
                self.close(timeout=1.0)
