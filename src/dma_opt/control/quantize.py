r"""Quantization of a continuous force command into an activation pattern (paper Sec. 3.3.1).

The feedback law asks for a chain force ``u`` (N) at the current chain length ``L``; the actuator
can only produce the finitely many forces ``F(L; p)`` of its patterns.  Two methods:

**Method I (constant scaling).**  A taut chain of identical units is, past Class II, exactly linear
in length *and* in the activation level ``n`` (``docs/actuator.md``):

.. math:: F_{lin}(L; n) = K (L - P l_o + n\, l_t / N), \qquad K = N k / P,

so the level closest to the command under that scaling is
``n = round(N / l_t (u / K - L + P l_o))``, clipped to ``[0, n_max]``; the pattern is that level
spread as evenly as the healthy motor units allow.  Error bound (proved in the docstring of
:meth:`LinearQuantizer.error_bound`): with ``F`` the pattern's true force and ``M_i`` its counts,

.. math:: |F - u| \le \frac{K l_t}{2N}
          + K \sum_{i:\,0<M_i<N} \frac{N - M_i}{N}\,\max\Big(0,\; l_t - \frac{F}{M_i k}\Big)

when the command is inside the range (no saturation, no pull-out cap) and the chain is taut.  The
second term is the Class-II softness the linear scaling ignores; it vanishes once every unit is
past its critical length.

**Method II (lookup table).**  Offline: the exact force of every pattern on a grid of lengths
(:meth:`LookupTable.build`, batched over all patterns).  Online: linear interpolation in length
(exact when the grid covers every breakpoint's cell boundaries, otherwise off by at most the
convexity defect of one cell, :meth:`LookupTable.interpolation_error_bound`), then the pattern
whose force is nearest the command; ties (forces within ``tie_tol``) go to the fewest solenoid
toggles from the previous pattern, then to the lowest activation level, then to the lowest index.

**Pull-out.**  Neither method picks a pattern whose ultimate length is below the current chain
length (or below the predicted next length when one is given): the canonical problem forbids
pull-out, and a pattern that would be pulled out does not produce its tabulated force.  The all-off
pattern never pulls out, so a choice always exists.

**Saturation.**  A command above every allowed force (or below every one) gets the extreme pattern;
the :class:`Quantization` record says ``saturated = "high"`` (or ``"low"``).

**Antagonistic pairs.**  :class:`PairQuantizer` picks ``(p_A, p_B)`` whose net force
``F_B(D - x; p_B) - F_A(x; p_A)`` is nearest the command, with the same tie rules on the summed
toggles and levels.

**Any load.**  Callers that hold a load use the :class:`Quantizer` protocol, built by
:func:`make_quantizer` from the chains and the load's :class:`~dma_opt.model.loads.LoadForm`:
``quantize_net(G, x)`` returns the pattern per chain whose net actuator force on the mass,
``sum_c sigma_c F_c(lambda_c(x); p_c)``, is nearest ``G`` (:class:`ChainQuantizer` for one
chain, :class:`PairQuantizer` for two), so no caller branches on the kind of load.
"""

from __future__ import annotations

import bisect
import json
from dataclasses import asdict, dataclass
from typing import Literal, NamedTuple, Protocol, runtime_checkable

import numpy as np

from dma_opt.errors import ParameterError, PatternError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load, LoadForm, as_chains, is_load
from dma_opt.model.pattern_sets import chain_patterns, toggle_matrix


class TableMismatchError(ParameterError):
    """A stored lookup table was built for a different actuator than the one it is used with."""


Saturation = Literal["", "high", "low"]


class Quantization(NamedTuple):
    """The outcome of one quantization step (part of the controller's step record).

    A named tuple (immutable, and cheap to create on the 20 us look-up path).

    Attributes
    ----------
    pattern : ndarray of int, shape (P,)
        The chosen pattern (counts; canonical order for identical units).
    index : int
        Its row in the quantizer's pattern list.
    command : float
        The force asked for, in N.
    force : float
        The force the chosen pattern produces at the length (table value), in N.
    saturated : {"", "high", "low"}
        Whether the command was outside the allowed forces.
    n_allowed : int
        Patterns that passed the pull-out test.
    pullout_limited : bool
        Method I: the level had to be lowered to avoid pull-out.
    """

    pattern: np.ndarray
    index: int
    command: float
    force: float
    saturated: Saturation
    n_allowed: int
    pullout_limited: bool = False

    @property
    def error(self) -> float:
        """``force - command`` in N."""
        return self.force - self.command


