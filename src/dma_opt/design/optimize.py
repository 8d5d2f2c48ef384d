r"""Design optimisation: integers enumerated, the continuous part an NLP solved by IPOPT.

For every choice of the integers (units per chain ``P``, chains in parallel ``C``, motor units per
unit ``N``) within the motor-unit budget, the continuous decisions ``z`` (lobe stiffnesses, and the
active rest lengths and strokes where the spec frees them) solve

.. math:: \min_z\ J(e(z)) \quad\text{s.t.}\quad h(z) \le 0,\ z_{lo} \le z \le z_{hi}

with ``e`` the weighted errors (critical lengths against their targets in mm, forces against a
target curve in N) and ``h`` the constraints (no active lobe above its holding force at
``operating_max + pullout_margin``; blocked force and rest-length bounds).  ``J`` is the largest
``|e|`` (``norm = "max"``, written as an epigraph so that it is smooth) or ``sum e^2``; under
manufacturing variation the errors of every sampled actuator enter, and ``J`` is their worst case
or mean while the constraints hold for every sample.

Within a fixed order of class transitions (:mod:`dma_opt.design.law`) ``e`` and ``h`` are smooth
rational functions: CasADi builds them with exact first and second derivatives, and the branch
inequalities are constraints too, so IPOPT stays inside the order.  The order itself enters as
numeric parameters (selectors mixing each unit's Class II and Class III lines, one-hot ranks of
the critical forces), so one NLP is built per integer choice and reused for every order and start.
Each local search first iterates solve-with-the-order-inequalities-dropped and re-detect-the-order
to a fixed point; then, when a branch inequality is active at the solution, the order is changed
across it and the NLP solved again, warm-started (an active-set walk over orders); starts are
drawn from the box (multistart), and with ``certify_time`` they stop once the certificate of
:mod:`dma_opt.design.certify` proves the incumbent global.  Every returned design is then evaluated
again with the exact model (:class:`dma_opt.model.Chain`) and the objective and constraints are
recomputed from it; the NLP's own numbers are never reported.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import os
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from dma_opt.design import law as lw
from dma_opt.design.spec import DesignSpec
from dma_opt.errors import InfeasibleError, ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.patterns import enumerate_patterns
from dma_opt.model.unit import UnitParams

log = logging.getLogger(__name__)

K_SCALE = 100.0  # stiffness variables in units of 100 N/m
L_SCALE = 1e-3  # length variables in mm
FEAS_TOL = 1e-9  # exact re-check tolerance on constraints (N, m)


@dataclass(frozen=True)
class Architecture:
    """The integer part of a design.

    Parameters
    ----------
    n_units : int
        Units in series per chain ``P``.
    n_chains : int
        Identical chains in parallel ``C`` (all driven with the same pattern).
    n_motor_units : int
        Motor units (lobes) per unit ``N``.
    """

    n_units: int
    n_chains: int
    n_motor_units: int

    @property
    def motor_units(self) -> int:
        """Total motor units ``C P N``."""
        return self.n_units * self.n_chains * self.n_motor_units


@dataclass(frozen=True)
class Design:
    """A candidate actuator: integers and per-unit, per-lobe parameters of one chain.

    Parameters
    ----------
    arch : Architecture
        The integers.
    lobe_k : ndarray, shape (P, N)
        Lobe stiffnesses (N/m).
    rest_active : ndarray, shape (P,)
        Active rest length per unit (m).
    stroke : ndarray, shape (P,)
        Stroke ``l^o - l^a`` per unit (m).
    holding_force : float
        Holding force of an active lobe (N).
    """

    arch: Architecture
    lobe_k: np.ndarray
    rest_active: np.ndarray
    stroke: np.ndarray
    holding_force: float

    def units(self, eps: np.ndarray | None = None, shift: np.ndarray | None = None) -> list[UnitParams]:
        """UnitParams of one chain, optionally with lobe multipliers and rest shifts.

        Parameters
        ----------
        eps : ndarray, shape (P, N), optional
            Lobe stiffness multipliers (a sampled actuator).
        shift : ndarray, shape (P,), optional
            Rest length shifts per unit (m).
        """
        k = self.lobe_k if eps is None else self.lobe_k * eps
        la = self.rest_active if shift is None else self.rest_active + shift
        out = []
        for i in range(self.arch.n_units):
            out.append(UnitParams(
                n_motor_units=self.arch.n_motor_units,
                stiffness=tuple(float(v) for v in k[i]),
                rest_active=float(la[i]),
                rest_inactive=float(la[i] + self.stroke[i]),
                holding_force=self.holding_force,
            ))
        return out

    def chain(self, eps: np.ndarray | None = None, shift: np.ndarray | None = None) -> Chain:
        """The exact model of one chain (:class:`dma_opt.model.Chain`).

        Parameters
        ----------
        eps : ndarray, shape (P, N), optional
            Lobe stiffness multipliers (a sampled actuator).
        shift : ndarray, shape (P,), optional
            Rest length shifts per unit (m).
        """
        return Chain(self.units(eps, shift))

    def equivalent_units(self) -> list[UnitParams]:
        """One chain equivalent to the ``C`` parallel chains driven alike: ``C k``, ``C F_hold``."""
        c = self.arch.n_chains
        out = []
        for u in self.units():
            out.append(UnitParams(
                n_motor_units=u.n_motor_units,
                stiffness=tuple(float(v) * c for v in u.k),
                rest_active=u.rest_active,
                rest_inactive=u.rest_inactive,
                holding_force=self.holding_force * c,
            ))
        return out


@dataclass(frozen=True)
class Evaluation:
    """A design evaluated with the exact model over the nominal actuator and every sample.

    Attributes
    ----------
    objective : float
        ``J`` recomputed from the exact model.
    errors : ndarray, shape (S, E)
        Weighted errors per sample (mm for critical lengths, N for forces).
    critical : list of list of ndarray
        ``critical[s][t]``: sorted critical lengths of target ``t`` in sample ``s``.
    curve_forces : list of list of ndarray
        ``curve_forces[s][c]``: bundle force (N) at the sample lengths of curve ``c``, or
        bundle stiffness (N/m) for a stiffness curve.
    ultimate : list of dict
        ``ultimate[s][pattern]``: ultimate length of each pull-out pattern.
    blocked_force : ndarray, shape (S,)
        Bundle blocked force per sample.
    rest_length : float
        All-off rest length of the nominal chain.
    violations : list of str
        Constraints the exact model finds violated (empty: feasible).
    """

    objective: float
    errors: np.ndarray
    critical: list[list[np.ndarray]]
    curve_forces: list[list[np.ndarray]]
    ultimate: list[dict[tuple[int, ...], float]]
    blocked_force: np.ndarray
    rest_length: float
    violations: list[str]

    @property
    def feasible(self) -> bool:
        """True when no constraint is violated."""
        return not self.violations


@dataclass(frozen=True)
class DesignResult:
    """The outcome of :func:`optimize_design`.

    Attributes
    ----------
    spec : DesignSpec
        The problem.
    design : Design
        The best design found (re-checked with the exact model).
    evaluation : Evaluation
        Its exact evaluation.
    nlp_objective : float
        The NLP's own objective at the design (agrees with ``evaluation.objective`` to rounding).
    candidates : list of dict
        One row per integer choice: architecture, best objective or the reason it failed.
    n_solves : int
        IPOPT solves run.
    solve_time_s : float
        Wall time of the whole optimisation.
    starts_at_best : int
        Starts whose result reached the best objective (to 1e-6 relative).
    n_starts : int
        Starts run for the winning architecture.
    certificate : object or None
        Filled by :func:`dma_opt.design.certify.certify` when a certificate was computed.
    """

    spec: DesignSpec
    design: Design
    evaluation: Evaluation
    nlp_objective: float
    candidates: list[dict]
    n_solves: int
    solve_time_s: float
    starts_at_best: int
    n_starts: int
    certificate: object | None = field(default=None)


# --- samples --------------------------------------------------------------------------------
def draw_samples(spec: DesignSpec, arch: Architecture) -> tuple[np.ndarray, np.ndarray]:
    """Lobe stiffness multipliers (S, P, N) and rest shifts (S, P), seeded by ``robust.seed``.

    Without ``[robust]`` there is one sample, the nominal actuator.

    Parameters
    ----------
    spec : DesignSpec
        The problem (its ``robust`` table).
    arch : Architecture
        The integers (shapes).
    """
    P, N = arch.n_units, arch.n_motor_units
    r = spec.robust
    if r is None:
        return np.ones((1, P, N)), np.zeros((1, P))
    rng = np.random.default_rng(r.seed)
    if r.distribution == "uniform":
        eps = 1.0 + r.stiffness_spread * rng.uniform(-1.0, 1.0, (r.samples, P, N))
        shift = r.rest_spread * rng.uniform(-1.0, 1.0, (r.samples, P))
    else:
        eps = 1.0 + r.stiffness_spread * rng.standard_normal((r.samples, P, N))
        shift = r.rest_spread * rng.standard_normal((r.samples, P))
        if np.any(eps <= 0.05):
            raise ParameterError("robust.stiffness_spread is so large that a sampled lobe stiffness "
                                 "is not positive; use a smaller spread or the uniform distribution")
    return eps, shift


# --- variables ------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Layout:
    arch: Architecture
    mode: str
    free_la: bool
    free_t: bool

    @property
    def n_k(self) -> int:
        P, N = self.arch.n_units, self.arch.n_motor_units
        return {"shared": 1, "per_unit": P, "per_lobe": P * N}[self.mode]

    @property
    def size(self) -> int:
        P = self.arch.n_units
        return self.n_k + (P if self.free_la else 0) + (P if self.free_t else 0)

    def bounds(self, spec: DesignSpec) -> tuple[np.ndarray, np.ndarray]:
        P = self.arch.n_units
        lo = [spec.stiffness_bounds[0] / K_SCALE] * self.n_k
        hi = [spec.stiffness_bounds[1] / K_SCALE] * self.n_k
        if self.free_la:
            lo += [spec.rest_active_bounds[0] / L_SCALE] * P  # type: ignore[index]
            hi += [spec.rest_active_bounds[1] / L_SCALE] * P  # type: ignore[index]
        if self.free_t:
            lo += [spec.stroke_bounds[0] / L_SCALE] * P  # type: ignore[index]
            hi += [spec.stroke_bounds[1] / L_SCALE] * P  # type: ignore[index]
        return np.array(lo), np.array(hi)

    def unpack(self, z, spec: DesignSpec):
        """(lobe_k[i][j], rest_active[i], stroke[i]) in SI from scaled variables (any type)."""
        P, N = self.arch.n_units, self.arch.n_motor_units
        nk = self.n_k
        if self.mode == "shared":
            k = [[z[0] * K_SCALE] * N for _ in range(P)]
        elif self.mode == "per_unit":
            k = [[z[i] * K_SCALE] * N for i in range(P)]
        else:
            k = [[z[i * N + j] * K_SCALE for j in range(N)] for i in range(P)]
        pos = nk
        if self.free_la:
            la = [z[pos + i] * L_SCALE for i in range(P)]
            pos += P
        else:
            la = [spec.rest_active] * P
        if self.free_t:
            t = [z[pos + i] * L_SCALE for i in range(P)]
        else:
            t = [spec.stroke] * P
        return k, la, t

    def design(self, z: np.ndarray, spec: DesignSpec) -> Design:
        k, la, t = self.unpack([float(v) for v in z], spec)
        return Design(self.arch, np.array(k, dtype=float), np.array(la, dtype=float),
                      np.array(t, dtype=float), spec.holding_force)


def _sample_law(k, la, t, eps: np.ndarray, shift: np.ndarray, fh: float) -> lw.LawUnits:
    P = len(k)
    return lw.LawUnits(
        # (a factor or shift of exactly 1 or 0 is not applied: on symbols, one expression fewer)
        lobe_k=[[k[i][j] if eps[i, j] == 1.0 else k[i][j] * float(eps[i, j]) for j in range(len(k[i]))]
                for i in range(P)],
        rest_active=[la[i] if shift[i] == 0.0 else la[i] + float(shift[i]) for i in range(P)],
        stroke=list(t),
        holding_force=fh,
    )


# --- branch state ---------------------------------------------------------------------------
def _l_req(spec: DesignSpec) -> float | None:
    c = spec.constraints
    return None if c.operating_max is None else c.operating_max + c.pullout_margin


def _detect_state(spec: DesignSpec, laws: list[lw.LawUnits], prev: dict | None = None) -> dict:
    """Branch choice of every evaluation at numeric parameters (the true order there)."""
    st: dict = {}
    lreq = _l_req(spec)
    for s, law in enumerate(laws):
        for ti, tg in enumerate(spec.critical):
            st[("crit", s, ti)] = tuple(lw.critical_order(law, tg.pattern))
        for ci, cv in enumerate(spec.curves):
            for q, L in enumerate(cv.lengths):
                key = ("curve", s, ci, q)
                st[key] = lw.detect_length_branch(law, cv.pattern, L, (prev or {}).get(key))
        if lreq is not None:
            for pi, p in enumerate(spec.pullout_patterns()):
                key = ("pull", s, pi)
                st[key] = lw.detect_length_branch(law, p, lreq, (prev or {}).get(key))
    return st


def _crit_branch(order: tuple[int, ...], r: int, law: lw.LawUnits, pattern) -> lw.Branch:
    unit = order[r]
    d = {j: (lw.II if rr >= r else lw.III) for rr, j in enumerate(order)}
    return lw.Branch("critical", tuple(sorted(d.items())), unit)


def _blocked_force_constraints(spec: DesignSpec, law, C, tag: str, cons: list) -> None:
    """Append the blocked-force bounds (every lobe on, the chain at its stops) to ``cons``."""
    c = spec.constraints
    if c.blocked_force_min is None and c.blocked_force_max is None:
        return
    full = [law.n_lobes(i) for i in range(law.n_units)]
    _, kt = law.sums(full)
    bf = C * lw._sum(list(law.stroke)) / lw._sum([1.0 / v for v in kt])
    if c.blocked_force_min is not None:
        cons.append((f"blocked_force_min = {c.blocked_force_min} N{tag}", (c.blocked_force_min - bf)))
    if c.blocked_force_max is not None:
        cons.append((f"blocked_force_max = {c.blocked_force_max} N{tag}", (bf - c.blocked_force_max)))


def _length_constraints(spec: DesignSpec, la_sum, cons: list) -> None:
    """Append the total-length bounds (scaled to mm) to ``cons``."""
    c = spec.constraints
    if c.length_min is not None:
        cons.append((f"length_min = {c.length_min} m", (c.length_min - la_sum) / 1e-3))
    if c.length_max is not None:
        cons.append((f"length_max = {c.length_max} m", (la_sum - c.length_max) / 1e-3))


def _build(spec: DesignSpec, laws: list[lw.LawUnits], state: dict, arch: Architecture,
           la_sum):
    """Errors (per sample), constraints ``h <= 0`` (named) and branch residuals ``<= 0``."""
    C = arch.n_chains
    lreq = _l_req(spec)
    errors: list[list] = []
    cons: list[tuple[str, object]] = []
    branch_res: list[tuple[tuple, object]] = []
    for s, law in enumerate(laws):
        es = []
        for ti, tg in enumerate(spec.critical):
            order = state[("crit", s, ti)]
            fc = lw.critical_forces(law, tg.pattern)
            for r, tval in enumerate(tg.targets):
                br = _crit_branch(order, r, law, tg.pattern)
                lc = lw.critical_length(law, tg.pattern, br)
                es.append(tg.weight * (lc - tval) / 1e-3)
            for r in range(len(order) - 1):
                branch_res.append((("crit", s, ti, r), fc[order[r]] - fc[order[r + 1]]))
        for ci, cv in enumerate(spec.curves):
            for q, (L, ftarget) in enumerate(zip(cv.lengths, cv.forces, strict=True)):
                br = state[("curve", s, ci, q)]
                f, stiff = lw.force_at_length(law, cv.pattern, L, br)
                es.append(cv.weight * (C * (stiff if cv.quantity == "stiffness" else f) - ftarget))
                for m, res in enumerate(lw.branch_residuals(law, cv.pattern, L, br)):
                    branch_res.append((("curve", s, ci, q, m), res))
        errors.append(es)
        if lreq is not None:
            for pi, p in enumerate(spec.pullout_patterns()):
                br = state[("pull", s, pi)]
                for res_i, res in enumerate(lw.branch_residuals(law, p, lreq, br)):
                    branch_res.append((("pull", s, pi, res_i), res))
                for q, load in enumerate(lw.lobe_loads(law, p, lreq, br)):
                    cons.append((f"no pull-out of {list(p)} up to {lreq:.6g} m" + (f" (sample {s})" if len(laws) > 1 else ""),
                                 (load - law.holding_force) / law.holding_force))
        _blocked_force_constraints(spec, law, C, f" (sample {s})" if len(laws) > 1 else "",
                                   cons)
    _length_constraints(spec, la_sum, cons)
    return errors, cons, branch_res


# --- the parametric NLP: one CasADi problem per architecture, the order as parameters ---------
class _ParamLayout:
    """Where each branch choice of a state lives in the parameter vector ``p``.

    A critical target with ``n`` partially active units takes ``2 n^2`` entries: the one-hot
    rank matrix ``R[r, j]`` (unit ``j`` has the ``r``-th smallest critical force) and the class
    matrix ``c[r, j]`` (1: unit ``j`` on its Class II line at the ``r``-th critical force, else
    Class III).  A length evaluation takes ``1 + n`` entries: ``tau`` (1 taut, 0 slack) and the
    class ``c_j`` of every partially active unit.
    """

    def __init__(self) -> None:
        self.slots: list[tuple[tuple, str, int, list[int]]] = []
        self.size = 0

    def add(self, key: tuple, kind: str, part: list[int]) -> int:
        n = len(part)
        width = 2 * n * n if kind == "crit" else 1 + n
        off = self.size
        self.slots.append((key, kind, off, part))
        self.size += width
        return off

    def values(self, state: dict) -> np.ndarray:
        p = np.zeros(max(1, self.size))
        for key, kind, off, part in self.slots:
            n = len(part)
            if kind == "crit":
                order = state[key]
                pos = {j: a for a, j in enumerate(part)}
                for r, j in enumerate(order):
                    p[off + r * n + pos[j]] = 1.0
                    for rr, jj in enumerate(order):
                        p[off + n * n + r * n + pos[jj]] = 1.0 if rr >= r else 0.0
            else:
                br: lw.Branch = state[key]
                if br.kind == "slack":
                    p[off] = 0.0
                    p[off + 1: off + 1 + n] = 1.0
                else:
                    p[off] = 1.0
                    d = br.as_dict()
                    for a, j in enumerate(part):
                        p[off + 1 + a] = 1.0 if d[j] == lw.II else 0.0
        return p


class _SumsCache:
    """A :class:`~dma_opt.design.law.LawUnits` whose ``sums`` and base lines are built once per
    pattern (on CasADi symbols every arithmetic operation is a Python call of ~15 us).

    With ``unit_k`` (one design expression per unit, every lobe ``j`` of unit ``i`` being
    ``unit_k[i] * eps[i, j]``: shared or per-unit stiffness) the sums are ``unit_k[i]`` times the
    numeric ``sum_j eps[i, j]``: one operation per unit instead of one per lobe.
    """

    def __init__(self, law: lw.LawUnits, unit_k: list | None = None,
                 eps: np.ndarray | None = None) -> None:
        self._law = law
        self._sums: dict = {}
        self._lines: dict = {}
        self._unit_k, self._eps = unit_k, eps
        self._kt = None

    def __getattr__(self, name):
        return getattr(self._law, name)

    def _scaled(self, i: int, m: int):
        f = float(np.sum(self._eps[i, :m]))
        return self._unit_k[i] if f == 1.0 else self._unit_k[i] * f

    def sums(self, pattern):
        key = tuple(int(m) for m in pattern)
        if key not in self._sums:
            if self._unit_k is None:
                self._sums[key] = self._law.sums(key)
            else:
                if self._kt is None:
                    self._kt = [self._scaled(i, self._law.n_lobes(i)) for i in range(self._law.n_units)]
                ka = [self._scaled(i, m) if m > 0 else 0.0 for i, m in enumerate(key)]
                self._sums[key] = (ka, list(self._kt))
        return self._sums[key]

    def base_lines(self, pattern):
        """Per unit ``(a, b, da, db)``: the line ``g = a + b F`` of a unit off the critical lines
        (``da = db = None``), or a partially active unit's Class III line with the differences
        ``(a_II - a_III, b_II - b_III)`` (so a mix with ``c`` is ``a + c da``)."""
        key = tuple(int(m) for m in pattern)
        got = self._lines.get(key)
        if got is None:
            got = self._lines[key] = _base_lines(self, key)
        return got


def _base_lines(law, pattern) -> list[tuple]:
    ka, kt = law.sums(pattern)
    out = []
    for i, m in enumerate(pattern):
        la, t = law.rest_active[i], law.stroke[i]
        inv_kt = 1.0 / kt[i]
        if m == 0:
            out.append((la + t, inv_kt, None, None))
        elif m >= law.n_lobes(i):
            out.append((la, inv_kt, None, None))
        else:
            shift = ka[i] * t * inv_kt  # a_II - a_III = l^a - (l^o - K^a t / K) = K^a t / K - t
            a3 = la + t - shift
            out.append((a3, inv_kt, shift - t, 1.0 / ka[i] - inv_kt))
    return out


def _param_lines(law: lw.LawUnits, pattern, cvals):
    """``(a_i, b_i)`` per unit with a partially active unit's line mixed by ``c`` (1 II, 0 III)."""
    base = law.base_lines(pattern) if isinstance(law, _SumsCache) else _base_lines(law, pattern)
    part = lw.partial_units(law, pattern)
    out = []
    for i, (a, b, da, db) in enumerate(base):
        if da is None:
            out.append((a, b))
        else:
            c = cvals[part.index(i)]
            out.append((a + c * da, b + c * db))
    return out


