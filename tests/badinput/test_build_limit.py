"""The one-off build of the exact search's cut tables is bounded by the command line's time limit.

Two configurations the bad-input probe found running past the CLI's 30 s default (the
antagonistic pair: 9 depths x 13 x 21 x 5^2 = 61425 tail LPs; the quadratic cost: 12285 tail LPs
that grow with the tail length) are refused within about a second when their projected build is
far over the limit, stopped at the limit otherwise, and stopped by Ctrl-C at once.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dma_opt import budget
from dma_opt.budget import BUILD_MARGIN, BuildLimit, build_limit, check_build
from dma_opt.errors import BudgetError, ParameterError

SRC = str(Path(__file__).resolve().parents[2] / "src")


# --- the projection rule ------------------------------------------------------------------------
def test_no_limit_never_refuses() -> None:
    check_build("b", 1, 10**9, 1e6, "many LPs")  # library use: no limit in force


def test_projection_rule_known_answers() -> None:
    with build_limit(BuildLimit(10.0, "raise it")):
        check_build("b", 1, 1000, 0.5, "1000 LPs")  # inside the probe window: not judged yet
        check_build("b", 10, 100, 1.5, "100 LPs")  # 1.5 * 100 / 10 = 15 s <= 2 x 10 s: runs on
        with pytest.raises(BudgetError) as e:  # 1.5 * 100 / 5 = 30 s > 20 s: refused now
            check_build("b", 5, 100, 1.5, "100 LPs")
        assert str(e.value) == ("b: 100 LPs, about 30 s projected from the 1.5 s its first 5 % "
                                "took, refused: more than 2 x the time limit of 10 s; raise it")
        assert e.value.key == "solve_time_limit"
        with pytest.raises(BudgetError, match="stopped at the time limit of 10 s; raise it"):
            check_build("b", 99, 100, 10.5, "100 LPs")  # never past the limit, even near done
    check_build("b", 5, 100, 1.5, "100 LPs")  # the limit ended with its block
    assert BUILD_MARGIN == 2.0 and budget.BUILD_PROBE_S == 1.0


@pytest.mark.parametrize("bad", [0.0, -1.0, float("inf"), float("nan"), True, "30"])
def test_build_limit_must_be_a_positive_number(bad: object) -> None:
    with pytest.raises(ParameterError, match="seconds must be a finite number > 0"):
        BuildLimit(bad)  # type: ignore[arg-type]


# --- the two configurations of the probe ----------------------------------------------------------
@pytest.fixture
def no_cache(monkeypatch: pytest.MonkeyPatch) -> None:
    """No disk cache and an empty in-process cache: the tables must be built."""
    from dma_opt.control.mpc import search

    monkeypatch.setenv("DMA_OPT_CACHE", "off")
    monkeypatch.setattr(search, "_CUT_CACHE", {})


@pytest.mark.parametrize("toml, asked", [
    ('[plant]\nload = "antagonistic"\n', "61425 tail LPs (9 depths x 6825 samples)"),
    ('[mpc]\ncost = "quadratic"\n', "12285 tail LPs (9 depths x 1365 samples)"),
])
def test_cut_table_build_over_the_limit_is_one_line(cli, no_cache, toml: str, asked: str) -> None:
    # the limit is max(--time-limit, [budget] solve_time_limit): 1 s of each
    cfg = cli.toml("c.toml", toml + "[budget]\nsolve_time_limit = 1.0\n")
    line = cli.error("mpc", "step", "--config", cfg, "--x0", "0.09", "--time-limit", "1")
    assert line.startswith("dma-opt mpc step: error: building the exact search's cut tables "
                           f"(once, then cached on disk): {asked}, about ")
    assert "the time limit of 1 s" in line and "--time-limit S" in line


def test_a_longer_time_limit_raises_the_build_limit(cli, no_cache, monkeypatch) -> None:
    # the same build passes the check when --time-limit is raised: the limit the check sees
    seen: list[float] = []

    def spy(*a, **k):
        seen.append(budget._BUILD_LIMIT.get().seconds)
        raise KeyboardInterrupt  # stop at the first look: the build itself is not the test

    monkeypatch.setattr(budget, "check_build", spy)  # build_cut_table imports it when called
    rc, _, _ = cli("mpc", "step", "--x0", "0.09", "--time-limit", "456")
    assert rc == 130 and seen == [456.0]
    seen.clear()
    rc, _, _ = cli("mpc", "step", "--x0", "0.09", "--time-limit", "0.5")  # below the budget's 30
    assert rc == 130 and seen == [30.0]


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_ctrl_c_during_the_cut_table_build(tmp_path: Path) -> None:
    (tmp_path / "a.toml").write_text('[plant]\nload = "antagonistic"\n')
    env = {**os.environ, "PYTHONPATH": SRC, "DMA_OPT_CACHE": "off"}
    p = subprocess.Popen([sys.executable, "-m", "dma_opt", "mpc", "step", "--config", "a.toml",
                          "--x0", "0.09", "--time-limit", "600"], cwd=tmp_path, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while True:  # until the command line handles SIGTERM (its handlers are in place)
        status = Path(f"/proc/{p.pid}/status").read_text()
        mask = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("SigCgt")),
                   16)
        if mask >> (signal.SIGTERM - 1) & 1 or p.poll() is not None:
            break
        assert time.monotonic() < deadline, "never installed its handlers"
        time.sleep(0.05)
    time.sleep(4.0)  # into the build (it takes about 20 s on a quiet machine, 61425 LPs)
    assert p.poll() is None, p.communicate()
    p.send_signal(signal.SIGINT)
    try:
        out, err = p.communicate(timeout=30)  # a hang guard: it stops within about a second
    except subprocess.TimeoutExpired:
        p.kill()
        pytest.fail("the build did not stop after Ctrl-C")
    assert p.returncode == 130 and out == ""
    assert err.splitlines() == ["dma-opt mpc step: interrupted by SIGINT; no output was written"]
