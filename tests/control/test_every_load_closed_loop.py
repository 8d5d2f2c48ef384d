"""Every load through every controller in the closed-loop harness, and a recorded trajectory
driving ``run_loop`` (a plant that is not the simulator).

Known answers: a baseline step's recorded force is the exact net force ``sum_c sigma_c
F_c(lambda_c(x); p_c)`` of the pattern it commanded at the measured position (the quantizer
protocol on every load); the MPC solves its steps to the gap (falling back, and saying so, where
the lagging solenoids leave no feasible plan), never pulls out and ends within 2 mm of the
reference; the replayed plant gives the controller exactly the recorded measurements, so a
deterministic controller commands again exactly what it commanded on the simulator.
"""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.control.baseline import BaselineController, BaselineSettings
from dma_opt.control.metrics import trajectory_metrics
from dma_opt.control.mpc import HybridMPCOptions, MPCSettings, make_mpc
from dma_opt.control.records import BaselineStepRecord, MPCStepRecord
from dma_opt.model import Chain, UnitParams, default_chain
from dma_opt.model.loads import AntagonisticLoad, HangingLoad, ReturnSpringLoad
from dma_opt.sim import ConstantPattern, Measurement, PlantInterface, run_closed_loop, run_loop

FULL = default_chain()
TWO = default_chain(2)
PAIR = Chain(UnitParams(n_motor_units=3), n_units=2)

# load -> (chains, x0, reference) on the default actuator (baselines) ...
BASE_CASES = {
    "return_spring": ((FULL,), ReturnSpringLoad(), 0.095, 0.090),
    "antagonistic": ((FULL, FULL), AntagonisticLoad(), 0.090, 0.095),
    "hanging": ((FULL,), HangingLoad(), 0.095, 0.090),
}
# ... and on small actuators (MPC: fewer joint patterns keep the test fast)
MPC_CASES = {
    "return_spring": ((TWO,), ReturnSpringLoad(return_length=0.060), 0.047, 0.045),
    "antagonistic": ((PAIR, PAIR), AntagonisticLoad(fixture_distance=0.092), 0.044, 0.046),
    "hanging": ((TWO,), HangingLoad(), 0.048, 0.045),
}


def net_force(chains, load, x, patterns) -> float:
    f = load.form
    return float(sum(s * float(c.force(max(L, 0.0), p))
                     for c, s, L, p in zip(chains, f.sigma, f.chain_lengths(x), patterns,
                                           strict=True)))


@pytest.mark.parametrize("method", ["I", "II"])
@pytest.mark.parametrize("name", list(BASE_CASES))
def test_baseline_runs_on_every_load(name: str, method: str) -> None:
    chains, load, x0, ref = BASE_CASES[name]
    ctl = BaselineController(chains, load, BaselineSettings(method=method, reference=ref))
    traj = run_closed_loop(chains, load, ctl, x0, 0.0, 0.5)
    assert len(traj.steps) == len(ctl.records) == 50
    for step, rec in zip(traj.steps, ctl.records, strict=True):
        assert isinstance(rec, BaselineStepRecord) and step.info is rec
        assert tuple(tuple(c.tolist()) for c in step.commanded) == rec.pattern
        assert rec.force == pytest.approx(net_force(chains, load, step.x, rec.pattern),
                                          abs=1e-9)
        assert rec.error == pytest.approx(rec.force - rec.command, abs=1e-12)
    assert np.abs(traj.energy_balance_error()).max() < 1e-8
    frame = ctl.records.to_frame()
    assert len(frame) == 50 and {"command", "force", "saturated"} <= set(frame.columns)


@pytest.mark.parametrize("name", list(MPC_CASES))
def test_mpc_regulates_every_load(name: str) -> None:
    chains, load, x0, ref = MPC_CASES[name]
    st = MPCSettings(reference=ref, x_min=0.038, x_max=0.052, min_dwell=3)
    ctl = make_mpc(chains, load, st, HybridMPCOptions(solver_options={"grid": (5, 7, 3)}))
    assert ctl.delay_steps == 2  # 30 ms on / 15 ms off at 10 ms
    traj = run_closed_loop(chains, load, ctl, x0, 0.0, 0.6)
    m = trajectory_metrics(traj, ref, window=0.2)
    assert m.pullouts == 0
    assert m.position_radius < 2e-3
    assert all(isinstance(r, MPCStepRecord) for r in ctl.records)
    # a step the delayed solenoids made infeasible (dwell against the derated pull-out) falls back
    # and says so; the others are solved to the gap
    optimal = [r for r in ctl.records if r.status == "optimal"]
    assert len(optimal) >= 0.9 * len(ctl.records)
    assert all(r.fallback.startswith("quantizer (infeasible") for r in ctl.records
               if r.status != "optimal")
    assert max(r.gap for r in optimal) <= st.mip_gap


