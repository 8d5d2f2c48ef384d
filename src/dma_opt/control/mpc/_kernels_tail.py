r"""Tail value tables: a lower bound on the cost-to-go that prices the integrality of the force.

The relaxation cuts of :mod:`~dma_opt.control.mpc.bounds` let the force take any value between
the patterns' envelopes; the real tail can only pick among finitely many patterns, and with a
minimum dwell it must keep a new pattern for several steps.  Near the end of the horizon that
difference is most of the gap.  These tables compute, on a grid of cells over the state,

.. math::
    W_k(C, l) \le \min_{(x, v) \in C} V_k(x, v, p)  \quad\text{for every pattern } p
    \text{ of level } l,

where ``V_k(x, v, p)`` is the exact optimal cost of the last ``k`` steps from the state
``(x, v)`` after pattern ``p`` (window, pull-out and dwell included), with the disturbance
anywhere in an interval ``[d_lo, d_hi]`` and a constant reference ``r``.  So a search node
``k`` steps from the end, at any state of cell ``C``, may add ``W_k(C, level(p))`` to its
prefix cost: it is a *valid* lower bound everywhere in the cell, not an interpolation.

Recursion (interval dynamic programming)
----------------------------------------
``W_0 = 0``.  For a cell ``C = [x_a, x_b] x [v_a, v_b]`` and each joint pattern ``q``:

1. *One step, interval arithmetic.*  The step is
   ``z' = A z + b (s_0 + d + u)``, ``u = sum_c sigma_c F_c(L_c(x))`` (the same dynamics as the
   search, :mod:`~._kernels_soft`).  Over the cell the linear part is bounded exactly by the
   signs of ``A``'s entries, ``u`` by each chain force between its values at the cell's shortest
   and longest chain length (a convex table: its least value on an interval is at least the
   value at the shorter end plus the least slope times the width, which for nondecreasing
   tables is exact), ``d`` by its interval; ``1e-12`` is added outward for round-off.  The image
   is a box ``C'``.  Its part outside the window ``[x_min, x_max]`` (``1e-12`` tolerance) holds
   no state of a feasible plan; if nothing is left, or the chain length over the cell exceeds
   the pattern's ultimate length everywhere (pull-out), ``q`` is infeasible from every state of
   ``C``.
2. *Stage cost:* at least ``q_x dist(r, X') + q_v dist(0, V') + r_level level(q)`` (squares for
   the quadratic cost), ``X', V'`` the box's sides.
3. *Holds:* with a minimum dwell ``D``, a tail that switches to ``q`` must keep it
   ``h = min(D, k)`` steps: steps 1 and 2 are repeated ``h`` times from the box.
4. *The rest:* ``W_{k-h}`` at level ``level(q)``, its least value over the cells the box meets
   (0 where the box leaves the grid's velocity range: nothing is known there, and every cost is
   nonnegative).

Then ``A_1(q)`` (one step, then free again) and ``A_D(q)`` (the hold of step 3) are minimised
per level, and ``W_k(C, l) = min(min_{level(q) = l} A_1(q), min_q A_D(q) + r_toggle |l -
level(q)|)``.  Why this is a lower bound: a tail from a pattern ``p`` of level ``l`` either keeps
``p`` for one more step (one of the patterns of level ``l``, no toggle: the first term; the
state after it is again free, or more restricted, which only raises the true cost) or switches to
``q``, which costs at least ``r_toggle |l - level(q)|`` toggles (the toggle count is a sum of
absolute count differences, at least the difference of the sums) and, with a dwell, holds ``q``
``h`` steps (the second term).  Every step's cost is bounded below over a box that holds every
state the true tail can reach from ``C``, and the minimum over the next cells is at most the true
cost-to-go at the true next state.  The dwell counter and the identity of the previous pattern
are relaxed away (only its level is kept), which keeps the table small.

Cost: ``K * cells * patterns * (1 + h)`` interval steps; about 0.1-0.5 s for the default
actuator (210 patterns, 48 x 48 cells, ``K = 9``), once per (reference, disturbance interval).
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

TAIL_TOL = 1e-12
"""Outward widening of every interval (m, m/s) for round-off, and the window's tolerance."""


