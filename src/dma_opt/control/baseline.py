r"""The paper's baseline controller: SEA observer + full-state feedback + quantization (Sec. 3.3).

Per control instant ``t`` (period ``dt``), with the measured position ``x_t`` only:

1. Observer correction (:class:`~dma_opt.control.observer.LuenbergerObserver`):
   ``hat z = (hat x, hat v[, hat d])``.
2. SEA state feedback on the motor position:
   ``y_t = y_eq(x_ref, hat d) - K_fb (hat z_{1:2} - (x_ref, 0))``, with
   ``y_eq = x_ref + (k_s x_ref - s_0 - hat d) / K`` (:meth:`SEAModel.equilibrium_input`).
3. The net actuator force that asks for at the measured position: ``G = K (y_t - x_t)``.
   Whatever the load, the quantizer (:func:`~dma_opt.control.quantize.make_quantizer`) looks
   for the pattern per chain whose net force ``sum_c sigma_c F_c`` is nearest ``G`` (one chain
   pulling towards ``-x``, as the return spring's and the hanging mass's, must give ``u = -G``).
4. Quantization (Method I or II, :mod:`dma_opt.control.quantize`), never choosing a pattern that
   would be pulled out at ``max(x_t, x_t + dt hat v)`` (``pullout_lookahead``) or at ``x_t``.
5. Observer prediction with the motor position the applied pattern realises at ``x_t``:
   ``y_real = x_t + G_real / K``, ``G_real`` the exact net force of that pattern (or pair).

Gains: ``"place"`` puts the closed-loop poles of ``A - B K_fb`` and the observer poles of
``A - L C`` (continuous-time poles ``s`` mapped by ``z = exp(s dt)``); ``"lqr"`` uses a discrete
LQR gain and, with ``kalman``, the steady Kalman gain.  The chosen gains are in
:attr:`BaselineController.design`.

Each step leaves ``last_info`` (a :class:`~dma_opt.control.records.BaselineStepRecord`, kept by
the closed-loop harness) with the estimate, the command, the produced force and whether the
command saturated.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dma_opt.control.feedback import (
    Gain,
    continuous_to_discrete_poles,
    dlqr,
    kalman_gain,
    observer_place,
    place,
)
from dma_opt.control.observer import LuenbergerObserver
from dma_opt.control.quantize import LookupTable, Quantizer, align_pattern, make_quantizer
from dma_opt.control.records import BaselineStepRecord, StepRecords, pattern_tuple
from dma_opt.control.sea import DiscreteSEA, SEAModel
from dma_opt.errors import ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load, as_chains
from dma_opt.sim.protocol import Measurement

PAPER_START_ONE_CHAIN = 0.095
"""The paper's start for a one-chain load (Figs. 10 and 12): at rest at 95 mm."""
PAPER_START_PAIR = 0.090
"""The paper's start for the antagonistic pair (Fig. 15): chain A at 90 mm."""
PAPER_REFERENCE_PAIR = 0.095
"""The paper's reference for the pair (Fig. 15): the symmetric point, 95 mm."""


def paper_scenario(n_chains: int, reference: float) -> tuple[float, float]:
    """The start and reference of the paper's baseline runs for a load of ``n_chains`` chains.

    A one-chain load starts at rest at :data:`PAPER_START_ONE_CHAIN` and regulates to
    ``reference`` (the configuration's, 90 mm by default, as in Figs. 10 and 12); the pair starts
    at :data:`PAPER_START_PAIR` and regulates to :data:`PAPER_REFERENCE_PAIR` (Fig. 15).

    Parameters
    ----------
    n_chains : int
        Chains of the load (1 or 2).
    reference : float
        The one-chain reference in m.

    Returns
    -------
    tuple of float
        ``(x0, reference)`` in m.
    """
    if n_chains == 2:
        return PAPER_START_PAIR, PAPER_REFERENCE_PAIR
    if n_chains == 1:
        return PAPER_START_ONE_CHAIN, float(reference)
    raise ParameterError(f"n_chains must be 1 or 2 but is {n_chains!r}")


