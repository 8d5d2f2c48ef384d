"""Every example of the bad-input issue, as a regression test: each now gets one clean line on
stderr (no traceback, non-zero exit) naming the argument, what was expected and what came, or is a
correct acceptance (with the warning it deserves)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

# C(20, 8) = 125,970 patterns; 8 units contract to 0.152 m, so the return spring sits beyond
BIG = "[unit]\nn_motor_units = 12\n[chain]\nn_units = 8\n[plant]\nreturn_length = 0.2\n"


# --- tracebacks -------------------------------------------------------------------------------
def test_huge_pattern_count_is_a_named_error(cli) -> None:
    line = cli.error("force", "--pattern", "99999999999999999999,0,0,0", "--length", "0.09")
    assert "--pattern[0] = 99999999999999999999" in line and "0 to 1000" in line


@pytest.mark.parametrize("flag", ["--x0", "--disturbance"])
def test_baseline_run_huge_state_or_force(cli, flag: str) -> None:
    line = cli.error("baseline", "run", flag, "1e308")
    assert flag in line and "1e308" in line.replace("e+", "e")


def test_config_huge_n_units(cli) -> None:
    cfg = cli.toml("c.toml", "[chain]\nn_units = 100000000000000000000000\n")
    line = cli.error("config", "show", "--config", cfg)
    assert "chain.n_units" in line and "beyond any chain" in line


def test_config_huge_switch_on_time(cli) -> None:
    cfg = cli.toml("c.toml", "[plant]\nswitch_on_time = 1e300\n")
    assert "plant.switch_on_time" in cli.error("config", "show", "--config", cfg)
    cfg = cli.toml("c.toml", "[plant]\nswitch_on_time = 30\n")
    line = cli.error("mpc", "step", "--config", cfg, "--x0", "0.09")
    assert "did you give milliseconds? 30 ms = 0.03 s" in line


def test_config_table_where_a_number_belongs(cli) -> None:
    cfg = cli.toml("c.toml", "[unit]\nstiffness = [{a = 1}, 2, 3, 4, 5, 6]\n")
    line = cli.error("config", "show", "--config", cfg)
    assert "'unit.stiffness[0]' must be a number but is dict" in line


def test_tiny_control_period(cli) -> None:
    cfg = cli.toml("c.toml", "[plant]\ncontrol_period = 1e-12\n")
    assert "plant.control_period" in cli.error("mpc", "step", "--config", cfg, "--x0", "0.09")


# --- hangs and memory blow-ups ------------------------------------------------------------------
@pytest.mark.parametrize("cmd", [
    ["patterns"],
    ["force", "--pattern", "1,1,1,1,1,1,1,1", "--length", "0.3"],
    ["mpc", "step", "--x0", "0.3"],
])
def test_combinatorial_patterns_refused_up_front(cli, cmd: list[str]) -> None:
    cfg = cli.toml("big.toml", BIG)
    rc, out, err = cli(*cmd, "--config", cfg)
    if cmd[0] == "force":  # one pattern needs no enumeration: a correct answer
        assert rc == 0 and "force" in out
        return
    line = err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "125970 candidate patterns" in line and "C(20, 8)" in line
    assert "over the limit of 50000" in line and "[budget] max_patterns" in line


def test_raising_the_budget_key_lets_it_through(cli) -> None:
    cfg = cli.toml("mid.toml", "[unit]\nn_motor_units = 10\n[chain]\nn_units = 5\n"
                   "[budget]\nmax_patterns = 2000\n")  # C(15, 5) = 3003 > 2000
    assert "3003 candidate patterns" in cli.error("patterns", "--config", cfg)
    cfg = cli.toml("mid.toml", "[unit]\nn_motor_units = 10\n[chain]\nn_units = 5\n"
                   "[budget]\nmax_patterns = 4000\n")
    rc, out, _ = cli("patterns", "--config", cfg, "--csv")
    assert rc == 0 and len(out.splitlines()) == 3003 + 1


@pytest.mark.parametrize("t_final", ["1e6", "1e308"])
def test_simulate_long_t_final(cli, t_final: str) -> None:
    line = cli.error("simulate", "--pattern", "4,0,1,3", "--x0", "0.09", "--t-final", t_final,
                     "--out", "o")
    assert "[budget] max_samples" in line and "samples" in line
    assert not Path("o").exists()


def test_simulate_tiny_control_period_and_mass(cli) -> None:
    line = cli.error("simulate", "--switch", "velocity:3,3,3,3/5,1,0,0", "--pattern", "3,3,3,3",
                     "--x0", "0.095", "--t-final", "5", "--control-period", "1e-9", "--out", "o")
    assert "--control-period" in line
    cfg = cli.toml("m.toml", "[plant]\nmass = 1e-12\n")
    line = cli.error("simulate", "--config", cfg, "--pattern", "4,0,1,3", "--x0", "0.09",
                     "--t-final", "100", "--sample-dt", "1", "--out", "o")
    assert "events" in line and "[budget] max_samples" in line  # omega = sqrt(K/m) is huge


def test_baseline_table_points(cli) -> None:
    line = cli.error("baseline", "table", "--points", "1000000000", "--out", "t.npz")
    assert "210 patterns x 1000000000 points" in line and "[budget] max_table_points" in line


def test_horizon_too_long_for_the_search(cli) -> None:
    cfg = cli.toml("h.toml", "[mpc]\nhorizon = 100000\n")
    line = cli.error("mpc", "step", "--config", cfg, "--x0", "0.09")
    assert "horizon 100000 x 210 joint patterns" in line and "max_search_size" in line


# --- silently accepted nonsense -----------------------------------------------------------------
def test_mpc_run_x0_outside_window(cli) -> None:
    line = cli.error("mpc", "run", "--t-final", "0.05", "--x0", "-0.5", "--out", "o")
    assert "--x0 must be a length >= 0" in line  # a negative chain length
    line = cli.error("mpc", "run", "--t-final", "0.05", "--x0", "0.05", "--out", "o")
    assert "--x0 = 0.05 m is outside the position window [0.076, 0.1]" in line
    assert not Path("o").exists()


def test_mpc_run_huge_disturbance(cli) -> None:
    line = cli.error("mpc", "run", "--t-final", "0.05", "--disturbance", "1e308", "--out", "o")
    assert "--disturbance = 1e+308 N" in line and "largest force" in line


def test_force_length_in_millimetres(cli) -> None:
    line = cli.error("force", "--pattern", "4,0,1,3", "--length", "95")
    assert "did you give millimetres? 95 mm = 0.095 m" in line
    assert "beyond any length" in cli.error("force", "--pattern", "4,0,1,3", "--length", "1e308")
    # within ten times the scale but not a possible length: twice the rest length at most
    line = cli.error("force", "--pattern", "4,0,1,3", "--length", "0.5")
    assert "not a possible length of this chain (0 to 0.184 m" in line


def test_baseline_reference_outside_window(cli) -> None:
    line = cli.error("baseline", "run", "--reference", "5")
    assert "--reference = 5 m is beyond any length" in line and "(0 to 0.184 m" in line
    assert "did you" not in line  # neither 5 mm nor 5 cm is a length the chain can have
    line = cli.error("baseline", "run", "--reference", "0.5")
    assert "--reference = 0.5 m is outside the position window [0.076, 0.1]" in line


def test_simulate_huge_x0(cli) -> None:
    line = cli.error("simulate", "--pattern", "4,0,1,3", "--x0", "1e308", "--t-final", "1",
                     "--out", "o")
    assert "--x0 = 1e308 m is beyond any length" in line
    line = cli.error("simulate", "--pattern", "4,0,1,3", "--x0", "0.5", "--t-final", "1",
                     "--out", "o")
    assert "--x0 = 0.5 m is not a possible position" in line


def test_booleans_where_numbers_belong(cli) -> None:
    cfg = cli.toml("b.toml", "[unit]\nstiffness = [true, 105, 105, 105, 105, 105]\n")
    assert "'unit.stiffness[0]' must be a number but is bool" in cli.error(
        "config", "show", "--config", cfg)


def test_empty_solver_and_huge_held(cli) -> None:
    assert "--solver must name a solver" in cli.error("mpc", "step", "--x0", "0.09",
                                                      "--solver", "")
    assert "--held must be a number of steps in [0, 1000000000]" in cli.error(
        "mpc", "step", "--x0", "0.09", "--held", "9223372036854775807")


def test_every_motor_unit_failed_warns(cli) -> None:
    cfg = cli.toml("dead.toml", "[unit]\nfailed = [true, true, true, true, true, true]\n")
    rc, out, err = cli("force", "--config", cfg, "--pattern", "0,0,0,0", "--length", "0.09",
                       "--json")
    assert rc == 0
    assert err.startswith("dma-opt: warning: the chain has no healthy motor unit")
    assert "no healthy motor unit" in json.loads(out)["warnings"][0]


def test_mpc_step_infeasible_exits_nonzero(cli) -> None:
    # 0.1 m at 1 m/s leaves the window in the first step whatever the pattern
    rc, out, err = cli("mpc", "step", "--x0", "0.1", "--v0", "1", "--json")
    assert rc == 1
    assert json.loads(out)["status"] == "infeasible"
    assert err.startswith("dma-opt mpc step: infeasible:") and len(err.splitlines()) == 1


def test_baseline_table_out_is_a_file_name(cli) -> None:
    assert "ending in .npz" in cli.error("baseline", "table", "--out", "DIR")
    Path("D.npz").mkdir()
    assert "is a folder" in cli.error("baseline", "table", "--out", "D.npz")


def test_simulate_out_empty_or_current_folder(cli) -> None:
    args = ["simulate", "--pattern", "4,0,1,3", "--x0", "0.09", "--t-final", "0.1"]
    assert "--out must name an output folder but is empty" in cli.error(*args, "--out", "")
    Path("notes.txt").write_text("mine")
    assert "not a dma_opt output" in cli.error(*args, "--out", ".")
    assert Path("notes.txt").read_text() == "mine"


def test_out_checked_before_the_work(cli, tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")  # a parent that is a file: nothing can be written there
    line = cli.error("mpc", "run", "--t-final", "0.03", "--out", str(tmp_path / "file" / "run"))
    assert "cannot write in" in line


# --- the Python API ----------------------------------------------------------------------------
def test_api_examples() -> None:
    from dma_opt.control.mpc import MPCSettings
    from dma_opt.errors import ParameterError
    from dma_opt.model import enumerate_patterns

    with pytest.raises(ParameterError, match="pullout must be True or False but is 'no'"):
        MPCSettings(pullout="no")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match=r"n_motor_units\[0\] must be an integer"):
        enumerate_patterns([1.5, 2])
    assert enumerate_patterns([1.0, 2]).shape == (6, 2)  # an integral float is a count


def test_config_solver_name_and_boolean_length(cli) -> None:
    from dma_opt.errors import ParameterError
    from dma_opt.model import default_chain

    cfg = cli.toml("s.toml", '[mpc]\nsolver = "nope"\n')
    line = cli.error("config", "show", "--config", cfg)
    assert "'mpc.solver' must be one of search" in line and "'nope'" in line
    with pytest.raises(ParameterError, match="length must be a length in metres but is a boolean"):
        default_chain().force(True, [4, 0, 1, 3])
