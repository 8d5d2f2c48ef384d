"""Fuzz the command line with hypothesis: argument lists and configuration files generated from
the real schema (the argparse tree of ``dma_opt.cli`` and the dataclass fields of the config).

The contract, for every input: exit 0 with a valid result (JSON parses where JSON is printed, the
output folder is complete against its manifest), or a non-zero exit with exactly one line on
stderr, no traceback and no internal error (exit 70); a refused command leaves no output behind.
Sizes are bounded by a tight ``[budget]`` in every generated configuration (what a user would set
for quick answers), so each example takes at most ``DEADLINE_S`` and the process stays below
``MAX_RSS_GIB`` of peak memory.  ``DMA_OPT_FUZZ_EXAMPLES`` raises the number of examples.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import resource
import tempfile
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import fields
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dma_opt.budget import Budget
from dma_opt.cli import build_parser, main
from dma_opt.config import PlantConfig
from dma_opt.control.mpc import MPCSettings
from dma_opt.io import verify_output_folder
from dma_opt.model import UnitParams

DEADLINE_S = 60.0
MAX_RSS_GIB = 6.0
N_EXAMPLES = int(os.environ.get("DMA_OPT_FUZZ_EXAMPLES", "25"))
TIGHT_BUDGET = ("[budget]\nmemory_gib = 4.0\nmax_patterns = 3000\nmax_joint_patterns = 50000\n"
                "max_search_size = 3000\nmax_mip_binaries = 1500\nmax_samples = 30000\n"
                "max_table_points = 200000\nsolve_time_limit = 2.0\nmip_time_limit = 2.0\n")
SKIP = {("demo",)}  # the whole study: minutes by design


def _leaf_parsers() -> dict[tuple[str, ...], argparse.ArgumentParser]:
    out: dict[tuple[str, ...], argparse.ArgumentParser] = {}

    def walk(p: argparse.ArgumentParser, path: tuple[str, ...]) -> None:
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            out[path] = p
            return
        for name, child in subs[0].choices.items():
            walk(child, (*path, name))

    walk(build_parser(), ())
    return {k: v for k, v in out.items() if k not in SKIP}


LEAVES = _leaf_parsers()

numbers = st.one_of(
    st.sampled_from(["0", "-0", "1", "-1", "0.09", "0.095", "0.076", "0.1", "95", "1e308",
                     "-1e308", "nan", "inf", "-inf", "1e-300", "true", "", "abc", "0x10",
                     "99999999999999999999", "5", "0.5", "1e6", "3", "10"]),
    st.floats(allow_nan=False, allow_infinity=False, width=32).map(repr),
    st.integers(-5, 2000).map(str),
)
patterns = st.one_of(
    st.sampled_from(["4,0,1,3", "0,0,0,0", "6,6,6,6", "7,0,0,0", "3,3,3,3+1,1,1,1", "", "a,b",
                     "4,0,1", "-1,0,0,0", "99999999999999999999,0,0,0", "1.5,0,0,0",
                     "3,3,3,3;0,0,0,0", "5,5,4,4"]),
    st.lists(st.integers(-1, 8), min_size=1, max_size=5).map(lambda v: ",".join(map(str, v))),
)
switches = st.one_of(
    st.sampled_from(["velocity:3,3,3,3/5,1,0,0", "position:0.09:4,0,1,3/0,0,0,0",
                     "time:0.1:4,0,1,3/2,2,2,2", "bogus", "velocity:1", "time:nan:1,1,1,1/0,0,0,0"]),
    patterns.map(lambda p: f"velocity:{p}/{p}"),
)
solvers = st.sampled_from(["search", "highs-hull", "highs-bigm", "highs-log", "", "nope"])


def _value(action: argparse.Action, tmp: Path, draw) -> str:
    opt = action.option_strings[0]
    if action.choices is not None:
        return draw(st.one_of(st.sampled_from(sorted(map(str, action.choices))), st.just("x")))
    if opt in ("--pattern", "--previous"):
        return draw(patterns)
    if opt == "--switch":
        return draw(switches)
    if opt == "--solver":
        return draw(solvers)
    if opt == "--out":
        kind = draw(st.sampled_from(["new", "new", "file.npz", "img.png", "empty", "existing_file"]))
        if kind == "empty":
            return ""
        if kind == "existing_file":
            (tmp / "taken").write_text("x")
            return str(tmp / "taken")
        return str(tmp / ("out" if kind == "new" else kind))
    if opt in ("--horizon", "--min-dwell"):
        return draw(st.one_of(st.integers(-1, 4).map(str), st.sampled_from(["10**6", "1e9", "x"])))
    if opt in ("--points",):
        return draw(st.one_of(st.integers(-2, 5000).map(str), st.sampled_from(["10**12", "1e9"])))
    if opt in ("--t-final",):
        return draw(st.one_of(st.sampled_from(["0", "0.05", "0.2", "1", "-1", "nan", "1e308", "1e6"]),
                              numbers))
    return draw(numbers)


@st.composite
def config_files(draw, tmp: Path) -> str:
    """A TOML file whose keys come from the real dataclasses (some values bad, sizes small)."""
    def num(lo: float, hi: float):
        return st.one_of(st.floats(lo, hi), st.sampled_from([0, -1, 1e308, True, "x", [1, 2]]))

    tables: dict[str, dict[str, object]] = {"unit": {}, "chain": {}, "plant": {}, "mpc": {}}
    unit_keys = [f.name for f in fields(UnitParams)]
    for k in draw(st.lists(st.sampled_from(unit_keys), max_size=3, unique=True)):
        if k == "n_motor_units":
            tables["unit"][k] = draw(st.one_of(st.integers(1, 8), st.sampled_from([0, 10**25, 2.5])))
        elif k == "failed":
            tables["unit"][k] = draw(st.lists(st.booleans(), min_size=5, max_size=7))
        else:
            tables["unit"][k] = draw(st.one_of(num(1e-3, 200.0), st.lists(num(0.01, 0.03), min_size=6,
                                                                           max_size=6)))
    if draw(st.booleans()):
        tables["chain"]["n_units"] = draw(st.one_of(st.integers(1, 6), st.sampled_from([0, 10**30])))
    for k in draw(st.lists(st.sampled_from([f.name for f in fields(PlantConfig)]), max_size=3,
                           unique=True)):
        tables["plant"][k] = (draw(st.sampled_from(["return_spring", "antagonistic", "spring", 3]))
                              if k == "load" else draw(num(1e-4, 1.0)))
    mpc_keys = [f.name for f in fields(MPCSettings)] + ["solver"]
    for k in draw(st.lists(st.sampled_from(mpc_keys), max_size=3, unique=True)):
        if k in ("horizon", "min_dwell", "max_level"):
            tables["mpc"][k] = draw(st.one_of(st.integers(0, 4), st.sampled_from([10**6, True])))
        elif k == "pullout":
            tables["mpc"][k] = draw(st.sampled_from([True, False, "no", 0]))
        elif k in ("cost", "solver"):
            tables["mpc"][k] = draw(st.sampled_from(["l1", "quadratic", "search", "highs-hull", ""]))
        else:
            tables["mpc"][k] = draw(num(0.0, 0.2))
    tables["mpc"].setdefault("horizon", draw(st.integers(1, 3)))  # keep the solves quick
    if draw(st.integers(0, 9)) == 0:
        tables["bogus"] = {"key": 1}
    text = "".join(f"[{name}]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in t.items())
                   for name, t in tables.items())
    path = tmp / f"c{draw(st.integers(0, 10**6))}.toml"
    path.write_text(text + TIGHT_BUDGET)
    return str(path)


def _toml(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "inf" if v == float("inf") else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return str(v)


@st.composite
def invocations(draw, tmp: Path) -> list[str]:
    path = draw(st.sampled_from(sorted(LEAVES)))
    parser = LEAVES[path]
    argv = list(path)
    for a in parser._actions:
        if not a.option_strings or a.dest in ("help",):
            continue
        opt = a.option_strings[0]
        if opt == "--config":
            argv += ["--config", draw(config_files(tmp))]  # always: it carries the tight budget
            continue
        if opt == "--duration" and path == ("emulator",):
            # the emulator serves until it is stopped (its default, no --duration): an example
            # without one would never return, so the fuzz always bounds it
            argv += [opt, draw(st.sampled_from(["0", "0.05", "-1", "x"]))]
            continue
        if not (a.required or draw(st.integers(0, 2)) == 0):
            continue
        if a.nargs == 0:
            argv.append(opt)
        else:
            argv += [opt, _value(a, tmp, draw)]
    if draw(st.integers(0, 14)) == 0:
        argv.append(draw(st.sampled_from(["--bogus", "extra", "--json"])))
    return argv


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _check(argv: list[str], rc: int, out: str, err: str, tmp: Path) -> None:
    assert "Traceback" not in err, (argv, err)
    lines = err.splitlines()
    if rc == 0:
        assert all("warning:" in ln for ln in lines), (argv, lines)
        if "--json" in argv:
            json.loads(out)  # stdout is exactly one JSON object
        if "--out" in argv:
            target = Path(argv[argv.index("--out") + 1])
            if target.is_dir():
                assert verify_output_folder(target) == [], argv
    else:
        assert rc != 70, (argv, err)  # an internal error is a bug, even on one line
        errors = [ln for ln in lines if "warning:" not in ln]
        assert len(errors) == 1, (argv, lines)
        if "--out" in argv:
            target = Path(argv[argv.index("--out") + 1])
            if target.name == "out":
                assert not target.exists(), (argv, list(target.iterdir()))
    leftovers = [p.name for p in tmp.glob(".*tmp*")]
    assert not leftovers, (argv, leftovers)


_TMP = Path(tempfile.mkdtemp(prefix="dma-opt-fuzz-"))


@settings(max_examples=N_EXAMPLES, deadline=DEADLINE_S * 1000, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.data())
def test_cli_never_tracebacks_hangs_or_leaves_partial_output(data) -> None:
    tmp = Path(tempfile.mkdtemp(dir=_TMP))
    argv = data.draw(invocations(tmp))
    rc, out, err = _run(argv)
    _check(argv, rc, out, err, tmp)
    rss_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    assert rss_gib < MAX_RSS_GIB, f"peak memory {rss_gib:.1f} GiB after {argv}"


@pytest.mark.parametrize("path", sorted(LEAVES))
def test_every_command_with_a_bad_option_is_one_line(path: tuple[str, ...]) -> None:
    # argparse's two-line usage text is now one line naming the problem and the help
    rc, _, err = _run(list(path) + ["--bogus-option"])
    assert rc == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("dma-opt") and ": error: " in err and "--help)" in err


def test_schema_covers_every_config_field() -> None:
    # the generators draw keys from these dataclasses: a new field is fuzzed automatically
    assert {f.name for f in fields(Budget)} <= set(TIGHT_BUDGET.replace("=", " ").split())