def chain_config(chain: Chain) -> dict:
    """A JSON-ready description of a chain (the UnitParams fields of every unit and ``n_units``)."""
    units = []
    for u in chain.units:
        d = asdict(u)
        units.append({k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()})
    return {"n_units": chain.n_units, "units": units}


def align_pattern(previous: np.ndarray | None, new: np.ndarray, identical: bool = True) -> np.ndarray:
    r"""Reorder ``new`` (identical units) so that switching from ``previous`` toggles least.

    For identical units only the multiset of counts matters; giving the ``j``-th largest new count
    to the unit that has the ``j``-th largest previous count makes the in-place toggle count equal
    to the sorted L1 distance, the least over all orderings (``docs/mpc.md``).  Ties in
    ``previous`` keep unit order.  Non-identical units are returned unchanged.
    """
    new = np.asarray(new, dtype=np.int64)
    if previous is None or not identical:
        return new.copy()
    prev = np.asarray(previous, dtype=np.int64)
    if prev.shape != new.shape:
        raise PatternError(f"previous has shape {prev.shape} but new has shape {new.shape}")
    order = np.argsort(-prev, kind="stable")
    out = np.empty_like(new)
    out[order] = -np.sort(-new)
    return out


def _pattern_index(patterns: np.ndarray, identical: bool) -> dict[bytes, int]:
    keys = -np.sort(-patterns, axis=1) if identical else patterns
    return {np.ascontiguousarray(r, dtype=np.int64).tobytes(): i for i, r in enumerate(keys)}


