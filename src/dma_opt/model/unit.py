r"""One actuation unit: N motor units (solenoids), each driving a tension-only spring lobe.

Lobe ``j`` of a unit of length ``l`` carries

.. math:: f_j(l) = k_j \max(0, l - r_j),\qquad
          r_j = \ell^a_j \text{ (motor unit active)},\; r_j = \ell^o_j \text{ (inactive)}

and the unit force is the sum over its lobes.  With identical lobes and ``M`` active motor units,
``f(l) = k (M max(0, l - l_a) + (N - M) max(0, l - l_o))``.  A failed motor unit can never be
active: its lobe always rests on its mechanical stop ``l_o``.  See ``docs/actuator.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from dma_opt.errors import ParameterError, PatternError


class UnitClass(IntEnum):
    """The class of an actuation unit (paper Sec. 2.3, extended as in ``docs/actuator.md``).

    ZERO: the unit carries no load (slack).  I: no motor unit active, stretched past the stops.
    II: some active, only active lobes loaded.  III: some active and some inactive lobes loaded.
    """

    ZERO = 0
    I = 1
    II = 2
    III = 3


MAX_MOTOR_UNITS = 1000
"""Most motor units one unit may have: beyond any DMA (the paper's units have 6)."""
MAX_LOBE_STIFFNESS = 1e7
"""Stiffest lobe accepted (N/m); the default actuator's lobes are 105 N/m."""
MAX_REST_LENGTH = 1.0
"""Longest lobe rest length accepted (m); the default actuator's are 19 and 23 mm."""
MAX_HOLDING_FORCE = 1e5
"""Largest finite holding force accepted (N); ``inf`` disables pull-out."""


def _as_numbers(name: str, value: object) -> np.ndarray:
    """``value`` as a float array; booleans, strings and nested tables are refused by name."""
    items = value if isinstance(value, (list, tuple, np.ndarray)) else [value]
    for j, v in enumerate(np.asarray(items, dtype=object).ravel()):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer,
                                                                  np.floating)):
            where = name if not isinstance(value, (list, tuple, np.ndarray)) else f"{name}[{j}]"
            raise ParameterError(
                f"{where} must be a number but is {type(v).__name__} ({v!r})")
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ParameterError(f"{name} must be one number or one per lobe but is {value!r}") from None


