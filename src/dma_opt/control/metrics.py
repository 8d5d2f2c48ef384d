r"""Closed-loop performance metrics of a :class:`~dma_opt.sim.trajectory.Trajectory`.

The baseline rows of every controller comparison are computed here, so that the baseline and the
MPC are measured the same way.  With ``x_ref`` the reference and the final window the last
``window`` seconds of the run:

* ``radius``: the radius of the neighbourhood of ``(x_ref, 0)`` the state ends in, in the phase
  plane scaled to a circle: ``max sqrt((x - x_ref)^2 + (v / omega)^2)`` over the window
  (``omega`` the actuator's taut natural frequency unless given), in m;
* ``position_radius``: ``max |x - x_ref|`` over the window, m; ``offset``: the window mean of
  ``x - x_ref``; ``limit_cycle_amplitude``: half the peak-to-peak ``x`` over the window, m;
* ``settling_time``: the first time after which ``|x - x_ref| <= band`` for the rest of the run,
  if that rest lasts at least the window (``inf`` otherwise: a run that enters the band only in
  its last moments, or never, has not shown that it stays); ``final_centre``: the window mean of ``x``, and
  ``settling_time_neighbourhood``: the first time after which ``|x - final_centre|`` stays within
  ``max(band, 1.05 max_window |x - final_centre|)`` (how long it takes to reach the neighbourhood
  or limit cycle it ends in, wherever that is: with an offset it is not the reference);
* ``toggles_per_second``: solenoid state changes commanded per second (each coil switched on or
  off counts one);
* ``coil_on_time``: coil-seconds energised (sum over coils of the commanded on-time); the
  electrical energy is this times the coil power, which is hardware-specific (``coil_power``);
* ``switch_work``: mechanical energy the solenoid switches put into the lobes (J), and
  ``pullouts``: pull-out events (each one is a constraint violation of the canonical problem);
  ``latch_failures``: the other way motor units drop out, ``latch_failed`` events of the plant
  (a switch completes and leaves an active lobe above its holding force: a unit switched on at
  a length where it cannot latch, or the lobes left after a switch-off overloaded).  A motor unit
  that dropped out either way stays inactive until it is commanded off and on again;
* ``saturated_fraction``: steps whose record says the command saturated (when recorded).

Sample the trajectory finely (``run_closed_loop(..., sample_dt=1e-3)``) so that the window extrema
are not missed between events.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass

import numpy as np

from dma_opt.errors import ParameterError


@dataclass(frozen=True)
class TrajectoryMetrics:
    """Closed-loop metrics (see the module docstring for the definitions)."""

    reference: float
    duration: float
    window: float
    radius: float
    position_radius: float
    offset: float
    limit_cycle_amplitude: float
    settling_time: float
    band: float
    final_centre: float
    settling_time_neighbourhood: float
    toggles: int
    toggles_per_second: float
    coil_on_time: float
    energy_electrical: float
    mean_level: float
    switch_work: float
    pullouts: int
    saturated_fraction: float
    latch_failures: int

    def to_dict(self) -> dict:
        """Plain dict (floats and ints)."""
        return asdict(self)


def _settling(t: np.ndarray, err: np.ndarray, band: float, stay: float) -> float:
    """First time after which ``err <= band`` to the end, if it stays there ``stay`` s or more."""
    outside = np.flatnonzero(err > band)
    if outside.size == 0:
        return float(t[0])
    last = outside[-1]
    if last == t.size - 1 or t[-1] - t[last + 1] < stay:
        return math.inf  # never in the band at the end, or only for the last moments
    return float(t[last + 1])


def trajectory_metrics(
    traj: object,
    reference: float,
    *,
    window: float | None = None,
    band: float = 1e-3,
    omega: float | None = None,
    coil_power: float | None = None,
) -> TrajectoryMetrics:
    """Metrics of a closed-loop trajectory.

    Parameters
    ----------
    traj : Trajectory
        From :func:`dma_opt.sim.closed_loop.run_closed_loop`.
    reference : float
        ``x_ref`` in m.
    window : float, optional
        Length of the final window in s (default: the last quarter of the run).
    band : float
        Settling band in m (default 1 mm).
    omega : float, optional
        Phase-plane scaling in rad/s (default ``sqrt((k_s + sum_c K_taut,c) / m)``).
    coil_power : float, optional
        Power of one energised coil in W; gives ``energy_electrical`` (else ``nan``).
    """
    t = np.asarray(traj.t, dtype=float)  # type: ignore[attr-defined]
    x = np.asarray(traj.x, dtype=float)  # type: ignore[attr-defined]
    v = np.asarray(traj.v, dtype=float)  # type: ignore[attr-defined]
    if t.size < 2:
        raise ParameterError("traj must hold at least two recorded instants")
    if not np.isfinite(reference):
        raise ParameterError(f"reference must be finite but is {reference!r}")
    if not band > 0:
        raise ParameterError(f"band must be > 0 (m) but is {band!r}")
    duration = float(t[-1] - t[0])
    win = duration / 4 if window is None else float(window)
    if not 0 < win <= duration:
        raise ParameterError(f"window must be in (0, {duration}] s but is {window!r}")
    load = traj.load  # type: ignore[attr-defined]
    chains = traj.chains  # type: ignore[attr-defined]
    if omega is None:
        from dma_opt.control.sea import taut_stiffness

        K = sum(taut_stiffness(c) for c in chains)
        omega = math.sqrt((load.spring_stiffness + K) / load.mass)
    w = t >= t[-1] - win
    ex = x - reference
    r = np.sqrt(ex**2 + (v / omega) ** 2)
    pos_r = float(np.max(np.abs(ex[w])))
    centre = float(np.mean(x[w]))
    dc = np.abs(x - centre)
    band_c = max(float(band), 1.05 * float(np.max(dc[w])))
    # toggles: consecutive commanded solenoid states
    seq = traj.command_masks_seq  # type: ignore[attr-defined]
    toggles = 0
    for a, b in itertools.pairwise(seq):
        toggles += int(sum(np.count_nonzero(ma ^ mb) for ma, mb in zip(a, b, strict=True)))
    on = float(sum(traj.solenoid_on_time(c).sum() for c in range(len(chains))))  # type: ignore[attr-defined]
    steps = traj.steps  # type: ignore[attr-defined]
    sat = [s.info.get("saturated", "") if isinstance(s.info, dict) else s.info.saturated
           for s in steps
           if isinstance(s.info, dict) or hasattr(s.info, "saturated")]
    sat_frac = float(np.mean([bool(s) for s in sat])) if sat else math.nan
    pullouts = len(traj.events_of("pullout"))  # type: ignore[attr-defined]
    latch_failures = len(traj.events_of("latch_failed"))  # type: ignore[attr-defined]
    return TrajectoryMetrics(
        reference=float(reference),
        duration=duration,
        window=win,
        radius=float(np.max(r[w])),
        position_radius=pos_r,
        offset=float(np.mean(ex[w])),
        limit_cycle_amplitude=float(0.5 * (np.max(x[w]) - np.min(x[w]))),
        settling_time=_settling(t, np.abs(ex), band, win),
        band=float(band),
        final_centre=centre,
        settling_time_neighbourhood=_settling(t, dc, band_c, win),
        toggles=toggles,
        toggles_per_second=toggles / duration if duration > 0 else math.nan,
        coil_on_time=on,
        energy_electrical=on * coil_power if coil_power is not None else math.nan,
        mean_level=on / duration if duration > 0 else math.nan,
        switch_work=float(traj.work_switch[-1]),  # type: ignore[attr-defined]
        pullouts=pullouts,
        saturated_fraction=sat_frac,
        latch_failures=latch_failures,
    )
