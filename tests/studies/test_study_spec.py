"""Study specs: expansion, seeds from identity, and every bad input named before a run starts."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from dma_opt.errors import ConfigError
from dma_opt.studies.spec import derive_seed, load_spec, spec_from_dict


def test_product_of_axes_scenarios_controllers_repeats(spec_dict):
    # (2 units could not start at x0 = 0.095 m: beyond twice their rest length, refused up front)
    spec_dict["axes"].append({"key": "chain.n_units", "range": [3, 5, 1]})
    spec_dict["scenarios"].append({"name": "other", "x0": 0.094, "reference": 0.091})
    spec_dict["controllers"].append({"name": "mpc", "type": "mpc"})
    spec_dict["study"]["repeats"] = 3
    spec = spec_from_dict(spec_dict)
    runs = spec.runs()
    # 2 stiffnesses x 3 unit counts (range stop included) x 2 scenarios x 2 controllers x 3
    assert spec.n_points == 6 and len(runs) == spec.n_runs == 6 * 2 * 2 * 3
    assert [p["chain.n_units"] for p in spec.points()] == [3, 4, 5, 3, 4, 5]
    assert [p["unit.stiffness"] for p in spec.points()] == [95.0] * 3 + [105.0] * 3
    # the resolved configuration carries the point's values
    r = next(r for r in runs if r.point == {"unit.stiffness": 105.0, "chain.n_units": 4})
    assert r.config["unit"]["stiffness"] == 105.0 and r.config["chain"]["n_units"] == 4
    assert len({r.run_id for r in runs}) == len(runs)


def test_linspace_and_random_axes():
    d = {"key": "unit.stiffness", "linspace": [80, 120, 5]}
    spec = spec_from_dict({**_minimal(), "axes": [d]})
    assert spec.axes[0].values == (80.0, 90.0, 100.0, 110.0, 120.0)
    rnd = {"key": "plant.mass", "random": {"low": 0.4, "high": 0.6, "samples": 4}}
    a = spec_from_dict({**_minimal(seed=3), "axes": [rnd]}).axes[0].values
    b = spec_from_dict({**_minimal(seed=3), "axes": [rnd]}).axes[0].values
    c = spec_from_dict({**_minimal(seed=4), "axes": [rnd]}).axes[0].values
    assert a == b and a != c and len(a) == 4
    assert all(0.4 <= v <= 0.6 for v in a)
    # the sample is numpy's uniform stream seeded from (seed, key), rounded to 12 digits
    rng = np.random.default_rng(derive_seed("axis", 3, "plant.mass"))
    np.testing.assert_allclose(a, rng.uniform(0.4, 0.6, 4), rtol=1e-11)


def _minimal(seed: int = 0) -> dict:
    return {"study": {"name": "m", "seed": seed, "t_final": 0.5},
            "scenarios": [{"name": "s"}], "controllers": [{"name": "b", "type": "baseline"}]}


def test_seed_from_identity_not_order(spec_dict):
    spec_dict["scenarios"].append({"name": "other", "x0": 0.094})
    spec_dict["controllers"].append({"name": "tuned", "type": "baseline",
                                     "settings": {"tie_tol": 0.05}})
    spec_dict["study"]["repeats"] = 2
    a = spec_from_dict(spec_dict).runs()
    rev = copy.deepcopy(spec_dict)
    rev["scenarios"].reverse()
    rev["controllers"].reverse()
    rev["axes"][0]["values"].reverse()
    b = spec_from_dict(rev).runs()
    key = lambda r: (r.controller.name, r.scenario.name, str(r.point), r.repeat)
    assert {key(r): (r.run_id, r.seed) for r in a} == {key(r): (r.run_id, r.seed) for r in b}
    # every controller meets the same seed at the same (point, scenario, repeat); repeats differ
    seeds = {}
    for r in a:
        seeds.setdefault((r.scenario.name, str(r.point), r.repeat), set()).add(r.seed)
    assert all(len(s) == 1 for s in seeds.values())
    assert len({next(iter(s)) for s in seeds.values()}) == len(seeds)


def test_run_id_changes_with_what_determines_the_result(spec_dict):
    a = {r.point["unit.stiffness"]: r.run_id for r in spec_from_dict(spec_dict).runs()}
    spec_dict["study"]["t_final"] = 0.6
    b = {r.point["unit.stiffness"]: r.run_id for r in spec_from_dict(spec_dict).runs()}
    assert set(a.values()).isdisjoint(b.values())
    spec_dict["study"]["t_final"] = 0.5
    spec_dict["study"]["description"] = "words do not change results"
    c = {r.point["unit.stiffness"]: r.run_id for r in spec_from_dict(spec_dict).runs()}
    assert a == c


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda d: d.update(extra=1), "unknown table or key 'extra'"),
    (lambda d: d["study"].update(t_end=1), "unknown key 'study.t_end'"),
    (lambda d: d["axes"].append({"key": "unit.stifness", "values": [1.0]}),
     "'unit.stifness' is not a configuration key"),
    (lambda d: d["axes"].append({"key": "motor.k", "values": [1.0]}), "no table 'motor'"),
    (lambda d: d["axes"].append({"key": "scenario.colour", "values": [1]}),
     "'scenario.colour' is not a scenario field"),
    (lambda d: d["axes"].append({"key": "plant.mass", "values": []}), "axis 'plant.mass'"),
    (lambda d: d["axes"].append({"key": "plant.mass", "linspace": [0.4, 0.6, 0]}),
     "axis 'plant.mass'"),
    (lambda d: d["axes"].append({"key": "plant.mass", "values": [0.5], "range": [1, 2, 1]}),
     "exactly one of"),
    (lambda d: d["axes"][0].update(values=[105.0, -5.0]), "stiffness"),
    (lambda d: d["axes"].append({"key": "chain.n_units", "values": [4, 0]}), "chain.n_units"),
    (lambda d: d["scenarios"][0].update(failures=[{"time": 0.1, "chain": 0, "unit": 1,
                                                    "motor_unit": 6}]),
     "failures[0].motor_unit' = 6"),
    (lambda d: d["scenarios"][0].update(failures=[{"time": 0.1, "chain": 1, "unit": 1,
                                                    "motor_unit": 0}]), "failures[0].chain"),
    (lambda d: d["scenarios"][0].update(failed_count=25), "failed_count' = 25"),
    (lambda d: d["scenarios"][0].update(reference=0.2), "reference' = 0.2"),
    (lambda d: d["scenarios"][0].update(x0=95.0),
     ("x0' = 95 m is not a possible position: every chain length must lie between 0 and 2 x "
      "its rest length, so x in [0, 0.184] m; did you give millimetres? 95 mm = 0.095 m")),
    (lambda d: d["scenarios"][0].update(reference=90.0), "did you give millimetres? 90 mm"),
    (lambda d: d["scenarios"][0].update(v0=80.0), "v0' = 80"),
    (lambda d: d["scenarios"][0].update(speed=1.0), "unknown key 'scenarios[0].speed'"),
    (lambda d: d["scenarios"][0].update(stiffness_spread=-0.1), "stiffness_spread"),
    (lambda d: d["controllers"].append({"name": "x", "type": "pid"}), "type = 'pid'"),
    (lambda d: d["controllers"][0].update(settings={"methd": "II"}), "'settings.methd'"),
    (lambda d: d["controllers"][0].update(settings={"method": "III"}), "method"),
    (lambda d: d["controllers"][0].update(settings={"reference": 0.09}), "settings.reference"),
    (lambda d: d["controllers"].append({"name": "m", "type": "mpc",
                                        "options": {"margin": 0.1}}), "'options.margin'"),
    (lambda d: d["controllers"].append({"name": "m", "type": "mpc",
                                        "settings": {"horizon": 0}}), "horizon"),
    (lambda d: d["controllers"].append({"name": "baseline", "type": "baseline"}), "unique"),
    (lambda d: d.pop("scenarios"), "[[scenarios]]"),
    (lambda d: d["config"].update(unit={"n_motor_units": 0}), "n_motor_units"),
    (lambda d: d["config"].update(budget={"max_patern": 5}), "max_patern"),
    (lambda d: d["config"].update(budget={"memory_gib": -1.0}), "budget.memory_gib"),
    (lambda d: d["config"].update(budget={"max_patterns": True}), "max_patterns"),
    (lambda d: d["config"].update(budget=5), "[config.budget] must be a table"),
])
def test_bad_spec_names_the_key(spec_dict, edit, needle):
    edit(spec_dict)
    with pytest.raises(ConfigError) as exc:
        spec_from_dict(spec_dict, "spec.toml")
    assert needle in str(exc.value)
    assert "spec.toml" in str(exc.value)


def test_scenario_axis_is_validated_per_point(spec_dict):
    spec_dict["axes"].append({"key": "scenario.failed_count", "values": [0, 30]})
    with pytest.raises(ConfigError, match="failed_count' = 30"):
        spec_from_dict(spec_dict, "spec.toml")
    spec_dict["axes"][-1]["values"] = [0, 2]
    runs = spec_from_dict(spec_dict).runs()
    assert sorted({r.scenario.failed_count for r in runs}) == [0, 2]


def test_load_spec_file_and_base_config(tmp_path):
    (tmp_path / "base.toml").write_text("[plant]\nmass = 0.7\n")
    (tmp_path / "s.toml").write_text(
        '[study]\nname = "f"\nt_final = 0.5\n[config]\nfile = "base.toml"\n'
        '[config.unit]\nstiffness = 90.0\n[[scenarios]]\nname = "s"\n'
        '[[controllers]]\nname = "b"\ntype = "baseline"\n')
    spec = load_spec(tmp_path / "s.toml")
    (r,) = spec.runs()
    assert r.config["plant"]["mass"] == 0.7 and r.config["unit"]["stiffness"] == 90.0
    assert "name = \"f\"" in spec.text
    with pytest.raises(ConfigError, match="does not exist"):
        load_spec(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("[study\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_spec(tmp_path / "bad.toml")


def test_linked_keys_move_with_their_axis():
    d = {**_minimal(), "axes": [
        {"key": "chain.n_units", "values": [3, 4],
         "with": {"scenario.reference": [0.0675, 0.090], "mpc.x_min": [0.057, 0.076],
                  "mpc.x_max": [0.075, 0.100]}},
        {"key": "plant.mass", "values": [0.4, 0.5]}]}
    spec = spec_from_dict(d)
    runs = spec.runs()
    assert len(runs) == 4
    for r in runs:
        n = r.point["chain.n_units"]
        assert r.scenario.reference == {3: 0.0675, 4: 0.090}[n]
        assert r.config["mpc"]["x_min"] == {3: 0.057, 4: 0.076}[n]
    bad = copy.deepcopy(d)
    bad["axes"][0]["with"]["mpc.x_max"] = [0.075]
    with pytest.raises(ConfigError, match="one value per value of 'chain.n_units'"):
        spec_from_dict(bad)
    bad = copy.deepcopy(d)
    bad["axes"][1]["key"] = "mpc.x_min"
    with pytest.raises(ConfigError, match="mpc.x_min appear"):
        spec_from_dict(bad)
    bad = copy.deepcopy(d)
    bad["axes"][0]["with"]["unit.colour"] = [1, 2]
    with pytest.raises(ConfigError, match="'unit.colour' is not a configuration key"):
        spec_from_dict(bad)


def test_config_budget_is_read_like_a_configuration_file_and_in_force_for_the_runs(tmp_path):
    from dma_opt import budget
    from dma_opt.studies.engine import execute_run

    base = {"study": {"name": "b", "t_final": 0.1, "window": 0.05, "steps": False},
            "config": {"mpc": {"horizon": 2}, "budget": {"max_search_size": 100}},
            "scenarios": [{"name": "s", "x0": 0.095, "reference": 0.090}],
            "controllers": [{"name": "mpc", "type": "mpc"}]}
    # what the configuration refuses when it is read, the spec refuses before any run: the
    # search is horizon 2 x 210 joint patterns = 420 > 100
    with pytest.raises(ConfigError, match=r"2 x 210 joint patterns = 420.*max_search_size"):
        spec_from_dict(copy.deepcopy(base), "spec.toml")
    # what only a run meets is refused in the run, recorded as its error naming the key: the
    # baseline's Method II table is 210 patterns x 1000 points
    base["config"]["budget"] = {"max_table_points": 209_999}
    base["controllers"] = [{"name": "baseline", "type": "baseline"}]
    (run,) = spec_from_dict(copy.deepcopy(base), "spec.toml").runs()
    assert run.config["budget"]["max_table_points"] == 209_999
    r = execute_run(run, cache={})
    assert r.row["status"] == "error" and "BudgetError" in r.row["error"]
    assert "210 patterns x 1000 points = 210000" in r.row["error"]
    assert "max_table_points" in r.row["error"]
    assert budget.current() == budget.Budget()  # in force for the run only
    # the same limit from a configuration file's [budget] table: the same run
    (tmp_path / "base.toml").write_text("[budget]\nmax_table_points = 209999\n")
    d = copy.deepcopy(base)
    d["config"] = {"file": "base.toml", "mpc": {"horizon": 2}}
    (run_f,) = spec_from_dict(d, "spec.toml", base_dir=tmp_path).runs()
    assert run_f.config == run.config and run_f.run_id == run.run_id
    # a budget key is a configuration value an axis can sweep: at the limit the run goes through
    d = copy.deepcopy(base)
    d["axes"] = [{"key": "budget.max_table_points", "values": [209_999, 210_000]}]
    runs = spec_from_dict(d).runs()
    assert [execute_run(r, cache={}).row["status"] for r in runs] == ["error", "ok"]
