r"""Compiled inner loops of the exact MPC search (numba, ``cache=True``).

Everything here reproduces :func:`dma_opt.control.mpc.problem.evaluate_plan` operation by
operation: the chain force is the convex piecewise-linear table
``F(L) = max(0, max_q (Phi_q + S_q (L - L_q)))``, the step is the canonical semi-implicit Euler
``v+ = v + dt (s(x) + d - c v + sum_c sigma_c F_c) / m``, ``x+ = x + dt v+``, and the position and
pull-out constraints use the same ``1e-12`` tolerance.

A *joint pattern* is one pattern per chain (the product of the chains' pattern sets); its level
and toggles are sums over chains.  The search is a depth-first branch and bound over joint
patterns per step; see :mod:`dma_opt.control.mpc.search` for the method.

The load enters only as arrays of its :class:`~dma_opt.model.loads.LoadForm` (chain lengths
``alpha_c + beta_c x``, signs ``sigma_c``, spring ``f_0 + k (x_r - x)``), never as a load kind, so
a new load needs no change here.  The inputs are bundled in named tuples (numba passes them as
structs): :class:`KModel` (load form and step), :class:`KTables` (per-pattern force tables,
levels, toggles), :class:`KCost` (weights and constraints), :class:`KState` (the instance),
:class:`KCuts` (the relaxation cuts per depth) and :class:`KLimits` (incumbent and stopping rules).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numba as nb
import numpy as np
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from dma_opt import interrupt as _interrupt

from ._kernels_tail import tail_value


class KModel(NamedTuple):
    """The prediction model: the load form as arrays and scalars, and the step ``dt``."""

    alpha: np.ndarray  # (nc,) chain length offsets
    beta: np.ndarray  # (nc,) chain length slopes (+1 / -1)
    sigma: np.ndarray  # (nc,) chain force signs
    mass: float
    damping: float
    force: float  # constant force f_0
    stiffness: float  # spring k
    rest: float  # spring rest position x_r
    dt: float


class KTables(NamedTuple):
    """Padded per-chain pattern tables and joint-pattern data (see ``search._pad_tables``)."""

    BF: np.ndarray  # (nc, n_max, Q) breakpoint forces
    BL: np.ndarray  # (nc, n_max, Q) breakpoint lengths (inf padded)
    SL: np.ndarray  # (nc, n_max, Q) slopes right of each breakpoint
    NQ: np.ndarray  # (nc, n_max) breakpoints per pattern
    NP: np.ndarray  # (nc,) patterns per chain
    ULT: np.ndarray  # (nc, n_max) ultimate lengths (inf without pull-out)
    LVC: np.ndarray  # (nc, n_max) level of each pattern
    JI: np.ndarray  # (J, nc) chain pattern index of each joint pattern
    JL: np.ndarray  # (J,) joint level
    TOG: np.ndarray  # (nc, n_max, n_max) toggles between patterns


class KCost(NamedTuple):
    """Weights and constraints of the canonical problem."""

    qx: float
    qv: float
    rl: float
    rt: float
    quad: bool
    xmin: float
    xmax: float
    pullout: bool
    min_dwell: int


class KState(NamedTuple):
    """One instance: state, previous pattern, dwell counter, disturbance, reference."""

    x0: float
    v0: float
    prev_tog: np.ndarray  # (J,) toggles from the previous pattern to each joint pattern
    prev_j: int  # joint index of the previous pattern (-1: not a candidate)
    held: int
    dist: float
    ref: np.ndarray  # (T,)


class KCuts(NamedTuple):
    """Per-depth cut slopes and intercepts on the sample grid."""

    xg: np.ndarray
    vg: np.ndarray
    lg: np.ndarray
    GR: np.ndarray  # (T, S, 2 + nc)
    CE: np.ndarray  # (T, S)
    use_cuts: bool


class KLimits(NamedTuple):
    """Incumbent, gap and stopping rules of one search."""

    inc_seq: np.ndarray  # (T,) warm start (-1: none)
    inc_val: float
    gap: float
    time_limit: float  # s, 0: none
    node_limit: int  # 0: none
    dominance: bool
    t_start: float
    check_every: int
    cutoff: float  # no incumbent yet: prune lb >= cutoff (an upper bound on any feasible plan)
    hold_lookahead: bool  # price the steps the dwell forces after a child into its bound



class KShare(NamedTuple):
    """What the parts of one search split over threads share (``nparts = 1``: a plain search).

    The subtrees below the ``levels``-th free choice (a node where the dwell allows a change)
    are the units of work: the first part to reach one claims it in ``claim`` (an atomic
    exchange) and the others skip it.  Each part publishes its incumbent's cost in ``inc[part]``
    and prunes against the least of all of them.
    """

    inc: np.ndarray  # (nparts,) incumbent cost of each part (inf: none yet)
    claim: np.ndarray  # (width**levels,) int64, 0: free, 1: claimed
    part: int
    nparts: int
    levels: int  # free choices that identify a unit of work (>= 1 when nparts > 1)
    width: int  # radix of the claim key (the number of joint patterns)


def serial_share() -> KShare:
    """The :class:`KShare` of a search in one thread (nothing shared)."""
    return KShare(np.full(1, np.inf), np.zeros(1, dtype=np.int64), 0, 1, 0, 1)


@intrinsic
def _atomic_xchg(typingctx, arr, idx, val):
    """``old = arr[idx]; arr[idx] = val`` as one atomic operation (int64 array); returns old."""
    if not (isinstance(arr, types.Array) and arr.dtype == types.int64):
        return None
    sig = types.int64(arr, types.intp, types.int64)

    def codegen(context, builder, signature, args):
        a, i, v = args
        aty = signature.args[0]
        ary = context.make_array(aty)(context, builder, a)
        ptr = cgutils.get_item_pointer(context, builder, aty, ary, [i])
        return builder.atomic_rmw("xchg", ptr, v, "seq_cst")

    return sig, codegen


STATUS_DONE = 0
STATUS_TIME = 1
STATUS_NODES = 2
STATUS_INTERRUPT = 3


@nb.njit(cache=True)
def _now() -> float:
    with nb.objmode(t="float64"):
        t = time.perf_counter()
    return t


@nb.njit(cache=True)
def _poll(t_start: float, time_limit: float) -> int:
    """STATUS_INTERRUPT on a pending Ctrl-C/SIGTERM, STATUS_TIME past the limit, else 0."""
    with nb.objmode(code="int64"):
        code = 0
        if _interrupt.poll():
            code = 3
        elif time_limit > 0.0 and time.perf_counter() - t_start > time_limit:
            code = 1
    return code


@nb.njit(cache=True, inline="always")
def _chain_force(L: float, bf: np.ndarray, bl: np.ndarray, sl: np.ndarray, nq: int) -> float:
    best = -np.inf
    for q in range(nq):
        val = bf[q] + sl[q] * (L - bl[q])
        best = max(best, val)
    best = max(best, 0.0)
    return best


@nb.njit(cache=True)
def chain_forces(x, alpha, beta, BF, BL, SL, NQ, NP):
    """Force of every pattern of every chain at mass position ``x``; (nc, n_max)."""
    nc = BF.shape[0]
    out = np.zeros((nc, BF.shape[1]))
    for c in range(nc):
        L = alpha[c] + beta[c] * x
        L = max(L, 0.0)
        for i in range(NP[c]):
            out[c, i] = _chain_force(L, BF[c, i], BL[c, i], SL[c, i], NQ[c, i])
    return out


@nb.njit(cache=True, inline="always")
def _bracket(grid, value):
    """Index ``i`` of the grid cell ``[grid[i], grid[i + 1]]`` holding ``value`` (clamped; 0 for
    a one-point grid)."""
    n = grid.shape[0]
    if n < 2:
        return 0
    i = np.searchsorted(grid, value) - 1
    i = max(i, 0)
    return min(i, n - 2)


@nb.njit(cache=True, inline="always")
def _cut_bound(t, x1, v1, j, JI, LVC, xg, vg, lg, GR, CE, k):
    """max(0, max of the cuts of V_k at the corners of the sample cell holding the child).

    The cell's corners are the two sample positions and velocities around ``(x1, v1)`` and,
    per chain, the two sample levels around the child's level (which include the nearest one);
    every cut is a global minorant of the convex ``V_k``, so any of them may be taken.
    """
    nv = vg.shape[0]
    nl = lg.shape[0]
    nc = JI.shape[1]
    ix = _bracket(xg, x1)
    iv = _bracket(vg, v1)
    best = 0.0
    dl = min(nl, 2)
    l0 = float(LVC[0, JI[j, 0]])
    il0 = _bracket(lg, l0)
    if nc == 1:
        for a in range(2):
            for b in range(2):
                for e in range(dl):
                    s = ((ix + a) * nv + (iv + b)) * nl + (il0 + e)
                    val = CE[t, s] + GR[t, s, 0] * x1 + GR[t, s, 1] * v1 \
                        + GR[t, s, 2] * l0
                    best = max(best, val)
    else:
        l1 = float(LVC[1, JI[j, 1]])
        il1 = _bracket(lg, l1)
        for a in range(2):
            for b in range(2):
                for e in range(dl):
                    for f in range(dl):
                        s = (((ix + a) * nv + (iv + b)) * nl + (il0 + e)) * nl + (il1 + f)
                        val = CE[t, s] + GR[t, s, 0] * x1 + GR[t, s, 1] * v1 \
                            + GR[t, s, 2] * l0 + GR[t, s, 3] * l1
                        best = max(best, val)
    return best


@nb.njit(cache=True)
def evaluate_sequence(seq, model, tab, cost, state):
    """Cost, states and feasibility code of one joint-pattern sequence.

    ``model``, ``tab``, ``cost``, ``state``: a :class:`KModel`, :class:`KTables`,
    :class:`KCost`, :class:`KState`.  Returns ``(cost, states (T+1, 2), code, step)`` with code
    0 feasible, 1 position bound, 2 pull-out, 3 dwell, 4 unknown pattern; ``step`` the first
    violating step.
    """
    alpha, beta, signs = model.alpha, model.beta, model.sigma
    mass, damping, f0, kr, xr, dt = (model.mass, model.damping, model.force, model.stiffness,
                                     model.rest, model.dt)
    BF, BL, SL, NQ, ULT = tab.BF, tab.BL, tab.SL, tab.NQ, tab.ULT
    JI, JL, TOG = tab.JI, tab.JL, tab.TOG
    qx, qv, rl, rt, quad = cost.qx, cost.qv, cost.rl, cost.rt, cost.quad
    xmin, xmax, pullout, min_dwell = cost.xmin, cost.xmax, cost.pullout, cost.min_dwell
    x0, v0, prev_tog, prev_j, held = state.x0, state.v0, state.prev_tog, state.prev_j, state.held
    dist, ref = state.dist, state.ref
    T = seq.shape[0]
    nc = JI.shape[1]
    states = np.zeros((T + 1, 2))
    states[0, 0] = x0
    states[0, 1] = v0
    x = x0
    v = v0
    J = 0.0
    code = 0
    where = -1
    pj = prev_j
    run = held
    for t in range(T):
        j = seq[t]
        if j < 0:
            return np.inf, states, 4, t
        if pj >= 0 and j == pj:
            run += 1
        else:
            if min_dwell > 1 and run < min_dwell and code == 0:
                code = 3
                where = t
            run = 1
        total = (f0 + kr * (xr - x)) + dist - damping * v
        for c in range(nc):
            # only the chosen pattern's force (the same arithmetic as chain_forces)
            i = JI[j, c]
            L = max(alpha[c] + beta[c] * x, 0.0)
            total = total + signs[c] * _chain_force(L, BF[c, i], BL[c, i], SL[c, i], NQ[c, i])
        a = total / mass
        v1 = v + dt * a
        x1 = x + dt * v1
        ex = x1 - ref[t]
        if quad:
            J += qx * ex * ex + qv * v1 * v1
        else:
            J += qx * abs(ex) + qv * abs(v1)
        if t == 0:
            tg = prev_tog[j]
        else:
            tg = 0
            for c in range(nc):
                tg += TOG[c, JI[seq[t - 1], c], JI[j, c]]
        J += rl * JL[j] + rt * tg
        if code == 0 and (x1 < xmin - 1e-12 or x1 > xmax + 1e-12):
            code = 1
            where = t
        if code == 0 and pullout:
            for c in range(nc):
                L0 = alpha[c] + beta[c] * x
                L1 = alpha[c] + beta[c] * x1
                Lm = max(L1, L0)
                if Lm > ULT[c, JI[j, c]] + 1e-12:
                    code = 2
                    where = t
        x = x1
        v = v1
        states[t + 1, 0] = x
        states[t + 1, 1] = v
        pj = j
    return J, states, code, where


@nb.njit(cache=True, nogil=True)
def search(model, tab, cost, state, cuts, limits, share, tail):
    """Depth-first branch and bound over joint patterns; see ``search.py`` for the method.

    Arguments are the bundles :class:`KModel`, :class:`KTables`, :class:`KCost`,
    :class:`KState`, :class:`KCuts`, :class:`KLimits`, :class:`KShare` and the tail table
    :class:`~._kernels_tail.KTail` (its bound and the cuts', the larger one counts); the horizon is
    ``len(state.ref)``.  Releases the GIL: the parts of a split search run in threads.
    Returns ``(best_seq, best_val, bound, nodes, status, rej (T, 5), deepest)`` where ``rej[t]``
    counts children rejected at step ``t`` by position bound, pull-out and dwell, the
    expansions at depth ``t``, and (column 4) children cut off without an incumbent (their bound
    reaches the cutoff: no feasible completion).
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
    inc_seq, inc_val, gap = limits.inc_seq, limits.inc_val, limits.gap
    time_limit, node_limit, dominance = limits.time_limit, limits.node_limit, limits.dominance
    t_start, check_every = limits.t_start, limits.check_every
    cutoff = limits.cutoff
    lookahead = limits.hold_lookahead and min_dwell > 1
    use_tail = tail.enabled
    sh_inc, claim, part, nparts = share.inc, share.claim, share.part, share.nparts
    levels, width = share.levels, share.width
    split = nparts > 1 and levels >= 1
    Jn = JI.shape[0]
    nc = JI.shape[1]
    F = np.zeros((nc, BF.shape[1]))
    CH = np.zeros((T, Jn), dtype=np.int64)
    LB = np.zeros((T, Jn))
    X1 = np.zeros((T, Jn))
    V1 = np.zeros((T, Jn))
    G1 = np.zeros((T, Jn))
    cnt = np.zeros(T, dtype=np.int64)
    ptr = np.zeros(T, dtype=np.int64)
    nx_ = np.zeros(T + 1)
    nv_ = np.zeros(T + 1)
    npj = np.zeros(T + 1, dtype=np.int64)
    nrun = np.zeros(T + 1, dtype=np.int64)
    ng = np.zeros(T + 1)
    path = np.zeros(T, dtype=np.int64)
    flev = np.zeros(T + 1, dtype=np.int64)  # free choices above each depth's node
    free = np.zeros(T, dtype=np.bool_)  # the node at depth t may change pattern
    pos = np.zeros(max(levels, 1), dtype=np.int64)  # child positions at the first free choices
    best = inc_seq.copy()
    inc = inc_val
    if split:
        sh_inc[part] = inc
    pruned = np.inf
    rej = np.zeros((T, 5), dtype=np.int64)  # bound, pull-out, dwell, expansions, cut off
    deepest = -1
    # per-child scratch
    lbs = np.zeros(Jn)
    xs = np.zeros(Jn)
    vs = np.zeros(Jn)
    gs = np.zeros(Jn)
    tots = np.zeros(Jn)
    csts = np.zeros(Jn)
    ok = np.zeros(Jn, dtype=np.bool_)
    idx = np.zeros(Jn, dtype=np.int64)

    nx_[0] = x0
    nv_[0] = v0
    npj[0] = prev_j
    nrun[0] = held
    ng[0] = 0.0
    nodes = 0
    status = STATUS_DONE
    t = 0
    expand = True
    while True:
        if expand:
            # ---- expand the node at depth t ----------------------------------------------------
            nodes += 1
            rej[t, 3] += 1
            deepest = max(deepest, t)
            x = nx_[t]
            v = nv_[t]
            pj = npj[t]
            run = nrun[t]
            g = ng[t]
            k = T - t - 1
            base = (f0 + kr * (xr - x)) + dist - damping * v
            # prune at the incumbent less the gap; without one, at the cutoff (an upper bound
            # on the cost of every feasible plan: a node above it has no feasible completion)
            ig = inc
            if split:
                for p_ in range(nparts):
                    ig = min(ig, sh_inc[p_])
            thr = ig - gap * abs(ig) if ig < np.inf else cutoff
            n = 0
            # the dwell forbids any change until the pattern has been held min_dwell steps:
            # then the only child is the same pattern (every loop below uses this range)
            # (min_dwell = 1 is no constraint at all, even with held = 0: problem.evaluate_plan)
            j_lo, j_hi = 0, Jn
            free[t] = True
            if min_dwell > 1 and run < min_dwell:
                j_lo, j_hi = (pj, pj + 1) if pj >= 0 else (0, 0)
                rej[t, 2] += Jn - (j_hi - j_lo)
                free[t] = False
            # the chain forces at this length: of every pattern, or only the held one
            for c in range(nc):
                L = max(alpha[c] + beta[c] * x, 0.0)
                if j_hi - j_lo == 1:
                    i = JI[j_lo, c]
                    F[c, i] = _chain_force(L, BF[c, i], BL[c, i], SL[c, i], NQ[c, i])
                else:
                    for i in range(NP[c]):
                        F[c, i] = _chain_force(L, BF[c, i], BL[c, i], SL[c, i], NQ[c, i])
            for j in range(j_lo, j_hi):
                ok[j] = False
                total = base
                for c in range(nc):
                    total = total + signs[c] * F[c, JI[j, c]]
                a = total / mass
                v1 = v + dt * a
                x1 = x + dt * v1
                if x1 < xmin - 1e-12 or x1 > xmax + 1e-12:
                    rej[t, 0] += 1
                    continue
                if pullout:
                    bad = False
                    for c in range(nc):
                        L0 = alpha[c] + beta[c] * x
                        L1 = alpha[c] + beta[c] * x1
                        Lm = max(L1, L0)
                        if Lm > ULT[c, JI[j, c]] + 1e-12:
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
                cst = rl * JL[j] + rt * tg
                ok[j] = True
                xs[j] = x1
                vs[j] = v1
                tots[j] = total
                csts[j] = cst
                gs[j] = g + sc + cst
                n += 1
            # ---- dominance at this length (exact: same force, cheaper incl. a switch) --------
            if dominance and min_dwell <= 1 and n > 1:
                m = 0
                for j in range(j_lo, j_hi):
                    if ok[j]:
                        idx[m] = j
                        m += 1
                order = np.argsort(tots[idx[:m]])
                srt = idx[:m][order]
                a0 = 0
                while a0 < m:
                    b0 = a0 + 1
                    fa = tots[srt[a0]]
                    while b0 < m and tots[srt[b0]] - fa <= 1e-12 * (1.0 + abs(fa)):
                        b0 += 1
                    if b0 - a0 > 1:
                        for qq in range(a0, b0):
                            q = srt[qq]
                            for pp in range(a0, b0):
                                p = srt[pp]
                                if p == q or not ok[p]:
                                    continue
                                tpq = 0
                                for c in range(nc):
                                    tpq += TOG[c, JI[p, c], JI[q, c]]
                                lhs = csts[p] + rt * tpq
                                if lhs < csts[q] or (lhs == csts[q] and p < q):
                                    ok[q] = False
                                    break
                    a0 = b0
            # ---- bounds, pruning, ordering ---------------------------------------------------
            n = 0
            for j in range(j_lo, j_hi):
                if not ok[j]:
                    continue
                lb = gs[j]
                if k > 0:
                    cb = 0.0
                    if use_cuts:
                        cb = _cut_bound(t, xs[j], vs[j], j, JI, LVC, xg, vg, lg, GR, CE, k)
                    if use_tail and t + 1 >= tail.from_step:
                        cb = max(cb, tail_value(tail, k, xs[j], vs[j], JL[j]))
                    lb += cb
                if lookahead and k > 0 and lb < thr:
                    # the steps the dwell forces after this child (the same pattern): their
                    # states and costs are exact, so they enter a second bound (the larger
                    # one counts), and a hold that leaves the window or pulls out removes the
                    # child now
                    run1 = run + 1 if (pj >= 0 and j == pj) else 1
                    h = min(min_dwell - run1, k)
                    if h > 0:
                        xa = xs[j]
                        va = vs[j]
                        acc = 0.0
                        dead = 0
                        for s_ in range(1, h + 1):
                            tot2 = (f0 + kr * (xr - xa)) + dist - damping * va
                            for c in range(nc):
                                i = JI[j, c]
                                L = max(alpha[c] + beta[c] * xa, 0.0)
                                tot2 = tot2 + signs[c] * _chain_force(L, BF[c, i], BL[c, i],
                                                                      SL[c, i], NQ[c, i])
                            vb = va + dt * (tot2 / mass)
                            xb = xa + dt * vb
                            if xb < xmin - 1e-12 or xb > xmax + 1e-12:
                                dead = 1
                                break
                            if pullout:
                                for c in range(nc):
                                    Lm = max(alpha[c] + beta[c] * xb, alpha[c] + beta[c] * xa)
                                    if Lm > ULT[c, JI[j, c]] + 1e-12:
                                        dead = 2
                                if dead:
                                    break
                            e2 = xb - ref[t + s_]
                            if quad:
                                acc += qx * e2 * e2 + qv * vb * vb
                            else:
                                acc += qx * abs(e2) + qv * abs(vb)
                            acc += rl * JL[j]
                            xa = xb
                            va = vb
                        if dead:
                            rej[t, dead - 1] += 1
                            continue
                        lbh = gs[j] + acc
                        if k - h > 0:
                            cb = 0.0
                            if use_cuts:
                                cb = _cut_bound(t + h, xa, va, j, JI, LVC, xg, vg, lg, GR, CE,
                                                k - h)
                            if use_tail and t + 1 + h >= tail.from_step:
                                cb = max(cb, tail_value(tail, k - h, xa, va, JL[j]))
                            lbh += cb
                        lb = max(lb, lbh)
                if lb >= thr:
                    pruned = min(pruned, lb)
                    if ig == np.inf:
                        rej[t, 4] += 1
                    continue
                idx[n] = j
                lbs[j] = lb
                n += 1
            if n > 0:
                sel = idx[:n].copy()
                # stable: the parts of a split search must agree on every child's position
                order = np.argsort(lbs[sel], kind="mergesort")
                for i in range(n):
                    jj = sel[order[i]]
                    CH[t, i] = jj
                    LB[t, i] = lbs[jj]
                    X1[t, i] = xs[jj]
                    V1[t, i] = vs[jj]
                    G1[t, i] = gs[jj]
            cnt[t] = n
            ptr[t] = 0
            expand = False
            if nodes % check_every == 0:
                code = _poll(t_start, time_limit)  # a pending signal, or the deadline
                if code != 0:
                    status = code
                    break
            if node_limit > 0 and nodes >= node_limit:
                status = STATUS_NODES
                break
        # ---- take the next child at depth t ------------------------------------------------------
        if ptr[t] >= cnt[t]:
            if t == 0:
                break
            t -= 1
            continue
        i = ptr[t]
        ptr[t] += 1
        lb = LB[t, i]
        ig = inc
        if split:
            for p_ in range(nparts):
                ig = min(ig, sh_inc[p_])
        thr = ig - gap * abs(ig) if ig < np.inf else cutoff
        if lb >= thr:
            pruned = min(pruned, lb)
            ptr[t] = cnt[t]
            continue
        if split and free[t] and flev[t] < levels:
            # the positions of the first free choices name a unit of work (the children's
            # order is the same in every part); the first part to reach it takes it
            pos[flev[t]] = i
            if flev[t] == levels - 1:
                key = 0
                for l_ in range(levels):
                    key = key * width + pos[l_]
                if _atomic_xchg(claim, key, 1) != 0:
                    continue  # another part searches this subtree
        j = CH[t, i]
        path[t] = j
        if t == T - 1:
            inc = lb
            for s in range(T):
                best[s] = path[s]
            if split:
                sh_inc[part] = inc
            continue
        flev[t + 1] = flev[t] + (1 if free[t] else 0)
        nx_[t + 1] = X1[t, i]
        nv_[t + 1] = V1[t, i]
        npj[t + 1] = j
        nrun[t + 1] = nrun[t] + 1 if (npj[t] >= 0 and j == npj[t]) else 1
        ng[t + 1] = G1[t, i]
        t += 1
        expand = True
    bound = min(pruned, inc)
    if status != STATUS_DONE:
        for s in range(T):
            if ptr[s] < cnt[s] and s <= t and LB[s, ptr[s]] < bound:
                bound = LB[s, ptr[s]]
    return best, inc, bound, nodes, status, rej, deepest


@nb.njit(cache=True)
def cheap_incumbent(model, tab, cost, state, gains, max_constant):
    """The cheapest feasible plan among a few cheap candidates (the search's first incumbent).

    Candidates, each respecting the minimum dwell: (a) the previous pattern held to the end;
    (b) if there are at most ``max_constant`` joint patterns, every constant plan: the previous
    pattern as long as the dwell forces it, then one pattern to the end; (c) for each row
    ``(wn, zeta)`` of ``gains``, a rollout of the PD force law ``m (-wn^2 (x - r) - 2 zeta wn v)``:
    whenever the dwell allows a change, the joint pattern whose net force on the mass is nearest
    the law's (ties: fewest toggles), among those that neither pull out nor leave the position
    bounds over the step.  Returns ``(sequence, cost)``; cost ``inf`` (sequence of -1) if none is
    feasible.  Every candidate is priced by :func:`evaluate_sequence`.
    """
    alpha, beta, signs = model.alpha, model.beta, model.sigma
    mass, damping, f0, kr, xr, dt = (model.mass, model.damping, model.force, model.stiffness,
                                     model.rest, model.dt)
    BF, BL, SL, NQ, NP, ULT = tab.BF, tab.BL, tab.SL, tab.NQ, tab.NP, tab.ULT
    JI, TOG = tab.JI, tab.TOG
    xmin, xmax, pullout, min_dwell = cost.xmin, cost.xmax, cost.pullout, cost.min_dwell
    prev_j, held, dist, ref = state.prev_j, state.held, state.dist, state.ref
    T = ref.shape[0]
    Jn = JI.shape[0]
    nc = JI.shape[1]
    best = np.full(T, -1, dtype=np.int64)
    best_val = np.inf
    seq = np.zeros(T, dtype=np.int64)
    forced = 0
    if min_dwell > 1 and held < min_dwell:
        forced = min_dwell - held
        if prev_j < 0:
            return best, best_val  # must hold a pattern that is not a candidate: no plan
    # (a) and (b): constant plans after the forced hold
    first = max(prev_j, 0)
    n_const = Jn if Jn <= max_constant else 1
    for q in range(n_const):
        j = first if n_const == 1 else q
        for t in range(T):
            seq[t] = prev_j if t < forced else j
        val, _, code, _ = evaluate_sequence(seq, model, tab, cost, state)
        if code == 0 and val < best_val:
            best_val = val
            best[:] = seq
    # (c) PD rollouts
    for g in range(gains.shape[0]):
        wn = gains[g, 0]
        zeta = gains[g, 1]
        x = state.x0
        v = state.v0
        pj = prev_j
        run = held
        ok_all = True
        for t in range(T):
            F = chain_forces(x, alpha, beta, BF, BL, SL, NQ, NP)
            base = (f0 + kr * (xr - x)) + dist - damping * v
            if t < forced or (min_dwell > 1 and run < min_dwell and pj >= 0):
                jbest = pj
            else:
                want = mass * (-(wn * wn) * (x - ref[t]) - 2.0 * zeta * wn * v) - base
                jbest = -1
                ebest = np.inf
                tbest = 1 << 30
                for j in range(Jn):
                    net = 0.0
                    for c in range(nc):
                        net += signs[c] * F[c, JI[j, c]]
                    v1 = v + dt * (base + net) / mass
                    x1 = x + dt * v1
                    if x1 < xmin - 1e-12 or x1 > xmax + 1e-12:
                        continue
                    if pullout:
                        bad = False
                        for c in range(nc):
                            Lm = max(alpha[c] + beta[c] * x, alpha[c] + beta[c] * x1)
                            if Lm > ULT[c, JI[j, c]] + 1e-12:
                                bad = True
                        if bad:
                            continue
                    err = abs(net - want)
                    tg = 0
                    if pj >= 0:
                        for c in range(nc):
                            tg += TOG[c, JI[pj, c], JI[j, c]]
                    if err < ebest - 1e-9 or (err <= ebest + 1e-9 and tg < tbest):
                        ebest = min(err, ebest)
                        tbest = tg
                        jbest = j
                if jbest < 0:
                    ok_all = False
                    break
            seq[t] = jbest
            net = 0.0
            for c in range(nc):
                net += signs[c] * F[c, JI[jbest, c]]
            v = v + dt * (base + net) / mass
            x = x + dt * v
            run = run + 1 if (pj >= 0 and jbest == pj) else 1
            pj = jbest
        if not ok_all:
            continue
        val, _, code, _ = evaluate_sequence(seq, model, tab, cost, state)
        if code == 0 and val < best_val:
            best_val = val
            best[:] = seq
    return best, best_val


@nb.njit(cache=True)
def beam_incumbent(model, tab, cost, state, cuts, width):
    """A plan by beam search over the search's own bounds (a first incumbent for cold states).

    Keeps the ``width`` best prefixes per step, scored like the search orders children:
    ``g + stage(p) + V_k(x_{t+1}, v_{t+1}, level(p))`` with the relaxation cuts of ``cuts``
    (:class:`KCuts`), expanding every child that keeps the window, does not pull out and
    respects the minimum dwell.  ``width = 1`` is the search's own first dive without pruning.
    Returns ``(sequence, cost)`` priced by :func:`evaluate_sequence`; cost ``inf`` (sequence of
    -1) if every prefix dies.  A heuristic: it never changes the optimum the search proves, only
    how early the search holds a good plan.
    """
    alpha, beta, signs = model.alpha, model.beta, model.sigma
    mass, damping, f0, kr, xr, dt = (model.mass, model.damping, model.force, model.stiffness,
                                     model.rest, model.dt)
    BF, BL, SL, NQ, NP, ULT = tab.BF, tab.BL, tab.SL, tab.NQ, tab.NP, tab.ULT
    LVC, JI, JL, TOG = tab.LVC, tab.JI, tab.JL, tab.TOG
    qx, qv, rl, rt, quad = cost.qx, cost.qv, cost.rl, cost.rt, cost.quad
    xmin, xmax, pullout, min_dwell = cost.xmin, cost.xmax, cost.pullout, cost.min_dwell
    prev_tog, prev_j, held, dist, ref = (state.prev_tog, state.prev_j, state.held, state.dist,
                                         state.ref)
    xg, vg, lg, GR, CE, use_cuts = cuts.xg, cuts.vg, cuts.lg, cuts.GR, cuts.CE, cuts.use_cuts
    T = ref.shape[0]
    Jn = JI.shape[0]
    nc = JI.shape[1]
    W = max(1, width)
    bx = np.zeros(W)
    bv = np.zeros(W)
    bj = np.zeros(W, dtype=np.int64)
    brun = np.zeros(W, dtype=np.int64)
    bg = np.zeros(W)
    bseq = np.full((W, T), -1, dtype=np.int64)
    nb_ = 1
    bx[0] = state.x0
    bv[0] = state.v0
    bj[0] = prev_j
    brun[0] = held
    M = W * Jn
    cs = np.full(M, np.inf)  # candidate scores
    cpar = np.zeros(M, dtype=np.int64)
    cj = np.zeros(M, dtype=np.int64)
    cx = np.zeros(M)
    cv = np.zeros(M)
    cg = np.zeros(M)
    nx = np.zeros(W)
    nv = np.zeros(W)
    nj = np.zeros(W, dtype=np.int64)
    nrun = np.zeros(W, dtype=np.int64)
    ngv = np.zeros(W)
    nseq = np.full((W, T), -1, dtype=np.int64)
    for t in range(T):
        k = T - t - 1
        m = 0
        for b in range(nb_):
            x = bx[b]
            v = bv[b]
            pj = bj[b]
            run = brun[b]
            F = chain_forces(x, alpha, beta, BF, BL, SL, NQ, NP)
            base = (f0 + kr * (xr - x)) + dist - damping * v
            j_lo, j_hi = 0, Jn
            if min_dwell > 1 and run < min_dwell:
                j_lo, j_hi = (pj, pj + 1) if pj >= 0 else (0, 0)
            for j in range(j_lo, j_hi):
                total = base
                for c in range(nc):
                    total = total + signs[c] * F[c, JI[j, c]]
                v1 = v + dt * total / mass
                x1 = x + dt * v1
                if x1 < xmin - 1e-12 or x1 > xmax + 1e-12:
                    continue
                if pullout:
                    bad = False
                    for c in range(nc):
                        Lm = max(alpha[c] + beta[c] * x1, alpha[c] + beta[c] * x)
                        if Lm > ULT[c, JI[j, c]] + 1e-12:
                            bad = True
                    if bad:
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
                g1 = bg[b] + sc + rl * JL[j] + rt * tg
                lb = g1
                if k > 0 and use_cuts:
                    lb += _cut_bound(t, x1, v1, j, JI, LVC, xg, vg, lg, GR, CE, k)
                cs[m] = lb
                cpar[m] = b
                cj[m] = j
                cx[m] = x1
                cv[m] = v1
                cg[m] = g1
                m += 1
        if m == 0:
            return np.full(T, -1, dtype=np.int64), np.inf
        order = np.argsort(cs[:m])
        n_new = min(W, m)
        for i in range(n_new):
            q = order[i]
            b = cpar[q]
            j = cj[q]
            nx[i] = cx[q]
            nv[i] = cv[q]
            nj[i] = j
            nrun[i] = brun[b] + 1 if (bj[b] >= 0 and j == bj[b]) else 1
            ngv[i] = cg[q]
            nseq[i, :] = bseq[b, :]
            nseq[i, t] = j
        for i in range(n_new):
            bx[i] = nx[i]
            bv[i] = nv[i]
            bj[i] = nj[i]
            brun[i] = nrun[i]
            bg[i] = ngv[i]
            bseq[i, :] = nseq[i, :]
        nb_ = n_new
    best = np.full(T, -1, dtype=np.int64)
    best_val = np.inf
    for b in range(nb_):
        val, _, code, _ = evaluate_sequence(bseq[b], model, tab, cost, state)
        if code == 0 and val < best_val:
            best_val = val
            best[:] = bseq[b]
    return best, best_val
