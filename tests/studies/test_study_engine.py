"""One run of a study equals the same closed loop built by hand; failures, spread and errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dma_opt.config import config_from_dict
from dma_opt.control.baseline import BaselineController, BaselineSettings
from dma_opt.control.metrics import trajectory_metrics
from dma_opt.sim import run_closed_loop
from dma_opt.sim.plant import Plant
from dma_opt.studies import controllers as ctl_mod
from dma_opt.studies.engine import _StudyPlant, execute_run, plan_chunks, run_study
from dma_opt.studies.spec import spec_from_dict


def test_baseline_run_equals_the_hand_built_loop(spec_dict):
    spec_dict["controllers"][0]["settings"] = {"tie_tol": 0.05}
    spec_dict["scenarios"][0]["disturbance"] = 0.3
    run = spec_from_dict(spec_dict).runs()[1]  # stiffness 105: the default actuator
    res = execute_run(run, cache={})
    assert res.row["status"] == "ok", res.row["error"]
    cfg = config_from_dict({})
    ctl = BaselineController(cfg.chain(), cfg.load(), BaselineSettings(reference=0.090,
                                                                       tie_tol=0.05))
    traj = run_closed_loop(cfg.chain(), cfg.load(), ctl, 0.095, 0.0, 0.5, disturbance=0.3,
                           sample_dt=1e-3)
    m = trajectory_metrics(traj, 0.090, window=0.2).to_dict()
    for k, v in m.items():  # bit for bit (nan where the metric is undefined)
        assert res.row[k] == v or (math.isnan(v) and math.isnan(res.row[k])), k
    assert res.row["steps"] == 50
    # the run's own resource use: CPU time, minor page faults, preemptions (this process's)
    assert 0 < res.row["cpu_s"] < 60 and res.row["page_faults"] >= 0
    assert res.row["preempted"] >= 0 and float(res.row["preempted"]).is_integer()
    steps = res.steps
    assert len(steps) == 50 and list(steps["t"]) == [s.t for s in traj.steps]
    assert list(steps["level"]) == [int(np.sum(s.commanded[0])) for s in traj.steps]


def test_mpc_run_equals_the_hand_built_loop(spec_dict):
    from dma_opt.control.mpc import make_mpc

    spec_dict["controllers"] = [{"name": "mpc", "type": "mpc", "settings": {"r_toggle": 0.05}}]
    run = spec_from_dict(spec_dict).runs()[1]
    res = execute_run(run, cache={})
    assert res.row["status"] == "ok", res.row["error"]
    cfg = config_from_dict({"mpc": {"horizon": 2, "r_toggle": 0.05}})
    import dataclasses

    from dma_opt.control.mpc import HybridMPCOptions

    s = dataclasses.replace(cfg.mpc, reference=0.090)
    # a study's MPC builds a missing tail table inside the solve that needs it (reproducible)
    ctl = make_mpc(cfg.chains(), cfg.load(), s,
                   HybridMPCOptions(solver_options={"tail_background": False}))
    assert ctl.solver.tail_background is False
    assert make_mpc(cfg.chains(), cfg.load(), s).solver.tail_background is True  # a device's
    study_ctl = ctl_mod.build_controller(run.controller, cfg, run.scenario, cfg.chains(),
                                         cfg.load(), {})
    assert study_ctl.solver.tail_background is False
    traj = run_closed_loop(cfg.chain(), cfg.load(), ctl, 0.095, 0.0, 0.5, sample_dt=1e-3)
    m = trajectory_metrics(traj, 0.090, window=0.2)
    assert res.row["radius"] == m.radius and res.row["toggles"] == m.toggles
    assert res.row["coil_on_time"] == m.coil_on_time
    assert res.row["optimal_fraction"] == 1.0 and res.row["fallbacks"] == 0
    assert res.steps["status"].eq("optimal").all()
    assert list(res.steps["nodes"]) == [r.nodes for r in ctl.records]


def test_failed_motor_unit_never_energises_after_its_time():
    cfg = config_from_dict({})
    plant = Plant(cfg.chain(), cfg.load(), 0.095, 0.0)
    sp = _StudyPlant(plant, [(0.05, 0, 1, 2)], 0.0, np.random.default_rng(0))
    full = np.array([6, 6, 6, 6])
    masks = sp.command(full)
    assert masks[0].sum(axis=1).tolist() == [6, 6, 6, 6]  # before the failure
    sp.advance(0.05)
    masks = sp.command(full)
    # unit 1 keeps its 5 healthy motor units; motor unit 2 is off
    assert masks[0].sum(axis=1).tolist() == [6, 5, 6, 6] and not masks[0][1, 2]
    masks = sp.command(np.array([3, 6, 0, 0]))
    assert masks[0].sum(axis=1).tolist() == [3, 5, 0, 0] and not masks[0][1, 2]
    broken = sp.broken_chains(1)[0]
    assert broken.units[1].n_healthy == 5 and broken.units[0].n_healthy == 6


def test_position_noise_is_seeded():
    cfg = config_from_dict({})
    a = _StudyPlant(Plant(cfg.chain(), cfg.load(), 0.095, 0.0), [], 1e-4,
                    np.random.default_rng(5))
    z = np.random.default_rng(5).standard_normal(2)
    assert a.measure().position == pytest.approx(0.095 + 1e-4 * z[0], abs=1e-15)
    assert a.measure().position == pytest.approx(0.095 + 1e-4 * z[1], abs=1e-15)


def test_spread_and_failures_same_for_every_controller(spec_dict):
    spec_dict["scenarios"][0].update(failed_count=2, failure_time=0.2, stiffness_spread=0.05)
    spec_dict["controllers"].append({"name": "tuned", "type": "baseline",
                                     "settings": {"tie_tol": 0.05}})
    spec_dict["study"]["repeats"] = 2
    spec_dict["axes"][0]["values"] = [105.0]
    runs = spec_from_dict(spec_dict).runs()
    rows = [execute_run(r, cache={}).row for r in runs]
    assert all(r["status"] == "ok" for r in rows), [r["error"] for r in rows]
    by = {(r["controller"], r["repeat"]): r for r in rows}
    for rep in (0, 1):
        assert by[("baseline", rep)]["failures"] == by[("tuned", rep)]["failures"]
    assert by[("baseline", 0)]["failures"] != by[("baseline", 1)]["failures"]
    f = json.loads(by[("baseline", 0)]["failures"])
    assert len(f) == 2 and all(x[0] == 0.2 for x in f)


def test_failing_run_is_recorded_and_the_study_goes_on(spec_dict, tmp_path, monkeypatch):
    class Boom:
        def reset(self):
            pass

        def step(self, m):
            if m.t > 0.1:
                raise RuntimeError("controller exploded")
            return np.zeros(4, dtype=int)

    monkeypatch.setitem(ctl_mod.CONTROLLER_TYPES, "boom", ctl_mod.ControllerType(
        "boom", "test", lambda *a: None, lambda *a: Boom()))
    spec_dict["controllers"].append({"name": "boom", "type": "boom"})
    out = run_study(spec_from_dict(spec_dict), tmp_path / "s", engine="serial", progress=False)
    assert out.n_runs == 4 and out.n_failed == 2
    import pandas as pd
    df = pd.read_parquet(tmp_path / "s" / "runs.parquet")
    bad = df[df.controller == "boom"]
    assert (bad.status == "error").all()
    assert bad.error.str.contains("RuntimeError: controller exploded").all()
    assert (df[df.controller == "baseline"].status == "ok").all()
    # a failed run counts as finished; --retry-failed runs it again
    again = run_study(spec_from_dict(spec_dict), tmp_path / "s", engine="serial", progress=False)
    assert again.n_run == 0 and again.n_skipped == 4
    retry = run_study(spec_from_dict(spec_dict), tmp_path / "s", engine="serial", progress=False,
                      retry_failed=True)
    assert retry.n_run == 2


def test_chunks_keep_table_groups_together(spec_dict):
    spec_dict["scenarios"].append({"name": "b", "x0": 0.094})
    spec_dict["scenarios"].append({"name": "c", "x0": 0.093, "reference": 0.091})
    spec_dict["study"]["repeats"] = 2
    runs = spec_from_dict(spec_dict).runs()  # 2 points x 3 scenarios x 2 repeats
    chunks = plan_chunks(runs, workers=1, per_worker=1)
    assert sorted(r.run_id for c in chunks for r in c) == sorted(r.run_id for r in runs)
    assert all(len({r.group for r in c}) == 1 for c in chunks)
    # per point: reference 0.090 (scenarios step, b; 4 runs) and 0.091 (c; 2 runs)
    assert sorted(len(c) for c in chunks) == [2, 2, 4, 4]
    small = plan_chunks(runs, workers=2, per_worker=2)  # at most ceil(12 / 4) = 3 per chunk
    assert max(len(c) for c in small) == 3


def test_chunks_shrink_to_single_runs_at_the_end():
    from types import SimpleNamespace

    runs = [SimpleNamespace(group="g", run_id=str(i)) for i in range(200)]
    chunks = plan_chunks(runs, workers=2, per_worker=4)
    # guided: min(4, ceil(remaining / 8)) runs per task: 4 while at least 25 remain (44 tasks,
    # 24 left), then 3 (at 24, 21, 18 remaining), 2 (at 15, 13, 11, 9) and 1 (the last 7)
    sizes = [len(c) for c in chunks]
    assert sum(sizes) == 200 and [r.run_id for c in chunks for r in c] == [str(i) for i in range(200)]
    assert sizes == [4] * 44 + [3, 3, 3] + [2] * 4 + [1] * 7


def test_mpc_tables_loaded_once_per_group(spec_dict):
    spec_dict["axes"] = []
    spec_dict["config"]["mpc"]["horizon"] = 3
    spec_dict["config"]["mpc"]["q_v"] = 1.25  # a settings value no other test builds tables for
    spec_dict["scenarios"].append({"name": "b", "x0": 0.094})
    spec_dict["scenarios"].append({"name": "c", "x0": 0.093, "disturbance": 0.2})
    spec_dict["controllers"] = [{"name": "mpc", "type": "mpc"}]
    built = []
    orig = ctl_mod.build_controller

    def spy(*a, **k):
        built.append(orig(*a, **k))
        return built[-1]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ctl_mod, "build_controller", spy)
        rows = [execute_run(r).row for r in spec_from_dict(spec_dict).runs()]
    assert all(r["status"] == "ok" for r in rows)
    # the second method: the tables each run's own solver holds at the end (its cut table, and
    # a tail table per disturbance bin its estimate visited), new ones counted against the
    # runs before (one actuator and settings, so equal keys are the same shared table)
    seen: set = set()
    expected = []
    for ctl in built:
        solver = ctl.solver
        keys = ({("cut", k) for k in solver._cut_tables}
                | {("tail", k) for k in solver._tails})
        expected.append(float(len(keys - seen)))
        seen |= keys
    assert [r["tables_loaded"] for r in rows] == expected
    # one cut table and the tail table of the disturbance bin at 0 N for the first run, none
    # for the second (same bins), and the bins the third's estimate of its 0.2 N went through
    assert expected[:2] == [2.0, 0.0] and expected[2] >= 1.0


def test_linear_mpc_peer_run_equals_the_hand_built_loop(spec_dict):
    from dma_opt.control.linear_mpc import LinearMPC, LinearMPCSettings
    from dma_opt.control.mpc.controller import delay_steps_for

    spec_dict["controllers"] = [{"name": "peer", "type": "linear_mpc",
                                 "settings": {"r_du": 2.0}, "options": {"tie_tol": 0.02}}]
    run = spec_from_dict(spec_dict).runs()[1]
    res = execute_run(run, cache={})
    assert res.row["status"] == "ok", res.row["error"]
    cfg = config_from_dict({"mpc": {"horizon": 2}})
    ctl = LinearMPC(cfg.chain(), cfg.load(), LinearMPCSettings(horizon=2, r_du=2.0,
                                                                reference=0.090),
                    tie_tol=0.02, delay_steps=delay_steps_for(0.030, 0.015, 0.01))
    traj = run_closed_loop(cfg.chain(), cfg.load(), ctl, 0.095, 0.0, 0.5, sample_dt=1e-3)
    m = trajectory_metrics(traj, 0.090, window=0.2)
    assert res.row["radius"] == m.radius and res.row["toggles"] == m.toggles


def test_linear_mpc_peer_bad_settings(spec_dict):
    from dma_opt.errors import ConfigError

    spec_dict["controllers"] = [{"name": "peer", "type": "linear_mpc",
                                 "settings": {"q_z": 1.0}}]
    with pytest.raises(ConfigError, match="'settings.q_z' of a linear_mpc"):
        spec_from_dict(spec_dict, "spec.toml")
    spec_dict["controllers"] = [{"name": "peer", "type": "linear_mpc",
                                 "options": {"fallback": "all_off"}}]
    with pytest.raises(ConfigError, match="'options.fallback' of a linear_mpc"):
        spec_from_dict(spec_dict, "spec.toml")


def test_cpu_time_of_a_run_is_the_processes_cpu_over_it(monkeypatch, spec_dict):
    """cpu_s, page_faults and preempted are differences of getrusage taken around the run."""
    import resource
    from types import SimpleNamespace

    from dma_opt.studies import engine

    marks = iter([SimpleNamespace(ru_utime=1.0, ru_stime=0.5, ru_minflt=100, ru_nivcsw=7),
                  SimpleNamespace(ru_utime=1.25, ru_stime=0.75, ru_minflt=140, ru_nivcsw=10)])
    monkeypatch.setattr(resource, "getrusage", lambda who: next(marks))
    res = engine.execute_run(spec_from_dict(spec_dict).runs()[0], cache={})
    assert res.row["status"] == "ok", res.row["error"]
    assert (res.row["cpu_s"], res.row["page_faults"], res.row["preempted"]) == (0.5, 40.0, 3.0)
