"""Motor units the plant dropped (latch failure, pull-out) are re-fired by the MPC.

A dropped motor unit stays inactive while its command stays on (it needs a new rising edge).
Known answers: with the command held past the switch-on delay, a unit whose effective count is
below its command is commanded off at that step (and only then); a switch still in flight is
not taken for a drop; and the co-design point that ended 2.3 mm off the reference because of
exactly this (k = 130 N/m, 4 units: 18 latch failures, the MPC believing 4 more motor units on
than the plant had) now ends within 0.5 mm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dma_opt.control.mpc import HybridMPCOptions, MPCSettings, make_mpc
from dma_opt.model import default_chain
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.sim import Measurement

ROOT = Path(__file__).resolve().parents[3]


def _controller():
    ch, load = default_chain(2), ReturnSpringLoad(return_length=0.060)
    st = MPCSettings(reference=0.045, x_min=0.038, x_max=0.052, horizon=5, min_dwell=3)
    return make_mpc((ch,), load, st, HybridMPCOptions(solver_options={"grid": (5, 5, 3)}))


def _hold(ctl, steps: int, effective=None):
    """Step the controller at rest at the reference, the plant having what it commanded (or
    ``effective``); returns the last command and record."""
    pat = None
    for k in range(steps):
        prev = ctl._previous if ctl._previous is not None else (np.zeros(2, dtype=np.int64),)
        eff = prev if effective is None else effective
        m = Measurement(t=0.01 * (len(ctl.records)), position=0.045, velocity=0.0,
                        commanded=prev, effective=eff)
        pat = ctl.step(m)
    return np.asarray(pat), ctl.records[-1]


def test_a_dropped_unit_is_commanded_off_once_the_switch_on_is_over() -> None:
    ctl = _controller()
    assert ctl.delay_steps == 2
    pat, rec = _hold(ctl, 12)
    assert rec.rearmed == 0 and pat.sum() > 0
    ctl._held = ctl.delay_steps + 2  # the pattern held past the switch-on delay
    unit = int(np.argmax(pat))
    dropped = pat.copy()
    dropped[unit] -= 1  # one motor unit of that unit dropped out
    new, rec = _hold(ctl, 1, effective=(dropped,))
    assert rec.rearmed == 1
    assert new[unit] == 0  # off now: the next command on it is a new rising edge
    assert ctl._held == 1


def test_a_switch_in_flight_is_not_a_drop() -> None:
    ctl = _controller()
    pat, _ = _hold(ctl, 12)
    ctl._held = ctl.delay_steps + 1  # as if the pattern had just changed
    lower = np.maximum(pat - 1, 0)
    _, rec = _hold(ctl, 1, effective=(lower,))
    assert rec.rearmed == 0


@pytest.mark.slow
def test_the_codesign_point_that_lost_motor_units_reaches_the_reference() -> None:
    from dma_opt.studies import engine
    from dma_opt.studies.spec import load_spec

    spec = load_spec(ROOT / "results" / "studies" / "codesign" / "spec.toml")
    (run,) = [r for r in spec.runs() if r.controller.type == "mpc"
              and r.point["unit.stiffness"] == 130 and r.point["chain.n_units"] == 4
              and r.scenario.name == "step"]
    res = engine.execute_run(run)
    assert res.row["status"] == "ok"
    assert res.row["latch_failures"] >= 1  # the drop-outs still happen ...
    assert abs(res.row["offset"]) < 0.5e-3  # ... but no longer leave the mass 2.3 mm off


_DEAD_UNIT_SPEC = """
[study]
name = "dead-unit"
t_final = 3.0
window = 0.75
metrics = ["radius", "toggles_per_second"]

[config.mpc]
horizon = 10

[[scenarios]]
name = "step"
x0 = 0.095
reference = 0.090
failures = [{time = 0.0, chain = 0, unit = 0, motor_unit = 0},
            {time = 0.0, chain = 0, unit = 0, motor_unit = 1},
            {time = 0.0, chain = 0, unit = 0, motor_unit = 2},
            {time = 0.0, chain = 0, unit = 0, motor_unit = 3},
            {time = 0.0, chain = 0, unit = 0, motor_unit = 4},
            {time = 0.0, chain = 0, unit = 0, motor_unit = 5}]

[[controllers]]
name = "MPC"
type = "mpc"
"""


def _dead_unit_run(tmp_path: Path):
    from dma_opt.studies import engine
    from dma_opt.studies.spec import load_spec

    f = tmp_path / "spec.toml"
    f.write_text(_DEAD_UNIT_SPEC)
    (run,) = load_spec(f).runs()
    res = engine.execute_run(run)
    assert res.row["status"] == "ok", res.row["error"]
    return res


@pytest.mark.slow
def test_a_unit_that_never_responds_is_re_fired_on_a_doubling_back_off(tmp_path: Path) -> None:
    """Unit 0 has all six motor units failed and the MPC is not told: every command on it is
    short.  Re-fires then follow the back-off (a first one, then waits of 0.25, 0.5, 1, 2 s
    after each failed re-fire): at most 1 + 4 re-fire steps in 3 s, each step re-firing one
    unit; without the back-off the unit was re-fired every few steps."""
    from dma_opt.control.mpc import controller as C

    res = _dead_unit_run(tmp_path)
    steps = res.steps
    dt = 0.01
    base = round(C.REARM_BACKOFF_S / dt)
    fires = steps.index[steps["rearmed"] > 0].to_numpy()
    assert 1 <= len(fires) <= 5
    assert (steps.loc[fires, "rearmed"] == 1).all()
    # the gaps between re-fires grow at least as the back-off schedule: base, 2 base, 4 base
    gaps = np.diff(fires)
    for i, g in enumerate(gaps):
        assert g >= base * 2**i, (fires, base)