def _build_param(spec: DesignSpec, laws: list[lw.LawUnits], arch: Architecture, la_sum, p,
                 layout: _ParamLayout, eps: np.ndarray | None = None):
    """As :func:`_build`, with every branch choice read from the parameter symbols ``p``.

    The branch residuals keep the keys of :func:`_build` (so :func:`_flip` applies); a slack
    length evaluation has force 0, its class residuals are the constant ``-1`` and its lobe loads
    zero.  For numeric ``p`` of a state this equals :func:`_build` on that state.

    With ``eps`` (the samples' lobe multipliers, when every lobe of a unit shares one design
    variable) only the most loaded active lobe of each unit gets a pull-out constraint: lobe
    ``j`` carries ``eps_ij k_i (g_i - l^a_i)`` with ``g_i >= l^a_i`` on a taut branch, so the
    largest ``eps_ij`` dominates the others.
    """
    C = arch.n_chains
    lreq = _l_req(spec)
    errors: list[list] = []
    cons: list[tuple[str, object]] = []
    branch_res: list[tuple[tuple, object]] = []
    symbolic = not isinstance(p, (list, tuple, np.ndarray)) and bool(laws) and isinstance(laws[0], _SumsCache)
    if symbolic:
        import casadi as ca

    def length_eval(key, law, pattern, L):
        part = lw.partial_units(law, pattern)
        off = layout.add(key, "len", part)
        tau = p[off]
        cv = [p[off + 1 + a] for a in range(len(part))]
        ln = _param_lines(law, pattern, cv)
        A = lw._sum([v[0] for v in ln])
        B = lw._sum([v[1] for v in ln])
        f = tau * (L - A) / B
        stiff = tau / B  # the stiffness on the branch (0 while slack)
        fc = lw.critical_forces(law, pattern)
        res = [(2 * tau - 1) * (lw.slack_length(law, pattern) - L)]
        for a, j in enumerate(part):
            res.append(tau * (2 * cv[a] - 1) * (f - fc[j]) - (1 - tau))
        return f, stiff, ln, res

    for s, law in enumerate(laws):
        es = []
        for ti, tg in enumerate(spec.critical):
            part = lw.partial_units(law, tg.pattern)
            n = len(part)
            off = layout.add(("crit", s, ti), "crit", part)
            fcd = lw.critical_forces(law, tg.pattern)
            fc = [fcd[j] for j in part]
            if symbolic and n:
                # as the scalar form below, with matrix operations (a few CasADi calls per target
                # instead of ~n P): Fr = R fc, lc = (a0 + C da) + (b0 + C db) .* Fr
                base = law.base_lines(tg.pattern)
                R = ca.reshape(p[off: off + n * n], n, n).T
                Cm = ca.reshape(p[off + n * n: off + 2 * n * n], n, n).T
                Frv = ca.mtimes(R, ca.vertcat(*fc))
                a0 = lw._sum([v[0] for v in base])
                b0 = lw._sum([v[1] for v in base])
                da = ca.vertcat(*[base[j][2] for j in part])
                db = ca.vertcat(*[base[j][3] for j in part])
                lcv = a0 + ca.mtimes(Cm, da) + (b0 + ca.mtimes(Cm, db)) * Frv
                ev = (lcv - ca.DM(list(tg.targets))) * (tg.weight / 1e-3)
                es += [ev[r] for r in range(n)]
                if n > 1:
                    dv = Frv[0: n - 1] - Frv[1: n]
                    for r in range(n - 1):
                        branch_res.append((("crit", s, ti, r), dv[r]))
                continue
            Fr = [lw._sum([p[off + r * n + a] * fc[a] for a in range(n)]) for r in range(n)]
            for r, tval in enumerate(tg.targets):
                cv = [p[off + n * n + r * n + a] for a in range(n)]
                lc = lw._sum([a_ + b_ * Fr[r] for a_, b_ in _param_lines(law, tg.pattern, cv)])
                es.append(tg.weight * (lc - tval) / 1e-3)
            for r in range(n - 1):
                branch_res.append((("crit", s, ti, r), Fr[r] - Fr[r + 1]))
        for ci, cv in enumerate(spec.curves):
            for q, (L, ftarget) in enumerate(zip(cv.lengths, cv.forces, strict=True)):
                f, stiff, _, res = length_eval(("curve", s, ci, q), law, cv.pattern, L)
                val = stiff if cv.quantity == "stiffness" else f
                es.append(cv.weight * (C * val - ftarget))
                for m, r_ in enumerate(res):
                    branch_res.append((("curve", s, ci, q, m), r_))
        errors.append(es)
        if lreq is not None:
            for pi, pat in enumerate(spec.pullout_patterns()):
                f, _, ln, res = length_eval(("pull", s, pi), law, pat, lreq)
                for res_i, r_ in enumerate(res):
                    branch_res.append((("pull", s, pi, res_i), r_))
                tau = p[layout.slots[-1][2]]
                for i, m in enumerate(pat):
                    ul = ln[i][0] + ln[i][1] * f
                    lobes = range(int(m))
                    if eps is not None and m > 0:
                        lobes = [int(np.argmax(eps[s, i, : int(m)]))]
                    for j in lobes:
                        load = tau * law.lobe_k[i][j] * (ul - law.rest_active[i])
                        cons.append((f"no pull-out of {list(pat)} up to {lreq:.6g} m"
                                     + (f" (sample {s})" if len(laws) > 1 else ""),
                                     (load - law.holding_force) / law.holding_force))
        _blocked_force_constraints(spec, law, C, f" (sample {s})" if len(laws) > 1 else "",
                                   cons)
    _length_constraints(spec, la_sum, cons)
    return errors, cons, branch_res


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level writes to stdout (IPOPT) so that the CLI's stdout stays one JSON object."""
    try:
        sys.stdout.flush()
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # pragma: no cover - captured stdout
        yield
        return
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