# =============================================================================================
# Method I
# =============================================================================================
class LinearQuantizer:
    r"""Method I: constant scaling of force, length and activation level.

    Parameters
    ----------
    chain : Chain
        The actuator; every lobe must share ``k``, ``l_a`` and ``l_o`` (failed motor units allowed).
    respect_pullout : bool
        Lower the level until the evenly spread pattern holds at the length (default True).
    """

    def __init__(self, chain: Chain, respect_pullout: bool = True) -> None:
        k = np.concatenate([u.k for u in chain.units])
        la = np.concatenate([u.l_a for u in chain.units])
        lo = np.concatenate([u.l_o for u in chain.units])
        nmu = {u.n_motor_units for u in chain.units}
        if len(nmu) != 1 or np.ptp(k) > 0 or np.ptp(la) > 0 or np.ptp(lo) > 0:
            raise ParameterError(
                "chain: Method I needs units with identical lobes (one k, l_a, l_o and N); "
                "use Method II (TableQuantizer) for heterogeneous units"
            )
        self.chain = chain
        self.N = int(nmu.pop())
        self.P = chain.n_units
        self.k = float(k[0])
        self.l_a = float(la[0])
        self.l_o = float(lo[0])
        self.l_t = self.l_o - self.l_a
        self.K = self.N * self.k / self.P
        self.caps = np.asarray(chain.n_healthy, dtype=np.int64)
        self.n_max = int(self.caps.sum())
        self.respect_pullout = respect_pullout
        pats = np.array([self.spread(n) for n in range(self.n_max + 1)], dtype=np.int64)
        self.patterns = pats
        tab = chain.table(pats)
        self._table = tab
        self._ult = tab.ultimate_length()

    def spread(self, level: int) -> np.ndarray:
        """Level ``n`` spread as evenly as the healthy counts allow (water filling), sorted down."""
        if level < 0 or level > self.n_max:
            raise PatternError(f"level = {level} but it must be in [0, {self.n_max}]")
        counts = np.zeros(self.P, dtype=np.int64)
        left = int(level)
        while left > 0:
            room = np.flatnonzero(counts < self.caps)
            # add one to the least-filled units with room, in unit order
            m = counts[room].min()
            for i in room[counts[room] == m]:
                if left == 0:
                    break
                counts[i] += 1
                left -= 1
        if self.chain.identical:
            counts = -np.sort(-counts)
        return counts

    def linear_force(self, length: float, level: int | np.ndarray) -> np.ndarray | float:
        """``K (L - P l_o + n l_t / N)``: the scaling law (no Class II, no slack)."""
        return self.K * (length - self.P * self.l_o + np.asarray(level) * self.l_t / self.N)

    def level_for(self, command: float, length: float) -> float:
        """The real-valued level the scaling law needs: ``N / l_t (u / K - L + P l_o)``."""
        return self.N / self.l_t * (command / self.K - length + self.P * self.l_o)

    def quantize(
        self, command: float, length: float, previous: np.ndarray | None = None,
        length_next: float | None = None,
    ) -> Quantization:
        """The Method I pattern for force ``command`` at chain length ``length``.

        ``previous`` is unused by Method I (kept for a common signature); ``length_next`` tightens
        the pull-out test to ``max(length, length_next)``.
        """
        if not np.isfinite(command):
            raise ParameterError(f"command must be a finite force in N but is {command!r}")
        if not np.isfinite(length) or length < 0:
            raise ParameterError(f"length must be a finite length >= 0 in m but is {length!r}")
        raw = self.level_for(command, length)
        n = int(np.clip(np.rint(raw), 0, self.n_max))
        sat: Saturation = "high" if raw > self.n_max + 0.5 else ("low" if raw < -0.5 else "")
        lmax = length if length_next is None else max(length, length_next)
        limited = False
        n_allowed = self.n_max + 1
        if self.respect_pullout:
            ok = self._ult >= lmax
            n_allowed = int(ok.sum())
            while n > 0 and not ok[n]:
                n -= 1
                limited = True
            if limited:
                sat = "high"
        f = float(self.chain.force(length, self.patterns[n]))  # exact (cached table)
        return Quantization(self.patterns[n].copy(), n, float(command), f, sat, n_allowed, limited)

    def error_bound(self, pattern: np.ndarray, force: float) -> float:
        r"""Bound on ``|F - u|`` for a Method I choice that was neither saturated nor capped.

        Proof.  Unit ``i`` with ``M_i`` active lobes has ``f_i(l) >= N k (l - l_o + M_i l_t / N)``
        with equality past ``l_o``, so its length at force ``F`` is shorter than the line's by
        ``delta_i(F) = (N - M_i)/N max(0, l_t - F/(M_i k))`` (0 for ``M_i`` in {0, N}).  Then
        ``F - F_lin(L; n) = K sum_i delta_i(F)`` (``F_lin(L) = F - K sum_i delta_i``), and rounding
        the level costs at most ``K l_t / (2N)``.
        """
        M = np.asarray(pattern, dtype=float)
        mid = (M > 0) & (M < self.N)
        slack = np.zeros_like(M)
        slack[mid] = (self.N - M[mid]) / self.N * np.maximum(
            0.0, self.l_t - force / (M[mid] * self.k))
        return float(self.K * self.l_t / (2 * self.N) + self.K * slack.sum())


