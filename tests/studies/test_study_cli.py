"""``dma-opt study run`` / ``study report`` as a user types them: outputs, bad input, exit codes."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pandas as pd
import pytest

from dma_opt.cli import main

SPEC = """
[study]
name = "cli"
seed = 3
t_final = 0.5
repeats = 2
metrics = ["radius", "toggles_per_second"]

[[axes]]
key = "unit.stiffness"
values = [95.0, 105.0]

[[axes]]
key = "plant.mass"
values = [0.4, 0.5]

[[scenarios]]
name = "step"
x0 = 0.095
reference = 0.090
position_noise = 1e-5

[[controllers]]
name = "baseline"
type = "baseline"
"""


def test_run_then_report(tmp_path: Path, capsys) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    assert main(["study", "run", str(spec), "--check"]) == 0
    assert "8 runs (4 points x 1 scenarios x 1 controllers x 2 repeats)" in capsys.readouterr().out
    out = tmp_path / "out"
    assert main(["study", "run", str(spec), "--out", str(out), "--engine", "serial",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["runs"] == 8 and res["run_now"] == 8 and res["failed"] == 0
    assert main(["study", "run", str(spec), "--out", str(out), "--engine", "serial",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["skipped"] == 8
    df = pd.read_parquet(out / "runs.parquet")
    assert len(df) == 8 and set(df["plant.mass"]) == {0.4, 0.5}
    assert (out / "spec.toml").read_text() == SPEC
    assert main(["study", "report", str(out)]) == 0
    files = capsys.readouterr().out.split()
    names = {Path(f).name for f in files}
    assert {"report.md", "pareto.png", "metric_unit_stiffness.png", "metric_plant_mass.png",
            "heatmap_radius.png"} <= names
    md = (out / "report" / "report.md").read_text()
    assert "8 runs = 4 axis points x 1 scenario(s) x 1 controller(s) x 2 repeat(s)" in md
    assert " ± " in md  # spread over the two repeats
    # axes without a label of their own are named with their unit
    assert "| unit.stiffness (N/m) |" in md and "| plant.mass (kg) |" in md


@pytest.mark.parametrize(("text", "needle"), [
    (SPEC.replace('key = "plant.mass"', 'key = "plant.weight"'), "'plant.weight'"),
    (SPEC.replace("values = [0.4, 0.5]", "values = []"), "axis 'plant.mass'"),
    (SPEC.replace("values = [0.4, 0.5]", "values = [0.4, -0.5]"), "mass"),
    (SPEC + "\n[extra]\n", "'extra'"),
])
def test_bad_spec_is_one_line_before_any_run(tmp_path: Path, capsys, text: str,
                                             needle: str) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(text)
    out = tmp_path / "out"
    assert main(["study", "run", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dma-opt study run: error:") and needle in err and "\n" not in err
    assert not out.exists()  # nothing ran, nothing written


def test_bad_arguments(tmp_path: Path, capsys) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    assert main(["study", "run", str(spec), "--out", str(tmp_path / "o"), "--engine", "local",
                 "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "--scheduler needs --engine dask" in capsys.readouterr().err
    if importlib.util.find_spec("distributed") is not None:  # not an address: named, and why
        assert main(["study", "run", str(spec), "--out", str(tmp_path / "o"), "--scheduler",
                     "foo"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("dma-opt study run: error: --scheduler must be a Dask "
                              "scheduler's address such as tcp://10.0.0.1:8786 but is 'foo' ("), err
        assert len(err.splitlines()) == 1
        assert not (tmp_path / "o").exists()
    assert main(["study", "run", str(spec), "--out", str(tmp_path / "o"), "--workers",
                 "0"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err
    assert main(["study", "report", str(tmp_path)]) == 2
    assert "not a study store" in capsys.readouterr().err


def test_heatmap_panels_share_one_y_label_and_cell_means() -> None:
    """One panel per controller, one y label for the row (beside every panel it overlapped the
    panel to its left), and each cell shows the mean over the repeats at that point."""
    from dma_opt.plots import study_heatmap_figure

    df = pd.DataFrame({
        "controller": ["a"] * 4 + ["b"] * 4,
        "x": [0, 1, 0, 1] * 2,
        "y": [0, 0, 0, 0, 0, 0, 0, 0],
        "radius": [1e-3, 2e-3, 3e-3, 4e-3, 5e-3, 6e-3, 7e-3, 8e-3],
    })
    fig = study_heatmap_figure(df, "x", "y", "radius", x_label="X", y_label="Y")
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title() for ax in panels] == ["a", "b"]
    assert [ax.get_ylabel() for ax in panels] == ["Y", ""]
    assert all(ax.get_xlabel() == "X" for ax in panels)
    # mean of (1, 3) mm and (2, 4) mm in panel a; (5, 7) and (6, 8) in panel b, in mm
    texts = [[t.get_text() for t in ax.texts] for ax in panels]
    assert texts == [["2", "3"], ["6", "7"]]


def test_quiet_study_run_prints_no_progress(tmp_path: Path) -> None:
    """Progress lines go to stderr (also when it is a file: a batch job's log); -q silences
    them.  Real processes: under pytest the logging goes to its capture, not to stderr."""
    import os
    import subprocess
    import sys

    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2] / "src")}
    errs = {}
    for quiet in (False, True):
        cmd = [sys.executable, "-m", "dma_opt", "study", "run", str(spec), "--out",
               str(tmp_path / f"q{quiet}"), "--engine", "serial", "--max-runs", "2"]
        p = subprocess.run(cmd + (["-q"] if quiet else []), check=False, capture_output=True,
                           text=True,
                           env=env, timeout=300)
        assert p.returncode == 0, p.stderr
        assert "2 runs done now, 0 already finished, 6 left for later (--max-runs)" in p.stdout
        errs[quiet] = p.stderr
    assert "ETA" in errs[False] and "6 left for later by max_runs" in errs[False]
    assert "ETA" not in errs[True] and "runs done (" not in errs[True]


def test_dask_study_is_quiet_and_a_finished_one_starts_no_cluster(tmp_path: Path) -> None:
    """Dask's scheduler, nanny and worker log at INFO; only dma_opt's own lines may reach the
    user's stderr, even when another Dask cluster (a notebook's, say) holds the scheduler's
    default HTTP port 8787.  Resuming a finished study starts no cluster at all."""
    import contextlib
    import os
    import socket
    import subprocess
    import sys

    pytest.importorskip("distributed", reason="the dask engine needs the [cluster] extra")
    busy = socket.socket()
    with contextlib.suppress(OSError):  # already taken by someone else: just as good
        busy.bind(("", 8787))
        busy.listen()
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2] / "src")}
    cmd = [sys.executable, "-m", "dma_opt", "study", "run", str(spec), "--out",
           str(tmp_path / "d"), "--engine", "dask", "--workers", "1", "--max-runs", "1"]
    first = subprocess.run(cmd, check=False, capture_output=True, text=True, env=env,
                           timeout=300)
    assert first.returncode == 0, first.stderr
    assert "1 runs done now" in first.stdout
    lines = first.stderr.strip().splitlines()
    assert lines and all(ln.startswith("study cli:") for ln in lines), lines
    quiet = subprocess.run(cmd + ["-q"], check=False, capture_output=True, text=True, env=env,
                           timeout=300)
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr
    busy.close()


def test_nothing_to_run_starts_no_engine(tmp_path: Path, monkeypatch) -> None:
    from dma_opt.studies import engine
    from dma_opt.studies.spec import load_spec

    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    first = engine.run_study(load_spec(spec), tmp_path / "o", engine="serial", progress=False)
    assert first.n_run == 8

    def no_engine(*args):
        raise AssertionError("an engine was started with nothing to run")

    monkeypatch.setitem(engine._ENGINE_FUNCS, "dask", no_engine)
    again = engine.run_study(load_spec(spec), tmp_path / "o", engine="dask", progress=False)
    assert again.n_run == 0 and again.n_skipped == 8


def test_every_axis_unit_names_a_key_an_axis_can_take() -> None:
    from dataclasses import fields

    from dma_opt.studies.spec import KEY_UNITS, Scenario, _known_config_keys, axis_label

    known = _known_config_keys()
    scenario = {f.name for f in fields(Scenario)}
    for key in KEY_UNITS:
        table, name = key.split(".", 1)
        assert name in (scenario if table == "scenario" else known[table]), key
    assert axis_label("unit.stiffness") == "unit.stiffness (N/m)"
    assert axis_label("chain.n_units") == "chain.n_units"
