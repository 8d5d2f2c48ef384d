"""Ctrl-C and SIGTERM: inside the compiled search loop (which polls for them), and against real
processes: one line on stderr, exit 128 + signal, no traceback, and no partial or mixed output
folder (the previous output stays whole; a SIGKILL's hidden leftover is removed by the next run)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dma_opt import interrupt
from dma_opt.io import MANIFEST, verify_output_folder

SRC = str(Path(__file__).resolve().parents[2] / "src")
HARD = {"x0": 0.0769, "v0": 0.2257, "previous": np.array([5, 5, 4, 4])}  # > 10 min without a limit


def _signal_when_in_kernel(monkeypatch: pytest.MonkeyPatch, signum: int) -> threading.Event:
    """Send ``signum`` to this process 0.3 s after the search enters its compiled loop."""
    entered = threading.Event()
    real = interrupt.deferred

    def spy():
        entered.set()
        return real()

    monkeypatch.setattr(interrupt, "deferred", spy)

    def fire() -> None:
        if entered.wait(120):
            time.sleep(0.3)
            os.kill(os.getpid(), signum)

    threading.Thread(target=fire, daemon=True).start()
    return entered


def test_ctrl_c_stops_the_compiled_search(monkeypatch: pytest.MonkeyPatch) -> None:
    from dma_opt.control.mpc import MPCProblem, MPCSettings, SearchSolver
    from dma_opt.model import default_chain
    from dma_opt.model.loads import ReturnSpringLoad
    from dma_opt.model.prediction import PredictionModel

    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    s = MPCSettings(min_dwell=1)  # no time limit: only the interrupt can stop it
    solver = SearchSolver(model, s)
    solver.warmup()
    entered = _signal_when_in_kernel(monkeypatch, signal.SIGINT)
    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt) as e:
        solver.solve(MPCProblem(model, s, HARD["x0"], HARD["v0"], (HARD["previous"],)))
    assert entered.is_set() and isinstance(e.value, interrupt.Interrupted)
    assert time.perf_counter() - t0 < 60  # a hang guard, not a speed claim: unstopped it runs >10 min
    assert interrupt.pending() == 0  # consumed: the next solve is not interrupted
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_cli_sigterm_inside_the_search_is_one_line(monkeypatch, capsys, tmp_path) -> None:
    from dma_opt.cli import _SignalGuard, main

    monkeypatch.setattr(_SignalGuard, "GRACE_S", 120.0)  # the graceful path, not the watchdog
    cfg = tmp_path / "d.toml"
    cfg.write_text("[mpc]\nmin_dwell = 1\ntime_limit = 600.0\n")
    _signal_when_in_kernel(monkeypatch, signal.SIGTERM)
    rc = main(["mpc", "step", "--config", str(cfg), "--x0", str(HARD["x0"]),
               "--v0", str(HARD["v0"]), "--previous", "5,5,4,4"])
    cap = capsys.readouterr()
    assert rc == 128 + signal.SIGTERM and cap.out == ""
    assert cap.err == "dma-opt mpc step: interrupted by SIGTERM; no output was written\n"


def _catches(pid: int, signum: int) -> bool:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = int(next(ln.split()[1] for ln in text.splitlines() if ln.startswith("SigCgt")), 16)
    return bool(mask >> (signum - 1) & 1)


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": SRC}
    return subprocess.Popen([sys.executable, "-m", "dma_opt", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_ready(p: subprocess.Popen) -> None:
    """Until the command line has installed its handlers (Python itself only catches SIGINT)."""
    deadline = time.monotonic() + 120
    while not _catches(p.pid, signal.SIGTERM):
        if p.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"the command ended or never installed its handler: {p.communicate()}")
        time.sleep(0.05)
    time.sleep(1.0)  # into the work


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_killed_mpc_run_leaves_nothing_and_keeps_the_old_output(tmp_path: Path, signum) -> None:
    old = tmp_path / "run"
    old.mkdir()
    (old / "trajectory.csv").write_text("t,x\n0,0.095\n")
    (old / MANIFEST).write_text('{"complete": true, "files": []}\n')  # an earlier dma_opt output
    before = sorted(p.name for p in old.iterdir())
    p = _start(["mpc", "run", "--t-final", "1000", "--out", "run", "--no-plots"], tmp_path)
    _wait_ready(p)
    p.send_signal(signum)
    try:
        out, err = p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        pytest.fail("the run did not stop after the signal")
    assert p.returncode == 128 + signum, (out, err)
    assert err.splitlines() == [(f"dma-opt mpc run: interrupted by {signal.Signals(signum).name}; "
                                "no output was written")]
    assert out == ""
    assert sorted(q.name for q in tmp_path.iterdir()) == ["run"]  # no temporary left
    assert sorted(q.name for q in old.iterdir()) == before  # nothing new mixed in


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_sigkill_leftover_is_hidden_and_cleared_by_the_next_run(tmp_path: Path) -> None:
    args = ["simulate", "--pattern", "3,3,3,3", "--x0", "0.095", "--t-final", "0.2",
            "--no-plots", "--out", "sim"]
    p = _start(args, tmp_path)
    _wait_ready(p)
    p.kill()
    p.communicate()
    assert not (tmp_path / "sim").exists() or verify_output_folder(tmp_path / "sim") == []
    p = _start(args, tmp_path)
    _out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert sorted(q.name for q in tmp_path.iterdir()) == ["sim"]  # a dead run's temporary is gone
    assert verify_output_folder(tmp_path / "sim") == []


# --- Ctrl-C while the command line is still importing ----------------------------------------
def _handler_installed(pid: int) -> bool:
    """The entry point's first act: a handler for SIGTERM (Python itself catches only SIGINT)."""
    return _catches(pid, signal.SIGTERM)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("after", [0.0, 0.05, 0.1, 0.2, 0.35])
