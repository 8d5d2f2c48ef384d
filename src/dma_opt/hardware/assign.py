r"""Assignment of counts (motor units on per unit) to exactly which motor units are on.

A controller plans counts ``n_{k,c,i}``; the solenoids need a set ``S_{k,c,i}`` of motor units
with ``|S| = n``.  :class:`Assigner` chooses, step by step and unit by unit, among the sets
allowed (healthy motor units only; under the duty limit; within the force tolerance) the one
minimising, in this order:

1. the toggles from the previous step, ``|S \triangle S_{k-1}|``;
2. the number of toggled motor units whose last switch has not completed yet
   (``switch_on_time`` after an on-switch, ``switch_off_time`` after an off);
3. the accumulated on-time of the motor units in ``S`` (thermal duty: on-time is spread
   evenly over a unit's motor units);
4. the sorted indices of ``S`` (lexicographically; deterministic).

Without a force tolerance every healthy set of size ``n`` is allowed and the minimum toggle count
is ``|S_{k-1} \setminus E| + | n - |S_{k-1} \cap E| |`` (``E`` the motor units allowed now): keep
the allowed motor units that were on and switch on or off the difference.  This greedy choice is
what :meth:`Assigner.step` does, picking whom to switch by criteria 2-4.

Duty limit: with ``duty_limit = d < 1`` and ``duty_window = W`` steps, a motor unit is allowed on
at step ``k`` only if it was on at most ``floor(d W) - 1`` of the steps ``k-W+1 .. k-1``; when too
few are allowed, :class:`~dma_opt.errors.InfeasibleError` names the step and unit.

Force tolerance (per-lobe parameters from identification): the controller plans with the
count convention (the first ``n`` healthy motor units, :meth:`dma_opt.model.Chain.active_masks`).
A set ``S`` is allowed only if the unit's force-length law stays within ``tol`` of the planned
one at every length,

.. math::  \sup_{l \ge 0} |F_i(l; S) - F_i(l; S^{plan})| \le tol,

evaluated exactly at the breakpoints (the rest lengths) and beyond the last one, where both laws
are affine with the same slope.  For units in series the bound carries over to the chain: if every
unit's law is within ``tol`` of its planned law then the chain force at every chain length is
within ``tol`` of the planned chain force (each unit's length at force ``F + tol`` is at least its
planned length at ``F``, so the chain cannot be longer at the higher force).  The planned set is
always allowed, so there is always a choice.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dma_opt.errors import InfeasibleError, ParameterError, PatternError
from dma_opt.model.chain import Chain

__all__ = ["Assigner", "AssignmentSettings", "assign_counts", "unit_force_deviation"]


@dataclass(frozen=True)
class AssignmentSettings:
    """How counts become motor units.

    Attributes
    ----------
    duty_limit : float
        Largest fraction of the last ``duty_window`` steps a motor unit may be on, in (0, 1]
        (1: no limit).
    duty_window : int
        Length of the duty window in steps (>= 1).
    force_tolerance : float or None
        Largest deviation (N) of a unit's force-length law from the planned one; None: any set
        of healthy motor units is allowed (exact when a unit's lobes are identical).
    switch_on_time, switch_off_time : float
        Solenoid delays in s, for criterion 2 (prefer motor units whose last switch completed).
    """

    duty_limit: float = 1.0
    duty_window: int = 100
    force_tolerance: float | None = None
    switch_on_time: float = 0.030
    switch_off_time: float = 0.015

    def __post_init__(self) -> None:
        if not (0 < self.duty_limit <= 1):
            raise ParameterError(f"duty_limit must be in (0, 1] but is {self.duty_limit!r}")
        if isinstance(self.duty_window, bool) or int(self.duty_window) != self.duty_window \
                or self.duty_window < 1:
            raise ParameterError(f"duty_window must be an integer >= 1 but is "
                                 f"{self.duty_window!r}")
        if self.force_tolerance is not None and not (math.isfinite(self.force_tolerance)
                                                     and self.force_tolerance >= 0):
            raise ParameterError(f"force_tolerance must be a number >= 0 (N) or None but is "
                                 f"{self.force_tolerance!r}")
        for name in ("switch_on_time", "switch_off_time"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"{name} must be >= 0 (s) but is {v!r}")


def unit_force_deviation(chain: Chain, unit: int, a: np.ndarray, b: np.ndarray) -> float:
    r"""``sup_l |F_i(l; a) - F_i(l; b)|`` for two activity masks of unit ``unit`` (exact).

    ``F_i(l; S) = sum_j k_j max(0, l - r_j(S))`` is piecewise linear with breakpoints at the rest
    lengths; the difference of two such laws is piecewise linear with breakpoints in the union,
    and constant beyond the largest, so its supremum is its largest magnitude at those points.

    Parameters
    ----------
    chain : Chain
        The chain.
    unit : int
        Unit index.
    a, b : ndarray of bool, shape (N_i,)
        Activity masks of the unit's motor units.

    Returns
    -------
    float
        The largest force difference in N.
    """
    u = chain.units[unit]
    ra = u.rest_lengths(np.asarray(a, dtype=bool))
    rb = u.rest_lengths(np.asarray(b, dtype=bool))
    pts = np.unique(np.concatenate([ra, rb, [float(max(ra.max(), rb.max())) + 1.0]]))
    return float(np.max(np.abs(u.force(pts, a) - u.force(pts, b))))


class Assigner:
    """Step-by-step assignment of counts to motor units (see the module docstring).

    Parameters
    ----------
    chains : Chain or sequence of Chain
        The actuator (chain A, or chains A and B).
    control_period : float
        Time between steps in s (for the switching criterion).
    settings : AssignmentSettings, optional
        Duty limit, force tolerance, switching times.
    initial : sequence of ndarray, optional
        Solenoid state before the first step, one (P, N) mask per chain; default all off.
    """

    def __init__(self, chains: Chain | Sequence[Chain], control_period: float,
                 settings: AssignmentSettings | None = None,
                 initial: Sequence[np.ndarray] | None = None) -> None:
        self.chains = (chains,) if isinstance(chains, Chain) else tuple(chains)
        if not (math.isfinite(control_period) and control_period > 0):
            raise ParameterError(f"control_period must be > 0 (s) but is {control_period!r}")
        self.control_period = float(control_period)
        self.settings = settings or AssignmentSettings()
        self.N = max(c.max_motor_units for c in self.chains)
        self.P = max(c.n_units for c in self.chains)
        self._initial = initial
        self._allowed_cache: dict[tuple[int, int, int], list[tuple[int, ...]]] = {}
        self.reset()

    def reset(self) -> None:
        """Back to the initial state (all off unless ``initial`` was given)."""
        C = len(self.chains)
        shape = (C, self.P, self.N)
        self.mask = np.zeros(shape, dtype=bool)
        if self._initial is not None:
            for c, m in enumerate(self._initial):
                m = np.asarray(m, dtype=bool)
                self.mask[c, : m.shape[0], : m.shape[1]] = m
        self.on_steps = np.zeros(shape, dtype=np.int64)  # accumulated on-time (steps)
        self.last_toggle = np.full(shape, -np.inf)  # time of the last toggle (s)
        self.last_dur = np.zeros(shape)  # its switch time (s)
        W = self.settings.duty_window
        self._hist = np.zeros((W, *shape), dtype=bool)  # ring buffer of the last W masks
        self.k = 0
        self.extra_toggles = 0
        self.failed = np.zeros(shape, dtype=bool)
        self.valid = np.zeros(shape, dtype=bool)
        for c, ch in enumerate(self.chains):
            for i, u in enumerate(ch.units):
                self.valid[c, i, : u.n_motor_units] = True
                self.failed[c, i, : u.n_motor_units] = u.failed_mask

    def mark_failed(self, chain: int, unit: int, motor_unit: int) -> None:
        """Never use this motor unit again (a fault reported during a run).

        Parameters
        ----------
        chain, unit, motor_unit : int
            Which motor unit (chain index, unit index, motor-unit index).
        """
        self.failed[chain, unit, motor_unit] = True
        self._allowed_cache.clear()  # its sets were drawn from the healthy motor units

    def healthy_counts(self) -> list[np.ndarray]:
        """Healthy motor units per unit, one array (P_c,) per chain."""
        ok = self.valid & ~self.failed
        return [ok[c, : ch.n_units].sum(axis=-1) for c, ch in enumerate(self.chains)]

    def state(self) -> dict[str, object]:
        """A copy of the step-to-step state (for :meth:`restore`: redo a step)."""
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in vars(self).items()
                if k in ("mask", "on_steps", "last_toggle", "last_dur", "_hist", "k",
                         "extra_toggles")}

    def restore(self, state: dict[str, object]) -> None:
        """Back to a :meth:`state` (the failed motor units stay failed).

        Parameters
        ----------
        state : dict
            From :meth:`state`.
        """
        for k, v in state.items():
            setattr(self, k, v.copy() if isinstance(v, np.ndarray) else v)

    def _allowed_sets(self, c: int, i: int, n: int) -> list[tuple[int, ...]] | None:
        """Sets of size n within the force tolerance (None: no tolerance, greedy)."""
        tol = self.settings.force_tolerance
        ch = self.chains[c]
        if tol is None or ch.units[i].is_uniform:
            return None
        key = (c, i, n)
        hit = self._allowed_cache.get(key)
        if hit is not None:
            return hit
        u = ch.units[i]
        healthy = np.flatnonzero(~self.failed[c, i, : u.n_motor_units])
        plan = np.zeros(u.n_motor_units, dtype=bool)
        plan[healthy[:n]] = True
        out = []
        for S in itertools.combinations(healthy.tolist(), n):
            m = np.zeros(u.n_motor_units, dtype=bool)
            m[list(S)] = True
            if unit_force_deviation(ch, i, m, plan) <= tol + 1e-12:
                out.append(S)
        self._allowed_cache[key] = out
        return out

    def step(self, counts: Sequence[np.ndarray], t: float | None = None) -> np.ndarray:
        """Assign one step's counts; returns the (C, P, N) mask (and makes it the new state).

        Parameters
        ----------
        counts : sequence of ndarray
            Counts per unit, one array (P,) per chain.
        t : float, optional
            The step's time in s (default ``k * control_period``).

        Raises
        ------
        PatternError
            A count is negative or above the unit's healthy motor units.
        InfeasibleError
            The duty limit leaves fewer allowed motor units than the count (names step, unit).
        """
        s = self.settings
        tk = self.k * self.control_period if t is None else float(t)
        if len(counts) != len(self.chains):
            raise PatternError(f"counts must give {len(self.chains)} array(s), one per chain, "
                               f"but give {len(counts)}")
        W = s.duty_window
        cap = math.floor(s.duty_limit * W + 1e-9) if s.duty_limit < 1 else W
        recent = self._hist.sum(axis=0) - self._hist[self.k % W]  # on-steps in k-W+1..k-1
        settled = tk - self.last_toggle >= self.last_dur - 1e-12
        new = np.zeros_like(self.mask)
        for c, ch in enumerate(self.chains):
            cnt = np.asarray(counts[c])
            if cnt.shape != (ch.n_units,) or cnt.dtype.kind not in "iu":
                if cnt.shape == (ch.n_units,) and cnt.dtype.kind == "f" and \
                        np.all(cnt == np.round(cnt)):
                    cnt = cnt.astype(np.int64)
                else:
                    got = cnt.tolist() if cnt.dtype != object else list(cnt)
                    raise PatternError(f"step {self.k}: counts[{c}] must be {ch.n_units} "
                                       f"integers (one per unit of chain {'AB'[c]}) but is "
                                       f"{got}")
            for i, u in enumerate(ch.units):
                n = int(cnt[i])
                Ni = u.n_motor_units
                healthy = ~self.failed[c, i, :Ni]
                if n < 0 or n > int(healthy.sum()):
                    raise PatternError(f"step {self.k}: counts[{c}][{i}] = {n} but unit {i} has "
                                       f"{int(healthy.sum())} healthy motor units")
                allowed = healthy & (recent[c, i, :Ni] + 1 <= cap)
                if int(allowed.sum()) < n:
                    raise InfeasibleError(
                        f"step {self.k}: chain {'AB'[c]} unit {i} needs {n} motor units on but "
                        f"only {int(allowed.sum())} are healthy and under the duty limit "
                        f"{s.duty_limit:g} over {W} steps")
                prev = self.mask[c, i, :Ni]
                sets = self._allowed_sets(c, i, n)
                if sets is None:
                    sel = self._greedy(prev, allowed, n, settled[c, i, :Ni],
                                       self.on_steps[c, i, :Ni])
                else:
                    sel = self._best_of(sets, prev, allowed, settled[c, i, :Ni],
                                        self.on_steps[c, i, :Ni])
                    if sel is None:
                        raise InfeasibleError(
                            f"step {self.k}: chain {'AB'[c]} unit {i}: no set of {n} motor units "
                            f"is within force tolerance {s.force_tolerance} N and the duty limit")
                new[c, i, :Ni] = sel
        self._commit(new, tk)
        return new.copy()

    def record(self, mask: np.ndarray, t: float | None = None) -> None:
        """Take ``mask`` as the next step's state without choosing it, updating the history
        (toggle times, on-time, the duty window) exactly as :meth:`step` does: to continue
        from states assigned elsewhere (the schedule being played when a motor unit fails).

        Parameters
        ----------
        mask : ndarray of bool, shape (C, P, N)
            The state.
        t : float, optional
            The step's time in s (default ``k * control_period``).
        """
        m = np.asarray(mask, dtype=bool)
        if m.shape != self.mask.shape:
            raise PatternError(f"mask must have shape {self.mask.shape} but has {m.shape}")
        self._commit(m.copy(), self.k * self.control_period if t is None else float(t))

    def _commit(self, new: np.ndarray, tk: float) -> None:
        """``new`` becomes the state of step ``k`` at time ``tk``."""
        s = self.settings
        ch_mask = new != self.mask
        lower = int(np.sum(np.abs(new.sum(-1) - self.mask.sum(-1))))
        self.extra_toggles += int(ch_mask.sum()) - lower
        self.last_toggle = np.where(ch_mask, tk, self.last_toggle)
        self.last_dur = np.where(ch_mask, np.where(new, s.switch_on_time, s.switch_off_time),
                                 self.last_dur)
        self.on_steps += new
        self._hist[self.k % s.duty_window] = new
        self.mask = new
        self.k += 1

    @staticmethod
    def _greedy(prev: np.ndarray, allowed: np.ndarray, n: int, settled: np.ndarray,
                on_steps: np.ndarray) -> np.ndarray:
        keep = prev & allowed
        m = int(keep.sum())
        sel = keep.copy()
        if m < n:  # switch on n - m: settled first, least on-time, lowest index
            cand = np.flatnonzero(allowed & ~prev)
            order = sorted(cand, key=lambda j: (not settled[j], on_steps[j], j))
            sel[order[: n - m]] = True
        elif m > n:  # switch off m - n: settled first, most on-time, highest index
            cand = np.flatnonzero(keep)
            order = sorted(cand, key=lambda j: (not settled[j], -on_steps[j], -j))
            sel[order[: m - n]] = False
        return sel

    @staticmethod
    def _best_of(sets: list[tuple[int, ...]], prev: np.ndarray, allowed: np.ndarray,
                 settled: np.ndarray, on_steps: np.ndarray) -> np.ndarray | None:
        best = None
        best_key = None
        for S in sets:
            m = np.zeros_like(prev)
            m[list(S)] = True
            if (m & ~allowed).any():
                continue
            tog = m != prev
            key = (int(tog.sum()), int((tog & ~settled).sum()), int(on_steps[m].sum()), S)
            if best_key is None or key < best_key:
                best, best_key = m, key
        return best


def assign_counts(
    chains: Chain | Sequence[Chain],
    counts: np.ndarray,
    control_period: float,
    settings: AssignmentSettings | None = None,
    *,
    times: np.ndarray | None = None,
    initial: Sequence[np.ndarray] | None = None,
) -> np.ndarray:
    """Assign a whole table of counts (K, C, P) to masks (K, C, P, N) with :class:`Assigner`.

    Parameters
    ----------
    chains : Chain or sequence of Chain
        The actuator.
    counts : array_like, shape (K, C, P) or (K, P) for one chain
        Counts per step, chain and unit.
    control_period : float
        Step length in s.
    settings : AssignmentSettings, optional
        See :class:`AssignmentSettings`.
    times : ndarray, optional
        Step times (default ``k * control_period``).
    initial : sequence of ndarray, optional
        Solenoid state before step 0.

    Returns
    -------
    ndarray of bool, shape (K, C, P, N)
    """
    a = Assigner(chains, control_period, settings, initial)
    arr = np.asarray(counts)
    if arr.ndim == 2:
        arr = arr[:, None, :]
    if arr.ndim != 3 or arr.shape[1] != len(a.chains):
        raise PatternError(f"counts must have shape (K, {len(a.chains)}, P) but has {arr.shape}")
    out = np.zeros((arr.shape[0], len(a.chains), a.P, a.N), dtype=bool)
    for k in range(arr.shape[0]):
        out[k] = a.step(list(arr[k]), None if times is None else float(times[k]))
    return out
