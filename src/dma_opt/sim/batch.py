r"""Many independent trajectories at once, vectorised over NumPy arrays.

The same exact method as :class:`~dma_opt.sim.plant.Plant` (closed-form pieces, closed-form turning
points, bracketed Newton on the closed form for every breakpoint / slack / pull-out crossing), but
every array operation advances all trajectories together: each iteration moves every unfinished
trajectory to the earliest of its next output sample, its next turning point, or its next
crossing.  Scope: a constant pattern per trajectory (pull-outs still drop motor units), constant
disturbance per trajectory, one load (mass and damping shared).  Output on a uniform grid.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dma_opt.errors import ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load
from dma_opt.sim.plant import _LEN_EPS, _PULL_REL, _as_chains

_EPS = 2.220446049250313e-16


@dataclass(frozen=True, eq=False)
class BatchResult:
    """Trajectories on a common grid.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Output times ``k * sample_dt`` (and ``t_final``), starting at 0.
    x, v : ndarray, shape (B, n)
        Position and velocity.
    n_crossings : ndarray of int, shape (B,)
        Breakpoint, slack and taut crossings (class changes) of each trajectory.
    n_pullouts : ndarray of int, shape (B,)
        Pull-out events.
    final_counts : tuple of ndarray, each (B, P)
        Effective counts at the end, per chain.
    n_iterations : int
        Vectorised iterations used.
    """

    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    n_crossings: np.ndarray
    n_pullouts: np.ndarray
    final_counts: tuple[np.ndarray, ...]
    n_iterations: int


class _Tables:
    """Padded per-trajectory chain tables for one chain."""

    def __init__(self, chain: Chain, masks: np.ndarray) -> None:
        self.chain = chain
        self.Q = chain._k.size + 1
        B = masks.shape[0]
        self.masks = masks.copy()
        self.bl = np.full((B, self.Q), np.inf)
        self.bf = np.zeros((B, self.Q))
        self.S = np.ones((B, self.Q))
        self.ult = np.full(B, np.inf)
        self.set_rows(np.arange(B), masks)

    def set_rows(self, rows: np.ndarray, masks: np.ndarray) -> None:
        tab = self.chain.table(masks)
        q = tab.breaks_length.shape[1]
        self.masks[rows] = masks
        self.bl[rows] = np.inf
        self.bl[rows, :q] = tab.breaks_length
        self.bf[rows] = 0.0
        self.bf[rows, :q] = tab.breaks_force
        self.S[rows] = 1.0
        self.S[rows, :q] = tab.slopes
        self.ult[rows] = tab.ultimate_length()


def _state(t, x0, v0, m, c, K, F0):
    """Closed form of ``m x'' + c x' + K x = F0`` (arrays), as in :class:`kernel.Piece`."""
    pos = K > 0
    Ks = np.where(pos, K, 1.0)
    xe = np.where(pos, F0 / Ks, 0.0)
    y0 = x0 - xe
    sigma = 0.5 * c / m
    w0sq = K / m
    lam = w0sq - sigma * sigma
    b = v0 + sigma * y0
    w = sigma * v0 + w0sq * y0
    wd = np.sqrt(np.maximum(lam, 0.0))
    g = np.sqrt(np.maximum(-lam, 0.0))
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        e = np.exp(-sigma * t)
        ec_u = e * np.cos(wd * t)
        es_u = np.where(wd > 0, e * np.sin(wd * t) / np.where(wd > 0, wd, 1.0), e * t)
        ea = np.exp((g - sigma) * t)
        eb = np.exp(-(g + sigma) * t)
        gs = np.where(g > 0, g, 1.0)
        small = g * t < 1.0  # sinh(gt)/g without cancellation near critical damping
        gt = np.minimum(g * t, 1.0)
        ec_o = np.where(small, e * np.cosh(gt), 0.5 * (ea + eb))
        es_o = np.where(small, e * np.sinh(gt) / gs, 0.5 * (ea - eb) / gs)
        over = lam < 0
        ec = np.where(over, ec_o, ec_u)
        es = np.where(over, es_o, es_u)
        x_osc = xe + y0 * ec + b * es
        v_osc = v0 * ec - w * es
        if c > 0:
            tau = m / c
            vinf = F0 / c
            em1 = -np.expm1(-t / tau)
            x_free = x0 + vinf * t + (v0 - vinf) * tau * em1
            v_free = vinf + (v0 - vinf) * (1.0 - em1)
        else:
            acc = F0 / m
            x_free = x0 + t * (v0 + 0.5 * acc * t)
            v_free = v0 + acc * t
    return np.where(pos, x_osc, x_free), np.where(pos, v_osc, v_free)


