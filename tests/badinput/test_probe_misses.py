"""Regression tests for the inputs the bad-input probe (``benchmarks/badinput_probe.py``) found
silently accepted or badly worded: every one is now a named project error that says the argument,
what was expected and what came."""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.control.mpc import MPCSettings
from dma_opt.control.mpc.problem import MPCProblem, MPCResult
from dma_opt.errors import DmaOptError, ParameterError, PatternError
from dma_opt.model import UnitParams, default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.model.prediction import PredictionModel

SIM = ["simulate", "--pattern", "4,0,1,3", "--x0", "0.09", "--t-final", "0.2", "--no-plots"]


# --- command line -------------------------------------------------------------------------------
@pytest.mark.parametrize("dt", ["1e308", "99999999999999999999", "0.3"])
def test_sample_dt_longer_than_the_run_is_refused(cli, dt: str) -> None:
    line = cli.error(*SIM, "--sample-dt", dt, "--out", "o")
    assert f"--sample-dt = {dt} s is longer than the run (--t-final = 0.2 s)" in line
    assert not (cli.tmp / "o").exists()


def test_sample_dt_equal_to_the_run_is_fine(cli) -> None:
    rc, _, err = cli(*SIM, "--sample-dt", "0.2", "--out", "o")
    assert rc == 0, err


@pytest.mark.parametrize("x", ["1e308", "-0.01", "0.5"])
def test_position_switch_threshold_must_be_a_possible_position(cli, x: str) -> None:
    # the default chain has rest length 4 x 0.023 m = 0.092 m: positions 0 to 2 x 0.092 m
    line = cli.error(*SIM, "--switch", f"position:{x}:1,1,1,1/0,0,0,0", "--out", "o")
    assert "--switch position threshold" in line and "x in [0, 0.184] m" in line


def test_position_switch_inside_the_range_runs(cli) -> None:
    rc, _, err = cli(*SIM, "--switch", "position:0.09:1,1,1,1/0,0,0,0", "--out", "o")
    assert rc == 0, err


@pytest.mark.parametrize("value", ["0", "0.05", "0.076"])
def test_return_length_that_never_tensions_the_chain(cli, value: str) -> None:
    # fully contracted chain: 4 units x rest_active 0.019 m = 0.076 m; a spring unloaded at or
    # below it pushes the load into the chain's fixture at every taut length
    cfg = cli.toml("c.toml", f"[plant]\nreturn_length = {value}\n")
    line = cli.error("config", "show", "--config", cfg)
    assert f"plant.return_length = {value} m" in line
    assert "fully contracted length 0.076 m" in line


def test_return_length_just_beyond_the_contracted_chain_is_fine(cli) -> None:
    cfg = cli.toml("c.toml", "[plant]\nreturn_length = 0.0765\n")
    rc, _, err = cli("config", "show", "--config", cfg)
    assert rc == 0, err


def test_horizon_over_the_search_budget_is_refused_when_read(cli) -> None:
    # 210 patterns (C(10, 4)) x 100000 steps = 21,000,000 > max_search_size 20,000,000
    cfg = cli.toml("c.toml", "[mpc]\nhorizon = 100000\n")
    for cmd in (["config", "show"], ["force", "--pattern", "1,0,0,0", "--length", "0.09"]):
        line = cli.error(*cmd, "--config", cfg)
        assert "mpc.horizon = 100000 is too long for solver 'search'" in line
        assert "100000 x 210 joint patterns = 21000000" in line
        assert "[budget] max_search_size" in line
    cfg = cli.toml("c.toml", "[mpc]\nhorizon = 95238\n")  # 95238 x 210 = 19,999,980: in budget
    rc, _, err = cli("config", "show", "--config", cfg)
    assert rc == 0, err


def test_horizon_over_the_mip_budget_is_refused_when_read(cli) -> None:
    cfg = cli.toml("c.toml", '[mpc]\nhorizon = 477\nsolver = "highs-hull"\n')  # 100170 binaries
    line = cli.error("config", "show", "--config", cfg)
    assert "horizon 477 x 210 patterns = 100170 binaries" in line
    assert "[budget] max_mip_binaries" in line
    cfg = cli.toml("c.toml", '[mpc]\nhorizon = 476\nsolver = "highs-hull"\n')  # 99960
    assert cli("config", "show", "--config", cfg)[0] == 0


