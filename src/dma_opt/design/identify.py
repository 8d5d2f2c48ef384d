r"""Parameter identification: fit lobe stiffnesses and rest lengths to force-length measurements.

The model is the exact chain law (:class:`dma_opt.model.Chain`): the prediction for a point
``(L, pattern or mask)`` is the chain force ``F(L; theta)``.  The parameters ``theta`` are, per
unit ``i``, the lobe stiffness ``k_i`` (or one ``k_{ij}`` per lobe) and the stroke
``t_i = l^o_i - l^a_i``, and the active rest length ``l^a`` (shared, or per unit).  They solve the nonlinear least-squares problem

.. math:: \min_\theta \tfrac12 \sum_n \rho\big((F(L_n; \theta) - F_n)^2\big)

with ``rho`` the identity (``loss = "linear"``) or a robust loss of
:func:`scipy.optimize.least_squares` (``soft_l1``, ``huber``, ``cauchy``, ``arctan``).

The Jacobian is exact: at a point where every unit is taut, the statics ``F = f_i(l_i)`` for all
``i`` and ``sum_i l_i = L`` give, for any parameter ``theta``,

.. math:: \frac{\partial F}{\partial \theta}
          = \frac{\sum_i (\partial f_i / \partial \theta) / K_i}{\sum_i 1 / K_i},\qquad
          \frac{\partial f_i}{\partial k_{ij}} = (l_i - r_{ij})^+,\quad
          \frac{\partial f_i}{\partial r_{ij}} = -k_{ij}\,[l_i > r_{ij}],

``K_i`` the unit's stiffness (sum of its taut lobes) and ``r_{ij}`` the rest length of lobe ``j``
(``l^a_i`` while active, ``l^o_i = l^a_i + t_i`` while inactive; so ``l^a_i`` moves every rest
length of the unit and ``t_i`` only the stops); a slack chain has ``F = 0`` and no gradient.

Uncertainty: with ``J`` the Jacobian at the solution, ``s^2 = sum r^2 / (n - p)`` and
``Cov = s^2 (J^T J)^{-1}``, the interval is ``theta +- t_{n-p}(1 - alpha/2) sqrt(Cov_jj)``
(for a robust loss ``J`` is scipy's loss-weighted Jacobian, an approximation).
Identifiability: the singular values of ``J`` with columns scaled by the parameter values; a
direction with relative singular value below ``1e-8`` is a combination of parameters the data
cannot separate, and is reported with the parameters that dominate it.

Pull-out: beyond a pattern's ultimate length an active motor unit lets go, so the measured force
belongs to another pattern.  With a holding force given, points beyond the fitted pattern's
ultimate length are excluded from the fit and reported (the fit is repeated until the excluded set
is stable), and the largest active-lobe force the kept data carry is reported as a lower bound on
the holding force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dma_opt.errors import InfeasibleError, ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.unit import UnitParams

LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")


@dataclass(frozen=True)
class Measurements:
    """Force-length measurements.

    Parameters
    ----------
    length : ndarray, shape (n,)
        Chain length in m.
    force : ndarray, shape (n,)
        Measured force in N.
    masks : ndarray of bool, shape (n, P, N)
        Which motor units were on at each point (from the pattern's first healthy motor units
        when the data give no mask).
    repeat : ndarray of int, shape (n,)
        Repeat index (0 when absent).
    """

    length: np.ndarray
    force: np.ndarray
    masks: np.ndarray
    repeat: np.ndarray

    def __post_init__(self) -> None:
        n = self.length.shape[0]
        for name in ("force", "repeat"):
            if getattr(self, name).shape != (n,):
                raise ParameterError(f"{name} must have shape ({n},) but has {getattr(self, name).shape}")
        if self.masks.ndim != 3 or self.masks.shape[0] != n:
            raise ParameterError(f"masks must have shape ({n}, P, N) but has {self.masks.shape}")
        if n == 0:
            raise ParameterError("measurements must hold at least one point")

    @property
    def n_points(self) -> int:
        """Number of points."""
        return int(self.length.shape[0])


@dataclass(frozen=True)
class FitSettings:
    """Settings of :func:`fit_parameters`.

    Parameters
    ----------
    per_lobe_stiffness : bool
        Fit one stiffness per lobe (identifiable when the data switch different motor units on)
        instead of one per unit.
    shared_rest_active : bool
        Fit one active rest length for all units (default).  Force-length data of a series chain
        determine only the sum of the units' active rest lengths (moving length from one unit to
        another changes no force), so per-unit values (``False``) are reported as unidentified.
        The stroke ``l^o_i - l^a_i`` is fitted per unit either way (it sets the breakpoints).
    loss : str
        Loss of :func:`scipy.optimize.least_squares` (``linear`` or a robust one).
    f_scale : float
        Residual scale (N) of a robust loss.
    confidence : float
        Level of the confidence intervals.
    exclude_pullout : bool
        Exclude points beyond the fitted ultimate length (needs a finite holding force).
    max_nfev : int
        Largest number of model evaluations.
    """

    per_lobe_stiffness: bool = False
    shared_rest_active: bool = True
    loss: str = "linear"
    f_scale: float = 0.01
    confidence: float = 0.95
    exclude_pullout: bool = True
    max_nfev: int = 200

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise ParameterError(f"loss must be one of {', '.join(LOSSES)} but is {self.loss!r}")
        if not (self.f_scale > 0 and math.isfinite(self.f_scale)):
            raise ParameterError(f"f_scale must be > 0 but is {self.f_scale!r}")
        if not 0 < self.confidence < 1:
            raise ParameterError(f"confidence must lie in (0, 1) but is {self.confidence!r}")
        if self.max_nfev < 1:
            raise ParameterError(f"max_nfev must be >= 1 but is {self.max_nfev!r}")


@dataclass(frozen=True)
class FitResult:
    """The outcome of :func:`fit_parameters`.

    Attributes
    ----------
    units : tuple of UnitParams
        The fitted units (stiffness per lobe when fitted so).
    names : tuple of str
        Parameter names, e.g. ``stiffness[2]`` or ``stiffness[2][4]``, ``rest_active``, ``stroke[0]``.
    values, std, ci_low, ci_high : ndarray
        Estimates, standard errors and confidence bounds (``inf`` width when not identified).
    residuals : ndarray
        Model minus measurement at every point (excluded points included), N.
    used : ndarray of bool
        Points used in the fit (False: beyond pull-out).
    rms : float
        Root mean square residual over the used points.
    sigma : float
        Residual standard deviation estimate ``sqrt(sum r^2 / (n - p))``.
    singular_values : ndarray
        Of the column-scaled Jacobian.
    unidentified : list of str
        Parameter combinations the data cannot separate, in words.
    correlated : list of tuple
        Parameter pairs with ``|correlation| > 0.99``.
    pullout_excluded : int
        Points excluded as beyond pull-out.
    holding_force_lower_bound : float
        Largest active-lobe force carried at a used point (N).
    status : str
        scipy's message.
    nfev : int
        Model evaluations.
    covariance : ndarray
        Parameter covariance (``s^2 (J^T J)^+`` on the identified subspace).
    """

    units: tuple[UnitParams, ...]
    names: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    residuals: np.ndarray
    used: np.ndarray
    rms: float
    sigma: float
    singular_values: np.ndarray
    unidentified: list[str]
    correlated: list[tuple[str, str, float]]
    pullout_excluded: int
    holding_force_lower_bound: float
    status: str
    nfev: int
    covariance: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))

    def chain(self) -> Chain:
        """The fitted chain (exact model)."""
        return Chain(list(self.units))


class _Model:
    """Parameter vector <-> units, exact predictions and the exact Jacobian."""

    def __init__(self, base: list[UnitParams], per_lobe: bool, shared_la: bool) -> None:
        self.base = base
        self.per_lobe = per_lobe
        self.shared_la = shared_la
        names: list[str] = []
        x0: list[float] = []
        for i, u in enumerate(base):
            if per_lobe:
                for j in range(u.n_motor_units):
                    names.append(f"stiffness[{i}][{j}]")
                    x0.append(float(u.k[j]))
            else:
                names.append(f"stiffness[{i}]")
                x0.append(float(np.mean(u.k)))
        if shared_la:
            names.append("rest_active")
            x0.append(float(np.mean([np.mean(u.l_a) for u in base])))
        else:
            for i, u in enumerate(base):
                names.append(f"rest_active[{i}]")
                x0.append(float(np.mean(u.l_a)))
        for i, u in enumerate(base):
            names.append(f"stroke[{i}]")
            x0.append(float(np.mean(u.l_o - u.l_a)))
        self.names = tuple(names)
        self.x0 = np.array(x0)
        self.scale = np.abs(self.x0)
        self.n_k = sum(u.n_motor_units for u in base) if per_lobe else len(base)
        self.n_la = 1 if shared_la else len(base)

    @property
    def n_units(self) -> int:
        return len(self.base)

    def split(self, x: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """Lobe stiffnesses per unit, active rest lengths (P,) and stops (P,)."""
        P = self.n_units
        pos = 0
        ks = []
        for u in self.base:
            n = u.n_motor_units
            if self.per_lobe:
                ks.append(np.asarray(x[pos:pos + n], dtype=float))
                pos += n
            else:
                ks.append(np.full(n, float(x[pos])))
                pos += 1
        la = np.full(P, float(x[pos])) if self.shared_la else np.asarray(x[pos:pos + P], dtype=float)
        pos += self.n_la
        t = np.asarray(x[pos:pos + P], dtype=float)
        return ks, la, la + t

    def units(self, x: np.ndarray) -> list[UnitParams]:
        ks, la, lo = self.split(x)
        out = []
        for i, u in enumerate(self.base):
            k = ks[i]
            out.append(UnitParams(
                n_motor_units=u.n_motor_units,
                stiffness=tuple(float(v) for v in k) if self.per_lobe else float(k[0]),
                rest_active=float(la[i]), rest_inactive=float(lo[i]),
                holding_force=u.holding_force, failed=u.failed,
            ))
        return out

    def predict(self, x: np.ndarray, data: Measurements, groups) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Forces, Jacobian (n, p) and ultimate length of each point's mask.

        ``groups`` is ``(distinct masks (G, P, N), index of each point's mask (n,))``; one batched
        table of the exact model serves every point.
        """
        ks, la, lo = self.split(x)
        chain = Chain(self.units(x))
        distinct, which = groups
        n, p, P = data.n_points, len(self.names), self.n_units
        Nmax = chain.max_motor_units
        tab = chain.table(distinct)
        cols = np.arange(n)
        L = data.length
        F = tab.force(L)[which, cols]
        ult = tab.ultimate_length()[which]
        lu = tab.unit_lengths(L)[which, cols]  # (n, P)
        act = distinct[which]  # (n, P, Nmax)
        kmat = np.zeros((P, Nmax))
        valid = np.zeros((P, Nmax), dtype=bool)
        for i, u in enumerate(self.base):
            kmat[i, : u.n_motor_units] = ks[i]
            valid[i, : u.n_motor_units] = True
        rest = np.where(act, la[None, :, None], lo[None, :, None])  # (n, P, N)
        ext = lu[:, :, None] - rest
        on = (ext > 0) & valid[None]
        Ki = (kmat[None] * on).sum(axis=2)  # (n, P)
        invK = np.where(Ki > 0, 1.0 / np.where(Ki > 0, Ki, 1.0), 0.0)
        inv_sum = invK.sum(axis=1)
        taut = (F > 0) & (inv_sum > 0)
        num = np.zeros((n, p))
        dk = np.where(on, ext, 0.0) * invK[:, :, None]  # (n, P, N): (df_i/dk_ij) / K_i
        nk = self.n_k
        if self.per_lobe:
            pos = 0
            for i, u in enumerate(self.base):
                m = u.n_motor_units
                num[:, pos:pos + m] = dk[:, i, :m]
                pos += m
        else:
            num[:, :P] = dk.sum(axis=2)
        # l^a_i moves every lobe's rest length (df_i/dl^a_i = -K_i), the stroke only the stops
        dla = -Ki * invK
        if self.shared_la:
            num[:, nk] = dla.sum(axis=1)
        else:
            num[:, nk:nk + P] = dla
        dt = -(kmat[None] * on * ~act).sum(axis=2) * invK
        num[:, nk + self.n_la:nk + self.n_la + P] = dt
        J = np.where(taut[:, None], num / np.where(taut, inv_sum, 1.0)[:, None], 0.0)
        return F, J, ult