def _first_turn(x0, v0, m, c, K, F0):
    """First time t > 0 with zero velocity (inf if none), vectorised."""
    pos = K > 0
    Ks = np.where(pos, K, 1.0)
    y0 = x0 - np.where(pos, F0 / Ks, 0.0)
    sigma = 0.5 * c / m
    w0sq = K / m
    lam = w0sq - sigma * sigma
    w = sigma * v0 + w0sq * y0
    out = np.full(np.shape(x0), np.inf)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        wd = np.sqrt(np.maximum(lam, 0.0))
        under = pos & (lam > 0) & ~((v0 == 0) & (w == 0))
        psi = np.arctan2(w / np.where(wd > 0, wd, 1.0), v0)
        th = np.mod(0.5 * np.pi - psi, np.pi)
        th = np.where(th <= 0, np.where(v0 == 0, np.pi, 0.0), th)
        out = np.where(under, th / np.where(wd > 0, wd, 1.0), out)
        g = np.sqrt(np.maximum(-lam, 0.0))
        r = v0 * g / np.where(w != 0, w, 1.0)
        over = pos & (lam < 0) & (w != 0) & (r > 0) & (r < 1)
        out = np.where(over, np.arctanh(np.clip(r, 0, 1 - 1e-16)) / np.where(g > 0, g, 1.0), out)
        crit = pos & (lam == 0) & (w != 0)
        tc = v0 / np.where(w != 0, w, 1.0)
        out = np.where(crit & (tc > 0), tc, out)
        free = ~pos
        if c > 0:
            vinf = F0 / c
            dv = v0 - vinf
            rr = -vinf / np.where(dv != 0, dv, 1.0)
            ok = free & (dv != 0) & (rr > 0) & (rr < 1)
            out = np.where(ok, -(m / c) * np.log(np.where(ok, rr, 1.0)), out)
        else:
            acc = F0 / m
            tf = -v0 / np.where(acc != 0, acc, 1.0)
            out = np.where(free & (acc != 0) & (tf > 0), tf, out)
    return out