@dataclass(frozen=True)
class BaselineSettings:
    """Settings of the baseline controller.

    Attributes
    ----------
    method : {"I", "II"}
        Quantization: constant scaling (I) or lookup table (II).
    reference : float
        Position reference ``x_ref`` in m.
    control_period : float
        ``dt`` in s (the SEA is sampled at it).
    design : {"place", "lqr"}
        Gain design.
    controller_poles : tuple of complex
        Continuous-time closed-loop poles (rad/s) for ``"place"`` (two).
    observer_poles : tuple of complex
        Continuous-time observer poles (rad/s): two, or three with ``estimate_disturbance``.
    lqr_q : tuple of float
        Diagonal state weights ``(q_x, q_v)`` for ``"lqr"`` (on m and m/s).
    lqr_r : float
        Weight on the motor position (m).
    kalman : bool
        With ``"lqr"``: the observer gain is the steady Kalman gain instead of placed poles.
    process_noise : tuple of float
        Kalman process-noise variances (one per state).
    measurement_noise : float
        Kalman position-noise variance (m^2).
    stiffness : str or float
        Nominal SEA stiffness: ``"average"``, ``"taut"`` or a number in N/m.
    estimate_disturbance : bool
        Add a constant-disturbance state to the observer and cancel its estimate (not in the
        paper; off by default so the paper's behaviour is reproduced).
    pullout_lookahead : bool
        Test pull-out at ``max(x_t, x_t + h hat v)`` rather than at ``x_t`` alone.
    pullout_horizon : float or None
        The look-ahead time ``h`` in s (default: one control period; the solenoid switch-on time
        plus a period covers a pattern that takes effect late).
    observer_input : {"effective", "commanded"}
        Which pattern the observer assumes acts over the next step: the plant's effective pattern
        reported in the measurement (falling back to the command when absent) or the new command.
    n_grid : int
        Method II grid points.
    tie_tol : float
        Method II force tie tolerance (N): forces within it of the nearest count as ties and go to
        the fewest toggles, then the lowest level.  The paper's rule is exact ties (the default
        1e-9 N); a few tens of mN act as a dead band that stops chattering between patterns of
        nearly equal force (see ``results/baseline``).
    """

    method: Literal["I", "II"] = "II"
    reference: float = 0.090
    control_period: float = 0.01
    design: Literal["place", "lqr"] = "place"
    controller_poles: tuple[complex, ...] = (-16 + 12j, -16 - 12j)
    observer_poles: tuple[complex, ...] = (-60.0, -70.0)
    lqr_q: tuple[float, float] = (1.0e4, 10.0)
    lqr_r: float = 1.0e3
    kalman: bool = False
    process_noise: tuple[float, ...] = (1e-10, 1e-4)
    measurement_noise: float = 1e-10
    stiffness: str | float = "average"
    estimate_disturbance: bool = False
    pullout_lookahead: bool = True
    pullout_horizon: float | None = None
    observer_input: Literal["effective", "commanded"] = "effective"
    n_grid: int = 1000
    tie_tol: float = 1e-9

    def __post_init__(self) -> None:
        if self.method not in ("I", "II"):
            raise ParameterError(f"method must be 'I' or 'II' but is {self.method!r}")
        if self.design not in ("place", "lqr"):
            raise ParameterError(f"design must be 'place' or 'lqr' but is {self.design!r}")
        if self.observer_input not in ("effective", "commanded"):
            raise ParameterError(
                f"observer_input must be 'effective' or 'commanded' but is {self.observer_input!r}"
            )
        if not np.isfinite(self.reference):
            raise ParameterError(f"reference must be finite but is {self.reference!r}")
        if not np.isfinite(self.control_period) or self.control_period <= 0:
            raise ParameterError(f"control_period must be > 0 but is {self.control_period!r}")
        if self.pullout_horizon is not None and not (
            np.isfinite(self.pullout_horizon) and self.pullout_horizon >= 0
        ):
            raise ParameterError(
                f"pullout_horizon must be >= 0 seconds or None but is {self.pullout_horizon!r}"
            )
        if not (np.isfinite(self.tie_tol) and self.tie_tol >= 0):
            raise ParameterError(f"tie_tol must be >= 0 (N) but is {self.tie_tol!r}")
        n_obs = 3 if self.estimate_disturbance else 2
        if self.design == "place" and len(self.controller_poles) != 2:
            raise ParameterError(
                f"controller_poles must hold 2 poles but holds {len(self.controller_poles)}"
            )
        if not (self.design == "lqr" and self.kalman) and len(self.observer_poles) != n_obs:
            raise ParameterError(
                f"observer_poles must hold {n_obs} poles "
                f"({'with' if self.estimate_disturbance else 'without'} the disturbance state) "
                f"but holds {len(self.observer_poles)}"
            )


