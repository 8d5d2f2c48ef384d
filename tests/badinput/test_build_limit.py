"""The one-off build of the exact search's cut tables is bounded by the command line's time limit.

Two configurations the bad-input probe found running past the CLI's 30 s default (the
antagonistic pair: 9 depths x 13 x 21 x 5^2 = 61425 tail LPs; the quadratic cost: 12285 tail LPs
that grow with the tail length) stop building at the limit and solve with the cuts built so far:
still exact (a missing cut is ``-inf``, a valid weaker bound), with one warning line, never cached.
Ctrl-C stops the build at once.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dma_opt.budget import BuildLimit, build_limit, build_time_over
from dma_opt.errors import ParameterError

SRC = str(Path(__file__).resolve().parents[2] / "src")


def test_build_time_over_known_answers() -> None:
    assert build_time_over(1e9) is None  # library use: no limit in force
    lim = BuildLimit(10.0, "raise it")
    with build_limit(lim):
        assert build_time_over(9.99) is None and build_time_over(10.0) is None
        assert build_time_over(10.01) is lim
        with build_limit(None):
            assert build_time_over(1e9) is None
    assert build_time_over(1e9) is None  # the limit ended with its block


@pytest.mark.parametrize("bad", [0.0, -1.0, float("inf"), float("nan"), True, "30"])
def test_build_limit_must_be_a_positive_number(bad: object) -> None:
    with pytest.raises(ParameterError, match="seconds must be a finite number > 0"):
        BuildLimit(bad)  # type: ignore[arg-type]


@pytest.fixture
def no_cache(monkeypatch: pytest.MonkeyPatch) -> None:
    """No disk cache and an empty in-process cache: the tables must be built."""
    from dma_opt.control.mpc import search

    monkeypatch.setenv("DMA_OPT_CACHE", "off")
    monkeypatch.setattr(search, "_CUT_CACHE", {})


def test_a_build_cut_short_is_a_valid_weaker_table(no_cache) -> None:
    # the same problem with the full table and with one stopped at once (a 1e-9 s limit: the
    # first 5 level samples alone): the same optimum, the short table's cuts a subset of the full
    # one's, never cached
    from dma_opt.control.mpc import MPCProblem, MPCSettings, SearchSolver, search
    from dma_opt.model import default_chain
    from dma_opt.model.loads import ReturnSpringLoad
    from dma_opt.model.prediction import PredictionModel

    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    s = MPCSettings(horizon=4)
    full = SearchSolver(model, s)
    search._CUT_CACHE.clear()
    with build_limit(BuildLimit(1e-9, "raise it")), pytest.warns(
            RuntimeWarning, match=r"stopped at the build time limit of 1e-09 s after 5 of "
                                  r"4095 tail LPs \(0 of 3 depths complete\).*raise it$"):
        short = SearchSolver(model, s)
    assert short.cut_origin == "built-partial" and search._CUT_CACHE == {}
    t_full, t_short = full.tables.cuts, short.tables.cuts
    assert t_full.complete and not t_short.complete and t_short.n_lp == 5
    assert np.isfinite(t_short.const).sum() <= 5
    same = np.isfinite(t_short.const)
    np.testing.assert_array_equal(t_short.const[same], t_full.const[same])
    for x0, v0 in ((0.09, 0.0), (0.085, 0.1), (0.095, -0.2)):
        pr = MPCProblem(model, s, x0, v0, (np.zeros(4, dtype=int),))
        a, b = full.solve(pr), short.solve(pr)
        assert a.status == b.status == "optimal"
        assert b.objective == pytest.approx(a.objective, rel=2 * s.mip_gap, abs=1e-12)


@pytest.mark.parametrize("toml, total", [
    ('[plant]\nload = "antagonistic"\n', 61425),
    ('[mpc]\ncost = "quadratic"\n', 12285),
])
def test_cli_build_stops_at_the_limit_and_solves(cli, no_cache, toml: str, total: int) -> None:
    # the limit is max(--time-limit, [budget] solve_time_limit): 1 s of each
    cfg = cli.toml("c.toml", toml + "[budget]\nsolve_time_limit = 1.0\n")
    rc, out, err = cli("mpc", "step", "--config", cfg, "--x0", "0.09", "--time-limit", "1")
    assert rc == 0, err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "dma-opt: warning: the exact search's cut tables stopped at the build time limit of 1 s")
    assert f"of {total} tail LPs" in lines[0] and "--time-limit" in lines[0]
    assert out.startswith("status ")


def test_a_longer_time_limit_raises_the_build_limit(cli, no_cache, monkeypatch) -> None:
    from dma_opt import budget

    seen: list[float] = []

    def spy(elapsed: float):
        seen.append(budget._BUILD_LIMIT.get().seconds)
        raise KeyboardInterrupt  # stop at the first look: the build itself is not the test

    monkeypatch.setattr(budget, "build_time_over", spy)  # build_cut_table imports it when called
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
