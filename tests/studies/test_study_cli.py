"""``dma-opt study run`` / ``study report`` as a user types them: outputs, bad input, exit codes."""

from __future__ import annotations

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
    assert err.startswith("dma-opt study: error:") and needle in err and "\n" not in err
    assert not out.exists()  # nothing ran, nothing written


def test_bad_arguments(tmp_path: Path, capsys) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    assert main(["study", "run", str(spec), "--out", str(tmp_path / "o"), "--engine", "local",
                 "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "--scheduler needs --engine dask" in capsys.readouterr().err
    assert main(["study", "run", str(spec), "--out", str(tmp_path / "o"), "--workers",
                 "0"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err
    assert main(["study", "report", str(tmp_path)]) == 2
    assert "not a study store" in capsys.readouterr().err