class KTail(NamedTuple):
    """A tail table on a uniform cell grid, as the search reads it.

    ``W[k, a, b, l]`` bounds the cost of the last ``k`` steps from any state of cell ``(a, b)``
    after a pattern of level ``l``; ``W[0] = 0``.  Used only by children at least ``from_step``
    steps into the horizon (where the reference is the table's constant).
    """

    W: np.ndarray  # (K + 1, nx, nv, NL) float32, rounded down from the double-precision values
    x0: float  # first x edge
    dx: float
    v0: float  # first v edge
    dv: float
    from_step: int  # the table serves states at times >= this (the reference is constant there)
    enabled: bool


def disabled_tail() -> KTail:
    """A :class:`KTail` that bounds nothing (the search then uses its cuts alone)."""
    return KTail(np.zeros((1, 1, 1, 1), dtype=np.float32), 0.0, 1.0, 0.0, 1.0, 1 << 30, False)


@nb.njit(cache=True, inline="always")
def tail_value(tt, k, x, v, level):
    """``W_k`` at the cell holding ``(x, v)`` for a previous level (0 outside the table)."""
    W = tt.W  # float32, every value rounded down
    if k <= 0 or k >= W.shape[0]:
        return 0.0
    fa = (x - tt.x0) / tt.dx
    fb = (v - tt.v0) / tt.dv
    if not (fa >= 0.0 and fb >= 0.0):  # also catches nan
        return 0.0
    a = int(fa)
    b = int(fb)
    if a >= W.shape[1]:
        # on the last edge itself: the last cell (closed); beyond it nothing is known
        if fa <= W.shape[1]:
            a = W.shape[1] - 1
        else:
            return 0.0
    if b >= W.shape[2]:
        if fb <= W.shape[2]:
            b = W.shape[2] - 1
        else:
            return 0.0
    if level < 0 or level >= W.shape[3]:
        return 0.0
    return float(W[k, a, b, level])


@nb.njit(cache=True, inline="always")
def _fmin_fmax(L_lo, L_hi, bf, bl, sl, nq):
    """Bounds of one chain force ``max(0, max_q bf_q + sl_q (L - bl_q))`` over ``[L_lo, L_hi]``."""
    f_lo = -np.inf
    f_hi_a = -np.inf
    f_hi_b = -np.inf
    smin = 0.0
    for q in range(nq):
        f_lo = max(f_lo, bf[q] + sl[q] * (L_lo - bl[q]))
        f_hi_a = max(f_hi_a, bf[q] + sl[q] * (L_lo - bl[q]))
        f_hi_b = max(f_hi_b, bf[q] + sl[q] * (L_hi - bl[q]))
        smin = min(smin, sl[q])
    f_lo = max(f_lo, 0.0)
    f_hi = max(max(f_hi_a, f_hi_b), 0.0)
    # convex: F(L) >= F(L_lo) + F'(L_lo+) (L - L_lo) >= F(L_lo) + min(0, least slope) (L_hi - L_lo)
    f_lo = max(0.0, f_lo + smin * (L_hi - L_lo))
    return f_lo, f_hi


@nb.njit(cache=True, inline="always")
def _dist2(lo, hi, r, quad):
    """Least ``|y - r|`` (or its square) over ``y`` in ``[lo, hi]``."""
    if r < lo:
        e = lo - r
    elif r > hi:
        e = r - hi
    else:
        e = 0.0
    return e * e if quad else e


@nb.njit(cache=True, inline="always")
def _box_index(x0, dx, nx, v0, dv, nv, xlo, xhi, vlo, vhi):
    """The cells a box meets, packed ``a0 | da << 9 | b0 << 14 | db << 23`` (at most 511 cells
    per axis, spans up to 31); ``-1``: the box leaves the grid's velocity range or spans more
    cells than that (nothing known, the rest is bounded by 0)."""
    # a box end within round-off of an edge counts both cells it touches (cells are closed)
    fa0 = (xlo - x0) / dx - 1e-7
    fa1 = (xhi - x0) / dx + 1e-7
    fb0 = (vlo - v0) / dv - 1e-7
    fb1 = (vhi - v0) / dv + 1e-7
    if fb0 < -1e-6 or fb1 > nv + 1e-6:
        return -1
    a0 = min(max(int(np.floor(fa0)), 0), nx - 1)
    a1 = min(max(int(np.floor(fa1)), 0), nx - 1)
    b0 = min(max(int(np.floor(fb0)), 0), nv - 1)
    b1 = min(max(int(np.floor(fb1)), 0), nv - 1)
    if a1 - a0 > 31 or b1 - b0 > 31:
        return -1
    return a0 | ((a1 - a0) << 9) | (b0 << 14) | ((b1 - b0) << 23)


