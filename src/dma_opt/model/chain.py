r"""Series chains of actuation units, evaluated exactly through their piecewise-linear tables.

Method (``docs/actuator.md``).  Every unit force ``f_i`` is convex, piecewise linear and
non-decreasing, so for ``F > 0`` its inverse ``g_i(F)`` (the unit length carrying ``F``) is concave
piecewise linear, equal to the minimum of its segment lines:

.. math:: g_i(F) = \min_m \Big( r_{i,(m)} + \frac{F - \varphi_{i,m}}{K_{i,m}} \Big),

with ``r_{i,(m)}`` the unit's sorted lobe rest lengths, ``\varphi_{i,m} = f_i(r_{i,(m)})`` its
breakpoint forces and ``K_{i,m}`` the summed stiffness of the lobes resting at or below
``r_{i,(m)}``.  The chain length ``L(F) = \sum_i g_i(F)`` is strictly increasing, so the chain force
``F(L)`` is unique; it is convex piecewise linear with breakpoints ``(L(\Phi_q), \Phi_q)`` for the
union ``\Phi`` of all unit breakpoint forces, and equals the maximum of its segment lines:

.. math:: F(L) = \max\Big(0, \max_q \big(\Phi_q + S_q (L - L(\Phi_q))\big)\Big),\qquad
          S_q = \Big(\sum_i 1 / K_i(\Phi_q^+)\Big)^{-1}.

No iteration and no tolerance: a table is built once per pattern (batched over many patterns) and
evaluated for any array of lengths by broadcasting.  The paper's matrix form (Eqs. 9-12) is only a
cross-check (it needs the classes in advance and a closure row); it lives in the tests.
"""

from __future__ import annotations

import bisect
import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from dma_opt.errors import ParameterError, PatternError
from dma_opt.model.unit import UnitClass, UnitParams

ArrayLike = float | Sequence[float] | np.ndarray

MAX_UNITS = 1000
"""Most units one chain may have in series: beyond any DMA (the paper's chain has 4)."""


def _where(name: str, arr: np.ndarray, flat_index: int) -> str:
    if arr.ndim == 0:
        return name
    return name + "[" + ", ".join(str(int(i)) for i in np.unravel_index(flat_index, arr.shape)) + "]"


def _check_scalar_length(length: float, name: str = "length") -> float:
    if isinstance(length, (bool, np.bool_)):
        raise ParameterError(f"{name} must be a length in metres but is a boolean ({length!r})")
    v = float(length)
    if not math.isfinite(v):
        raise ParameterError(f"{name} must be finite (a length in metres) but {name} = {v}")
    if v < 0:
        raise ParameterError(f"{name} must be >= 0 (a length in metres) but {name} = {v}")
    return v


def _check_lengths(length: ArrayLike, name: str = "length") -> np.ndarray:
    if isinstance(length, (bool, np.bool_)) or np.asarray(length).dtype == bool:
        raise ParameterError(f"{name} must be a length in metres but is a boolean ({length!r})")
    try:
        arr = np.asarray(length, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a number or an array of numbers but is {length!r}") from None
    if arr.size and not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr.ravel()))[0])
        raise ParameterError(
            f"{name} must be finite (a length in metres) but {_where(name, arr, bad)} = {arr.ravel()[bad]}"
        )
    if arr.size and np.any(arr < 0):
        bad = int(np.flatnonzero(arr.ravel() < 0)[0])
        raise ParameterError(
            f"{name} must be >= 0 (a length in metres) but {_where(name, arr, bad)} = {arr.ravel()[bad]}"
        )
    return arr