# =============================================================================================
# Method II
# =============================================================================================
@dataclass(frozen=True, eq=False)
class LookupTable:
    """Forces of every pattern on a grid of chain lengths, with the actuator it belongs to.

    Attributes
    ----------
    patterns : ndarray of int, shape (B, P)
    grid : ndarray, shape (G,)
        Strictly increasing chain lengths, m.
    forces : ndarray, shape (B, G)
        Exact chain force of each pattern at each grid length, N.
    ultimate_length : ndarray, shape (B,)
        Pull-out length of each pattern (``inf`` when nothing is active).
    config : dict
        :func:`chain_config` of the actuator; :meth:`check` refuses any other chain.
    """

    patterns: np.ndarray
    grid: np.ndarray
    forces: np.ndarray
    ultimate_length: np.ndarray
    config: dict

    @classmethod
    def build(
        cls, chain: Chain, grid: np.ndarray | None = None, n_points: int = 1000,
        patterns: np.ndarray | None = None,
    ) -> LookupTable:
        """Tabulate ``Chain.table(patterns).force(grid)`` (one batched call).

        The default grid spans the shortest slack length to one cell past the last force breakpoint
        of any pattern: below it every force is 0 and in and beyond its last cell every force is
        linear, so the end cells extrapolate exactly.
        """
        pats = chain_patterns(chain) if patterns is None else np.asarray(patterns, dtype=np.int64)
        if grid is None:
            from dma_opt.budget import check_lookup_table

            if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)):
                raise ParameterError(f"n_points must be an integer >= 2 but is {n_points!r}")
            check_lookup_table(len(pats), n_points)  # before the table is built
        tab = chain.table(pats)
        if grid is None:
            if n_points < 2:
                raise ParameterError(f"n_points must be >= 2 but is {n_points}")
            bl = tab.breaks_length
            hi = float(np.max(np.where(np.isfinite(bl), bl, -np.inf)))
            lo = float(tab.slack_length.min())
            if hi <= lo:
                hi = lo + 1e-3
            if n_points >= 3:
                # one whole cell beyond the last breakpoint, so extrapolation above is exact
                hi = (hi * (n_points - 1) - lo) / (n_points - 2)
            grid = np.linspace(lo, hi, n_points)
        g = np.asarray(grid, dtype=float)
        if g.ndim != 1 or g.size < 2 or not np.all(np.diff(g) > 0) or not np.all(np.isfinite(g)):
            raise ParameterError("grid must be a 1-D strictly increasing array of >= 2 lengths")
        if g[0] < 0:
            raise ParameterError(f"grid must hold lengths >= 0 but starts at {g[0]}")
        return cls(pats.copy(), g, tab.force(g), tab.ultimate_length(), chain_config(chain))

    def check(self, chain: Chain) -> None:
        """Raise :class:`TableMismatchError` unless the table was built for ``chain``."""
        mine = self.config
        theirs = chain_config(chain)
        if json.dumps(mine, sort_keys=True) != json.dumps(theirs, sort_keys=True):
            diffs = []
            if mine.get("n_units") != theirs["n_units"]:
                diffs.append(f"n_units {mine.get('n_units')} vs {theirs['n_units']}")
            for i, (a, b) in enumerate(zip(mine.get("units", []), theirs["units"], strict=False)):
                for key in b:
                    if a.get(key) != b[key]:
                        diffs.append(f"unit {i} {key}: table {a.get(key)} vs actuator {b[key]}")
            raise TableMismatchError(
                "lookup table was built for a different actuator: "
                + ("; ".join(diffs[:4]) or "configuration differs")
            )

    def interpolation_error_bound(self) -> float:
        r"""Largest possible interpolation error between grid points, over all patterns (N).

        Each force is convex piecewise linear; on a cell of width ``h`` whose end slopes differ by
        ``Delta s`` the chord exceeds the function by at most ``Delta s h / 4``.  End slopes are taken
        from the neighbouring cells (exact for a grid whose cells hold at most one breakpoint).
        """
        h = np.diff(self.grid)
        s = np.diff(self.forces, axis=1) / h  # (B, G-1) chord slopes
        # slope change across each cell is bounded by the chord-slope change of its neighbours
        ds = np.zeros_like(s)
        ds[:, 1:-1] = s[:, 2:] - s[:, :-2]
        ds[:, 0] = s[:, 1] - s[:, 0] if s.shape[1] > 1 else 0.0
        ds[:, -1] = s[:, -1] - s[:, -2] if s.shape[1] > 1 else 0.0
        return float(np.max(np.abs(ds) * h / 4.0))