@nb.njit(cache=True, inline="always")
def _rest(Wk, code, level):
    """Least ``Wk[a, b, level]`` over the cells of a packed box (0 where unknown)."""
    if code < 0:
        return 0.0
    a0 = code & 511
    a1 = a0 + ((code >> 9) & 31)
    b0 = (code >> 14) & 511
    b1 = b0 + ((code >> 23) & 31)
    best = np.inf
    for a in range(a0, a1 + 1):
        for b in range(b0, b1 + 1):
            best = min(best, float(Wk[a, b, level]))
    return best


@nb.njit(cache=True, inline="always")
def _down32(val):
    """The largest float32 not above ``val`` (a lower bound stays one in single precision)."""
    f = np.float32(val)
    if np.float64(f) > val:
        f = np.nextafter(f, np.float32(-np.inf))
    return f


@nb.njit(cache=True, inline="always")
def _forces(j, xa, xb, nc, alpha, beta, signs, BF, BL, SL, NQ, JI):
    """Least and largest summed signed chain force of joint pattern ``j`` over positions
    ``[xa, xb]``, and the least chain length of each chain there (for the pull-out check)."""
    lo = 0.0
    hi = 0.0
    for c in range(nc):
        i = JI[j, c]
        La = alpha[c] + beta[c] * xa
        Lb = alpha[c] + beta[c] * xb
        L_lo = max(min(La, Lb), 0.0)
        L_hi = max(max(La, Lb), 0.0)
        f_lo, f_hi = _fmin_fmax(L_lo, L_hi, BF[c, i], BL[c, i], SL[c, i], NQ[c, i])
        if signs[c] >= 0:
            lo += signs[c] * f_lo
            hi += signs[c] * f_hi
        else:
            lo += signs[c] * f_hi
            hi += signs[c] * f_lo
    return lo, hi


@nb.njit(cache=True, inline="always")
def _pulls_out(j, xl, xh, nc, alpha, beta, ULT, JI):
    """Whether some chain of joint pattern ``j`` is beyond its ultimate length everywhere on
    positions ``[xl, xh]`` (its least length there exceeds it)."""
    for c in range(nc):
        La = alpha[c] + beta[c] * xl
        Lb = alpha[c] + beta[c] * xh
        if max(min(La, Lb), 0.0) > ULT[c, JI[j, c]] + 1e-12:
            return True
    return False


@nb.njit(cache=True, inline="always")
def _step_box(xa, xb, va, vb, w_lo, w_hi, A00, A01, A10, A11, b0, b1, xmin, xmax):
    """The box of next states from the box ``[xa, xb] x [va, vb]`` under a force in
    ``[w_lo, w_hi]`` (exact for the linear step, widened by TAIL_TOL for round-off), its
    position clipped to the window; ``xl > xh`` when it leaves the window."""
    xl = min(A00 * xa, A00 * xb) + min(A01 * va, A01 * vb) + min(b0 * w_lo, b0 * w_hi)
    xh = max(A00 * xa, A00 * xb) + max(A01 * va, A01 * vb) + max(b0 * w_lo, b0 * w_hi)
    vl = min(A10 * xa, A10 * xb) + min(A11 * va, A11 * vb) + min(b1 * w_lo, b1 * w_hi)
    vh = max(A10 * xa, A10 * xb) + max(A11 * va, A11 * vb) + max(b1 * w_lo, b1 * w_hi)
    tol_x = TAIL_TOL * (1.0 + abs(xl) + abs(xh))
    tol_v = TAIL_TOL * (1.0 + abs(vl) + abs(vh))
    return (max(xl - tol_x, xmin - 1e-12), min(xh + tol_x, xmax + 1e-12), vl - tol_v,
            vh + tol_v)