@dataclass
class _Solve:
    z: np.ndarray
    objective: float
    success: bool
    state: dict
    active: list[tuple]
    status: str = ""
    x: np.ndarray | None = None  # the full IPOPT point (z, epigraph) and multipliers, for warm starts
    lam_x: np.ndarray | None = None
    lam_g: np.ndarray | None = None


class _NLP:
    """The NLP of one architecture: builds and solves one CasADi problem per branch state."""

    def __init__(self, spec: DesignSpec, arch: Architecture) -> None:
        self.spec, self.arch = spec, arch
        self.layout = _Layout(arch, spec.stiffness, spec.rest_active_bounds is not None,
                              spec.stroke_bounds is not None)
        self.lo, self.hi = self.layout.bounds(spec)
        self.eps, self.shift = draw_samples(spec, arch)
        self.n_solves = 0
        self._solver = None

    def laws(self, z) -> list[lw.LawUnits]:
        k, la, t = self.layout.unpack(z, self.spec)
        return [_sample_law(k, la, t, self.eps[s], self.shift[s], self.spec.holding_force)
                for s in range(self.eps.shape[0])]

    def objective_of(self, errors: list[list]):
        """``J`` of per-sample error lists (float version, for re-checks)."""
        vals = []
        for es in errors:
            e = np.asarray(es, dtype=float)
            vals.append(float(np.max(np.abs(e))) if self.spec.norm == "max" else float(e @ e))
        r = self.spec.robust
        if r is None or r.mode == "worst":
            return max(vals)
        return float(np.mean(vals))

    def _compile(self) -> None:
        """Build the one CasADi NLP of this architecture (the branch state enters as ``p``)."""
        import casadi as ca

        spec = self.spec
        n = self.layout.size
        z = ca.SX.sym("z", n)
        zl = [z[i] for i in range(n)]
        if spec.stiffness == "per_lobe":
            laws = [_SumsCache(law) for law in self.laws(zl)]
        else:  # every lobe of unit i is k_i eps_ij: sums from the unit's expression
            k_unit = [row[0] for row in self.layout.unpack(zl, spec)[0]]
            laws = [_SumsCache(law, k_unit, self.eps[s]) for s, law in enumerate(self.laws(zl))]
        _, la, t = self.layout.unpack(zl, spec)
        la_sum = lw._sum([la[i] + t[i] for i in range(len(la))])
        # p: at most 2 P^2 entries per critical target and 1 + P per length evaluation and sample;
        # the entries actually used are the first playout.size
        P, S0 = self.arch.n_units, self.eps.shape[0]
        n_len = sum(len(cv.lengths) for cv in spec.curves) + (
            len(spec.pullout_patterns()) if _l_req(spec) is not None else 0)
        p_all = ca.SX.sym("p", max(1, S0 * (2 * P * P * len(spec.critical) + (1 + P) * n_len)))
        playout = _ParamLayout()
        dominant = self.eps if spec.stiffness != "per_lobe" else None
        errors, cons, bres = _build_param(spec, laws, self.arch, la_sum, p_all, playout, dominant)
        p = p_all[0:max(1, playout.size)]
        S = len(errors)
        robust_expected = spec.robust is not None and spec.robust.mode == "expected"
        n_epi = S if robust_expected else 1
        u = ca.SX.sym("u", n_epi)
        g, lbg, ubg = [], [], []
        for s, es in enumerate(errors):
            us = u[s] if robust_expected else u[0]
            if spec.norm == "max":
                for e in es:
                    g += [e - us, -e - us]
                    lbg += [-ca.inf, -ca.inf]
                    ubg += [0.0, 0.0]
            else:
                g.append(ca.sum1(ca.vertcat(*[e * e for e in es])) - us)
                lbg.append(-ca.inf)
                ubg.append(0.0)
        for _, h in cons:
            g.append(h)
            lbg.append(-ca.inf)
            ubg.append(0.0)
        self._nb0 = len(g)
        for _, r in bres:
            g.append(r * 1e3 if not isinstance(r, float) else ca.SX(r * 1e3))
            lbg.append(-ca.inf)
            ubg.append(0.0)
        self._bkeys = [key for key, _ in bres]
        self._lbg, self._ubg = lbg, ubg
        self._ubg_free = list(ubg[: self._nb0]) + [ca.inf] * (len(ubg) - self._nb0)
        self._n_epi, self._robust_expected = n_epi, robust_expected
        self._sizes = [len(es) for es in errors]
        flat = [e for es in errors for e in es]
        self._f_err = ca.Function("errors", [z, p], [ca.vertcat(*flat) if flat else ca.SX(0, 1)])
        hs = [h if not isinstance(h, float) else ca.SX(h) for _, h in cons]
        self._f_con = ca.Function("constraints", [z, p], [ca.vertcat(*hs) if hs else ca.SX(0, 1)])
        self._playout = playout
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": 1e-11, "ipopt.acceptable_tol": 1e-9, "ipopt.max_iter": 500,
                "ipopt.constr_viol_tol": 1e-11, "ipopt.bound_relax_factor": 0.0}
        nlp = {"x": ca.vertcat(z, u), "f": ca.sum1(u) / n_epi, "p": p, "g": ca.vertcat(*g)}
        warm = dict(opts)
        warm.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6,
                     "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9,
                     "ipopt.warm_start_slack_bound_push": 1e-9})
        with _quiet_stdout():
            self._solver = ca.nlpsol("design", "ipopt", nlp, opts)
        self._warm_solver = None
        self._warm_args = (nlp, warm)  # built at the first warm start (a walk across an order)
        self._lbx = np.concatenate([self.lo, np.full(n_epi, -ca.inf if spec.norm == "max" else 0.0)])
        self._ubx = np.concatenate([self.hi, np.full(n_epi, ca.inf)])

    def errors_at(self, z: np.ndarray, state: dict) -> list[list[float]]:
        """The NLP's errors per sample at ``z`` within the order ``state`` (numeric)."""
        if self._solver is None:
            self._compile()
        flat = np.asarray(self._f_err(z, self._playout.values(state))).ravel()
        out, pos = [], 0
        for m in self._sizes:
            out.append([float(v) for v in flat[pos: pos + m]])
            pos += m
        return out

    def constraints_at(self, z: np.ndarray, state: dict) -> np.ndarray:
        """The NLP's constraints ``h`` (``<= 0`` when met) at ``z`` within the order ``state``."""
        if self._solver is None:
            self._compile()
        return np.asarray(self._f_con(z, self._playout.values(state))).ravel()

    def solve(self, z0: np.ndarray, state: dict, warm: _Solve | None = None, free: bool = False) -> _Solve:
        """IPOPT on the fixed-order NLP of ``state`` from ``z0`` (the one compiled solver).

        With ``warm`` (a previous solve of a neighbouring order at the same point) IPOPT starts
        from its primal-dual point.  With ``free`` the order inequalities are dropped (their
        upper bounds set to infinity): the expressions of ``state`` are then extrapolated beyond
        the order, and the caller re-detects the true order at the result.
        """
        if self._solver is None:
            self._compile()
        spec = self.spec
        n = self.layout.size
        pv = self._playout.values(state)
        num_err = self.errors_at(z0, state)
        u0 = [max(_err_norm(spec, es), 0.0) + 1e-3 for es in num_err]
        u0 = u0 if self._robust_expected else [max(u0)]
        solver = self._solver
        args = {"x0": np.concatenate([z0, u0]), "p": pv, "lbx": self._lbx, "ubx": self._ubx,
                "lbg": self._lbg, "ubg": self._ubg_free if free else self._ubg}
        if warm is not None and warm.x is not None:
            if self._warm_solver is None:
                import casadi as ca

                with _quiet_stdout():
                    self._warm_solver = ca.nlpsol("design_warm", "ipopt", *self._warm_args)
            solver = self._warm_solver
            x0 = warm.x.copy()
            x0[n:] = np.maximum(x0[n:], u0)  # keep the epigraph feasible for the new order
            args.update(x0=x0, lam_x0=warm.lam_x, lam_g0=warm.lam_g)
        with _quiet_stdout():
            res = solver(**args)
        self.n_solves += 1
        st = solver.stats()
        log.debug("IPOPT: %s after %s iterations", st.get("return_status"), st.get("iter_count"))
        zopt = np.clip(np.asarray(res["x"]).ravel()[:n], self.lo, self.hi)
        gval = np.asarray(res["g"]).ravel()
        lam = np.asarray(res["lam_g"]).ravel()
        nb0 = self._nb0
        active = []
        for idx, key in enumerate(self._bkeys):
            gi = gval[nb0 + idx]
            if gi > -1e-7 and abs(lam[nb0 + idx]) > 1e-10:
                active.append(key)
        # the objective of the NLP's own expressions at the returned point (IPOPT's epigraph value
        # is not tight when it stops early)
        obj = self.objective_of(self.errors_at(zopt, state))
        return _Solve(zopt, obj, bool(st["success"]), state, active, str(st.get("return_status", "")),
                      np.asarray(res["x"]).ravel(), np.asarray(res["lam_x"]).ravel(), lam)