@pytest.mark.parametrize("name", list(BASE_CASES))
def test_a_constant_pattern_law_on_every_load(name: str) -> None:
    chains, load, x0, _ = BASE_CASES[name]
    pattern = tuple(np.array([3, 3, 3, 3]) for _ in chains)
    law = ConstantPattern(pattern if len(chains) > 1 else pattern[0])
    traj = run_closed_loop(chains, load, law, x0, 0.0, 0.3)
    assert all(np.array_equal(c, p) for s in traj.steps for c, p in zip(s.commanded, pattern,
                                                                       strict=True))


class ReplayPlant:
    """A plant that replays a recorded run: measurements from the log, commands only recorded."""

    def __init__(self, steps) -> None:
        self._steps = list(steps)
        self._k = 0
        self.t = self._steps[0].t
        self.commands: list = []

    def measure(self) -> Measurement:
        s = self._steps[self._k]
        return Measurement(t=s.t, position=s.x, velocity=s.v, commanded=self._commanded(),
                           effective=s.effective)

    def _commanded(self):
        return self._steps[self._k - 1].commanded if self._k > 0 else self._steps[0].effective

    def command(self, patterns, name: str = "pattern"):
        pats = patterns if isinstance(patterns, tuple) else (patterns,)
        self.commands.append(tuple(np.asarray(p) for p in pats))
        return tuple(np.zeros((len(p), 6), dtype=bool) | (np.arange(6) < np.asarray(p)[:, None])
                     for p in pats)

    def advance(self, t: float) -> None:
        if t < self.t - 1e-12:
            raise ValueError("time runs forward")
        while self._k + 1 < len(self._steps) and self._steps[self._k + 1].t <= t + 1e-12:
            self._k += 1
        self.t = t

    def finish(self, steps):
        return steps


def test_a_recorded_trajectory_drives_run_loop() -> None:
    chains, load, x0, ref = BASE_CASES["return_spring"]
    settings = BaselineSettings(method="II", reference=ref)
    sim = run_closed_loop(chains, load, BaselineController(chains, load, settings), x0, 0.0, 0.4)
    plant = ReplayPlant(sim.steps)
    assert isinstance(plant, PlantInterface)
    replayed = run_loop(plant, BaselineController(chains, load, settings), 0.4)
    assert len(replayed) == len(sim.steps) == 40
    for a, b in zip(replayed, sim.steps, strict=True):
        assert a.t == b.t and a.x == b.x
        assert [c.tolist() for c in a.commanded] == [c.tolist() for c in b.commanded]
        assert a.info == b.info  # the same typed record, field by field


@pytest.mark.parametrize("name", list(BASE_CASES))
def test_linear_mpc_regulates_every_load(name: str) -> None:
    """The OSQP peer reads the load only through its form: on every load it regulates to well
    under a millimetre without a pull-out once its delay matches the solenoids' (2 steps), each
    step's QP force lies in that step's input bounds, and its records are typed."""
    from dma_opt.control.linear_mpc import LinearMPC, LinearMPCSettings
    from dma_opt.control.records import LinearMPCStepRecord

    chains, load, x0, ref = BASE_CASES[name]
    ctl = LinearMPC(chains, load, LinearMPCSettings(reference=ref), delay_steps=2)
    traj = run_closed_loop(chains, load, ctl, x0, 0.0, 1.0)
    m = trajectory_metrics(traj, ref, window=0.3)
    assert m.pullouts == 0
    assert m.position_radius < 1e-3
    assert len(ctl.records) == 100
    for step, rec in zip(traj.steps, ctl.records, strict=True):
        assert isinstance(rec, LinearMPCStepRecord) and step.info is rec
        assert rec.status == "solved"
        assert rec.force_lo - 1e-6 <= rec.force <= rec.force_hi + 1e-6
        assert tuple(tuple(c.tolist()) for c in step.commanded) == rec.pattern
    assert {"force", "iterations", "pattern"} <= set(ctl.records.to_frame().columns)