class TableQuantizer:
    r"""Method II: nearest force in a :class:`LookupTable`, ties by toggles then level.

    Parameters
    ----------
    chain : Chain
        The actuator (checked against the table).
    table : LookupTable, optional
        Built with :meth:`LookupTable.build` when omitted.
    respect_pullout : bool
        Leave out patterns whose ultimate length is below the length (default True).
    tie_tol : float
        Forces within this many newtons of the best count as ties (default 1e-9).
    """

    def __init__(
        self, chain: Chain, table: LookupTable | None = None, respect_pullout: bool = True,
        tie_tol: float = 1e-9,
    ) -> None:
        tab = LookupTable.build(chain) if table is None else table
        tab.check(chain)
        if not tie_tol >= 0:
            raise ParameterError(f"tie_tol must be >= 0 but is {tie_tol!r}")
        self.chain = chain
        self.table = tab
        self.patterns = tab.patterns
        self.respect_pullout = respect_pullout
        self.tie_tol = float(tie_tol)
        g = tab.grid
        self._g = g
        self._glist = g.tolist()
        self._g0 = float(g[0])
        self._G = g.size
        h = np.diff(g)
        self._uniform = bool(np.allclose(h, h[0], rtol=1e-9, atol=0.0))
        self._h = float(h[0])
        # columns sorted by ultimate length: the patterns allowed at length L are a suffix
        order = np.argsort(tab.ultimate_length, kind="stable")
        self._order = order
        self._ult_sorted = tab.ultimate_length[order].tolist()
        self._F = np.ascontiguousarray(tab.forces[order].T)  # (G, B) rows per grid point
        self._S = np.ascontiguousarray((np.diff(tab.forces, axis=1) / h)[order].T)  # (G-1, B)
        self._ult = tab.ultimate_length.copy()
        self._level = self.patterns.sum(axis=1)
        B = self.patterns.shape[0]
        tog = toggle_matrix(chain, self.patterns)
        self._tog = tog
        # one key per (previous row, candidate column): toggles first, then level, then index
        key = (tog * (self._level.max() + 1) + self._level[None, :]) * B + np.arange(B)[None, :]
        self._key = np.ascontiguousarray(key[:, order].astype(np.float64))
        self._index = _pattern_index(self.patterns, chain.identical)
        self._identical = chain.identical
        self._B = B

    def index_of(self, pattern: np.ndarray) -> int:
        """Row of ``pattern`` in the table (any order for identical units)."""
        p = np.asarray(pattern, dtype=np.int64)
        key = (-np.sort(-p) if self._identical else p).tobytes()
        try:
            return self._index[key]
        except KeyError:
            raise PatternError(f"pattern {p.tolist()} is not in the lookup table") from None

    def _cell(self, length: float) -> int:
        if self._uniform:
            i = int((length - self._g0) / self._h)
        else:
            i = bisect.bisect_right(self._glist, length) - 1
        return min(max(i, 0), self._G - 2)

    def forces_at(self, length: float) -> np.ndarray:
        """Interpolated force of every pattern (table row order) at ``length``.

        Outside the grid the end cells extrapolate linearly (clipped at 0 below it): exact for the
        default grid, which spans the shortest slack length to the last breakpoint.
        """
        i = self._cell(length)
        f = self._F[i] + (length - self._glist[i]) * self._S[i]
        if length < self._g0:  # chain forces are never negative (exact below the slack lengths)
            np.maximum(f, 0.0, out=f)
        out = np.empty_like(f)
        out[self._order] = f
        return out

    def quantize(
        self, command: float, length: float, previous: np.ndarray | int | None = None,
        length_next: float | None = None,
    ) -> Quantization:
        """The Method II pattern for force ``command`` (N) at chain length ``length`` (m).

        ``previous`` (a pattern or its row index) sets the toggle tie-break; ``length_next``
        tightens the pull-out test to ``max(length, length_next)``.
        """
        i = self._cell(length)
        lmax = length if length_next is None or length_next < length else length_next
        k = bisect.bisect_left(self._ult_sorted, lmax) if self.respect_pullout else 0
        k = min(k, self._B - 1)  # the all-off pattern (ultimate length inf) is always allowed
        f = self._F[i, k:] + (length - self._glist[i]) * self._S[i, k:]
        if length < self._g0:  # chain forces are never negative (exact below the slack lengths)
            np.maximum(f, 0.0, out=f)
        err = np.abs(f - command)
        jj = int(err.argmin())
        best = float(err[jj])
        cand = err <= best + self.tie_tol
        if np.count_nonzero(cand) > 1:
            if previous is None:
                prow = 0
            elif isinstance(previous, (int, np.integer)):
                prow = int(previous)
            else:
                prow = self.index_of(previous)
            jj = int(np.argmin(np.where(cand, self._key[prow, k:], np.inf)))
        fj = float(f[jj])
        sat: Saturation = ""
        if best > self.tie_tol:
            if fj < command and f.max() < command:
                sat = "high"
            elif fj > command and f.min() > command:
                sat = "low"
        j = int(self._order[k + jj])
        return Quantization(self.patterns[j].copy(), j, float(command), fj, sat, self._B - k)