@nb.njit(cache=True, nogil=True)
def build_tail(K, nx, nv, xlo_g, xhi_g, vmax, alpha, beta, signs, BF, BL, SL, NQ, ULT, JI, JL,
               A00, A01, A10, A11, b0, b1, s0, dlo, dhi, qx, qv, rl, rt, quad, r, xmin, xmax,
               pullout, min_dwell, NL, cell_scale):
    """The table ``W`` of :class:`KTail` (module docstring), shape ``(K + 1, nx, nv, NL)``.

    The interval steps do not depend on ``k``: each cell's one-step box and, with a dwell, its
    ``D``-step hold box are computed once (as the cells they meet) and every ``k`` reads them.
    For ``k < D`` the hold is relaxed to one step (fewer constraints: still a lower bound).
    """
    W = np.zeros((K + 1, nx, nv, NL), dtype=np.float32)
    dx = (xhi_g - xlo_g) / nx
    dv = 2.0 * vmax / nv
    v0g = -vmax
    Jn = JI.shape[0]
    nc = JI.shape[1]
    hd = min_dwell if (min_dwell > 1 and K >= min_dwell) else 1
    # single precision, rounded down: (cells x patterns) arrays are the build's memory
    C1 = np.full((nx, nv, Jn), np.inf, dtype=np.float32)  # one-step cost (inf: infeasible)
    I1 = np.zeros((nx, nv, Jn), dtype=np.int32)  # the cells it reaches (_box_index)
    CD = np.full((nx, nv, Jn), np.inf, dtype=np.float32)  # hd-step hold cost
    ID = np.zeros((nx, nv, Jn), dtype=np.int32)
    ulo = np.zeros(Jn)
    uhi = np.zeros(Jn)
    rowok = np.zeros(Jn, dtype=np.bool_)
    for a in range(nx):
        # each cell widened by a hair, so a state read into a neighbouring cell by round-off
        # (in tail_value) is still inside the cell it is read from
        xa = xlo_g + a * dx - 1e-9 * dx
        xb = xlo_g + (a + 1) * dx + 1e-9 * dx
        if cell_scale != 1.0:  # a deliberately broken table (validity tests only)
            xm = 0.5 * (xa + xb)
            xa, xb = xm - cell_scale * (xm - xa), xm + cell_scale * (xb - xm)
        # the chain forces over the row's positions (they depend on x only)
        for j in range(Jn):
            rowok[j] = not (pullout and _pulls_out(j, xa, xb, nc, alpha, beta, ULT, JI))
            ulo[j], uhi[j] = _forces(j, xa, xb, nc, alpha, beta, signs, BF, BL, SL, NQ, JI)
        for b in range(nv):
            va = v0g + b * dv - 1e-9 * dv
            vb = v0g + (b + 1) * dv + 1e-9 * dv
            if cell_scale != 1.0:
                vm = 0.5 * (va + vb)
                va, vb = vm - cell_scale * (vm - va), vm + cell_scale * (vb - vm)
            for j in range(Jn):
                if not rowok[j]:
                    continue
                nxl, nxh, nvl, nvh = _step_box(xa, xb, va, vb, s0 + dlo + ulo[j],
                                               s0 + dhi + uhi[j], A00, A01, A10, A11, b0, b1,
                                               xmin, xmax)
                if nxl > nxh:
                    continue
                if pullout and _pulls_out(j, nxl, nxh, nc, alpha, beta, ULT, JI):
                    continue
                c1 = qx * _dist2(nxl, nxh, r, quad) + qv * _dist2(nvl, nvh, 0.0, quad) \
                    + rl * JL[j]
                C1[a, b, j] = _down32(c1)
                I1[a, b, j] = _box_index(xlo_g, dx, nx, v0g, dv, nv, nxl, nxh, nvl, nvh)
                if hd > 1:
                    # the rest of the hold, the same interval step with the forces bounded
                    # over each box's positions
                    cst = c1 + rl * JL[j] * (hd - 1)
                    ok = True
                    for _ in range(hd - 1):
                        if cell_scale != 1.0:
                            xm = 0.5 * (nxl + nxh)
                            vm = 0.5 * (nvl + nvh)
                            nxl, nxh = xm - cell_scale * (xm - nxl), xm + cell_scale * (nxh - xm)
                            nvl, nvh = vm - cell_scale * (vm - nvl), vm + cell_scale * (nvh - vm)
                        lo, hi = _forces(j, nxl, nxh, nc, alpha, beta, signs, BF, BL, SL, NQ,
                                         JI)
                        yl, yh, ul, uh = _step_box(nxl, nxh, nvl, nvh, s0 + dlo + lo,
                                                   s0 + dhi + hi, A00, A01, A10, A11, b0, b1,
                                                   xmin, xmax)
                        if yl > yh or (pullout and _pulls_out(j, yl, yh, nc, alpha, beta, ULT,
                                                              JI)):
                            ok = False
                            break
                        cst += qx * _dist2(yl, yh, r, quad) + qv * _dist2(ul, uh, 0.0, quad)
                        nxl, nxh, nvl, nvh = yl, yh, ul, uh
                    if ok:
                        CD[a, b, j] = _down32(cst)
                        ID[a, b, j] = _box_index(xlo_g, dx, nx, v0g, dv, nv, nxl, nxh, nvl, nvh)
    m1 = np.empty(NL)
    md = np.empty(NL)
    for k in range(1, K + 1):
        h = hd if k >= hd else 1
        for a in range(nx):
            for b in range(nv):
                m1[:] = np.inf
                md[:] = np.inf
                for j in range(Jn):
                    c1 = np.float64(C1[a, b, j])
                    if c1 == np.inf:
                        continue
                    L = JL[j]
                    val = c1 + _rest(W[k - 1], I1[a, b, j], L)
                    m1[L] = min(m1[L], val)
                    if h > 1:
                        cd = np.float64(CD[a, b, j])
                        if cd == np.inf:
                            continue
                        val = cd + _rest(W[k - h], ID[a, b, j], L)
                    md[L] = min(md[L], val)
                for l in range(NL):
                    best = m1[l]
                    for L in range(NL):
                        best = min(best, md[L] + rt * abs(l - L))
                    W[k, a, b, l] = _down32(best)
    return W