def _err_norm(spec: DesignSpec, es: Sequence[float]) -> float:
    e = np.asarray(es, dtype=float)
    if e.size == 0:
        return 0.0
    return float(np.max(np.abs(e))) if spec.norm == "max" else float(e @ e)


def _flip(state: dict, key: tuple) -> dict:
    """The neighbouring order across an active branch inequality."""
    new = dict(state)
    kind = key[0]
    if kind == "crit":
        _, s, ti, r = key
        order = list(new[("crit", s, ti)])
        order[r], order[r + 1] = order[r + 1], order[r]
        new[("crit", s, ti)] = tuple(order)
        return new
    base = key[:-1]
    br: lw.Branch = new[base]
    m = key[-1]
    if br.kind == "slack":
        return new  # crossing to taut: re-detected from the point
    if m == 0:
        return new
    unit, c = br.lines[m - 1]
    d = br.as_dict()
    d[unit] = lw.III if c == lw.II else lw.II
    new[base] = lw.Branch("length", tuple(sorted(d.items())))
    return new


def _free_iteration(nlp: _NLP, z0: np.ndarray, max_iter: int = 8) -> tuple[np.ndarray, _Solve | None]:
    """Fixed-point iteration over orders: solve with the order inequalities dropped, re-detect the
    true order at the result, repeat; return the point of the lowest true objective seen, and the
    last solve when it ended at a fixed point that is that point (else ``None``).

    A fixed point is a KKT point of its own order with every order inequality inactive.  Far from
    the optimum this crosses many orders per solve, where the walk of :func:`_local` crosses one;
    near a kink of the piecewise law it may cycle, which the walk that follows resolves.  A local
    minimum of the problem without the order inequalities that satisfies them is a local minimum
    of the problem with them (a smaller feasible set holding the point), so the walk takes such a
    fixed point as its first solve instead of solving the same problem again from it.
    """
    z = np.asarray(z0, dtype=float)
    state = _detect_state(nlp.spec, nlp.laws([float(v) for v in z]))
    best_z, best_obj = z, nlp.objective_of(nlp.errors_at(z, state))
    fixed = None
    for _ in range(max_iter):
        sol = nlp.solve(z, state, free=True)
        true_state = _detect_state(nlp.spec, nlp.laws([float(v) for v in sol.z]), state)
        obj = nlp.objective_of(nlp.errors_at(sol.z, true_state))
        feasible = _feasible_at(nlp, sol.z, true_state)
        if feasible and obj < best_obj:
            best_z, best_obj = sol.z, obj
        if true_state == state:
            if feasible and sol.success and obj <= best_obj:  # a fixed point as good as the best
                best_z, best_obj, fixed = sol.z, obj, sol
            break
        if np.allclose(sol.z, z, rtol=1e-12, atol=0.0):
            break
        z, state = sol.z, true_state
    return best_z, fixed