@dataclass(frozen=True, eq=False)
class ChainTable:
    """The exact piecewise-linear force law of a chain for a batch of ``B`` patterns.

    Built by :meth:`Chain.table`; all arrays have the batch axis first.  Padded table entries have
    ``breaks_length = inf`` and contribute nothing.

    Attributes
    ----------
    active : ndarray of bool, shape (B, P, N)
        Which motor units are on.
    breaks_force, breaks_length, slopes : ndarray, shape (B, Q)
        Chain breakpoints ``(L(Phi_q), Phi_q)`` and the chain stiffness right of each, in
        increasing order; entry 0 is the slack point ``(L0, 0)``.
    unit_rest, unit_breaks, unit_stiff : ndarray, shape (B, P, N)
        Per unit: sorted lobe rest lengths, the unit force at each, and the unit stiffness right of
        each (the unit's own table).
    lobe_rest, lobe_break : ndarray, shape (B, P, N)
        Per lobe (unsorted): its rest length and the unit force at which it starts to carry load.
    critical_forces : ndarray, shape (B, P)
        Force at which each unit moves from Class II to Class III (``nan`` if it never does).
    ultimate_force : ndarray, shape (B,)
        Largest chain force with no active lobe above its holding force (``inf`` if none active).
    """

    active: np.ndarray
    breaks_force: np.ndarray
    breaks_length: np.ndarray
    slopes: np.ndarray
    unit_rest: np.ndarray
    unit_breaks: np.ndarray
    unit_stiff: np.ndarray
    lobe_rest: np.ndarray
    lobe_break: np.ndarray
    lobe_k: np.ndarray
    lobe_valid: np.ndarray
    critical_forces: np.ndarray
    ultimate_force: np.ndarray

    @property
    def n_patterns(self) -> int:
        """Number of patterns ``B`` in the batch."""
        return int(self.active.shape[0])

    @property
    def slack_length(self) -> np.ndarray:
        """Chain length at which the chain becomes taut, shape (B,)."""
        return self.breaks_length[:, 0].copy()

    # --- evaluation -------------------------------------------------------------------------
    def length_at_force(self, force: ArrayLike) -> np.ndarray:
        """Chain length ``L(F) = sum_i g_i(F)`` for forces ``F >= 0``; shape ``(B, *force.shape)``."""
        f = np.asarray(force, dtype=float)
        return self.unit_lengths_at_force(f).sum(axis=-1)

    def unit_lengths_at_force(self, force: ArrayLike) -> np.ndarray:
        """Unit lengths ``g_i(F)`` at chain force ``F >= 0``; shape ``(B, *force.shape, P)``."""
        f = np.asarray(force, dtype=float)
        if f.size and (np.any(f < 0) or not np.all(np.isfinite(f))):
            raise ParameterError(f"force must be finite and >= 0 but includes {f.min()}")
        shp = f.shape
        rows = np.broadcast_to(f.reshape(1, -1), (self.n_patterns, f.size))
        out = self._unit_lengths_rows(np.ascontiguousarray(rows))
        return out.reshape((self.n_patterns, *shp, out.shape[-1]))

    def force(self, length: ArrayLike) -> np.ndarray:
        """Exact chain force at chain lengths ``length``; shape ``(B, *length.shape)``."""
        ell = _check_lengths(length)
        x = ell.ravel()
        out = np.empty((self.n_patterns, x.size))
        for b, (bl, bf, last) in enumerate(self._rows):
            # convex: the interpolant (flat beyond the last breakpoint) or the last line, whichever
            # is larger, is the force law everywhere (both are exact on their own side)
            np.maximum(np.interp(x, bl, bf, left=0.0), bf[-1] + last * (x - bl[-1]), out=out[b])
        return out.reshape((self.n_patterns, *ell.shape))

    def force_scalar(self, length: float) -> float:
        """Chain force at one length for a single-pattern table (plain-Python fast path)."""
        x = _check_scalar_length(length)
        bl, bf, sl = self._rows_py
        if x <= bl[0]:
            return 0.0
        q = bisect.bisect_right(bl, x) - 1
        return bf[q] + sl[q] * (x - bl[q])

    @cached_property
    def _rows_py(self) -> tuple[list[float], list[float], list[float]]:
        if self.n_patterns != 1:
            raise ParameterError("force_scalar needs a table of exactly one pattern")
        bl, bf, _ = self._rows[0]
        q = len(bl)
        return bl.tolist(), bf.tolist(), self.slopes[0, :q].tolist()

    @cached_property
    def _rows(self) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """Per pattern: the valid chain breakpoints (lengths, forces) and the last slope."""
        rows = []
        for b in range(self.n_patterns):
            q = int(np.isfinite(self.breaks_length[b]).sum())
            rows.append((self.breaks_length[b, :q].copy(), self.breaks_force[b, :q].copy(),
                         float(self.slopes[b, q - 1])))
        return rows

    @cached_property
    def _unit_rows(self) -> list[list[tuple[np.ndarray, np.ndarray, float, float, float]]]:
        """Per pattern and unit, the inverse law as ``g(F) = r_last + (F - phi_last)/K_last - h(F)``.

        ``h`` (the gap between the last segment's line and the concave ``g``) is convex, >= 0 and
        exactly 0 beyond the last breakpoint, so linear interpolation of ``h`` with a flat right
        end is exact everywhere.  Returns (distinct breakpoint forces, h at them, r_last,
        phi_last, 1/K_last).
        """
        out = []
        for b in range(self.n_patterns):
            units = []
            for i in range(self.unit_rest.shape[1]):
                ub = self.unit_breaks[b, i]
                fb, idx = np.unique(ub, return_index=True)
                rb = self.unit_rest[b, i, idx]
                inv_k = 1.0 / float(self.unit_stiff[b, i, -1])
                h = rb[-1] + inv_k * (fb - fb[-1]) - rb
                units.append((fb, h, float(rb[-1]), float(fb[-1]), inv_k))
            out.append(units)
        return out

    def _unit_lengths_rows(self, f: np.ndarray) -> np.ndarray:
        """``g_i(F)`` for forces ``f`` of shape (B, n) (each row its own pattern); (B, n, P)."""
        B, n = f.shape
        P = self.unit_rest.shape[1]
        out = np.empty((B, n, P))
        for b in range(B):
            for i, (fb, h, r_last, f_last, inv_k) in enumerate(self._unit_rows[b]):
                out[b, :, i] = (r_last + inv_k * (f[b] - f_last)) - np.interp(f[b], fb, h)
        return out

    def segment_index(self, length: ArrayLike) -> np.ndarray:
        """Index ``q`` of the table segment holding each length (-1 while slack)."""
        ell = _check_lengths(length)
        x = ell.ravel()
        idx = np.empty((self.n_patterns, x.size), dtype=np.int64)
        for b, (bl, _, _) in enumerate(self._rows):
            idx[b] = np.searchsorted(bl, x, side="right") - 1
        return idx.reshape((self.n_patterns, *ell.shape))

    def stiffness(self, length: ArrayLike) -> np.ndarray:
        """Chain stiffness ``dF/dL`` (right derivative; 0 while slack); shape ``(B, *length.shape)``."""
        idx = self.segment_index(length)
        flat = idx.reshape(self.n_patterns, -1)
        s = np.take_along_axis(self.slopes, np.maximum(flat, 0), axis=1)
        s = np.where(flat < 0, 0.0, s)
        return s.reshape(idx.shape)

    def unit_lengths(self, length: ArrayLike) -> np.ndarray:
        """Length of every unit at chain length ``L``; shape ``(B, *length.shape, P)``.

        While the chain is slack (``L <= L0``) the unit lengths are not determined by statics; by
        convention each unit is scaled from its slack length, ``l_i = g_i(0+) L / L0``.
        """
        ell = _check_lengths(length)
        f = self.force(ell)  # (B, *shp)
        taut = self._unit_lengths_rows(f.reshape(self.n_patterns, -1))  # (B, n, P)
        slack_unit = self.unit_rest[:, :, 0]  # (B, P)
        l0 = self.slack_length[:, None, None]
        scaled = slack_unit[:, None, :] * (ell.reshape(1, -1, 1) / l0)
        out = np.where(f.reshape(self.n_patterns, -1, 1) > 0, taut, scaled)
        return out.reshape((self.n_patterns, *ell.shape, out.shape[-1]))

    def unit_classes_at_force(self, force: np.ndarray) -> np.ndarray:
        """Class of every unit at chain force ``F`` (an array of shape (B, ...)); int (B, ..., P)."""
        f = np.asarray(force, dtype=float)
        fb = f.reshape(self.n_patterns, -1, 1, 1)  # (B, n, 1, 1)
        loaded = (fb > self.lobe_break[:, None]) & self.lobe_valid[:, None]  # (B, n, P, N)
        act = self.active[:, None]
        any_act = act.any(axis=-1)  # (B, 1, P)
        inactive_loaded = (loaded & ~act).any(axis=-1)
        cls = np.where(
            fb[..., 0] <= 0,
            int(UnitClass.ZERO),
            np.where(
                ~any_act,
                int(UnitClass.I),
                np.where(inactive_loaded, int(UnitClass.III), int(UnitClass.II)),
            ),
        )
        return cls.reshape((*f.shape, cls.shape[-1]))

    def unit_classes(self, length: ArrayLike) -> np.ndarray:
        """Class (:class:`UnitClass` values) of every unit at chain length ``L``; ``(B, *shp, P)``."""
        return self.unit_classes_at_force(self.force(length))

    def lobe_forces(self, length: ArrayLike) -> np.ndarray:
        """Force in every lobe at chain length ``L``; shape ``(B, *length.shape, P, N)``."""
        ell = _check_lengths(length)
        lu = self.unit_lengths(ell)  # (B, *shp, P)
        lu2 = lu.reshape(self.n_patterns, -1, lu.shape[-1], 1)
        lf = self.lobe_k[:, None] * np.maximum(0.0, lu2 - self.lobe_rest[:, None])
        lf = np.where(self.lobe_valid[:, None], lf, 0.0)
        return lf.reshape((*lu.shape, lf.shape[-1]))

    def critical_lengths(self) -> np.ndarray:
        """Chain length at which each unit enters Class III, sorted, ``nan``-padded; (B, P)."""
        fc = self.critical_forces
        safe = np.where(np.isnan(fc), 0.0, fc)
        lens = self._lengths_at_forces_rowwise(safe)
        lens = np.where(np.isnan(fc), np.nan, lens)
        return np.sort(lens, axis=-1)  # nan sorts last

    def _lengths_at_forces_rowwise(self, forces: np.ndarray) -> np.ndarray:
        """``L_b(F_{b,j})`` for a (B, J) array of forces, each row with its own pattern."""
        return self._unit_lengths_rows(np.ascontiguousarray(forces, dtype=float)).sum(axis=-1)

    def ultimate_length(self) -> np.ndarray:
        """Largest chain length with no active lobe above its holding force (pull-out); (B,)."""
        fu = self.ultimate_force
        finite = np.isfinite(fu)
        lens = self._lengths_at_forces_rowwise(np.where(finite, fu, 0.0)[:, None])[:, 0]
        return np.where(finite, lens, np.inf)


