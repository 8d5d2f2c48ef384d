"""The baseline study's scenarios run and mean what their names say."""

from __future__ import annotations

import pytest

from dma_opt.control.metrics import trajectory_metrics
from dma_opt.studies.paper_baseline import SCENARIOS, run_scenario, scenario_settings


def test_scenario_names_are_unique_and_tuned_rows_differ():
    names = [s.name for s in SCENARIOS]
    assert len(names) == len(set(names))
    tuned = [s for s in SCENARIOS if s.tuned]
    assert tuned and all(scenario_settings(s).estimate_disturbance for s in tuned)
    assert all(scenario_settings(s).tie_tol == 1e-9 for s in SCENARIOS if not s.tuned)


@pytest.mark.parametrize("name", ["p2_return_II", "p2_antag_II"])
def test_two_unit_scenarios_run(name):
    sc = next(s for s in SCENARIOS if s.name == name)
    traj, ctl = run_scenario(sc, t_final=0.5)
    assert traj.chains[0].n_units == 2
    assert len(ctl.records) == 50 and trajectory_metrics(traj, sc.reference).duration == 0.5
    # every commanded pattern held at the length it was chosen at (the quantizer's guarantee)
    for st in traj.steps:
        for chain, lam, p in zip(traj.chains, traj.load.chain_lengths(st.x), st.commanded,
                                 strict=True):
            assert chain.ultimate_length(p) >= lam - 1e-12
