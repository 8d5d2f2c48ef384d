"""One command-line grammar: the same names for the same things in every subcommand.

Walks the real parser, so a subcommand added later is held to the same rules: a description,
help with defaults, ``--quiet``; ``--json`` on every command that prints a result; the state is
``--x0``/``--v0`` and the run length ``--t-final`` wherever they appear; patterns of two chains
are ``A+B`` everywhere; ``--version`` works; lengths typed in mm get a hint.
"""

from __future__ import annotations

import argparse
import json

import pytest

import dma_opt
from dma_opt.cli import build_parser, main

# commands that print a result (not only "wrote FILE") must offer --json
PRINTS_RESULT = {"config check", "force", "patterns", "baseline run", "baseline design",
                 "simulate", "mpc step", "mpc run", "demo"}
# names that must not appear: the old or alternative spellings of the shared options
FORBIDDEN = {"--position", "--velocity", "--steps", "--x-0", "--tfinal", "--t_final"}


def _leaves(parser: argparse.ArgumentParser, prefix: str = ""):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix.strip(), parser
        return
    for sp in subs:
        for name, child in sp.choices.items():
            yield from _leaves(child, f"{prefix} {name}")


LEAVES = dict(_leaves(build_parser()))


def test_every_leaf_is_known() -> None:
    assert PRINTS_RESULT <= set(LEAVES), sorted(set(LEAVES))
    assert "config check" in LEAVES  # the help offers it, so it exists


@pytest.mark.parametrize("name", sorted(LEAVES))
def test_subcommand_follows_the_grammar(name: str) -> None:
    p = LEAVES[name]
    opts = {o for a in p._actions for o in a.option_strings}
    assert p.description, f"{name} has no description"
    assert "--quiet" in opts and "-q" in opts
    assert not (opts & FORBIDDEN), f"{name} uses {opts & FORBIDDEN}"
    if name in PRINTS_RESULT:
        assert "--json" in opts, f"{name} prints a result but has no --json"
    if any(o in opts for o in ("--x0", "--v0")):
        assert {"--x0", "--v0"} <= opts, f"{name} has one of --x0/--v0 but not both"
    if name.startswith("mpc "):
        assert {"--horizon", "--reference", "--min-dwell", "--time-limit", "--solver"} <= opts
    help_text = p.format_help()
    for a in p._actions:  # a default worth stating is stated
        if (a.option_strings and a.default not in (None, False, argparse.SUPPRESS)
                and not a.required and a.dest not in ("help", "version")):
            assert "default" in (a.help or "") or f"(default: {a.default})" in help_text, \
                f"{name} {a.option_strings} hides its default {a.default!r}"


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"dma-opt {dma_opt.__version__}"


def test_two_chain_patterns_use_plus_everywhere(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["mpc", "step", "--x0", "0.09", "--previous", "0,0,0,0;0,0,0,0"]) == 2
    err = capsys.readouterr().err
    assert "joins the patterns of two chains with '+'" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize(("argv", "mm"), [
    (["force", "--pattern", "4,0,1,3", "--length", "95"], "0.095 m (95 mm)"),
    (["mpc", "step", "--x0", "95"], "0.095 m (95 mm)"),
    (["mpc", "step", "--x0", "0.095", "--reference", "90"], "0.09 m (90 mm)"),
    (["baseline", "run", "--x0", "95"], "0.095 m (95 mm)"),
])
def test_a_length_in_mm_gets_a_unit_hint(argv: list[str], mm: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"did you mean {mm}?" in err and "metres" in err and len(err.splitlines()) == 1


def test_mpc_overrides_reach_the_solver(capsys: pytest.CaptureFixture[str]) -> None:
    # T = 2 without dwell from the reference instance: the known optimum 1.003793 (docs/mpc.md)
    assert main(["mpc", "step", "--x0", "0.095", "--horizon", "2", "--min-dwell", "1",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["patterns"]) == 2
    assert out["objective"] == pytest.approx(1.003793, abs=1e-6)
    # a reference override outside the bounds is refused by the settings, naming it
    assert main(["mpc", "step", "--x0", "0.095", "--reference", "0.2"]) == 2
    assert "reference" in capsys.readouterr().err


def test_text_mode_is_readable_and_json_mode_is_one_object(
        tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["simulate", "--pattern", "3,3,3,3", "--x0", "0.085", "--t-final", "0.05",
            "--no-plots", "--out", str(tmp_path)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert text.startswith("dma-opt simulate: pattern 3,3,3,3")
    assert "x_final_m" in text and "{" not in text
    assert main([*args, "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["final_pattern"] == "3,3,3,3"


def test_config_check(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "check", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["valid"] is True and out["units_per_chain"] == [4]
    bad = tmp_path / "bad.toml"
    bad.write_text("[mpc]\nhorizn = 3\n")
    assert main(["config", "check", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "horizn" in err and str(bad) in err


def test_start_beyond_pullout_is_said_on_stderr(tmp_path, capsys) -> None:
    assert main(["simulate", "--pattern", "4,0,1,3", "--x0", "0.095", "--t-final", "0.02",
                 "--no-plots", "--out", str(tmp_path), "--json"]) == 0
    out, err = capsys.readouterr()
    assert "beyond the ultimate length 0.0911905 m of pattern 4,0,1,3" in err
    assert json.loads(out)["events"]["pullout"] == 1


def test_cvxpy_backend_json_is_one_clean_object() -> None:
    """The cvxpy backends print HiGHS's banner from C on fd 1; stdout must stay one object."""
    import subprocess
    import sys

    pytest.importorskip("cvxpy")
    proc = subprocess.run(
        [sys.executable, "-m", "dma_opt", "mpc", "step", "--x0", "0.095", "--horizon", "2",
         "--min-dwell", "1", "--solver", "cvxpy-hull", "--json"],
        capture_output=True, text=True, check=False, timeout=300)
    assert proc.returncode == 0, proc.stderr
    obj = json.loads(proc.stdout)
    assert obj["status"] == "optimal" and abs(obj["objective"] - 1.003793) < 1e-6


def test_simulate_writes_the_uniform_grid_separately(tmp_path) -> None:
    import numpy as np
    import pandas as pd

    assert main(["simulate", "--pattern", "3,3,3,3", "--switch", "velocity:3,3,3,3/5,1,0,0",
                 "--x0", "0.085", "--t-final", "0.1", "--no-plots", "--out", str(tmp_path),
                 "--quiet"]) == 0
    full = pd.read_csv(tmp_path / "trajectory.csv")
    grid = pd.read_csv(tmp_path / "trajectory_grid.csv")
    assert len(full) > len(grid) and full["t_s"].duplicated().any()  # switch rows repeat t
    np.testing.assert_allclose(np.diff(grid["t_s"]), 1e-3, rtol=0, atol=1e-12)
