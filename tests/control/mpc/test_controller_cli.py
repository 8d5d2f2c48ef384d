"""``dma-opt mpc step`` / ``mpc run`` / ``demo``: known answers, files, and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dma_opt.cli import main
from dma_opt.control.mpc.problem import MPCProblem, MPCSettings, evaluate_plan
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.prediction import PredictionModel


def test_mpc_step_json_reproduces_the_known_optimum(capsys) -> None:
    # default configuration: horizon 10, dwell 3 -> the notes' 2.969669
    assert main(["mpc", "step", "--x0", "0.095", "--v0", "0", "--previous", "0,0,0,0",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)  # stdout is exactly one JSON object
    for key in ("patterns", "states", "objective", "bound", "status", "solve_time_s"):
        assert key in out
    assert out["status"] == "optimal"
    assert out["objective"] == pytest.approx(2.969669, abs=5e-7 + 1e-4 * 2.969669)
    assert out["bound"] <= out["objective"]
    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    pr = MPCProblem(model, MPCSettings(min_dwell=3), 0.095, 0.0, (np.zeros(4, dtype=int),))
    ev = evaluate_plan(pr, [tuple(np.array(p) for p in step) for step in out["patterns"]])
    assert ev.feasible and ev.objective == pytest.approx(out["objective"], rel=1e-12)
    assert np.allclose(np.array(out["states"]), ev.states)


def test_mpc_step_infeasible_names_the_cause(capsys) -> None:
    # an infeasible solve is not a success: exit 1, the full result on stdout, the cause on stderr
    assert main(["mpc", "step", "--x0", "0.095", "--v0", "0.3", "--json"]) == 1
    cap = capsys.readouterr()
    assert cap.err.startswith("dma-opt mpc step: infeasible:") and len(cap.err.splitlines()) == 1
    out = json.loads(cap.out)
    assert out["status"] == "infeasible" and "position bounds" in out["message"]
    assert out["patterns"] == []


def test_mpc_step_soft_window_returns_the_least_violating_plan(capsys) -> None:
    # the same state with --window soft: a plan (exit 0), its violation, the reason on stderr
    assert main(["mpc", "step", "--x0", "0.095", "--v0", "0.3", "--window", "soft",
                 "--json"]) == 0
    cap = capsys.readouterr()
    assert cap.err.startswith("dma-opt mpc step: window_violated: window violated")
    out = json.loads(cap.out)
    assert out["status"] == "window_violated" and out["window_violation"] > 0
    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    st = MPCSettings(min_dwell=3, window="soft")
    pr = MPCProblem(model, st, 0.095, 0.3, (np.zeros(4, dtype=int),))
    ev = evaluate_plan(pr, [tuple(np.array(p) for p in step) for step in out["patterns"]])
    assert ev.feasible and ev.objective == pytest.approx(out["objective"], rel=1e-12)
    assert ev.window_violation == pytest.approx(out["window_violation"], rel=1e-12)


@pytest.mark.parametrize(
    "argv, msg",
    [(["mpc", "step", "--x0", "abc"], "--x0 must be a number"),
     (["mpc", "step", "--x0", "0.09", "--previous", "1,2"], "chain has 4 units"),
     (["mpc", "step", "--x0", "0.09", "--previous", "7,0,0,0"], "only 6 healthy"),
     (["mpc", "step", "--x0", "0.09", "--solver", "nope"], "solver must be one of"),
     (["mpc", "run", "--t-final", "0", "--out", "x"], "--t-final must be > 0")],
)
def test_mpc_bad_input_is_one_error_line(argv, msg, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_mpc_run_writes_trajectory_records_and_plot(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["mpc", "run", "--t-final", "0.12", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == 12
    for name in ("trajectory.csv", "records.csv", "metrics.json", "closed_loop.png",
                 "phase.png"):
        assert (out / name).is_file()
    import pandas as pd

    rec = pd.read_csv(out / "records.csv")
    assert len(rec) == 12
    assert set(rec["status"]) <= {"optimal", "time_limit"}
    assert (rec["bound"] <= rec["objective"] + 1e-12).all()


def test_mpc_run_and_the_python_api_name_the_records_table_alike(tmp_path, capsys) -> None:
    """`mpc run` once wrote solve_records.csv where ClosedLoopResult.save writes records.csv
    for the same table (one row per MPC step): one name, the same columns."""
    import pandas as pd

    from dma_opt.config import default_config
    from dma_opt.control.mpc import HybridMPCOptions, make_mpc
    from dma_opt.loop import closed_loop

    assert main(["mpc", "run", "--t-final", "0.05", "--x0", "0.095", "--no-plots", "--out",
                 str(tmp_path / "cli"), "-q"]) == 0
    capsys.readouterr()
    cfg = default_config()
    mpc = make_mpc(cfg.chains(), cfg.load(), cfg.mpc,
                   HybridMPCOptions(control_period=cfg.plant.control_period))
    closed_loop(mpc, cfg, x0=0.095, t_final=0.05).save(tmp_path / "api", plots=False)
    cli = {p.name for p in (tmp_path / "cli").iterdir()}
    api = {p.name for p in (tmp_path / "api").iterdir()}
    assert "records.csv" in cli & api and not any("solve_records" in n for n in cli | api)
    a, b = (pd.read_csv(tmp_path / d / "records.csv") for d in ("cli", "api"))
    assert list(a.columns) == list(b.columns) and len(a) == len(b) == 5


def test_demo_function_writes_its_summary(tmp_path) -> None:
    from dma_opt.studies.mpc_study import demo

    files = demo(tmp_path, t_final=0.15)
    text = (tmp_path / "summary.md").read_text()
    assert "| return | MPC |" in text and "baseline" in text
    assert (tmp_path / "return" / "records.csv") in files


def test_mpc_step_json_with_a_highs_backend_is_one_clean_object(tmp_path) -> None:
    """HiGHS prints a banner from C++ on fd 1; stdout must still be exactly one JSON object."""
    import json
    import subprocess
    import sys

    cfg = tmp_path / "h2.toml"
    cfg.write_text("[mpc]\nhorizon = 2\nmin_dwell = 1\n")
    proc = subprocess.run(
        [sys.executable, "-m", "dma_opt", "mpc", "step", "--config", str(cfg), "--x0",
         "0.095", "--v0", "0", "--previous", "0,0,0,0", "--solver", "highs-hull", "--json"],
        capture_output=True, text=True, check=False, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    obj = json.loads(proc.stdout)  # fails on any banner line
    # the design notes' optimum at T = 2 from this start (also confirmed by enumeration)
    assert obj["status"] == "optimal" and abs(obj["objective"] - 1.003793) < 1e-6