def test_ctrl_c_during_the_imports_is_one_line(tmp_path: Path, after: float) -> None:
    # the imports (NumPy, SciPy, numba) take about 0.3-0.5 s after the handler is in place; a
    # Ctrl-C there used to print a KeyboardInterrupt traceback, or an ImportError NumPy made of it
    p = _start(["simulate", "--pattern", "3,3,3,3", "--x0", "0.095", "--t-final", "2000",
                "--switch", "velocity:3,3,3,3/5,1,0,0", "--no-plots", "--out", "run"], tmp_path)
    deadline = time.monotonic() + 60
    while not _handler_installed(p.pid):
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()
        time.sleep(0.002)
    time.sleep(after)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert out == "" and "Traceback" not in err and "Error" not in err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].endswith("interrupted by SIGINT; no output was written")
    assert lines[0].split(":")[0] in ("dma-opt", "dma-opt simulate")
    assert not (tmp_path / "run").exists()


_AT_NUMPY = """
import builtins, importlib, os, runpy, signal, sys, time
real, fired = builtins.__import__, []
def hook(name, *a, **k):  # Ctrl-C the moment the heavy imports begin
    if name.split(".")[0] == "numpy" and not fired:
        fired.append(1)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)  # the handler runs here
    return real(name, *a, **k)
builtins.__import__ = hook
if sys.argv[1] == "-m":
    sys.argv[1:] = ["--version"]
    runpy.run_module("dma_opt", run_name="__main__", alter_sys=True)
module, _, func = sys.argv[1].partition(":")
sys.exit(getattr(importlib.import_module(module), func)(["--version"]))
"""