def _feasible_at(nlp: _NLP, z: np.ndarray, state: dict) -> bool:
    """Constraints ``h <= 0`` of the NLP at ``z`` in its true order (a cheap pre-check)."""
    return bool(np.all(nlp.constraints_at(z, state) <= 1e-9))


def _local(nlp: _NLP, z0: np.ndarray, max_walk: int = 100) -> _Solve | None:
    """IPOPT within the order at ``z0``, then across active branch inequalities while it improves.

    The walk starts from the result of :func:`_free_iteration` from ``z0``.
    """
    z0, fixed = _free_iteration(nlp, z0)
    state = _detect_state(nlp.spec, nlp.laws([float(v) for v in z0]))
    best: _Solve | None = None
    warm: _Solve | None = None
    for _ in range(max_walk):
        if fixed is not None and fixed.state == state:
            # the free iteration's fixed point solves this order's problem already (its order
            # inequalities hold there with zero multipliers: no active one to walk across)
            sol, fixed = replace(fixed, active=[]), None
        else:
            fixed = None
            sol = nlp.solve(z0, state, warm)
        if not sol.success and warm is not None:  # the warm start failed: cold start
            sol = nlp.solve(z0, state)
        if not sol.success:  # IPOPT stopped early (often a spurious local infeasibility): warm restart
            again = nlp.solve(sol.z, _detect_state(nlp.spec, nlp.laws([float(v) for v in sol.z]), state))
            if again.success or again.objective < sol.objective:
                sol = again
        # re-detect the true order at the solution; a different one is solved again from there
        true_state = _detect_state(nlp.spec, nlp.laws([float(v) for v in sol.z]), state)
        state = sol.state
        if true_state != state:
            if best is None or sol.objective < best.objective:
                z0, state = sol.z, true_state
                continue
            break
        if best is None or sol.objective < best.objective - 1e-10 * max(1.0, abs(best.objective)):
            best = sol
        else:
            break
        if not sol.active:
            break
        z0 = sol.z
        state = _flip(state, sol.active[0])
        warm = sol
    return best


