"""``dma-opt design`` and ``dma-opt fit`` end to end: one JSON object on stdout with --json (readable text without), the files they
write, every other command accepting design.toml / params.toml with --config, and bad input."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dma_opt.cli import main
from dma_opt.config import load_config
from dma_opt.design import synthesize
from dma_opt.errors import ParameterError
from dma_opt.model import Chain, UnitParams

SRC = Path(__file__).resolve().parents[2] / "src"

SPEC = """
[design]
stiffness = "per_unit"
starts = 3

[[critical]]
pattern = [4, 0, 1, 3]
targets = [0.0865, 0.0935, 0.0975]

[[critical]]
pattern = [6, 2, 0, 0]
targets = [0.091]

[constraints]
operating_max = 0.090
pullout_margin = 0.0005
"""


def _run_design(d: Path, spec: str) -> tuple[Path, dict]:
    (d / "spec.toml").write_text(spec)
    env = {**os.environ, "PYTHONPATH": str(SRC), "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-m", "dma_opt", "design", str(d / "spec.toml"),
                           "--out", str(d / "out"), "--json"], check=False, capture_output=True, text=True, env=env,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)  # one JSON object and nothing else (IPOPT is silent)
    assert proc.stdout.count("\n") == 1
    return d / "out", summary


@pytest.fixture(scope="module")
def designed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A per-unit design (units differ: [[chain.units]] tables with their own stiffness)."""
    return _run_design(tmp_path_factory.mktemp("design"), SPEC)


