"""The closed-loop API (dma_opt.loop): one result with views, files and figures.

Known answers: the result's trajectory is the harness's trajectory for the same inputs (same
arrays); the grid view is the uniform sample grid; every file written round-trips through
pandas / strict JSON to the in-memory views; an MPC solve's horizon figure draws its states.
"""

from __future__ import annotations

import json
import re
import stat
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dma_opt.config import default_config
from dma_opt.loop import ClosedLoopResult, closed_loop
from dma_opt.sim import TimeSwitch, run_closed_loop

PATTERN = re.compile(r"^\d+(,\d+)*(\+\d+(,\d+)*)?$")


def _strict(text: str) -> object:
    def reject(c: str) -> None:
        raise ValueError(f"non-standard JSON constant {c}")

    return json.loads(text, parse_constant=reject)


def _law() -> TimeSwitch:
    return TimeSwitch([0.05], [np.array([3, 3, 3, 3]), np.array([5, 1, 0, 0])])


def test_result_is_the_harness_trajectory_with_views() -> None:
    cfg = default_config()
    res = closed_loop(_law(), cfg, x0=0.085, t_final=0.12, reference=0.09)
    pl = cfg.plant
    ref = run_closed_loop(cfg.chain(), cfg.load(), _law(), 0.085, 0.0, 0.12,
                          control_period=pl.control_period, switch_on_time=pl.switch_on_time,
                          switch_off_time=pl.switch_off_time, sample_dt=1e-3)
    np.testing.assert_array_equal(res.trajectory.t, ref.t)
    np.testing.assert_array_equal(res.trajectory.x, ref.x)
    assert res.reference == 0.09 and res.metrics.reference == 0.09
    assert res.records == () and res.solve_stats() == {}
    grid = res.to_frame("grid")
    assert set(grid["kind"]) <= {"start", "sample", "end"}
    np.testing.assert_allclose(np.diff(grid["t"]), 1e-3, rtol=0, atol=1e-12)
    assert grid["t"].iloc[0] == 0.0 and grid["t"].iloc[-1] == pytest.approx(0.12, abs=1e-12)
    full = res.to_frame()
    assert len(full) > len(grid)  # events and switch rows lie between the grid rows
    assert res.settings["plant"]["x0_m"] == 0.085
    with pytest.raises(ValueError, match="which must be"):
        res.to_frame("nope")  # type: ignore[arg-type]


def test_save_round_trips_strictly_with_umask_modes(tmp_path: Path) -> None:
    import os

    res = closed_loop(_law(), x0=0.085, t_final=0.12, reference=0.09)
    old = os.umask(0o022)
    try:
        files = res.save(tmp_path / "run")
    finally:
        os.umask(old)
    names = {f.name for f in files}
    assert {"trajectory.csv", "trajectory_grid.csv", "steps.csv", "events.csv", "metrics.json",
            "closed_loop.png", "phase.png"} <= names
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o644, f.name
    traj = pd.read_csv(tmp_path / "run" / "trajectory.csv", dtype={"pattern_A": str,
                                                                  "commanded_A": str})
    from dma_opt.io import column_units

    mem = res.to_frame()
    assert list(traj.columns) == list(column_units(mem).columns)
    assert {"t_s", "x_m", "v_m_s", "force_A_N", "work_switch_J", "kind"} <= set(traj.columns)
    np.testing.assert_allclose(traj["x_m"], mem["x"], rtol=1e-15, atol=0)
    grid = pd.read_csv(tmp_path / "run" / "trajectory_grid.csv")
    np.testing.assert_allclose(np.diff(grid["t_s"]), 1e-3, rtol=0, atol=1e-12)
    assert all(PATTERN.match(p) for p in traj["pattern_A"])
    steps = pd.read_csv(tmp_path / "run" / "steps.csv", dtype=str)
    assert all(PATTERN.match(p) for p in steps["commanded_A"])
    ev = pd.read_csv(tmp_path / "run" / "events.csv")
    for d in ev["detail"]:
        assert isinstance(_strict(d), dict)
    summary = _strict((tmp_path / "run" / "metrics.json").read_text())
    assert summary["metrics"]["reference_m"] == 0.09
    for f in files:
        if f.suffix == ".png":
            assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def mpc_run():
    from dma_opt.control.mpc import HybridMPC, HybridMPCOptions, MPCSettings

    cfg = default_config()
    s = MPCSettings(horizon=3, min_dwell=3)
    mpc = HybridMPC(cfg.chains(), cfg.load(), s,
                    HybridMPCOptions(control_period=cfg.plant.control_period))
    return mpc, closed_loop(mpc, cfg, x0=0.095, t_final=0.08)


