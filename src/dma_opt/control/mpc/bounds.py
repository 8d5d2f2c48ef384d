r"""Valid lower bounds on the cost-to-go of the canonical MPC problem, for the exact search.

The search (:mod:`dma_opt.control.mpc.search`) needs, at every node, a lower bound on the best cost
of the remaining ``k`` steps from a state.  This module builds it in three layers.

1. **Per-step convex hull** (:func:`chain_hull`).  For chain ``c`` let
   ``S_c = {(x, f_p(x), \ell_p) : p feasible at x, x_min <= x <= x_max}`` where ``x`` is the mass
   position, ``f_p(x)`` the chain force at its length ``\lambda_c(x)`` and ``\ell_p`` the activation
   level.  Between consecutive breakpoints of every pattern's force law (and every ultimate
   length, where the feasible set changes) each ``f_p`` is affine in ``x``, so ``S_c`` is a union of
   segments whose end points are the points at those grid lengths, and

   .. math:: \operatorname{conv} S_c = \operatorname{conv}\{(g, f_p(g), \ell_p)\},

   over the grid ``g`` and the patterns feasible on the interval.  Its facets
   ``a x + b f + e \ell <= h`` are the tightest convex description of "which force, at which
   length, at what level": they contain the all-off force from below, the largest force without
   pull-out (concavified) from above, and the *price of force* (every newton above the all-off
   force needs active motor units, which cost level and toggle terms).

2. **Tail relaxation** (:class:`TailRelaxation`).  With the pattern replaced by ``(f_c, \ell_c)`` in
   the hull, the remaining ``k`` steps become a linear program (the dynamics are the same linear
   map in every mode):

   .. math::
       V_k(\theta) = \min \sum_{j=0}^{k-1} q_x e^x_j + q_v e^v_j
                     + \sum_c r_{level} \ell_{c,j} + r_{toggle} \tau_{c,j}

   subject to, for ``j = 0..k-1``,
   ``v_{j+1} = v_j + \frac{dt}{m}(s(x_j) + \sum_c \sigma_c f_{c,j} + d - c_d v_j)``,
   ``x_{j+1} = x_j + dt\, v_{j+1}``, ``x_min <= x_{j+1} <= x_max``,
   ``(x_j, f_{c,j}, \ell_{c,j}) \in \operatorname{conv} S_c``,
   ``\tau_{c,j} >= |\ell_{c,j} - \ell_{c,j-1}|`` (toggles are at least the level change),
   ``e^x_j >= \operatorname{dist}(x_{j+1}, [r_{lo}, r_{hi}])`` and ``e^v_j >= |v_{j+1}|`` (``l1``),
   or tangent lines of the squares (``quadratic``).  The parameters
   ``\theta = (x_0, v_0, \ell_{c,-1}, r_{lo}, r_{hi}, d)`` enter only right-hand sides.  Every
   feasible plan is a feasible point of this LP with at most its cost (a reference that varies over
   the tail is replaced by the interval it spans), so ``V_k`` is a valid lower bound; and because
   ``\theta`` enters only right-hand sides, ``V_k`` is convex in ``\theta``.

3. **Offline cuts** (:class:`CutTable`).  An optimal dual ``y`` of the LP at a sample ``\theta_s``
   is dual feasible for every ``\theta`` (the dual feasible set does not depend on right-hand
   sides), so by weak duality

   .. math:: V_k(\theta) >= V_k(\theta_s) + g_s^\top (\theta - \theta_s),\quad
             g_s = \textstyle\sum_r y_r\, \partial b_r / \partial \theta,

   for *every* ``\theta``: a global affine minorant.  Cuts are computed once per controller on a
   grid of samples per remaining-step count ``k`` and evaluated online, for all children at once,
   by the numba kernel.  A small margin (``1e-8 + 1e-7 |V|``) is subtracted from each cut to absorb
   the LP solver's dual feasibility tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dma_opt.control.mpc._highs import quiet_highs
from dma_opt.errors import MissingExtraError, ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import LoadForm
from dma_opt.model.prediction import PredictionModel

from .problem import MPCSettings

__all__ = [
    "ChainHull", "CutTable", "TailRelaxation", "build_cut_table", "chain_hull",
    "default_window_penalty", "plan_cost_bound",
]


@dataclass(frozen=True)
class ChainHull:
    """Facets ``A @ (x, f, level) <= b`` of the convex hull of one chain's (length, force, level).

    Attributes
    ----------
    A : ndarray, shape (n_facets, 3)
        Facet normals over ``(x, f, level)`` with ``x`` the mass position.
    b : ndarray, shape (n_facets,)
        Right-hand sides.
    n_points : int
        Number of distinct points the hull was built from.
    """

    A: np.ndarray
    b: np.ndarray
    n_points: int


def _chain_length_of_x(form: LoadForm, c: int, x: np.ndarray) -> np.ndarray:
    return np.asarray(form.chain_length(c, x), dtype=float)


def _error_pieces(cost: str, lo: float, hi: float, x_min: float, x_max: float):
    """A piecewise-linear under-estimator ``psi`` of the position error to ``[lo, hi]``.

    ``l1``: ``psi = dist(x, [lo, hi])`` (exact, kinks at lo and hi).  ``quadratic``: the maximum of
    tangents of ``dist^2`` (and 0); returns (kink positions, callable).
    """
    if cost == "l1":
        def psi(x):
            return np.maximum(0.0, np.maximum(lo - x, x - hi))
        return np.array([lo, hi]), psi
    span = max(x_max - x_min, 1e-9)
    ts = span * np.array([0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.45,
                          0.65, 0.9, 1.2])

    def psi(x):
        x = np.asarray(x, dtype=float)
        d_hi = x - hi
        d_lo = lo - x
        out = np.zeros_like(x)
        for t in ts:
            out = np.maximum(out, 2 * t * d_hi - t * t)
            out = np.maximum(out, 2 * t * d_lo - t * t)
        return out
    # kinks: where consecutive tangents cross (t_a + t_b)/2 beyond each end, and the zero crossings
    tt = np.concatenate([[0.0], ts])
    mids = 0.5 * (tt[1:] + tt[:-1])
    kinks = np.concatenate([[lo, hi], hi + mids, lo - mids])
    return kinks, psi


def _envelope_points(tab, ult: np.ndarray, levels: np.ndarray, g: np.ndarray,
                     lengths: np.ndarray, chunk: int = 256) -> np.ndarray:
    """The points ``(x, f, level)`` whose convex hull is that of every feasible pattern's.

    At a grid position ``x`` the points of all patterns of one level lie on a segment in ``f``
    (same ``x``, same level), so the least and the largest force among the feasible patterns of
    each level span the same hull as all of them.  Only these two per (position, level) are
    kept, and the forces are evaluated in chunks of positions, so memory stays
    ``O(patterns * chunk)`` instead of ``O(patterns * positions)`` (2,401 ordered patterns of a
    chain with failed units have about 10^4 grid positions).
    """
    lv = np.asarray(levels, dtype=np.int64)
    groups = [(float(v), np.flatnonzero(lv == v)) for v in np.unique(lv)]
    out = []
    for i0 in range(0, len(g), chunk):
        gs, ls = g[i0:i0 + chunk], lengths[i0:i0 + chunk]
        F = tab.force(ls)  # (B, chunk): the same arithmetic as the whole grid at once
        feas = ult[:, None] >= ls[None, :]
        for v, rows in groups:
            fe = feas[rows]
            any_ = fe.any(axis=0)
            if not any_.any():
                continue
            Fr = F[rows]
            lo = np.where(fe, Fr, np.inf).min(axis=0)[any_]
            hi = np.where(fe, Fr, -np.inf).max(axis=0)[any_]
            xs = gs[any_]
            lvl = np.full(xs.shape, v)
            out.append(np.column_stack([xs, lo, lvl]))
            out.append(np.column_stack([xs, hi, lvl]))
    if not out:
        return np.zeros((0, 3))
    return np.vstack(out)


def chain_hull(
    chain: Chain,
    patterns: np.ndarray,
    load,
    c: int,
    x_min: float,
    x_max: float,
    pullout: bool,
    error: tuple[str, float, float] | None = None,
) -> ChainHull:
    """Exact convex hull of ``{(x, f_p(x), level_p)}`` over ``x`` in ``[x_min, x_max]``.

    See the module docstring, layer 1.  ``c`` is the chain's index in the load (its length is
    ``load.chain_lengths(x)[c]``).  Degenerate point sets (one level only, e.g. every motor unit
    failed) fall back to the box ``f_min(x) <= f <= f_max``, ``level == const`` which is also valid.

    With ``error = (cost, lo, hi)`` a fourth coordinate ``e`` is added, the position error
    ``psi(x)`` to the reference interval ``[lo, hi]`` (``l1``: the distance, ``quadratic``: a
    piecewise-linear under-estimator of its square), and the hull is closed upwards in ``e``
    (facets bounding ``e`` from above are dropped): ``conv(S) + R_+ e``.  Any point with a real
    error ``e >= psi(x)`` lies in it, and since the error is convex in ``x`` the hull no longer
    mixes far-apart lengths for free: this is what makes the relaxation tight near the reference.
    """
    from scipy.spatial import ConvexHull, QhullError

    tab = chain.table(patterns)
    ult = tab.ultimate_length() if pullout else np.full(len(patterns), np.inf)
    bl = tab.breaks_length
    # grid of mass positions where some force law bends or the feasible set changes
    cand_len = np.concatenate([bl[np.isfinite(bl)].ravel(), ult[np.isfinite(ult)]])
    form = load.form
    cand_x = form.position_of(c, cand_len)
    extra = [x_min, x_max]
    psi = None
    if error is not None:
        kinks, psi = _error_pieces(error[0], error[1], error[2], x_min, x_max)
        extra = np.concatenate([extra, kinks])
    g = np.unique(np.concatenate([cand_x, extra]))
    g = g[(g >= x_min) & (g <= x_max)]
    lengths = np.maximum(_chain_length_of_x(form, c, g), 0.0)
    pts = _envelope_points(tab, ult, patterns.sum(axis=1), g, lengths)
    if psi is not None:
        pts = np.column_stack([pts, psi(pts[:, 0])])
    pts = np.unique(pts, axis=0)
    if psi is not None:
        return _upward_hull(pts)
    if len(pts) == 0:
        raise ParameterError(
            f"chain {c}: no pattern is feasible anywhere in [x_min, x_max] = [{x_min}, {x_max}]"
        )
    scale = np.array(
        [1.0 / max(x_max - x_min, 1e-9), 1.0 / max(np.ptp(pts[:, 1]), 1e-9),
         1.0 / max(np.ptp(pts[:, 2]), 1.0)]
    )
    try:
        h = ConvexHull(pts * scale)
        A = h.equations[:, :3] * scale
        b = -h.equations[:, 3]
        # normalise rows; relax by a hair for round-off (valid: a larger set)
        nrm = np.linalg.norm(A, axis=1)
        A = A / nrm[:, None]
        b = b / nrm
        b = b + 1e-12 * (1.0 + np.abs(b))
    except (QhullError, ValueError):
        fmin = float(pts[:, 1].min())
        fmax = float(pts[:, 1].max())
        lmin = float(pts[:, 2].min())
        lmax = float(pts[:, 2].max())
        A = np.array([[0, -1.0, 0], [0, 1.0, 0], [0, 0, -1.0], [0, 0, 1.0]])
        b = np.array([-fmin, fmax, -lmin, lmax]) + 1e-12
    return ChainHull(A=A, b=b, n_points=len(pts))


def _upward_hull(pts: np.ndarray) -> ChainHull:
    """Facets of ``conv(pts) + R_+ e_last`` (4-D), by hulling the points and their lifts."""
    from scipy.spatial import ConvexHull, QhullError

    span = np.ptp(pts, axis=0)
    lift = pts.copy()
    lift[:, -1] += max(10.0 * span[-1], 1.0)
    both = np.vstack([pts, lift])
    scale = 1.0 / np.maximum(np.ptp(both, axis=0), 1e-9)
    try:
        h = ConvexHull(both * scale)
    except (QhullError, ValueError):
        # degenerate (e.g. a single level): keep only the trivially valid e >= 0
        A = np.zeros((1, pts.shape[1]))
        A[0, -1] = -1.0
        return ChainHull(A=A, b=np.array([1e-12]), n_points=len(pts))
    A = h.equations[:, :-1] * scale
    b = -h.equations[:, -1]
    nrm = np.linalg.norm(A, axis=1)
    A = A / nrm[:, None]
    b = b / nrm
    keep = A[:, -1] <= 1e-9  # drop the lid (facets bounding e from above)
    A, b = A[keep], b[keep]
    A[:, -1] = np.minimum(A[:, -1], 0.0)
    b = b + 1e-12 * (1.0 + np.abs(b))
    return ChainHull(A=A, b=b, n_points=len(pts))


class TailRelaxation:
    """The LP relaxation ``V_k(theta)`` of the remaining ``k`` steps (module docstring, layer 2).

    Parameters
    ----------
    model : PredictionModel
        Prediction model (chains, load, dt); the disturbance ``d`` is a parameter of ``theta``.
    settings : MPCSettings
        Weights, bounds, cost form.
    hulls : sequence of ChainHull
        One per chain.
    k : int
        Number of remaining steps (>= 1).

    Notes
    -----
    ``theta = (x0, v0, level_prev_0, ..., level_prev_{nc-1}, r_lo, r_hi, d)``.
    """

    def __init__(
        self, model: PredictionModel, settings: MPCSettings, hulls, k: int, aug_hulls=None,
        window_penalty: float | None = None,
    ) -> None:
        try:
            import highspy
        except ImportError as exc:  # pragma: no cover - highspy is a core dependency
            raise MissingExtraError("highspy", "core", "the MPC search bounds") from exc
        if k < 1:
            raise ParameterError(f"k must be >= 1 but is {k}")
        self.k = k
        form = model.form
        nc = len(model.chains)
        self.nc = nc
        self.n_theta = 2 + nc + 3
        m = form.mass
        dt = model.dt
        ks = float(form.stiffness)
        s0 = float(form.spring_offset)  # s(x) = s0 - ks x
        cd = float(form.damping)
        signs = form.sigma
        s = settings
        quad = s.cost == "quadratic"
        rho = default_window_penalty(settings) if window_penalty is None else float(window_penalty)
        if not rho >= 0:
            raise ParameterError(f"window_penalty must be >= 0 but is {window_penalty!r}")
        self.window_penalty = rho
        # column layout per step j: f_c, l_c, x, v, ex, ev, tau_c, then the elastic window:
        # z (the position clipped into [x_min, x_max], where the hulls are evaluated) and
        # ep, em >= 0 with z = x + ep - em, priced rho each
        per = 2 * nc + 2 + 2 + nc + 3
        ncol = per * k

        def col(j: int, name: str, c: int = 0) -> int:
            base = per * j
            if name == "f":
                return base + c
            if name == "l":
                return base + nc + c
            off = {"x": 2 * nc, "v": 2 * nc + 1, "ex": 2 * nc + 2, "ev": 2 * nc + 3}
            if name in off:
                return base + off[name]
            if name in ("z", "ep", "em"):
                return base + 3 * nc + 4 + ("z", "ep", "em").index(name)
            return base + 2 * nc + 4 + c  # tau

        cost = np.zeros(ncol)
        lo = np.full(ncol, -np.inf)
        hi = np.full(ncol, np.inf)
        for j in range(k):
            cost[col(j, "ex")] = s.q_x
            cost[col(j, "ev")] = s.q_v
            lo[col(j, "ex")] = 0.0
            lo[col(j, "ev")] = 0.0
            lo[col(j, "z")] = s.x_min
            hi[col(j, "z")] = s.x_max
            for name in ("ep", "em"):
                lo[col(j, name)] = 0.0
                cost[col(j, name)] = rho
            for c in range(nc):
                cost[col(j, "l", c)] = s.r_level
                cost[col(j, "tau", c)] = s.r_toggle
                lo[col(j, "l", c)] = 0.0
                lo[col(j, "tau", c)] = 0.0
                lo[col(j, "f", c)] = 0.0
        rows_i: list[int] = []
        rows_j: list[int] = []
        rows_v: list[float] = []
        rlo: list[float] = []
        rhi: list[float] = []
        G: list[np.ndarray] = []  # d(rhs)/d(theta) per row
        nth = self.n_theta
        TX, TV = 0, 1
        TL = 2
        TRLO, TRHI, TD = 2 + nc, 3 + nc, 4 + nc

        def add(coefs: dict[int, float], lo_: float, hi_: float, g: np.ndarray | None = None) -> None:
            r = len(rlo)
            for cc, vv in coefs.items():
                if vv != 0.0:
                    rows_i.append(r)
                    rows_j.append(cc)
                    rows_v.append(vv)
            rlo.append(lo_)
            rhi.append(hi_)
            G.append(np.zeros(nth) if g is None else g)

        def gvec(**kw: float) -> np.ndarray:
            g = np.zeros(nth)
            for key, val in kw.items():
                idx = {"x": TX, "v": TV, "rlo": TRLO, "rhi": TRHI, "d": TD}.get(key)
                if idx is None:  # l0, l1
                    idx = TL + int(key[1:])
                g[idx] += val
            return g

        a = dt / m
        vtangents = np.array([0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4, 0.8])
        xtangents = np.array([0.0002, 0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015,
                              0.02, 0.03])
        for j in range(k):
            # dynamics: v_{j+1} - (1 - a cd) v_j + a ks x_j - a sum_c sigma_c f_c = a (s0 + d)
            coefs = {col(j, "v"): 1.0}
            for c in range(nc):
                coefs[col(j, "f", c)] = -a * signs[c]
            g = gvec(d=a)
            rhs = a * s0
            if j == 0:
                g = g + gvec(v=1.0 - a * cd, x=-a * ks)
            else:
                coefs[col(j - 1, "v")] = -(1.0 - a * cd)
                coefs[col(j - 1, "x")] = a * ks
            add(coefs, rhs, rhs, g)
            # x_{j+1} - x_j - dt v_{j+1} = 0
            coefs = {col(j, "x"): 1.0, col(j, "v"): -dt}
            g = None
            if j == 0:
                g = gvec(x=1.0)
            else:
                coefs[col(j - 1, "x")] = -1.0
            add(coefs, 0.0, 0.0, g)
            # hull of each chain at the length x_j (for j >= 1 the hull with the position error
            # of x_j, priced through ex_{j-1}, when given)
            for c, hull in enumerate(hulls):
                if j >= 1 and aug_hulls is not None:
                    for (ax, af, al, ae), bb in zip(aug_hulls[c].A, aug_hulls[c].b, strict=True):
                        coefs = {col(j, "f", c): af, col(j, "l", c): al,
                                 col(j - 1, "z"): ax, col(j - 1, "ex"): ae}
                        add(coefs, -np.inf, bb, None)
                for (ax, af, al), bb in zip(hull.A, hull.b, strict=True):
                    coefs = {col(j, "f", c): af, col(j, "l", c): al}
                    g = None
                    if j == 0:
                        g = gvec(x=-ax)
                    else:
                        coefs[col(j - 1, "z")] = ax
                    add(coefs, -np.inf, bb, g)
                # toggles: tau >= +-(l_j - l_{j-1})
                for sgn in (1.0, -1.0):
                    coefs = {col(j, "tau", c): 1.0, col(j, "l", c): -sgn}
                    g = None
                    if j == 0:
                        g = gvec(**{f"l{c}": -sgn})
                    else:
                        coefs[col(j - 1, "l", c)] = sgn
                    add(coefs, 0.0, np.inf, g)
            # the elastic window: z_j - x_j - ep_j + em_j = 0
            add({col(j, "z"): 1.0, col(j, "x"): -1.0, col(j, "ep"): -1.0, col(j, "em"): 1.0},
                0.0, 0.0, None)
            # position error to the reference interval [r_lo, r_hi]
            if not quad:
                add({col(j, "ex"): 1.0, col(j, "x"): -1.0}, 0.0, np.inf, gvec(rhi=-1.0))
                add({col(j, "ex"): 1.0, col(j, "x"): 1.0}, 0.0, np.inf, gvec(rlo=1.0))
                add({col(j, "ev"): 1.0, col(j, "v"): -1.0}, 0.0, np.inf)
                add({col(j, "ev"): 1.0, col(j, "v"): 1.0}, 0.0, np.inf)
            else:
                # e >= 2 t (x - r_hi) - t^2 and e >= 2 t (r_lo - x) - t^2 (tangents of dist^2)
                for t in xtangents:
                    add({col(j, "ex"): 1.0, col(j, "x"): -2 * t}, -t * t, np.inf, gvec(rhi=-2 * t))
                    add({col(j, "ex"): 1.0, col(j, "x"): 2 * t}, -t * t, np.inf, gvec(rlo=2 * t))
                for t in vtangents:
                    add({col(j, "ev"): 1.0, col(j, "v"): -2 * t}, -t * t, np.inf)
                    add({col(j, "ev"): 1.0, col(j, "v"): 2 * t}, -t * t, np.inf)
        import scipy.sparse as sp

        nrow = len(rlo)
        Acsc = sp.csc_matrix((rows_v, (rows_i, rows_j)), shape=(nrow, ncol))
        self._rlo0 = np.array(rlo)
        self._rhi0 = np.array(rhi)
        self._G = np.array(G)
        self._param_rows = np.flatnonzero(np.any(self._G != 0.0, axis=1)).astype(np.int32)
        h = quiet_highs()
        h.setOptionValue("presolve", "off")
        h.passModel(
            int(ncol), int(nrow), int(Acsc.nnz), 1, 1, 0.0,
            cost, lo, hi, self._rlo0, self._rhi0,
            Acsc.indptr.astype(np.int32), Acsc.indices.astype(np.int32), Acsc.data.astype(float),
            np.zeros(ncol, dtype=np.int32),
        )
        self._h = h
        self._highspy = highspy

    def value(self, theta: np.ndarray) -> tuple[float, np.ndarray | None]:
        """``(V_k(theta), subgradient)``; ``(inf, None)`` if the relaxation is infeasible."""
        th = np.asarray(theta, dtype=float)
        if th.shape != (self.n_theta,):
            raise ParameterError(f"theta must have shape ({self.n_theta},) but has {th.shape}")
        shift = self._G[self._param_rows] @ th
        lo = self._rlo0[self._param_rows] + shift
        hi = self._rhi0[self._param_rows] + shift
        h = self._h
        h.changeRowsBounds(len(self._param_rows), self._param_rows, lo, hi)
        h.run()
        st = h.getModelStatus()
        if st != self._highspy.HighsModelStatus.kOptimal:
            return np.inf, None
        val = float(h.getInfo().objective_function_value)
        y = np.asarray(h.getSolution().row_dual)
        grad = self._G.T @ y
        return val, grad


@dataclass(frozen=True)
class CutTable:
    """Affine minorants of ``V_k`` on a sample grid, for ``k = 1 .. horizon-1``.

    Attributes
    ----------
    x_grid, v_grid, l_grid : ndarray
        Sample coordinates (position, velocity, previous level per chain).
    grad : ndarray, shape (K, n_samples, n_theta)
        Cut slopes; row ``k-1`` for ``k`` remaining steps.
    const : ndarray, shape (K, n_samples)
        Cut intercepts (margin already subtracted); ``-inf`` where the sample LP was infeasible.
    n_chains : int
        Number of chains (previous levels in ``theta``).
    n_lp : int
        Number of LPs solved to build the table.
    interval : tuple of float or None
        Reference interval ``[lo, hi]`` of the position-error hull the cuts were built with: they
        are valid only for tails whose references lie in it.  None: valid for any reference.
    build_time_s : float
        Wall-clock time spent building the table.
    complete : bool
        False when the build stopped at its time limit (:func:`dma_opt.budget.build_limit`):
        the samples and depths it did not reach have no cut (``const = -inf``), which is still
        a valid, weaker bound.  Such a table is never cached.
    """

    x_grid: np.ndarray
    v_grid: np.ndarray
    l_grid: np.ndarray
    grad: np.ndarray
    const: np.ndarray
    n_chains: int
    n_lp: int
    interval: tuple[float, float] | None = None
    build_time_s: float = 0.0
    complete: bool = True

    def evaluate(self, k: int, theta: np.ndarray) -> float:
        """``max_s`` of the cuts of ``V_k`` at ``theta`` (a valid lower bound; 0 for k = 0)."""
        if k == 0:
            return 0.0
        vals = self.const[k - 1] + self.grad[k - 1] @ np.asarray(theta, dtype=float)
        return float(max(0.0, np.max(vals)))


def default_window_penalty(settings: MPCSettings) -> float:
    r"""Price ``rho`` per metre of the elastic window in the tail relaxation: ``1e5 max(q_x, 1)``.

    Any ``rho >= 0`` keeps the relaxation valid (a feasible plan has ``z = x``, no slack); a
    large one makes the bound of a state the window cannot hold exceed the cost of every
    feasible plan (:func:`plan_cost_bound`), so the search proves infeasibility at once.

    Parameters
    ----------
    settings : MPCSettings
        The problem settings (``q_x`` sets the scale).
    """
    return 1e5 * max(float(settings.q_x), 1.0)


def plan_cost_bound(settings: MPCSettings, dt: float, x0: float, v0: float,
                    reference: np.ndarray, max_level: int, max_toggles: int,
                    max_accel: float = np.inf, damping_rate: float = 0.0) -> float:
    r"""An upper bound on the cost of every feasible plan (the search's cutoff without incumbent).

    A feasible plan keeps ``x_t`` in ``[x_min, x_max]`` for t = 1..T, and the step
    ``x_t = x_{t-1} + dt v_t`` gives ``|v_t| = |x_t - x_{t-1}| / dt``; the acceleration is at
    most ``a = max_accel + damping_rate |v|`` in magnitude.  So per step

    .. math:: e^x_t \le \max(x_{max} - r_t, r_t - x_{min}),\qquad
              |v_t| \le b_t = \min\big(w_t / dt,\ b_{t-1} + dt\,(a_{max} + c\, b_{t-1})\big),

    ``b_0 = |v_0|``, ``w_1 = max(x_max, x_0) - min(x_min, x_0)``, ``w_t = x_max - x_min``; the
    level is at most ``max_level`` and the toggles at most ``max_toggles``.  The bound is the sum
    over steps of ``q_x e + q_v b`` (squares for ``quadratic``) plus ``r_level max_level +
    r_toggle max_toggles``, times ``1 + 1e-9`` plus 1e-9 (round-off).  A node whose lower bound
    reaches it has no feasible completion.

    Parameters
    ----------
    settings : MPCSettings
        Weights, bounds and cost form.
    dt : float
        Step of the prediction model (s).
    x0, v0 : float
        Current state (m, m/s).
    reference : ndarray, shape (T,)
        Position reference per step.
    max_level, max_toggles : int
        Largest joint level and largest number of toggles between two candidate patterns
        (or from the previous one).
    max_accel : float
        Largest ``|f_0 + k (x_r - x) + sum_c sigma_c F_c + d| / m`` over the window and the
        patterns (m/s^2; ``inf``: only the window bounds the velocity).
    damping_rate : float
        ``c / m`` (1/s).
    """
    s = settings
    ref = np.asarray(reference, dtype=float)
    T = len(ref)
    ex = np.maximum(s.x_max - ref, ref - s.x_min)
    ev = np.empty(T)
    b = abs(float(v0))
    for t in range(T):
        w = (max(s.x_max, x0) - min(s.x_min, x0)) if t == 0 else (s.x_max - s.x_min)
        b = min(w / dt, b + dt * (max_accel + damping_rate * b))
        ev[t] = b
    if s.cost == "quadratic":
        ex, ev = ex * ex, ev * ev
    total = float(np.sum(s.q_x * ex + s.q_v * ev)) + T * (
        s.r_level * max_level + s.r_toggle * max_toggles)
    return total * (1.0 + 1e-9) + 1e-9


def velocity_span(model: PredictionModel, settings: MPCSettings) -> float:
    """A velocity scale for the sample grid: ``sqrt(2 a_max (x_max - x_min))``."""
    form = model.form
    span = settings.x_max - settings.x_min
    fmax = 0.0
    xs = np.linspace(settings.x_min, settings.x_max, 9)
    for c, chain in enumerate(model.chains):
        lengths = np.maximum(_chain_length_of_x(form, c, xs), 0.0)
        fmax += float(np.max(chain.table(np.array([chain.n_healthy])).force(lengths)))
    fmax += float(np.max(np.abs(form.spring_force(xs))))
    return float(np.sqrt(2.0 * fmax / form.mass * span)) + 1e-3


def _position_grid(settings: MPCSettings, nx: int, interval) -> np.ndarray:
    """Sample positions, denser near the reference (where closed loops spend their time)."""
    lo, hi = settings.x_min, settings.x_max
    r = settings.reference if interval is None else 0.5 * (interval[0] + interval[1])
    r = min(max(r, lo), hi)
    u = np.linspace(-1.0, 1.0, nx)
    w = np.sign(u) * np.abs(u) ** 1.6
    xg = np.where(w < 0, r + w * (r - lo), r + w * (hi - r))
    xg[0], xg[-1] = lo, hi
    return np.unique(xg)


def build_cut_table(
    model: PredictionModel,
    settings: MPCSettings,
    hulls,
    patterns,
    grid: tuple[int, int, int] = (13, 21, 5),
    horizon: int | None = None,
    interval: tuple[float, float] | None = None,
) -> CutTable:
    """Solve the tail LP on a grid of samples for every ``k = 1 .. horizon-1`` and keep the cuts.

    The grid is uniform in position, denser near zero velocity (``v = v_max u |u|`` for uniform
    ``u`` in [-1, 1]) and uniform in the previous level of each chain, at ``r_lo = r_hi =
    settings.reference`` and ``d = 0``.  Cuts stay valid at every other parameter.

    With ``interval = (lo, hi)`` every step after the first also uses the hull with the position
    error to ``[lo, hi]`` (:func:`chain_hull` with ``error``), which is much tighter near the
    reference; such cuts are valid only for tails whose references lie in ``[lo, hi]``.

    Inside :func:`dma_opt.budget.build_limit` (the command line's solve time limit) the build
    stops once the limit has passed and returns what it has (``complete=False``, with a
    ``RuntimeWarning``): the samples and depths not reached keep ``const = -inf``, no cut, which
    is a valid and weaker bound.
    """
    import time as _time

    t_build = _time.perf_counter()
    aug = None
    if interval is not None:
        lo_r, hi_r = float(interval[0]), float(interval[1])
        if not lo_r <= hi_r:
            raise ParameterError(f"interval must have lo <= hi but is {interval}")
        aug = [
            chain_hull(ch, p, model.load, c, settings.x_min, settings.x_max, settings.pullout,
                       error=(settings.cost, lo_r, hi_r))
            for c, (ch, p) in enumerate(zip(model.chains, patterns, strict=True))
        ]
    T = settings.horizon if horizon is None else horizon
    nc = len(model.chains)
    nx, nv, nl = grid
    if nx < 2 or nv < 2 or nl < 1:
        raise ParameterError(f"grid must be at least (2, 2, 1) but is {grid}")
    xg = _position_grid(settings, nx, interval)
    vmax = velocity_span(model, settings)
    u = np.linspace(-1.0, 1.0, nv)
    vg = vmax * u * np.abs(u)
    max_levels = [int(p.sum(axis=1).max()) for p in patterns]
    lmax = int(max(max_levels)) if len(max_levels) else 0
    lg = np.unique(np.round(np.linspace(0, lmax, nl))).astype(float) if lmax > 0 else np.zeros(1)
    nlg = len(lg)
    n_s = nx * nv * nlg**nc
    n_theta = 2 + nc + 3
    K = max(T - 1, 0)
    grad = np.zeros((K, n_s, n_theta))
    const = np.full((K, n_s), -np.inf)
    n_lp = 0
    ref_lo = settings.reference if interval is None else float(interval[0])
    ref_hi = settings.reference if interval is None else float(interval[1])
    d = 0.0  # the cuts are affine in d: valid for every disturbance
    from dma_opt.budget import build_time_over
    from dma_opt.progress import progress

    stopped = None
    with progress(K * n_s, "MPC cut tables (built once, then cached)", unit="LP") as bar:
        for k in range(1, T):
            if stopped is not None:
                break
            lp = TailRelaxation(model, settings, hulls, k, aug_hulls=aug)
            s_idx = 0
            for ix in range(nx):
                if stopped is not None:
                    break
                for iv in range(nv):
                    for il in np.ndindex(*([nlg] * nc)):
                        theta = np.concatenate([[xg[ix], vg[iv]], lg[list(il)],
                                                [ref_lo, ref_hi, d]])
                        val, g = lp.value(theta)
                        n_lp += 1
                        if g is not None and np.all(np.isfinite(g)):
                            grad[k - 1, s_idx] = g
                            const[k - 1, s_idx] = val - g @ theta - (1e-8 + 1e-7 * abs(val))
                        s_idx += 1
                    bar.update(nlg**nc)
                    stopped = build_time_over(_time.perf_counter() - t_build)
                    if stopped is not None:
                        break
    if stopped is not None:
        import warnings

        warnings.warn(
            f"the exact search's cut tables stopped at the build time limit of "
            f"{stopped.seconds:g} s after {n_lp} of {K * n_s} tail LPs ({n_lp // n_s} of {K} "
            "depths complete): the solve stays exact but prunes less, and the table is not "
            f"cached; {stopped.how}", RuntimeWarning, stacklevel=2)
    return CutTable(x_grid=xg, v_grid=vg, l_grid=lg, grad=grad, const=const, n_chains=nc,
                    n_lp=n_lp, interval=None if interval is None else (ref_lo, ref_hi),
                    build_time_s=_time.perf_counter() - t_build, complete=stopped is None)
