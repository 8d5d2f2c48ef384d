r"""An independent certificate of global optimality: interval branch and bound on monotone bounds.

It applies when only lobe stiffnesses are free (``stiffness = "shared"`` or ``"per_unit"``, rest
lengths and strokes fixed) and the sampled variation multiplies them.  Every quantity of the
design problem is then monotone in the design variables ``k`` (one scale per unit) once it is
written with the right arguments separated:

- the chain length at a force, ``L(F; k)``, is increasing in ``F`` and decreasing in every ``k``
  (stiffer lobes stretch less);
- a critical force ``F^c_i = K^a_i t_i`` is increasing in unit ``i``'s scale, so a critical
  length ``L(F^c_i(k_i); k)`` lies in ``[L(F^c_i(k^lo_i); k^hi), L(F^c_i(k^hi_i); k^lo)]`` on a
  box ``[k^lo, k^hi]``, and so does each sorted critical length (order statistics are monotone).
  At its own critical force unit ``i`` is exactly at its stop (``g_i(F^c_i) = l^o_i`` for any
  ``k_i``), so that term is the constant ``l^o_i``: the critical length is then
  ``l^o_i + sum_{j != i} g_j(F^c_i(k_i); k_j)``, every term rising with ``k_i`` and falling with
  its own ``k_j``, and the two corners give its exact range on the box;
- the force at a chain length, ``F(L; k)``, and the blocked force are increasing in ``k``;
- the ultimate (pull-out) length is non-increasing in ``k``: the force ``F^u`` at which the most
  loaded active lobe reaches its holding force does not grow with the unit's scale (a Class II
  lobe carries the fixed share ``k_{ij}/K^a_i`` of the force, a Class III lobe more as the unit
  stiffens), and ``L(F^u; k)`` decreases in ``k``.

So on each box, evaluating the chain law at its two extreme corners bounds every error and every
constraint; the objective's lower bound follows (``|e| >= dist(0, [e^lo, e^hi])``), a box whose
pull-out or force bound cannot be met is discarded, and boxes whose lower bound is not below the
best exactly-checked design minus the tolerance are pruned.  What remains when the queue empties
(or the budget ends) gives a proven lower bound on the global optimum; the gap to the design's
exact objective is the certificate.  The chain law here is a vectorised closed form written
independently of the NLP's expressions (and tested against :class:`dma_opt.model.Chain`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dma_opt.design.optimize import (
    Architecture,
    Design,
    DesignResult,
    _l_req,
    draw_samples,
    evaluate_exact,
)
from dma_opt.design.spec import DesignSpec


@dataclass(frozen=True)
class Certificate:
    """The outcome of :func:`certify`.

    Attributes
    ----------
    kind : str
        ``"global"`` (lower bound within the tolerance of the design's objective), ``"gap"``
        (a proven lower bound, but not within the tolerance when the budget ended) or
        ``"not_applicable"`` (the problem lies outside what the method covers; ``reason`` says why).
    method : str
        How the bound was proved.
    lower_bound : float
        Proven lower bound on the global optimum over the architecture's box.
    upper_bound : float
        Best exactly-checked objective (the design's, or a better point found by the search).
    gap : float
        ``upper_bound - lower_bound``.
    boxes : int
        Boxes processed.
    time_s : float
        Wall time.
    reason : str
        Why the certificate is not applicable or not tight.
    better_design : ndarray or None
        A point found by the search that beats the design (should not happen; reported if it does).
    """

    kind: str
    method: str
    lower_bound: float
    upper_bound: float
    gap: float
    boxes: int
    time_s: float
    reason: str = ""
    better_design: np.ndarray | None = None


def scale_invariant(spec: DesignSpec) -> bool:
    """True when the objective depends on stiffness ratios only and every constraint survives a
    common shrinking of the stiffnesses (critical-length targets only; pull-out, blocked-force
    maximum and rest-length constraints only).

    Parameters
    ----------
    spec : DesignSpec
        The problem.
    """
    return (not spec.curves and spec.constraints.blocked_force_min is None)


def applicable(spec: DesignSpec) -> str:
    """Empty string if :func:`certify` covers the spec, else the reason it does not.

    Parameters
    ----------
    spec : DesignSpec
        The problem.
    """
    if spec.envelopes():
        return ("a level envelope is certified by convexity in the shared stiffness "
                "(dma_opt.design.shared), not by this branch and bound")
    if spec.stiffness not in ("shared", "per_unit"):
        return "per-lobe stiffness is not monotone in the lobe shares (pull-out)"
    if spec.rest_active_bounds is not None or spec.stroke_bounds is not None:
        return "free rest lengths or strokes are not covered by the monotone bounds"
    if any(cv.quantity == "stiffness" for cv in spec.curves):
        return ("the stiffness at a length is not monotone in a unit's stiffness (a stiffer unit "
                "can return from Class III to Class II, which is more compliant); with one shared "
                "stiffness and fixed rest lengths the exact method of dma_opt.design.shared "
                "certifies it instead")
    if len(spec.n_units) * len(spec.n_chains) * len(spec.n_motor_units) > 1:
        return ""  # each architecture is certified separately by the caller
    return ""


# --- vectorised closed-form chain law over a batch of stiffness matrices -------------------
class _Law:
    """Chain law for a batch of lobe-stiffness matrices ``k`` (B, P, N), fixed rest lengths.

    Row ``b`` holds ``k[b, i, j] = scale[b, i] * eps[samp[b], i, j]``: a scale per unit (the
    design variables) times the lobe multipliers of one of ``S`` samples.  Only the per-sample
    prefix sums ``sum_{j < m} eps_ij`` and prefix maxima over the lobes are tabulated (once per
    sample), so a pattern's sums over a batch are one gather and one product of (B, P) arrays.
    Built from lobe stiffnesses ``k`` directly, every row is its own sample with scale 1.
    """

    def __init__(self, k: np.ndarray | None, la: np.ndarray, t: np.ndarray, fh: float, *,
                 scale: np.ndarray | None = None, samp: np.ndarray | None = None,
                 tables: tuple[np.ndarray, np.ndarray] | None = None,
                 static: dict | None = None) -> None:
        self.la, self.t, self.fh = la, t, fh
        self.lo = la + t
        if k is not None:
            B, P, _ = k.shape
            scale, samp, tables = np.ones((B, P)), np.arange(B), _eps_tables(k)
        self.scale, self.samp, self.tables = scale, samp, tables
        self.N = tables[0].shape[2] - 1
        self.n_rows = scale.shape[0]
        self._kt = scale * tables[0][:, :, self.N][samp]
        self._sums: dict = {}
        self._parts: dict = {}
        self._static = static if static is not None else {}

    def subset(self, rows: np.ndarray) -> _Law:
        """The law of the batch rows ``rows`` only."""
        return _Law(None, self.la, self.t, self.fh, scale=self.scale[rows], samp=self.samp[rows],
                    tables=self.tables, static=self._static)

    def _pattern(self, key: tuple[int, ...]):
        """What a pattern fixes whatever the stiffness (shared by the laws of one search):
        counts, the partially active units, the constant ``sum a_i`` of the other units and the
        partial units' rest lengths and strokes."""
        got = self._static.get(key)
        if got is None:
            M = np.asarray(key)
            part = (M > 0) & (M < self.N)
            const = float(np.where(M == 0, self.lo, self.la)[~part].sum())
            got = self._static[key] = (M, part, np.flatnonzero(part), np.flatnonzero(~part), const,
                                       self.la[part], self.lo[part], self.t[part])
        return got

    def sums(self, pattern):
        """``(M, ka, kt)``: counts, active and total stiffness per row and unit (B, P)."""
        key = tuple(int(m) for m in pattern)
        got = self._sums.get(key)
        if got is None:
            M = self._pattern(key)[0]
            ka = self.scale * self.tables[0][:, np.arange(len(key)), M][self.samp]  # (B, P)
            got = self._sums[key] = (M, ka, self._kt)
        return got

    def _partial(self, key: tuple[int, ...], swap: bool):
        """``(1 / K summed over the other units (B,), K^a and K of the partial units (B, n))``,
        with the stacked halves exchanged when ``swap``."""
        got = self._parts.get((key, swap))
        if got is None:
            _, ka, kt = self.sums(key)
            _, _, ip, inp, _, _, _, _ = self._pattern(key)
            inv = (1.0 / kt[:, inp]).sum(axis=1)
            ka_p, kt_p = ka[:, ip], kt[:, ip]
            if swap:
                h = ka.shape[0] // 2
                inv = np.concatenate([inv[h:], inv[:h]])
                ka_p = np.concatenate([ka_p[h:], ka_p[:h]])
                kt_p = np.concatenate([kt_p[h:], kt_p[:h]])
            got = self._parts[(key, swap)] = (inv, ka_p, kt_p, _lo_shift(ka_p, kt_p, self._pattern(key)))
        return got

    def length_at_force(self, pattern, F: np.ndarray, k_other: _Law | None = None,
                        swap: bool = False, own_stop: bool = False) -> np.ndarray:
        """``L(F; k)`` for forces ``F`` of shape (B, J); ``k_other`` supplies the stiffness.

        With ``swap`` (a batch of two stacked halves, see :class:`_Pair`) row ``b`` of ``F`` is
        evaluated with the stiffness of the other half's row ``b``.  With ``own_stop`` column
        ``a`` of ``F`` is the critical force of the ``a``-th partially active unit (as
        :meth:`critical` returns them), and that unit's own length is its stop ``l^o``: at its
        own critical force a unit is exactly at its stop whatever its stiffness (both of its lines
        give ``l^a + t``), so its stiffness leaves this term and the bound on a box stays exact.
        """
        law = self if k_other is None else k_other
        key = tuple(int(m) for m in pattern)
        # units off the critical lines contribute a_i + F / K_i (a_i = l^o_i inactive, l^a_i
        # fully active); a partially active unit the lower of its Class II and III lines
        _, _, ip, _, const, la, lo, _ = law._pattern(key)
        inv, ka_p, kt_p, a3 = law._partial(key, swap)
        out = const + F * inv[:, None]
        if ip.size:
            F3 = F[:, :, None]
            line2 = la + F3 / ka_p[:, None, :]
            line3 = a3[:, None, :] + F3 / kt_p[:, None, :]
            g = np.minimum(line2, line3)
            if own_stop:
                d = np.arange(g.shape[2])
                g[:, d, d] = lo
            out = out + g.sum(axis=2)
        return out

    def critical(self, pattern) -> tuple[np.ndarray, np.ndarray]:
        """Critical forces of the partially active units (B, n) and their unit indices."""
        key = tuple(int(m) for m in pattern)
        _, ka, _ = self.sums(key)
        pat = self._pattern(key)
        return ka[:, pat[2]] * pat[7][None, :], pat[2]

    def force_at_length(self, pattern, L: np.ndarray) -> np.ndarray:
        """``F(L)`` for lengths ``L`` (J,): the max of the segment lines (convex), >= 0."""
        fc, _ = self.critical(pattern)
        B = self.n_rows
        fb = np.concatenate([np.zeros((B, 1)), np.sort(fc, axis=1)], axis=1)  # (B, Q)
        lb = self.length_at_force(pattern, fb)
        # slope right of each breakpoint: 1 / sum_i b_i with unit i on its Class III line once
        # the breakpoint force reaches its critical force
        M, ka, kt = self.sums(pattern)
        N = self.N
        partial = (M > 0) & (M < N)
        fcu = np.where(partial[None], ka * self.t[None], np.inf)  # (B, P)
        with np.errstate(divide="ignore"):
            b = np.where(partial[None, None] & (fb[:, :, None] < fcu[:, None, :]),
                         1.0 / ka[:, None, :], 1.0 / kt[:, None, :])
        slope = 1.0 / b.sum(axis=2)
        lines = fb[:, :, None] + slope[:, :, None] * (L[None, None, :] - lb[:, :, None])
        return np.maximum(0.0, lines.max(axis=1))

    def ultimate_force(self, pattern) -> np.ndarray:
        """Chain force at which the first active lobe reaches the holding force (B,)."""
        M, ka, kt = self.sums(pattern)
        N = self.N
        # the largest active lobe stiffness per unit (0 where none is active)
        kmax = self.scale * self.tables[1][:, np.arange(len(M)), M][self.samp]  # (B, P)
        out = np.full(self.n_rows, np.inf)
        for i in range(len(M)):
            if M[i] == 0:
                continue
            km = kmax[:, i]
            if M[i] >= N:
                fu = self.fh * kt[:, i] / km
            else:
                t = self.t[i]
                fu = np.where(self.fh <= km * t, self.fh * ka[:, i] / km,
                              ka[:, i] * t + kt[:, i] * (self.fh / km - t))
            out = np.minimum(out, fu)
        return out

    def ultimate_length(self, pattern) -> np.ndarray:
        fu = self.ultimate_force(pattern)
        fin = np.isfinite(fu)
        lu = self.length_at_force(pattern, np.where(fin, fu, 0.0)[:, None])[:, 0]
        return np.where(fin, lu, np.inf)

    def blocked_force(self) -> np.ndarray:
        return self.t.sum() / (1.0 / self._kt).sum(axis=1)


def _lo_shift(ka_p: np.ndarray, kt_p: np.ndarray, pat) -> np.ndarray:
    """Intercepts ``l^o - t K^a / K`` of the partial units' Class III lines (B, n)."""
    return pat[6] - pat[7] * ka_p / kt_p


def _eps_tables(eps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prefix sums and prefix maxima over the lobes of multipliers ``eps`` (S, P, N): entry
    ``[s, i, m]`` is ``sum_{j < m} eps[s, i, j]`` resp. ``max_{j < m} eps[s, i, j]`` (0 for m = 0)."""
    z = np.zeros(eps.shape[:2] + (1,))
    return (np.concatenate([z, np.cumsum(eps, axis=2)], axis=2),
            np.concatenate([z, np.maximum.accumulate(eps, axis=2)], axis=2))


class _Pair:
    """The two extreme corners of a batch of boxes as one stacked law: rows ``[0, n)`` hold the
    lower corners, rows ``[n, 2 n)`` the upper ones (one vectorised evaluation for both).

    ``s_lo``, ``s_hi`` are the unit scales (n, P) of the corners, ``samp`` (n,) the sample of each
    row and ``tables`` the samples' lobe tables (:func:`_eps_tables`).
    """

    def __init__(self, s_lo: np.ndarray, s_hi: np.ndarray, samp: np.ndarray,
                 tables: tuple[np.ndarray, np.ndarray], la: np.ndarray, t: np.ndarray,
                 fh: float, static: dict | None = None) -> None:
        self.n = s_lo.shape[0]
        self.law = _Law(None, la, t, fh, scale=np.concatenate([s_lo, s_hi]),
                        samp=np.concatenate([samp, samp]), tables=tables, static=static)

    def split(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(lower-corner rows, upper-corner rows)`` of a stacked result."""
        return a[: self.n], a[self.n:]

    def subset(self, rows: np.ndarray) -> _Pair:
        """The pair of the batch rows ``rows`` only."""
        out = object.__new__(_Pair)
        out.n = rows.size
        out.law = self.law.subset(np.concatenate([rows, rows + self.n]))
        return out


class _Bounder:
    """Lower bound of the objective and feasibility status on a batch of boxes."""

    def __init__(self, spec: DesignSpec, arch: Architecture) -> None:
        self.spec, self.arch = spec, arch
        self.eps, self.shift = draw_samples(spec, arch)
        if np.any(self.shift != 0):
            raise ValueError("rest-length variation is not covered by the monotone bounds")
        self.la = np.full(arch.n_units, spec.rest_active)
        self.t = np.full(arch.n_units, spec.stroke)
        self.lreq = _l_req(spec)
        self.tables = _eps_tables(self.eps)
        self._static: dict = {}  # per pattern, what does not depend on the stiffness

    def rows(self, z: np.ndarray, group: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Unit scales (S B, P) and sample index (S B,) of every sample (``group``, default all)
        for design variables z (B, n) in N/m: lobe ``j`` of unit ``i`` in row ``s B + b`` is
        ``z[b, i] * eps[group[s], i, j]``.

        The samples are stacked along the batch axis (sample-major) so that one vectorised
        evaluation of the chain law covers every box and every sample.
        """
        P = self.arch.n_units
        group = np.arange(self.eps.shape[0]) if group is None else group
        per_unit = np.repeat(z, P, axis=1) if z.shape[1] == 1 else z  # (B, P)
        S, B = group.size, z.shape[0]
        scale = np.broadcast_to(per_unit[None], (S, B, P)).reshape(S * B, P)
        return scale, np.repeat(group, B)

    def pair(self, zlo: np.ndarray, zhi: np.ndarray, group: np.ndarray | None = None) -> _Pair:
        """The stacked corner law of boxes ``[zlo, zhi]`` for the samples ``group`` (default all)."""
        s_lo, samp = self.rows(zlo, group)
        s_hi, _ = self.rows(zhi, group)
        return _Pair(s_lo, s_hi, samp, self.tables, self.la, self.t, self.spec.holding_force,
                     self._static)

    def objective_bounds(self, zlo: np.ndarray, zhi: np.ndarray, prune_at: float,
                         first: np.ndarray) -> np.ndarray:
        """Worst-case lower bounds of boxes, sample by sample with the ``first`` samples first.

        The worst case over samples is at least the bound of any one sample, so a box whose bound
        over the first samples already reaches ``prune_at`` is not bounded over the others (its
        returned value is that partial, still valid, lower bound).
        """
        B = zlo.shape[0]
        lb = np.zeros(B)
        alive = np.arange(B)
        rest = np.setdiff1d(np.arange(self.eps.shape[0]), first)
        for group in (first, rest):
            if not group.size or not alive.size:
                continue
            pair = self.pair(zlo[alive], zhi[alive], group)
            part = self._objective(pair, alive.size, group.size).max(axis=0)
            lb[alive] = np.maximum(lb[alive], part)
            alive = alive[lb[alive] < prune_at]
        return lb

    def bounds(self, zlo: np.ndarray, zhi: np.ndarray, known_feasible: np.ndarray | None = None):
        """(objective lower bound, certainly infeasible, certainly feasible) per box.

        ``known_feasible`` marks boxes inside a box already proven feasible (every constraint is
        monotone, so they are too): their constraint bounds are not recomputed.
        """
        B = zlo.shape[0]
        S = self.eps.shape[0]
        pair = self.pair(zlo, zhi)
        check = None if known_feasible is None else ~known_feasible
        return self._bounds(pair, B, S, check)

    def objective_lb(self, z: np.ndarray) -> np.ndarray:
        """The objective's lower bound on degenerate boxes ``[z, z]``: its value at the points."""
        pair = self.pair(z, z)
        lbs = self._objective(pair, z.shape[0], self.eps.shape[0])
        r = self.spec.robust
        return lbs.max(axis=0) if (r is None or r.mode == "worst") else lbs.mean(axis=0)

    def _bounds(self, pair: _Pair, B: int, S: int, check: np.ndarray | None):
        lbs = self._objective(pair, B, S)
        r = self.spec.robust
        lb = lbs.max(axis=0) if (r is None or r.mode == "worst") else lbs.mean(axis=0)
        infeasible = np.zeros(B, dtype=bool)
        feasible = np.ones(B, dtype=bool)
        cols = np.arange(B) if check is None else np.flatnonzero(check)
        if cols.size:
            rows = (np.arange(S)[:, None] * B + cols[None, :]).ravel()  # sample-major rows
            sub = pair if cols.size == B else pair.subset(rows)
            inf_c, feas_c = self._constraints(sub, S, cols.size)
            infeasible[cols] = inf_c
            feasible[cols] = feas_c
        return lb, infeasible, feasible

    def _objective(self, pair: _Pair, B: int, S: int) -> np.ndarray:
        """Lower bound of each sample's error norm on each box, shape (S, B)."""
        spec, C = self.spec, self.arch.n_chains
        law = pair.law
        dists = []
        for tg in spec.critical:
            # L(F^c(k_lo); k_hi) and L(F^c(k_hi); k_lo): the critical forces of one corner with
            # the compliances of the other (the swap of the stacked halves)
            fc, _ = law.critical(tg.pattern)
            l_lo, l_hi = pair.split(np.sort(law.length_at_force(tg.pattern, fc, swap=True, own_stop=True), axis=1))
            T = np.asarray(tg.targets)[None]
            e_lo, e_hi = tg.weight * (l_lo - T) / 1e-3, tg.weight * (l_hi - T) / 1e-3
            dists.append(np.maximum(0.0, np.maximum(e_lo, -e_hi)))
        for cv in spec.curves:
            L = np.asarray(cv.lengths)
            f_lo, f_hi = pair.split(C * law.force_at_length(cv.pattern, L))
            T = np.asarray(cv.forces)[None]
            e_lo, e_hi = cv.weight * (f_lo - T), cv.weight * (f_hi - T)
            dists.append(np.maximum(0.0, np.maximum(e_lo, -e_hi)))
        if dists:
            d = np.concatenate(dists, axis=1)
            per = d.max(axis=1) if spec.norm == "max" else (d * d).sum(axis=1)
        else:
            per = np.zeros(S * B)
        return per.reshape(S, B)

    def _constraints(self, pair: _Pair, S: int, B: int) -> tuple[np.ndarray, np.ndarray]:
        """(certainly infeasible, certainly feasible) per box from the monotone constraint bounds."""
        spec, C = self.spec, self.arch.n_chains
        infeasible = np.zeros((S, B), dtype=bool)
        feasible = np.ones((S, B), dtype=bool)
        if self.lreq is not None:
            for p in spec.pullout_patterns():
                lu_best, lu_worst = pair.split(pair.law.ultimate_length(p))
                lu_best = lu_best.reshape(S, B)  # non-increasing in k: largest at k_lo
                lu_worst = lu_worst.reshape(S, B)
                infeasible |= lu_best < self.lreq - 1e-12
                feasible &= lu_worst >= self.lreq
        c = spec.constraints
        if c.blocked_force_min is not None or c.blocked_force_max is not None:
            bf_lo, bf_hi = pair.split(C * pair.law.blocked_force())
            bf_lo, bf_hi = bf_lo.reshape(S, B), bf_hi.reshape(S, B)
            if c.blocked_force_min is not None:
                infeasible |= bf_hi < c.blocked_force_min
                feasible &= bf_lo >= c.blocked_force_min
            if c.blocked_force_max is not None:
                infeasible |= bf_lo > c.blocked_force_max
                feasible &= bf_hi <= c.blocked_force_max
        return infeasible.any(axis=0), feasible.all(axis=0)


def certify(result: DesignResult, tol: float = 1e-6, max_boxes: int = 200_000,
            time_limit: float = 120.0, batch: int = 4096) -> Certificate:
    """Prove (or bound) the global optimality of a design by interval branch and bound.

    Parameters
    ----------
    result : DesignResult
        The design to certify (its architecture's box is searched).
    tol : float
        Accepted gap, relative to ``max(1, |objective|)``... absolute for objectives below 1.
    max_boxes : int
        Budget of boxes.
    time_limit : float
        Budget of wall time in s.
    batch : int
        Boxes bounded at once (vectorised).

    Returns
    -------
    Certificate
        ``kind == "global"`` when the proven lower bound is within ``tol`` of the design.
    """
    spec = result.spec
    t0 = time.perf_counter()
    why = applicable(spec)
    if why:
        return Certificate("not_applicable", "none", -np.inf, result.evaluation.objective, np.inf,
                           0, 0.0, why)
    arch = result.design.arch
    try:
        bd = _Bounder(spec, arch)
    except ValueError as exc:
        return Certificate("not_applicable", "none", -np.inf, result.evaluation.objective, np.inf,
                           0, 0.0, str(exc))
    n = 1 if spec.stiffness == "shared" else arch.n_units
    lo0 = np.full(n, spec.stiffness_bounds[0])
    hi0 = np.full(n, spec.stiffness_bounds[1])
    ub = result.evaluation.objective
    better = None
    thr = tol * max(1.0, abs(ub))
    if scale_invariant(spec):
        # the objective depends on stiffness ratios only and every constraint holds again when all
        # stiffnesses shrink together: some optimum has a stiffness at its lower bound, so the
        # faces {k_i = k_lo} hold the optimum (one dimension fewer, and no valley of equal designs)
        starts = []
        for i in range(n):
            hi_f = hi0.copy()
            hi_f[i] = lo0[i]
            starts.append((lo0.copy(), hi_f))
    else:
        starts = [(lo0, hi0)]
    L0 = np.array([a for a, _ in starts])
    H0 = np.array([b for _, b in starts])
    lb0, inf0, feas0 = bd.bounds(L0, H0)
    first = None
    r = spec.robust
    if r is not None and r.mode == "worst" and bd.eps.shape[0] > 2:
        e = np.abs(result.evaluation.errors)
        per = e.max(axis=1) if spec.norm == "max" else (e * e).sum(axis=1)
        first = np.argsort(-per)[:2]
    keep = ~inf0
    # the open boxes as arrays (best first by taking the smallest lower bounds each round)
    open_lb, open_lo, open_hi = lb0[keep], L0[keep], H0[keep]
    open_feas = feas0[keep]
    if open_lb.size == 0:
        return Certificate("global", "interval branch and bound (monotone bounds)", np.inf, ub,
                           -np.inf, len(starts), time.perf_counter() - t0, "the whole box is infeasible")
    boxes = len(starts)
    pruned_lb = np.inf  # smallest lower bound of a box discarded for its bound
    while open_lb.size:
        dead = open_lb >= ub - thr
        if dead.any():
            pruned_lb = min(pruned_lb, float(open_lb[dead].min()))
            open_lb, open_lo, open_hi = open_lb[~dead], open_lo[~dead], open_hi[~dead]
            open_feas = open_feas[~dead]
            if not open_lb.size:
                break
        if boxes >= max_boxes or time.perf_counter() - t0 > time_limit:
            break
        if open_lb.size > batch:
            idx = np.argpartition(open_lb, batch)[:batch]
            rest = np.ones(open_lb.size, dtype=bool)
            rest[idx] = False
        else:
            idx = np.arange(open_lb.size)
            rest = np.zeros(open_lb.size, dtype=bool)
        lo, hi, pfeas = open_lo[idx], open_hi[idx], open_feas[idx]
        open_lb, open_lo, open_hi = open_lb[rest], open_lo[rest], open_hi[rest]
        open_feas = open_feas[rest]
        # split each box in half along its q widest (log) dimensions: 2^q children.  q = 1 while
        # the open set is large; when few boxes are open (the search has narrowed to the optimum)
        # q grows so that one round of vectorised bounds goes several levels deeper
        q = max(1, int(np.log2(max(1, batch // max(1, lo.shape[0])))))
        L, H, parent = _split(lo, hi, q)
        boxes += len(L)
        if first is not None:
            # worst case over samples: the samples worst at the design bound most boxes out
            part = bd.objective_bounds(L, H, ub - thr, first)
            out = part >= ub - thr
            if out.any():
                pruned_lb = min(pruned_lb, float(part[out].min()))
                L, H, parent = L[~out], H[~out], parent[~out]
                if not L.shape[0]:
                    continue
        nb = L.shape[0]
        if nb * bd.eps.shape[0] <= 512:
            # few boxes: their centres (degenerate boxes, where the bound is the value) are
            # bounded in the same batch, known feasible so no constraint is evaluated for them
            C0 = np.sqrt(L * H)
            lb2, infeas, feas = bd.bounds(np.concatenate([L, C0]), np.concatenate([H, C0]),
                                          known_feasible=np.concatenate([pfeas[parent],
                                                                         np.ones(nb, dtype=bool)]))
            lb, infeas, feas, c_all = lb2[:nb], infeas[:nb], feas[:nb], lb2[nb:]
        else:
            lb, infeas, feas = bd.bounds(L, H, known_feasible=pfeas[parent])
            c_all = None
        # upper bounds: exact check of the centres of boxes that are certainly feasible
        cand = np.flatnonzero(feas & ~infeas & (lb < ub - thr))
        if c_all is None and cand.size > 8:  # the most promising ones (smallest lower bounds)
            cand = cand[np.argpartition(lb[cand], 8)[:8]]
        if cand.size:
            centres = np.sqrt(L[cand] * H[cand])
            clb = bd.objective_lb(centres) if c_all is None else c_all[cand]
            j = int(np.argmin(clb))
            if clb[j] < ub - thr:
                dsn = _design_at(result.design, centres[j], spec)
                ev = evaluate_exact(spec, dsn)
                if ev.feasible and ev.objective < ub:
                    ub, better = ev.objective, centres[j]
                    thr = tol * max(1.0, abs(ub))
        alive = ~infeas
        bounded = alive & (lb >= ub - thr)
        if bounded.any():
            pruned_lb = min(pruned_lb, float(lb[bounded].min()))
        push = alive & ~bounded
        open_lb = np.concatenate([open_lb, lb[push]])
        open_lo = np.concatenate([open_lo, L[push]])
        open_hi = np.concatenate([open_hi, H[push]])
        open_feas = np.concatenate([open_feas, feas[push]])
    n_open = int(open_lb.size)
    global_lb = min(pruned_lb, float(open_lb.min()) if n_open else np.inf, ub)
    if n_open:
        kind = "gap"
        reason = f"budget ended ({boxes} boxes, {time.perf_counter() - t0:.1f} s) with {n_open} open boxes"
    else:
        kind = "global"
        reason = ""
    gap = ub - global_lb
    if better is not None:
        reason += (" the search found a better point than the NLP design: the NLP result is "
                   "not the global optimum")
    return Certificate(kind, "interval branch and bound on monotone bounds (exact corner "
                       "evaluations of the chain law)", global_lb, ub, gap, boxes,
                       time.perf_counter() - t0, reason.strip(), better)


def _split(lo: np.ndarray, hi: np.ndarray, q: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Children of boxes ``[lo, hi]`` (B, n) halved (geometric midpoint) along their ``q`` widest
    dimensions of non-zero width (at least one; fewer when a box has fewer such dimensions).

    Parameters
    ----------
    lo, hi : ndarray, shape (B, n)
        Box corners (positive).
    q : int
        Dimensions to halve per box.

    Returns
    -------
    tuple of ndarray
        Lower and upper corners of the children and the index of each child's parent box.
    """
    w = np.log(hi / lo)
    q = int(max(1, min(q, int((w > 0).sum(axis=1).max()), 6)))
    dims = np.argsort(-w, axis=1)[:, :q]  # (B, q)
    rows = np.arange(lo.shape[0])[:, None]
    wide = w[rows, dims] > 0  # (B, q): halving a dimension of zero width would only duplicate
    wide[:, 0] = True
    lo_d, hi_d = lo[rows, dims], hi[rows, dims]
    mid = np.sqrt(lo_d * hi_d)  # (B, q)
    # every child at once, code-major (child c of box b takes the upper half of dimension
    # dims[b, j] when bit j of c is set): (2^q, B, n)
    n_codes = 2 ** q
    bits = ((np.arange(n_codes)[:, None] >> np.arange(q)[None, :]) & 1).astype(bool)[:, None, :]
    B, n = lo.shape
    d3 = np.broadcast_to(dims[None], (n_codes, B, q))
    lo_c = np.broadcast_to(lo[None], (n_codes, B, n)).copy()
    hi_c = np.broadcast_to(hi[None], (n_codes, B, n)).copy()
    np.put_along_axis(lo_c, d3, np.where(bits, mid[None], lo_d[None]), axis=2)
    np.put_along_axis(hi_c, d3, np.where(bits, hi_d[None], mid[None]), axis=2)
    keep = ~np.any(bits & ~wide[None], axis=2)  # (2^q, B)
    parent = np.broadcast_to(np.arange(B)[None], (n_codes, B))
    return lo_c[keep], hi_c[keep], parent[keep]


def _design_at(design: Design, z: np.ndarray, spec: DesignSpec) -> Design:
    P, N = design.arch.n_units, design.arch.n_motor_units
    per_unit = np.repeat(z, P) if z.size == 1 else z
    return Design(design.arch, np.repeat(per_unit[:, None], N, axis=1).astype(float),
                  design.rest_active, design.stroke, design.holding_force)


def certify_design(result: DesignResult, time_limit: float = 60.0, rounds: int = 3,
                   tol: float = 1e-6) -> DesignResult:
    """Certify a design; when the search meets a better point, restart the NLP there and repeat.

    Parameters
    ----------
    result : DesignResult
        The multistart's design.
    time_limit : float
        Budget of each certificate run in s.
    rounds : int
        Largest number of certificate-guided restarts.
    tol : float
        Accepted gap (see :func:`certify`).

    Returns
    -------
    DesignResult
        The (possibly improved) design with its certificate attached.
    """
    from dataclasses import replace

    from dma_opt.design.optimize import polish_from

    done = result.certificate
    if isinstance(done, Certificate) and done.kind == "global" and done.better_design is None:
        return result  # certified while the starts ran (optimize_design's certify_time)
    cert = certify(result, tol=tol, time_limit=time_limit)
    for _ in range(rounds):
        if cert.better_design is None:
            break
        improved = polish_from(result, cert.better_design)
        if improved is result:
            break
        result = improved
        cert = certify(result, tol=tol, time_limit=time_limit)
    return replace(result, certificate=cert)
