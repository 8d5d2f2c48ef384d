"""One command-line grammar: the same names for the same things in every subcommand.

Walks the real parser, so a subcommand added later is held to the same rules: a description,
help with defaults, ``--quiet``; ``--json`` on every command that prints a result; the state is
``--x0``/``--v0`` and the run length ``--t-final`` wherever they appear; patterns of two chains
are ``A+B`` everywhere; ``--version`` works; lengths typed in mm get a hint.
"""

from __future__ import annotations

import argparse
import json
import os

import pytest

import dma_opt
from dma_opt.cli import _DeprecatedAlias, build_parser, main

# commands that print a result (not only "wrote FILE") must offer --json
PRINTS_RESULT = {"config check", "force", "patterns", "baseline run", "baseline design",
                 "baseline table", "simulate", "mpc step", "mpc run", "demo", "study run",
                 "study report", "schedule export", "schedule validate", "schedule convert",
                 "schedule show", "execute", "run", "design", "fit", "serve"}
# commands with no result to print: a figure file, a TOML text, a serving port
NO_RESULT = {"config show", "plot force-length", "emulator"}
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
    # a new subcommand must be put in one of the two sets (and get --json if it prints a result)
    assert set(LEAVES) == PRINTS_RESULT | NO_RESULT, sorted(set(LEAVES) ^ (PRINTS_RESULT | NO_RESULT))


@pytest.mark.parametrize("name", sorted(LEAVES))
def test_no_help_shows_an_empty_default(name: str) -> None:
    """`emulator --fail-motor-unit` said "repeatable (default: [])": Python's spelling of none."""
    text = LEAVES[name].format_help()
    assert "(default: [])" not in text and "(default: ())" not in text


# capitals in help texts that are no placeholder of the usage: names of things, and the parts
# of a value's own syntax (--switch velocity:EXT/RET, --backend serial:PORT)
NOT_PLACEHOLDERS = {"TOML", "JSON", "CSV", "SEA", "MIP", "MPC", "NLP", "CPU", "SIGTERM",
                    "SCHED_FIFO", "CAP_SYS_NICE", "DMA_OPT_SERVER",
                    "EXT", "RET", "LEFT", "RIGHT", "PORT", "WIRING"}


