"""The hanging mass at the edges: ``load = "hanging"`` in a configuration and every CLI command
that drives a load (simulate, baseline run, mpc step, mpc run)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dma_opt.cli import main
from dma_opt.config import config_from_dict, load_config
from dma_opt.control.mpc import make_solver
from dma_opt.control.mpc.problem import MPCProblem
from dma_opt.errors import ConfigError
from dma_opt.model.loads import HangingLoad


@pytest.fixture()
def cfg_file(tmp_path: Path) -> Path:
    p = tmp_path / "hanging.toml"
    p.write_text('[plant]\nload = "hanging"\nmass = 0.1\ngravity = 9.81\n')
    return p


def test_config_builds_the_hanging_load(cfg_file: Path) -> None:
    cfg = load_config(cfg_file)
    assert cfg.load() == HangingLoad(mass=0.1, gravity=9.81)
    assert len(cfg.chains()) == 1
    assert config_from_dict({"plant": {"load": "hanging"}}).load() == HangingLoad()  # 0.1 kg
    with pytest.raises(ConfigError, match="'hanging'"):
        config_from_dict({"plant": {"load": "hung"}})
    with pytest.raises(ConfigError, match="gravity"):
        config_from_dict({"plant": {"load": "hanging", "gravity": -1.0}})


def test_simulate_command(cfg_file: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "sim"
    assert main(["simulate", "--config", str(cfg_file), "--pattern", "3,3,3,3", "--x0", "0.09",
                 "--t-final", "0.3", "--out", str(out), "--no-plots", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    # no damping, no switching: the energy (with the gravity potential -m g x) is conserved
    assert res["energy_end_J"] == pytest.approx(res["energy_start_J"], abs=1e-12)
    assert (out / "trajectory.csv").is_file()


def test_mpc_step_matches_the_solver(cfg_file: Path, capsys) -> None:
    assert main(["mpc", "step", "--config", str(cfg_file), "--x0", "0.095", "--v0", "0",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    cfg = load_config(cfg_file)
    model = cfg.prediction_model()
    res = make_solver("search", model, cfg.mpc).solve(
        MPCProblem(model, cfg.mpc, 0.095, 0.0, (np.zeros(4, dtype=int),)))
    assert out["status"] == res.status == "optimal"
    assert out["objective"] == pytest.approx(res.objective, rel=1e-12)
    assert out["patterns"] == res.plan.tolist()


def test_baseline_and_mpc_runs(cfg_file: Path, tmp_path: Path, capsys) -> None:
    assert main(["baseline", "run", "--config", str(cfg_file), "--t-final", "0.3",
                 "--out", str(tmp_path / "b"), "--json", "-q"]) == 0
    base = json.loads(capsys.readouterr().out)
    assert base["metrics"]["pullouts"] == 0
    assert main(["mpc", "run", "--config", str(cfg_file), "--t-final", "0.3", "--no-plots",
                 "--out", str(tmp_path / "m"), "--json", "-q"]) == 0
    run = json.loads(capsys.readouterr().out)
    assert run["steps"] == 30 and run["solver"]["statuses"] == {"optimal": 30}
    assert abs(run["x_final_m"] - 0.090) < 2e-3
