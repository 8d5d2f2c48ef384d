r"""The true plant: exact event-driven simulation of a DMA-driven load.

Equation of motion (``docs/actuator.md``, one form for both loads)::

    m x'' = s(x) + sum_c sigma_c F_c(lambda_c(x); p_c) + d(t) - c x'

Every chain force ``F_c`` is piecewise linear in its length (its table, ``ChainTable``), so between
events the right-hand side is affine in ``x`` and the motion is a (damped) harmonic oscillator or a
free mass, propagated in closed form by :class:`dma_opt.sim.kernel.Piece`.

Events, all located exactly (closed-form turning points, then a bracketed Newton iteration on the
closed form; see :mod:`dma_opt.sim.kernel`):

* a chain crosses a breakpoint of its table: a unit changes class (``"class"``), or the chain
  becomes taut / slack (``"taut"`` / ``"slack"``);
* a chain reaches the ultimate length of its effective pattern: the active lobes at their holding
  force are pulled out, their motor units drop to inactive (``"pullout"``), repeated while any other
  active lobe is then above its holding force;
* a solenoid completes a switch (``"switch"``): the effective pattern changes; the stored elastic
  energy jumps by ``E(L; p_new) - E(L; p_old)`` (booked as switch work).  A motor unit switched on
  against a lobe force above its holding force is pulled out at once (``"latch_failed"``);
* scheduled instants: control instants, disturbance changes, sample times, the final time.

Solenoids (``docs/actuator.md``): a motor unit commanded on becomes active ``switch_on_time``
later, one commanded off becomes inactive ``switch_off_time`` later.  A command reversed before the
switch completes cancels it.  A motor unit that was pulled out stays inactive while its command
stays on; it latches again only after it is commanded off and then on (a new rising edge).
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections.abc import Sequence
from typing import Any

import numpy as np

from dma_opt.errors import DmaOptError, ParameterError, PatternError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load, as_chains
from dma_opt.sim.disturbance import Disturbance, as_disturbance
from dma_opt.sim.energy import chain_elastic_energy
from dma_opt.sim.kernel import Piece
from dma_opt.sim.protocol import SWITCH_OFF_TIME, SWITCH_ON_TIME, Measurement
from dma_opt.sim.trajectory import Event, Trajectory

_LEN_EPS = 1e-13  # m: two lengths closer than this are the same point (rounding of D - x)
_PULL_REL = 1e-9  # relative tolerance on the holding force at a pull-out
_DUE_TOL = 1e-12  # s: a solenoid completing this close after an instant completes at it (so
# that a 30 ms switch commanded at 0.03 s is in effect at the 0.06 s control instant even though
# 0.01 * 3 + 0.03 > 0.01 * 6 in floating point)


class SimulationError(DmaOptError, RuntimeError):
    """The simulation cannot continue (e.g. more events than ``max_events``)."""


class _PatternData:
    """Plain-Python copy of one pattern's table for the scalar event loop."""

    __slots__ = ("S", "bf", "bl", "key", "mask", "table", "ult")

    def __init__(self, chain: Chain, mask: np.ndarray) -> None:
        self.mask = mask.copy()
        self.key = mask.tobytes()
        tab = chain.table(mask)
        self.table = tab
        finite = np.isfinite(tab.breaks_length[0])
        self.bl = [float(v) for v in tab.breaks_length[0][finite]]
        self.bf = [float(v) for v in tab.breaks_force[0][finite]]
        self.S = [float(v) for v in tab.slopes[0][finite]]
        self.ult = float(tab.ultimate_length()[0])

    def energy(self, L: float) -> float:
        return float(chain_elastic_energy(self.table, max(L, 0.0))[0])


def _as_chains(chains: Chain | Sequence[Chain], load: Load) -> tuple[Chain, ...]:
    return as_chains(chains, load)