def test_mpc_result_has_records_stats_and_plots(mpc_run, tmp_path: Path) -> None:
    mpc, res = mpc_run
    assert len(res.records) == 8 == len(res.to_frame("records"))
    rec = res.to_frame("records")
    assert all(PATTERN.match(p) for p in rec["pattern"])
    st = res.solve_stats()
    assert st["steps"] == 8 and sum(st["statuses"].values()) == 8
    assert res.bounds == (mpc.settings.x_min, mpc.settings.x_max)
    assert res.settings["settings"]["horizon"] == 3
    fig = res.plot()
    assert len(fig.axes) >= 5  # position, velocity, counts, changes (+ twin), solve times
    files = res.save(tmp_path, plots=False)
    back = pd.read_csv(tmp_path / "records.csv", dtype={"pattern": str})
    np.testing.assert_allclose(back["objective"], rec["objective"], rtol=1e-15)
    assert _strict((tmp_path / "metrics.json").read_text())["solver"]["steps"] == 8
    assert all(f.suffix != ".png" for f in files)


def test_mpc_result_plot_draws_the_predicted_horizon(mpc_run) -> None:
    from dma_opt.control.mpc import MPCProblem

    mpc, _ = mpc_run
    pr = MPCProblem(mpc.solver.model, mpc.settings, 0.095, 0.0, (np.zeros(4, dtype=int),))
    r = mpc.solver.solve(pr)
    fig = r.plot(pr)
    line = fig.axes[0].get_lines()[0]
    np.testing.assert_allclose(line.get_ydata(), 1e3 * r.states[:, 0])
    ys = [ln.get_ydata()[0] for ln in fig.axes[0].get_lines()]
    assert 1e3 * mpc.settings.x_min in ys and 1e3 * mpc.settings.x_max in ys


def test_of_wraps_any_trajectory() -> None:
    cfg = default_config()
    tr = run_closed_loop(cfg.chain(), cfg.load(), _law(), 0.085, 0.0, 0.05)
    res = ClosedLoopResult.of(tr)
    assert res.metrics is None and res.reference is None
    assert res.to_frame("metrics").empty


# --- save() writes a whole output folder (dma_opt.io.OutputFolder), as the CLI runs do ------------
def test_save_writes_a_manifest_and_replaces_an_earlier_output_whole(tmp_path: Path) -> None:
    from dma_opt.io import MANIFEST, verify_output_folder

    res = closed_loop(_law(), x0=0.085, t_final=0.12, reference=0.09)
    run = tmp_path / "run"
    files = res.save(run)
    assert verify_output_folder(run) == []
    listed = {e["path"] for e in json.loads((run / MANIFEST).read_text())["files"]}
    assert listed == {f.name for f in files}
    assert all(f.parent == run for f in files)
    files = res.save(run, plots=False)  # the figures of the first save must not linger
    assert sorted(p.name for p in run.iterdir()) == sorted([*(f.name for f in files), MANIFEST])
    assert not any(p.suffix == ".png" for p in run.iterdir())
    assert verify_output_folder(run) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no temporary folder left


def test_save_that_fails_midway_leaves_the_earlier_output(tmp_path: Path, monkeypatch) -> None:
    import dma_opt.plots
    from dma_opt.io import verify_output_folder

    res = closed_loop(_law(), x0=0.085, t_final=0.12, reference=0.09)
    run = tmp_path / "run"
    res.save(run, plots=False)
    before = {p.name: p.read_bytes() for p in run.iterdir()}

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(dma_opt.plots, "save_figure", broken)
    with pytest.raises(OSError, match="disk full"):
        res.save(run)  # the tables are written, then the first figure fails
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    assert verify_output_folder(run) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_save_refuses_a_folder_of_other_files_before_any_work(tmp_path: Path) -> None:
    from dma_opt.errors import ParameterError

    res = closed_loop(_law(), x0=0.085, t_final=0.12, reference=0.09)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(ParameterError, match=r"folder '.*mine' already holds 1 file\(s\) that are "
                                             r"not a dma_opt output"):
        res.save(tmp_path / "mine")
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]
    with pytest.raises(ParameterError, match="folder must name an output folder but is empty"):
        res.save("")