def _crossing(ci, xr, vr, m, cd, K, F0, s, bnd, T, fT):
    """Root of ``s (x(t) - b)`` on ``[0, T]`` (bracketed, x monotone) for rows ``ci``.

    Undamped oscillator rows start from the analytic root of ``xe + R cos(w t - phi) = b``;
    all rows are then polished by Newton steps kept inside the bracket (bisection otherwise)."""
    x0, v0, Kc, F0c, sc, bc = xr[ci], vr[ci], K[ci], F0[ci], s[ci], bnd[ci]
    lo_t = np.zeros(ci.size)
    hi_t = T[ci].copy()
    f_lo = sc * (x0 - bc)
    f_hi = fT[ci]
    den = f_hi - f_lo
    tt = np.where(den != 0, -f_lo / np.where(den != 0, den, 1.0) * hi_t, 0.5 * hi_t)
    if cd == 0.0:
        osc = Kc > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.sqrt(np.where(osc, Kc, 1.0) / m)
            y0 = x0 - np.where(osc, F0c / np.where(osc, Kc, 1.0), 0.0)
            R = np.hypot(y0, v0 / w)
            phi = np.arctan2(-v0 / w, y0)  # y = R cos(w t + phi)
            yb = bc - (x0 - y0)
            ang = np.arccos(np.clip(yb / np.where(R > 0, R, 1.0), -1.0, 1.0))
            # x monotone on the piece: w t + phi reaches +ang (s < 0) or -ang (+2 pi) (s > 0)
            th = np.where(sc < 0, ang - phi, 2 * np.pi - ang - phi)
            th = np.mod(th, 2 * np.pi)
            t_an = th / w
        good = osc & np.isfinite(t_an) & (t_an > 0) & (t_an < hi_t)
        tt = np.where(good, t_an, tt)
    tt = np.where((tt > 0) & (tt < hi_t), tt, 0.5 * hi_t)
    res = hi_t.copy()
    open_ = np.ones(ci.size, dtype=bool)
    for _ in range(100):
        oi = np.flatnonzero(open_)
        if not oi.size:
            break
        xt, vt = _state(tt[oi], x0[oi], v0[oi], m, cd, Kc[oi], F0c[oi])
        f = sc[oi] * (xt - bc[oi])
        lo_t[oi] = np.where(f < 0, tt[oi], lo_t[oi])
        hi_t[oi] = np.where(f >= 0, tt[oi], hi_t[oi])
        sv = sc[oi] * vt
        with np.errstate(divide="ignore", invalid="ignore"):
            tn = np.where(sv > 0, tt[oi] - f / np.where(sv > 0, sv, 1.0), np.nan)
        bad = ~((tn > lo_t[oi]) & (tn < hi_t[oi]))
        tn = np.where(bad, 0.5 * (lo_t[oi] + hi_t[oi]), tn)
        done = (f == 0) | (np.abs(tn - tt[oi]) <= 4 * _EPS * np.maximum(tt[oi], tn)) | (
            hi_t[oi] - lo_t[oi] <= 4 * _EPS * hi_t[oi]
        )
        res[oi] = np.where(f == 0, tt[oi], np.where(done, tn, res[oi]))
        tt[oi] = tn
        open_[oi[done]] = False
    return res