@dataclass(frozen=True)
class BaselineDesign:
    """The designed controller: model, gains and poles.

    Attributes
    ----------
    sea : SEAModel
        Continuous SEA model.
    model : DiscreteSEA
        Sampled model the observer runs (with the disturbance state if estimated).
    feedback : Gain
        ``K_fb`` on ``(x, v)`` (for ``y = y_eq - K_fb (z - z_ref)``) and the closed-loop poles.
    observer : Gain
        Predictor gain ``L`` and the observer poles.
    """

    sea: SEAModel
    model: DiscreteSEA
    feedback: Gain
    observer: Gain

    def to_dict(self) -> dict:
        """JSON-ready gains and poles."""
        def cplx(a: np.ndarray) -> list:
            return [[float(np.real(z)), float(np.imag(z))] for z in np.ravel(a)]

        return {
            "nominal_stiffness": self.sea.actuator_stiffness,
            "natural_frequency_rad_s": self.sea.natural_frequency,
            "feedback_gain": np.ravel(self.feedback.gain).tolist(),
            "feedback_poles": cplx(self.feedback.poles),
            "feedback_method": self.feedback.method,
            "observer_gain": np.ravel(self.observer.gain).tolist(),
            "observer_poles": cplx(self.observer.poles),
            "observer_method": self.observer.method,
        }


def design_baseline(
    chains: Chain | Sequence[Chain], load: Load, settings: BaselineSettings
) -> BaselineDesign:
    """Build the SEA model, sample it and design the feedback and observer gains."""
    sea = SEAModel.from_load(chains, load, settings.stiffness)
    dt = settings.control_period
    plant2 = sea.discretize(dt)
    model = sea.discretize(dt, with_disturbance=settings.estimate_disturbance)
    if settings.design == "place":
        fb = place(plant2.A, plant2.B, continuous_to_discrete_poles(settings.controller_poles, dt))
    else:
        fb = dlqr(plant2.A, plant2.B, np.diag(settings.lqr_q), np.array([[settings.lqr_r]]))
    if settings.design == "lqr" and settings.kalman:
        n = model.n_states
        qn = np.asarray(settings.process_noise, dtype=float)
        if qn.size != n:
            raise ParameterError(f"process_noise must hold {n} variances but holds {qn.size}")
        obs = kalman_gain(model.A, model.C, np.diag(qn), np.array([[settings.measurement_noise]]))
    else:
        obs = observer_place(model.A, model.C,
                             continuous_to_discrete_poles(settings.observer_poles, dt))
    return BaselineDesign(sea, model, fb, obs)