# =============================================================================================
# antagonistic pairs
# =============================================================================================
class NetQuantization(NamedTuple):
    """The outcome of quantizing a net actuator force into one pattern per chain.

    A named tuple (immutable and cheap to create on the per-step path, like
    :class:`Quantization`).

    Attributes
    ----------
    patterns : tuple of ndarray
        The chosen pattern of each chain (counts).
    indices : tuple of int
        Their rows in each chain's pattern list.
    command : float
        The net force on the mass asked for, ``sum_c sigma_c F_c``, in N.
    force : float
        The net force the patterns produce there, in N.
    saturated : {"", "high", "low"}
        ``"high"``: no allowed pattern gives a larger net force than the command (``"low"``: no
        smaller one).
    n_allowed : int
        Number of pattern combinations allowed by the pull-out test.
    """

    patterns: tuple[np.ndarray, ...]
    indices: tuple[int, ...]
    command: float
    force: float
    saturated: Saturation
    n_allowed: int

    @property
    def error(self) -> float:
        """``force - command`` in N."""
        return self.force - self.command


class PairQuantizer:
    r"""Nearest net force ``F_B(D - x; p_B) - F_A(x; p_A)`` over all pattern pairs.

    Method ``"II"`` searches every allowed pair of the two lookup tables; ties go to the fewest
    summed toggles, then the lowest summed level.  Method ``"I"`` uses one chain at a time: the
    other is all off, and the active one gets the Method I pattern for the force it must add.

    Parameters
    ----------
    chains : tuple of Chain
        Chains A and B.
    load : Load
        A two-chain antagonistic load (its form: chain A of length ``x`` pulling towards ``-x``,
        chain B of length ``D - x`` pulling towards ``+x``); gives the fixture distance ``D``.
    method : {"I", "II"}
    tables : tuple of LookupTable, optional
        Method II tables (built when omitted).
    respect_pullout : bool
    tie_tol : float
    """

    def __init__(
        self, chains: tuple[Chain, Chain], load: Load, method: str = "II",
        tables: tuple[LookupTable, LookupTable] | None = None, respect_pullout: bool = True,
        tie_tol: float = 1e-9,
    ) -> None:
        form = load.form if is_load(load) else None
        if form is None or form.n_chains != 2 or form.alpha[0] != 0.0 \
                or form.beta != (1.0, -1.0) or form.sigma != (-1.0, 1.0):
            raise ParameterError(
                "load must be a two-chain antagonistic load (chain A of length x pulling towards "
                f"-x, chain B of length D - x pulling towards +x) but is {type(load).__name__}"
            )
        if len(chains) != 2:
            raise ParameterError(f"chains must be (chain A, chain B) but {len(chains)} given")
        if method not in ("I", "II"):
            raise ParameterError(f"method must be 'I' or 'II' but is {method!r}")
        self.method = method
        self.D = float(form.alpha[1])
        self.chains = tuple(chains)
        if method == "II":
            ta, tb = (None, None) if tables is None else tables
            self.qa = TableQuantizer(chains[0], ta, respect_pullout, tie_tol)
            self.qb = TableQuantizer(chains[1], tb, respect_pullout, tie_tol)
            la, lb = self.qa._level, self.qb._level
            self._lev = (la[:, None] + lb[None, :]).astype(float)
        else:
            self.la = LinearQuantizer(chains[0], respect_pullout)
            self.lb = LinearQuantizer(chains[1], respect_pullout)
        self.respect_pullout = respect_pullout
        self.tie_tol = float(tie_tol)

    def quantize_net(
        self, command: float, x: float, previous: tuple[np.ndarray, ...] | None = None,
        x_next: float | None = None,
    ) -> NetQuantization:
        """The :class:`Quantizer` protocol: the same as :meth:`quantize`."""
        return self.quantize(command, x, previous, x_next)

    def quantize(
        self, command: float, x: float, previous: tuple[np.ndarray, ...] | None = None,
        x_next: float | None = None,
    ) -> PairQuantization:
        """Pattern pair for net force ``command`` (N, positive along +x) at position ``x``."""
        xb = self.D - x
        if self.method == "I":
            return self._method_one(command, x, xb, x_next)
        qa, qb = self.qa, self.qb
        fa, fb = qa.forces_at(x), qb.forces_at(xb)
        net = fb[None, :] - fa[:, None]
        err = np.abs(net - command)
        n_allowed = err.size
        if self.respect_pullout:
            xa_max = x if x_next is None else max(x, x_next)
            xb_max = xb if x_next is None else max(xb, self.D - x_next)
            oka = qa._ult >= xa_max
            okb = qb._ult >= xb_max
            ok = oka[:, None] & okb[None, :]
            err = np.where(ok, err, np.inf)
            n_allowed = int(oka.sum() * okb.sum())
        else:
            ok = np.ones_like(err, dtype=bool)
        best = err.min()
        if previous is None:
            ta = np.zeros(fa.size)
            tb = np.zeros(fb.size)
        else:
            ta = qa._tog[qa.index_of(previous[0])].astype(float)
            tb = qb._tog[qb.index_of(previous[1])].astype(float)
        key = (ta[:, None] + tb[None, :]) * (self._lev.max() + 1) + self._lev
        cand = err <= best + self.tie_tol
        flat = int(np.argmin(np.where(cand, key, np.inf)))
        i, j = divmod(flat, fb.size)
        F = float(net[i, j])
        sat: Saturation = ""
        if best > self.tie_tol:
            allowed = net[ok]
            if F < command and not np.any(allowed > command):
                sat = "high"
            elif F > command and not np.any(allowed < command):
                sat = "low"
        return PairQuantization((qa.patterns[i], qb.patterns[j]), (i, j), float(command), F, sat,
                                n_allowed)

    def _method_one(self, command: float, x: float, xb: float, x_next: float | None) -> PairQuantization:
        la, lb = self.la, self.lb
        fa0 = float(la.chain.force(max(x, 0.0), la.patterns[0]))
        fb0 = float(lb.chain.force(max(xb, 0.0), lb.patterns[0]))
        xbn = None if x_next is None else self.D - x_next
        if command >= fb0 - fa0:  # chain B pulls towards +x
            q = lb.quantize(command + fa0, xb, length_next=xbn)
            pa, pb = la.patterns[0], q.pattern
            F = q.force - fa0
            idx = (0, q.index)
        else:
            q = la.quantize(fb0 - command, x, length_next=x_next)
            pa, pb = q.pattern, lb.patterns[0]
            F = fb0 - q.force
            idx = (q.index, 0)
        sat: Saturation = q.saturated
        if sat:  # a saturated A-chain command is a low net force
            sat = ("high" if idx[0] == 0 else "low")
        return PairQuantization((pa.copy(), pb.copy()), idx, float(command), float(F), sat,
                                q.n_allowed)


