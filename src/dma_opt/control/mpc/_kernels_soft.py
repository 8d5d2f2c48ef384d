r"""Compiled kernels of the soft position window and of the reachability bound (numba).

The soft problem (:mod:`dma_opt.control.mpc.problem`, ``window = "soft"``) orders plans by the
pair ``(V, J)``, window violation first, cost second.  :func:`search_soft` is the depth-first
branch and bound of :func:`dma_opt.control.mpc._kernels.search` with that order; what it needs
beyond the hard search is a lower bound on the violation the remaining steps must still add,
:func:`tail_bounds` (which also bounds the state cost still to come).

Reachability bound
------------------
The dynamics are linear but for the chain forces: with ``u_t = sum_c sigma_c F_c(L_c(x_t))`` the
step is ``z_{t+1} = A z_t + b (s_0 + d + u_t)``, ``z = (x, v)``, ``s_0 = f_0 + k x_r``,

.. math::
    A = \begin{pmatrix} 1 - dt^2 k/m & dt (1 - dt\,c/m) \\ -dt\,k/m & 1 - dt\,c/m \end{pmatrix},
    \qquad b = (dt^2/m,\ dt/m),

so ``x_{j} = x^{free}_{j} + \sum_{i<j} H_{j-1-i} u_i`` with the free response ``x^{free}`` (all
``u = 0``) and the impulse responses ``H_n = (A^n b)_x``.  Every chain force is a nondecreasing
function of the chain length (a convex piecewise-linear table with slopes >= 0), so over a position
interval each chain's force, whatever the pattern, lies between the least force of any pattern at
the shortest length and the largest at the longest, ``F^-_c(L_lo) <= F_c <= F^+_c(L_hi)`` (the
envelopes are tabulated on a length grid and read at the grid point below, resp. above, the
length, which keeps them valid; past the grid's end ``F^+`` grows with the largest slope, below
its start ``F^- = 0``).  Step by step this gives an interval for ``u_i`` from the interval of
``x_i``, and the next position's interval is ``x^{free}_{j} + sum_i [min, max](H_{j-1-i} u_i)``.
Every plan (every pattern sequence; pull-out and the dwell only remove plans) stays in these
intervals, so the distance of each interval from the window, summed over the remaining steps, is
a lower bound on the violation still to come.  A margin of ``1e-10`` m is taken off for
round-off.  The linear part (the return spring, which dominates the coupling) is exact here, only
the force's dependence on the length is bounded by intervals.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

from ._kernels import (
    STATUS_DONE,
    STATUS_NODES,
    STATUS_TIME,
    _cut_bound,
    _poll,
    chain_forces,
    evaluate_sequence,
)

REACH_MARGIN = 1e-11
"""Taken off every reachability bound (m), for round-off (the states' round-off is ~1e-17 m)."""
RESOLUTION = 1e-10
"""Violations closer than this (m) are not told apart when pruning by cost (see
:func:`search_soft`): without it, children that reach exactly the incumbent's state would never be
pruned, since their reachability bound sits ``REACH_MARGIN`` below the violation they tie with."""
WINDOW_TOL = 1e-12  # the same as problem.WINDOW_TOL (the hard window's tolerance)
REACH_STEPS = 12
"""The reachability bound looks at most this many steps ahead (a sum of fewer nonnegative terms
is still a lower bound; its cost grows with the square of the steps)."""
ORDER_WEIGHT = 1e7
"""Children are visited in increasing ``ORDER_WEIGHT * V_bound + J_bound`` (a heuristic only)."""


class KReach(NamedTuple):
    """Force envelopes per chain on a uniform length grid and the linear part of the dynamics
    (see the module docstring)."""

    A: np.ndarray  # (2, 2) the force-free step on (x, v)
    b: np.ndarray  # (2,) its input column (per newton)
    s0: float  # constant force f_0 + k x_r (N)
    H: np.ndarray  # (n,) position impulse responses (A^n b)_x
    Hv: np.ndarray  # (n,) velocity impulse responses (A^n b)_v
    g0: np.ndarray  # (nc,) first grid length
    h: np.ndarray  # (nc,) grid step
    FMIN: np.ndarray  # (nc, G) least force of any pattern at each grid length
    FMAX: np.ndarray  # (nc, G) largest force of any pattern at each grid length
    SMAX: np.ndarray  # (nc,) largest slope of any pattern (beyond the grid)
    enabled: bool


def build_reach(model, patterns, BF, BL, SL, NQ, horizon: int, margin: float = 0.2,
                n: int = 4096) -> KReach:
    """The force envelopes of :class:`KReach` for a model's chains and candidate patterns.

    Parameters
    ----------
    model : PredictionModel
        Chains and load.
    patterns : list of ndarray
        Candidate patterns of each chain.
    BF, BL, SL, NQ : ndarray
        The padded force tables of the search (``search._pad_tables``).
    margin : float
        The grid covers the chain lengths at positions ``x_min - margin .. x_max + margin`` of
        every chain's possible lengths (m), set from the tables' breakpoints.
    n : int
        Grid points per chain.
    """
    nc = len(model.chains)
    fin = np.isfinite(BL)
    enabled = bool(np.all(SL[fin] >= 0.0))  # nondecreasing force laws (tension springs)
    g0 = np.zeros(nc)
    h = np.ones(nc)
    FMIN = np.zeros((nc, n))
    FMAX = np.zeros((nc, n))
    SMAX = np.zeros(nc)
    for c, (ch, p) in enumerate(zip(model.chains, patterns, strict=True)):
        bl = BL[c][np.isfinite(BL[c])]
        lo = max(0.0, float(bl.min()) - margin) if bl.size else 0.0
        hi = (float(bl.max()) if bl.size else 1.0) + margin
        grid = np.linspace(lo, hi, n)
        tab = ch.table(p)
        for i0 in range(0, n, 128):  # in chunks: (patterns x lengths) stays small
            F = tab.force(grid[i0:i0 + 128])  # (B, chunk)
            FMIN[c, i0:i0 + 128] = F.min(axis=0)
            FMAX[c, i0:i0 + 128] = F.max(axis=0)
        g0[c] = lo
        h[c] = grid[1] - grid[0]
        SMAX[c] = float(SL[c][np.isfinite(BL[c])].max()) if bl.size else 0.0
    form = model.form
    m, dt, k, c = float(form.mass), float(model.dt), float(form.stiffness), float(form.damping)
    A = np.array([[1.0 - dt * dt * k / m, dt * (1.0 - dt * c / m)],
                  [-dt * k / m, 1.0 - dt * c / m]])
    b = np.array([dt * dt / m, dt / m])
    H = np.zeros(max(int(horizon), 1))
    Hv = np.zeros(max(int(horizon), 1))
    z = b.copy()
    for i in range(len(H)):
        H[i] = z[0]
        Hv[i] = z[1]
        z = A @ z
    s0 = float(form.force) + k * float(form.rest)
    return KReach(A, b, s0, H, Hv, g0, h, FMIN, FMAX, SMAX, enabled)


@nb.njit(cache=True, inline="always")
def _fmin(reach, c, L):
    g = reach.FMIN.shape[1]
    u = (L - reach.g0[c]) / reach.h[c]
    if u < 0.0:
        return 0.0
    i = int(np.floor(u))
    if i >= g - 1:
        return reach.FMIN[c, g - 1]
    return reach.FMIN[c, i]


@nb.njit(cache=True, inline="always")
def _fmax(reach, c, L):
    g = reach.FMAX.shape[1]
    u = (L - reach.g0[c]) / reach.h[c]
    if u <= 0.0:
        return reach.FMAX[c, 0]
    i = int(np.ceil(u))
    if i >= g - 1:
        top = reach.g0[c] + (g - 1) * reach.h[c]
        return reach.FMAX[c, g - 1] + reach.SMAX[c] * max(L - top, 0.0)
    return reach.FMAX[c, i]


@nb.njit(cache=True, inline="always")
def _dist(lo, hi, r):
    """Distance of ``r`` from the interval ``[lo, hi]``."""
    return max(0.0, max(lo - r, r - hi))


@nb.njit(cache=True)
def tail_bounds(x, v, k, t1, model, reach, cost, dist, ref, ulo, uhi):
    """Lower bounds ``(V, J)`` on the window violation and the state cost of the next ``k`` steps.

    From ``(x, v)`` at step ``t1`` (the next steps are ``t1 + 1 .. t1 + k``, references
    ``ref[t1] .. ref[t1 + k - 1]``): the impulse-response intervals of the module docstring give,
    per step, the distance of the position interval from the window (summed: ``V``) and the
    least state cost over the position and velocity intervals (``q_x dist(r, [x]) + q_v dist(0,
    [v])``, squared terms for the quadratic cost; summed: ``J``).  Both are valid for every
    completion; margins of ``1e-11`` m and ``1e-12 (1 + J)`` are taken off for round-off.
    ``(0, 0)`` when disabled or ``k = 0``.  At most :data:`REACH_STEPS` steps are looked at;
    ``ulo``, ``uhi`` are scratch arrays of that length.
    """
    if k <= 0 or not reach.enabled:
        return 0.0, 0.0
    alpha, beta, signs = model.alpha, model.beta, model.sigma
    nc = alpha.shape[0]
    A, b, H, Hv = reach.A, reach.b, reach.H, reach.Hv
    c0 = reach.s0 + dist
    k = min(k, REACH_STEPS)
    xf = x
    vf = v
    xl = x
    xh = x
    lo_w = cost.xmin - WINDOW_TOL
    hi_w = cost.xmax + WINDOW_TOL
    total = 0.0
    jc = 0.0
    for j in range(k):
        # the chain-force input's interval over the position interval of step j
        lo = 0.0
        hi = 0.0
        for c in range(nc):
            La = alpha[c] + beta[c] * xl
            Lb = alpha[c] + beta[c] * xh
            fa = _fmin(reach, c, max(min(La, Lb), 0.0))
            fb = _fmax(reach, c, max(max(La, Lb), 0.0))
            if signs[c] >= 0.0:
                lo += signs[c] * fa
                hi += signs[c] * fb
            else:
                lo += signs[c] * fb
                hi += signs[c] * fa
        ulo[j] = lo
        uhi[j] = hi
        # the free response one step on, then the inputs' contributions
        xn = A[0, 0] * xf + A[0, 1] * vf + b[0] * c0
        vf = A[1, 0] * xf + A[1, 1] * vf + b[1] * c0
        xf = xn
        xl = xf
        xh = xf
        vl = vf
        vh = vf
        for i in range(j + 1):
            hh = H[j - i]
            p = hh * ulo[i]
            q = hh * uhi[i]
            xl += min(p, q)
            xh += max(p, q)
            hv = Hv[j - i]
            p = hv * ulo[i]
            q = hv * uhi[i]
            vl += min(p, q)
            vh += max(p, q)
        total += max(0.0, max(lo_w - xh, xl - hi_w))
        ex = _dist(xl, xh, ref[t1 + j])
        ev = _dist(vl, vh, 0.0)
        if cost.quad:
            jc += cost.qx * ex * ex + cost.qv * ev * ev
        else:
            jc += cost.qx * ex + cost.qv * ev
    return max(0.0, total - REACH_MARGIN), max(0.0, jc - 1e-12 * (1.0 + jc))


@nb.njit(cache=True)
def evaluate_soft(seq, model, tab, cost, state):
    """Cost ``J``, window violation ``V``, states and hard feasibility of one sequence.

    The same arithmetic as :func:`~._kernels.evaluate_sequence` (which gives ``J`` and the
    states); ``V`` sums ``max(0, (x_min - eps) - x_t, x_t - (x_max + eps))`` over t = 1..T in
    order (:func:`dma_opt.control.mpc.problem.window_violation`).  Returns ``(J, V, states,
    code, step)`` with code 0 when the hard constraints other than the window hold (pull-out,
    dwell, candidate patterns), else 2 (pull-out), 3 (dwell) or 4 (unknown pattern).
    """
    J, states, _, _ = evaluate_sequence(seq, model, tab, cost, state)
    T = seq.shape[0]
    nc = tab.JI.shape[1]
    alpha, beta = model.alpha, model.beta
    lo_w = cost.xmin - WINDOW_TOL
    hi_w = cost.xmax + WINDOW_TOL
    V = 0.0
    for t in range(1, T + 1):
        xt = states[t, 0]
        V += max(0.0, max(lo_w - xt, xt - hi_w))
    pj = state.prev_j
    run = state.held
    for t in range(T):
        j = seq[t]
        if j < 0:
            return np.inf, np.inf, states, 4, t
        if pj >= 0 and j == pj:
            run += 1
        else:
            if cost.min_dwell > 1 and run < cost.min_dwell:
                return J, V, states, 3, t
            run = 1
        if cost.pullout:
            for c in range(nc):
                L0 = alpha[c] + beta[c] * states[t, 0]
                L1 = alpha[c] + beta[c] * states[t + 1, 0]
                if max(L0, L1) > tab.ULT[c, tab.JI[j, c]] + 1e-12:
                    return J, V, states, 2, t
        pj = j
    return J, V, states, 0, -1


@nb.njit(cache=True, inline="always")
def _pruned(w1, h, jA, g1, k, incv, thr):
    """Whether completions of kind (A) and (B) (see :func:`search_soft`) are no better."""
    a_out = h > 0.0 or w1 > incv or (w1 >= incv - RESOLUTION and jA >= thr)
    b_out = (k == 0 or w1 >= incv or w1 + h > incv
             or (w1 + h >= incv - RESOLUTION and g1 >= thr))
    return a_out, b_out


@nb.njit(cache=True, inline="always")
def _pruned_cost(jpr, w1, h, jA, g1, incv, thr):
    """The least cost bound among children pruned by cost at the incumbent's violation."""
    if h == 0.0 and w1 <= incv and jA >= thr:
        return min(jpr, jA)
    if w1 < incv and w1 + h <= incv and g1 >= thr:
        return min(jpr, g1)
    return jpr


@nb.njit(cache=True)
def search_soft(model, tab, cost, state, cuts, limits, reach, inc_v):
    """Depth-first branch and bound of the soft window: minimise ``(V, J)`` lexicographically.

    Arguments as :func:`~._kernels.search` (``limits.inc_seq`` / ``limits.inc_val`` a first
    incumbent, its violation ``inc_v``), plus the envelopes ``reach``.  A node at depth ``t``
    carries its prefix cost ``g`` and violation ``w``.  A child with prefix violation ``w1``, ``k``
    steps left, reachability bounds ``(h, h_J)`` (:func:`tail_bounds`) and ``g1`` its prefix cost
    plus ``h_J`` stands for two kinds of completion:

    * (A) no further violation (possible only when ``h = 0``): ``V = w1`` and ``J >= max(g1,
      prefix + cut)``, the relaxation cut being valid when the child is inside the window (a completion
      that keeps the window is a feasible point of the tail relaxation), else ``J >= g1``;
    * (B) further violation (``k > 0``): ``V >= w1 + h`` and ``V > w1``, ``J >= g1``.

    It is pruned when both kinds are no better than the incumbent ``(V*, J*)``: (A) if ``h > 0``,
    ``w1 > V*``, or ``w1 >= V* - mu`` and its cost bound reaches ``J* (1 - gap)``; (B) if
    ``k = 0``, ``w1 >= V*``, ``w1 + h > V*``, or ``w1 + h >= V* - mu`` and ``g1`` reaches
    ``J* (1 - gap)``; ``mu`` is :data:`RESOLUTION`.  A complete plan replaces the incumbent when
    it passes the same test (less violation, or as little to ``mu`` and cheaper).  So the result's
    violation is the least to ``mu`` (1e-10 m), and its cost the least, to ``gap``, among the
    plans of the same violation, unless some plans' violations differ by less than ``mu``
    without being equal (plans that share their violating steps tie exactly).  Returns
    ``(best_seq, best_J, best_V, bound, nodes, status, rej (T, 5), deepest)``; ``bound`` is a
    lower bound on the cost among the plans of violation ``best_V``, valid when the search
    completes (else the least cost bound of the open nodes).  The time and node limits are
    honoured only once a plan has been found or after ``64 T`` expansions, so that a stopped
    search still returns a plan (its first dive) whenever one is reached by then.
    """
    alpha, beta, signs = model.alpha, model.beta, model.sigma
    mass, damping, f0, kr, xr, dt = (model.mass, model.damping, model.force, model.stiffness,
                                     model.rest, model.dt)
    BF, BL, SL, NQ, NP, ULT = tab.BF, tab.BL, tab.SL, tab.NQ, tab.NP, tab.ULT
    LVC, JI, JL, TOG = tab.LVC, tab.JI, tab.JL, tab.TOG
    qx, qv, rl, rt, quad = cost.qx, cost.qv, cost.rl, cost.rt, cost.quad
    xmin, xmax, pullout, min_dwell = cost.xmin, cost.xmax, cost.pullout, cost.min_dwell
    x0, v0, prev_tog, prev_j, held = state.x0, state.v0, state.prev_tog, state.prev_j, state.held
    dist, ref = state.dist, state.ref
    T = ref.shape[0]
    xg, vg, lg, GR, CE, use_cuts = cuts.xg, cuts.vg, cuts.lg, cuts.GR, cuts.CE, cuts.use_cuts
    gap = limits.gap
    time_limit, node_limit = limits.time_limit, limits.node_limit
    t_start, check_every = limits.t_start, limits.check_every
    lo_w = xmin - WINDOW_TOL
    hi_w = xmax + WINDOW_TOL
    Jn = JI.shape[0]
    nc = JI.shape[1]
    CH = np.zeros((T, Jn), dtype=np.int64)
    WW = np.zeros((T, Jn))
    HH = np.zeros((T, Jn))
    JA = np.zeros((T, Jn))
    G1 = np.zeros((T, Jn))
    GX = np.zeros((T, Jn))
    X1 = np.zeros((T, Jn))
    V1 = np.zeros((T, Jn))
    cnt = np.zeros(T, dtype=np.int64)
    ptr = np.zeros(T, dtype=np.int64)
    nx_ = np.zeros(T + 1)
    nv_ = np.zeros(T + 1)
    npj = np.zeros(T + 1, dtype=np.int64)
    nrun = np.zeros(T + 1, dtype=np.int64)
    ng = np.zeros(T + 1)
    nw = np.zeros(T + 1)
    path = np.zeros(T, dtype=np.int64)
    best = limits.inc_seq.copy()
    inc = limits.inc_val
    incv = inc_v
    jpr = np.inf  # least cost bound pruned at the incumbent's violation level
    rej = np.zeros((T, 5), dtype=np.int64)
    deepest = -1
    keys = np.zeros(Jn)
    xs = np.zeros(Jn)
    vs = np.zeros(Jn)
    ws = np.zeros(Jn)
    hs = np.zeros(Jn)
    ja = np.zeros(Jn)
    gs = np.zeros(Jn)
    gxs = np.zeros(Jn)
    idx = np.zeros(Jn, dtype=np.int64)
    su = np.zeros(REACH_STEPS)
    sv = np.zeros(REACH_STEPS)
    nx_[0] = x0
    nv_[0] = v0
    npj[0] = prev_j
    nrun[0] = held
    nodes = 0
    status = STATUS_DONE
    t = 0
    expand = True
    while True:
        if expand:
            nodes += 1
            rej[t, 3] += 1
            deepest = max(deepest, t)
            x = nx_[t]
            v = nv_[t]
            pj = npj[t]
            run = nrun[t]
            g = ng[t]
            w = nw[t]
            k = T - t - 1
            F = chain_forces(x, alpha, beta, BF, BL, SL, NQ, NP)
            base = (f0 + kr * (xr - x)) + dist - damping * v
            j_lo, j_hi = 0, Jn
            if min_dwell > 1 and run < min_dwell:
                j_lo, j_hi = (pj, pj + 1) if pj >= 0 else (0, 0)
                rej[t, 2] += Jn - (j_hi - j_lo)
            n = 0
            for j in range(j_lo, j_hi):
                total = base
                for c in range(nc):
                    total = total + signs[c] * F[c, JI[j, c]]
                v1 = v + dt * (total / mass)
                x1 = x + dt * v1
                if pullout:
                    bad = False
                    for c in range(nc):
                        L0 = alpha[c] + beta[c] * x
                        L1 = alpha[c] + beta[c] * x1
                        if max(L1, L0) > ULT[c, JI[j, c]] + 1e-12:
                            bad = True
                    if bad:
                        rej[t, 1] += 1
                        continue
                if t == 0:
                    tg = prev_tog[j]
                else:
                    tg = 0
                    for c in range(nc):
                        tg += TOG[c, JI[pj, c], JI[j, c]]
                ex = x1 - ref[t]
                if quad:
                    sc = qx * ex * ex + qv * v1 * v1
                else:
                    sc = qx * abs(ex) + qv * abs(v1)
                gx = g + sc + (rl * JL[j] + rt * tg)  # the exact prefix cost
                g1 = gx
                vio = max(0.0, max(lo_w - x1, x1 - hi_w))
                w1 = w + vio
                h, hj = tail_bounds(x1, v1, k, t + 1, model, reach, cost, dist, ref, su, sv)
                jA = g1 + hj
                if h == 0.0 and vio == 0.0 and k > 0 and use_cuts:
                    jA = max(jA, g1 + _cut_bound(t, x1, v1, j, JI, LVC, xg, vg, lg, GR, CE, k))
                g1 = g1 + hj  # from here on: a bound on the cost of every completion
                # prune against the incumbent (both kinds of completion, see the docstring)
                thr = inc - gap * abs(inc) if inc < np.inf else np.inf
                a_out, b_out = _pruned(w1, h, jA, g1, k, incv, thr)
                if a_out and b_out:
                    jpr = _pruned_cost(jpr, w1, h, jA, g1, incv, thr)
                    rej[t, 0] += 1
                    continue
                xs[j] = x1
                vs[j] = v1
                ws[j] = w1
                hs[j] = h
                ja[j] = jA
                gs[j] = g1
                gxs[j] = gx
                keys[j] = ORDER_WEIGHT * (w1 + h) + (jA if h == 0.0 else g1)
                idx[n] = j
                n += 1
            if n > 0:
                sel = idx[:n].copy()
                order = np.argsort(keys[sel])
                for i in range(n):
                    jj = sel[order[i]]
                    CH[t, i] = jj
                    WW[t, i] = ws[jj]
                    HH[t, i] = hs[jj]
                    JA[t, i] = ja[jj]
                    G1[t, i] = gs[jj]
                    GX[t, i] = gxs[jj]
                    X1[t, i] = xs[jj]
                    V1[t, i] = vs[jj]
            cnt[t] = n
            ptr[t] = 0
            expand = False
            # until a first plan is found (at most 64 T expansions) only a signal stops the search
            early = inc == np.inf and nodes < 64 * T
            if nodes % check_every == 0:
                code = _poll(t_start, time_limit)
                if code != 0 and not (early and code == STATUS_TIME):
                    status = code
                    break
            if node_limit > 0 and nodes >= node_limit and not early:
                status = STATUS_NODES
                break
        if ptr[t] >= cnt[t]:
            if t == 0:
                break
            t -= 1
            continue
        i = ptr[t]
        ptr[t] += 1
        w1 = WW[t, i]
        h = HH[t, i]
        jA = JA[t, i]
        g1 = G1[t, i]
        k = T - t - 1
        thr = inc - gap * abs(inc) if inc < np.inf else np.inf
        a_out, b_out = _pruned(w1, h, jA, g1, k, incv, thr)
        if a_out and b_out:
            jpr = _pruned_cost(jpr, w1, h, jA, g1, incv, thr)
            continue
        j = CH[t, i]
        path[t] = j
        if t == T - 1:
            # a complete plan (w1, g1) better than the incumbent in the (V, J) order
            if w1 < incv:
                jpr = np.inf  # bounds pruned at a larger violation no longer matter
            incv = w1
            inc = GX[t, i]
            for s in range(T):
                best[s] = path[s]
            continue
        nx_[t + 1] = X1[t, i]
        nv_[t + 1] = V1[t, i]
        npj[t + 1] = j
        nrun[t + 1] = nrun[t] + 1 if (npj[t] >= 0 and j == npj[t]) else 1
        ng[t + 1] = GX[t, i]
        nw[t + 1] = w1
        t += 1
        expand = True
    bound = min(jpr, inc)
    if status != STATUS_DONE:
        for s in range(min(t, T - 1) + 1):
            for i in range(ptr[s], cnt[s]):
                bound = min(bound, G1[s, i])
    return best, inc, incv, bound, nodes, status, rej, deepest


__all__ = ["KReach", "build_reach", "evaluate_soft", "search_soft", "tail_bounds"]