def _stiffness_neighbours(spec: DesignSpec, state: dict) -> list[dict]:
    """Orders next to ``state`` in which one unit's Class II -> III transition along a stiffness
    curve moves by one sample length, earlier or later.

    Along a curve the force rises with the length, so each partially active unit is on its Class
    II line at the first sample lengths and on its Class III line from some sample ``b`` on.  The
    neighbours put sample ``b - 1`` on Class III too (the transition moves before it) or sample
    ``b`` back on Class II (after it).  A stiffness target is discontinuous where a transition
    crosses a sample length, so these orders are the ones a local optimum of a stiffness target
    can be improved in although no order inequality is active (see :func:`_order_search`).
    """
    out = []
    for key in [k for k in state if k[0] == "curve"]:
        if key[3] != 0:
            continue
        _, s, ci, _ = key
        cv = spec.curves[ci]
        if cv.quantity != "stiffness":
            continue
        qs = [q for q in range(len(cv.lengths)) if state[("curve", s, ci, q)].kind == "length"]
        if not qs:
            continue
        units = [u for u, _ in state[("curve", s, ci, qs[0])].lines]
        for u in units:
            cls = [state[("curve", s, ci, q)].as_dict()[u] for q in qs]
            b = next((r for r, c in enumerate(cls) if c == lw.III), len(cls))
            for r, c in ((b - 1, lw.III), (b, lw.II)):
                if 0 <= r < len(cls):
                    q = qs[r]
                    d = state[("curve", s, ci, q)].as_dict()
                    d[u] = c
                    new = dict(state)
                    new[("curve", s, ci, q)] = lw.Branch("length", tuple(sorted(d.items())))
                    out.append(new)
    return out


def _order_search(nlp: _NLP, best: tuple, max_rounds: int = 20) -> tuple[tuple, int]:
    """Improve the best design of a stiffness-curve problem over neighbouring orders.

    The walk of :func:`_local` only crosses an order inequality that is active at the optimum.
    A stiffness target jumps where a class transition crosses a sample length, so a design can be
    a KKT point of its order while moving a transition across the next sample length (an
    inequality that is not active) would lower the objective.  Each round solves IPOPT in every
    order of :func:`_stiffness_neighbours` from the best point, walks on from each result with
    :func:`_local`, and keeps the best design the exact model confirms; it stops when no
    neighbour improves.  The result is then a local optimum over orders as well (no neighbouring
    order improves it), still not a certified global one.

    Parameters
    ----------
    nlp : _NLP
        The architecture's NLP.
    best : tuple
        ``(objective, _Solve, Design, Evaluation)`` of the best design so far.
    max_rounds : int
        Most rounds.

    Returns
    -------
    tuple
        The best ``(objective, _Solve, Design, Evaluation)`` and the number of improvements.
    """
    spec = nlp.spec
    improved = 0
    for _ in range(max_rounds):
        obj, sol, _, _ = best
        found = None
        for nstate in _stiffness_neighbours(spec, sol.state):
            s1 = nlp.solve(sol.z, nstate)
            if not s1.success:
                continue
            s2 = _local(nlp, s1.z) or s1
            cand = min((s1, s2), key=lambda v: v.objective)
            d = nlp.layout.design(cand.z, spec)
            ev = evaluate_exact(spec, d)
            if ev.feasible and ev.objective < (found[0] if found else obj) - 1e-9 * max(1.0, abs(obj)):
                found = (ev.objective, replace(cand, state=_detect_state(spec, nlp.laws(list(cand.z)))), d, ev)
        if found is None:
            break
        best = found
        improved += 1
    return best, improved