def normalize_patterns(
    chains: tuple[Chain, ...], patterns: Any, name: str = "pattern"
) -> tuple[np.ndarray, ...]:
    """One boolean (P, N) mask per chain from a pattern (one chain) or a tuple of patterns.

    Accepts counts per unit or boolean masks (see :class:`~dma_opt.model.Chain`); for one chain
    also a 1-tuple holding the pattern.  Raises :class:`~dma_opt.errors.PatternError` naming
    ``name`` when the actuator cannot realise it.
    """
    n = len(chains)
    if n == 1:
        if isinstance(patterns, tuple) and len(patterns) == 1:
            patterns = patterns[0]
        items = [patterns]
    else:
        if not isinstance(patterns, (tuple, list)) or len(patterns) != n:
            raise PatternError(
                f"{name} must give one pattern per chain ({n}, a tuple) but is {patterns!r}"
            )
        items = list(patterns)
        if any(np.ndim(p) == 0 for p in items):
            raise PatternError(
                f"{name} must give one pattern per chain ({n}, a tuple of arrays) but is "
                f"{patterns!r}"
            )
    out = []
    for c, (chain, p) in enumerate(zip(chains, items, strict=True)):
        try:
            masks, batched = chain.active_masks(p)
        except PatternError as exc:
            raise PatternError(f"{name}{'' if n == 1 else f'[{c}]'}: {exc}") from None
        if batched:
            raise PatternError(
                f"{name}{'' if n == 1 else f'[{c}]'} must be one pattern, not a batch of "
                f"{masks.shape[0]}"
            )
        out.append(masks[0])
    return tuple(out)