def test_a_raised_budget_admits_the_long_horizon(cli) -> None:
    cfg = cli.toml("c.toml", "[mpc]\nhorizon = 100000\n[budget]\nmax_search_size = 30000000\n")
    rc, _, err = cli("config", "show", "--config", cfg)
    assert rc == 0, err


def test_infeasible_step_has_one_prefix(cli) -> None:
    rc, out, err = cli("mpc", "step", "--x0", "0.095", "--v0", "1")
    assert rc == 1
    line = err.strip()
    assert line.startswith("dma-opt mpc step: infeasible: no plan keeps the position bounds")
    assert "infeasible: infeasible" not in line and "infeasible: infeasible" not in out


def test_result_reason_does_not_repeat_the_status() -> None:
    def res(status: str, message: str) -> MPCResult:
        return MPCResult(plan=np.zeros((0, 1, 4), dtype=np.int64), states=np.zeros((1, 2)),
                         objective=np.inf, bound=np.inf, gap=np.inf, status=status,
                         solve_time_s=0.0, message=message)

    assert res("infeasible", "infeasible: no plan").reason == "infeasible: no plan"
    assert res("infeasible", "no plan\nmore").reason == "infeasible: no plan"
    assert res("time_limit", "").reason == "time_limit"
    with pytest.raises(DmaOptError, match=r"^no plan to apply: infeasible: no plan$"):
        _ = res("infeasible", "infeasible: no plan").first


# --- Python API ---------------------------------------------------------------------------------
@pytest.mark.parametrize("pattern, where", [
    ([True, 0, 0, 0], "pattern[0] = True"),
    ([1, 0, False, 0], "pattern[2] = False"),
    ([1.0, True, 0, 0], "pattern[1] = True"),
    ([[1, 0, 0, 0], [0, True, 0, 0]], "pattern[1, 1] = True"),
])
def test_boolean_counts_in_a_pattern_are_refused(pattern: list, where: str) -> None:
    ch = default_chain()
    with pytest.raises(PatternError, match="is a boolean but a pattern holds integer counts") as e:
        ch.force(0.09, pattern)
    assert where in str(e.value)


def test_boolean_mask_and_integer_counts_still_work() -> None:
    ch = default_chain()
    mask = np.zeros((4, 6), dtype=bool)
    mask[0, :4] = mask[2, :1] = mask[3, :3] = True
    assert ch.force(0.09, mask.tolist()) == pytest.approx(ch.force(0.09, [4, 0, 1, 3]), abs=0)
    assert ch.force(0.09, np.array([4, 0, 1, 3])) == ch.force(0.09, [4, 0, 1, 3])


@pytest.mark.parametrize("value, said", [
    (True, "mass must be a number but is a boolean (True)"),
    ("a", "mass must be a number but is 'a'"),
    (None, "mass must be a number but is None"),
    (0.0, "mass must be > 0 but is 0.0"),
])
def test_return_spring_mass_must_be_a_positive_number(value: object, said: str) -> None:
    with pytest.raises(ParameterError) as e:
        ReturnSpringLoad(mass=value)  # type: ignore[arg-type]
    assert str(e.value) == said


def test_holding_force_inf_disables_pull_out_but_huge_finite_is_refused() -> None:
    assert UnitParams(holding_force=float("inf")).holding_force == float("inf")
    with pytest.raises(ParameterError, match=r"holding_force\[0\] = 1e\+300 N is beyond"):
        UnitParams(holding_force=1e300)


@pytest.mark.parametrize("previous, said", [
    (([9, 0, 0, 0],), "previous: pattern[0] = 9 but unit 0 has only 6 healthy motor units"),
    ("x", "previous: pattern must be integer counts or a boolean mask but has dtype <U1"),
    (([True, 0, 0, 0],), "previous: pattern[0] = True is a boolean"),
])
def test_mpc_problem_names_previous(previous: object, said: str) -> None:
    model = PredictionModel(default_chain(), ReturnSpringLoad(), 0.01)
    with pytest.raises(PatternError) as e:
        MPCProblem(model, MPCSettings(), 0.09, 0.0, previous, held=5)  # type: ignore[arg-type]
    assert str(e.value).startswith(said)