PairQuantization = NetQuantization
"""The outcome of :class:`PairQuantizer` (a :class:`NetQuantization` with two patterns)."""


@runtime_checkable
class Quantizer(Protocol):
    """What a controller needs from a quantizer, whatever the load (:func:`make_quantizer`)."""

    chains: tuple[Chain, ...]

    def quantize_net(
        self, command: float, x: float, previous: tuple[np.ndarray, ...] | None = None,
        x_next: float | None = None,
    ) -> NetQuantization:
        """One pattern per chain whose net force on the mass at ``x`` is nearest ``command``.

        ``previous`` (one pattern per chain) breaks ties by toggles; ``x_next`` tightens the
        pull-out test to the chain lengths at both ``x`` and ``x_next``.
        """


class ChainQuantizer:
    r"""A one-chain quantizer (Method I or II) on any one-chain load.

    The net force on the mass is ``sigma F(lambda(x); p)`` with ``lambda(x) = alpha + beta x``
    (the load's form), so the chain must give ``F = sigma G`` for a net command ``G``; the
    chain-force quantizer is asked that at length ``lambda(x)`` (and ``lambda(x_next)``).

    Parameters
    ----------
    quantizer : TableQuantizer or LinearQuantizer
        The chain-force quantizer.
    form : LoadForm
        The load's form (one chain).
    """

    def __init__(self, quantizer: TableQuantizer | LinearQuantizer, form: LoadForm) -> None:
        if form.n_chains != 1:
            raise ParameterError(
                f"ChainQuantizer needs a one-chain load but the load has {form.n_chains} chains"
            )
        self.quantizer = quantizer
        self.form = form
        self.chains = (quantizer.chain,)
        self._a, self._b, self._s = form.alpha[0], form.beta[0], form.sigma[0]

    def quantize_net(
        self, command: float, x: float, previous: tuple[np.ndarray, ...] | None = None,
        x_next: float | None = None,
    ) -> NetQuantization:
        """See :class:`Quantizer`."""
        a, b, sg = self._a, self._b, self._s
        L = a + b * x
        L_next = None if x_next is None else a + b * x_next
        prev = None if previous is None else previous[0]
        q = self.quantizer.quantize(sg * command, L, prev, L_next)
        sat: Saturation = q.saturated
        if sat and sg < 0:
            sat = "low" if sat == "high" else "high"
        return NetQuantization((q.pattern,), (q.index,), float(command), float(sg * q.force), sat,
                               q.n_allowed)