def _per_lobe(name: str, value: float | Sequence[float], n: int) -> tuple[float, ...]:
    arr = _as_numbers(name, value)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    elif arr.shape != (n,):
        raise ParameterError(
            f"{name} must be one number or one value per lobe (shape ({n},)) "
            f"but has shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise ParameterError(f"{name}[{bad}] = {arr[bad]} but it must be a finite number")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class UnitParams:
    """Parameters of one actuation unit.  Each lobe quantity is one number or one per lobe.

    Parameters
    ----------
    n_motor_units : int
        Number of motor units (solenoids, and so spring lobes) ``N`` in the unit, at least 1.
    stiffness : float or sequence of float
        Lobe stiffness ``k_j`` in N/m, positive.
    rest_active : float or sequence of float
        Rest length ``l_a`` of a lobe whose motor unit is active, in m, positive.
    rest_inactive : float or sequence of float
        Rest length ``l_o`` of a lobe whose motor unit is inactive (the mechanical stop), in m;
        must exceed ``rest_active`` lobe by lobe (the stroke ``l_o - l_a`` is positive).
    holding_force : float or sequence of float
        Largest force an active lobe can carry before its plunger is pulled out, in N, positive;
        ``inf`` disables pull-out.
    failed : sequence of bool, optional
        Mask of failed motor units (never active; their lobes behave as inactive).
    """

    n_motor_units: int = 6
    stiffness: float | tuple[float, ...] = 105.0
    rest_active: float | tuple[float, ...] = 0.019
    rest_inactive: float | tuple[float, ...] = 0.023
    holding_force: float | tuple[float, ...] = 0.5
    failed: tuple[bool, ...] | None = field(default=None)

    def __post_init__(self) -> None:
        n = self.n_motor_units
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ParameterError(f"n_motor_units must be an integer >= 1 but is {n!r}")
        if n > MAX_MOTOR_UNITS:
            raise ParameterError(
                f"n_motor_units = {n} is beyond any actuation unit (at most {MAX_MOTOR_UNITS} "
                "motor units; the paper's units have 6)")
        object.__setattr__(self, "n_motor_units", int(n))
        k = _per_lobe("stiffness", self.stiffness, n)
        la = _per_lobe("rest_active", self.rest_active, n)
        lo = _per_lobe("rest_inactive", self.rest_inactive, n)
        fh_arr = _as_numbers("holding_force", self.holding_force)
        if fh_arr.ndim == 0:
            fh_arr = np.full(n, float(fh_arr))
        if fh_arr.shape != (n,) or np.any(np.isnan(fh_arr)):
            raise ParameterError(
                f"holding_force must be one number or one per lobe (shape ({n},)), not NaN, "
                f"but is {self.holding_force!r}"
            )
        for j in range(n):
            if k[j] <= 0:
                raise ParameterError(f"stiffness[{j}] = {k[j]} but lobe stiffness must be > 0")
            if k[j] > MAX_LOBE_STIFFNESS:
                raise ParameterError(
                    f"stiffness[{j}] = {k[j]:g} N/m is beyond any spring lobe (at most "
                    f"{MAX_LOBE_STIFFNESS:g} N/m; the default is 105 N/m)")
            if la[j] <= 0:
                raise ParameterError(f"rest_active[{j}] = {la[j]} but it must be > 0")
            for name, v in (("rest_active", la[j]), ("rest_inactive", lo[j])):
                if v > MAX_REST_LENGTH:
                    hint = (f"; did you give millimetres? {v:g} mm = {v * 1e-3:g} m"
                            if v * 1e-3 <= MAX_REST_LENGTH else "")
                    raise ParameterError(
                        f"{name}[{j}] = {v:g} m is beyond any actuation unit (at most "
                        f"{MAX_REST_LENGTH:g} m; the default is 0.019 / 0.023 m){hint}")
            if lo[j] <= la[j]:
                raise ParameterError(
                    f"rest_inactive[{j}] = {lo[j]} must exceed rest_active[{j}] = {la[j]} "
                    "(the stroke l_o - l_a must be positive)"
                )
            if MAX_HOLDING_FORCE < fh_arr[j] < np.inf:
                raise ParameterError(
                    f"holding_force[{j}] = {fh_arr[j]:g} N is beyond any solenoid (at most "
                    f"{MAX_HOLDING_FORCE:g} N; inf disables pull-out)")
            if fh_arr[j] <= 0:
                raise ParameterError(
                    f"holding_force[{j}] = {fh_arr[j]} but it must be > 0 (inf disables pull-out)"
                )
        failed = self.failed
        if failed is None:
            fm: tuple[bool, ...] = (False,) * n
        else:
            farr = np.asarray(failed, dtype=object)
            if farr.shape != (n,) or not all(isinstance(v, (bool, np.bool_)) or (
                    isinstance(v, (int, np.integer)) and v in (0, 1)) for v in farr):
                raise ParameterError(
                    f"failed must be {n} booleans (one per motor unit) but is {failed!r}"
                )
            fm = tuple(bool(v) for v in farr)
        object.__setattr__(self, "stiffness", k if len(set(k)) > 1 else k[0])
        object.__setattr__(self, "rest_active", la if len(set(la)) > 1 else la[0])
        object.__setattr__(self, "rest_inactive", lo if len(set(lo)) > 1 else lo[0])
        fh = tuple(float(v) for v in fh_arr)
        object.__setattr__(self, "holding_force", fh if len(set(fh)) > 1 else fh[0])
        object.__setattr__(self, "failed", fm)

    # --- per-lobe arrays -------------------------------------------------------------------
    def _arr(self, value: float | tuple[float, ...]) -> np.ndarray:
        a = np.asarray(value, dtype=float)
        return np.full(self.n_motor_units, float(a)) if a.ndim == 0 else a.copy()

    @property
    def k(self) -> np.ndarray:
        """Lobe stiffnesses, shape (N,)."""
        return self._arr(self.stiffness)

    @property
    def l_a(self) -> np.ndarray:
        """Active rest lengths, shape (N,)."""
        return self._arr(self.rest_active)

    @property
    def l_o(self) -> np.ndarray:
        """Inactive rest lengths (mechanical stops), shape (N,)."""
        return self._arr(self.rest_inactive)

    @property
    def f_hold(self) -> np.ndarray:
        """Holding forces, shape (N,)."""
        return self._arr(self.holding_force)

    @property
    def failed_mask(self) -> np.ndarray:
        """Boolean mask of failed motor units, shape (N,)."""
        return np.asarray(self.failed, dtype=bool)

    @property
    def n_healthy(self) -> int:
        """Number of motor units that can be activated."""
        return int(self.n_motor_units - self.failed_mask.sum())

    @property
    def is_uniform(self) -> bool:
        """True if all lobes share k, l_a, l_o and holding force (failures allowed)."""
        return all(
            not isinstance(v, tuple)
            for v in (self.stiffness, self.rest_active, self.rest_inactive, self.holding_force)
        )

    def active_mask(self, count: int) -> np.ndarray:
        """The motor units switched on for ``count`` active: the first ``count`` healthy ones."""
        if count < 0 or count > self.n_healthy:
            raise PatternError(
                f"count = {count} but the unit has {self.n_healthy} healthy motor units"
            )
        healthy = np.flatnonzero(~self.failed_mask)
        mask = np.zeros(self.n_motor_units, dtype=bool)
        mask[healthy[:count]] = True
        return mask

    def rest_lengths(self, active: np.ndarray) -> np.ndarray:
        """Rest length of every lobe for a boolean activity mask (broadcast over leading axes)."""
        return np.where(active, self.l_a, self.l_o)

    def force(self, length: float | np.ndarray, active: np.ndarray | int) -> np.ndarray:
        """Unit force ``sum_j k_j max(0, l - r_j)`` at ``length`` for an activity mask or count."""
        if np.ndim(active) == 0:
            active = self.active_mask(int(active))
        r = self.rest_lengths(np.asarray(active, dtype=bool))
        ell = np.asarray(length, dtype=float)[..., None]
        return np.sum(self.k * np.maximum(0.0, ell - r), axis=-1)

    def with_failed(self, failed: Sequence[bool]) -> UnitParams:
        """A copy of this unit with a new failure mask."""
        return UnitParams(
            n_motor_units=self.n_motor_units,
            stiffness=self.stiffness,
            rest_active=self.rest_active,
            rest_inactive=self.rest_inactive,
            holding_force=self.holding_force,
            failed=tuple(bool(v) for v in failed),
        )
