r"""Solver-neutral mixed-integer programs for the canonical MPC problem (``docs/mpc.md``).

:class:`MIPFormulation` writes the problem defined by :func:`dma_opt.control.mpc.problem.evaluate_plan`
once, as a sparse mixed-integer program whose *structure* is fixed for a controller and whose
*data* (current state, disturbance, previous pattern, dwell state, reference) enters only through
bounds that are affine in a data vector :math:`\theta`:

.. math::
    \min_{w}\; c^\top w + \textstyle\sum_j q_j w_j^2 \quad\text{s.t.}\quad
    \ell_0 + G_\ell \theta \le A w \le u_0 + G_u \theta,\quad
    b^{lo}_0 + H_\ell\theta \le w \le b^{hi}_0 + H_u\theta,\quad w_j \in \mathbb{Z}\ (j \in I).

A backend (HiGHS, SCIP, cvxpy) passes the program to its solver once and, per step, only changes
the bounds (:meth:`MIPFormulation.bounds`).  Three formulations of the pattern choice are built:
``"hull"`` (disaggregated convex hull per unit), ``"bigm"`` (big-M with computed bounds) and
``"log"`` (logarithmic binary encoding of the hull's one-hot choice, Vielma & Nemhauser).

Notation
--------
Steps ``t = 0..T-1`` (forces at the start of each step), states ``t = 0..T``; chain ``c`` with
length :math:`\lambda_c(x) = \alpha_c + \beta_c x` (``x`` for a return spring, ``D - x`` for chain B
of the antagonistic pair) and sign :math:`\sigma_c`; unit ``i`` of chain ``c`` with ``n_i`` healthy
motor units (failed ones can never be counted).

**The unit law.**  With ``m`` of its healthy motor units active, unit ``i`` has lobes of rest
lengths :math:`r_j \in \{\ell^a_j, \ell^o_j\}`; its force :math:`f_{i,m}(l) = \sum_j k_j
\max(0, l - r_j)` is convex piecewise linear with distinct sorted rest lengths
:math:`\rho_1 < \dots < \rho_S`, breakpoint forces :math:`\varphi_s = f_{i,m}(\rho_s)` and
stiffness :math:`K_s = \sum_{r_j \le \rho_s} k_j` right of :math:`\rho_s`.  The *options* of a unit
are the pairs :math:`k = (m, s)`: the slack option :math:`s = 0` (force 0, length at most
:math:`\rho_1`) and the taut segments :math:`s = 1..S`:

.. math:: \varphi_s \le F \le \bar\varphi_s,\qquad l = \rho_s + (F - \varphi_s)/K_s,

:math:`\bar\varphi_s = \varphi_{s+1}` (last segment: the global force bound :math:`F^{max}_c`).  In a
series chain all units carry the chain force :math:`F_{t,c}` and their lengths add up to
:math:`\lambda_c(x_t)`; as every :math:`f_{i,m}` is strictly increasing where taut, this fixes
:math:`F_{t,c} = F_c(\lambda_c(x_t); p_{t,c})` exactly.

**Convex hull per unit (``hull``).**  One-hot :math:`z_{t,c,i,k} \in \{0,1\}`,
:math:`\sum_k z_{t,c,i,k} = 1`, with disaggregated forces :math:`F_{t,c,i,k}` and slack lengths
:math:`l^0_{t,c,i}` (Balas):

.. math::
    \varphi_s z_k \le F_k \le \bar\varphi_s z_k,\quad
    l_k = \rho_s z_k + (F_k - \varphi_s z_k)/K_s,\quad
    \ell^{lo}_c z_0 \le l^0 \le \rho_1 z_0,\\
    \textstyle\sum_k F_{t,c,i,k} = F_{t,c}\ \forall i,\qquad
    \sum_i \sum_k l_{t,c,i,k} = \lambda_c(x_t),\qquad
    p_{t,c,i} = \sum_k m_k z_{t,c,i,k}.

For each unit this is the convex hull of the union of its segments (the LP relaxation is ideal per
unit); only the coupling through the common force and the length sum is relaxed.

**Big-M (``bigm``).**  Aggregated unit lengths :math:`l_{t,c,i} \in [\ell^{lo}_c, \ell^{hi}_c]` and
the chain force :math:`F_{t,c} \in [0, F^{max}_c]`, the same one-hot :math:`z`:

.. math::
    F \ge \varphi_s z_k,\quad F + (F^{max} - \bar\varphi_s) z_k \le F^{max},\quad
    M^-_k (1 - z_k) \le l_i - \rho_s - (F - \varphi_s)/K_s \le M^+_k (1 - z_k),

with the tight constants :math:`M^+_k = \ell^{hi} - \rho_s + \varphi_s/K_s`,
:math:`M^-_k = \ell^{lo} - \rho_s - (F^{max} - \varphi_s)/K_s` (the extreme values of the left-hand
side over the variable box); slack option: :math:`F \le F^{max}(1 - z_0)`,
:math:`l_i \le \rho_1 + (\ell^{hi} - \rho_1)(1 - z_0)`.  The box comes from the position bounds
(``x_min..x_max`` for t >= 1, a margin around them for the measured ``x_0``) and
:math:`F^{max}_c`, the force of chain ``c`` with every healthy motor unit active at its longest length.

**Logarithmic (``log``).**  The hull with continuous :math:`z_k \in [0, 1]` and
:math:`\lceil \log_2 K \rceil` binaries :math:`b_j` per unit and step (Vielma & Nemhauser 2011, SOS1
with an injective binary code :math:`\kappa(k)`):

.. math:: \textstyle\sum_{k: \kappa_j(k) = 1} z_k \le b_j,\qquad \sum_{k: \kappa_j(k) = 0} z_k \le 1 - b_j,

so that for binary :math:`b` only the option coded :math:`b` can be positive (and equals 1).

**Symmetry breaking.**  For a chain of identical units with no failed motor unit the force law
depends only on the multiset of counts, so the counts are ordered, :math:`p_{t,c,1} \ge p_{t,c,2}
\ge \dots`; then the reference's sorted toggle count is the plain L1 distance.  Heterogeneous chains
(or chains with failed motor units) are not ordered and the counts are compared in place.

**Toggles, level, dwell.**  :math:`d_{t,c,i} \ge \pm(p_{t,c,i} - p_{t-1,c,i})` with :math:`p_{-1}`
the pattern applied now (sorted for identical chains); level cap
:math:`\sum_i p_{t,c,i} \le` ``max_level``.  Minimum dwell ``D``: change indicators
:math:`\delta_t \in \{0, 1\}` with :math:`\sum_{c,i} d_{t,c,i} \le (\sum_c\sum_i n_i)\, \delta_t`,
:math:`\delta_t + \delta_{t'} \le 1` for :math:`0 < t - t' < D`, and :math:`\delta_t = 0` for
:math:`t < D - h` (``h = held``: steps the current pattern has already been applied), which is
exactly the run-length rule of :func:`evaluate_plan`.

**Pull-out.**  ``max(λ_c(x_t), λ_c(x_{t+1})) <= ult_c(p_t)``.  The ultimate length is
:math:`L_c(F^{ult}(p))` with :math:`F^{ult}(p) = \min_{i: m_i > 0} f^{max}_{i}(m_i)`,
:math:`f^{max}_i(m)` the unit force at which an active lobe reaches its holding force.  Written with
a second, force-parameterised copy of the units sharing the count choice
:math:`y_{t,c,i,m} = \sum_s z_{t,c,i,(m,s)}`: a force :math:`G_{t,c} = \sum_m G_{t,c,i,m}` for
every ``i`` with :math:`0 \le G_{i,m} \le \min(f^{max}_i(m), G^{max}) y_{i,m}` and unit lengths under
the concave inverse laws, :math:`u_{i,m} \le \rho_s y_{i,m} + (G_{i,m} - \varphi_s y_{i,m})/K_s` for
every segment (the perspective of the hypograph of :math:`g_{i,m}`), and then

.. math:: \lambda_c(x_t) \le \textstyle\sum_i\sum_m u_{t,c,i,m},\qquad
          \lambda_c(x_{t+1}) \le \textstyle\sum_i\sum_m u_{t,c,i,m}.

The segments of the first copy are also cut at :math:`f^{max}_i(m)` (:math:`F_k \le f^{max} z_k`), a
valid tightening.  In ``bigm`` the second copy is aggregated with big-M constants like the first.

**Cost.**  ``l1``: :math:`a_t \ge \pm(x_t - x^{ref}_t)`, :math:`w_t \ge \pm v_t`, objective
:math:`\sum_t q_x a_t + q_v w_t + \sum_{t,c,i} r_{level} p_{t,c,i} + r_{toggle} d_{t,c,i}` (a MILP).
``quadratic``: :math:`e_t = x_t - x^{ref}_t` and :math:`q_x e_t^2 + q_v v_t^2` (an MIQP).

**Dynamics** (semi-implicit Euler, :class:`~dma_opt.model.prediction.PredictionModel`), with the
spring force :math:`s(x) = s_0 + s_1 x`:

.. math:: v_{t+1} = (1 - \Delta t\,c/m) v_t + \tfrac{\Delta t}{m}\big(s_0 + s_1 x_t
          + \textstyle\sum_c \sigma_c F_{t,c} + d\big),\qquad x_{t+1} = x_t + \Delta t\, v_{t+1}.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from dma_opt.control.mpc.problem import MPCProblem, MPCSettings, evaluate_plan
from dma_opt.errors import ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.prediction import PredictionModel
from dma_opt.model.unit import UnitParams

FORMULATIONS = ("hull", "bigm", "log")

#: constraint groups that :meth:`MIPFormulation.bounds` can relax (infeasibility diagnosis)
GROUPS = ("position", "pullout", "dwell", "level")


# --- the unit law as segments -----------------------------------------------------------------
@dataclass(frozen=True)
class UnitSegments:
    """The force law of one unit with ``m`` active motor units, as taut segments.

    Attributes
    ----------
    count : int
        Active motor units ``m``.
    rest, force, stiffness : ndarray, shape (S,)
        Start length :math:`\\rho_s`, start force :math:`\\varphi_s` and stiffness :math:`K_s` of
        every taut segment (increasing); the slack option is length at most ``rest[0]``.
    fmax : float
        Unit force at which the first active lobe reaches its holding force (``inf`` if none).
    """

    count: int
    rest: np.ndarray
    force: np.ndarray
    stiffness: np.ndarray
    fmax: float

    def length_at(self, f: float) -> float:
        """Unit length carrying force ``f >= 0`` (concave PL: min of the segment lines)."""
        return float(np.min(self.rest + (f - self.force) / self.stiffness))

    def segment_of(self, f: float) -> int:
        """Index of the taut segment holding force ``f > 0``."""
        return int(max(0, np.searchsorted(self.force, f, side="left") - 1))


def unit_segments(unit: UnitParams, count: int) -> UnitSegments:
    """Segments of ``f(l) = sum_j k_j max(0, l - r_j)`` with ``count`` healthy motor units active."""
    active = unit.active_mask(count)
    r = np.where(active, unit.l_a, unit.l_o)
    k = unit.k
    rho = np.unique(r)
    phi = np.array([np.sum(k * np.maximum(0.0, q - r)) for q in rho])
    K = np.array([np.sum(k[r <= q]) for q in rho])
    if count > 0:
        fh = unit.f_hold
        with np.errstate(invalid="ignore"):
            lam = np.min(np.where(active, unit.l_a + fh / k, np.inf))
        fmax = float(np.sum(k * np.maximum(0.0, lam - r))) if np.isfinite(lam) else math.inf
    else:
        fmax = math.inf
    return UnitSegments(int(count), rho, phi, K, fmax)


# --- a sparse MIP under construction ----------------------------------------------------------
class _Builder:
    def __init__(self, n_theta: int) -> None:
        self.n_theta = n_theta
        self.lb: list[float] = []
        self.ub: list[float] = []
        self.integer: list[bool] = []
        self.col_theta: list[tuple[int, int, float, str]] = []  # (col, theta, coef, 'lb'|'ub'|'both')
        self.col_group: dict[str, list[tuple[int, float, float]]] = {}  # relaxed (col, lb, ub)
        self.rows_i: list[int] = []
        self.rows_j: list[int] = []
        self.rows_v: list[float] = []
        self.rlb: list[float] = []
        self.rub: list[float] = []
        self.row_theta: list[tuple[int, int, float, str]] = []
        self.row_group: dict[str, list[int]] = {}
        self.cost: dict[int, float] = {}
        self.quad: dict[int, float] = {}

    def var(self, lb: float, ub: float, integer: bool = False) -> int:
        self.lb.append(float(lb))
        self.ub.append(float(ub))
        self.integer.append(bool(integer))
        return len(self.lb) - 1

    def row(
        self,
        terms: list[tuple[int, float]],
        lb: float,
        ub: float,
        group: str | None = None,
        theta: list[tuple[int, float]] | None = None,
    ) -> int:
        r = len(self.rlb)
        acc: dict[int, float] = {}
        for j, v in terms:
            acc[j] = acc.get(j, 0.0) + float(v)
        for j, v in acc.items():
            if v != 0.0:
                self.rows_i.append(r)
                self.rows_j.append(j)
                self.rows_v.append(v)
        self.rlb.append(float(lb))
        self.rub.append(float(ub))
        if theta:
            side = "both" if (np.isfinite(lb) and np.isfinite(ub)) else ("lb" if np.isfinite(lb) else "ub")
            for q, v in theta:
                self.row_theta.append((r, q, float(v), side))
        if group is not None:
            self.row_group.setdefault(group, []).append(r)
        return r

    def add_cost(self, j: int, v: float) -> None:
        if v != 0.0:
            self.cost[j] = self.cost.get(j, 0.0) + float(v)


@dataclass(frozen=True)
class SparseMIP:
    """A mixed-integer program with bounds affine in a data vector ``theta``.

    Objective ``c @ w + sum_j q[j] * w[j]**2`` (``q`` zero for a MILP); rows
    ``row_lb(theta) <= A @ w <= row_ub(theta)``; columns ``col_lb(theta) <= w <= col_ub(theta)``;
    ``integer[j]`` marks integer columns.
    """

    A: sp.csr_matrix
    c: np.ndarray
    q: np.ndarray
    integer: np.ndarray
    col_lb0: np.ndarray
    col_ub0: np.ndarray
    row_lb0: np.ndarray
    row_ub0: np.ndarray
    G_row_lb: sp.csr_matrix
    G_row_ub: sp.csr_matrix
    G_col_lb: sp.csr_matrix
    G_col_ub: sp.csr_matrix
    row_groups: dict[str, np.ndarray]
    col_groups: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]

    @property
    def n_cols(self) -> int:
        """Number of variables."""
        return int(self.A.shape[1])

    @property
    def n_rows(self) -> int:
        """Number of linear constraints."""
        return int(self.A.shape[0])

    @property
    def n_integer(self) -> int:
        """Number of integer (binary) variables."""
        return int(self.integer.sum())

    @property
    def is_quadratic(self) -> bool:
        """True for an MIQP (a quadratic objective)."""
        return bool(np.any(self.q != 0))


@dataclass(frozen=True)
class Bounds:
    """Column and row bounds of a :class:`SparseMIP` for one data vector."""

    col_lb: np.ndarray
    col_ub: np.ndarray
    row_lb: np.ndarray
    row_ub: np.ndarray


@dataclass(frozen=True)
class _UnitVars:
    options: list[tuple[UnitSegments, int]]  # (segments of count m, segment index; -1 = slack)
    z: list[int]  # one-hot option variable per option
    F: list[int]  # hull: disaggregated force per option (-1 for slack)
    l0: int  # hull: slack length variable; bigm: aggregated unit length
    b: list[int]  # log: code binaries


class MIPFormulation:
    """The canonical MPC problem as a :class:`SparseMIP` (formulation in the module docstring).

    Parameters
    ----------
    model : PredictionModel
        Chains, load and step (the disturbance is data: :meth:`theta` reads the problem's).
    settings : MPCSettings
        Horizon, weights, bounds and constraints (``time_limit`` and ``mip_gap`` are the solver's).
    formulation : {"hull", "bigm", "log"}
        How the pattern choice is written.
    x0_range : (float, float), optional
        Positions the measured ``x_0`` may take without rebuilding (default: the position bounds
        widened by their width on each side).
    """

    def __init__(
        self,
        model: PredictionModel,
        settings: MPCSettings,
        formulation: str = "hull",
        x0_range: tuple[float, float] | None = None,
    ) -> None:
        if formulation not in FORMULATIONS:
            raise ParameterError(f"formulation must be one of {FORMULATIONS} but is {formulation!r}")
        if not isinstance(model, PredictionModel):
            raise ParameterError(f"model must be a PredictionModel but is {type(model).__name__}")
        if not isinstance(settings, MPCSettings):
            raise ParameterError(f"settings must be MPCSettings but is {type(settings).__name__}")
        P = {c.n_units for c in model.chains}
        if len(P) != 1:
            raise ParameterError(
                f"every chain must have the same number of units for a (T, n_chains, P) plan, "
                f"but they have {sorted(P)}"
            )
        from dma_opt.budget import check_mip
        from dma_opt.model.pattern_sets import chain_patterns

        check_mip([len(chain_patterns(c, settings.max_level)) for c in model.chains],
                  settings.horizon)
        self.model = model
        self.settings = settings
        self.formulation = formulation
        self.T = settings.horizon
        self.nc = len(model.chains)
        self.P = model.chains[0].n_units
        w = settings.x_max - settings.x_min
        if x0_range is None:
            x0_range = (settings.x_min - w, settings.x_max + w)
        if not x0_range[0] < x0_range[1]:
            raise ParameterError(f"x0_range must be increasing but is {x0_range}")
        self.x0_range = (float(x0_range[0]), float(x0_range[1]))
        # identical units commute: order their counts (the reference sorts them for toggles)
        self.sorted_chain = [c.identical for c in model.chains]
        # theta layout
        T, nc, P = self.T, self.nc, self.P
        self.TH_X0, self.TH_V0, self.TH_D = 0, 1, 2
        self.TH_REF = 3
        self.TH_PREV = 3 + T
        self.TH_DWELL = self.TH_PREV + nc * P
        self.n_theta = self.TH_DWELL + T
        self._build()

    # --- geometry ---------------------------------------------------------------------------
    def _chain_affine(self) -> list[tuple[float, float]]:
        """``(alpha_c, beta_c)`` of every chain: ``lambda_c(x) = alpha_c + beta_c x``."""
        form = self.model.form
        return list(zip(form.alpha, form.beta, strict=True))

    def _length_range(self, c: int, xr: tuple[float, float]) -> tuple[float, float]:
        a, b = self.alpha_beta[c]
        ends = sorted([a + b * xr[0], a + b * xr[1]])
        return ends[0], ends[1]

    # --- build -------------------------------------------------------------------------------
    def _build(self) -> None:
        s = self.settings
        m = self.model
        T, nc, P = self.T, self.nc, self.P
        form = m.form
        B = _Builder(self.n_theta)
        self.alpha_beta = self._chain_affine()
        # spring part s(x) = s0 + s1 x
        s0 = float(form.spring_offset)
        s1 = -float(form.stiffness)
        mass, dt, damp = float(form.mass), m.dt, float(form.damping)
        xr_all = (min(self.x0_range[0], s.x_min), max(self.x0_range[1], s.x_max))
        # per chain: segments of each unit and count; global force bound
        self.segs: list[list[list[UnitSegments]]] = []
        self.Fmax: list[float] = []
        self.len_lo: list[float] = []
        self.len_hi: list[float] = []
        for c, chain in enumerate(m.chains):
            segs_c = [[unit_segments(u, cnt) for cnt in range(u.n_healthy + 1)] for u in chain.units]
            self.segs.append(segs_c)
            lo, hi = self._length_range(c, xr_all)
            full = np.array([u.n_healthy for u in chain.units])
            fmax = float(chain.force(max(hi, 0.0), full))
            self.Fmax.append(fmax * 1.001 + 1e-6)
            self.len_lo.append(min(0.0, lo))
            self.len_hi.append(max(hi, 0.0))
        # states
        x = [B.var(-np.inf, np.inf)] + [B.var(s.x_min, s.x_max) for _ in range(T)]
        v = [B.var(-np.inf, np.inf) for _ in range(T + 1)]
        B.col_theta += [(x[0], self.TH_X0, 1.0, "both"), (v[0], self.TH_V0, 1.0, "both")]
        B.lb[x[0]] = B.ub[x[0]] = 0.0
        B.lb[v[0]] = B.ub[v[0]] = 0.0
        relax_x = [(x[t], xr_all[0], xr_all[1]) for t in range(1, T + 1)]
        self.ix, self.iv = np.array(x), np.array(v)
        self._store: dict[tuple[int, int, int], _UnitVars] = {}
        self._pull_cols: dict[tuple[int, int], list] = {}
        self.ip = np.zeros((T, nc, P), dtype=int)
        self.iF = np.zeros((T, nc), dtype=int)
        self.iG = np.full((T, nc), -1, dtype=int)
        for t in range(T):
            for c, chain in enumerate(m.chains):
                Fmax = self.Fmax[c]
                Fc = B.var(0.0, Fmax)
                self.iF[t, c] = Fc
                alpha, beta = self.alpha_beta[c]
                lo, hi = self.len_lo[c], self.len_hi[c]
                uc = []
                len_terms: list[tuple[int, float]] = []
                len_const = 0.0
                for i, unit in enumerate(chain.units):
                    uv = self._unit(B, c, i, Fc, Fmax, lo, hi)
                    self._store[(t, c, i)] = uv
                    uc.append(uv)
                    p = B.var(0.0, unit.n_healthy)
                    self.ip[t, c, i] = p
                    B.row([(p, 1.0)] + [(z, -o[0].count) for z, o in zip(uv.z, uv.options, strict=True)], 0.0, 0.0)
                    terms, const = self._unit_length_expr(uv)
                    len_terms += terms
                    len_const += const
                # sum_i l_i = alpha + beta x_t
                B.row(len_terms + [(x[t], -beta)], alpha - len_const, alpha - len_const)
                if self.sorted_chain[c]:
                    for i in range(P - 1):
                        B.row([(self.ip[t, c, i], 1.0), (self.ip[t, c, i + 1], -1.0)], 0.0, np.inf)
                if s.pullout:
                    G, ucols, per_unit = self._pullout_copy(B, uc, Fmax, lo, hi)
                    self.iG[t, c] = G
                    self._pull_cols[(t, c)] = per_unit
                    for tt in (t, t + 1):
                        B.row([(x[tt], beta)] + [(j, -1.0) for j in ucols], -np.inf, -alpha,
                              group="pullout")
                if s.max_level is not None:
                    B.row([(self.ip[t, c, i], 1.0) for i in range(P)], -np.inf, float(s.max_level),
                          group="level")
        # dynamics
        a = dt / mass
        for t in range(T):
            terms = [(v[t + 1], 1.0), (v[t], -(1.0 - a * damp)), (x[t], -a * s1)]
            terms += [(int(self.iF[t, c]), -a * form.sigma[c]) for c in range(nc)]
            B.row(terms, a * s0, a * s0, theta=[(self.TH_D, a)])
            B.row([(x[t + 1], 1.0), (x[t], -1.0), (v[t + 1], -dt)], 0.0, 0.0)
        # toggles
        self.id = np.zeros((T, nc, P), dtype=int)
        for t in range(T):
            for c, chain in enumerate(m.chains):
                for i in range(P):
                    d = B.var(0.0, np.inf)
                    self.id[t, c, i] = d
                    p = int(self.ip[t, c, i])
                    if t == 0:
                        th = self.TH_PREV + c * P + i
                        B.row([(d, 1.0), (p, -1.0)], 0.0, np.inf, theta=[(th, -1.0)])
                        B.row([(d, 1.0), (p, 1.0)], 0.0, np.inf, theta=[(th, 1.0)])
                    else:
                        q = int(self.ip[t - 1, c, i])
                        B.row([(d, 1.0), (p, -1.0), (q, 1.0)], 0.0, np.inf)
                        B.row([(d, 1.0), (p, 1.0), (q, -1.0)], 0.0, np.inf)
                    B.add_cost(d, s.r_toggle)
                    B.add_cost(p, s.r_level)
        # dwell
        self.idelta = np.full(T, -1, dtype=int)
        dwell_cols: list[tuple[int, float, float]] = []
        if s.min_dwell > 1:
            Mtot = float(sum(sum(u.n_healthy for u in ch.units) for ch in m.chains))
            for t in range(T):
                dl = B.var(0.0, 0.0, integer=True)
                B.col_theta.append((dl, self.TH_DWELL + t, 1.0, "ub"))
                dwell_cols.append((dl, 0.0, 1.0))
                self.idelta[t] = dl
                B.row([(int(j), 1.0) for j in self.id[t].ravel()] + [(dl, -Mtot)], -np.inf, 0.0)
            for t in range(T):
                for tp in range(max(0, t - s.min_dwell + 1), t):
                    B.row([(int(self.idelta[t]), 1.0), (int(self.idelta[tp]), 1.0)], -np.inf, 1.0,
                          group="dwell")
        # cost on states
        self.ie = np.zeros(T, dtype=int)
        self.iav = np.full(T, -1, dtype=int)
        for t in range(1, T + 1):
            ref = self.TH_REF + t - 1
            if s.cost == "l1":
                ax = B.var(0.0, np.inf)
                av = B.var(0.0, np.inf)
                B.row([(ax, 1.0), (x[t], -1.0)], 0.0, np.inf, theta=[(ref, -1.0)])
                B.row([(ax, 1.0), (x[t], 1.0)], 0.0, np.inf, theta=[(ref, 1.0)])
                B.row([(av, 1.0), (v[t], -1.0)], 0.0, np.inf)
                B.row([(av, 1.0), (v[t], 1.0)], 0.0, np.inf)
                B.add_cost(ax, s.q_x)
                B.add_cost(av, s.q_v)
                self.ie[t - 1] = ax
                self.iav[t - 1] = av
            else:
                e = B.var(-np.inf, np.inf)
                B.row([(e, 1.0), (x[t], -1.0)], 0.0, 0.0, theta=[(ref, -1.0)])
                if s.q_x:
                    B.quad[e] = s.q_x
                if s.q_v:
                    B.quad[v[t]] = B.quad.get(v[t], 0.0) + s.q_v
                self.ie[t - 1] = e
        self.mip = self._finish(B, {"position": relax_x, "dwell": dwell_cols})

    # units -------------------------------------------------------------------------------------
    def _unit(self, B: _Builder, c: int, i: int, Fc: int, Fmax: float, lo: float,
              hi: float) -> _UnitVars:
        """One unit at one step: options, one-hot choice and the link to the chain force."""
        s = self.settings
        options: list[tuple[UnitSegments, int]] = []
        for us in self.segs[c][i]:
            if s.max_level is not None and us.count > s.max_level:
                continue
            options.append((us, -1))
            for k in range(len(us.rest)):
                if us.force[k] >= Fmax:
                    break
                options.append((us, k))
        K = len(options)
        binary = self.formulation != "log"
        z = [B.var(0.0, 1.0, integer=binary) for _ in range(K)]
        B.row([(j, 1.0) for j in z], 1.0, 1.0)
        b: list[int] = []
        if self.formulation == "log" and K > 1:
            nb = max(1, math.ceil(math.log2(K)))
            b = [B.var(0.0, 1.0, integer=True) for _ in range(nb)]
            for j in range(nb):
                ones = [(z[k], 1.0) for k in range(K) if (k >> j) & 1]
                zeros = [(z[k], 1.0) for k in range(K) if not (k >> j) & 1]
                B.row(ones + [(b[j], -1.0)], -np.inf, 0.0)
                B.row(zeros + [(b[j], 1.0)], -np.inf, 1.0)
            # codes beyond K are not options: forbid them through sum z = 1 (already implied)
        F: list[int] = []
        if self.formulation in ("hull", "log"):
            l0 = B.var(min(lo, 0.0), np.inf)
            slack_z = [z[k] for k, (_, sg) in enumerate(options) if sg < 0]
            for k, (us, sg) in enumerate(options):
                if sg < 0:
                    F.append(-1)
                    continue
                ub = us.force[sg + 1] if sg + 1 < len(us.force) else Fmax
                ub = min(ub, Fmax)
                f = B.var(0.0, ub)
                F.append(f)
                B.row([(f, 1.0), (z[k], -us.force[sg])], 0.0, np.inf)
                B.row([(f, 1.0), (z[k], -ub)], -np.inf, 0.0)
                if s.pullout and us.fmax < ub:
                    B.row([(f, 1.0), (z[k], -us.fmax)], -np.inf, 0.0, group="pullout")
            # one slack length variable per unit: lo * sum z0 <= l0 <= sum_m rho_1(m) z0_m
            B.row([(l0, 1.0)] + [(j, -min(lo, 0.0)) for j in slack_z], 0.0, np.inf)
            B.row([(l0, 1.0)] + [(z[k], -us.rest[0]) for k, (us, sg) in enumerate(options) if sg < 0],
                  -np.inf, 0.0)
            B.row([(f, 1.0) for f in F if f >= 0] + [(Fc, -1.0)], 0.0, 0.0)
        else:  # bigm
            l0 = B.var(lo, hi)
            for k, (us, sg) in enumerate(options):
                F.append(-1)
                if sg < 0:
                    B.row([(Fc, 1.0), (z[k], Fmax)], -np.inf, Fmax)
                    B.row([(l0, 1.0), (z[k], hi - us.rest[0])], -np.inf, hi)
                    continue
                rho, phi, Kk = us.rest[sg], us.force[sg], us.stiffness[sg]
                ub = min(us.force[sg + 1] if sg + 1 < len(us.force) else Fmax, Fmax)
                B.row([(Fc, 1.0), (z[k], -phi)], 0.0, np.inf)
                B.row([(Fc, 1.0), (z[k], Fmax - ub)], -np.inf, Fmax)
                if s.pullout and us.fmax < ub:
                    B.row([(Fc, 1.0), (z[k], Fmax - us.fmax)], -np.inf, Fmax, group="pullout")
                # e = l - rho - (F - phi)/K ; M+ (1 - z) >= e >= M- (1 - z)
                Mp = hi - rho + phi / Kk
                Mm = lo - rho - (Fmax - phi) / Kk
                B.row([(l0, 1.0), (Fc, -1.0 / Kk), (z[k], Mp)], -np.inf, rho - phi / Kk + Mp)
                B.row([(l0, 1.0), (Fc, -1.0 / Kk), (z[k], Mm)], rho - phi / Kk + Mm, np.inf)
        return _UnitVars(options, z, F, l0, b)

    def unit_vars(self, t: int, c: int, i: int) -> _UnitVars:
        """Variables of unit ``i`` of chain ``c`` at step ``t``."""
        return self._store[(t, c, i)]

    def _unit_length_expr(self, uv: _UnitVars) -> tuple[list[tuple[int, float]], float]:
        """Unit length as terms + constant (hull/log: disaggregated; bigm: the variable)."""
        if self.formulation == "bigm":
            return [(uv.l0, 1.0)], 0.0
        terms: list[tuple[int, float]] = [(uv.l0, 1.0)]
        for k, (us, sg) in enumerate(uv.options):
            if sg < 0:
                continue
            rho, phi, Kk = us.rest[sg], us.force[sg], us.stiffness[sg]
            terms += [(uv.z[k], rho - phi / Kk), (uv.F[k], 1.0 / Kk)]
        return terms, 0.0

    def _count_expr(self, uv: _UnitVars, cnt: int) -> list[tuple[int, float]]:
        return [(uv.z[k], 1.0) for k, (us, _) in enumerate(uv.options) if us.count == cnt]

    def _pullout_copy(self, B: _Builder, uc: list[_UnitVars], Fmax: float, lo: float,
                      hi: float) -> tuple[int, list[int], list[list[tuple[int, int, int]]]]:
        """Force G <= F_ult(p) and unit lengths u_i <= g_i(G).

        Returns G, the u columns, and per unit the (count, G column, u column) triples (bigm:
        one triple with count -1 and G column -1).
        """
        Gmax = Fmax
        G = B.var(0.0, Gmax)
        ucols: list[int] = []
        per_unit: list[list[tuple[int, int, int]]] = []
        for uv in uc:
            trip: list[tuple[int, int, int]] = []
            per_unit.append(trip)
            segs = {us.count: us for us, _ in uv.options}
            if self.formulation in ("hull", "log"):
                Gs = []
                for cnt, us in segs.items():
                    y = self._count_expr(uv, cnt)
                    g = B.var(0.0, Gmax)
                    u = B.var(-np.inf, np.inf)
                    Gs.append(g)
                    ucols.append(u)
                    trip.append((cnt, g, u))
                    B.row([(g, 1.0)] + [(j, -Gmax) for j, _ in y], -np.inf, 0.0)
                    if us.fmax < Gmax:
                        B.row([(g, 1.0)] + [(j, -us.fmax) for j, _ in y], -np.inf, 0.0, group="pullout")
                    # u >= lo*y (so u = 0 when y = 0); u <= rho_s y + (g - phi_s y)/K_s
                    B.row([(u, 1.0)] + [(j, -min(lo, 0.0)) for j, _ in y], 0.0, np.inf)
                    for sg in range(len(us.rest)):
                        rho, phi, Kk = us.rest[sg], us.force[sg], us.stiffness[sg]
                        B.row([(u, 1.0), (g, -1.0 / Kk)] + [(j, -(rho - phi / Kk)) for j, _ in y],
                              -np.inf, 0.0)
                B.row([(g, 1.0) for g in Gs] + [(G, -1.0)], 0.0, 0.0)
            else:
                u = B.var(lo, np.inf)
                ucols.append(u)
                trip.append((-1, -1, u))
                # u_hi: longest unit length at Gmax (no motor unit active)
                uhi = max(max(us.length_at(Gmax) for us in segs.values()), hi)
                for cnt, us in segs.items():
                    y = self._count_expr(uv, cnt)
                    if us.fmax < Gmax:
                        B.row([(G, 1.0)] + [(j, Gmax - us.fmax) for j, _ in y], -np.inf, Gmax,
                              group="pullout")
                    for sg in range(len(us.rest)):
                        rho, phi, Kk = us.rest[sg], us.force[sg], us.stiffness[sg]
                        M = uhi - rho + phi / Kk
                        B.row([(u, 1.0), (G, -1.0 / Kk)] + [(j, M) for j, _ in y], -np.inf,
                              rho - phi / Kk + M)
                B.lb[u] = lo
                B.ub[u] = uhi
        return G, ucols, per_unit

    # --- finishing --------------------------------------------------------------------------
    def _finish(self, B: _Builder, col_groups: dict[str, list[tuple[int, float, float]]]) -> SparseMIP:
        n, nr, nt = len(B.lb), len(B.rlb), self.n_theta
        A = sp.csr_matrix((B.rows_v, (B.rows_i, B.rows_j)), shape=(nr, n))
        c = np.zeros(n)
        for j, v in B.cost.items():
            c[j] = v
        q = np.zeros(n)
        for j, v in B.quad.items():
            q[j] = v

        def gmat(entries: list[tuple[int, int, float, str]], side: str, nrows: int) -> sp.csr_matrix:
            sel = [(r, th, v) for r, th, v, sd in entries if sd in (side, "both")]
            if not sel:
                return sp.csr_matrix((nrows, nt))
            r, th, v = zip(*sel, strict=True)
            return sp.csr_matrix((v, (r, th)), shape=(nrows, nt))

        cg = {}
        for name, lst in col_groups.items():
            if lst:
                cols, lbs, ubs = zip(*lst, strict=True)
                cg[name] = (np.array(cols), np.array(lbs), np.array(ubs))
        return SparseMIP(
            A=A, c=c, q=q, integer=np.array(B.integer, dtype=bool),
            col_lb0=np.array(B.lb), col_ub0=np.array(B.ub),
            row_lb0=np.array(B.rlb), row_ub0=np.array(B.rub),
            G_row_lb=gmat(B.row_theta, "lb", nr), G_row_ub=gmat(B.row_theta, "ub", nr),
            G_col_lb=gmat(B.col_theta, "lb", n), G_col_ub=gmat(B.col_theta, "ub", n),
            row_groups={k: np.array(v, dtype=int) for k, v in B.row_group.items()},
            col_groups=cg,
        )

    # --- data ---------------------------------------------------------------------------------
    def check_problem(self, problem: MPCProblem) -> None:
        """Raise :class:`ParameterError` unless ``problem`` is an instance of this formulation."""
        if not isinstance(problem, MPCProblem):
            raise ParameterError(f"problem must be an MPCProblem but is {type(problem).__name__}")
        mine = dataclasses.replace(self.settings, time_limit=None, mip_gap=0.0)
        theirs = dataclasses.replace(problem.settings, time_limit=None, mip_gap=0.0)
        if mine != theirs:
            raise ParameterError(
                f"problem.settings differ from the settings the MIP was built for "
                f"(only time_limit and mip_gap may change): built {mine}, given {theirs}"
            )
        if not self.model.same_as(problem.model):
            raise ParameterError(
                "problem.model must have the chains, load and dt the MIP was built for"
            )

    def previous_counts(self, problem: MPCProblem) -> np.ndarray:
        """``p_{-1}`` per chain as the MIP sees it (sorted non-increasing for ordered chains)."""
        out = np.zeros((self.nc, self.P))
        for c in range(self.nc):
            p = np.asarray(problem.previous[c], dtype=float)
            out[c] = -np.sort(-p) if self.sorted_chain[c] else p
        return out

    def theta(self, problem: MPCProblem) -> np.ndarray:
        """The data vector of ``problem`` (state, disturbance, reference, previous, dwell)."""
        th = np.zeros(self.n_theta)
        th[self.TH_X0] = problem.x0
        th[self.TH_V0] = problem.v0
        th[self.TH_D] = problem.disturbance
        th[self.TH_REF:self.TH_REF + self.T] = problem.reference
        th[self.TH_PREV:self.TH_PREV + self.nc * self.P] = self.previous_counts(problem).ravel()
        D = self.settings.min_dwell
        allowed = np.array([1.0 if t >= D - problem.held else 0.0 for t in range(self.T)])
        th[self.TH_DWELL:self.TH_DWELL + self.T] = allowed
        return th

    def needs_rebuild(self, problem: MPCProblem) -> bool:
        """True if ``x0`` lies outside the range the bounds were computed for."""
        return not (self.x0_range[0] <= problem.x0 <= self.x0_range[1])

    def bounds(self, theta: np.ndarray, relax: tuple[str, ...] = ()) -> Bounds:
        """Column and row bounds for data ``theta``; ``relax`` drops constraint groups."""
        mip = self.mip
        clb = mip.col_lb0 + mip.G_col_lb @ theta
        cub = mip.col_ub0 + mip.G_col_ub @ theta
        rlb = mip.row_lb0 + mip.G_row_lb @ theta
        rub = mip.row_ub0 + mip.G_row_ub @ theta
        for g in relax:
            if g not in GROUPS:
                raise ParameterError(f"relax names unknown constraint group {g!r}; known: {GROUPS}")
            rows = mip.row_groups.get(g)
            if rows is not None and len(rows):
                rlb[rows] = -np.inf
                rub[rows] = np.inf
            cols = mip.col_groups.get(g)
            if cols is not None:
                clb[cols[0]] = cols[1]
                cub[cols[0]] = cols[2]
        return Bounds(clb, cub, rlb, rub)

    # --- solutions ------------------------------------------------------------------------------
    def plan_from(self, w: np.ndarray) -> np.ndarray:
        """The plan (counts, shape (T, n_chains, P)) in a solution vector ``w``."""
        return np.rint(w[self.ip]).astype(np.int64)

    def start_from_plan(self, problem: MPCProblem, plan: np.ndarray) -> np.ndarray | None:
        """A complete solution vector for a feasible plan (warm start), or None if infeasible.

        The plan is simulated with the prediction model (:func:`evaluate_plan`); every auxiliary
        variable (segment choice, disaggregated forces, pull-out copy, toggles, dwell, costs) is
        set to the value it takes for that plan.
        """
        plan = np.asarray(plan)
        if plan.shape != (self.T, self.nc, self.P):
            raise ParameterError(
                f"warm_start must have shape ({self.T}, {self.nc}, {self.P}) but has {plan.shape}"
            )
        plan = plan.astype(np.int64)
        for c in range(self.nc):
            if self.sorted_chain[c]:
                plan[:, c] = -np.sort(-plan[:, c], axis=-1)
        steps = [tuple(plan[t, c] for c in range(self.nc)) for t in range(self.T)]
        try:
            ev = evaluate_plan(problem, steps)
        except ValueError:
            return None
        if not ev.feasible:
            return None
        if self.settings.max_level is not None and np.any(plan.sum(-1) > self.settings.max_level):
            return None
        s = self.settings
        w = np.zeros(self.mip.n_cols)
        X, V = ev.states[:, 0], ev.states[:, 1]
        w[self.ix] = X
        w[self.iv] = V
        prev = self.previous_counts(problem)
        form = self.model.form
        for t in range(self.T):
            for c, chain in enumerate(self.model.chains):
                lam = float(form.chain_length(c, X[t]))
                F = float(chain.force(max(lam, 0.0), plan[t, c]))
                w[self.iF[t, c]] = F
                try:
                    self._fill_units(w, t, c, chain, plan[t, c], lam, F)
                except StopIteration:  # the plan leaves the modelled range
                    return None
                for i in range(self.P):
                    w[self.ip[t, c, i]] = plan[t, c, i]
                    before = prev[c, i] if t == 0 else plan[t - 1, c, i]
                    w[self.id[t, c, i]] = abs(plan[t, c, i] - before)
        if s.min_dwell > 1:
            for t in range(self.T):
                before = prev if t == 0 else plan[t - 1]
                w[self.idelta[t]] = 1.0 if np.any(plan[t] != before) else 0.0
        for t in range(1, self.T + 1):
            e = X[t] - problem.reference[t - 1]
            w[self.ie[t - 1]] = abs(e) if s.cost == "l1" else e
        if s.cost == "l1":
            # velocity abs variables follow the position ones (ax, av allocated in pairs)
            w[self.iav] = np.abs(V[1:])
        return w

    def _fill_units(self, w: np.ndarray, t: int, c: int, chain: Chain, counts: np.ndarray,
                    lam: float, F: float) -> None:
        P = self.P
        uvs = [self.unit_vars(t, c, i) for i in range(P)]
        # unit lengths at force F (slack: scaled from the slack lengths, as Chain.unit_lengths)
        segs = [next(us for us, _ in uv.options if us.count == counts[i]) for i, uv in enumerate(uvs)]
        if F > 0:
            lens = [us.length_at(F) for us in segs]
        else:
            r0 = np.array([us.rest[0] for us in segs])
            L0 = r0.sum()
            lens = list(r0 * (lam / L0)) if L0 > 0 else [lam / P] * P
        for i, (uv, us) in enumerate(zip(uvs, segs, strict=True)):
            sg = -1 if F <= 0 else us.segment_of(F)
            k = next(k for k, (u2, s2) in enumerate(uv.options) if u2.count == us.count and s2 == sg)
            w[uv.z[k]] = 1.0
            for j, bj in enumerate(uv.b):
                w[bj] = float((k >> j) & 1)
            if self.formulation == "bigm":
                w[uv.l0] = lens[i]
            else:
                if sg < 0:
                    w[uv.l0] = lens[i]
                else:
                    w[uv.F[k]] = F
        if self.settings.pullout:
            G = min(float(chain.ultimate_force(counts)), self.mip.col_ub0[self.iG[t, c]])
            w[self.iG[t, c]] = G
            self._fill_pullout(w, t, c, uvs, segs, G)

    def _fill_pullout(self, w: np.ndarray, t: int, c: int, uvs: list[_UnitVars],
                      segs: list[UnitSegments], G: float) -> None:
        for trip, us in zip(self._pull_cols[(t, c)], segs, strict=True):
            for cnt, g, u in trip:
                if cnt == -1:
                    w[u] = us.length_at(G)
                elif cnt == us.count:
                    w[g] = G
                    w[u] = us.length_at(G)
