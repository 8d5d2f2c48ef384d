"""The hardware commands as a user runs them: export, show, validate, convert, execute, emulator."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dma_opt.cli import main

pytest.importorskip("serial", reason="the hardware commands need the 'hardware' extra")
pytest.importorskip("cobs", reason="the hardware commands need the 'hardware' extra")

TABLE = """# a hand-written schedule: counts per unit of chain A
A
0 0 0 0
2 1 0 0
2 1 0 0
2 1 0 0
3 3 1 0
3 3 1 0
3 3 1 0
3 3 1 0
1 0 0 0
1 0 0 0
1 0 0 0
"""


@pytest.fixture
def table_schedule(tmp_path):
    t = tmp_path / "table.csv"
    t.write_text(TABLE)
    out = tmp_path / "s.json"
    assert main(["schedule", "export", "--source", "table", "--table", str(t), "--out",
                 str(out)]) == 0
    return out


def test_export_show_validate_convert(table_schedule, tmp_path, capsys):
    capsys.readouterr()
    assert main(["schedule", "show", str(table_schedule), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["steps"] == 11 and info["shape"] == [1, 4, 6] and info["source"] == "table"
    assert info["toggles"] == 3 + 4 + 6  # 0->3, 3->7, 7->1 motor units (fewest toggles)
    assert main(["schedule", "validate", str(table_schedule)]) == 0
    assert capsys.readouterr().out.startswith("ok:")
    back = tmp_path / "back.json"
    for ext in ("csv", "parquet", "h"):
        assert main(["schedule", "convert", str(table_schedule), str(tmp_path / f"s.{ext}")]) == 0
        assert main(["schedule", "convert", str(tmp_path / f"s.{ext}"), str(back)]) == 0
        assert back.read_bytes() == table_schedule.read_bytes()


def test_tampered_and_foreign_refused(table_schedule, tmp_path, capsys):
    doc = json.loads(table_schedule.read_text())
    doc["steps"][4]["masks"][0][0] = "111111"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    assert main(["execute", "--backend", "dry-run", str(bad)]) == 2
    assert "does not match its checksum" in capsys.readouterr().err
    cfg = tmp_path / "other.toml"
    cfg.write_text("[unit]\nholding_force = 0.6\n")
    assert main(["execute", "--config", str(cfg), "--backend", "dry-run",
                 str(table_schedule)]) == 2
    err = capsys.readouterr().err
    assert "rule 'actuator'" in err and "holding_force" in err
    assert main(["schedule", "validate", "--config", str(cfg), str(table_schedule)]) == 1
    cfg.write_text("[plant]\nswitch_on_time = 0.04\n")  # other solenoids: another actuator
    assert main(["execute", "--config", str(cfg), "--backend", "dry-run",
                 str(table_schedule)]) == 2
    assert "switch_on_time" in capsys.readouterr().err
    assert main(["execute", "--backend", "serial:/dev/dma-opt-none", str(table_schedule)]) == 2
    assert "cannot be opened" in capsys.readouterr().err
    assert main(["execute", "--backend", "tcp:1", str(table_schedule)]) == 2


def test_bad_table_names_the_row(tmp_path, capsys):
    t = tmp_path / "t.csv"
    t.write_text("A\n0 0 0 0\n1 x 0 0\n")
    assert main(["schedule", "export", "--source", "table", "--table", str(t), "--out",
                 str(tmp_path / "s.json")]) == 2
    assert "row 3 column A" in capsys.readouterr().err
    t.write_text("A\n7 0 0 0\n")
    assert main(["schedule", "export", "--source", "table", "--table", str(t), "--out",
                 str(tmp_path / "s.json")]) == 2
    assert "6 healthy" in capsys.readouterr().err


def test_table_row_with_too_few_counts_names_the_file_and_row(tmp_path, capsys):
    """A row with 3 counts for a chain of 4 units: exit 2 naming the file, the row (its line)
    and the counts as a plain list (it was ``counts[0] must be 4 integers but is
    array([3, 3, 1])`` from the assignment, without file or row)."""
    t = tmp_path / "t.csv"
    t.write_text("A\n# dwell\n3 3 1 0\n3 3 1\n")
    assert main(["schedule", "export", "--source", "table", "--table", str(t), "--out",
                 str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err
    assert f"{t}: row 4 column A gives 3 count(s) [3, 3, 1] but chain A has 4 units" in err
    assert "array(" not in err and not (tmp_path / "s.json").exists()


def test_assigner_names_a_wrong_count_vector_as_a_plain_list():
    import numpy as np

    from dma_opt.errors import PatternError
    from dma_opt.hardware import assign_counts
    from dma_opt.model import default_chain

    with pytest.raises(PatternError) as e:
        assign_counts((default_chain(),), np.array([[[3, 3, 1]]]), 0.01)
    assert str(e.value) == ("step 0: counts[0] must be 4 integers (one per unit of chain A) "
                            "but is [3, 3, 1]")


@pytest.mark.parametrize("text, needle", [
    ("A\n3,3,1,0\n9 9 9 9\n", "row 2 has 4 field(s) but the header (A) has 1"),
    ("A\n# a comment\n3 3 1 0\n3,3,1,0\n", "row 4 has 4 field(s) but the header (A) has 1"),
    ("A,t\n3 3 1 0,0\n3 3 1 0\n", "row 3 has 1 field(s) but the header (A,t) has 2"),
])
def test_table_row_with_the_wrong_number_of_fields_names_the_row(tmp_path, capsys, text, needle):
    """Trial finding 2: an unquoted ``3,3,1,0`` is four CSV fields; it was an internal error
    (exit 70, TypeError); now exit 2 naming the file, the row (its line in the file, comments
    counted) and what the format expects."""
    t = tmp_path / "t.csv"
    t.write_text(text)
    assert main(["schedule", "export", "--source", "table", "--table", str(t), "--out",
                 str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err
    assert f"{t}: {needle}" in err and 'quoted ("3,3,1,0")' in err and "internal" not in err
    assert not (tmp_path / "s.json").exists()


def test_execute_dry_run_and_emulator(table_schedule, tmp_path, capsys):
    capsys.readouterr()
    rc = main(["execute", "--backend", "dry-run", "--json", str(table_schedule)])
    out = json.loads(capsys.readouterr().out)
    assert rc in (0, 1) and out["timing_ms"]["steps"] == 11  # 1 = a missed deadline (busy CPU)
    log = tmp_path / "log.csv"
    rc = main(["execute", "--backend", "emulator", "--ack-timeout", "0.5", "--log", str(log),
               str(table_schedule)])
    assert rc in (0, 1)
    assert sum(1 for ln in log.read_text().splitlines() if ln and ln[0].isdigit()) == 11


def test_emulator_command_serves_a_port(table_schedule, tmp_path):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2] / "src") + os.pathsep + \
        env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "dma_opt", "emulator", "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/")
        rc = main(["execute", "--backend", f"serial:{port}", "--ack-timeout", "0.5",
                   str(table_schedule)])
        assert rc in (0, 1)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0
    assert "stopped after" in err and "0 watchdog trip(s)" in err


def test_emulator_process_answers_while_its_plant_is_slow_and_a_motor_unit_fails(
        table_schedule):
    """``dma-opt emulator`` in its own process, its plant integration slowed by 0.2 s per pass
    and motor unit 0 of unit 1 failing 15 ms after the first command: every request is
    acknowledged at the first attempt within 0.15 s, and the run goes on without the motor
    unit."""
    from dma_opt.hardware import load_schedule
    from dma_opt.hardware.backends import SerialBackend
    from dma_opt.hardware.executor import execute_schedule
    from dma_opt.model import default_chain

    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2] / "src") + os.pathsep + \
        env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "dma_opt", "emulator", "--duration", "60",
                             "--plant-work", "0.2", "--fail-motor-unit", "0.015:1:0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/")
        be = SerialBackend(port, default_chain(), ack_timeout=0.15, retries=0)
        rep = execute_schedule(load_schedule(table_schedule), be)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert be.retransmissions == 0
    assert [(f.chain, f.unit, f.motor_unit) for f in rep.failures] == [(0, 1, 0)]
    assert "chain A unit 1 motor unit 0 failed" in err
    # it failed mid-run; every later step was accepted by the device, which refuses (NACK) a
    # state naming a failed motor unit: so none named it, and every step kept its counts
    k = next(n for n, r in enumerate(rep.rows) if r["device_s"] >= rep.failures[0].device_time)
    assert 0 < k < len(rep.rows) - 1
    assert [r["counts"] for r in rep.rows] == [ln.replace(" ", ",")
                                               for ln in TABLE.splitlines()[2:]]


def test_emulator_refuses_a_bad_failure_spec(capsys):
    assert main(["emulator", "--fail-motor-unit", "soon:1:0", "--duration", "0"]) == 2
    assert "expected T:UNIT:MU or T:CHAIN:UNIT:MU" in capsys.readouterr().err
    assert main(["emulator", "--fail-motor-unit", "1:0:9", "--duration", "0"]) == 2
    assert "chain A has no unit 0 motor unit 9" in capsys.readouterr().err


def test_a_backend_that_cannot_be_opened_leaves_no_log(table_schedule, tmp_path, capsys):
    """Trial finding 11: execute and run against a serial port that does not exist fail with
    exit 2 and leave no --log file (the backend is opened before the log is created); an
    existing log is left byte for byte as it was."""
    capsys.readouterr()
    log = tmp_path / "bad.csv"
    assert main(["execute", "--backend", "serial:/dev/dma-opt-none", "--log", str(log),
                 str(table_schedule)]) == 2
    assert "cannot be opened" in capsys.readouterr().err
    assert not log.exists()
    assert main(["run", "--backend", "serial:/dev/dma-opt-none", "--controller", "baseline",
                 "--t-final", "0.05", "--log", str(log), "-q"]) == 2
    assert "cannot be opened" in capsys.readouterr().err
    assert not log.exists()
    log.write_text("earlier,log\n")
    assert main(["execute", "--backend", "serial:/dev/dma-opt-none", "--log", str(log),
                 str(table_schedule)]) == 2
    assert log.read_text() == "earlier,log\n"


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_execute_stopped_by_a_signal_exits_as_a_stop_with_everything_off(tmp_path, signum):
    """A batch system or service manager stops a run with SIGTERM: the exit status says it was
    stopped (143; 130 for Ctrl-C), not bad input (2), and the fail-safe switched all off."""
    t = tmp_path / "long.csv"
    t.write_text("A\n" + "3 3 1 0\n" * 400)  # 4 s at 10 ms
    sched = tmp_path / "long.json"
    assert main(["schedule", "export", "--source", "table", "--table", str(t), "--out",
                 str(sched)]) == 0
    log = tmp_path / "log.csv"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2] / "src") + os.pathsep + \
        env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "dma_opt", "execute", "--backend", "dry-run",
                             "--log", str(log), str(sched)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 120
    while (not log.exists() or sum(1 for ln in log.read_text().splitlines()
                                   if ln[:1].isdigit()) < 5):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.02)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=30)
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum, err
    want = f"dma-opt execute: interrupted by {name}; every solenoid was switched off"
    assert err.splitlines() == [want]
    assert "fail-safe: every solenoid off after" in log.read_text()


def test_log_that_is_a_folder_is_refused_before_the_run(table_schedule, tmp_path, capsys):
    d = tmp_path / "logs"
    d.mkdir()
    assert main(["execute", "--backend", "dry-run", "--log", str(d), str(table_schedule)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"dma-opt execute: error: --log {str(d)!r} is a folder; give a file name (the "
                   "log is a CSV file, appended to when it exists)")
    assert list(d.iterdir()) == []


@pytest.mark.parametrize("command", ["execute", "run"])
def test_log_that_fails_to_open_names_the_flag(table_schedule, capsys, command):
    """A --log path the checks before the run let through (its nearest existing folder is
    writable) but that cannot be created: the error names --log, not a bare errno."""
    log = "/proc/dma-opt-no-such-dir/log.csv"
    args = (["execute", "--backend", "dry-run", "--log", log, str(table_schedule)]
            if command == "execute" else
            ["run", "--backend", "emulator", "--controller", "baseline", "--t-final", "0.05",
             "--log", log, "-q"])
    if not os.access("/proc", os.W_OK):
        pytest.skip("the pre-check refuses this path for a user who cannot write /proc")
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"dma-opt {command}: error: --log {log!r} cannot be written: No such "
                       "file or directory (at '/proc/dma-opt-no-such-dir'); no step ran (the "
                       "device was closed before any pattern was sent)")


@pytest.mark.parametrize("missed, rc", [(0, 0), (3, 1)])
def test_run_exits_1_when_a_deadline_was_missed(monkeypatch, capsys, missed, rc):
    """`run` exits 1, like `execute`, when any step missed its deadline, with a summary line
    saying how many; 0 otherwise.  The loop runs for real (baseline, in-process emulator); only
    its count of missed deadlines is set, so the outcome does not depend on the machine."""
    import dataclasses

    from dma_opt.hardware import executor

    real = executor.run_on_device

    def counted(*a, **kw):
        run = real(*a, **kw)
        return dataclasses.replace(run, timing=dataclasses.replace(run.timing, missed=missed))

    monkeypatch.setattr(executor, "run_on_device", counted)
    capsys.readouterr()
    assert main(["run", "--backend", "emulator", "--controller", "baseline", "--t-final",
                 "0.05"]) == rc
    out, err = capsys.readouterr()
    assert out.startswith("emulator: ") and "applied the controller's earlier plan" in out
    if missed:
        assert f"dma-opt run: {missed} of " in err and "steps missed their deadline" in err
        assert "(acknowledged more than 10 ms after their instant); exit 1" in err
    else:
        assert "missed their deadline" not in err