def _groups(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct masks (G, P, N) and the index of each point's mask."""
    flat = masks.reshape(masks.shape[0], -1)
    distinct, which = np.unique(flat, axis=0, return_inverse=True)
    return distinct.reshape((-1, *masks.shape[1:])), np.asarray(which).ravel()


def fit_parameters(data: Measurements, base: list[UnitParams],
                   settings: FitSettings | None = None) -> FitResult:
    """Fit stiffnesses and rest lengths of a chain to force-length measurements.

    Parameters
    ----------
    data : Measurements
        The points.
    base : list of UnitParams
        The starting point (and the fixed quantities: motor units, holding force, failures).
    settings : FitSettings, optional
        Loss, per-lobe stiffness, confidence level, pull-out exclusion.

    Returns
    -------
    FitResult
        Estimates, intervals, residuals and the identifiability report.

    Raises
    ------
    InfeasibleError
        The fit did not converge (the message says why); no parameters should be written.
    """
    from scipy import optimize, stats

    st = settings or FitSettings()
    P = len(base)
    if data.masks.shape[1] != P:
        raise ParameterError(f"the data have {data.masks.shape[1]} units per pattern but the chain has {P}")
    model = _Model(base, st.per_lobe_stiffness, st.shared_rest_active)
    groups = _groups(data.masks)
    used = np.ones(data.n_points, dtype=bool)
    x = model.x0.copy()
    scale = model.scale
    # rest lengths must stay ordered and positive; stiffness positive
    p = len(model.names)
    lo_b = np.full(p, 1e-9)
    hi_b = np.full(p, np.inf)
    holding_finite = all(np.all(np.isfinite(u.f_hold)) for u in base)
    res = None
    for _round in range(6):
        idx = np.flatnonzero(used)
        sub = Measurements(data.length[idx], data.force[idx], data.masks[idx], data.repeat[idx])
        sub_groups = _groups(sub.masks)

        cache: dict = {}

        def evaluate(z, sub=sub, sub_groups=sub_groups, cache=cache):
            key = z.tobytes()
            if cache.get("key") != key:
                try:
                    F, J, _ = model.predict(z * scale, sub, sub_groups)
                    cache.update(key=key, r=F - sub.force, J=J * scale[None, :])
                except ParameterError:  # a step left the physical domain: a large residual
                    cache.update(key=key, r=np.full(sub.n_points, 1e6), J=np.zeros((sub.n_points, p)))
            return cache

        def fun(z):
            return evaluate(z)["r"]

        def jac(z):
            return evaluate(z)["J"]

        res = optimize.least_squares(fun, x / scale, jac=jac, bounds=(lo_b / scale, hi_b),
                                     loss=st.loss, f_scale=st.f_scale, x_scale="jac",
                                     max_nfev=st.max_nfev, xtol=1e-10, ftol=1e-10, gtol=1e-10,
                                     method="trf")
        if res.status <= 0:
            raise InfeasibleError(f"the fit did not converge: {res.message} "
                                  f"({res.nfev} evaluations); no parameters were written")
        x = res.x * scale
        if not (st.exclude_pullout and holding_finite):
            break
        try:
            _, _, ult = model.predict(x, data, groups)
        except ParameterError as exc:
            raise InfeasibleError(f"the fit did not converge to valid parameters: {exc}") from None
        new_used = data.length <= ult + 1e-12
        if np.array_equal(new_used, used):
            break
        used = new_used
        if not used.any():
            raise InfeasibleError("every point lies beyond the fitted pull-out length: the data "
                                  "cannot be explained with the given holding force")
    assert res is not None
    try:
        units = model.units(x)
    except ParameterError as exc:
        raise InfeasibleError(f"the fit ended at invalid parameters: {exc}; no parameters were written") from None
    F_all, J_all, _ = model.predict(x, data, groups)
    resid = F_all - data.force
    idx = np.flatnonzero(used)
    r = resid[idx]
    J = J_all[idx]
    n = idx.size
    dof = max(n - p, 0)
    sigma = float(np.sqrt(r @ r / dof)) if dof > 0 else float("nan")
    Js = J * model.scale[None, :]
    sv = np.linalg.svd(Js, compute_uv=False) if n else np.zeros(0)
    _, S, Vt = np.linalg.svd(Js, full_matrices=False)
    smax = S[0] if S.size else 0.0
    rel = S / smax if smax > 0 else np.zeros_like(S)
    unident = []
    for q in np.flatnonzero(rel < 1e-8):
        v = Vt[q]
        big = np.argsort(-np.abs(v))
        terms = [f"{v[b]:+.3f} {model.names[b]}" for b in big[:4] if abs(v[b]) > 0.1]
        unident.append("the data do not determine " + " ".join(terms)
                       + f" (relative singular value {rel[q]:.1e})")
    if S.size < p:
        unident.append(f"{p - S.size} parameters more than points")
    # covariance from the pseudo-inverse on the identified subspace
    keep = rel >= 1e-8
    cov_s = (Vt[keep].T / S[keep] ** 2) @ Vt[keep] * (sigma ** 2 if math.isfinite(sigma) else np.nan)
    cov = cov_s * np.outer(model.scale, model.scale)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    # parameters touched by an unidentified direction get infinite intervals
    if (~keep).any():
        touched = np.any(np.abs(Vt[~keep]) > 1e-6, axis=0)
        std = np.where(touched, np.inf, std)
    tq = stats.t.ppf(0.5 + st.confidence / 2, dof) if dof > 0 else np.inf
    half = tq * std
    corr = []
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.sqrt(np.diag(cov))
        cm = cov / np.outer(d, d)
    for a in range(p):
        for b in range(a + 1, p):
            if np.isfinite(cm[a, b]) and abs(cm[a, b]) > 0.99:
                corr.append((model.names[a], model.names[b], float(cm[a, b])))
    # largest active-lobe force carried at a used point
    chain = Chain(units)
    fmax = 0.0
    distinct, which = groups
    for gi in range(distinct.shape[0]):
        g = np.flatnonzero((which == gi) & used)
        mask = distinct[gi]
        if g.size == 0 or not mask.any():
            continue
        lf = chain.table(mask).lobe_forces(data.length[g])[0]  # (m, P, N)
        fmax = max(fmax, float(np.max(np.where(mask[None], lf, 0.0))))
    return FitResult(
        units=tuple(units), names=model.names, values=x, std=std, ci_low=x - half, ci_high=x + half,
        residuals=resid, used=used, rms=float(np.sqrt(np.mean(r * r))) if n else float("nan"),
        sigma=sigma, singular_values=sv, unidentified=unident, correlated=corr,
        pullout_excluded=int((~used).sum()), holding_force_lower_bound=fmax,
        status=str(res.message), nfev=int(res.nfev), covariance=cov,
    )


def synthesize(chain: Chain, patterns: list, lengths: np.ndarray, noise: float = 0.0,
               seed: int = 0, cutoff: bool = True, repeats: int = 1,
               masks: list | None = None) -> Measurements:
    """Force-length data from a known chain: each pattern swept over ``lengths``.

    Parameters
    ----------
    chain : Chain
        The true actuator.
    patterns : list
        Count patterns (or boolean masks when ``masks`` is given as the same list).
    lengths : ndarray
        Sweep lengths (m).
    noise : float
        Standard deviation of Gaussian force noise (N).
    seed : int
        Noise seed.
    cutoff : bool
        Stop each sweep at the pattern's ultimate length (the data stop at pull-out).
    repeats : int
        Sweeps per pattern.
    masks : list, optional
        Boolean masks (P, N) used instead of the counts' first motor units.
    """
    rng = np.random.default_rng(seed)
    Ls, Fs, Ms, Rs = [], [], [], []
    items = masks if masks is not None else patterns
    for it in items:
        m, _ = chain.active_masks(np.asarray(it))
        tab = chain.table(m[0])
        L = np.asarray(lengths, dtype=float)
        if cutoff:
            L = L[L <= tab.ultimate_length()[0]]
        for rep in range(repeats):
            f = tab.force(L)[0] + noise * rng.standard_normal(L.size)
            Ls.append(L)
            Fs.append(f)
            Ms.append(np.repeat(m, L.size, axis=0))
            Rs.append(np.full(L.size, rep))
    return Measurements(np.concatenate(Ls), np.concatenate(Fs), np.concatenate(Ms),
                        np.concatenate(Rs).astype(int))