def make_tail(kmodel, ktab, kcost, reference: float, d_lo: float, d_hi: float, steps: int,
              nx: int, nv: int, v_max: float, from_step: int, cell_scale: float = 1.0) -> KTail:
    """Build the :class:`KTail` of one (reference, disturbance interval) (module docstring).

    Parameters
    ----------
    kmodel, ktab, kcost : KModel, KTables, KCost
        The search's bundles (:mod:`~dma_opt.control.mpc._kernels`).
    reference : float
        The constant reference of the tail steps (m).
    d_lo, d_hi : float
        The disturbance interval the table holds for (N).
    steps : int
        ``K``: tables for the last ``1 .. K`` steps.
    nx, nv : int
        Cells in position (over the window) and in velocity (over ``[-v_max, v_max]``).
    v_max : float
        Velocity range of the grid (m/s); outside it the table bounds nothing.
    from_step : int
        The first time step from which the reference is this constant (``KTail.from_step``).
    cell_scale : float
        1 (always, but in the validity tests): the interval steps start from the whole cell.
        Less than 1 shrinks each box towards its centre, a deliberately invalid table that the
        tests must catch.
    """
    m = kmodel
    dt, mass, k, c = float(m.dt), float(m.mass), float(m.stiffness), float(m.damping)
    A00 = 1.0 - dt * dt * k / mass
    A01 = dt * (1.0 - dt * c / mass)
    A10 = -dt * k / mass
    A11 = 1.0 - dt * c / mass
    b0 = dt * dt / mass
    b1 = dt / mass
    s0 = float(m.force) + k * float(m.rest)
    n_levels = int(ktab.JL.max()) + 1
    x_lo = kcost.xmin - 1e-9
    x_hi = kcost.xmax + 1e-9
    W = build_tail(int(steps), int(nx), int(nv), x_lo, x_hi, float(v_max), m.alpha, m.beta,
                   m.sigma, ktab.BF, ktab.BL, ktab.SL, ktab.NQ, ktab.ULT, ktab.JI, ktab.JL,
                   A00, A01, A10, A11, b0, b1, s0, float(d_lo), float(d_hi), float(kcost.qx),
                   float(kcost.qv), float(kcost.rl), float(kcost.rt), bool(kcost.quad),
                   float(reference), float(kcost.xmin), float(kcost.xmax), bool(kcost.pullout),
                   int(kcost.min_dwell), n_levels, float(cell_scale))
    return KTail(W, x_lo, (x_hi - x_lo) / nx, -float(v_max), 2.0 * float(v_max) / nv,
                 int(from_step), True)
