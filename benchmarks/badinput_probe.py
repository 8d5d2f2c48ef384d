"""Probe every command, configuration key and public constructor with bad and edge inputs.

Tries what a hostile or careless user would type, one input at a time, and classifies each
outcome:

* CLI (every option of every command, and every configuration key: a bad value must be refused
  by ``config show``, i.e. when the file is read; valid values go through six commands):
  ``clean error`` (non-zero exit, one line on stderr, no traceback), ``accepted`` (exit 0 on
  an input that is valid), ``traceback`` (a traceback or an internal error, exit 70), ``not one
  line`` (several stderr lines), ``memory`` (out of memory), ``hang`` (past the time limit),
  ``silent`` (exit 0 on nonsense or a physically impossible input), ``refused valid`` (an error on
  a valid input), and ``partial output`` (a failed command left files behind).
* API: ``named error`` (a dma_opt error, a ValueError/TypeError subclass, naming the argument),
  ``accepted`` (a valid edge value, marked ``expect="ok"``, accepted), ``unnamed`` (a dma_opt
  error that does not name it), ``bare error`` (TypeError, AttributeError, OverflowError... from
  numpy or Python), ``silent`` (bad input accepted), ``refused valid``, ``hang``.
* Signals: SIGINT, SIGTERM and SIGKILL during ``mpc run`` and ``simulate``, into a new folder
  and into a finished run's folder: ``mixed or partial`` output sets, and whether the message
  came in one line.

Inputs run in a worker process (in-process calls of ``dma_opt.cli.main``, fast) under a memory
cap; a probe past ``--timeout`` seconds kills the worker and counts as a hang.

Run (about 10 minutes on a busy 2-core machine)::

    PYTHONPATH=src python benchmarks/badinput_probe.py --out results/badinput

It writes ``probe.md`` (the tables) and ``probe.json`` (every input and its outcome).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve().parent
SRC = HERE.parent / "src"
MEM_CAP = 10 * 1024**3

# --- inputs -------------------------------------------------------------------------------------
NONNUM = ["nan", "inf", "-inf", "", "abc", "true", "0x10", "1,2"]
HUGE = ["1e308", "-1e308", "99999999999999999999"]


def cli_cases() -> list[dict]:
    """(command, argv, expectation) for every option; ``bad`` must be refused, ``ok`` accepted."""
    cases: list[dict] = []

    def add(cmd: str, argv: list[str], expect: str, note: str = "") -> None:
        cases.append({"command": cmd, "argv": argv, "expect": expect, "note": note})

    # force
    base = ["force", "--pattern", "4,0,1,3", "--length"]
    for v in NONNUM + HUGE + ["-0.01", "95", "1e3", "9.5"]:
        add("force", [*base, v], "bad", "--length")
    for v in ["0", "0.0835", "0.095", "0.15", "1e-300"]:
        add("force", [*base, v], "ok", "--length")
    for v in ["99999999999999999999,0,0,0", "7,0,0,0", "-1,0,0,0", "1.5,0,0,0", "a,b,c,d", "",
              "4,0,1", "4,0,1,3,0", "[]", "1e3,0,0,0"]:
        add("force", ["force", "--pattern", v, "--length", "0.09"], "bad", "--pattern")
    for v in ["6,6,6,6", "0,0,0,0", "[4 0 1 3]"]:
        add("force", ["force", "--pattern", v, "--length", "0.09"], "ok", "--pattern")
    # patterns
    for v in ["-1", "abc", "1e3", "25", "99999999999999999999"]:
        add("patterns", ["patterns", "--level", v], "bad", "--level")
    for v in ["0", "24", "12"]:
        add("patterns", ["patterns", "--level", v], "ok", "--level")
    # plot
    for v in ["", "fig", "fig.txt", "."]:
        add("plot", ["plot", "force-length", "--pattern", "4,0,1,3", "--out", v], "bad", "--out")
    add("plot", ["plot", "force-length", "--pattern", "4,0,1,3", "--out", "f.png"], "ok")
    add("plot", ["plot", "force-length", "--pattern", "9,0,1,3", "--out", "f.png"], "bad")
    # simulate
    sim = ["simulate", "--pattern", "4,0,1,3", "--x0", "0.095", "--t-final", "0.2", "--no-plots"]

    def sim_with(opt: str, v: str) -> list[str]:
        a = list(sim)
        if opt in a:
            a[a.index(opt) + 1] = v
        else:
            a += [opt, v]
        return [*a, "--out", "o"]

    for opt in ("--x0", "--v0", "--t-final", "--disturbance", "--sample-dt", "--control-period"):
        for v in NONNUM + HUGE + ["-1", "1e-300"]:
            if opt in ("--v0", "--disturbance") and v == "-1":
                continue  # a velocity or force may be negative
            if v == "1e-300" and opt not in ("--sample-dt", "--control-period"):
                continue  # a tiny time, position, velocity or force is fine
            add("simulate", sim_with(opt, v), "bad", opt)
    for opt, v in [("--x0", "95"), ("--t-final", "1e6"), ("--sample-dt", "0"),
                   ("--control-period", "0"), ("--control-period", "1e-9"), ("--v0", "1e4"),
                   ("--disturbance", "1e6")]:
        add("simulate", sim_with(opt, v), "bad", opt)
    for opt, v in [("--x0", "0.076"), ("--x0", "0.1"), ("--v0", "-0.3"), ("--t-final", "0"),
                   ("--disturbance", "-2"), ("--sample-dt", "0.01")]:
        add("simulate", sim_with(opt, v), "ok", opt)
    for v in ["bogus", "velocity:1", "velocity:3,3,3,3/9,0,0,0", "time:nan:1,1,1,1/0,0,0,0",
              "position:1e308:1,1,1,1/0,0,0,0"]:
        add("simulate", [*sim, "--switch", v, "--out", "o"], "bad", "--switch")
    add("simulate", [*sim, "--switch", "velocity:3,3,3,3/5,1,0,0", "--out", "o"], "ok")
    for v in ["", ".", "/proc/nope", "f.txt/sub"]:
        add("simulate", [*sim, "--out", v], "bad", "--out")
    # baseline
    for opt in ("--x0", "--reference", "--t-final", "--disturbance"):
        for v in NONNUM + HUGE + ["5", "-1"]:
            if (opt == "--disturbance" and v in ("5", "-1")) or (opt == "--t-final" and v == "5"):
                continue  # a 5 N or -1 N disturbance and a 5 s run are valid
            add("baseline run", ["baseline", "run", opt, v], "bad", opt)
    for opt, v in [("--x0", "0.08"), ("--reference", "0.085"), ("--t-final", "0.5"),
                   ("--disturbance", "0.5")]:
        extra = [] if opt == "--t-final" else ["--t-final", "0.5"]
        add("baseline run", ["baseline", "run", opt, v, *extra], "ok", opt)
    for v in ["-1", "0", "1", "1000000000", "abc", "1e3"]:
        add("baseline table", ["baseline", "table", "--points", v, "--out", "t.npz"], "bad",
            "--points")
    add("baseline table", ["baseline", "table", "--points", "2", "--out", "t.npz"], "ok")
    for v in ["DIR", "", "t.txt"]:
        add("baseline table", ["baseline", "table", "--out", v], "bad", "--out")
    # mpc step
    step = ["mpc", "step", "--x0", "0.095"]
    for opt in ("--x0", "--v0", "--disturbance"):
        for v in NONNUM + HUGE + ["95"]:
            a = list(step)
            if opt == "--x0":
                a[3] = v
            else:
                a += [opt, v]
            add("mpc step", a, "bad", opt)
    for v in ["-1", "9223372036854775807", "abc", "1.5"]:
        add("mpc step", [*step, "--held", v], "bad", "--held")
    for v in ["", "nope", "search "]:
        add("mpc step", [*step, "--solver", v], "bad", "--solver")
    for v in ["9,0,0,0", "0,0,0", "a", "0,0,0,0;0,0,0,0", "0,0,0,0+0,0,0,0", "-1,0,0,0"]:
        add("mpc step", [*step, "--previous", v], "bad", "--previous")
    add("mpc step", [*step, "--v0", "1"], "bad", "infeasible must not exit 0")
    for extra in ([], ["--held", "0"], ["--solver", "highs-hull"], ["--previous", "5,5,4,4"]):
        add("mpc step", [*step, *extra], "ok")
    # mpc run
    run = ["mpc", "run", "--t-final", "0.05", "--no-plots"]
    for v in ["-1", "0", "abc", "1e9", "nan", "1e308"]:
        add("mpc run", ["mpc", "run", "--t-final", v, "--out", "o"], "bad", "--t-final")
    for opt, v in [("--horizon", "0"), ("--horizon", "100000"), ("--horizon", "1e3"),
                   ("--min-dwell", "0"), ("--min-dwell", "10000000"), ("--time-limit", "0"),
                   ("--time-limit", "nan"), ("--reference", "5"), ("--reference", "0.05")]:
        add("mpc run", [*run, opt, v, "--out", "o"], "bad", opt)
        add("mpc step", [*step, opt, v], "bad", opt)
    for opt in ("--x0", "--disturbance"):
        for v in NONNUM + HUGE + ["-0.5", "0.5"]:
            if opt == "--disturbance" and v in ("-0.5", "0.5"):
                continue
            add("mpc run", [*run, opt, v, "--out", "o"], "bad", opt)
    for v in ["", "."]:
        add("mpc run", [*run, "--out", v], "bad", "--out")
    add("mpc run", [*run, "--out", "o"], "ok")
    add("mpc run", [*run, "--x0", "0.08", "--out", "o"], "ok")
    # unknown and missing options
    for a in (["force"], ["force", "--bogus"], ["mpc"], ["bogus"], [], ["simulate", "--x0"]):
        add(" ".join(a[:1]) or "(none)", a, "bad", "usage")
    return cases


def config_cases() -> list[dict]:
    """One configuration key at a time set to bad and edge values (each run through commands)."""
    bad_any = ["true", '"x"', "[1, 2]", "{ a = 1 }", "nan", "inf", "-inf", "1e308", "-1e308",
               "100000000000000000000000000000"]
    keys: dict[str, tuple[list[str], list[str]]] = {
        "unit.n_motor_units": (bad_any + ["0", "-1", "2.5", "1001"], ["1", "8"]),
        "unit.stiffness": (bad_any + ["0", "-1", "[true, 1, 1, 1, 1, 1]", "[{a=1}, 1, 1, 1, 1, 1]"],
                           ["1e-3", "[100, 101, 102, 103, 104, 105]"]),
        "unit.rest_active": (bad_any + ["0", "-0.01", "0.03"], ["0.018"]),
        "unit.rest_inactive": (bad_any + ["0.01", "0"], ["0.024"]),
        "unit.holding_force": (["true", '"x"', "nan", "0", "-1"], ["inf", "5"]),
        "unit.failed": (["true", "[1, 0, 0, 0, 0, 0]", '["x"]', "[true]"],
                        ["[true, false, false, false, false, false]",
                         "[true, true, true, true, true, true]"]),
        "chain.n_units": (bad_any + ["0", "-1", "1001"], ["1", "2"]),
        "chain.units": (["1", "[1, 2]", "[{ bogus = 1 }]"], []),
        "plant.load": (["1", '"spring"', "true"], ['"antagonistic"']),
        "plant.mass": (bad_any + ["0", "-1"], ["0.05"]),
        "plant.return_stiffness": (bad_any + ["0", "-1"], ["50"]),
        "plant.return_length": (bad_any + ["0"], ["0.09"]),
        "plant.fixture_distance": (bad_any + ["0"], ["0.2"]),
        "plant.damping": (bad_any + ["-1"], ["0", "1"]),
        "plant.disturbance": (bad_any, ["-1", "0.5"]),
        "plant.control_period": (bad_any + ["0", "-1", "1e-12", "20"], ["0.005"]),
        "plant.switch_on_time": (bad_any + ["-1", "30", "1e300"], ["0", "0.05"]),
        "plant.switch_off_time": (bad_any + ["-1", "15"], ["0"]),
        "mpc.horizon": (bad_any + ["0", "-1", "2.5", "100000", "1000000"], ["1", "3"]),
        "mpc.q_x": (bad_any + ["-1"], ["0", "10"]),
        "mpc.reference": (bad_any + ["5", "0.05"], ["0.08"]),
        "mpc.x_min": (bad_any + ["0.2"], ["0.077"]),
        "mpc.x_max": (bad_any + ["0.05", "95"], ["0.099"]),
        "mpc.pullout": (['"no"', "0", "1"], ["false"]),
        "mpc.min_dwell": (bad_any + ["0", "-1", "1000000"], ["1", "5"]),
        "mpc.max_level": ([v for v in bad_any if not v.startswith("1000")] + ["-1"],
                          ["0", "12", "100000000000000000000000000000"]),  # huge: no cap
        "mpc.cost": (["1", '"l2"', "true"], ['"quadratic"']),
        "mpc.time_limit": (bad_any + ["0", "-1"], ["0.5"]),
        "mpc.mip_gap": (bad_any + ["-1"], ["0.01"]),
        "mpc.solver": (['""', '"nope"', "1"], ['"highs-hull"']),
        "budget.max_patterns": (["true", '"x"', "[1, 2]", "{ a = 1 }", "nan", "inf", "2.5", "0",
                                 "-1"], ["10", "100000000000000000000000000000"]),
        "budget.memory_gib": (["true", '"x"', "nan", "inf", "-inf", "0", "-1"],
                              ["0.001", "1e308"]),
        "budget.solve_time_limit": (["true", "nan", "inf", "0", "-1"], ["0.5"]),
        "bogus.key": (["1"], []),
        "unit.bogus": (["1"], []),
    }
    cases = []
    for key, (bad, good) in keys.items():
        table, _, name = key.partition(".")
        for expect, values in (("bad", bad), ("ok", good)):
            for v in values:
                cases.append({"key": key, "value": v, "expect": expect,
                              "toml": f"[{table}]\n{name} = {v}\n"})
    return cases


CONFIG_COMMANDS = [
    ["config", "show"],
    ["force", "--pattern", "1,0,0,0", "--length", "0.09"],
    ["patterns", "--csv"],
    ["mpc", "step", "--x0", "0.09"],
    ["simulate", "--pattern", "0,0,0,0", "--x0", "0.09", "--t-final", "0.1", "--no-plots",
     "--out", "o"],
    ["baseline", "run", "--t-final", "0.2"],
]


# --- API probes -----------------------------------------------------------------------------------
def api_cases() -> list[dict]:
    """(call, expression, name the message must contain) for public constructors and functions.

    Every call is bad input (it must raise a named error) unless ``expect="ok"``: a valid edge
    value that must be accepted.
    """
    c: list[dict] = []

    def add(area: str, expr: str, name: str, expect: str = "bad") -> None:
        c.append({"area": area, "expr": expr, "name": name, "expect": expect})

    for v in ["'x'", "True", "[1.0, 2.0]", "None", "float('nan')", "-1.0", "1e400", "{}"]:
        add("UnitParams", f"UnitParams(stiffness={v})", "stiffness")
        add("UnitParams", f"UnitParams(rest_active={v})", "rest_active")
        # 1e400 is the float inf, a holding force that never gives way (no pull-out, documented)
        add("UnitParams", f"UnitParams(holding_force={v})", "holding_force",
            "ok" if v == "1e400" else "bad")
    add("UnitParams", "UnitParams(holding_force=1e300)", "holding_force")
    for v in ["0", "-1", "True", "2.5", "'6'", "10**30", "None"]:
        add("UnitParams", f"UnitParams(n_motor_units={v})", "n_motor_units")
        add("Chain", f"Chain(UnitParams(), n_units={v})", "n_units")
    for v in ["[1, 0, 0]", "'x'", "[2, 0, 0, 0, 0, 0]", "[None] * 6"]:
        add("UnitParams", f"UnitParams(failed={v})", "failed")
    add("Chain", "Chain([])", "units")
    add("Chain", "Chain(['x'])", "units")
    for v in ["'abc'", "float('nan')", "-1.0", "[0.09, None]", "True", "1e400", "{}"]:
        add("Chain.force", f"default_chain().force({v}, [4, 0, 1, 3])", "length")
    for v in ["[7, 0, 0, 0]", "[1.5, 0, 0, 0]", "'4013'", "[4, 0, 1]", "[-1, 0, 0, 0]",
              "[10**20, 0, 0, 0]", "[True, 0, 0, 0]", "None"]:
        add("Chain.force", f"default_chain().force(0.09, {v})", "pattern")
    for v in ["[1.5, 2]", "-1", "True", "'6'", "10**9", "[10**9, 10**9]"]:
        add("enumerate_patterns", f"enumerate_patterns({v}, 4)" if "[" not in v else
            f"enumerate_patterns({v})", "n_motor_units")
    add("enumerate_patterns", "enumerate_patterns(6, 10**6)", "n_units")
    add("enumerate_patterns", "enumerate_patterns(60, 60)", "patterns")
    for f, v in [("horizon", "0"), ("horizon", "True"), ("horizon", "2.5"), ("horizon", "10**9"),
                 ("pullout", "'no'"), ("pullout", "1"), ("cost", "'l2'"), ("q_x", "'a'"),
                 ("q_x", "True"), ("q_x", "-1.0"), ("reference", "5.0"), ("x_min", "'a'"),
                 ("min_dwell", "0"), ("min_dwell", "1.5"), ("min_dwell", "True"),
                 ("max_level", "-1"), ("max_level", "1.5"), ("time_limit", "0"),
                 ("time_limit", "'1'"), ("mip_gap", "'a'"), ("mip_gap", "float('nan')")]:
        add("MPCSettings", f"MPCSettings({f}={v})", f)
    model = "PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)"
    for f, v in [("x0", "'a'"), ("x0", "float('nan')"), ("x0", "True"), ("v0", "None"),
                 ("held", "-1"), ("held", "1.5"), ("held", "True"), ("previous", "([9, 0, 0, 0],)"),
                 ("previous", "'x'")]:
        args = {"x0": "0.09", "v0": "0.0", "previous": "(np.zeros(4, dtype=int),)", "held": "5"}
        args[f] = v
        add("MPCProblem", f"MPCProblem({model}, MPCSettings(), {args['x0']}, {args['v0']}, "
            f"{args['previous']}, held={args['held']})", f)
    for f, v in [("mass", "0"), ("mass", "'a'"), ("mass", "-1.0"), ("return_stiffness", "-1.0"),
                 ("damping", "float('nan')"), ("mass", "True")]:
        add("ReturnSpringLoad", f"ReturnSpringLoad({f}={v})", f)
    for f, v in [("x0", "float('nan')"), ("x0", "-1.0"), ("x0", "1e308"), ("v0", "'a'"),
                 ("t_final", "-1.0"), ("t_final", "float('inf')"), ("t_final", "1e9"),
                 ("sample_dt", "0.0"), ("sample_dt", "1e-12")]:
        args = {"x0": "0.09", "v0": "0.0", "t_final": "0.1", "sample_dt": "None"}
        args[f] = v
        add("simulate", f"simulate(default_chain(), ReturnSpringLoad(), [4, 0, 1, 3], "
            f"{args['x0']}, {args['v0']}, {args['t_final']}, sample_dt={args['sample_dt']})",
            f if f != "sample_dt" or v == "0.0" else "max_samples")
    for v in ["1", "10**10", "'a'", "True"]:
        add("LookupTable", f"LookupTable.build(default_chain(), n_points={v})", "n_points" if v !=
            "10**10" else "max_table_points")
    add("SearchSolver", f"SearchSolver({model}, MPCSettings(horizon=100000))", "max_search_size")
    add("SearchSolver", "SearchSolver('model', MPCSettings())", "model")
    add("make_solver", f"make_solver('nope', {model}, MPCSettings())", "solver")
    add("make_solver", f"make_solver('', {model}, MPCSettings())", "solver")
    add("Budget", "Budget(max_patterns=0)", "max_patterns")
    add("Budget", "Budget(memory_gib='a')", "memory_gib")
    add("check_position", "check_position([default_chain()], ReturnSpringLoad(), 95.0)", "x0")
    add("OutputFolder", "OutputFolder('')", "--out")
    return c


API_PRELUDE = """
import numpy as np
from dma_opt.budget import Budget
from dma_opt.control.mpc import MPCProblem, MPCSettings, SearchSolver, make_solver
from dma_opt.control.quantize import LookupTable
from dma_opt.io import OutputFolder
from dma_opt.model import Chain, UnitParams, default_chain, enumerate_patterns
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.prediction import PredictionModel
from dma_opt.model.ranges import check_position
from dma_opt.sim import simulate
"""


# --- the worker -----------------------------------------------------------------------------------
def worker() -> None:
    """Read one JSON request per line, answer one JSON line (run in a memory-capped process)."""
    out_fd = os.dup(1)
    real_out = os.fdopen(out_fd, "w", buffering=1)
    from dma_opt.cli import main
    from dma_opt.errors import DmaOptError

    ns: dict = {}
    exec(API_PRELUDE, ns)  # noqa: S102 - the probe's own import lines
    for line in sys.stdin:
        req = json.loads(line)
        t0 = time.perf_counter()
        if req["kind"] == "cli":
            os.chdir(req["cwd"])
            o, e = io.StringIO(), io.StringIO()
            try:
                with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
                    rc = main(req["argv"])
            except SystemExit as exc:
                rc = exc.code if isinstance(exc.code, int) else 2
            except BaseException as exc:  # noqa: BLE001 - the probe records anything
                rc, e = -1, io.StringIO(f"Traceback (escaped main): {type(exc).__name__}: {exc}")
            ans = {"rc": rc, "out": o.getvalue()[-2000:], "err": e.getvalue()[-4000:]}
        else:
            try:
                eval(req["expr"], ns)
                ans = {"outcome": "accepted" if req.get("expect") == "ok" else "silent"}
            except DmaOptError as exc:
                ok = isinstance(exc, (ValueError, TypeError))
                named = req["name"].lower() in str(exc).lower()
                ans = {"outcome": "refused valid" if req.get("expect") == "ok" else
                       "named error" if ok and named else "unnamed", "msg": str(exc)[:300]}
            except Exception as exc:  # noqa: BLE001
                ans = {"outcome": "bare error", "msg": f"{type(exc).__name__}: {exc}"[:300]}
        ans["seconds"] = time.perf_counter() - t0
        real_out.write(json.dumps(ans) + "\n")


class Worker:
    def __init__(self) -> None:
        self.p: subprocess.Popen | None = None

    def start(self) -> None:
        # the worker caps its own address space first thing (a preexec_fn is unsafe in a
        # process with threads)
        env = {**os.environ, "PYTHONPATH": str(SRC)}
        self.p = subprocess.Popen([sys.executable, __file__, "--worker"], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, env=env,
                                  stderr=subprocess.DEVNULL)

    def ask(self, req: dict, timeout: float) -> dict | None:
        if self.p is None or self.p.poll() is not None:
            self.start()
        assert self.p is not None and self.p.stdin and self.p.stdout
        self.p.stdin.write(json.dumps(req) + "\n")
        self.p.stdin.flush()
        import selectors

        sel = selectors.DefaultSelector()
        sel.register(self.p.stdout, selectors.EVENT_READ)
        if not sel.select(timeout):
            self.p.kill()
            self.p.wait()
            self.p = None
            return None
        line = self.p.stdout.readline()
        if not line:
            self.p = None
            return {"rc": -9, "out": "", "err": "worker died (killed: memory?)"}
        return json.loads(line)

    def stop(self) -> None:
        if self.p is not None:
            self.p.kill()


def classify_cli(case: dict, ans: dict | None, out_left: bool) -> str:
    if ans is None:
        return "hang"
    rc, err = ans["rc"], ans["err"]
    if "Traceback" in err or rc == 70 or rc == -1:
        return "traceback"
    if "out of memory" in err or "MemoryError" in err or rc == -9:
        return "memory"
    if rc == 0:
        return "silent" if case["expect"] == "bad" else "accepted"
    lines = [ln for ln in err.splitlines() if not (ln.startswith("warning:") or " warning: " in ln)]
    if len(lines) != 1:
        return "not one line"
    if out_left:
        return "partial output"
    return "refused valid" if case["expect"] == "ok" else "clean error"


# --- signals --------------------------------------------------------------------------------------
def signal_cases(tmp: Path) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    rows = []

    def catches(pid: int) -> bool:
        try:
            text = Path(f"/proc/{pid}/status").read_text()
        except OSError:
            return False
        mask = int(next(ln.split()[1] for ln in text.splitlines() if ln.startswith("SigCgt")), 16)
        return bool(mask >> (signal.SIGTERM - 1) & 1)

    cmds = {
        "mpc run": ["mpc", "run", "--t-final", "1000", "--out", "run"],
        "simulate": ["simulate", "--pattern", "3,3,3,3", "--x0", "0.095", "--t-final", "2000",
                     "--switch", "velocity:3,3,3,3/5,1,0,0", "--out", "run"],
        "mpc step (in the search)": ["mpc", "step", "--config", "dwell1.toml", "--x0",
                                     "0.0769", "--v0", "0.2257", "--previous", "5,5,4,4"],
        # the antagonistic pair's 61425 tail LPs, built afresh (no disk cache): about 20 s
        "mpc step (in the cut-table build)": ["mpc", "step", "--config", "pair.toml", "--x0",
                                              "0.09", "--time-limit", "600"],
    }
    envs = {"mpc step (in the cut-table build)": {**env, "DMA_OPT_CACHE": "off"}}
    # Ctrl-C 0.05 s after the entry point's handler is in place: NumPy & co. still importing
    cmds["simulate (while importing)"] = cmds["simulate"]
    delays = {"simulate (while importing)": 0.05}
    for name, argv in cmds.items():
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            for into in ("new folder", "finished run's folder"):
                if (name.startswith("mpc step") or name in delays) and into != "new folder":
                    continue
                d = Path(tempfile.mkdtemp(dir=tmp))
                (d / "dwell1.toml").write_text("[mpc]\nmin_dwell = 1\ntime_limit = 600.0\n")
                (d / "pair.toml").write_text('[plant]\nload = "antagonistic"\n')
                before = None
                if into != "new folder":
                    subprocess.run([sys.executable, "-m", "dma_opt", "mpc", "run", "--t-final",
                                    "0.03", "--no-plots", "--out", "run"], cwd=d, env=env,
                                   capture_output=True, check=False)
                    before = sorted(p.name for p in (d / "run").iterdir())
                p = subprocess.Popen([sys.executable, "-m", "dma_opt", *argv], cwd=d,
                                     env=envs.get(name, env), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
                t_end = time.monotonic() + 120
                while not catches(p.pid) and p.poll() is None and time.monotonic() < t_end:
                    time.sleep(0.002)
                # well into the work (the search: past its cut tables)
                time.sleep(delays.get(name, 6.0))
                t0 = time.monotonic()
                p.send_signal(sig)
                try:
                    _, err = p.communicate(timeout=30)
                    dt = time.monotonic() - t0
                except subprocess.TimeoutExpired:
                    p.kill()
                    _, err = p.communicate()
                    dt = float("inf")
                from dma_opt.io import verify_output_folder

                run = d / "run"
                hidden = [q.name for q in d.iterdir() if q.name.startswith(".run.")]
                if before is None:
                    ok_set = not run.exists() or verify_output_folder(run) == []
                else:
                    ok_set = run.exists() and sorted(q.name for q in run.iterdir()) == before \
                        and verify_output_folder(run) == []
                lines = err.strip().splitlines()
                rows.append({
                    "command": name, "signal": signal.Signals(sig).name, "into": into,
                    "exit": p.returncode, "seconds_to_exit": round(dt, 2),
                    "stderr_lines": len(lines), "traceback": "Traceback" in err,
                    "message": lines[0] if lines else "",
                    "output_set_whole": ok_set, "hidden_leftover": hidden,
                })
                shutil.rmtree(d, ignore_errors=True)
    return rows


# --- main -----------------------------------------------------------------------------------------
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default="results/badinput")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds before a hang")
    ap.add_argument("--no-signals", action="store_true")
    ap.add_argument("--reclassify", action="store_true",
                    help="re-render probe.md from probe.json (classes recomputed, nothing rerun)")
    a = ap.parse_args()
    if a.worker:
        resource.setrlimit(resource.RLIMIT_AS, (MEM_CAP, MEM_CAP))
        worker()
        return 0
    if a.reclassify:
        data = json.loads((Path(a.out) / "probe.json").read_text())
        for r in data["cli"]:
            if r["rc"] is not None and r["class"] not in ("hang", "memory", "partial output"):
                r["class"] = classify_cli(r, {"rc": r["rc"], "err": r["stderr"] or ""}, False)
                if r["class"] == "refused valid" and r["expect"] == "any":
                    r["class"] = "clean error"
        return render(a, data["cli"], data["api"], data["signals"], None, None, reclassified=True)
    sys.path.insert(0, str(SRC))
    from dma_opt.io import verify_output_folder

    tmp = Path(tempfile.mkdtemp(prefix="dma-opt-probe-"))
    w = Worker()
    load = os.getloadavg()
    t_start = time.perf_counter()
    records = []
    for case in cli_cases():
        d = Path(tempfile.mkdtemp(dir=tmp))
        (d / "f.txt").write_text("")
        ans = w.ask({"kind": "cli", "argv": case["argv"], "cwd": str(d)}, a.timeout)
        out = d / "o"
        left = False
        if ans is not None and ans["rc"] != 0 and out.exists():
            left = True
        if ans is not None and ans["rc"] == 0 and out.is_dir() and verify_output_folder(out):
            left = True
        cls = classify_cli(case, ans, left)
        records.append({**case, "class": cls, "rc": None if ans is None else ans["rc"],
                        "stderr": None if ans is None else ans["err"].strip()[:300],
                        "area": case["command"]})
        shutil.rmtree(d, ignore_errors=True)
    for case in config_cases():
        # a bad value must be refused when the file is read, so `config show` decides; only a
        # bad value it accepts (and every valid one) goes on through the other commands
        first = None
        for cmd in CONFIG_COMMANDS:
            if cmd is not CONFIG_COMMANDS[0] and case["expect"] == "bad" and first != "silent":
                break
            d = Path(tempfile.mkdtemp(dir=tmp))
            (d / "c.toml").write_text(case["toml"])
            argv = [*cmd[:2 if cmd[0] in ("config", "mpc", "baseline") else 1], "--config",
                    "c.toml", *cmd[2 if cmd[0] in ("config", "mpc", "baseline") else 1:]]
            # a valid key can make a command's own arguments impossible (a 1-unit chain and a
            # 4-unit pattern): such refusals are fine, only tracebacks, hangs and silent
            # acceptance of a bad value count
            expect = case["expect"] if case["expect"] == "bad" else "any"
            c = {"command": f"config {case['key']}", "argv": argv, "expect": expect}
            ans = w.ask({"kind": "cli", "argv": argv, "cwd": str(d)}, a.timeout)
            left = ans is not None and ans["rc"] != 0 and (d / "o").exists()
            cls = classify_cli(c, ans, left)
            if cls == "refused valid":
                cls = "clean error"
            if first is None:
                first = cls
            records.append({**c, "class": cls, "rc": None if ans is None else ans["rc"],
                            "stderr": None if ans is None else ans["err"].strip()[:300],
                            "area": f"config [{case['key'].split('.')[0]}]",
                            "value": case["value"]})
            shutil.rmtree(d, ignore_errors=True)
    api = []
    for case in api_cases():
        ans = w.ask({"kind": "api", **case}, a.timeout)
        api.append({**case, "class": "hang" if ans is None else ans["outcome"],
                    "msg": None if ans is None else ans.get("msg")})
    w.stop()
    sig_rows = [] if a.no_signals else signal_cases(tmp)
    shutil.rmtree(tmp, ignore_errors=True)
    elapsed = time.perf_counter() - t_start
    return render(a, records, api, sig_rows, load, elapsed)


def render(a, records: list[dict], api: list[dict], sig_rows: list[dict], load, elapsed,
           reclassified: bool = False) -> int:
    """Write probe.md (tables and misses) and probe.json into ``a.out``."""
    od = Path(a.out)
    od.mkdir(parents=True, exist_ok=True)
    cli_cols = ["clean error", "accepted", "traceback", "not one line", "memory", "hang",
                "silent", "refused valid", "partial output"]
    api_cols = ["named error", "accepted", "unnamed", "bare error", "silent", "refused valid",
                "hang"]

    def table(rows: list[dict], key: str, cols: list[str]) -> list[str]:
        by: dict[str, Counter] = {}
        for r in rows:
            by.setdefault(r[key], Counter())[r["class"]] += 1
        lines = ["| " + key + " | inputs | " + " | ".join(cols) + " |",
                 "|---|---:|" + "---:|" * len(cols)]
        tot: Counter = Counter()
        for k, cnt in by.items():
            tot += cnt
            lines.append(f"| {k} | {sum(cnt.values())} | " + " | ".join(str(cnt[c]) for c in cols)
                         + " |")
        lines.append(f"| **all** | **{sum(tot.values())}** | "
                     + " | ".join(f"**{tot[c]}**" for c in cols) + " |")
        return lines

    if load is None:  # re-rendered: keep the run's own header line
        head = (od / "probe.md").read_text().splitlines()[2]
        head += (" Classes recomputed from probe.json by `--reclassify` (warning lines on "
                 "stderr are not error lines).")
    else:
        head = (f"`PYTHONPATH=src python benchmarks/badinput_probe.py --out {a.out}`; load "
                f"average at start {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 cores), "
                f"{elapsed:.0f} s, hang limit {a.timeout:g} s, memory cap "
                f"{MEM_CAP / 1024**3:g} GiB.")
    md = ["# Bad-input probe", "", head, "",
          ("Targets: 0 tracebacks, 0 hangs, 0 memory blow-ups, 0 silent acceptances, 0 partial "
          "outputs, every error one line."), "",
          "## Command line (options and configuration keys)", "",
          *table(records, "area", cli_cols), "",
          "## Python API", "", *table(api, "area", api_cols), ""]
    if sig_rows:
        md += ["## Signals during long commands", "",
               ("| command | signal | into | exit | s to exit | stderr lines | traceback | "
               "output set whole | hidden leftover |"), "|---|---|---|---:|---:|---:|---|---|---|"]
        for r in sig_rows:
            md.append(f"| {r['command']} | {r['signal']} | {r['into']} | {r['exit']} | "
                      f"{r['seconds_to_exit']} | {r['stderr_lines']} | {r['traceback']} | "
                      f"{r['output_set_whole']} | {len(r['hidden_leftover'])} |")
        md.append("")
    bad = [r for r in records if r["class"] not in ("clean error", "accepted")]
    bad_api = [r for r in api if r["class"] not in ("named error", "accepted")]
    if bad or bad_api:
        md += ["## Every input that missed the target", ""]
        md += [(f"- {r['command']} = {r['value']}: " if "value" in r else "- ")
               + f"`{' '.join(r['argv'])}`: {r['class']}: {(r['stderr'] or '')[:160]}"
               for r in bad]
        md += [f"- `{r['expr']}`: {r['class']}: {(r['msg'] or '')[:160]}" for r in bad_api]
        md.append("")
    (od / "probe.md").write_text("\n".join(md))
    (od / "probe.json").write_text(json.dumps({"cli": records, "api": api, "signals": sig_rows},
                                              indent=1))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
