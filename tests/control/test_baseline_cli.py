"""``dma-opt baseline``: design, table and run."""

from __future__ import annotations

import json

import pytest

from dma_opt.cli import main
from dma_opt.io import load_lookup_table
from dma_opt.model import default_chain


def test_design_json(capsys):
    assert main(["baseline", "design", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sea_ranks"] == [2, 2]
    assert len(out["feedback_gain"]) == 2 and len(out["observer_poles"]) == 2


def test_table_written_and_loadable(tmp_path, capsys):
    path = tmp_path / "table.npz"
    assert main(["baseline", "table", "--points", "200", "--out", str(path)]) == 0
    tab = load_lookup_table(path, default_chain())
    assert tab.forces.shape == (210, 200)
    assert main(["baseline", "table", "--points", "1", "--out", str(path)]) == 2
    assert "--points" in capsys.readouterr().err


def test_run_writes_metrics(tmp_path, capsys):
    assert main(["baseline", "run", "--method", "II", "--t-final", "0.5",
                 "--out", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["metrics"]["pullouts"] == 0
    assert {p.name for p in tmp_path.iterdir()} == {"metrics.json", "trajectory.csv",
                                                    "steps.csv", "phase.png",
                                                    "closed_loop.png", "manifest.json"}
    # the trajectory as `mpc run` writes it: every recorded instant, with units in the names
    import pandas as pd

    traj = pd.read_csv(tmp_path / "trajectory.csv")
    assert {"t_s", "x_m", "v_m_s", "kind"} <= set(traj.columns)
    assert traj.t_s.iloc[0] == 0.0 and traj.t_s.iloc[-1] == pytest.approx(0.5)
    assert traj.x_m.iloc[0] == pytest.approx(out["x0_m"])
