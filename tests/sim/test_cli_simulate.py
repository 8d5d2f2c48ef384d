"""``dma-opt simulate``: files written, the summary agrees with the library, errors are one line."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from dma_opt.cli import main
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.sim import simulate


def test_simulate_constant_pattern_writes_tables_matching_the_library(tmp_path, capsys):
    rc = main(["simulate", "--pattern", "3,3,3,3", "--x0", "0.085", "--t-final", "0.5",
               "--sample-dt", "0.01", "--out", str(tmp_path), "--no-plots", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    df = pd.read_csv(tmp_path / "trajectory.csv")
    ref = simulate(default_chain(4), ReturnSpringLoad(), [3, 3, 3, 3], 0.085, 0.0, 0.5,
                   sample_dt=0.01)
    np.testing.assert_allclose(df["x_m"].to_numpy(), ref.x, rtol=0, atol=1e-15)
    assert {"t_s", "x_m", "v_m_s", "force_A_N", "energy_total_J", "pattern_A"} <= set(df.columns)
    assert out["x_final_m"] == pytest.approx(ref.x[-1], abs=1e-15)
    assert (tmp_path / "events.csv").exists()


def test_simulate_velocity_switch_with_plots(tmp_path, capsys):
    rc = main(["simulate", "--pattern", "3,3,0,0", "--switch", "velocity:3,3,0,0/5,1,0,0",
               "--x0", "0.085", "--t-final", "0.3", "--out", str(tmp_path), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["events"]["switch"] >= 1
    for f in ("trajectory.csv", "events.csv", "steps.csv", "phase.png", "time.png"):
        assert (tmp_path / f).stat().st_size > 0
    steps = pd.read_csv(tmp_path / "steps.csv")
    assert set(steps["commanded_A"]) <= {"3,3,0,0", "5,1,0,0"}


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["--switch", "velocity:3,3,0,0"], "--switch must be"),
        (["--pattern", "9,0,0,0"], "only 6 healthy"),
        (["--pattern", "3,3,3,3", "--x0", "nan"], "--x0 must be a finite length"),
        (["--pattern", "3,3,3,3", "--x0", "85"], "did you give millimetres? 85 mm = 0.085 m"),
        (["--pattern", "1,1+1,1"], "must give 1 pattern"),
        ([], "give --pattern"),
    ],
)
def test_simulate_bad_input_is_one_line(tmp_path, capsys, argv, msg):
    base = {"--x0": "0.085", "--t-final": "0.1", "--out": str(tmp_path)}
    args = ["simulate", *argv]
    for k, v in base.items():
        if k not in argv:
            args += [k, v]
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2
    assert msg in err and err.count("\n") == 1