@pytest.mark.parametrize("name", sorted(LEAVES))
def test_a_placeholder_in_the_help_is_one_of_the_usage(name: str) -> None:
    """`study run` said "runs not yet in DIR" above a usage of `--out OUT`: a reader cannot
    tell what DIR is.  Every capitalised placeholder of a help text names an argument."""
    import re

    p = LEAVES[name]
    text = " ".join([p.description or "", *(a.help or "" for a in p._actions)])
    words = set(re.findall(r"\b[A-Z][A-Z_]{2,}\b", text)) - NOT_PLACEHOLDERS
    assert not {w for w in words if w not in p.format_usage()}, p.format_usage()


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
    # errors name the whole command, "dma-opt study report: error", not "dma-opt study: error"
    assert p.get_default("_command") == name
    if "--t-final" in opts:  # one run length for every closed-loop command, said in its help
        t_final = next(a for a in p._actions if "--t-final" in a.option_strings)
        if not t_final.required:
            assert t_final.default == "3.0", f"{name} --t-final defaults to {t_final.default}"
            assert "paper's Fig. 10, 12 and 15" in t_final.help
    assert not any("--deadline" in a.option_strings and not isinstance(a, _DeprecatedAlias)
                   for a in p._actions), f"{name}: --deadline is ambiguous (a deprecated alias only)"
    help_text = p.format_help()
    for a in p._actions:  # a default worth stating is stated
        if (a.option_strings and a.default not in (None, False, argparse.SUPPRESS)
                and a.default != []  # a repeatable option given none: nothing to state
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


_RANGE = "is beyond any length of this actuator (0 to 0.184 m: 2 x the longest rest length 0.092 m)"


@pytest.mark.parametrize(("argv", "hint"), [
    (["force", "--pattern", "4,0,1,3", "--length", "95"],
     f"--length = 95 m {_RANGE}; did you give millimetres? 95 mm = 0.095 m"),
    (["mpc", "step", "--x0", "95"], f"--x0 = 95 m {_RANGE}; did you give millimetres? 95 mm = 0.095 m"),
    (["mpc", "step", "--x0", "0.095", "--reference", "90"],
     f"--reference = 90 m {_RANGE}; did you give millimetres? 90 mm = 0.09 m"),
    (["baseline", "run", "--x0", "95"], "did you give millimetres? 95 mm = 0.095 m"),
    # read in mm, 8.35 is shorter than the fully contracted chain (53 mm); in cm it is possible
    (["force", "--pattern", "4,0,1,3", "--length", "8.35"],
     f"--length = 8.35 m {_RANGE}; did you give centimetres? 8.35 cm = 0.0835 m"),
    # no prefix makes 5 a possible length: the range, no guess
    (["baseline", "run", "--reference", "5"], f"--reference = 5 m {_RANGE}\n"),
])
def test_a_length_in_mm_gets_a_unit_hint(argv: list[str], hint: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert hint in err and len(err.splitlines()) == 1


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


# --- errors name the flag, what it must be and what it is ----------------------------------------
NOWHERE = "/nonexistent/dma-opt-test"
BAD_VALUES = [
    (["fit", "data.csv", "--out", "fitdir"],
     ("--out must be a file name ending in .toml (the fitted parameters, a configuration file) "
      "but is 'fitdir'")),
    (["patterns", "--csv", "--json"], "argument --json: not allowed with argument --csv"),
    (["force", "--pattern", "4,0,1,3,2", "--length", "0.09"],
     "--pattern 4,0,1,3,2: pattern has 5 entries but the chain has 4 units"),
    (["patterns", "--level", "-1"], "--level must be an activation level from 0 to 24 (the motor units this chain can activate) but is -1"),
    (["plot", "force-length", "--pattern", "7,0,1,3", "--out", "x.png"],
     "--pattern 7,0,1,3: pattern[0] = 7 but unit 0 has only 6"),
    (["simulate", "--pattern", "4,0,1,3,2", "--x0", "0.085", "--t-final", "1", "--out", "o"],
     "--pattern 4,0,1,3,2: pattern has 5 entries but the chain has 4 units"),
    (["simulate", "--x0", "0.085", "--t-final", "1", "--out", "o",
      "--switch", "velocity:1,1,1,1,1/2,2,2,2"],
     "--switch velocity:1,1,1,1,1/2,2,2,2: pattern has 5 entries"),
    (["simulate", "--x0", "0.085", "--t-final", "1", "--out", "o",
      "--switch", "time:-1:1,1,1,1/2,2,2,2"], ("--switch time:T:FIRST/SECOND needs a switching "
     "time T >= 0 s but T is -1")),
    (["baseline", "run", "--t-final", "0"], "--t-final must be > 0 (seconds) but is 0"),
    (["baseline", "table", "--points", "1", "--out", "t.npz"], "--points must be >= 2 but is 1"),
    (["mpc", "step", "--x0", "0.095", "--horizon", "0"], "--horizon must be >= 1 but is 0"),
    (["mpc", "step", "--x0", "0.095", "--min-dwell", "0"],
     "--min-dwell must be an integer >= 1 but is 0"),
    (["mpc", "step", "--x0", "0.095", "--time-limit", "0"], "--time-limit must be > 0 (s) but is 0"),
    (["mpc", "step", "--x0", "0.095", "--reference", "0.07"],
     "--reference = 0.07 m must lie within the position bounds"),
    (["mpc", "step", "--x0", "0.095", "--previous", "7,0,0,0"],
     "--previous 7,0,0,0: pattern[0] = 7 but unit 0 has only 6"),
    (["mpc", "step", "--x0", "0.095", "--solver", "nope"], "--solver must be one of search,"),
    (["mpc", "run", "--horizon", "0", "--out", "o"], "--horizon must be >= 1 but is 0"),
    (["study", "run", NOWHERE, "--workers", "0", "--out", "o"], "--workers must be >= 1 but is 0"),
    (["study", "run", NOWHERE, "--max-runs", "-1", "--out", "o"],
     "--max-runs must be a number of runs >= 0 but is -1"),
    (["schedule", "export", "--out", "s.json", "--duty-limit", "2"],
     "--duty-limit must be in (0, 1] but is 2.0"),
    (["schedule", "export", "--out", "s.json", "--duty-window", "0"],
     "--duty-window must be an integer >= 1 but is 0"),
    (["schedule", "export", "--out", "s.json", "--force-tolerance", "-1"],
     "--force-tolerance must be a finite force >= 0 in N but is -1"),
    (["schedule", "export", "--out", "s.json", "--force-tolerance", "inf"],
     "--force-tolerance must be a finite force >= 0 in N but is inf"),
    (["schedule", "export", "--out", "s.json", "--controller", "baseline", "--v0", "100"],
     "--v0 = 100 m/s is beyond any speed this actuator and load can reach"),
    (["run", "--backend", "emulator", "--controller", "baseline", "--v0", "100"],
     "--v0 = 100 m/s is beyond any speed this actuator and load can reach"),
    (["emulator", "--v0", "100", "--duration", "0"],
     "--v0 = 100 m/s is beyond any speed this actuator and load can reach"),
    (["schedule", "export", "--out", "s.json", "--x0", "95"], "--x0 = 95 m is beyond any length"),
    (["schedule", "show", NOWHERE, "--rows", "-1"], "--rows must be a number of steps >= 0"),
    (["execute", "--backend", "dry-run", "--ack-deadline", "-1", NOWHERE],
     "--ack-deadline must be a finite time > 0 (s) but is -1"),
    (["execute", "--backend", "dry-run", "--ack-timeout", "0", NOWHERE],
     "--ack-timeout must be a finite time > 0 (s) but is 0"),
    (["execute", "--backend", "dry-run", "--retries", "-1", NOWHERE],
     "--retries must be an integer >= 0 but is -1"),
    (["run", "--backend", "dry-run", "--compute-deadline", "0"],
     "--compute-deadline must be a finite time > 0 (s) but is 0"),
    (["run", "--backend", "dry-run", "--compute-deadline", "inf"],
     "--compute-deadline must be a finite time > 0 (s) but is inf"),
    (["execute", "--backend", "dry-run", "--ack-timeout", "inf", NOWHERE],
     "--ack-timeout must be a finite time > 0 (s) but is inf"),
    (["emulator", "--watchdog", "inf", "--duration", "0"],
     "--watchdog must be a finite time > 0 (s) but is inf"),
    (["run", "--backend", "dry-run", "--late-tolerance", "0.5"],
     "--late-tolerance must be in [0, 0.01) s (below the control period) but is 0.5"),
    (["run", "--backend", "dry-run", "--t-final", "0"], "--t-final must be > 0 (seconds) but is 0"),
    (["emulator", "--watchdog", "-1", "--duration", "0"], "--watchdog must be a finite time > 0 (s) but is -1"),
    (["emulator", "--drop-every", "-1", "--duration", "0"],
     "--drop-every must be an integer >= 0 but is -1"),
    (["emulator", "--duration", "-1"], "--duration must be a finite time >= 0 (s) but is -1"),
    (["emulator", "--mute-after", "-1", "--duration", "0"],
     "--mute-after must be a number of frames >= 0 but is -1"),
    (["emulator", "--realtime-priority", "0", "--duration", "0"],
     "--realtime-priority must be an integer in [1, 99] but is 0"),
    (["execute", "--backend", "dry-run", "--realtime-priority", "200", NOWHERE],
     "--realtime-priority must be an integer in [1, 99] but is 200"),
    (["schedule", "export", "--out", "s.json", "--source", "plan", "--solver", "nope"],
     "--solver must be one of search,"),
    (["run", "--backend", "dry-run", "--solver", "nope"], "--solver must be one of search,"),
    (["serve", "--idle-timeout", "-1", "--socket", NOWHERE],
     "--idle-timeout must be > 0 seconds (or inf) but is -1"),
    (["design", NOWHERE, "--out", "o", "--certify-time", "0"],
     "--certify-time must be > 0 (s) but is 0"),
    (["design", NOWHERE, "--out", "o", "--starts", "0"], "--starts must be >= 1 but is 0"),
    (["fit", NOWHERE, "--out", "p.toml", "--f-scale", "0"],
     "--f-scale must be a force > 0 in N but is 0"),
    (["fit", NOWHERE, "--out", "p.toml", "--max-nfev", "0"],
     "--max-nfev must be an integer >= 1 but is 0"),
    (["fit", NOWHERE, "--out", "p.toml", "--loss", "nope"], "argument --loss: invalid choice"),
]


def test_bad_values_cover_every_command_with_options() -> None:
    covered = {" ".join(a[:2]) if " ".join(a[:2]) in LEAVES else a[0] for a, _ in BAD_VALUES}
    missing = set(LEAVES) - covered - {"config show", "config check", "baseline design", "demo",
                                       "study report", "schedule validate", "schedule convert"}
    assert not missing, f"no bad-value case for {sorted(missing)}"


@pytest.mark.parametrize(("argv", "message"), BAD_VALUES, ids=[" ".join(a[:3]) for a, _ in BAD_VALUES])
def test_a_bad_value_names_its_flag(argv: list[str], message: str, tmp_path, monkeypatch,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)  # nothing is written, and if it were, not in the repository
    assert main(argv) == 2
    out, err = capsys.readouterr()
    command = next(n for n in sorted(LEAVES, key=len, reverse=True)
                   if argv[:len(n.split())] == n.split())
    assert err.startswith(f"dma-opt {command}: error: "), err
    assert message in err and len(err.splitlines()) == 1 and out == ""
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [["study", "report", NOWHERE], ["study", "run", NOWHERE, "--check"],
                                  ["schedule", "show", NOWHERE],
                                  ["schedule", "convert", NOWHERE, "x.json"],
                                  ["schedule", "validate", NOWHERE], ["config", "check", "--config",
                                                                      NOWHERE]])
def test_runtime_errors_name_the_whole_command(argv: list[str],
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"dma-opt {argv[0]} {argv[1]}: error: ") and NOWHERE in err, err


def test_deadline_is_two_names_and_the_old_spelling_warns(
        tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    assert {"--ack-deadline", "--deadline"} <= {o for a in LEAVES["execute"]._actions
                                                for o in a.option_strings}
    assert {"--compute-deadline", "--deadline"} <= {o for a in LEAVES["run"]._actions
                                                    for o in a.option_strings}
    p = build_parser()
    ns = p.parse_args(["execute", "--backend", "dry-run", "--deadline", "0.5", "s.json"])
    assert ns.ack_deadline == 0.5
    ns = p.parse_args(["run", "--backend", "dry-run", "--deadline", "0.004"])
    assert ns.compute_deadline == 0.004
    # a refused value: still one line, which carries the deprecation
    assert main(["run", "--backend", "dry-run", "--deadline", "-1"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1
    assert "--compute-deadline must be a finite time > 0" in err and "--deadline is deprecated" in err
    # a result: the warning after it on stderr, and in the JSON
    pytest.importorskip("serial")
    sched = tmp_path / "s.json"
    assert main(["schedule", "export", "--source", "table", "--table", str(_table(tmp_path)),
                 "--out", str(sched), "-q"]) == 0
    capsys.readouterr()
    assert main(["execute", "--backend", "dry-run", "--deadline", "0.5", str(sched),
                 "--json"]) == 0
    out, err = capsys.readouterr()
    obj = json.loads(out)
    assert obj["warnings"] == [("--deadline is deprecated (it meant different things in "
                               "different commands); use --ack-deadline")]
    assert err == "dma-opt execute: warning: " + obj["warnings"][0] + "\n"


def test_errors_found_once_the_device_is_open_name_the_flag(
        tmp_path, monkeypatch, capsys: pytest.CaptureFixture[str]) -> None:
    """The watchdog, hardware timing and the scheduler's permission are known only once the
    device is open, in the library, which names its own arguments (``deadline = 0.06 s``); the
    user typed ``--compute-deadline``, ``--buffered``, ``--realtime-priority``."""
    pytest.importorskip("serial")
    pytest.importorskip("cobs")
    monkeypatch.chdir(tmp_path)
    # the emulator's watchdog is 0.1 s: a controller allowed 0.06 s would trip it
    assert main(["run", "--backend", "emulator", "--controller", "baseline", "--t-final",
                 "0.05", "--command-latency", "none", "--compute-deadline", "0.06"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dma-opt run: error: --compute-deadline = 0.06 s but it must be "
                          "below half the device's watchdog (0.1 s)"), err
    sched = tmp_path / "s.json"
    assert main(["schedule", "export", "--source", "table", "--table", str(_table(tmp_path)),
                 "--out", str(sched), "-q"]) == 0
    capsys.readouterr()
    assert main(["execute", "--backend", "emulator", "--buffered", str(sched)]) == 2
    err = capsys.readouterr().err
    assert err == ("dma-opt execute: error: --buffered needs a backend with hardware timing "
                   "(nidaq), not emulator\n")

    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    monkeypatch.setattr(os, "sched_get_priority_min", lambda p: 1, raising=False)
    monkeypatch.setattr(os, "sched_get_priority_max", lambda p: 99, raising=False)
    assert main(["execute", "--backend", "dry-run", "--realtime-priority", "50", str(sched)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dma-opt execute: error: --realtime-priority 50: the system does not "
                          "permit SCHED_FIFO"), err


def _table(d) -> object:
    t = d / "table.csv"
    # held long enough for the 30 ms switch-on and 15 ms switch-off: a valid schedule
    t.write_text("A\n" + "0 0 0 0\n" + "4 0 1 3\n" * 5 + "0 0 0 0\n" * 3)
    return t


def test_units_in_keys(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["baseline", "run", "--t-final", "0.2", "--out", str(tmp_path / "b"), "-q",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"reference_m", "x0_m", "disturbance_N"} <= set(out)
    m = out["metrics"]
    for key in ("radius_m", "offset_m", "settling_time_s", "coil_on_time_s", "switch_work_J",
                "toggles", "toggles_per_second", "pullouts"):
        assert key in m, key
    assert out["design"]["nominal_stiffness_N_m"] > 0
    on_disk = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert on_disk["metrics"] == m
    assert m["duration_s"] == pytest.approx(0.2, abs=0.011)


def test_new_json_outputs(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["baseline", "table", "--points", "20", "--out", str(tmp_path / "t.npz"),
                 "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["patterns"] == 210 and obj["lengths"] == 20
    assert obj["interpolation_error_bound_N"] >= 0
    pytest.importorskip("serial")
    sched = tmp_path / "s.json"
    assert main(["schedule", "export", "--source", "table", "--table", str(_table(tmp_path)),
                 "--out", str(sched), "-q"]) == 0
    capsys.readouterr()
    assert main(["schedule", "convert", str(sched), str(tmp_path / "s.csv"), "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["steps"] == 9 and obj["file"] == str(tmp_path / "s.csv")
    assert obj["checksum"].startswith("sha256:")


def test_a_pair_pattern_where_one_chain_is_meant_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["force", "--pattern", "3,3,3,3+1,1,1,1", "--length", "0.09"]) == 2
    err = capsys.readouterr().err
    assert err == ("dma-opt force: error: --pattern must be the counts of one chain, such as "
                   "4,0,1,3, but is '3,3,3,3+1,1,1,1' ('A+B' joins the patterns of an "
                   "antagonistic pair's two chains; this takes one chain's)\n")