def _refuse_boolean_counts(pattern: ArrayLike) -> None:
    """Refuse a list of counts holding a boolean (``[True, 0, 0, 0]``): NumPy would read it as 1.

    A boolean mask is all booleans (its array has dtype bool); a mix of booleans and numbers is
    neither a mask nor counts.
    """
    try:
        obj = np.asarray(pattern, dtype=object)
    except ValueError:  # ragged: the shape check says what is wrong
        return
    for k, v in enumerate(obj.ravel()):
        if isinstance(v, (bool, np.bool_)):
            idx = ", ".join(str(int(i)) for i in np.unravel_index(k, obj.shape))
            raise PatternError(
                f"pattern[{idx}] = {v!r} is a boolean but a pattern holds integer counts (or is "
                "a boolean mask of shape (units, motor units), all booleans)")


def _count_key(pattern: ArrayLike, n_units: int) -> tuple[int, ...] | None:
    """A hashable key for a single count pattern of plain ints (fast cache path), else None."""
    if isinstance(pattern, np.ndarray):
        if pattern.ndim != 1 or pattern.dtype.kind not in "iu" or pattern.shape[0] != n_units:
            return None
        return tuple(pattern.tolist())
    if (
        isinstance(pattern, (list, tuple))
        and len(pattern) == n_units
        and all(type(v) is int for v in pattern)
    ):
        return tuple(pattern)
    return None


