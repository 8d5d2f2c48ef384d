r"""The hybrid MPC controller: the canonical problem solved at every control instant.

:class:`HybridMPC` follows the controller protocol (``reset()``, ``step(measurement) ->
pattern``).  At each instant ``t_k``:

1. **Estimate.**  The position is measured; the velocity is measured or estimated, and a constant
   disturbance ``d`` is estimated (offset-free MPC) by a current-form observer on the augmented
   state ``z = (x, v, d)`` that predicts with the exact prediction model and the pattern the plant
   actually had (``measurement.effective``):

   .. math::
       \hat z^-_{k} = (f(\hat x_{k-1}, \hat v_{k-1}; p^{eff}, \hat d), \hat d),\qquad
       \hat z_k = \hat z^-_k + M (y_k - C \hat z^-_k),

   with ``M`` placed on the linearisation (stiffness ``k_s + K_chain/2``), ``C`` the measured
   components (position, or position and velocity).
2. **Delay compensation** (``delay_steps = n > 0``): the solenoids act late, so the state is
   predicted ``n`` steps ahead with the commands already issued (a FIFO of the last ``n``
   commands), and the problem is solved from there: the pattern commanded now is the one that acts
   ``n`` steps later.  With a loop latency ``tau`` (``options.latency``: the pattern computed from
   the measurement at ``t_k`` reaches the plant at ``t_k + tau``, as on a device), every pattern
   acts ``tau`` later still: the state is predicted ``tau`` with the pattern acting now, then
   the ``n`` steps, to ``t_{k+n} + tau``, where the plan's first pattern starts.
3. **Solve** the canonical problem (:mod:`dma_opt.control.mpc.problem`) from that state with the
   disturbance estimate, the reference over the horizon (a number or a function of time), the
   previous command and how long it has been held (the minimum dwell), warm-started from the
   previous plan shifted by one step (its last pattern repeated).
4. **Deadline mode** (``settings.time_limit``): the solver returns the best plan found with its
   gap.  When it has no plan at all (``time_limit`` or ``node_limit`` before a first incumbent,
   or the problem is infeasible, e.g. a disturbance pushed the state out of the bounds), the
   controller falls back to the Method II quantizer of a PD force law (``fallback="quantizer"``)
   or commands the all-off pattern (``fallback="all_off"``), and records it.  Neither fallback
   respects the minimum dwell or the controller's pull-out margin: the quantizer only avoids
   pull-out of the *nominal* (not derated) chain at ``max(x, x + dt v)``, and all-off is a change
   of pattern whatever the dwell counter says.  The time limit is soft: the search reads the
   clock between node expansions and does not interrupt its setup; everything that can be built
   ahead (kernel warm-up, cut tables of the known reference levels) is built by the constructor
   and :meth:`HybridMPC.set_chains`, so even the first step keeps to the limit.
5. Apply the first pattern, ordered to toggle the fewest solenoids from the previous one.

Dropped motor units: a motor unit that drops out (a latch failure, when its switch completes with
the lobe above its holding force, or a pull-out) stays inactive while its command stays on and
latches again only on a new rising edge.  When the measurement gives the effective pattern (the
simulator does) and the command has been held past the switch-on delay, a unit with fewer
effective than commanded motor units is taken at its effective count for the problem and the
commands in flight, and is commanded off at that step against the plan (recorded as
``rearmed``), so that the plan's next command on it re-fires it.  Without this the controller
kept commanding motor units the plant did not have (the co-design study's 2.3 mm offset at
130 N/m with four units).  A re-fire that does not restore the unit (it is short again once the
new command has been held past the delay: a failed motor unit the controller was not told of)
starts a back-off: that unit is not commanded off again for :data:`REARM_BACKOFF_S` (0.25 s),
doubling after every further failed re-fire up to :data:`REARM_BACKOFF_MAX_S` (4 s), and reset
when the unit reaches a command at least as high as the one it failed at.  Without the back-off
each failed motor unit was switched off and on every few steps (the robustness study: 158 toggles/s with two failed of 24, against 49
with none).  A device without sensing gives no effective pattern, and then nothing is detected.

Failed motor units: :meth:`HybridMPC.set_chains` rebuilds the model and the solver with what is
left (the pattern sets exclude failed motor units, so a failed one is never commanded).

Every step appends a typed record (:class:`~dma_opt.control.records.MPCStepRecord`) to
:attr:`HybridMPC.records` (and sets ``last_info``): solve time, status, objective, bound, gap,
nodes, the estimate, the fallback used; ``records.to_frame()`` makes it a table.  How the
controller runs (solver, control period, estimation, delay compensation, fallback) is one frozen
:class:`HybridMPCOptions`; :func:`make_mpc` sets the delay compensation from a plant's solenoid
times (:func:`delay_steps_for`).
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from dma_opt.control.records import MPCStepRecord, StepRecords, pattern_tuple
from dma_opt.errors import ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load, as_chains
from dma_opt.model.prediction import PredictionModel
from dma_opt.sim.protocol import SWITCH_OFF_TIME, SWITCH_ON_TIME, Measurement

from .problem import HELD_LONG, MPCProblem, MPCResult, MPCSettings

#: After a re-fire of a dropped unit fails (it is short again), the unit is not commanded off
#: again for this long (s); the wait doubles after each further failure up to
#: :data:`REARM_BACKOFF_MAX_S` and resets when the unit reaches a count as high as the one it
#: failed at.
REARM_BACKOFF_S = 0.25
#: The longest wait between two re-fires of a unit that does not respond (s).
REARM_BACKOFF_MAX_S = 4.0

__all__ = ["DisturbanceObserver", "HybridMPC", "HybridMPCOptions", "delay_steps_for", "make_mpc"]


def _derated(chain: Chain, margin: float) -> Chain:
    """The chain with every holding force scaled by ``1 - margin`` (same forces otherwise)."""
    if margin == 0.0:
        return chain
    from dataclasses import replace

    units = []
    for u in chain.units:
        fh = np.asarray(u.holding_force, dtype=float) * (1.0 - margin)
        units.append(replace(u, holding_force=float(fh) if fh.ndim == 0 else tuple(fh.tolist())))
    if chain.identical:
        return Chain(units[0], n_units=chain.n_units)
    return Chain(units)


class DisturbanceObserver:
    r"""Current-form observer of ``(x, v, d)`` on the exact prediction model (module step 1).

    Parameters
    ----------
    model : PredictionModel
        Prediction model (its disturbance is ignored; ``d`` is estimated).
    poles : tuple of float
        Discrete observer poles (three, in (0, 1)).
    measure_velocity : bool
        Whether the velocity is measured too.
    estimate_disturbance : bool
        Estimate ``d`` (else it stays at ``d0``).
    d0 : float
        Initial (or fixed) disturbance estimate in N.
    """

    def __init__(
        self,
        model: PredictionModel,
        poles: tuple[float, float, float] = (0.55, 0.5, 0.6),
        measure_velocity: bool = False,
        estimate_disturbance: bool = True,
        d0: float = 0.0,
    ) -> None:
        from scipy.signal import place_poles

        form = model.form
        m = form.mass
        dt = model.dt
        # linearised stiffness: spring plus half the taut chain stiffness of each chain
        K = float(form.stiffness)
        for ch in model.chains:
            full = np.asarray(ch.n_healthy)
            K += 0.5 * float(ch.stiffness(1.0, full)) if full.sum() > 0 else 0.0
        c = float(form.damping)
        A = np.array([
            [1 - dt * dt * K / m, dt * (1 - dt * c / m), dt * dt / m],
            [-dt * K / m, 1 - dt * c / m, dt / m],
            [0.0, 0.0, 1.0],
        ])
        n = 3 if estimate_disturbance else 2
        A = A[:n, :n]
        C = np.eye(n)[:2] if measure_velocity else np.eye(n)[:1]
        pl = np.asarray(poles[:n], dtype=float)
        if np.any(pl <= 0) or np.any(pl >= 1):
            raise ParameterError(f"poles must lie in (0, 1) but are {poles}")
        # current form: error e+ = (I - M C) A e = A e - M (C A) e
        res = place_poles(A.T, (C @ A).T, pl)
        self.M = res.gain_matrix.T  # (n, n_meas)
        self.C = C
        self.n = n
        self.model = model
        self.measure_velocity = measure_velocity
        self.estimate = estimate_disturbance
        self.d0 = float(d0)
        self.z = np.zeros(3)
        self.started = False

    def reset(self) -> None:
        """Forget the estimate (the next measurement initialises it)."""
        self.started = False
        self.z = np.zeros(3)

    def predict(self, acting: tuple[np.ndarray, ...],
                then: tuple[tuple[np.ndarray, ...], PredictionModel, PredictionModel] | None
                = None) -> None:
        """One step ahead without a measurement (an instant the controller was not stepped
        at): ``x, v`` predicted as in :meth:`update` (``acting``, ``then``), ``d`` kept.

        Parameters
        ----------
        acting : tuple of ndarray
            The pattern that acted over the step (over its first part, with ``then``).
        then : tuple, optional
            As :meth:`update`'s.
        """
        if not self.started:
            return
        x, v, d = self.z
        if then is not None:
            after, head, tail = then
            x, v = head.step(x, v, acting if len(acting) > 1 else acting[0], d)
            x, v = tail.step(x, v, after if len(after) > 1 else after[0], d)
        else:
            x, v = self.model.step(x, v, acting if len(acting) > 1 else acting[0], d)
        self.z = np.array([x, v, d])

    def update(self, position: float, velocity: float | None,
               acting: tuple[np.ndarray, ...] | None, hold_disturbance: bool = False,
               then: tuple[tuple[np.ndarray, ...], PredictionModel, PredictionModel] | None
               = None) -> np.ndarray:
        """Fold in a measurement; ``acting`` is the pattern that acted over the last step.

        ``hold_disturbance``: the plant's pattern changed during the last step (a solenoid
        completed a switch between the instants), so the prediction residual is not the
        disturbance's doing: correct position and velocity, keep ``d``.
        ``then = (after, head, tail)``: ``acting`` acted only over the first ``head.dt`` s of
        the last step and ``after`` over the remaining ``tail.dt`` s (a loop latency): the
        prediction is ``head``'s step with ``acting``, then ``tail``'s with ``after``.
        """
        if not self.started:
            self.z = np.array([position, 0.0 if velocity is None else velocity, self.d0])
            self.started = True
            return self.z.copy()
        x, v, d = self.z
        if acting is not None and then is not None:
            after, head, tail = then
            x, v = head.step(x, v, acting if len(acting) > 1 else acting[0], d)
            x, v = tail.step(x, v, after if len(after) > 1 else after[0], d)
        elif acting is not None:
            x, v = self.model.step(x, v, acting if len(acting) > 1 else acting[0], d)
        pred = np.array([x, v, d])[: self.n]
        meas = np.array([position] + ([velocity] if self.measure_velocity else []), dtype=float)
        innov = meas - self.C @ pred
        new = pred + self.M @ innov
        d_new = new[2] if self.n == 3 and not hold_disturbance else (d if self.n == 3 else self.d0)
        self.z = np.array([new[0], new[1], d_new])
        if velocity is not None and not self.measure_velocity:
            self.z[1] = velocity
        return self.z.copy()


@dataclass(frozen=True)
class HybridMPCOptions:
    """How :class:`HybridMPC` runs the canonical problem (the problem itself is :class:`MPCSettings`).

    Attributes
    ----------
    solver : str
        ``"search"`` (default, exact and fast) or a MIP backend name
        (:func:`dma_opt.control.mpc.make_solver`).
    solver_options : dict
        Passed to the solver's constructor (e.g. ``{"grid": (5, 5, 3)}`` for the search).
    control_period : float
        Step of the prediction model in s (the control period), > 0.
    reference_levels : tuple of float
        Reference values to prepare cut tables for (a piecewise-constant reference), so no table
        is built during a step.  Without levels, a reference function gets the reference-free
        table, built at construction (seconds at T = 10); the constant reference's table is always
        built.
    disturbance : float
        Known part of the disturbance force (N) added to the estimate.
    estimate_disturbance : bool
        Offset-free: estimate a constant disturbance (default True).
    observer_poles : tuple of float
        Discrete poles of the estimator, three in (0, 1).
    delay_steps : int
        Solenoid delay to compensate, in control steps (0: none; :func:`delay_steps_for` gives
        the policy for a plant's solenoid times).
    latency : float
        Seconds from the measurement at ``t_k`` to the moment the pattern computed from it
        reaches the plant, in [0, control_period): a real-time loop's computation and write
        (a device's host writes at ``t_k + latency``, :class:`dma_opt.hardware.executor.DevicePlant`).
        The plant then keeps the previous pattern for ``latency`` into every step, so the
        state is predicted ``latency`` s further (module step 2) and the observer predicts over
        the two parts of the last step.  0 (default): the pattern acts from ``t_k`` (the
        simulator's loop).
    fallback : {"quantizer", "all_off"}
        What to command when the solver has no plan: the Method II quantizer of the PD force law
        ``m (-wn^2 (x - r) - 2 zeta wn v)`` (``"quantizer"``), or every motor unit off
        (``"all_off"``).  Neither respects the minimum dwell nor the pull-out margin (the
        quantizer checks pull-out on the nominal chain only; see the module docstring).
    pullout_margin : float
        Fraction in [0, 1) by which the holding force is derated in the controller's model: the
        real plant's solenoids act late and the estimate is not exact, so a plan that only just
        respects the ultimate length in prediction can pull out on the plant (default 0.1).
    fallback_wn : float
        Natural frequency ``wn`` of the fallback PD force law in rad/s (default ``2 pi 5``).
    fallback_zeta : float
        Damping ratio ``zeta`` of the fallback PD force law (default 0.8).
    """

    solver: str = "search"
    solver_options: dict[str, Any] = field(default_factory=dict)
    control_period: float = 0.01
    reference_levels: tuple[float, ...] = ()
    disturbance: float = 0.0
    estimate_disturbance: bool = True
    observer_poles: tuple[float, float, float] = (0.55, 0.5, 0.6)
    delay_steps: int = 0
    latency: float = 0.0
    fallback: Literal["quantizer", "all_off"] = "quantizer"
    pullout_margin: float = 0.1
    fallback_wn: float = 2 * math.pi * 5.0
    fallback_zeta: float = 0.8

    def __post_init__(self) -> None:
        if not isinstance(self.solver, str):
            raise ParameterError(f"solver must be a solver name but is {self.solver!r}")
        if not isinstance(self.solver_options, dict):
            raise ParameterError(
                f"solver_options must be a dict but is {type(self.solver_options).__name__}")
        if not (math.isfinite(self.control_period) and self.control_period > 0):
            raise ParameterError(
                f"control_period must be > 0 (seconds) but is {self.control_period!r}")
        if self.fallback not in ("quantizer", "all_off"):
            raise ParameterError(
                f"fallback must be 'quantizer' or 'all_off' but is {self.fallback!r}"
            )
        if not (math.isfinite(self.fallback_wn) and self.fallback_wn > 0):
            raise ParameterError(f"fallback_wn must be a finite number > 0 (rad/s) but is "
                                 f"{self.fallback_wn!r}")
        if not (math.isfinite(self.fallback_zeta) and self.fallback_zeta >= 0):
            raise ParameterError(f"fallback_zeta must be a finite number >= 0 but is "
                                 f"{self.fallback_zeta!r}")
        if not (math.isfinite(self.latency) and 0.0 <= self.latency < self.control_period):
            raise ParameterError(f"latency must be in [0, control_period = "
                                 f"{self.control_period}) s but is {self.latency!r}")
        d = self.delay_steps
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
            raise ParameterError(f"delay_steps must be an integer >= 0 but is {d!r}")
        if not (0.0 <= self.pullout_margin < 1.0):
            raise ParameterError(
                f"pullout_margin must be in [0, 1) but is {self.pullout_margin!r}")
        if not math.isfinite(self.disturbance):
            raise ParameterError(f"disturbance must be finite but is {self.disturbance!r}")
        if len(self.observer_poles) != 3:
            raise ParameterError(
                f"observer_poles must give 3 poles but gives {len(self.observer_poles)}")
        object.__setattr__(self, "reference_levels",
                           tuple(float(r) for r in self.reference_levels))
        object.__setattr__(self, "observer_poles",
                           tuple(float(p) for p in self.observer_poles))


def delay_steps_for(switch_on_time: float, switch_off_time: float, control_period: float) -> int:
    """The delay-compensation policy: the mean of the solenoid on and off delays, in control
    steps, rounded (30 ms on and 15 ms off at 10 ms: 2 steps).

    Parameters
    ----------
    switch_on_time, switch_off_time : float
        The plant's solenoid delays in s, >= 0.
    control_period : float
        The control period in s, > 0.

    Returns
    -------
    int
        ``round((switch_on_time + switch_off_time) / 2 / control_period)``.
    """
    for name, v in (("switch_on_time", switch_on_time), ("switch_off_time", switch_off_time)):
        if not (math.isfinite(v) and v >= 0):
            raise ParameterError(f"{name} must be >= 0 (seconds) but is {v!r}")
    if not (math.isfinite(control_period) and control_period > 0):
        raise ParameterError(f"control_period must be > 0 (seconds) but is {control_period!r}")
    return round(0.5 * (switch_on_time + switch_off_time) / control_period)


def make_mpc(
    chains: Chain | Sequence[Chain],
    load: Load,
    settings: MPCSettings,
    options: HybridMPCOptions | None = None,
    *,
    switch_on_time: float = SWITCH_ON_TIME,
    switch_off_time: float = SWITCH_OFF_TIME,
    reference: float | Callable[[float], float] | None = None,
) -> HybridMPC:
    """A :class:`HybridMPC` for a plant with these solenoid times: ``options`` (default
    :class:`HybridMPCOptions`) with ``delay_steps`` set by :func:`delay_steps_for`.

    Parameters
    ----------
    chains, load, settings, reference
        As in :class:`HybridMPC`.
    options : HybridMPCOptions, optional
        Everything but the delay (its ``control_period`` is the plant's control period).
    switch_on_time, switch_off_time : float
        The plant's solenoid delays in s.
    """
    opts = options or HybridMPCOptions()
    delay = delay_steps_for(switch_on_time, switch_off_time, opts.control_period)
    return HybridMPC(chains, load, settings, replace(opts, delay_steps=delay),
                     reference=reference)


class HybridMPC:
    """Mixed-integer MPC over the piecewise class dynamics (see the module docstring).

    Parameters
    ----------
    chains : Chain or sequence of Chain
        One chain per chain of the load (a single Chain for a one-chain load).
    load : Load
        Any load of :mod:`dma_opt.model.loads`.
    settings : MPCSettings
        The canonical problem's settings (horizon, weights, bounds, dwell, time limit).
    options : HybridMPCOptions, optional
        Solver, control period, estimation, delay compensation, fallback (defaults if omitted).
    reference : float or callable, optional
        Position reference: a number, or a function of time ``r(t)`` in m (default
        ``settings.reference``).

    Attributes
    ----------
    records : StepRecords
        One :class:`~dma_opt.control.records.MPCStepRecord` per step since the last reset.
    last_info : MPCStepRecord or None
        The latest record.
    """

    def __init__(
        self,
        chains: Chain | Sequence[Chain],
        load: Load,
        settings: MPCSettings,
        options: HybridMPCOptions | None = None,
        *,
        reference: float | Callable[[float], float] | None = None,
    ) -> None:
        if not isinstance(settings, MPCSettings):
            raise ParameterError(f"settings must be MPCSettings but is {type(settings).__name__}")
        opts = HybridMPCOptions() if options is None else options
        if not isinstance(opts, HybridMPCOptions):
            raise ParameterError(
                f"options must be HybridMPCOptions but is {type(opts).__name__}")
        self.options = opts
        self.settings = settings
        self.load = load
        if reference is None:
            reference = settings.reference
        self._ref_is_function = callable(reference)
        if callable(reference):
            self._ref_fn: Callable[[float], float] = reference
        else:
            r = float(reference)
            self._check_reference(r)
            self._ref_fn = lambda t, r=r: r
        for r in opts.reference_levels:
            self._check_reference(r)
        self.set_chains(chains)
        self.reset()

    # --- construction ------------------------------------------------------------------------
    @property
    def delay_steps(self) -> int:
        """Solenoid delay compensated, in control steps (``options.delay_steps``)."""
        return self.options.delay_steps

    @property
    def _queue_length(self) -> int:
        """Commands kept: the ``delay_steps`` in flight, one more with a latency."""
        return self.options.delay_steps + (1 if self.options.latency > 0 else 0)

    def _check_reference(self, r: float) -> None:
        s = self.settings
        if not math.isfinite(r) or not (s.x_min <= r <= s.x_max):
            raise ParameterError(
                f"reference = {r!r} m lies outside the position bounds [{s.x_min}, {s.x_max}] "
                "(an unreachable reference)"
            )

    def set_chains(self, chains: Chain | Sequence[Chain]) -> None:
        """(Re)build the prediction model and the solver, e.g. after motor units failed.

        The pattern sets of the new chains exclude failed motor units, so none is ever
        commanded; the warm start and dwell state are kept only if still valid.
        """
        from . import make_solver

        chs = as_chains(chains, self.load)
        self.chains = chs
        self.model_chains = tuple(_derated(ch, self.options.pullout_margin) for ch in chs)
        self.model = PredictionModel(self.model_chains, self.load, self.options.control_period)
        tau = self.options.latency
        # a loop latency: the first tau of a step (the previous pattern) and the rest
        self._split = None if tau == 0.0 else (
            PredictionModel(self.model_chains, self.load, tau),
            PredictionModel(self.model_chains, self.load, self.options.control_period - tau))
        self.solver = make_solver(self.options.solver, self.model, self.settings,
                                  **self.options.solver_options)
        if hasattr(self.solver, "prepare"):
            # everything the search can build ahead is built here, not in the first step: the
            # kernels' warm-up, the cut tables of the known reference levels, and, for a reference
            # function without levels, the reference-free table
            # every pair of levels, not only neighbours: a tail's references span [min, max] of
            # the levels it passes, and a jump 85 -> 93 mm past 90 mm needs (85, 93) (a missing
            # table was built inside a control step: 24 s in results/mpc/peer_comparison.md)
            levels = sorted(set(self.options.reference_levels))
            ivs: list = [(r, r) for r in levels] + list(itertools.combinations(levels, 2))
            if self._ref_is_function and not levels:
                ivs.append(None)
            self.solver.prepare(ivs)
        if hasattr(self.solver, "prepare_tail") and self.solver.tail_steps > 0:
            # the tail value tables of the reference levels without a disturbance are built
            # here; a table for another disturbance bin (the estimate moves) is built in the
            # background, so no control step waits for one
            for r in sorted(set(self.options.reference_levels)) or [self.settings.reference]:
                self.solver.prepare_tail(float(r), 0.0)
            # unless asked otherwise: solver_options={"tail_background": False} builds a
            # missing table inside the solve that needs it, so the plans never depend on when a
            # background build finished (reproducible runs: the studies)
            if "tail_background" not in self.options.solver_options:
                self.solver.tail_background = True
        if hasattr(self.solver, "warmup"):
            self.solver.warmup()
        if hasattr(self.solver, "prepare_root"):
            self.solver.prepare_root()  # the infeasibility proof's LP, never built in a step
        self.observer = DisturbanceObserver(
            self.model, self.options.observer_poles, measure_velocity=True,
            estimate_disturbance=self.options.estimate_disturbance, d0=0.0,
        )
        self._observer_pos = DisturbanceObserver(
            self.model, self.options.observer_poles, measure_velocity=False,
            estimate_disturbance=self.options.estimate_disturbance, d0=0.0,
        )
        self._quantizer = None
        self._plan: np.ndarray | None = None
        if hasattr(self, "_previous") and self._previous is not None:
            # a previous command may now name failed motor units: clip it to what is left
            self._previous = tuple(
                np.minimum(np.asarray(p, dtype=np.int64), ch.n_healthy)
                for p, ch in zip(self._previous, chs, strict=True)
            )
            self._held = 0
        if hasattr(self, "_k"):
            self._reset_rearm()  # the units' healthy counts changed: a fresh re-fire history

    def reset(self) -> None:
        """Forget the estimate, the plan, the dwell counter and the records."""
        self.observer.reset()
        self._observer_pos.reset()
        self._previous: tuple[np.ndarray, ...] | None = None
        self._last_acting: tuple[np.ndarray, ...] | None = None
        self._initial: tuple[np.ndarray, ...] | None = None
        self._t_last: float | None = None  # the instant of the last step
        self._held = HELD_LONG
        self._plan = None
        # the commands in flight; with a latency also the one acting now (written last step
        # but one, it acts until this step's command arrives)
        self._queue: deque[tuple[np.ndarray, ...]] = deque(maxlen=self._queue_length)
        self._reset_rearm()
        self.records: StepRecords = StepRecords()
        self.last_info: MPCStepRecord | None = None

    # --- helpers -----------------------------------------------------------------------------
    def reference_at(self, t: float) -> float:
        """The reference at time ``t`` (checked against the bounds)."""
        r = float(self._ref_fn(t))
        self._check_reference(r)
        return r

    def _fallback_pattern(self, x: float, v: float, d: float, r: float) -> tuple[np.ndarray, ...]:
        chs = self.chains
        if self.options.fallback == "all_off":
            return tuple(np.zeros(ch.n_units, dtype=np.int64) for ch in chs)
        from dma_opt.control.quantize import make_quantizer

        if self._quantizer is None:
            self._quantizer = make_quantizer(chs, self.load, "II")
        # PD force law around the reference: the net force on the mass the actuator should add
        form = self.load.form
        m = form.mass
        wn, zeta = self.options.fallback_wn, self.options.fallback_zeta
        want = m * (-(wn**2) * (x - r) - 2 * zeta * wn * v)
        spring = float(form.spring_force(x)) + d
        net = want - spring  # what sum_c sigma_c F_c must be
        x_next = x + self.options.control_period * v
        q = self._quantizer.quantize_net(net, x, self._previous, x_next)
        return tuple(np.asarray(p, dtype=np.int64) for p in q.patterns)

    # --- the protocol ------------------------------------------------------------------------
    def _reset_rearm(self) -> None:
        """Forget the re-fire history (step counter, pending re-fires, back-off per unit)."""
        dt = self.options.control_period
        self._rearm_base = max(1, math.ceil(REARM_BACKOFF_S / dt - 1e-9))
        self._rearm_max = max(self._rearm_base, math.ceil(REARM_BACKOFF_MAX_S / dt - 1e-9))
        self._k = 0  # control steps taken
        n = [ch.n_units for ch in self.chains]
        self._rearm_at = tuple(np.full(u, -1, dtype=np.int64) for u in n)  # pending re-fire
        self._rearm_until = tuple(np.zeros(u, dtype=np.int64) for u in n)  # no re-fire before
        self._rearm_wait = tuple(np.full(u, self._rearm_base, dtype=np.int64) for u in n)
        self._rearm_level = tuple(np.zeros(u, dtype=np.int64) for u in n)  # count that failed

    def _dropped_units(self, acting: tuple[np.ndarray, ...] | None) -> tuple[np.ndarray, ...] | None:
        """Units (one bool array per chain) to re-fire now, or None if there are none.

        A unit is short when it has fewer effective than commanded motor units although the
        command has been held past the switch-on delay.  Only measured effective counts tell (the
        simulator gives them; a device without sensing does not, and then nothing is detected).
        A short unit whose last re-fire is still pending failed to respond: it waits (the
        back-off of the module docstring) and is not re-fired now; a unit at its command has no
        pending re-fire, and clears its back-off if that command is at least the count it
        failed at.
        """
        if acting is None or self._previous is None or acting is self._previous:
            return None
        if self._held <= self.options.delay_steps + 1:
            return None  # a switch-on may still be in flight
        k = self._k
        out = []
        for p, e, at, until, wait, level in zip(self._previous, acting, self._rearm_at,
                                                self._rearm_until, self._rearm_wait,
                                                self._rearm_level, strict=True):
            e = np.asarray(e)[: len(p)]
            short = e < p
            reached = (p > 0) & ~short
            at[reached] = -1
            # a unit clears its back-off only at a count as high as the one it failed at (a
            # unit with a failed motor unit reaches every lower count and would reset it)
            cleared = reached & (p >= level)
            wait[cleared] = self._rearm_base
            level[cleared] = 0
            # short again within the back-off base after its re-fire (a drop long after a
            # pending re-fire that was never re-commanded is a new drop, not a failed re-fire)
            failed = short & (at >= 0) & (k - at <= self._rearm_base)
            until[failed] = k + wait[failed]
            level[failed] = p[failed]
            wait[failed] = np.minimum(2 * wait[failed], self._rearm_max)
            at[failed] = -1
            fire = short & ~failed & (k >= until)
            at[fire] = k
            out.append(fire)
        return tuple(out) if any(r.any() for r in out) else None

    @property
    def plan_ahead(self) -> tuple[tuple[np.ndarray, ...], ...]:
        """The patterns the current plan commands at the next instants, one control period
        apart (its steps 1, 2, ... after the pattern just returned), each ordered to toggle the
        fewest solenoids from the one before; empty without a plan (a fallback, a re-fire, or
        before the first step).

        A real-time loop whose controller misses a compute deadline applies the next of them
        (the plan's step for that instant, made one step earlier), as long as every step
        applied since came from the same plan, and tells :meth:`step` (``applied=``).
        """
        if self._plan is None or self._previous is None:
            return ()
        from dma_opt.control.quantize import align_pattern

        out, prev = [], self._previous
        for row in self._plan[1:]:
            pats = tuple(align_pattern(pv, np.asarray(p, dtype=np.int64)[: ch.n_units],
                                       ch.identical)
                         for pv, p, ch in zip(prev, row, self.chains, strict=True))
            out.append(pats)
            prev = pats
        return tuple(out)

    def _as_counts(self, patterns: Any) -> tuple[np.ndarray, ...]:
        """Counts per unit, one array per chain, from counts or masks (a pattern or a tuple)."""
        raw = patterns if isinstance(patterns, (tuple, list)) else (patterns,)
        out = []
        for p, ch in zip(raw, self.chains, strict=True):
            a = np.asarray(p)
            if a.dtype == bool and a.ndim == 2:  # masks: their counts
                a = a.sum(axis=-1)
            out.append(np.asarray(a, dtype=np.int64)[: ch.n_units])
        return tuple(out)

    def _acting_now(self) -> tuple[np.ndarray, ...] | None:
        """Without sensing: the pattern the plant has now by the delay model (the oldest
        command in flight, or the start pattern), or the last command without a delay."""
        if self._queue_length > 0:
            return (self._queue[0] if len(self._queue) == self._queue_length
                    else self._initial)
        return self._previous

    def _coast(self, pattern: Any) -> None:
        """An instant this controller was not stepped at (a real-time loop's busy or skipped
        instant): ``pattern`` (None: the plant held the last one) was applied there.  The
        observer predicts over the step without a measurement; the dwell counter and the
        commands in flight take the pattern, as if this controller had commanded it."""
        acting = self._acting_now()
        last = self._last_acting if self._last_acting is not None else acting
        if acting is not None and last is not None:
            then = None if self._split is None else (acting, *self._split)
            for obs in (self.observer, self._observer_pos):
                obs.predict(last, then)
        self._last_acting = acting
        pats = self._previous if pattern is None else self._as_counts(pattern)
        same = all(np.array_equal(np.sort(a), np.sort(b)) if ch.identical
                   else np.array_equal(a, b)
                   for a, b, ch in zip(pats, self._previous, self.chains, strict=True))
        self._held = self._held + 1 if same else 1
        self._previous = pats
        if self._queue_length > 0:
            self._queue.append(pats)
        self._plan = None  # made for an earlier instant
        self._k += 1

    def _sync_applied(self, patterns: Any) -> None:
        """Continue from ``patterns``, applied at the last instant instead of this controller's
        answer (a fallback controller's, an earlier plan's step): it is what acts, what the
        observer must predict with and what the dwell counts from."""
        applied = self._as_counts(patterns)
        if all(np.array_equal(a, b) for a, b in zip(applied, self._previous, strict=True)):
            return
        self._previous = applied
        if self._queue_length > 0 and self._queue:
            self._queue[-1] = applied  # the command in flight is the applied one
        self._held = 1  # a change of pattern at the last instant, as far as this knows
        self._plan = None  # the shifted plan assumed its own first step

    def step(self, measurement: Measurement, *, deadline: float | None = None,
             applied: Any = None, missed: Sequence[tuple[float, Any]] = ()
             ) -> np.ndarray | tuple[np.ndarray, ...]:
        """One control instant (module docstring steps 1-5); returns the pattern (or pair).

        Parameters
        ----------
        measurement : Measurement
            Position (and velocity, effective patterns, when the plant measures them) and the
            pattern(s) commanded at the previous instant.
        deadline : float, optional
            A :func:`time.perf_counter` time at which the solve stops with its best plan so
            far (its incumbent and gap, recorded), the earlier of it and ``time_limit``: a
            real-time loop's compute deadline, counted from the measurement rather than from
            the solve's start.
        applied : pattern or tuple of patterns, optional
            What was applied at the previous instant when it was not this controller's answer
            (a real-time loop's fallback or earlier plan step, counts or masks per chain): the
            controller continues from it (its dwell counter, its observer, the commands in
            flight), not from its own discarded answer.
        missed : sequence of (t, pattern), optional
            The instants since the last step at which this controller was not stepped (a
            real-time loop's controller still busy), each with the pattern applied there.
            Every control instant between the last step and ``measurement.t`` is accounted
            for in order -- those not listed (skipped by the loop: nothing written) with the
            pattern held -- before this step: the observer predicts over them and the dwell
            counter and the commands in flight advance, so the delay model stays aligned
            with the plant's time.  Without this, a step after missed instants predicted one
            period for several, and the loop on a device swung by millimetres.
        """
        s = self.settings
        x = float(measurement.position)
        if not math.isfinite(x):
            raise ParameterError(f"measurement.position must be finite but is {x!r}")
        vmeas = measurement.velocity
        if self._previous is None:
            if measurement.commanded:
                self._previous = tuple(
                    np.minimum(np.asarray(p, dtype=np.int64), ch.n_healthy)
                    for p, ch in zip(measurement.commanded, self.chains, strict=True)
                )
            else:
                self._previous = tuple(np.zeros(ch.n_units, dtype=np.int64) for ch in self.chains)
            self._initial = self._previous
        if applied is not None:
            self._sync_applied(applied)
        t = float(measurement.t)
        dt = self.options.control_period
        if self._t_last is not None:
            n = round((t - self._t_last) / dt)
            if n > 1:
                by_k = {round((float(tq) - self._t_last) / dt): q for tq, q in missed}
                for i in range(1, n):
                    self._coast(by_k.get(i))
        self._t_last = t
        # the pattern the plant has now (it acts over the next step): measured where the plant
        # senses its motor units (the simulator does); otherwise, as the delay model has it, the
        # command issued delay_steps instants ago (the oldest in flight), or the pattern the
        # plant started with while no command has arrived yet.  Taking the last command instead
        # (the command that has not acted yet) biases the observer and the in-flight prediction
        # by the switching delay, and a position-only loop limit-cycles by millimetres.
        sensed = bool(measurement.effective)
        if sensed:
            acting = tuple(np.asarray(p, dtype=np.int64) for p in measurement.effective)
        else:
            acting = self._acting_now()
        # motor units the plant dropped (a latch failure or a pull-out) stay inactive while their
        # command stays on: once the pattern has been held past the switch-on time, a unit whose
        # effective count is below its command is taken at its effective count, and commanded
        # off at this step so that a later command gives the new rising edge it needs (only
        # measured effective counts tell)
        rearm = self._dropped_units(acting) if sensed else None
        if rearm is not None:
            self._previous = tuple(np.where(r, np.minimum(p, e), p) for p, e, r in
                                   zip(self._previous, acting, rearm, strict=True))
            self._plan = None
            # the commands in flight hold the dropped units at their effective counts too
            self._queue = deque(
                (tuple(np.where(r, np.minimum(q, e), q) for q, e, r in
                       zip(pats_q, acting, rearm, strict=True)) for pats_q in self._queue),
                maxlen=self._queue.maxlen)
        # the observer predicts over the last step with what acted then
        last = self._last_acting if self._last_acting is not None else acting
        obs = self.observer if vmeas is not None else self._observer_pos
        switched = last is not None and acting is not None and not all(
            np.array_equal(a, b) for a, b in zip(last, acting, strict=True))
        # with a latency, the pattern acting at the last instant acted for its first tau only
        then = None if self._split is None or acting is None else (acting, *self._split)
        z = obs.update(x, None if vmeas is None else float(vmeas), last if obs.started else None,
                       hold_disturbance=switched, then=then)
        self._last_acting = acting
        xh = x
        vh = float(vmeas) if vmeas is not None else float(z[1])
        opts = self.options
        dh = float(z[2]) + opts.disturbance if opts.estimate_disturbance else opts.disturbance
        # delay compensation: predict with the commands already in flight
        pm = self.model
        xp, vp = xh, vh
        nq = self._queue_length
        if nq > 0:
            inflight = list(self._queue)
            while len(inflight) < nq:
                inflight.insert(0, acting if acting is not None else self._previous)
            if self._split is not None:  # the pattern acting now, for the latency
                now = inflight[-nq]
                xp, vp = self._split[0].step(xp, vp, now if len(now) > 1 else now[0], dh)
            for pats in inflight[len(inflight) - self.options.delay_steps:]:
                xp, vp = pm.step(xp, vp, pats if len(pats) > 1 else pats[0], dh)
        t_eff = t + self.options.delay_steps * dt + self.options.latency
        T = s.horizon
        ref = np.array([self.reference_at(t_eff + (i + 1) * dt) for i in range(T)])
        problem = MPCProblem(pm, s, float(xp), float(vp), self._previous,
                             held=int(min(self._held, HELD_LONG)), reference=ref, disturbance=dh)
        warm = None
        if self._plan is not None and len(self._plan) == T:
            warm = np.concatenate([self._plan[1:], self._plan[-1:]], axis=0)
        result: MPCResult = (self.solver.solve(problem, warm) if deadline is None
                             else self.solver.solve(problem, warm, deadline=deadline))
        fallback = ""
        if result.plan.shape[0] > 0:
            pats = tuple(np.asarray(p, dtype=np.int64) for p in result.plan[0])
            self._plan = result.plan
        else:
            pats = self._fallback_pattern(float(xp), float(vp), dh, float(ref[0]))
            fallback = f"{self.options.fallback} ({result.reason})"
            self._plan = None
        pats = tuple(np.asarray(p, dtype=np.int64)[: ch.n_units]
                     for p, ch in zip(pats, self.chains, strict=True))
        from dma_opt.control.quantize import align_pattern

        pats = tuple(align_pattern(pv, p, ch.identical)
                     for pv, p, ch in zip(self._previous, pats, self.chains, strict=True))
        n_rearmed = 0
        if rearm is not None:
            pats = tuple(np.where(r, 0, p) for p, r in zip(pats, rearm, strict=True))
            n_rearmed = int(sum(int(r.sum()) for r in rearm))
            self._plan = None  # the plan's first step was overridden
        same = all(
            np.array_equal(np.sort(a), np.sort(b)) if ch.identical else np.array_equal(a, b)
            for a, b, ch in zip(pats, self._previous, self.chains, strict=True)
        )
        self._held = self._held + 1 if same else 1
        if n_rearmed:
            self._held = 1  # the plant's command changed (the dropped units go off)
        self._previous = pats
        if self._queue_length > 0:
            self._queue.append(pats)
        info = MPCStepRecord(
            t=t, x_hat=xh, v_hat=vh, d_hat=dh, x_pred=float(xp), v_pred=float(vp),
            reference=float(ref[0]), status=result.status, objective=float(result.objective),
            bound=float(result.bound), gap=float(result.gap), nodes=int(result.nodes),
            solve_time_s=float(result.solve_time_s), solver=result.solver,
            message=result.message, fallback=fallback, held=int(min(self._held, HELD_LONG)),
            pattern=pattern_tuple(pats), rearmed=n_rearmed,
        )
        self.last_info = info
        self.records.append(info)
        self._k += 1
        return pats if len(pats) > 1 else pats[0]
