"""The composed baseline controller on the exact plant, and the shared trajectory metrics."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from dma_opt.control.baseline import BaselineController, BaselineSettings, design_baseline
from dma_opt.control.feedback import continuous_to_discrete_poles
from dma_opt.control.metrics import trajectory_metrics
from dma_opt.model import default_chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad
from dma_opt.sim.closed_loop import run_closed_loop
from dma_opt.sim.protocol import Controller, Measurement


def _sorted_poles(p):
    p = np.asarray(p, dtype=complex)
    return p[np.lexsort((p.imag, p.real))]


@pytest.mark.parametrize("dob", [False, True])
def test_design_places_the_requested_poles(chain, dob):
    s = BaselineSettings(estimate_disturbance=dob,
                         observer_poles=(-60.0, -70.0, -50.0) if dob else (-60.0, -70.0))
    d = design_baseline(chain, ReturnSpringLoad(), s)
    want_fb = continuous_to_discrete_poles(s.controller_poles, s.control_period)
    want_ob = continuous_to_discrete_poles(s.observer_poles, s.control_period)
    p2 = d.sea.discretize(s.control_period)
    got_fb = np.linalg.eigvals(p2.A - p2.B @ d.feedback.gain)
    got_ob = np.linalg.eigvals(d.model.A - d.observer.gain @ d.model.C)
    np.testing.assert_allclose(_sorted_poles(got_fb), _sorted_poles(want_fb), atol=1e-9)
    np.testing.assert_allclose(_sorted_poles(got_ob), _sorted_poles(want_ob), atol=1e-8)


def test_lqr_kalman_design_is_stable(chain):
    s = BaselineSettings(design="lqr", kalman=True)
    d = design_baseline(chain, ReturnSpringLoad(), s)
    assert np.all(np.abs(d.feedback.poles) < 1) and np.all(np.abs(d.observer.poles) < 1)
    assert d.feedback.method == "lqr" and d.observer.method == "kalman"


def test_follows_the_protocol(chain, table):
    ctl = BaselineController(chain, ReturnSpringLoad(), tables=table)
    assert isinstance(ctl, Controller)
    p = ctl.step(Measurement(t=0.0, position=0.095, velocity=None,
                             commanded=(np.zeros(4, int),), effective=(np.zeros(4, int),)))
    assert p.shape == (4,) and ctl.last_info.pattern == (tuple(p.tolist()),)
    ctl.reset()
    assert ctl.records == []


@pytest.mark.parametrize("method", ["I", "II"])
def test_return_spring_converges_to_a_neighbourhood(chain, table, method):
    load = ReturnSpringLoad()
    ctl = BaselineController(chain, load, BaselineSettings(method=method), tables=table)
    tr = run_closed_loop(chain, load, ctl, 0.095, 0.0, 2.0, sample_dt=2e-3)
    m = trajectory_metrics(tr, 0.090, window=0.5)
    assert m.pullouts == 0
    assert m.position_radius < 2e-3  # quantized: a neighbourhood, not the point
    # the observer, fed the position only, tracks the true velocity at the end
    last = tr.steps[-1]
    assert abs(ctl.last_info.v_hat - last.v) < 5e-3
    # every chosen pattern held at the length it was chosen for
    for s in tr.steps:
        assert chain.ultimate_length(s.commanded[0]) >= s.x - 1e-12


def test_disturbance_pushing_into_class_zero_gives_an_oscillation(chain, table):
    # d = -1.5 N asks the chain to push; a tension-only chain cannot, so on average the mass sits
    # at or below the return-spring equilibrium x_r + d / k_r = 0.085 m (time-averaged balance)
    load = ReturnSpringLoad()
    ctl = BaselineController(chain, load, BaselineSettings(method="II"), tables=table)
    tr = run_closed_loop(chain, load, ctl, 0.095, 0.0, 3.0, disturbance=-1.5, sample_dt=1e-3)
    m = trajectory_metrics(tr, 0.090, window=1.0)
    assert m.offset + 0.090 <= 0.085 + 5e-4
    assert m.limit_cycle_amplitude > 1e-3
    assert m.saturated_fraction > 0.5
    # net force on the mass: the push asked for is above every force a tension-only chain gives
    assert {r.saturated for r in ctl.records} >= {"high"}


def test_antagonistic_pair_converges(chain, table):
    load = AntagonisticLoad()
    ctl = BaselineController((chain, chain), load, BaselineSettings(method="I", reference=0.095),
                             tables=table)
    tr = run_closed_loop((chain, chain), load, ctl, 0.090, 0.0, 2.0, sample_dt=2e-3)
    m = trajectory_metrics(tr, 0.095, window=0.5)
    assert m.position_radius < 1e-3
    assert isinstance(ctl.last_info.pattern, tuple) and len(ctl.last_info.pattern) == 2


@pytest.mark.parametrize(
    "kwargs, match",
    [({"method": "III"}, "method"), ({"controller_poles": (-10.0,)}, "controller_poles"),
     ({"observer_poles": (-50.0, -60.0), "estimate_disturbance": True}, "observer_poles"),
     ({"control_period": 0.0}, "control_period")],
)
def test_bad_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BaselineSettings(**kwargs)


def test_wrong_number_of_chains_raises(chain):
    with pytest.raises(ValueError, match="chain"):
        BaselineController((chain, chain), ReturnSpringLoad())


# --- metrics on synthetic trajectories with known answers ----------------------------------------
def _fake(t, x, v, masks_seq=(), on_time=0.0):
    chain = default_chain()
    return SimpleNamespace(
        t=t, x=x, v=v, load=ReturnSpringLoad(), chains=(chain,),
        command_masks_seq=list(masks_seq),
        solenoid_on_time=lambda c: np.array([[on_time]]),
        steps=[], events_of=lambda kind: [], work_switch=np.zeros_like(t),
    )


def test_metrics_of_a_pure_oscillation():
    w, A = 20.0, 2e-3
    t = np.linspace(0, 5, 50001)
    traj = _fake(t, 0.09 + A * np.cos(w * t), -A * w * np.sin(w * t))
    m = trajectory_metrics(traj, 0.09, window=1.0, omega=w)
    assert m.radius == pytest.approx(A, rel=1e-9)
    assert m.limit_cycle_amplitude == pytest.approx(A, rel=1e-6)
    assert m.settling_time == math.inf
    # window mean of A cos(w t) over [4, 5] s
    assert m.offset == pytest.approx(A * (np.sin(5 * w) - np.sin(4 * w)) / w, abs=1e-7)


def test_settling_time_needs_a_stay_in_the_band_as_long_as_the_window():
    """An oscillation that decays into the band only 0.2 s before the end of a 3 s run has not
    settled by the metrics window (0.75 s); one that is in the band for the whole window has."""
    t = np.linspace(0, 3, 30001)
    tau = 2.8 / np.log(10.0)  # |x - x_ref| = 10 mm exp(-t / tau) enters the 1 mm band at 2.8 s
    x = 0.09 + 0.01 * np.exp(-t / tau)
    m = trajectory_metrics(_fake(t, x, np.gradient(x, t)), 0.09, band=1e-3)
    assert m.window == 0.75 and m.settling_time == math.inf
    tau = 2.0 / np.log(10.0)  # enters at 2.0 s: 1 s in the band, more than the window
    x = 0.09 + 0.01 * np.exp(-t / tau)
    m = trajectory_metrics(_fake(t, x, np.gradient(x, t)), 0.09, band=1e-3)
    assert m.settling_time == pytest.approx(2.0, abs=1e-3)


def test_metrics_settling_time_of_an_exponential():
    t = np.linspace(0, 5, 500001)
    x = 0.09 + 0.01 * np.exp(-t)
    m = trajectory_metrics(_fake(t, x, -0.01 * np.exp(-t)), 0.09, band=1e-3)
    assert m.settling_time == pytest.approx(np.log(10.0), abs=2e-5)
    # the same decay towards an offset point: settles to its own neighbourhood just the same
    m2 = trajectory_metrics(_fake(t, x + 0.004, -0.01 * np.exp(-t)), 0.09, band=1e-3)
    assert m2.settling_time == math.inf
    # window (last quarter, 3.75..5 s) mean of 0.01 exp(-t): 0.01 (e^-3.75 - e^-5) / 1.25
    assert m2.final_centre == pytest.approx(0.094 + 0.01 * (np.exp(-3.75) - np.exp(-5)) / 1.25,
                                            abs=1e-7)
    c = m2.final_centre - 0.094  # window mean of the decaying tail
    assert m2.settling_time_neighbourhood == pytest.approx(-np.log(1e-3 / 0.01 + c / 0.01),
                                                           abs=1e-4)


def test_metrics_count_toggles_and_coil_time():
    t = np.linspace(0, 2, 11)
    a = (np.zeros((4, 6), bool),)
    b = (np.zeros((4, 6), bool),)
    b[0][0, :3] = True
    traj = _fake(t, np.full_like(t, 0.09), np.zeros_like(t), [a, b, a], on_time=0.6)
    m = trajectory_metrics(traj, 0.09, coil_power=2.0)
    assert m.toggles == 6 and m.toggles_per_second == pytest.approx(3.0)
    assert m.energy_electrical == pytest.approx(1.2)
    with pytest.raises(ValueError, match="window"):
        trajectory_metrics(traj, 0.09, window=5.0)


def test_metrics_count_latch_failures_apart_from_pullouts():
    """A pattern commanded beyond its ultimate length fails to latch once and stays out."""
    ch = default_chain(4)
    p = np.array([6, 6, 6, 6])
    # every lobe of [6 6 6 6] reaches its holding force at 95.05 mm (hand: 4 units of one
    # lobe force law); at 97 mm the switch-on completing at t_on = 30 ms overloads all 24
    assert ch.ultimate_length(p) == pytest.approx(0.0950476, abs=1e-6)

    class Hold:
        def reset(self):
            pass

        def step(self, m):
            return p

    # a 50 kg mass barely moves in 30 ms, so the length at the switch is still ~97 mm
    tr = run_closed_loop((ch,), ReturnSpringLoad(mass=50.0), Hold(), 0.097, 0.0, 0.3)
    (ev,) = tr.events_of("latch_failed")
    assert ev.t == pytest.approx(0.03) and ev.x > ch.ultimate_length(p)
    m = trajectory_metrics(tr, 0.09)
    assert m.latch_failures == 1 and m.pullouts == 0
    # still commanded, never latched again (it needs a new rising edge)
    assert list(tr.commanded_counts()[-1]) == [6, 6, 6, 6]
    assert list(tr.effective_counts()[-1]) == [0, 0, 0, 0]


def test_paper_scenario_is_the_papers_start_and_reference() -> None:
    from dma_opt.control.baseline import paper_scenario
    from dma_opt.errors import ParameterError

    assert paper_scenario(1, 0.088) == (0.095, 0.088)  # Figs. 10 and 12: from 95 mm
    assert paper_scenario(2, 0.088) == (0.090, 0.095)  # Fig. 15: from 90 mm to the middle
    with pytest.raises(ParameterError, match="n_chains must be 1 or 2 but is 3"):
        paper_scenario(3, 0.09)