@pytest.fixture(scope="module")
def designed_shared(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A shared-stiffness design (identical units): the MPC's fast identical-unit path applies.

    The MPC on a chain of differing units searches all 2401 ordered patterns and takes minutes
    to build its tables on this machine, too long for a test; ``mpc step`` is run on this one.
    """
    return _run_design(tmp_path_factory.mktemp("design_shared"),
                       SPEC.replace('stiffness = "per_unit"', 'stiffness = "shared"'))


def test_design_writes_its_files_and_a_certified_summary(designed: tuple[Path, dict]) -> None:
    out, summary = designed
    for name in ("design.toml", "report.md", "force_length.png", "stiffness_length.png", "summary.json"):
        assert (out / name).is_file(), name
    assert summary["status"] == "feasible" and summary["optimum"] == "global"
    assert summary["objective"] >= summary["lower_bound"] - 1e-12
    report = (out / "report.md").read_text()
    assert "**Optimum: global.**" in report and "All constraints hold." in report
    # design.toml is the design: its chain reproduces the reported critical lengths exactly
    cfg = load_config(out / "design.toml")
    chain = cfg.chain()
    np.testing.assert_allclose(chain.critical_lengths([4, 0, 1, 3]), summary["critical_lengths"][0], atol=1e-15)
    np.testing.assert_allclose([u.stiffness for u in cfg.units], [k[0] for k in summary["stiffness"]], rtol=1e-15)


COMMANDS = [
    ["config", "show"],
    ["force", "--pattern", "4,0,1,3", "--length", "0.088", "--json"],
    ["patterns", "--level", "8", "--csv"],
    ["plot", "force-length", "--pattern", "4,0,1,3", "--out", "{tmp}/fl.png"],
    ["simulate", "--pattern", "4,0,1,3", "--x0", "0.09", "--t-final", "0.05", "--no-plots", "--out", "{tmp}/sim"],
    ["baseline", "run", "--t-final", "0.05", "--out", "{tmp}/base"],
]


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: " ".join(c[:2]))
def test_every_command_accepts_design_toml(designed: tuple[Path, dict], cmd: list[str], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    out, _ = designed
    args = [a.replace("{tmp}", str(tmp_path)) for a in cmd] + ["--config", str(out / "design.toml")]
    if cmd[0] == "plot":
        args = [cmd[0], cmd[1], "--config", str(out / "design.toml")] + [a.replace("{tmp}", str(tmp_path)) for a in cmd[2:]]
    elif cmd[0] in ("baseline", "mpc", "config"):
        args = cmd[:2] + ["--config", str(out / "design.toml")] + [a.replace("{tmp}", str(tmp_path)) for a in cmd[2:]]
    assert main(args) == 0, capsys.readouterr().err


def test_mpc_step_accepts_a_shared_design_toml(designed_shared: tuple[Path, dict],
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out, _ = designed_shared
    cfg = load_config(out / "design.toml")
    assert cfg.units is not None and cfg.chain().identical
    assert main(["mpc", "step", "--config", str(out / "design.toml"), "--x0", "0.092", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["status"] == "optimal"


TRUE = [UnitParams(stiffness=k, rest_active=0.0191, rest_inactive=0.0191 + t)
        for k, t in [(98, 0.0041), (110, 0.0039), (104, 0.0040), (95, 0.0042)]]


def _write_csv(path: Path, rows: list[dict], columns: list[str]) -> Path:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        w.writeheader()
        w.writerows(rows)
    return path


def _synthetic_rows(mask_column: bool = False) -> list[dict]:
    chain = Chain(TRUE)
    pats = [[4, 0, 1, 3], [6, 2, 0, 0], [3, 3, 1, 1], [2, 2, 2, 2], [0, 0, 0, 0]]
    data = synthesize(chain, pats, np.linspace(0.075, 0.1, 30))
    rows = []
    for L, F, m in zip(data.length, data.force, data.masks, strict=True):
        row = {"length_m": repr(float(L)), "force_N": repr(float(F)),
               "pattern": ",".join(str(int(v)) for v in m.sum(axis=1))}
        if mask_column:
            row["mask"] = ";".join("".join(str(j) for j in np.flatnonzero(u)) for u in m)
        rows.append(row)
    return rows


def test_fit_recovers_writes_params_and_params_work_everywhere(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = _write_csv(tmp_path / "data.csv", _synthetic_rows(mask_column=True), ["length_m", "force_N", "pattern", "mask"])
    assert main(["fit", str(data), "--out", str(tmp_path / "params.toml"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["parameters"]["stiffness[1]"] == pytest.approx(110.0, rel=1e-9)
    assert summary["parameters"]["stroke[3]"] == pytest.approx(0.0042, rel=1e-9)
    for name in ("params.toml", "params_report.md", "params_residuals.png"):
        assert (tmp_path / name).is_file()
    cfg = load_config(tmp_path / "params.toml")
    assert [u.stiffness for u in cfg.units] == pytest.approx([98, 110, 104, 95], rel=1e-9)
    for cmd in (["config", "show"], ["force", "--pattern", "4,0,1,3", "--length", "0.088", "--json"],
                ["simulate", "--pattern", "4,0,1,3", "--x0", "0.09", "--t-final", "0.05", "--no-plots",
                 "--out", str(tmp_path / "sim")]):
        args = cmd[:2] + ["--config", str(tmp_path / "params.toml")] + cmd[2:] if cmd[0] in ("config", "mpc") \
            else cmd + ["--config", str(tmp_path / "params.toml")]
        assert main(args) == 0


@pytest.mark.parametrize("edit, needle", [
    (lambda rows, cols: (rows, [c for c in cols if c != "force_N"]), "missing column(s) force_N"),
    (lambda rows, cols: ([{**r, "force_N": "nan"} if i == 3 else r for i, r in enumerate(rows)], cols),
     "row 5, column force_N: 'nan' is not finite"),
    (lambda rows, cols: ([{**r, "length_m": "-0.08"} if i == 0 else r for i, r in enumerate(rows)], cols),
     "row 2, column length_m: -0.08 is negative"),
    (lambda rows, cols: ([{**r, "pattern": "7,0,1,3"} if i == 1 else r for i, r in enumerate(rows)], cols),
     "row 3, column pattern: pattern[0] = 7 but unit 0 has only 6"),
    (lambda rows, cols: ([{**r, "pattern": "4,0,1"} if i == 1 else r for i, r in enumerate(rows)], cols),
     "row 3, column pattern: '4,0,1' has 3 units but the actuator has 4"),
    (lambda rows, cols: ([{**r, "mask": "0123;;0;01"} if i == 0 else r for i, r in enumerate(rows)], cols),
     "row 2, column mask: unit 3 has 2 motor units on but the pattern says 3"),
    (lambda rows, cols: ([{**r, "length_m": "abc"} if i == 2 else r for i, r in enumerate(rows)], cols),
     "row 4, column length_m: 'abc' is not a number"),
])
def test_bad_data_names_the_row_and_column(tmp_path: Path, capsys: pytest.CaptureFixture[str], edit, needle: str) -> None:
    rows = _synthetic_rows(mask_column=True)
    cols = ["length_m", "force_N", "pattern", "mask"]
    rows, cols = edit(rows, cols)
    rows = [{k: v for k, v in r.items() if k in cols} for r in rows]
    data = _write_csv(tmp_path / "bad.csv", rows, cols)
    assert main(["fit", str(data), "--out", str(tmp_path / "p.toml")]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "p.toml").exists()


def test_fit_that_does_not_converge_writes_no_parameters(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = _write_csv(tmp_path / "data.csv", _synthetic_rows(), ["length_m", "force_N", "pattern"])
    assert main(["fit", str(data), "--out", str(tmp_path / "p.toml"), "--max-nfev", "1"]) == 2
    assert "did not converge" in capsys.readouterr().err
    assert not (tmp_path / "p.toml").exists()


def test_design_bad_and_infeasible_specs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(SPEC.replace("starts = 3", "starts = 3\nfoo = 1"))
    assert main(["design", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'design.foo'" in err and str(bad) in err
    inf = tmp_path / "inf.toml"
    inf.write_text(SPEC.replace("operating_max = 0.090", "operating_max = 0.0935\nblocked_force_min = 3.0")
                   .replace('stiffness = "per_unit"', 'stiffness = "shared"'))
    assert main(["design", str(inf), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "infeasible spec" in err and "blocked_force_min = 3.0" in err
    assert not (tmp_path / "o2" / "design.toml").exists()


def test_design_stiffness_range_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "range.toml"
    spec.write_text("""
[design]
stiffness = "shared"
n_units = [4]
n_motor_units = [4, 6]

[stiffness_range]
length = 0.090
force_window = [0.3, 1.5]
pullout_margin = 0.0005
""")
    assert main(["design", str(spec), "--out", str(tmp_path / "o"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["optimum"] == "global" and summary["stiffness_ratio"] > 1
    cfg = load_config(tmp_path / "o" / "design.toml")
    assert cfg.chain().identical and cfg.units[0].stiffness == pytest.approx(summary["stiffness"], rel=1e-15)
    assert (tmp_path / "o" / "stiffness_range.png").is_file() and (tmp_path / "o" / "report.md").is_file()


SHORT_SPEC = """
[design]
stiffness = "shared"
n_units = [2]
n_chains = [1]
n_motor_units = [6]
stiffness_bounds = [40.0, 200.0]

[stiffness_range]
length = 0.045
force_window = [0.3, 1.5]
pullout_margin = 0.0005
"""


def test_a_design_shorter_than_the_default_window_gets_scaled_tables(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Two units of 23 mm rest length cannot reach the default window (76-100 mm): the default
    [plant]/[mpc] lengths are scaled by the rest-length ratio 46/92 = 0.5 (the return stiffness
    by 2, so the load force at the reference is the default's 1 N), the header says so, and
    the file loads and drives `mpc step`."""
    spec = tmp_path / "short.toml"
    spec.write_text(SHORT_SPEC)
    out = tmp_path / "out"
    assert main(["design", str(spec), "--out", str(out), "--no-plots"]) == 0
    capsys.readouterr()
    text = (out / "design.toml").read_text()
    assert "scaled by 0.5" in text
    cfg = load_config(out / "design.toml")
    assert cfg.n_units == 2
    assert cfg.mpc.x_min == pytest.approx(0.038) and cfg.mpc.x_max == pytest.approx(0.050)
    assert cfg.mpc.reference == pytest.approx(0.045)
    assert cfg.plant.return_length == pytest.approx(0.050)
    assert cfg.plant.return_stiffness == pytest.approx(200.0)
    # the load force at the scaled reference equals the default's at 90 mm: 100 N/m x 10 mm
    assert cfg.plant.return_stiffness * (cfg.plant.return_length - cfg.mpc.reference) == \
        pytest.approx(100.0 * (0.100 - 0.090))
    assert main(["mpc", "step", "--config", str(out / "design.toml"), "--x0", "0.046",
                 "--json", "-q"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "optimal"


def test_a_design_that_does_not_fit_the_users_config_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """With the user's --config the tables are the user's: a window the designed actuator cannot
    reach is an error naming --config and the value, and no design.toml is left behind."""
    spec = tmp_path / "short.toml"
    spec.write_text(SHORT_SPEC)
    cfg = tmp_path / "mine.toml"
    cfg.write_text("[mpc]\nx_min = 0.080\nx_max = 0.098\nreference = 0.090\n")
    out = tmp_path / "out"
    assert main(["design", str(spec), "--out", str(out), "--config", str(cfg), "--no-plots"]) != 0
    err = capsys.readouterr().err
    assert "--config" in err and str(cfg) in err and "mpc.x_max" in err
    assert not (out / "design.toml").exists()


def test_fit_with_lengths_in_mm_names_the_row_hints_mm_and_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Trial finding 1: length_m given in mm (x1000) is refused at the first row, with the
    range's mm hint (79.0 mm = 0.079 m), and no params.toml / report / figure is left."""
    rows = [{**r, "length_m": repr(float(r["length_m"]) * 1000)} for r in _synthetic_rows()]
    data = _write_csv(tmp_path / "mm.csv", rows, ["length_m", "force_N", "pattern"])
    out = tmp_path / "fit" / "params.toml"
    assert main(["fit", str(data), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    first = float(rows[0]["length_m"])
    assert f"{data}: row 2, column length_m = {first:g} m is not a possible length" in err
    assert f"did you give millimetres? {first:g} mm = {first / 1000:g} m" in err
    assert not out.exists() and not (tmp_path / "fit" / "params_report.md").exists()


def test_fit_that_fails_while_writing_leaves_no_parameters_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """The parameters file is written last: a failure while writing the report or the figure
    leaves neither the parameters nor the files written before it."""
    import dma_opt.cli.design as cli_design

    def broken(*a, **k):
        raise ParameterError("figure failed")

    monkeypatch.setattr(cli_design, "_fit_figure", broken)
    data = _write_csv(tmp_path / "data.csv", _synthetic_rows(), ["length_m", "force_N", "pattern"])
    assert main(["fit", str(data), "--out", str(tmp_path / "p.toml")]) == 2
    assert "figure failed" in capsys.readouterr().err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["data.csv"]


@pytest.mark.parametrize("old, new, needle", [
    ("targets = [0.0865, 0.0935, 0.0975]", "targets = [86.5, 93.5, 97.5]",
     ("'critical[0].targets[0]' = 86.5 m is not a possible length of the chains this spec can design "
     "(0 to 0.184 m: 2 x the longest rest length, 4 units x 0.023 m); did you give millimetres? "
     "86.5 mm = 0.0865 m")),
    ("operating_max = 0.090", "operating_max = 90",
     ("'constraints.operating_max' = 90 m is not a possible length of the chains this spec can "
     "design (0 to 0.184 m")),
    ("stiffness = \"per_unit\"", "stiffness = \"per_unit\"\nrest_active = 19",
     ("'design.rest_active' = 19 m is not a possible lobe rest length (at most 1 m); did you give "
     "millimetres? 19 mm = 0.019 m")),
])
def test_design_spec_lengths_in_mm_are_refused_before_any_optimisation(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        old: str, new: str, needle: str) -> None:
    """Trial finding 3: a spec length given in mm names the key and the file with the mm hint
    (4 units of l_a + stroke = 19 + 4 mm: chain lengths 0 to 2 x 92 mm), and the optimizer is
    never called."""
    import dma_opt.design as design_pkg

    def never(*a, **k):
        raise AssertionError("optimize_design was called")

    monkeypatch.setattr(design_pkg, "optimize_design", never)
    spec = tmp_path / "mm.toml"
    assert old in SPEC
    spec.write_text(SPEC.replace(old, new))
    assert main(["design", str(spec), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"{spec}: {needle}" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_design_out_is_a_whole_output_folder_with_a_manifest(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """Trial finding 5: ``design --out`` refuses a folder holding the user's own files (before
    any optimisation: the optimizer is not called), writes a manifest.json that verifies, and a
    re-run into its own earlier output replaces it whole; a failure while writing leaves the
    earlier output untouched."""
    import dma_opt.cli.design as cli_design
    import dma_opt.design.stiffness as stiffness_mod
    from dma_opt.io import MANIFEST, verify_output_folder

    spec = tmp_path / "short.toml"
    spec.write_text(SHORT_SPEC)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    real = stiffness_mod.stiffness_range_design

    def never(*a, **k):
        raise AssertionError("the design was optimised")

    monkeypatch.setattr(stiffness_mod, "stiffness_range_design", never)
    assert main(["design", str(spec), "--out", str(mine)]) == 2
    err = capsys.readouterr().err
    assert f"--out '{mine}' already holds 1 file(s) that are not a dma_opt output" in err
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    monkeypatch.setattr(stiffness_mod, "stiffness_range_design", real)

    out = tmp_path / "out"
    assert main(["design", str(spec), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["design_toml"] == str(out / "design.toml")
    assert summary["figures"] == [str(out / "stiffness_range.png")]
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [MANIFEST, "design.toml", "report.md", "stiffness_range.png", "summary.json"])
    assert verify_output_folder(out) == []
    listed = {f["path"] for f in json.loads((out / MANIFEST).read_text())["files"]}
    assert listed == {"design.toml", "report.md", "stiffness_range.png", "summary.json"}
    before = (out / "design.toml").read_text()

    def broken(*a, **k):
        raise ParameterError("report failed")

    monkeypatch.setattr(cli_design, "_range_figure", broken)  # fails after design.toml is written
    assert main(["design", str(spec), "--out", str(out)]) == 2
    assert "report failed" in capsys.readouterr().err
    assert (out / "design.toml").read_text() == before and verify_output_folder(out) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine", "out", "short.toml"]


SPEC_3U = """
[design]
n_units = [3]
stiffness = "shared"
stiffness_bounds = [60.0, 200.0]
starts = 2

[[critical]]
pattern = [4, 1, 3]
targets = [0.062, 0.066, 0.070]

[constraints]
operating_max = 0.068
pullout_margin = 0.0005
"""


def test_a_three_unit_design_gets_a_window_it_can_reach_and_mpc_step_is_feasible(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Trial finding 8: three units (rest length 3 x 23 = 69 mm) load with the default window
    (76-100 mm, within 2 x 69 mm) but every pattern pulls out by 83 mm, so the reference 90 mm
    cannot be held; the tables are scaled by 69/92 = 0.75 (window 57-75 mm, reference 67.5 mm),
    the header says so, and ``mpc step`` from the reference is optimal."""
    spec = tmp_path / "spec3u.toml"
    spec.write_text(SPEC_3U)
    out = tmp_path / "out"
    assert main(["design", str(spec), "--out", str(out), "--no-plots"]) == 0
    capsys.readouterr()
    text = (out / "design.toml").read_text()
    assert "scaled by 0.75" in text
    cfg = load_config(out / "design.toml")
    assert cfg.n_units == 3
    assert (cfg.mpc.x_min, cfg.mpc.x_max, cfg.mpc.reference) == pytest.approx((0.057, 0.075, 0.0675))
    from dma_opt.cli.design import window_unreachable

    assert window_unreachable(cfg) is None
    assert main(["mpc", "step", "--config", str(out / "design.toml"), "--x0", "0.0675",
                 "--json", "-q"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "optimal"


def test_window_reach_agrees_with_the_static_equilibria_of_every_pattern(tmp_path: Path) -> None:
    """The vectorised reach test against an independent second method: the exact static
    equilibrium of each pattern (dma_opt.sim.statics) and its ultimate length, for the 3-unit
    actuator under the default (unreachable) and the scaled (reachable) tables."""
    import dataclasses

    from dma_opt.cli.design import window_unreachable
    from dma_opt.config import default_config
    from dma_opt.model.pattern_sets import chain_patterns
    from dma_opt.sim.statics import static_equilibrium

    unit = dataclasses.replace(default_config().unit, stiffness=83.79)
    base = default_config()
    for s in (1.0, 0.75):
        cfg = dataclasses.replace(base, unit=unit, n_units=3, units=(unit,) * 3)
        if s != 1.0:
            cfg = dataclasses.replace(
                cfg, plant=dataclasses.replace(base.plant, return_length=0.1 * s,
                                               return_stiffness=100.0 / s,
                                               fixture_distance=base.plant.fixture_distance * s),
                mpc=dataclasses.replace(base.mpc, x_min=0.076 * s, x_max=0.1 * s, reference=0.09 * s))
        chains, load, m = cfg.chains(), cfg.load(), cfg.mpc
        rests = []
        for p in chain_patterns(chains[0], m.max_level):
            x = static_equilibrium(chains, load, p, allow_pullout=True)
            if m.x_min <= x <= m.x_max and x <= chains[0].ultimate_length(p):
                rests.append(x)
        reachable = bool(rests) and min(rests) <= m.reference <= max(rests)
        assert reachable == (s != 1.0)  # the default window: every holding pattern rests below 90 mm
        assert (window_unreachable(cfg) is None) == reachable
    assert "rests below it (the longest pull-out length is 0.08" in window_unreachable(
        dataclasses.replace(base, unit=unit, n_units=3, units=(unit,) * 3))


@pytest.mark.parametrize("n_motor_units, needle", [
    ("[6]", ("'critical[0].targets' lists 1 lengths but pattern [4, 1, 3] has 3 partially active "
             "units (one critical length each)")),
    ("[4, 6]", ("'critical[0].targets' lists 1 lengths but pattern [4, 1, 3] has 2 or 3 partially "
                "active units (with design.n_motor_units = [4, 6]) (one critical length each)")),
])
def test_a_wrong_number_of_critical_targets_says_how_many_are_needed(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], n_motor_units: str, needle: str) -> None:
    """Trial finding 20a: the count of partially active units is a number (4, 1, 3 of 6 motor
    units: all three partial; of 4: the 4 is full, two partial), not a list."""
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC_3U.replace("targets = [0.062, 0.066, 0.070]", "targets = [0.062]")
                    .replace("n_units = [3]", f"n_units = [3]\nn_motor_units = {n_motor_units}"))
    assert main(["design", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert f"{spec}: {needle}" in capsys.readouterr().err


_INTERRUPTED_SOLVE = """
import os, signal, sys, threading
import casadi as ca
from dma_opt.cli.design import quiet_casadi_interrupt
n = 2000
x = ca.MX.sym("x", n)
f = ca.sumsqr(ca.sin(x * ca.DM(range(n))) - 0.3) + ca.sum1(ca.cos(x) ** 4)
s = ca.nlpsol("s", "ipopt", {"x": x, "f": f}, {"ipopt.print_level": 0, "print_time": False,
              "ipopt.sb": "yes", "ipopt.max_iter": 10**6, "ipopt.tol": 1e-30,
              "ipopt.hessian_approximation": "limited-memory"})
threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
sys.stderr.write("before\\n")
if sys.argv[1] == "filtered":
    with quiet_casadi_interrupt():
        s(x0=1)
        sys.stderr.write("CasADi - other line\\nprogress\\r")
else:
    s(x0=1)
sys.stderr.write("after\\n")
"""


def test_an_interrupted_ipopt_solve_prints_no_casadi_line(tmp_path: Path) -> None:
    """Trial finding 18: CasADi writes its own ``WARNING("KeyboardInterruptException")`` line to
    stderr when a solve is interrupted; within quiet_casadi_interrupt (around design's solves)
    that one line is dropped and everything else passes.  The unfiltered run is the control: it
    shows the line, so the interrupt did reach the solve."""
    script = tmp_path / "solve.py"
    script.write_text(_INTERRUPTED_SOLVE)
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    runs = {}
    for mode in ("plain", "filtered"):
        proc = subprocess.run([sys.executable, str(script), mode], capture_output=True,
                              env=env, timeout=120, check=False)
        runs[mode] = proc.stderr.decode()  # bytes: keep the \r as written
    assert 'WARNING("KeyboardInterruptException")' in runs["plain"]
    assert runs["filtered"] == "before\nCasADi - other line\nprogress\rafter\n"


def test_casadi_interrupt_filter_passes_everything_else_at_once() -> None:
    import io

    from dma_opt.cli.design import CasadiInterruptFilter

    out = io.StringIO()
    filt = CasadiInterruptFilter(out)
    filt.write("50%\r")
    assert out.getvalue() == "50%\r"  # progress without a newline is not held back
    for piece in ("CasADi - ", "2026", "-12-15 ", ' WARNING("', "KeyboardInterruptException",
                  '") [', ".../ipopt_nlp.cpp:95", "]\n"):
        filt.write(piece)
    assert out.getvalue() == "50%\r"
    filt.write("CasADi - a warning\nrest")
    filt.flush()
    assert out.getvalue() == "50%\rCasADi - a warning\nrest"


def test_the_spec_format_in_docs_design_md_parses_and_lists_every_key() -> None:
    """Trial finding 19a: docs/design.md shows the spec format.  Its two example specs are valid
    specs, and its key table names exactly the keys the parser knows (so the page cannot drift
    from dma_opt.design.spec)."""
    import re
    import tomllib

    from dma_opt.design import spec as spec_mod

    text = (SRC.parent / "docs" / "design.md").read_text()
    section = text[text.index("## 5. The spec file"):]
    blocks = re.findall(r"```toml\n(.*?)```", section, flags=re.DOTALL)
    assert len(blocks) == 2
    full = spec_mod.spec_from_dict(tomllib.loads(blocks[0]), "docs/design.md")
    assert full.critical[0].targets == (0.0865, 0.0935, 0.0975) and len(full.curves) == 1
    assert full.constraints.motor_unit_budget == 24
    rng = spec_mod.spec_from_dict(tomllib.loads(blocks[1]), "docs/design.md")
    assert rng.stiffness_range.force_window == (0.3, 1.5)
    rows = dict(re.findall(r"^\| `\[+([a-z_]+)\]+` \| (.*) \|$", section, flags=re.MULTILINE))
    documented = {t: set(re.findall(r"`([a-z_]+)`", keys)) for t, keys in rows.items()}
    assert documented == {"design": spec_mod._DESIGN_KEYS, "critical": spec_mod._CRITICAL_KEYS,
                          "curve": spec_mod._CURVE_KEYS, "constraints": spec_mod._CONSTRAINT_KEYS,
                          "stiffness_range": spec_mod._RANGE_KEYS, "robust": spec_mod._ROBUST_KEYS}
