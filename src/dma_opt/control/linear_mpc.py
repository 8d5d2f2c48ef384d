r"""A continuous-input MPC peer: linear MPC on the SEA model, then the Method II quantizer.

The hybrid MPC (:mod:`dma_opt.control.mpc`) chooses activation patterns exactly.  The obvious
cheaper alternative treats the actuator's net force as a continuous input, solves a convex
quadratic program, and quantizes the first force to a pattern.  :class:`LinearMPC` is that
alternative, built so the two can be compared on equal terms: the same prediction form, the same
disturbance estimator and delay compensation as :class:`~dma_opt.control.mpc.HybridMPC`.

Model (force as the input)
--------------------------
With ``u_t`` the net actuator force on the mass (``sum_c sigma_c F_c``; chain A of a return
spring pulls, ``u = -F_A``), the canonical semi-implicit Euler step (``docs/mpc.md``, the
prediction model of every controller here) is linear:

.. math::
    v_{t+1} = (1 - a c)\, v_t - a k_s x_t + a u_t + a (s_0 + d),\qquad
    x_{t+1} = x_t + \Delta t\, v_{t+1},\qquad a = \Delta t / m,

``s(x) = s_0 - k_s x`` the load's own spring, ``c`` the damping, ``d`` the estimated disturbance.
The pattern set enters only through the input bounds: at step ``t`` the force lies between the
least and the largest net force of the patterns that do not pull out at the predicted length
(:meth:`LinearMPC.force_bounds`), evaluated at the positions the previous solution predicted
(the measured position for the first step).

Quadratic program
-----------------
Over ``w = (x_{1..T}, v_{1..T}, u_{0..T-1}, s_{1..T})``:

.. math::
    \min \sum_{t=1}^{T} q_x (x_t - r_t)^2 + q_v v_t^2
       + \sum_{t=0}^{T-1} r_u (u_t - u^{eq}_t)^2 + r_{\Delta} (u_t - u_{t-1})^2
       + \sum_{t=1}^{T} \rho\, s_t

subject to the dynamics above (equalities), ``u^{lo}_t <= u_t <= u^{hi}_t``, and the position
window as a soft constraint ``x_min - s_t <= x_t <= x_max + s_t``, ``s_t >= 0`` (an l1 penalty,
so an unreachable window gives the least-violating plan rather than an infeasible QP).
``u^{eq}_t = k_s r_t - s_0 - d`` is the force that holds the mass at the reference and ``u_{-1}``
the net force of the pattern applied now.  The matrices are sparse and fixed per controller; a
step changes only the linear cost and the bounds (``OSQP.update``) and warm-starts from the
previous solution shifted by one step.

Quantization
------------
The first force ``u_0`` is quantized with Method II (:class:`~dma_opt.control.quantize.TableQuantizer`
or :class:`~dma_opt.control.quantize.PairQuantizer`): the pattern (pair) whose force at the
predicted length is nearest, never one that would pull out at the measured or predicted lengths;
forces within a dead band (``tie_tol``) of the nearest are ties and go to the fewest toggles.  Neither the minimum dwell nor the toggle price is part of this controller (the
hybrid MPC's advantages, by construction); the toggles it makes are counted in the comparison.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dma_opt.control.records import LinearMPCStepRecord, StepRecords, pattern_tuple
from dma_opt.errors import MissingExtraError, ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load, as_chains
from dma_opt.model.prediction import PredictionModel
from dma_opt.sim.protocol import Measurement

__all__ = ["LinearMPC", "LinearMPCSettings", "LinearMPCSolution"]


@dataclass(frozen=True)
class LinearMPCSettings:
    """Settings of :class:`LinearMPC` (weights on SI units: m, m/s, N).

    Attributes
    ----------
    horizon : int
        Steps ``T`` (>= 1).
    q_x : float
        Weight on the squared position error (1/m^2).
    q_v : float
        Weight on the squared velocity ((s/m)^2).
    r_u : float
        Weight on the squared deviation of the force from the holding force ``u_eq`` (1/N^2).
    r_du : float
        Weight on the squared force change between steps (1/N^2).
    rho : float
        Linear penalty on the position-window violation (1/m); large makes it exact wherever the
        window can be kept.
    reference : float
        Position reference in m.
    x_min, x_max : float
        Position window in m.
    eps : float
        OSQP absolute and relative tolerance.
    max_iter : int
        OSQP iteration limit.
    """

    horizon: int = 10
    q_x: float = 1.0e6
    q_v: float = 1.0e2
    r_u: float = 0.0
    r_du: float = 1.0
    rho: float = 1.0e6
    reference: float = 0.090
    x_min: float = 0.076
    x_max: float = 0.100
    eps: float = 1e-7
    max_iter: int = 20000

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) \
                or self.horizon < 1:
            raise ParameterError(f"horizon must be an integer >= 1 but is {self.horizon!r}")
        for name in ("q_x", "q_v", "r_u", "r_du", "rho"):
            v = getattr(self, name)
            if isinstance(v, bool) or not math.isfinite(v) or v < 0:
                raise ParameterError(f"{name} must be a finite number >= 0 but is {v!r}")
        if self.q_x + self.q_v + self.r_u + self.r_du <= 0:
            raise ParameterError("q_x, q_v, r_u and r_du are all 0: the QP has no quadratic term")
        for name in ("reference", "x_min", "x_max"):
            if not math.isfinite(getattr(self, name)):
                raise ParameterError(f"{name} must be finite but is {getattr(self, name)!r}")
        if self.x_min >= self.x_max:
            raise ParameterError(f"x_min = {self.x_min} must be below x_max = {self.x_max}")
        if not self.x_min <= self.reference <= self.x_max:
            raise ParameterError(f"reference = {self.reference} m must lie in [x_min, x_max] = "
                                 f"[{self.x_min}, {self.x_max}]")
        if not (self.eps > 0 and math.isfinite(self.eps)):
            raise ParameterError(f"eps must be > 0 but is {self.eps!r}")
        if isinstance(self.max_iter, bool) or int(self.max_iter) != self.max_iter or \
                self.max_iter < 1:
            raise ParameterError(f"max_iter must be an integer >= 1 but is {self.max_iter!r}")


@dataclass(frozen=True)
class LinearMPCSolution:
    """One QP solve.

    Attributes
    ----------
    forces : ndarray, shape (T,)
        Net actuator force per step (N).
    states : ndarray, shape (T+1, 2)
        Predicted ``(x, v)`` from the initial state.
    violation : ndarray, shape (T,)
        Position-window slack per step (m).
    status : str
        OSQP's status string (``"solved"``, ``"solved inaccurate"``, ...).
    iterations : int
        ADMM iterations.
    solve_time_s : float
        Wall-clock time of the update and solve.
    """

    forces: np.ndarray
    states: np.ndarray
    violation: np.ndarray
    status: str
    iterations: int
    solve_time_s: float


class LinearMPC:
    """Linear MPC on the SEA model with OSQP, then Method II (see the module docstring).

    Parameters
    ----------
    chains : Chain or sequence of Chain
        Chain A (return spring) or chains A and B (antagonistic pair).
    load : Load
        Any load of :mod:`dma_opt.model.loads` (read through its :class:`LoadForm`).
    settings : LinearMPCSettings, optional
        Weights, horizon, window.
    control_period : float
        Step of the model in s.
    reference : float or callable, optional
        Position reference (m), a number or a function of time (default ``settings.reference``).
    estimate_disturbance : bool
        Offset-free: estimate a constant disturbance with the hybrid MPC's observer.
    disturbance : float
        Known part of the disturbance (N), added to the estimate.
    delay_steps : int
        Solenoid delay to compensate, in control steps (as :class:`HybridMPC`).
    observer_poles : tuple of float
        Discrete poles of the estimator.
    n_grid : int
        Grid points of the Method II lookup tables.
    pullout_margin : float
        Fraction in [0, 1) by which the holding force is derated for the pull-out test (as in
        :class:`HybridMPC`: the solenoids act late and the state is estimated; default 0.1).
    tie_tol : float
        Method II dead band in N: forces within it of the nearest count as ties and go to the
        fewest toggles (default 0.05 N, the tuned baseline's; 0 is the literal nearest force).
    """

    def __init__(
        self,
        chains: Chain | Sequence[Chain],
        load: Load,
        settings: LinearMPCSettings | None = None,
        *,
        control_period: float = 0.01,
        reference: float | Callable[[float], float] | None = None,
        estimate_disturbance: bool = True,
        disturbance: float = 0.0,
        delay_steps: int = 0,
        observer_poles: tuple[float, float, float] = (0.55, 0.5, 0.6),
        n_grid: int = 1000,
        pullout_margin: float = 0.1,
        tie_tol: float = 0.05,
    ) -> None:
        try:
            import osqp
            import scipy.sparse as sp
        except ImportError as exc:  # pragma: no cover - osqp is a core dependency
            raise MissingExtraError("osqp", "core", "the linear MPC") from exc
        from dma_opt.control.mpc.controller import DisturbanceObserver, _derated
        from dma_opt.control.quantize import LookupTable, Quantizer, TableQuantizer, make_quantizer

        s = settings or LinearMPCSettings()
        if not isinstance(s, LinearMPCSettings):
            raise ParameterError(f"settings must be LinearMPCSettings but is {type(s).__name__}")
        chs = as_chains(chains, load)
        if not (math.isfinite(control_period) and control_period > 0):
            raise ParameterError(f"control_period must be > 0 (s) but is {control_period!r}")
        if isinstance(delay_steps, bool) or int(delay_steps) != delay_steps or delay_steps < 0:
            raise ParameterError(f"delay_steps must be an integer >= 0 but is {delay_steps!r}")
        if not math.isfinite(disturbance):
            raise ParameterError(f"disturbance must be finite but is {disturbance!r}")
        if not (isinstance(pullout_margin, (int, float)) and 0.0 <= pullout_margin < 1.0):
            raise ParameterError(f"pullout_margin must be in [0, 1) but is {pullout_margin!r}")
        self.pullout_margin = float(pullout_margin)
        self.settings = s
        self.chains = chs
        self.load = load
        self.form = load.form
        self.dt = float(control_period)
        self.delay_steps = int(delay_steps)
        self.estimate_disturbance = bool(estimate_disturbance)
        self.disturbance = float(disturbance)
        if reference is None:
            reference = s.reference
        if callable(reference):
            self._ref_fn: Callable[[float], float] = reference
        else:
            r = float(reference)
            self._check_reference(r)
            self._ref_fn = lambda t, r=r: r
        self.model = PredictionModel(chs, load, self.dt)
        qchs = tuple(_derated(ch, self.pullout_margin) for ch in chs)
        tabs = [LookupTable.build(ch, n_points=n_grid) for ch in qchs]
        # the net-force quantizer of the load (any form), and one chain-force quantizer per
        # chain on the same tables for the input bounds
        self.quantizer: Quantizer = make_quantizer(qchs, load, "II", tuple(tabs), True, tie_tol)
        self._qs = tuple(TableQuantizer(ch, tab, True, tie_tol) for ch, tab in zip(qchs, tabs,
                                                                                 strict=True))
        self.observer = DisturbanceObserver(self.model, observer_poles, measure_velocity=True,
                                            estimate_disturbance=self.estimate_disturbance)
        self._observer_pos = DisturbanceObserver(self.model, observer_poles,
                                                 measure_velocity=False,
                                                 estimate_disturbance=self.estimate_disturbance)
        # --- the QP structure -------------------------------------------------------------------
        T = s.horizon
        m = float(load.mass)
        self._a = self.dt / m
        self._ks = float(load.spring_stiffness)
        self._s0 = float(load.spring_force(0.0))
        self._c = float(load.damping)
        a, dt, ks, c = self._a, self.dt, self._ks, self._c
        n = 4 * T
        self._n = n
        ix = np.arange(T)
        iv = T + ix
        iu = 2 * T + ix
        isl = 3 * T + ix
        self._ix, self._iv, self._iu, self._isl = ix, iv, iu, isl
        Pd = np.zeros(n)
        Pd[ix] = 2 * s.q_x
        Pd[iv] = 2 * s.q_v
        Pd[iu] = 2 * s.r_u + 2 * s.r_du * np.where(ix < T - 1, 2.0, 1.0)
        P = sp.diags(Pd).tolil()
        for t in range(T - 1):
            P[iu[t], iu[t + 1]] = -2 * s.r_du
        P = sp.triu(P.tocsc(), format="csc")
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []

        def put(r: int, cc: int, v: float) -> None:
            rows.append(r)
            cols.append(cc)
            vals.append(v)

        # dynamics rows 0..2T-1: v_{t+1} - (1 - a c) v_t + a ks x_t - a u_t = a (s0 + d)
        #                        x_{t+1} - x_t - dt v_{t+1} = 0
        for t in range(T):
            put(2 * t, iv[t], 1.0)
            put(2 * t, iu[t], -a)
            if t > 0:
                put(2 * t, iv[t - 1], -(1.0 - a * c))
                put(2 * t, ix[t - 1], a * ks)
            put(2 * t + 1, ix[t], 1.0)
            put(2 * t + 1, iv[t], -dt)
            if t > 0:
                put(2 * t + 1, ix[t - 1], -1.0)
        r0 = 2 * T
        for t in range(T):  # input bounds
            put(r0 + t, iu[t], 1.0)
        r1 = 3 * T
        for t in range(T):  # x_t + s_t >= x_min ; x_t - s_t <= x_max ; s_t >= 0
            put(r1 + t, ix[t], 1.0)
            put(r1 + t, isl[t], 1.0)
            put(r1 + T + t, ix[t], 1.0)
            put(r1 + T + t, isl[t], -1.0)
            put(r1 + 2 * T + t, isl[t], 1.0)
        n_rows = 6 * T
        A = sp.csc_matrix((vals, (rows, cols)), shape=(n_rows, n))
        self._nrows = n_rows
        lo = np.zeros(n_rows)
        hi = np.zeros(n_rows)
        lo[r1:r1 + T] = s.x_min
        hi[r1:r1 + T] = np.inf
        lo[r1 + T:r1 + 2 * T] = -np.inf
        hi[r1 + T:r1 + 2 * T] = s.x_max
        lo[r1 + 2 * T:] = 0.0
        hi[r1 + 2 * T:] = np.inf
        self._lo0, self._hi0 = lo, hi
        self._osqp = osqp.OSQP()
        self._osqp.setup(P, np.zeros(n), A, lo, hi, eps_abs=s.eps, eps_rel=s.eps,
                         max_iter=int(s.max_iter), polishing=True, verbose=False,
                         warm_starting=True)
        self.reset()

    # ------------------------------------------------------------------------------------------
    def _check_reference(self, r: float) -> None:
        s = self.settings
        if not math.isfinite(r) or not s.x_min <= r <= s.x_max:
            raise ParameterError(f"reference = {r!r} m lies outside the position window "
                                 f"[{s.x_min}, {s.x_max}]")

    def reset(self) -> None:
        """Forget the estimate, the previous solution and the records."""
        self.observer.reset()
        self._observer_pos.reset()
        self._previous: tuple[np.ndarray, ...] | None = None
        self._last_acting: tuple[np.ndarray, ...] | None = None
        self._initial: tuple[np.ndarray, ...] | None = None
        self._last: LinearMPCSolution | None = None
        self._queue: deque = deque(maxlen=max(self.delay_steps, 1))
        self.records: StepRecords = StepRecords()
        self.last_info: LinearMPCStepRecord | None = None

    def holding_force(self, reference: float, disturbance: float) -> float:
        """Net actuator force that holds the mass at ``reference``: ``k_s r - s_0 - d``.

        Parameters
        ----------
        reference : float
            Position ``r`` in m.
        disturbance : float
            Disturbance force ``d`` in N.
        """
        return self._ks * reference - self._s0 - disturbance

    def force_bounds(self, x: float, x_next: float | None = None) -> tuple[float, float]:
        """Least and largest net force of the patterns that do not pull out at ``max(x, x_next)``.

        Parameters
        ----------
        x : float
            Mass position (m).
        x_next : float, optional
            Predicted position at the end of the step (tightens the pull-out test).
        """
        lens = self.load.chain_lengths(x)
        nxt = None if x_next is None else self.load.chain_lengths(x_next)
        lo = hi = 0.0
        for c, (q, sign) in enumerate(zip(self._qs, self.load.signs, strict=True)):
            L = max(float(lens[c]), 0.0)
            Lm = L if nxt is None else max(L, float(nxt[c]))
            f = q.forces_at(L)
            ok = q._ult >= Lm
            ok[int(np.argmin(q._level))] = True  # all off never pulls out
            fmin, fmax = float(f[ok].min()), float(f[ok].max())
            if sign > 0:
                lo, hi = lo + fmin, hi + fmax
            else:
                lo, hi = lo - fmax, hi - fmin
        return lo, hi

    def _net_force(self, x: float, patterns: Sequence[np.ndarray]) -> float:
        total = 0.0
        for ch, sign, lam, p in zip(self.chains, self.load.signs, self.load.chain_lengths(x),
                                    patterns, strict=True):
            total += sign * float(ch.force(max(float(lam), 0.0), p))
        return total

    def solve(self, x0: float, v0: float, reference: np.ndarray, disturbance: float,
              u_prev: float, bounds: np.ndarray | None = None) -> LinearMPCSolution:
        """Solve the QP from ``(x0, v0)`` (module docstring).

        Parameters
        ----------
        x0, v0 : float
            Initial state (m, m/s).
        reference : ndarray, shape (T,)
            Position reference for t = 1..T.
        disturbance : float
            Disturbance force ``d`` (N) over the horizon.
        u_prev : float
            Net force applied now (``u_{-1}``), N.
        bounds : ndarray, shape (T, 2), optional
            Input bounds per step; default: :meth:`force_bounds` at the positions the previous
            solution predicted (shifted), or at ``x0`` for every step.
        """
        t0 = time.perf_counter()
        s = self.settings
        T = s.horizon
        ref = np.asarray(reference, dtype=float)
        if ref.shape != (T,) or not np.all(np.isfinite(ref)):
            raise ParameterError(f"reference must be finite with shape ({T},) but has {ref.shape}")
        if bounds is None:
            bounds = self.horizon_bounds(x0, v0)
        bounds = np.asarray(bounds, dtype=float)
        if bounds.shape != (T, 2):
            raise ParameterError(f"bounds must have shape ({T}, 2) but has {bounds.shape}")
        a, ks, c = self._a, self._ks, self._c
        q = np.zeros(self._n)
        q[self._ix] = -2 * s.q_x * ref
        ueq = np.array([self.holding_force(r, disturbance) for r in ref])
        q[self._iu] = -2 * s.r_u * ueq
        q[self._iu[0]] += -2 * s.r_du * u_prev
        q[self._isl] = s.rho
        lo = self._lo0.copy()
        hi = self._hi0.copy()
        e = a * (self._s0 + disturbance)
        rhs_v = np.full(T, e)
        rhs_v[0] += (1.0 - a * c) * v0 - a * ks * x0
        rhs_x = np.zeros(T)
        rhs_x[0] = x0
        lo[0:2 * T:2] = hi[0:2 * T:2] = rhs_v
        lo[1:2 * T:2] = hi[1:2 * T:2] = rhs_x
        lo[2 * T:3 * T] = bounds[:, 0]
        hi[2 * T:3 * T] = bounds[:, 1]
        self._osqp.update(q=q, l=lo, u=hi)
        if self._last is not None:
            w = np.concatenate([
                np.r_[self._last.states[2:, 0], self._last.states[-1, 0]],
                np.r_[self._last.states[2:, 1], self._last.states[-1, 1]],
                np.r_[self._last.forces[1:], self._last.forces[-1]],
                np.r_[self._last.violation[1:], self._last.violation[-1]],
            ])
            self._osqp.warm_start(x=w)
        res = self._osqp.solve(raise_error=False)
        status = str(res.info.status)
        w = res.x
        if w is None or not np.all(np.isfinite(w)):
            raise ParameterError(f"the linear MPC's QP failed: OSQP status {status!r}")
        states = np.zeros((T + 1, 2))
        states[0] = (x0, v0)
        states[1:, 0] = w[self._ix]
        states[1:, 1] = w[self._iv]
        sol = LinearMPCSolution(forces=w[self._iu].copy(), states=states,
                                violation=np.maximum(w[self._isl], 0.0), status=status,
                                iterations=int(res.info.iter),
                                solve_time_s=time.perf_counter() - t0)
        return sol

    def horizon_bounds(self, x0: float, v0: float) -> np.ndarray:
        """Input bounds per step at the predicted positions (module docstring), shape (T, 2).

        Parameters
        ----------
        x0, v0 : float
            Initial state (m, m/s); the first step's bounds are at ``x0`` and ``x0 + dt v0``, the
            later ones at the positions the previous solution predicted (``x0`` without one).
        """
        T = self.settings.horizon
        xs = np.full(T + 1, float(x0))
        xs[1] = x0 + self.dt * v0
        if self._last is not None:
            xs[1:T] = self._last.states[2:, 0]
            xs[T] = self._last.states[-1, 0]
            xs[1] = x0 + self.dt * v0
        return np.array([self.force_bounds(float(xs[t]), float(xs[t + 1])) for t in range(T)])

    # --- the protocol ---------------------------------------------------------------------------
    def step(self, measurement: Measurement) -> np.ndarray | tuple[np.ndarray, ...]:
        """One control instant: estimate, predict over the delay, solve, quantize.

        Parameters
        ----------
        measurement : Measurement
            Position (and velocity, if measured), the commanded and the effective patterns.

        Returns
        -------
        ndarray or tuple of ndarray
            The pattern (one chain) or the pair of patterns (antagonistic load).
        """
        from dma_opt.control.quantize import align_pattern

        x = float(measurement.position)
        if not math.isfinite(x):
            raise ParameterError(f"measurement.position must be finite but is {x!r}")
        vmeas = measurement.velocity
        if self._previous is None:
            if measurement.commanded:
                self._previous = tuple(np.asarray(p, dtype=np.int64)
                                       for p in measurement.commanded)
            else:
                self._previous = tuple(np.zeros(ch.n_units, dtype=np.int64) for ch in self.chains)
            self._initial = self._previous
        # what acts over the next step: measured, or (a device that does not sense its motor
        # units) the command issued delay_steps instants ago, as the delay model has it; the
        # last command has not acted yet (see HybridMPC.step)
        if measurement.effective:
            acting = tuple(np.asarray(p, dtype=np.int64) for p in measurement.effective)
        elif self.delay_steps > 0:
            acting = self._queue[0] if len(self._queue) == self.delay_steps else self._initial
        else:
            acting = self._previous
        last = self._last_acting if self._last_acting is not None else acting
        obs = self.observer if vmeas is not None else self._observer_pos
        switched = not all(np.array_equal(a, b) for a, b in zip(last, acting, strict=True))
        z = obs.update(x, None if vmeas is None else float(vmeas), last if obs.started else None,
                       hold_disturbance=switched)
        self._last_acting = acting
        vh = float(vmeas) if vmeas is not None else float(z[1])
        dh = (float(z[2]) if self.estimate_disturbance else 0.0) + self.disturbance
        pm = self.model
        xp, vp = x, vh
        if self.delay_steps > 0:
            inflight = list(self._queue)
            while len(inflight) < self.delay_steps:
                inflight.insert(0, acting)
            for pats in inflight[-self.delay_steps:]:
                xp, vp = pm.step(xp, vp, pats if len(pats) > 1 else pats[0], dh)
        t = float(measurement.t)
        T = self.settings.horizon
        t_eff = t + self.delay_steps * self.dt
        ref = np.array([self._ref_fn(t_eff + (i + 1) * self.dt) for i in range(T)], dtype=float)
        for r in ref:
            self._check_reference(float(r))
        u_prev = self._net_force(float(xp), self._previous)
        bounds = self.horizon_bounds(float(xp), float(vp))
        sol = self.solve(float(xp), float(vp), ref, dh, u_prev, bounds)
        self._last = sol
        u0 = float(sol.forces[0])
        # the pattern acts from the predicted state (xp, vp): pull-out is tested at the chain
        # lengths there and one step on; one chain is also tested at the measured length when
        # that is the longer (a margin against the prediction's error, which lets a lagging
        # hanging mass pull out otherwise)
        x_next = float(xp) + self.dt * float(vp)
        if self.form.n_chains == 1:
            a, b = self.form.alpha[0], self.form.beta[0]
            x_next = max(x, x_next, key=lambda y: a + b * y)
        qz = self.quantizer.quantize_net(u0, float(xp), self._previous, x_next)
        pats = tuple(np.asarray(p, dtype=np.int64) for p in qz.patterns)
        pats = tuple(align_pattern(pv, p, ch.identical)
                     for pv, p, ch in zip(self._previous, pats, self.chains, strict=True))
        self._previous = pats
        if self.delay_steps > 0:
            self._queue.append(pats)
        info = LinearMPCStepRecord(
            t=t, x_hat=x, v_hat=vh, d_hat=dh, x_pred=float(xp), v_pred=float(vp),
            reference=float(ref[0]), force=u0, force_lo=float(bounds[0, 0]),
            force_hi=float(bounds[0, 1]), status=str(sol.status), iterations=int(sol.iterations),
            solve_time_s=float(sol.solve_time_s), violation=float(sol.violation.max()),
            pattern=pattern_tuple(pats))
        self.last_info = info
        self.records.append(info)
        return pats if len(pats) > 1 else pats[0]