def make_quantizer(
    chains: Chain | tuple[Chain, ...], load: Load, method: str = "II",
    tables: LookupTable | tuple[LookupTable, ...] | None = None, respect_pullout: bool = True,
    tie_tol: float = 1e-9, n_points: int | None = None,
) -> Quantizer:
    """The :class:`Quantizer` of ``chains`` on ``load`` (chosen by the load's number of chains).

    Parameters
    ----------
    chains : Chain or tuple of Chain
        One chain per chain of the load.
    load : Load
        Any load of :mod:`dma_opt.model.loads`.
    method : {"I", "II"}
        Constant scaling (Method I) or lookup table (Method II).
    tables : LookupTable or tuple of LookupTable, optional
        Prebuilt Method II tables, one per chain (one table serves identical chains).
    respect_pullout, tie_tol
        As in :class:`TableQuantizer`.
    n_points : int, optional
        Grid size of tables built here (default that of :meth:`LookupTable.build`).
    """
    chs = as_chains(chains, load)
    form = load.form
    if method not in ("I", "II"):
        raise ParameterError(f"method must be 'I' or 'II' but is {method!r}")
    if isinstance(tables, LookupTable):
        tables = (tables,) * len(chs)
    if tables is not None and len(tables) != len(chs):
        raise ParameterError(
            f"tables must give one LookupTable per chain ({len(chs)}) but gives {len(tables)}"
        )
    if form.n_chains == 2:
        if tables is None and method == "II" and n_points is not None:
            tables = tuple(LookupTable.build(c, n_points=n_points) for c in chs)
        return PairQuantizer((chs[0], chs[1]), load, method,
                             None if tables is None else (tables[0], tables[1]),
                             respect_pullout, tie_tol)
    if form.n_chains != 1:
        raise ParameterError(f"no quantizer for a load with {form.n_chains} chains")
    if method == "I":
        return ChainQuantizer(LinearQuantizer(chs[0], respect_pullout), form)
    if tables is not None:
        tab = tables[0]
    else:
        tab = LookupTable.build(chs[0]) if n_points is None else \
            LookupTable.build(chs[0], n_points=n_points)
    return ChainQuantizer(TableQuantizer(chs[0], tab, respect_pullout, tie_tol), form)