def _finite(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a number but is {value!r}") from None
    if not math.isfinite(v):
        raise ParameterError(f"{name} must be finite but is {value!r}")
    return v


def _nonneg(name: str, value: float) -> float:
    v = _finite(name, value)
    if v < 0:
        raise ParameterError(f"{name} must be >= 0 (seconds) but is {value!r}")
    return v


class Plant:
    """The exact event-driven plant.  Drive it with :meth:`command` and :meth:`advance`.

    Parameters
    ----------
    chains : Chain or sequence of Chain
        One chain per chain of the load (a single Chain for a one-chain load).
    load : Load
        The load (any of :mod:`dma_opt.model.loads`; the plant reads its ``form``).
    x0, v0 : float
        Initial position (m, chain A length) and velocity (m/s).
    t0 : float
        Initial time (s), >= 0.
    disturbance : float, callable or Disturbance
        Disturbance force (N); see :mod:`dma_opt.sim.disturbance` for what is exact.
    switch_on_time, switch_off_time : float
        Solenoid delays (s), >= 0.
    initial_pattern : pattern or tuple of patterns, optional
        Solenoid state at ``t0`` (effective and commanded); default all off.
    sample_dt : float, optional
        Also record the exact state on the grid ``k * sample_dt``.
    max_events : int
        Safety limit on the number of event-loop iterations.
    """

    def __init__(
        self,
        chains: Chain | Sequence[Chain],
        load: Load,
        x0: float,
        v0: float = 0.0,
        *,
        t0: float = 0.0,
        disturbance: float | Disturbance | Any = 0.0,
        switch_on_time: float = SWITCH_ON_TIME,
        switch_off_time: float = SWITCH_OFF_TIME,
        initial_pattern: Any = None,
        sample_dt: float | None = None,
        max_events: int = 10_000_000,
    ) -> None:
        self.chains = _as_chains(chains, load)
        self.load = load
        x0 = _finite("x0", x0)
        v0 = _finite("v0", v0)
        self.t = _nonneg("t0", t0)
        form = load.form
        x_lo, x_hi = form.position_range()
        if math.isfinite(x_hi):
            if not (x_lo <= x0 <= x_hi):
                raise ParameterError(
                    f"x0 = {x0} m but must lie between the fixtures, in [{x_lo}, {x_hi}] m"
                )
        elif x0 < x_lo:
            raise ParameterError(f"x0 = {x0} m but the chain length must be >= 0")
        from dma_opt.model.ranges import check_position, position_range

        check_position(self.chains, load, x0, "x0")
        self._x_lo, self._x_hi = position_range(self.chains, load)
        self.x, self.v = x0, v0
        self.dist = as_disturbance(disturbance)
        self.t_on = _nonneg("switch_on_time", switch_on_time)
        self.t_off = _nonneg("switch_off_time", switch_off_time)
        if sample_dt is not None:
            sample_dt = _finite("sample_dt", sample_dt)
            if sample_dt <= 0:
                raise ParameterError(f"sample_dt must be > 0 (seconds) but is {sample_dt}")
        self.sample_dt = sample_dt
        self.max_events = int(max_events)
        self._n_iter = 0
        # the load's one form: s(x) = s(0) - k x, lambda_c(x) = a_c + b_c x
        self._m = form.mass
        self._c = form.damping
        self._kr = form.stiffness
        self._kr_f0 = form.spring_offset
        self._ab = list(zip(form.alpha, form.beta, strict=True))
        self._sig = list(form.sigma)
        # solenoids
        if initial_pattern is None:
            masks = tuple(np.zeros(ch._k.shape, dtype=bool) for ch in self.chains)
        else:
            masks = normalize_patterns(self.chains, initial_pattern, "initial_pattern")
        self._cmd = [m.copy() for m in masks]
        self._pulled = [np.zeros_like(m) for m in masks]
        self._pending: dict[tuple[int, int, int], tuple[float, bool]] = {}
        self._pd_cache: dict[tuple[int, bytes], _PatternData] = {}
        self._norm_cache: dict[tuple, tuple[np.ndarray, ...]] = {}
        self._pd = [self._pattern_data(c, m) for c, m in enumerate(masks)]
        # ledger
        self.w_switch = 0.0
        self.w_pullout = 0.0
        self.w_dist = 0.0
        self.w_damp = 0.0
        self._d_now = self.dist.value_on(self.t, self.t)
        # records
        self._rt: list[float] = []
        self._rx: list[float] = []
        self._rv: list[float] = []
        self._rk: list[str] = []
        self._reff: list[int] = []
        self._rcmd: list[int] = []
        self._rws: list[float] = []
        self._rwp: list[float] = []
        self._rwd: list[float] = []
        self._rwc: list[float] = []
        self._rd: list[float] = []
        self._eff_ids: dict[bytes, int] = {}
        self._eff_list: list[tuple[np.ndarray, ...]] = []
        self._cmd_ids: dict[bytes, int] = {}
        self._cmd_list: list[tuple[np.ndarray, ...]] = []
        self._cur_eff = self._eff_id()
        self._cur_cmd = self._cmd_id()
        self.events: list[Event] = []
        self._cmd_times: list[float] = [self.t]
        self._cmd_seq: list[tuple[np.ndarray, ...]] = [tuple(m.copy() for m in self._cmd)]
        self._next_sample_k = 0
        if sample_dt is not None:
            self._next_sample_k = math.floor(self.t / sample_dt) + 1
        self._measured = False
        self._record("start")
        self._check_pullout("pullout")

    # --- bookkeeping --------------------------------------------------------------------------
    def _pattern_data(self, c: int, mask: np.ndarray) -> _PatternData:
        key = (c, mask.tobytes())
        pd = self._pd_cache.get(key)
        if pd is None:
            pd = _PatternData(self.chains[c], mask)
            self._pd_cache[key] = pd
        return pd

    def _eff_id(self) -> int:
        key = b"|".join(p.key for p in self._pd)
        i = self._eff_ids.get(key)
        if i is None:
            i = len(self._eff_list)
            self._eff_ids[key] = i
            self._eff_list.append(tuple(p.mask.copy() for p in self._pd))
        return i

    def _cmd_id(self) -> int:
        key = b"|".join(m.tobytes() for m in self._cmd)
        i = self._cmd_ids.get(key)
        if i is None:
            i = len(self._cmd_list)
            self._cmd_ids[key] = i
            self._cmd_list.append(tuple(m.copy() for m in self._cmd))
        return i

    def _record(self, kind: str) -> None:
        if not self._x_lo <= self.x <= self._x_hi:
            self._impossible()
        self._rt.append(self.t)
        self._rx.append(self.x)
        self._rv.append(self.v)
        self._rk.append(kind)
        self._reff.append(self._cur_eff)
        self._rcmd.append(self._cur_cmd)
        self._rws.append(self.w_switch)
        self._rwp.append(self.w_pullout)
        self._rwd.append(self.w_dist)
        self._rwc.append(self.w_damp)
        self._rd.append(self._d_now)

    def _impossible(self) -> None:
        """Stop the run: the state is not a possible configuration of the actuator."""
        from dma_opt.model.ranges import STRETCH

        raise SimulationError(
            f"the plant reached a physically impossible state at t = {self.t:.6g} s: x = "
            f"{self.x:.6g} m is outside the possible positions [{self._x_lo:.4g}, "
            f"{self._x_hi:.4g}] m (a chain length below 0 or beyond {STRETCH:g} x its rest "
            "length); the load or the disturbance is beyond what this actuator can hold")

    def _lengths(self) -> list[float]:
        return [a + b * self.x for a, b in self._ab]

    # --- public state -------------------------------------------------------------------------
    @property
    def effective_counts(self) -> tuple[np.ndarray, ...]:
        """Active motor units per unit that the plant has now, one array per chain."""
        return tuple(p.mask.sum(axis=-1) for p in self._pd)

    @property
    def commanded_counts(self) -> tuple[np.ndarray, ...]:
        """Commanded motor units per unit, one array per chain."""
        return tuple(m.sum(axis=-1) for m in self._cmd)

    @property
    def effective_masks(self) -> tuple[np.ndarray, ...]:
        """Effective solenoid state, one (P, N) boolean mask per chain."""
        return tuple(p.mask.copy() for p in self._pd)

    # --- commands ----------------------------------------------------------------------------
    def normalize(self, patterns: Any, name: str = "pattern") -> tuple[np.ndarray, ...]:
        """:func:`normalize_patterns` with a cache keyed by the pattern's bytes (fast in loops)."""
        try:
            items = patterns if isinstance(patterns, (tuple, list)) and len(self.chains) > 1 \
                else (patterns,)
            key = tuple((a.dtype.str, a.shape, a.tobytes())
                        for a in (np.asarray(p) for p in items))
        except (TypeError, ValueError):
            return normalize_patterns(self.chains, patterns, name)
        hit = self._norm_cache.get(key)
        if hit is None:
            hit = normalize_patterns(self.chains, patterns, name)
            if len(self._norm_cache) < 4096:
                self._norm_cache[key] = hit
        return hit

    def command(self, patterns: Any, name: str = "pattern") -> tuple[np.ndarray, ...]:
        """Command pattern(s) at the current time; solenoid delays then apply.

        Parameters
        ----------
        patterns : pattern or tuple of patterns
            Counts per unit or boolean masks, one per chain (a single pattern for one chain).
        name : str
            What to call ``patterns`` in an error message.

        Returns
        -------
        tuple of ndarray
            The commanded (P, N) boolean masks, one per chain.
        """
        masks = self.normalize(patterns, name)
        t = self.t
        for c, new in enumerate(masks):
            old = self._cmd[c]
            if np.array_equal(new, old):
                continue
            eff = self._pd[c].mask
            for i, j in np.argwhere(new != old):
                key = (c, int(i), int(j))
                on = bool(new[i, j])
                self._pulled[c][i, j] = False
                if on == bool(eff[i, j]):
                    self._pending.pop(key, None)  # reversal: cancel the pending switch
                else:
                    self._pending[key] = (t + (self.t_on if on else self.t_off), on)
            self._cmd[c] = new.copy()
        cid = self._cmd_id()
        if cid != self._cur_cmd:
            self._cur_cmd = cid
            self._cmd_times.append(t)
            self._cmd_seq.append(tuple(m.copy() for m in self._cmd))
        self._apply_completions()
        return masks

    def _apply_completions(self) -> None:
        due = [k for k, (tc, _) in self._pending.items() if tc <= self.t + _DUE_TOL]
        if not due:
            return
        by_chain: dict[int, list[tuple[int, int, bool]]] = {}
        for key in due:
            _, on = self._pending.pop(key)
            by_chain.setdefault(key[0], []).append((key[1], key[2], on))
        changed = False
        Ls = self._lengths()
        for c, items in sorted(by_chain.items()):
            mask = self._pd[c].mask.copy()
            for i, j, on in items:
                mask[i, j] = on
            if np.array_equal(mask, self._pd[c].mask):
                continue
            if not changed:
                self._record("switch")
                changed = True
            old = self._pd[c]
            new = self._pattern_data(c, mask)
            dE = new.energy(Ls[c]) - old.energy(Ls[c])
            self.w_switch += dE
            self._pd[c] = new
            self.events.append(Event(self.t, "switch", c, self.x, self.v, {
                "motor_units": [(i, j) for i, j, _ in items],
                "on": [on for *_, on in items],
                "energy": dE,
            }))
        if changed:
            self._cur_eff = self._eff_id()
            self._record("switch")
            self._check_pullout("latch_failed")

    def _check_pullout(self, kind: str) -> bool:
        """Drop active lobes at or above their holding force (cascading); True if any dropped."""
        any_drop = False
        Ls = self._lengths()
        for c, chain in enumerate(self.chains):
            L = Ls[c]
            dropped: list[tuple[int, int]] = []
            e_before = self._pd[c].energy(L)
            while True:
                pd = self._pd[c]
                if not (L >= pd.ult - _LEN_EPS):
                    break
                lf = pd.table.lobe_forces(max(L, 0.0))[0]  # (P, N)
                ratio = np.where(pd.mask, lf / chain._fh, 0.0)
                rmax = float(ratio.max())
                if rmax < 1.0 - _PULL_REL:
                    break
                drop = pd.mask & (ratio >= rmax * (1.0 - _PULL_REL))
                mask = pd.mask & ~drop
                self._pulled[c] |= drop
                for i, j in np.argwhere(drop):
                    dropped.append((int(i), int(j)))
                    self._pending.pop((c, int(i), int(j)), None)
                self._pd[c] = self._pattern_data(c, mask)
            if dropped:
                if not any_drop:
                    self._record("switch")
                any_drop = True
                dE = self._pd[c].energy(L) - e_before
                self.w_pullout += dE
                self.events.append(Event(self.t, kind, c, self.x, self.v, {
                    "motor_units": dropped, "energy": dE, "length": L,
                }))
        if any_drop:
            self._cur_eff = self._eff_id()
            self._record("switch")
        return any_drop

    # --- segments -----------------------------------------------------------------------------
    def _segment(self, x: float, s: float) -> tuple[float, float, float, float, list, list]:
        """Stiffness ``K``, constant force ``F0`` and the x-interval ``[lo, hi]`` of the affine
        piece holding ``x`` on the side of direction ``s``, with the event kinds at each end."""
        K = self._kr
        F0 = self._kr_f0 + self._d_now
        lo, hi = -math.inf, math.inf
        lo_k: list[tuple[str, int, int]] = []
        hi_k: list[tuple[str, int, int]] = []
        for c, pd in enumerate(self._pd):
            a, b = self._ab[c]
            L = a + b * x
            sL = s * b
            bl = pd.bl
            if sL >= 0:
                q = bisect_right(bl, L + _LEN_EPS) - 1
            else:
                q = bisect_left(bl, L - _LEN_EPS) - 1
            if q >= 0:
                S = pd.S[q]
                sig = self._sig[c]
                K -= sig * S * b
                F0 += sig * (pd.bf[q] + S * (a - bl[q]))
            Llo = bl[q] if q >= 0 else -math.inf
            Lhi = bl[q + 1] if q + 1 < len(bl) else math.inf
            kl = ("slack" if q == 0 else "class", c, q)  # crossing Llo downwards
            kh = ("taut" if q == -1 else "class", c, q + 1)  # crossing Lhi upwards
            ult = pd.ult
            ku = None
            if ult < Lhi + _LEN_EPS and math.isfinite(ult):
                ku = ("pullout", c, -1)
                if ult < Lhi - _LEN_EPS:
                    Lhi, kh = ult, None
            # map to x
            if b > 0:
                xlo, xhi, klo, khi = Llo - a, Lhi - a, [kl], [k for k in (kh, ku) if k]
            else:
                xlo, xhi, klo, khi = a - Lhi, a - Llo, [k for k in (kh, ku) if k], [kl]
            if xlo > lo + _LEN_EPS:
                lo, lo_k = xlo, klo
            elif xlo >= lo - _LEN_EPS:
                lo_k = lo_k + klo
                lo = max(lo, xlo)
            if xhi < hi - _LEN_EPS:
                hi, hi_k = xhi, khi
            elif xhi <= hi + _LEN_EPS:
                hi_k = hi_k + khi
                hi = min(hi, xhi)
        return K, F0, lo, hi, lo_k, hi_k

    def _direction(self) -> tuple[float, tuple]:
        """Direction of motion (+1, -1 or 0 at rest) and the segment on that side."""
        x, v = self.x, self.v
        if v > 0:
            return 1.0, self._segment(x, 1.0)
        if v < 0:
            return -1.0, self._segment(x, -1.0)
        seg = self._segment(x, 1.0)
        a = seg[1] - seg[0] * x
        if a > 0:
            return 1.0, seg
        if a < 0:
            return -1.0, self._segment(x, -1.0)
        return 0.0, seg

    # --- propagation --------------------------------------------------------------------------
    def _next_scheduled(self, t_end: float) -> float:
        t_next = t_end
        for tc, _ in self._pending.values():
            t_next = min(t_next, tc)
        td = self.dist.next_change(self.t)
        t_next = min(t_next, td)
        return t_next

    def advance(self, t_end: float) -> None:
        """Simulate up to time ``t_end`` (s), handling every event on the way."""
        t_end = _finite("t_end", t_end)
        if t_end < self.t:
            raise ParameterError(f"t_end = {t_end} s is before the current time {self.t} s")
        while self.t < t_end:
            t_next = self._next_scheduled(t_end)
            self._d_now = self.dist.value_on(self.t, t_next)
            self._propagate_to(t_next)
            self._d_now = self.dist.value_on(self.t, self._next_scheduled(math.inf))
            self._apply_completions()
        self._d_now = self.dist.value_on(self.t, self._next_scheduled(math.inf))

    def _samples_between(self, piece: Piece, t_a: float, t_b: float) -> None:
        """Record sample rows on the grid strictly inside ``(t_a, t_b)`` (piece starts at t_a)."""
        h = self.sample_dt
        if h is None:
            return
        k = self._next_sample_k
        x_a = piece.x0
        w_dist0, w_damp0 = self.w_dist, self.w_damp
        while k * h < t_b:
            ts = k * h
            if ts >= t_a:
                x, v = piece.state(ts - t_a)
                save = (self.t, self.x, self.v, self.w_dist, self.w_damp)
                self.t, self.x, self.v = ts, x, v
                self.w_dist = w_dist0 + self._d_now * (x - x_a)
                self.w_damp = w_damp0 + self._damping_work(piece, x, v)
                self._record("sample")
                self.t, self.x, self.v, self.w_dist, self.w_damp = save
            k += 1
        self._next_sample_k = k

    def _damping_work(self, piece: Piece, x: float, v: float) -> float:
        """``int c v^2 dt`` over the piece up to the state ``(x, v)``, from its energy identity."""
        if piece.c == 0.0:
            return 0.0
        m = piece.m
        if piece.kind == 0:
            y0 = piece.y0
            y = x - piece.xe
            return 0.5 * m * (piece.v0**2 - v * v) + 0.5 * piece.K * (y0 * y0 - y * y)
        return piece.F0 * (x - piece.x0) - 0.5 * m * (v * v - piece.v0**2)

    def _propagate_to(self, t_s: float) -> None:
        m, c = self._m, self._c
        while self.t < t_s:
            self._n_iter += 1
            if self._n_iter > self.max_events:
                raise SimulationError(
                    f"more than max_events = {self.max_events} event-loop iterations "
                    f"(t = {self.t} s); raise max_events or check for chattering"
                )
            s, (K, F0, lo, hi, lo_k, hi_k) = self._direction()
            piece = Piece(self.x, self.v, m, c, K, F0)
            h = t_s - self.t
            if s == 0.0:
                self._samples_between(piece, self.t, t_s)
                self.t = t_s
                return
            tz = piece.first_turn()
            T = min(h, tz)
            b = hi if s > 0 else lo
            tau = piece.crossing(b, s, T) if math.isfinite(b) else math.inf
            t_a = self.t
            if tau <= T:
                x_new, v_new = piece.state(tau)
                x_new = b
                t_new = t_a + tau if tau < h else t_s
                self._samples_between(piece, t_a, t_new)
                self.w_dist += self._d_now * (x_new - self.x)
                self.w_damp += self._damping_work(piece, x_new, v_new)
                self.t, self.x, self.v = t_new, x_new, v_new
                self._boundary_event(hi_k if s > 0 else lo_k, s)
            else:
                x_new, v_new = piece.state(T)
                if T == tz and T < h:
                    v_new = 0.0
                    t_new = t_a + T
                else:
                    t_new = t_s
                self._samples_between(piece, t_a, t_new)
                self.w_dist += self._d_now * (x_new - self.x)
                self.w_damp += self._damping_work(piece, x_new, v_new)
                self.t, self.x, self.v = t_new, x_new, v_new

    def _boundary_event(self, kinds: list, s: float) -> None:
        pull = False
        for kind, c, q in kinds:
            if kind == "pullout":
                pull = True
                continue
            b = self._ab[c][1]
            L = self._ab[c][0] + b * self.x
            if kind in ("taut", "slack"):
                kind = "taut" if s * b > 0 else "slack"
            self.events.append(Event(self.t, kind, c, self.x, self.v,
                                     {"breakpoint": q, "length": L}))
        if kinds and not pull:
            self._record("event")
        if pull and not self._check_pullout("pullout"):
            self._record("event")

    # --- the plant interface of the closed-loop harness -----------------------------------------
    def measure(self) -> Measurement:
        """Return the exact state as a :class:`Measurement`; every call after the first also
        records a ``"control"`` row (the first instant is the ``"start"`` row)."""
        if self._measured:
            self._record("control")
        self._measured = True
        return Measurement(t=self.t, position=self.x, velocity=self.v,
                           commanded=self.commanded_counts, effective=self.effective_counts)

    def finish(self, steps: list | None = None) -> Trajectory:
        """Record the ``"end"`` row and return the :class:`~dma_opt.sim.Trajectory`."""
        self._record("end")
        return self.trajectory(steps)

    # --- results ------------------------------------------------------------------------------
    def record(self, kind: str = "control") -> None:
        """Record the current state as a row of the trajectory."""
        self._record(kind)

    def trajectory(self, steps: list | None = None) -> Trajectory:
        """The recorded rows, events and ledger as a :class:`~dma_opt.sim.Trajectory`."""
        return Trajectory(
            chains=self.chains,
            load=self.load,
            t=np.array(self._rt),
            x=np.array(self._rx),
            v=np.array(self._rv),
            row_kind=np.array(self._rk),
            effective_masks=list(self._eff_list),
            effective_id=np.array(self._reff, dtype=np.int64),
            commanded_masks=list(self._cmd_list),
            commanded_id=np.array(self._rcmd, dtype=np.int64),
            work_switch=np.array(self._rws),
            work_pullout=np.array(self._rwp),
            work_disturbance=np.array(self._rwd),
            work_damping=np.array(self._rwc),
            disturbance=np.array(self._rd),
            events=list(self.events),
            steps=list(steps or []),
            command_times=np.array(self._cmd_times),
            command_masks_seq=list(self._cmd_seq),
        )