@pytest.mark.parametrize("how", ["script", "-m"])
def test_ctrl_c_when_numpy_starts_importing(tmp_path: Path, how: str) -> None:
    # deterministic: the signal arrives exactly when the first NumPy import starts, through the
    # console script's entry point (as pyproject names it) or through python -m dma_opt
    import tomllib

    meta = tomllib.loads((Path(SRC).parent / "pyproject.toml").read_text())
    target = meta["project"]["scripts"]["dma-opt"] if how == "script" else "-m"
    env = {**os.environ, "PYTHONPATH": SRC}
    r = subprocess.run([sys.executable, "-c", _AT_NUMPY, target], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 130, r.stderr
    assert r.stdout == ""
    assert r.stderr == "dma-opt: interrupted by SIGINT; no output was written\n"


# --- a signal raised while numba code is being called ----------------------------------------
def _system_error_from(cause: BaseException) -> SystemError:
    try:
        try:
            raise cause
        except BaseException as inner:
            raise SystemError("CPUDispatcher(<function cheap_incumbent>) returned a result "
                              "with an exception set") from inner
    except SystemError as exc:
        return exc


@pytest.mark.parametrize("cause, code, name", [
    (interrupt.Interrupted(signal.SIGTERM), 143, "SIGTERM"),
    (KeyboardInterrupt(), 130, "SIGINT"),
])
def test_interrupt_inside_a_compiled_call_is_the_interrupt(monkeypatch, capsys, cause,
                                                           code: int, name: str) -> None:
    # the probe's mpc run into a finished folder: the handler raised while numba's dispatcher
    # was calling cheap_incumbent, and CPython reported a SystemError (exit 70, "internal error")
    import dma_opt.cli.model as model_cli
    from dma_opt.cli import main

    def boom(args) -> int:
        raise _system_error_from(cause)

    monkeypatch.setattr(model_cli, "_cmd_force", boom)
    rc = main(["force", "--pattern", "4,0,1,3", "--length", "0.09"])
    cap = capsys.readouterr()
    assert rc == code and cap.out == ""
    assert cap.err == f"dma-opt force: interrupted by {name}; no output was written\n"


def test_an_unrelated_system_error_is_still_an_internal_error(monkeypatch, capsys) -> None:
    import dma_opt.cli.model as model_cli
    from dma_opt.cli import main

    def boom(args) -> int:
        raise _system_error_from(ValueError("x"))

    monkeypatch.setattr(model_cli, "_cmd_force", boom)
    rc = main(["force", "--pattern", "4,0,1,3", "--length", "0.09"])
    assert rc == 70 and "internal error: SystemError" in capsys.readouterr().err


def test_early_handler_names_the_command_as_the_command_line_does() -> None:
    """A signal during the imports is answered by ``dma_opt._entry``, which cannot parse the
    arguments yet: its names for commands must be those :func:`dma_opt.cli.main` uses."""
    import argparse

    from dma_opt._entry import _GROUPS, command_name
    from dma_opt.cli import build_parser

    def sub_choices(p: argparse.ArgumentParser) -> dict:
        acts = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        return dict(acts[0].choices) if acts else {}

    commands = sub_choices(build_parser())
    groups = {name for name, p in commands.items() if sub_choices(p)}
    assert groups == set(_GROUPS)
    assert command_name(["mpc", "run", "--out", "x"]) == "dma-opt mpc run"
    assert command_name(["simulate", "--pattern", "3,3,3,3"]) == "dma-opt simulate"
    assert command_name(["design", "spec.toml"]) == "dma-opt design"
    assert command_name(["--version"]) == "dma-opt"
    # the line and the exit code of a signal in that window
    code = ("import sys; from dma_opt import _entry as e; "
            "e._command = e.command_name(sys.argv[1:]); e._interrupted_early(15, None)")
    p = subprocess.run([sys.executable, "-c", code, "mpc", "run", "--out", "x"],
                       capture_output=True, text=True, timeout=60, check=False)
    assert p.returncode == 128 + 15
    assert p.stderr == "dma-opt mpc run: interrupted by SIGTERM; no output was written\n"


def test_an_interrupt_raised_in_a_finaliser_prints_no_traceback() -> None:
    """The handler's raise can land in a ``__del__`` or weakref callback: Python then prints
    "Exception ignored in ..." with a traceback and goes on.  Under the guard that print is
    suppressed (the watchdog reports the interrupt); any other unraisable error still shows."""
    code = """
import gc, sys
from dma_opt.cli import _SignalGuard
from dma_opt.interrupt import Interrupted

class Dies:
    def __init__(self, exc):
        self.exc = exc
    def __del__(self):
        raise self.exc

with _SignalGuard("x"):
    Dies(Interrupted(2))
    gc.collect()
    Dies(RuntimeError("a real bug"))
    gc.collect()
Dies(Interrupted(2))  # outside the guard: Python's own report
gc.collect()
print("went on")
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, check=False)
    assert p.returncode == 0 and p.stdout == "went on\n", p.stderr
    assert p.stderr.count("Exception ignored in") == 2, p.stderr
    assert "RuntimeError: a real bug" in p.stderr
    assert p.stderr.count("Interrupted") == 1, p.stderr