class BaselineController:
    """The paper's controller behind the common protocol (``reset()``, ``step(measurement)``).

    Only ``measurement.position`` is used (the paper measures the load position alone; a measured
    velocity is ignored), plus ``commanded`` on the first call (toggle reference) and ``effective``
    (what the observer assumes acts over the next step, see ``observer_input``).  For identical
    units the returned pattern is reordered so that the solenoids toggle least
    (:func:`~dma_opt.control.quantize.align_pattern`).

    Parameters
    ----------
    chains : Chain or sequence of Chain
        One chain per chain of the load (a single Chain for a one-chain load).
    load : Load
        Any load of :mod:`dma_opt.model.loads`.
    settings : BaselineSettings, optional
    tables : LookupTable or tuple of LookupTable, optional
        Prebuilt Method II tables (one per chain); built when omitted.

    Attributes
    ----------
    design : BaselineDesign
        Gains and poles.
    last_info : BaselineStepRecord or None
        The record of the latest step.
    records : StepRecords
        Every step's :class:`~dma_opt.control.records.BaselineStepRecord` since the last reset.
    """

    def __init__(
        self,
        chains: Chain | Sequence[Chain],
        load: Load,
        settings: BaselineSettings | None = None,
        tables: LookupTable | Sequence[LookupTable] | None = None,
    ) -> None:
        self.settings = settings or BaselineSettings()
        self.chains: tuple[Chain, ...] = as_chains(chains, load)
        self.load = load
        s = self.settings
        self.design = design_baseline(self.chains, load, s)
        # one table serves identical chains (checked against each)
        self.quantizer: Quantizer = make_quantizer(
            self.chains, load, s.method,
            None if tables is None else (tables if isinstance(tables, LookupTable)
                                         else tuple(tables)),
            True, s.tie_tol, n_points=s.n_grid)
        n = self.design.model.n_states
        self.observer = LuenbergerObserver(self.design.model, self.design.observer.gain)
        self._n = n
        self.reset()

    def reset(self) -> None:
        """Forget the estimate and the history (the next measurement initialises the observer)."""
        self._started = False
        self._previous: tuple[np.ndarray, ...] | None = None
        self.records: StepRecords = StepRecords()
        self.last_info: BaselineStepRecord | None = None

    # ----------------------------------------------------------------------------------------
    def _net_force(self, x: float, patterns: Sequence[np.ndarray]) -> float:
        """Exact net actuator force on the mass (``sum_c sigma_c F_c``) at position ``x``."""
        total = 0.0
        form = self.load.form
        for chain, sign, lam, p in zip(self.chains, form.sigma, form.chain_lengths(x),
                                       patterns, strict=True):
            total += sign * float(chain.force(max(float(lam), 0.0), p))
        return total

    def step(self, measurement: Measurement) -> np.ndarray | tuple[np.ndarray, ...]:
        """One control instant: estimate, feedback, quantize; returns the pattern (or pair)."""
        s = self.settings
        sea = self.design.sea
        x = float(measurement.position)
        if not np.isfinite(x):
            raise ParameterError(f"measurement.position must be finite but is {x!r}")
        if not self._started:
            z0 = np.zeros(self._n)
            z0[0] = x
            self.observer.reset(z0)
            if measurement.commanded:
                self._previous = tuple(np.asarray(p, dtype=np.int64) for p in measurement.commanded)
            self._started = True
        z = self.observer.correct(x)
        xh, vh = float(z[0]), float(z[1])
        dh = float(z[2]) if s.estimate_disturbance else 0.0
        y_eq = sea.equilibrium_input(s.reference, dh)
        y = y_eq - float(self.design.feedback.gain[0] @ (z[:2] - np.array([s.reference, 0.0])))
        G = sea.net_force(x, y)
        h = s.control_period if s.pullout_horizon is None else s.pullout_horizon
        x_next = x + h * vh if s.pullout_lookahead else None
        q = self.quantizer.quantize_net(G, x, self._previous, x_next)
        pats = tuple(np.asarray(p, dtype=np.int64) for p in q.patterns)
        produced = q.force
        command = G
        if self._previous is not None:
            pats = tuple(align_pattern(pv, p, ch.identical)
                         for pv, p, ch in zip(self._previous, pats, self.chains, strict=True))
        # the pattern the observer assumes over the next step
        if s.observer_input == "effective" and measurement.effective:
            acting = tuple(np.asarray(p) for p in measurement.effective)
        else:
            acting = pats
        G_real = self._net_force(x, acting)
        self.observer.predict(sea.motor_position(x, G_real))
        self._previous = pats
        info = BaselineStepRecord(
            t=float(measurement.t), x_hat=xh, v_hat=vh, d_hat=dh, motor_position=float(y),
            command=float(command), force=float(produced), error=float(produced - command),
            saturated=q.saturated, n_allowed=int(q.n_allowed), pattern=pattern_tuple(pats),
        )
        self.last_info = info
        self.records.append(info)
        return pats if len(pats) > 1 else pats[0]

    def history(self) -> dict[str, np.ndarray]:
        """The step records as arrays, one per field (``pattern``: (n, n_chains, P))."""
        if not self.records:
            return {}
        from dataclasses import fields

        return {f.name: self.records.column(f.name) for f in fields(BaselineStepRecord)}