def simulate_batch(
    chains: Chain | Sequence[Chain],
    load: Load,
    patterns: Any,
    x0: np.ndarray | Sequence[float],
    v0: np.ndarray | Sequence[float],
    t_final: float,
    *,
    sample_dt: float = 0.01,
    disturbance: float | np.ndarray = 0.0,
    max_iterations: int = 10_000_000,
) -> BatchResult:
    """Simulate ``B`` independent trajectories with constant patterns, exactly and vectorised.

    Parameters
    ----------
    chains : Chain or (Chain, Chain)
        As in :func:`dma_opt.sim.simulate`.
    load : Load
        Shared by all trajectories (its ``form`` is read).
    patterns : array or tuple of arrays
        Counts (B, P) or (P,) (broadcast), or boolean masks (B, P, N); a tuple of one array per
        chain for a load with several chains.
    x0, v0 : array of shape (B,)
        Initial states.
    t_final : float
        Final time (s).
    sample_dt : float
        Output grid spacing (s).
    disturbance : float or array (B,)
        Constant disturbance force per trajectory (N).

    Returns
    -------
    BatchResult
    """
    ch = _as_chains(chains, load)
    x0 = np.asarray(x0, dtype=float).ravel()
    v0 = np.asarray(v0, dtype=float).ravel()
    B = x0.size
    if v0.shape != x0.shape:
        raise ParameterError(f"v0 must have the shape of x0 ({B},) but has {v0.shape}")
    if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(v0))):
        raise ParameterError("x0 and v0 must be finite (no NaN or inf)")
    if not math.isfinite(t_final) or t_final < 0:
        raise ParameterError(f"t_final must be finite and >= 0 (seconds) but is {t_final!r}")
    if not math.isfinite(sample_dt) or sample_dt <= 0:
        raise ParameterError(f"sample_dt must be > 0 (seconds) but is {sample_dt!r}")
    d = np.broadcast_to(np.asarray(disturbance, dtype=float), (B,)).copy()
    if not np.all(np.isfinite(d)):
        raise ParameterError("disturbance must be finite")
    pats = (patterns,) if len(ch) == 1 and not isinstance(patterns, tuple) else tuple(patterns)
    if len(pats) != len(ch):
        raise ParameterError(f"patterns must give one pattern array per chain ({len(ch)})")
    tabs = []
    for c, (chain, p) in enumerate(zip(ch, pats, strict=True)):
        arr = np.asarray(p)
        masks, batched = chain.active_masks(arr)
        if not batched:
            masks = np.broadcast_to(masks, (B, *masks.shape[1:])).copy()
        if masks.shape[0] != B:
            raise ParameterError(
                f"patterns[{c}] gives {masks.shape[0]} patterns but x0 has {B} trajectories"
            )
        tabs.append(_Tables(chain, masks))
    form = load.form
    ab = list(zip(form.alpha, form.beta, strict=True))
    kr, kr_f0 = form.stiffness, form.spring_offset
    sig = list(form.sigma)
    m, cd = form.mass, form.damping

    n_out = math.floor(t_final / sample_dt + 1e-9) + 1
    t_grid = np.arange(n_out) * sample_dt
    if t_grid[-1] < t_final:
        t_grid = np.append(t_grid, t_final)
    xs = np.full((B, t_grid.size), np.nan)
    vs = np.full((B, t_grid.size), np.nan)
    xs[:, 0], vs[:, 0] = x0, v0
    t = np.zeros(B)
    x, v = x0.copy(), v0.copy()
    k_next = np.ones(B, dtype=np.int64)
    n_cross = np.zeros(B, dtype=np.int64)
    n_pull = np.zeros(B, dtype=np.int64)

    def pullout(rows: np.ndarray) -> np.ndarray:
        """Drop active lobes at their holding force on these rows; True where any dropped."""
        hit = np.zeros(rows.size, dtype=bool)
        for c, tb in enumerate(tabs):
            a, b = ab[c]
            L = a + b * x[rows]
            cand = L >= tb.ult[rows] - _LEN_EPS
            for ii in np.flatnonzero(cand):
                r = rows[ii]
                mask = tb.masks[r].copy()
                changed = False
                while mask.any():
                    lf = tb.chain.table(mask).lobe_forces(max(float(L[ii]), 0.0))[0]
                    ratio = np.where(mask, lf / tb.chain._fh, 0.0)
                    rmax = float(ratio.max())
                    if rmax < 1.0 - _PULL_REL:
                        break
                    mask &= ~(ratio >= rmax * (1.0 - _PULL_REL))
                    changed = True
                if changed:
                    tb.set_rows(np.array([r]), mask[None])
                    hit[ii] = True
        return hit

    def segment(rows: np.ndarray, xr: np.ndarray, s: np.ndarray):
        K = np.full(rows.size, kr)
        F0 = kr_f0 + d[rows]
        lo = np.full(rows.size, -np.inf)
        hi = np.full(rows.size, np.inf)
        hi_pull = np.zeros(rows.size, dtype=bool)
        lo_pull = np.zeros(rows.size, dtype=bool)
        for c, tb in enumerate(tabs):
            a, b = ab[c]
            L = a + b * xr
            sL = s * b
            bl = tb.bl[rows]
            q_up = (bl <= (L + _LEN_EPS)[:, None]).sum(axis=1) - 1
            q_dn = (bl < (L - _LEN_EPS)[:, None]).sum(axis=1) - 1
            q = np.where(sL >= 0, q_up, q_dn)
            qc = np.maximum(q, 0)
            idx = np.arange(rows.size)
            S = np.where(q >= 0, tb.S[rows][idx, qc], 0.0)
            blq = tb.bl[rows][idx, qc]
            bfq = tb.bf[rows][idx, qc]
            K = K - sig[c] * S * b
            F0 = F0 + np.where(q >= 0, sig[c] * (bfq + S * (a - blq)), 0.0)
            Llo = np.where(q >= 0, blq, -np.inf)
            qn = np.minimum(q + 1, tb.Q - 1)
            Lhi = np.where(q + 1 < tb.Q, tb.bl[rows][idx, qn], np.inf)
            ult = tb.ult[rows]
            is_pull = ult <= Lhi + _LEN_EPS
            Lhi = np.minimum(Lhi, ult)
            if b > 0:
                xlo, xhi, plo, phi = Llo - a, Lhi - a, np.zeros_like(is_pull), is_pull
            else:
                xlo, xhi, plo, phi = a - Lhi, a - Llo, is_pull, np.zeros_like(is_pull)
            lo_pull = np.where(xlo > lo + _LEN_EPS, plo, lo_pull | (plo & (xlo >= lo - _LEN_EPS)))
            hi_pull = np.where(xhi < hi - _LEN_EPS, phi, hi_pull | (phi & (xhi <= hi + _LEN_EPS)))
            lo = np.maximum(lo, xlo)
            hi = np.minimum(hi, xhi)
        return K, F0, lo, hi, lo_pull, hi_pull

    # initial pull-out
    all_rows = np.arange(B)
    n_pull += pullout(all_rows)
    active = np.flatnonzero(t < t_final)
    it = 0
    while active.size:
        it += 1
        if it > max_iterations:
            raise ParameterError(f"more than max_iterations = {max_iterations} iterations")
        r = active
        xr, vr, tr = x[r], v[r], t[r]
        # direction: sign of v, else (at a turning point or at rest) of the acceleration
        s = np.sign(vr)
        zero = np.flatnonzero(s == 0)
        if zero.size:
            K1, F01, *_ = segment(r[zero], xr[zero], np.ones(zero.size))
            s[zero] = np.sign(F01 - K1 * xr[zero])
        K, F0, lo, hi, lo_pull, hi_pull = segment(r, xr, np.where(s == 0, 1.0, s))
        h = t_final - tr
        tz = _first_turn(xr, vr, m, cd, K, F0)
        T = np.where(s == 0, h, np.minimum(h, tz))
        bnd = np.where(s > 0, hi, lo)
        pull_here = np.where(s > 0, hi_pull, lo_pull)
        xT, _ = _state(T, xr, vr, m, cd, K, F0)
        fT = s * (xT - bnd)
        cross = (s != 0) & np.isfinite(bnd) & (fT >= 0)
        # --- rows that cross: bracketed Newton on the closed form
        tau = T.copy()
        ci = np.flatnonzero(cross)
        if ci.size:
            tau[ci] = _crossing(ci, xr, vr, m, cd, K, F0, s, bnd, T, fT)
        xn, vn = _state(tau, xr, vr, m, cd, K, F0)
        xn = np.where(cross, bnd, xn)
        turning = ~cross & (T == tz) & (T < h)
        vn = np.where(turning, 0.0, vn)
        tn_ = np.where((cross & (tau < h)) | turning, tr + tau, t_final)
        # --- output samples on the grid inside (t_old, t_new]: evaluate the same piece
        k_end = np.searchsorted(t_grid, tn_, side="right")
        kn = k_next[r]
        cnt = np.maximum(k_end - kn, 0)
        tot = int(cnt.sum())
        if tot:
            grp = np.repeat(np.arange(r.size), cnt)
            offs = np.arange(tot) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            ks = kn[grp] + offs
            xs_, vs_ = _state(t_grid[ks] - tr[grp], xr[grp], vr[grp], m, cd, K[grp], F0[grp])
            xs[r[grp], ks] = xs_
            vs[r[grp], ks] = vs_
            k_next[r] = np.maximum(kn, k_end)
        x[r], v[r], t[r] = xn, vn, tn_
        # exact values at grid points that coincide with the new state
        at = (k_end > 0) & (t_grid[np.maximum(k_end - 1, 0)] == tn_)
        if at.any():
            xs[r[at], k_end[at] - 1] = xn[at]
            vs[r[at], k_end[at] - 1] = vn[at]
        n_cross[r] += cross & ~pull_here
        pr = r[cross & pull_here]
        if pr.size:
            n_pull[pr] += pullout(pr)
        active = active[t[active] < t_final]
    final = tuple(tb.masks.sum(axis=-1) for tb in tabs)
    return BatchResult(t=t_grid, x=xs, v=vs, n_crossings=n_cross, n_pullouts=n_pull,
                       final_counts=final, n_iterations=it)