def _starts(nlp: _NLP, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    lo, hi = nlp.lo, nlp.hi
    out = [np.sqrt(lo * hi)]
    for _ in range(n - 1):
        out.append(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    return out


def architectures(spec: DesignSpec) -> list[Architecture]:
    """Integer choices compatible with the target patterns and within the motor-unit budget.

    Parameters
    ----------
    spec : DesignSpec
        The problem.
    """
    out = []
    budget = spec.constraints.motor_unit_budget
    pats = spec.target_patterns() + spec.pullout_patterns()
    for P, C, N in itertools.product(spec.n_units, spec.n_chains, spec.n_motor_units):
        a = Architecture(P, C, N)
        if budget is not None and a.motor_units > budget:
            continue
        if any(len(p) != P or max(p) > N for p in pats):
            continue
        if any(sum(1 for m in t.pattern if 0 < m < N) != len(t.targets) for t in spec.critical):
            continue
        if any(cv.level > P * N for cv in spec.envelopes()):
            continue
        out.append(a)
    return out


def level_patterns(arch: Architecture, level: int, identical: bool = False) -> np.ndarray:
    """Every pattern of one chain with ``level`` motor units on (``(B, P)`` integer array).

    Parameters
    ----------
    arch : Architecture
        The integers.
    level : int
        Total active motor units per chain.
    identical : bool
        Units identical: one pattern per multiset of counts (its permutations have the same
        curves); otherwise every arrangement over the units.
    """
    return enumerate_patterns(arch.n_motor_units, arch.n_units, ordered=not identical, level=level)


def pullout_patterns_for(spec: DesignSpec, arch: Architecture, identical: bool = False) -> list[tuple[int, ...]]:
    """The patterns that must hold to ``operating_max + pullout_margin`` on this architecture.

    ``spec.pullout_patterns()``, and, when they default to the targets' patterns, every pattern
    of each level-envelope target's level (all of them are commanded over the target's range).

    Parameters
    ----------
    spec : DesignSpec
        The problem.
    arch : Architecture
        The integers.
    identical : bool
        Units identical (one pattern per multiset), see :func:`level_patterns`.
    """
    out = list(spec.pullout_patterns())
    if spec.constraints.operating_max is None or spec.constraints.pullout_patterns is not None:
        return out
    for cv in spec.envelopes():
        for p in level_patterns(arch, cv.level, identical):
            t = tuple(int(m) for m in p)
            if t not in out:
                out.append(t)
    return out


def level_envelope(chain: Chain, cv, pats: np.ndarray) -> np.ndarray:
    r"""The envelope of a level target: ``max_p`` or ``min_p`` of the force (or stiffness) of the
    patterns ``pats`` at the target's lengths, for one chain (exact model).

    Parameters
    ----------
    chain : Chain
        One chain.
    cv : CurveTarget
        A target with ``level`` and ``envelope`` set.
    pats : ndarray of int, shape (B, P)
        The level's patterns (:func:`level_patterns`).
    """
    tab = chain.table(pats)
    L = np.asarray(cv.lengths, dtype=float)
    vals = tab.stiffness(L) if cv.quantity == "stiffness" else tab.force(L)
    return vals.max(axis=0) if cv.envelope == "max" else vals.min(axis=0)


def evaluate_exact(spec: DesignSpec, design: Design) -> Evaluation:
    """Objective and constraints of a design from the exact model, for every sample.

    Parameters
    ----------
    spec : DesignSpec
        The problem (targets, constraints, variation).
    design : Design
        The design to check.
    """
    eps, shift = draw_samples(spec, design.arch)
    C = design.arch.n_chains
    lreq = _l_req(spec)
    errors, crit_all, curve_all, ult_all, bfs, viol = [], [], [], [], [], []
    # identical units (one stiffness, rest length and stroke, no sampled variation): a pattern's
    # curves do not depend on which units carry its counts, so a level's multisets suffice
    identical = (eps.shape[0] == 1 and bool(np.all(eps == 1.0)) and bool(np.all(shift == 0.0))
                 and bool(np.all(design.lobe_k == design.lobe_k.flat[0]))
                 and bool(np.all(design.rest_active == design.rest_active[0]))
                 and bool(np.all(design.stroke == design.stroke[0])))
    pull_pats = pullout_patterns_for(spec, design.arch, identical) if lreq is not None else []
    for s in range(eps.shape[0]):
        chain = design.chain(eps[s], shift[s])
        es: list[float] = []
        crit, curves, ult = [], [], {}
        for tg in spec.critical:
            cl = np.asarray(chain.critical_lengths(list(tg.pattern)), dtype=float)
            cl = cl[~np.isnan(cl)]
            crit.append(cl)
            es += [tg.weight * (a - b) / 1e-3 for a, b in zip(cl, tg.targets, strict=True)]
        for cv in spec.curves:
            if cv.level is not None:
                fv = C * level_envelope(chain, cv, level_patterns(design.arch, cv.level, identical))
                curves.append(fv)
                es += [cv.weight * (a - b) for a, b in zip(fv, cv.forces, strict=True)]
                continue
            law_of = chain.stiffness if cv.quantity == "stiffness" else chain.force
            fv = C * np.asarray(law_of(np.asarray(cv.lengths), list(cv.pattern)), dtype=float)
            curves.append(fv)
            es += [cv.weight * (a - b) for a, b in zip(fv, cv.forces, strict=True)]
        tag = f" (sample {s})" if eps.shape[0] > 1 else ""
        if lreq is not None:
            for p in pull_pats:
                lu = float(chain.ultimate_length(list(p)))
                ult[p] = lu
                if lu < lreq - FEAS_TOL:
                    viol.append(f"pattern {list(p)} pulls out at {lu:.6g} m, below "
                                f"operating_max + pullout_margin = {lreq:.6g} m{tag}")
        full = [design.arch.n_motor_units] * design.arch.n_units
        lo_sum = float(np.sum(design.rest_active + shift[s] + design.stroke))
        bf = C * float(chain.force(lo_sum, full))
        bfs.append(bf)
        c = spec.constraints
        if c.blocked_force_min is not None and bf < c.blocked_force_min - FEAS_TOL:
            viol.append(f"blocked force {bf:.6g} N is below blocked_force_min = {c.blocked_force_min} N{tag}")
        if c.blocked_force_max is not None and bf > c.blocked_force_max + FEAS_TOL:
            viol.append(f"blocked force {bf:.6g} N is above blocked_force_max = {c.blocked_force_max} N{tag}")
        errors.append(es)
        crit_all.append(crit)
        curve_all.append(curves)
        ult_all.append(ult)
    rest = float(np.sum(design.rest_active + design.stroke))
    c = spec.constraints
    if c.length_min is not None and rest < c.length_min - FEAS_TOL:
        viol.append(f"rest length {rest:.6g} m is below length_min = {c.length_min} m")
    if c.length_max is not None and rest > c.length_max + FEAS_TOL:
        viol.append(f"rest length {rest:.6g} m is above length_max = {c.length_max} m")
    lo_k, hi_k = spec.stiffness_bounds
    if np.any(design.lobe_k < lo_k * (1 - 1e-12)) or np.any(design.lobe_k > hi_k * (1 + 1e-12)):
        viol.append("a lobe stiffness lies outside stiffness_bounds")
    vals = [_err_norm(spec, es) for es in errors]
    r = spec.robust
    obj = max(vals) if (r is None or r.mode == "worst") else float(np.mean(vals))
    return Evaluation(obj, np.asarray(errors, dtype=float), crit_all, curve_all, ult_all,
                      np.asarray(bfs), rest, viol)


def optimize_design(spec: DesignSpec, starts: int | None = None, seed: int | None = None,
                    certify_time: float | None = None) -> DesignResult:
    """Solve a design problem: integers enumerated, multistart IPOPT with the order walk.

    A spec with a level-envelope target, or a stiffness-curve target with one shared lobe
    stiffness and fixed rest lengths, is solved exactly in that stiffness by
    :func:`dma_opt.design.shared.shared_stiffness_design` (certified global by convexity).

    With ``certify_time`` and a single architecture that :mod:`dma_opt.design.certify` covers,
    the starts run one at a time and the certificate is computed each time the best design
    improves: the starts stop as soon as it proves the design globally optimal (so ``starts`` is
    then the largest number of starts), and a better point met by its search is polished by the
    NLP and certified again.  The result carries the certificate.

    Parameters
    ----------
    spec : DesignSpec
        The problem.
    starts : int, optional
        Starting points per architecture (default ``spec.starts``).
    seed : int, optional
        Seed of the starting points (default ``spec.seed``).
    certify_time : float, optional
        Budget (s) of each certificate run; ``None``: no certificate here (see
        :func:`dma_opt.design.certify.certify_design`).

    Returns
    -------
    DesignResult
        The best design found, re-checked with the exact model.

    Raises
    ------
    InfeasibleError
        No architecture admits a design meeting every constraint; the message names the
        constraints that cannot hold together.
    """
    from dma_opt.design.shared import applicable as shared_applicable

    if spec.envelopes() or (not shared_applicable(spec)
                            and any(cv.quantity == "stiffness" for cv in spec.curves)):
        # level envelopes, and stiffness curves with one shared stiffness (the branch and bound
        # cannot certify those): solved exactly in k, global by convexity
        from dma_opt.design.shared import shared_stiffness_design

        return shared_stiffness_design(spec)
    t0 = time.perf_counter()
    n_starts = spec.starts if starts is None else starts
    seed = spec.seed if seed is None else seed
    archs = architectures(spec)
    if not archs:
        raise InfeasibleError(
            f"{spec.source}: no integer choice fits: every (n_units, n_chains, n_motor_units) in "
            f"{list(spec.n_units)} x {list(spec.n_chains)} x {list(spec.n_motor_units)} either exceeds "
            f"motor_unit_budget = {spec.constraints.motor_unit_budget} or cannot realise the target "
            "patterns")
    best: tuple | None = None
    candidates = []
    n_solves = 0
    early = certify_time is not None and len(archs) == 1
    if early:
        from dma_opt.design.certify import applicable

        early = not applicable(spec)
    cert = None
    for arch in archs:
        nlp = _nlp_for(spec, arch)
        solves0 = nlp.n_solves
        results = []
        n_run = 0
        for z0 in _starts(nlp, n_starts, seed):
            n_run += 1
            sol = _local(nlp, z0)
            if sol is None:
                continue
            d = nlp.layout.design(sol.z, spec)
            ev = evaluate_exact(spec, d)
            if not ev.feasible:
                continue
            improved = not results or ev.objective < min(r[0] for r in results)
            results.append((ev.objective, sol, d, ev))
            if early and improved:
                cert, extra = _certify_incumbent(nlp, results, certify_time, t0)
                results += extra
                if cert.kind == "global" and cert.better_design is None:
                    break
        n_solves += nlp.n_solves - solves0
        if not results:
            candidates.append({"architecture": arch, "objective": None,
                               "status": "infeasible"})
            log.info("architecture %s: no feasible design from %d starts", arch, n_starts)
            continue
        results.sort(key=lambda r: r[0])
        if any(cv.quantity == "stiffness" for cv in spec.curves):
            # a discontinuous target: search the neighbouring orders of the best design too
            s0 = nlp.n_solves
            top, n_better = _order_search(nlp, results[0])
            n_solves += nlp.n_solves - s0
            if n_better:
                results.insert(0, top)
            order_moves = n_better
        else:
            order_moves = None
        obj = results[0][0]
        hits = sum(1 for r in results if r[0] <= obj + 1e-6 * max(abs(obj), 1e-9) + 1e-12)
        candidates.append({"architecture": arch, "objective": obj, "status": "feasible",
                           "starts_at_best": hits, "starts": n_run, "order_moves": order_moves})
        log.info("architecture %s: objective %.9g (%d/%d starts)", arch, obj, hits, n_run)
        if best is None or obj < best[0]:
            best = (obj, results[0][1], results[0][2], results[0][3], hits, n_run)
    if best is None:
        raise InfeasibleError(_diagnose(spec, archs))
    obj, sol, d, ev, hits, ns = best
    return DesignResult(spec, d, ev, sol.objective, candidates, n_solves,
                        time.perf_counter() - t0, hits, ns, cert if early else None)


def _certify_incumbent(nlp: _NLP, results: list, certify_time: float, t0: float,
                       rounds: int = 3) -> tuple:
    """Certify the best design so far; polish (and certify again) from a better point it meets.

    Returns the last certificate and the designs the polishing added to ``results``.
    """
    from dma_opt.design.certify import certify

    extra: list = []
    cert = None
    for _ in range(rounds + 1):
        allr = sorted(results + extra, key=lambda r: r[0])
        obj, sol, d, ev = allr[0]
        probe = DesignResult(nlp.spec, d, ev, sol.objective, [], nlp.n_solves,
                             time.perf_counter() - t0, 1, 1)
        cert = certify(probe, time_limit=certify_time)
        if cert.better_design is None:
            break
        z0 = np.clip(np.asarray(cert.better_design, dtype=float) / K_SCALE, nlp.lo, nlp.hi)
        s2 = _local(nlp, z0)
        if s2 is None:
            break
        d2 = nlp.layout.design(s2.z, nlp.spec)
        ev2 = evaluate_exact(nlp.spec, d2)
        if not (ev2.feasible and ev2.objective < obj):
            break
        extra.append((ev2.objective, s2, d2, ev2))
    return cert, extra


_NLP_CACHE: dict = {}


def _nlp_for(spec: DesignSpec, arch: Architecture) -> _NLP:
    """The compiled NLP of ``(spec, arch)``, reused between the multistart and later polishing."""
    try:
        key = (hash(spec), spec, arch)
    except TypeError:  # pragma: no cover - an unhashable spec field
        return _NLP(spec, arch)
    nlp = _NLP_CACHE.get(key)
    if nlp is None:
        if len(_NLP_CACHE) >= 8:
            _NLP_CACHE.pop(next(iter(_NLP_CACHE)))
        nlp = _NLP_CACHE[key] = _NLP(spec, arch)
    return nlp


def polish_from(result: DesignResult, k: np.ndarray) -> DesignResult:
    """Run the NLP (with its order walk) from a given stiffness point and keep it if better.

    Used when the certificate's search meets a point better than the multistart's design: the
    NLP is started there, so the design reported is again a KKT point (re-checked exactly).

    Parameters
    ----------
    result : DesignResult
        The current design.
    k : ndarray
        Stiffness design variables in N/m (one shared value or one per unit).
    """
    spec, arch = result.spec, result.design.arch
    nlp = _nlp_for(spec, arch)
    n0 = nlp.n_solves
    z0 = np.clip(np.asarray(k, dtype=float) / K_SCALE, nlp.lo, nlp.hi)
    t0 = time.perf_counter()
    sol = _local(nlp, z0)
    if sol is None:
        return result
    d = nlp.layout.design(sol.z, spec)
    ev = evaluate_exact(spec, d)
    elapsed = result.solve_time_s + time.perf_counter() - t0
    if ev.feasible and ev.objective < result.evaluation.objective:
        cands = [dict(c) for c in result.candidates]
        for c in cands:
            if c["architecture"] == arch:
                c["objective"] = ev.objective
                c["note"] = "improved from the certificate's point"
        return DesignResult(spec, d, ev, sol.objective, cands, result.n_solves + nlp.n_solves - n0,
                            elapsed, 0, result.n_starts)
    return result


def _diagnose(spec: DesignSpec, archs: list[Architecture]) -> str:
    """Which constraints conflict: minimise their total violation and name the violated ones."""
    import casadi as ca

    msgs = []
    for arch in archs[:4]:
        nlp = _NLP(spec, arch)
        best = None
        for z0 in _starts(nlp, max(3, min(spec.starts, 6)), spec.seed):
            state = _detect_state(spec, nlp.laws([float(v) for v in z0]))
            n = nlp.layout.size
            z = ca.SX.sym("z", n)
            laws = nlp.laws([z[i] for i in range(n)])
            _, la, t = nlp.layout.unpack([z[i] for i in range(n)], spec)
            _, cons, _ = _build(spec, laws, state, arch, lw._sum([la[i] + t[i] for i in range(len(la))]))
            if not cons:
                continue
            names = sorted({nm for nm, _ in cons})
            v = ca.SX.sym("v", len(names))
            g = [h - v[names.index(nm)] for nm, h in cons]
            with _quiet_stdout():
                solver = ca.nlpsol("phase1", "ipopt", {"x": ca.vertcat(z, v), "f": ca.sum1(v),
                                                       "g": ca.vertcat(*g)},
                                   {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})
                res = solver(x0=np.concatenate([z0, np.ones(len(names))]),
                             lbx=np.concatenate([nlp.lo, np.zeros(len(names))]),
                             ubx=np.concatenate([nlp.hi, np.full(len(names), ca.inf)]),
                             lbg=-ca.inf, ubg=0.0)
            vv = np.asarray(res["x"]).ravel()[n:]
            tot = float(np.sum(vv))
            if best is None or tot < best[0]:
                zz = np.asarray(res["x"]).ravel()[:n]
                gv = np.asarray(res["g"]).ravel()
                tight = sorted({nm for (nm, _), gi, in zip(cons, gv, strict=True)
                                if gi + vv[names.index(nm)] > -1e-6})
                best = (tot, [nm for nm, x in zip(names, vv, strict=True) if x > 1e-7], tight, zz)
        if best is None:
            continue
        _, violated, tight, zz = best
        bounds_hit = []
        lo, hi = nlp.lo, nlp.hi
        if np.any(np.isclose(zz[: nlp.layout.n_k], lo[: nlp.layout.n_k])):
            bounds_hit.append("stiffness_bounds (lower)")
        if np.any(np.isclose(zz[: nlp.layout.n_k], hi[: nlp.layout.n_k])):
            bounds_hit.append("stiffness_bounds (upper)")
        others = [t for t in tight if t not in violated]
        msgs.append(f"n_units={arch.n_units}, n_chains={arch.n_chains}, n_motor_units={arch.n_motor_units}: "
                    f"cannot meet {'; '.join(violated) or 'the constraints'}"
                    + (f" together with {'; '.join(others + bounds_hit)}" if others or bounds_hit else ""))
    if not msgs:
        return f"{spec.source}: no feasible design found"
    return f"{spec.source}: infeasible spec: " + " | ".join(msgs)


def fmt_len(x: float) -> str:
    """A length in mm for reports.

    Parameters
    ----------
    x : float
        Length in m.
    """
    return f"{x * 1e3:.4f} mm" if math.isfinite(x) else str(x)
