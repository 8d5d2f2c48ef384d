"""Schedules made by the controllers, as the README's hardware steps make them.

`schedule export --controller mpc` (the default), `--source plan` and `run --controller mpc` once
crashed with a TypeError (an out-of-date call of make_mpc and of PredictionModel) while every
test used hand-written tables; these run each path end to end.  A schedule that breaks a rule is
written for inspection but the command exits 1, since `execute` would refuse it.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dma_opt.cli import main

pytest.importorskip("serial", reason="the hardware commands need the 'hardware' extra")
pytest.importorskip("cobs", reason="the hardware commands need the 'hardware' extra")


def _export(args: list[str], capsys) -> tuple[int, dict]:
    rc = main(["schedule", "export", *args, "--json", "-q"])
    return rc, json.loads(capsys.readouterr().out)


@pytest.mark.slow
def test_mpc_closed_loop_export_is_valid_and_validates(tmp_path: Path, capsys) -> None:
    out = tmp_path / "plan.json"
    rc, res = _export(["--controller", "mpc", "--t-final", "0.5", "--out", str(out)], capsys)
    assert rc == 0 and res["valid"] and res["steps"] == 50
    assert main(["schedule", "validate", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["controller"] == "mpc" and doc["control_period"] == 0.01


@pytest.mark.slow
def test_open_loop_plan_export_has_one_step_per_horizon_step(tmp_path: Path, capsys) -> None:
    out = tmp_path / "p.json"
    rc, res = _export(["--source", "plan", "--x0", "0.095", "--out", str(out)], capsys)
    assert rc == 0 and res["valid"]
    assert res["steps"] == 10  # the default horizon
    assert main(["schedule", "validate", str(out)]) == 0


@pytest.mark.slow
def test_a_rule_breaking_export_is_written_but_exits_1(tmp_path: Path, capsys) -> None:
    """The paper's baseline switches faster than the 30 ms switch-on allows: the file is
    written (to inspect it), the exit code is 1 and the message says execute will refuse it."""
    out = tmp_path / "b.json"
    rc = main(["schedule", "export", "--controller", "baseline", "--t-final", "3", "--out",
               str(out), "-q"])
    err = capsys.readouterr().err
    assert rc == 1
    assert out.is_file()
    assert "execute` will refuse it" in err and "switching" in err
    assert main(["schedule", "validate", str(out)]) == 1


@pytest.mark.slow
def test_run_mpc_solves_within_its_deadline_in_its_own_process(monkeypatch, capsys) -> None:
    """`run --controller mpc` with a fallback: the MPC's solver gets a time limit of
    RUN_TIME_SHARE of the deadline (the configuration sets none) and the MPC runs in its own
    process; the run ends with every step accounted for."""
    from dma_opt.cli import hardware as cli_hw
    from dma_opt.hardware import isolated

    made = []

    class Spy(isolated.IsolatedController):
        def __init__(self, controller, **kw):
            made.append((controller, kw))
            super().__init__(controller, **kw)

    monkeypatch.setattr(isolated, "IsolatedController", Spy)
    rc = main(["run", "--backend", "emulator", "--controller", "mpc", "--t-final", "0.3",
               "--compute-deadline", "0.004", "--json"])
    cap = capsys.readouterr()
    # a run that ended in an error prints no JSON: say which error (seen twice, under load)
    assert cap.out, f"exit {rc}, no JSON; stderr: {cap.err[-2000:]}"
    res = json.loads(cap.out)
    # exit 1 exactly when a deadline was missed (a busy machine may miss one)
    assert rc == (1 if res["timing_ms"]["missed"] else 0)
    assert res["steps"] + len(res["skipped_instants"]) == 30
    assert not set(res["fell_back"]) & set(res["from_plan"])
    assert len(made) == 1 and made[0][1] == {"realtime_priority": None}
    assert made[0][0].settings.time_limit == pytest.approx(cli_hw.RUN_TIME_SHARE * 0.004)
    # without a fallback nothing is bounded: the configuration's settings as they are
    made.clear()
    rc = main(["run", "--backend", "emulator", "--controller", "mpc", "--t-final", "0.05",
               "--fallback", "none", "--json"])
    cap = capsys.readouterr()
    assert cap.out, f"exit {rc}, no JSON; stderr: {cap.err[-2000:]}"
    res = json.loads(cap.out)
    assert rc == (1 if res["timing_ms"]["missed"] else 0) and made == []


def test_a_refused_priority_of_the_mpc_process_names_the_users_value(monkeypatch, capsys):
    """The MPC's process runs one below the loop (``--realtime-priority 50`` gives it 49); when
    the system refuses it, the error names the 50 the user typed, and 49 as what was asked."""
    from dma_opt.cli import hardware as cli_hw
    from dma_opt.errors import ParameterError
    from dma_opt.hardware import executor

    asked = []

    def refuse(priority):
        asked.append(priority)
        raise ParameterError(f"realtime priority {priority}: the system does not permit "
                             "SCHED_FIFO to this process")

    # the forked child looks the function up in the module at its start: it sees this one
    monkeypatch.setattr(executor, "set_realtime_priority", refuse)
    orig = cli_hw._controller
    # the baseline stands in for the MPC (no tables to build); the MPC's path is unchanged
    monkeypatch.setattr(cli_hw, "_controller", lambda name, cfg, *a, **k: orig("baseline", cfg))
    rc = main(["run", "--backend", "emulator", "--controller", "mpc", "--t-final", "0.05",
               "--realtime-priority", "50"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "--realtime-priority 50: the MPC's process runs one below the loop, at 49" in err
    assert "no step ran" in err
    assert asked == []  # the refusal came from the child; the loop never asked for its 50