class Chain:
    """Actuation units in series.

    Parameters
    ----------
    units : UnitParams or sequence of UnitParams
        One unit description (repeated ``n_units`` times: identical units) or one per unit.
    n_units : int, optional
        Number of units when ``units`` is a single :class:`UnitParams`.

    Notes
    -----
    A pattern is either counts per unit (integers, shape ``(P,)`` or ``(B, P)``; the first healthy
    motor units of each unit are the active ones) or a boolean array of shape ``(P, N)`` or
    ``(B, P, N)`` naming exactly which motor units are on.  Every query accepts a single pattern
    (no batch axis in the result) or a batch, and a scalar or an array of chain lengths.
    """

    def __init__(self, units: UnitParams | Sequence[UnitParams], n_units: int | None = None):
        if isinstance(units, UnitParams):
            if n_units is None:
                raise ParameterError("n_units is required when one UnitParams is given")
            if isinstance(n_units, bool) or not isinstance(n_units, (int, np.integer)):
                raise ParameterError(f"n_units must be an integer >= 1 but is {n_units!r}")
            if n_units < 1:
                raise ParameterError(f"n_units must be >= 1 but is {n_units}")
            if n_units > MAX_UNITS:
                raise ParameterError(
                    f"n_units = {n_units} is beyond any chain (at most {MAX_UNITS} units in "
                    "series; the paper's chain has 4)")
            unit_list = [units] * int(n_units)
        else:
            unit_list = list(units)
            if not unit_list:
                raise ParameterError("units must name at least one UnitParams")
            if len(unit_list) > MAX_UNITS:
                raise ParameterError(
                    f"{len(unit_list)} units is beyond any chain (at most {MAX_UNITS} in series)")
            for i, u in enumerate(unit_list):
                if not isinstance(u, UnitParams):
                    raise ParameterError(f"units[{i}] must be a UnitParams but is {type(u).__name__}")
            if n_units is not None and n_units != len(unit_list):
                raise ParameterError(
                    f"n_units = {n_units} but {len(unit_list)} UnitParams were given"
                )
        self.units: tuple[UnitParams, ...] = tuple(unit_list)
        P = len(self.units)
        Nmax = max(u.n_motor_units for u in self.units)
        self._k = np.zeros((P, Nmax))
        self._la = np.zeros((P, Nmax))
        self._lo = np.zeros((P, Nmax))
        self._fh = np.full((P, Nmax), np.inf)
        self._failed = np.zeros((P, Nmax), dtype=bool)
        self._valid = np.zeros((P, Nmax), dtype=bool)
        for i, u in enumerate(self.units):
            n = u.n_motor_units
            self._k[i, :n] = u.k
            self._la[i, :n] = u.l_a
            self._lo[i, :n] = u.l_o
            self._fh[i, :n] = u.f_hold
            self._failed[i, :n] = u.failed_mask
            self._valid[i, :n] = True
        # padded lobes: zero stiffness, resting beyond every real lobe (no chain breakpoints)
        pad_rest = float(self._lo[self._valid].max()) + 1.0
        self._la[~self._valid] = pad_rest
        self._lo[~self._valid] = pad_rest
        self._n_healthy = np.array([u.n_healthy for u in self.units])
        healthy_lobe = self._valid & ~self._failed
        self._healthy_lobe = healthy_lobe
        self._rank = np.cumsum(healthy_lobe, axis=1) - 1  # rank among the unit's healthy lobes
        self._cache: OrderedDict[bytes, ChainTable] = OrderedDict()
        self._count_cache: dict[tuple[int, ...], ChainTable] = {}
        self._cache_size = 4096

    # --- description -----------------------------------------------------------------------
    @cached_property
    def length_scales(self) -> tuple[float, float]:
        """``(L_a, L_o)``: the fully contracted length ``sum_i min_j l_{a,ij}`` and the rest
        (all-off) length ``sum_i max_j l_{o,ij}`` of the chain, in m (computed once)."""
        la = sum(float(np.min(u.l_a)) for u in self.units)
        lo = sum(float(np.max(u.l_o)) for u in self.units)
        return la, lo

    @property
    def n_units(self) -> int:
        """Number of units ``P`` in series."""
        return len(self.units)

    @property
    def max_motor_units(self) -> int:
        """Largest number of motor units of any unit (the width of boolean patterns)."""
        return int(self._k.shape[1])

    @property
    def n_healthy(self) -> np.ndarray:
        """Healthy (activatable) motor units per unit, shape (P,)."""
        return self._n_healthy.copy()

    @property
    def identical(self) -> bool:
        """True when all units are the same (patterns then commute: order does not matter)."""
        return all(u == self.units[0] for u in self.units)

    def __repr__(self) -> str:
        if self.identical:
            return f"Chain({self.units[0]!r}, n_units={self.n_units})"
        return f"Chain({list(self.units)!r})"

    # --- patterns --------------------------------------------------------------------------
    def active_masks(self, pattern: ArrayLike) -> tuple[np.ndarray, bool]:
        """Boolean masks (B, P, N) for a pattern or batch, and whether the input was batched."""
        arr = np.asarray(pattern)
        P, N = self._k.shape
        if arr.dtype == bool:
            if arr.ndim == 2:
                batched, masks = False, arr[None]
            elif arr.ndim == 3:
                batched, masks = True, arr
            else:
                raise PatternError(
                    f"pattern as a boolean array must have shape ({P}, {N}) or (B, {P}, {N}) "
                    f"but has shape {arr.shape}"
                )
            if masks.shape[1:] != (P, N):
                raise PatternError(
                    f"pattern as a boolean array must have shape ({P}, {N}) per pattern "
                    f"but has {masks.shape[1:]}"
                )
            bad = masks & ~self._valid
            if bad.any():
                b, i, j = np.argwhere(bad)[0]
                raise PatternError(
                    f"pattern names motor unit {j} of unit {i} active, but that unit has only "
                    f"{self.units[i].n_motor_units} motor units"
                )
            bad = masks & self._failed
            if bad.any():
                b, i, j = np.argwhere(bad)[0]
                raise PatternError(
                    f"pattern names motor unit {j} of unit {i} active, but it has failed"
                )
            return masks.copy(), batched
        if not isinstance(pattern, np.ndarray) and arr.dtype.kind in "iuf":
            _refuse_boolean_counts(pattern)
        if arr.dtype.kind == "f":
            if arr.size and not np.all(np.isfinite(arr)):
                raise PatternError(f"pattern must hold integer counts but holds {arr.ravel()}")
            if arr.size and not np.all(arr == np.round(arr)):
                raise PatternError(f"pattern must hold integer counts but holds {arr.ravel()}")
            arr = arr.astype(np.int64)
        elif arr.dtype.kind not in "iu":
            raise PatternError(
                f"pattern must be integer counts or a boolean mask but has dtype {arr.dtype}"
            )
        if arr.ndim == 1:
            batched, counts = False, arr[None]
        elif arr.ndim == 2:
            batched, counts = True, arr
        else:
            raise PatternError(
                f"pattern as counts must have shape ({P},) or (B, {P}) but has shape {arr.shape}"
            )
        if counts.shape[1] != P:
            raise PatternError(
                f"pattern has {counts.shape[1]} entries but the chain has {P} units"
            )
        healthy = self._n_healthy
        neg = counts < 0
        if neg.any():
            b, i = np.argwhere(neg)[0]
            raise PatternError(f"pattern[{i}] = {counts[b, i]} but counts must be >= 0")
        over = counts > healthy[None, :]
        if over.any():
            b, i = np.argwhere(over)[0]
            u = self.units[i]
            extra = "" if u.n_healthy == u.n_motor_units else f" ({u.n_motor_units} minus failed)"
            raise PatternError(
                f"pattern[{i}] = {counts[b, i]} but unit {i} has only {u.n_healthy} healthy "
                f"motor units{extra}"
            )
        masks = self._healthy_lobe[None] & (self._rank[None] < counts[:, :, None])
        return masks, batched

    def counts(self, pattern: ArrayLike) -> np.ndarray:
        """Number of active motor units per unit for a pattern (or batch)."""
        masks, batched = self.active_masks(pattern)
        c = masks.sum(axis=-1)
        return c if batched else c[0]

    # --- tables ----------------------------------------------------------------------------
    def table(self, pattern: ArrayLike) -> ChainTable:
        """The exact force-law table for a pattern or batch of patterns (cached per single one)."""
        ckey = _count_key(pattern, self.n_units)
        if ckey is not None:
            hit = self._count_cache.get(ckey)
            if hit is not None:
                return hit
        masks, batched = self.active_masks(pattern)
        if not batched:
            key = masks.tobytes()
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
            tab = self._build(masks)
            self._cache[key] = tab
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
            if ckey is not None and len(self._count_cache) < self._cache_size:
                self._count_cache[ckey] = tab  # validated above: safe to skip checks next time
            return tab
        return self._build(masks)

    def _build(self, masks: np.ndarray) -> ChainTable:
        B = masks.shape[0]
        P, N = self._k.shape
        k = np.broadcast_to(self._k, (B, P, N))
        rest = np.where(masks, self._la[None], self._lo[None])  # (B, P, N)
        order = np.argsort(rest, axis=-1, kind="stable")
        rs = np.take_along_axis(rest, order, axis=-1)
        ks = np.take_along_axis(k, order, axis=-1)
        kc = np.cumsum(ks, axis=-1)  # stiffness right of each sorted rest length
        # unit force at each sorted rest length: sum_j k_j max(0, r_m - r_j)
        ub = np.sum(k[:, :, None, :] * np.maximum(0.0, rs[..., :, None] - rest[..., None, :]), -1)
        # per lobe: unit force at which the lobe starts to carry load
        lb = np.sum(k[:, :, None, :] * np.maximum(0.0, rest[..., :, None] - rest[..., None, :]), -1)

        # chain breakpoints: union of unit breakpoint forces, deduplicated per row
        phi = np.sort(np.where(self._valid[None], ub, 0.0).reshape(B, P * N), axis=-1)
        new = np.ones_like(phi, dtype=bool)
        new[:, 1:] = phi[:, 1:] > phi[:, :-1]
        nq = new.sum(axis=1)
        Q = int(nq.max())
        pos = np.cumsum(new, axis=1) - 1
        bf = np.zeros((B, Q))
        rows = np.broadcast_to(np.arange(B)[:, None], phi.shape)
        bf[rows[new], pos[new]] = phi[new]
        pad = np.arange(Q)[None, :] >= nq[:, None]
        bf = np.where(pad, bf[np.arange(B), nq - 1][:, None], bf)
        # chain length at each breakpoint force
        lines = rs[:, None] + (bf[:, :, None, None] - ub[:, None]) / kc[:, None]
        bl = lines.min(axis=-1).sum(axis=-1)  # (B, Q)
        # chain stiffness right of each breakpoint: unit stiffness K_i(Phi_q+)
        seg = (ub[:, None] <= bf[:, :, None, None]).sum(axis=-1) - 1  # (B, Q, P)
        kunit = np.take_along_axis(kc[:, None].repeat(Q, axis=1), seg[..., None], axis=-1)[..., 0]
        slopes = 1.0 / np.sum(1.0 / kunit, axis=-1)
        bl = np.where(pad, np.inf, bl)
        slopes = np.where(pad, 1.0, slopes)
        bf = np.where(pad, 0.0, bf)

        valid = np.broadcast_to(self._valid, (B, P, N))
        # Class II -> III: the first inactive lobe to load (failed and idle lobes alike)
        inactive = valid & ~masks
        has_both = masks.any(-1) & inactive.any(-1)
        first_inactive = np.where(inactive, lb, np.inf).min(axis=-1)
        crit = np.where(has_both, first_inactive, np.nan)
        # pull-out: unit length at which the first active lobe reaches its holding force
        fh = np.broadcast_to(self._fh, (B, P, N))
        with np.errstate(invalid="ignore"):
            lmax_lobe = np.where(masks, self._la[None] + fh / k, np.inf)
        lmax = lmax_lobe.min(axis=-1)  # (B, P)
        finite = np.isfinite(lmax)
        lm = np.where(finite, lmax, 0.0)
        fmax_unit = np.sum(k * np.maximum(0.0, lm[..., None] - rest), axis=-1)
        fmax_unit = np.where(finite, fmax_unit, np.inf)
        ult = fmax_unit.min(axis=-1)
        return ChainTable(
            active=masks,
            breaks_force=bf,
            breaks_length=bl,
            slopes=slopes,
            unit_rest=rs,
            unit_breaks=ub,
            unit_stiff=kc,
            lobe_rest=rest,
            lobe_break=lb,
            lobe_k=np.array(k),
            lobe_valid=np.array(valid),
            critical_forces=crit,
            ultimate_force=ult,
        )

    # --- queries (single pattern -> no batch axis) -----------------------------------------
    def _out(self, value: np.ndarray, batched: bool) -> np.ndarray | float:
        v = value if batched else value[0]
        return float(v) if np.ndim(v) == 0 else v

    def _batched(self, pattern: ArrayLike) -> bool:
        arr = np.asarray(pattern)
        return arr.ndim == (3 if arr.dtype == bool else 2)

    def force(self, length: ArrayLike, pattern: ArrayLike) -> np.ndarray | float:
        """Chain force (N) at chain length(s) ``length`` (m); exact.

        Parameters
        ----------
        length : float or array_like
            Chain length(s) in m (any shape).
        pattern : array_like
            Counts per unit, shape (P,), or boolean masks (P, N); a batch adds a leading axis B.

        Returns
        -------
        float or ndarray
            Force in N: a float for one pattern at one length, else shape
            ``(B, *length.shape)`` (no B axis for one pattern).
        """
        if isinstance(length, (float, int)) and not self._batched(pattern):
            return self.table(pattern).force_scalar(length)
        return self._out(self.table(pattern).force(length), self._batched(pattern))

    def stiffness(self, length: ArrayLike, pattern: ArrayLike) -> np.ndarray | float:
        """Chain stiffness ``1 / sum_i 1/K_i`` (N/m) at ``length`` (right derivative, 0 slack).

        Parameters
        ----------
        length : float or array_like
            Chain length(s) in m (any shape).
        pattern : array_like
            Counts per unit, shape (P,), or boolean masks (P, N); a batch adds a leading axis B.

        Returns
        -------
        float or ndarray
            Stiffness in N/m, shaped as :meth:`force`.
        """
        return self._out(self.table(pattern).stiffness(length), self._batched(pattern))

    def unit_lengths(self, length: ArrayLike, pattern: ArrayLike) -> np.ndarray:
        """Length of every unit (m), last axis over units.

        Parameters
        ----------
        length : float or array_like
            Chain length(s) in m (any shape).
        pattern : array_like
            Counts per unit, shape (P,), or boolean masks (P, N); a batch adds a leading axis B.

        Returns
        -------
        ndarray
            Unit lengths in m: the shape of :meth:`force` plus a last axis over units.
        """
        return self._out(self.table(pattern).unit_lengths(length), self._batched(pattern))

    def unit_classes(self, length: ArrayLike, pattern: ArrayLike) -> np.ndarray:
        """:class:`UnitClass` value of every unit, last axis over units.

        Parameters
        ----------
        length : float or array_like
            Chain length(s) in m (any shape).
        pattern : array_like
            Counts per unit, shape (P,), or boolean masks (P, N); a batch adds a leading axis B.

        Returns
        -------
        ndarray
            Class values (0 to 3): the shape of :meth:`force` plus a last axis over units.
        """
        return self._out(self.table(pattern).unit_classes(length), self._batched(pattern))

    def lobe_forces(self, length: ArrayLike, pattern: ArrayLike) -> np.ndarray:
        """Force in every lobe (N), last two axes (units, motor units).

        Parameters
        ----------
        length : float or array_like
            Chain length(s) in m (any shape).
        pattern : array_like
            Counts per unit, shape (P,), or boolean masks (P, N); a batch adds a leading axis B.

        Returns
        -------
        ndarray
            Lobe forces in N: the shape of :meth:`force` plus axes (units, motor units).
        """
        return self._out(self.table(pattern).lobe_forces(length), self._batched(pattern))

    def length_at_force(self, force: ArrayLike, pattern: ArrayLike) -> np.ndarray | float:
        """Chain length carrying force ``F >= 0`` (the inverse of :meth:`force` for F > 0).

        Parameters
        ----------
        force : float or array_like
            Chain force(s) in N, >= 0.
        pattern : array_like
            Counts per unit, shape (P,), or boolean masks (P, N); a batch adds a leading axis B.

        Returns
        -------
        float or ndarray
            Chain length in m, shaped as :meth:`force` with ``force`` for ``length``.
        """
        return self._out(self.table(pattern).length_at_force(force), self._batched(pattern))

    def slack_length(self, pattern: ArrayLike) -> np.ndarray | float:
        """Longest chain length with zero force, ``L0 = sum_i g_i(0+)``.

        Parameters
        ----------
        pattern : array_like
            Counts per unit, shape (P,), or boolean masks (P, N); a batch adds a leading axis B.

        Returns
        -------
        float or ndarray
            ``L0`` in m; one per pattern for a batch.
        """
        return self._out(self.table(pattern).slack_length, self._batched(pattern))

    def critical_lengths(self, pattern: ArrayLike) -> np.ndarray:
        """Sorted chain lengths where a unit moves from Class II to Class III.

        One entry per unit with both active and inactive motor units (equal counts give equal
        lengths).

        Parameters
        ----------
        pattern : array_like
            Counts per unit, shape (P,), or boolean masks (P, N); a batch adds a leading axis B.

        Returns
        -------
        ndarray
            Lengths in m: for a single pattern a 1-D array of just those; for a batch a (B, P)
            array padded with ``nan``.
        """
        tab = self.table(pattern)
        cl = tab.critical_lengths()
        if self._batched(pattern):
            return cl
        row = cl[0]
        return row[~np.isnan(row)]

    def ultimate_length(self, pattern: ArrayLike) -> np.ndarray | float:
        """Largest chain length at which every active lobe holds (docs/actuator.md).

        Parameters
        ----------
        pattern : array_like
            Counts per unit, shape (P,), or boolean masks (P, N); a batch adds a leading axis B.

        Returns
        -------
        float or ndarray
            Length in m (``inf`` when no lobe is active); one per pattern for a batch.
        """
        return self._out(self.table(pattern).ultimate_length(), self._batched(pattern))

    def ultimate_force(self, pattern: ArrayLike) -> np.ndarray | float:
        """Chain force at the ultimate length.

        Parameters
        ----------
        pattern : array_like
            Counts per unit, shape (P,), or boolean masks (P, N); a batch adds a leading axis B.

        Returns
        -------
        float or ndarray
            Force in N at the ultimate length; one per pattern for a batch.
        """
        return self._out(self.table(pattern).ultimate_force, self._batched(pattern))
