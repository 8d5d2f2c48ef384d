r"""One shared lobe stiffness with fixed rest lengths: the design problem solved exactly in ``k``.

When every lobe of the actuator has the stiffness ``k`` (times a sampled manufacturing factor
``eps_ij``) and the rest lengths and strokes are fixed, the chain law scales: the unit length at
force ``F`` is ``g_i(F; k) = g_i(F / k; 1)``, so at every fixed length the force, the stiffness and
every lobe's load are proportional to ``k`` (``C`` parallel chains multiply force and stiffness by
``C``).  Hence, with each term evaluated once by the exact model at ``k = 1``,

- a force or stiffness error, of one pattern or of a level's envelope (a ``max`` or ``min`` of
  proportional curves is proportional too), is affine in ``k``: ``e_j(k) = a_j k + b_j``;
- a critical-length error does not depend on ``k`` (``a_j = 0``);
- the blocked force is ``k`` times its value at ``k = 1``;
- a pattern holds to ``L_req`` without pull-out iff ``k lambda_p <= F_hold``, with ``lambda_p`` the
  largest active-lobe load at ``L_req`` for ``k = 1`` (lobe loads grow with the length);
- the total rest length does not depend on ``k``.

The feasible set is an interval ``[k_min, k_max]`` and the objective is convex in ``k``: the largest
``|e_j|`` is a maximum of affine functions, ``sum e_j^2`` a convex quadratic, and the worst case or
the mean over samples keeps convexity.  It is minimised exactly: the max norm as a linear program in
``(k, u)`` (HiGHS), the sum of squares by comparing every candidate where the minimum of a maximum of
convex quadratics can lie (each quadratic's vertex, each crossing of two, the interval's ends).
This is a global optimum by convexity (the certificate), for each integer choice; the integers are
enumerated.  The design at the optimal ``k`` is evaluated again with the exact model
(:func:`dma_opt.design.optimize.evaluate_exact`), whose numbers are reported.

This is the method for level-envelope targets (``[[curve]]`` with ``level``); other specs with one
shared stiffness and fixed rest lengths may use it too (:func:`shared_stiffness_design`).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from dma_opt.design.optimize import (
    FEAS_TOL,
    Architecture,
    Design,
    DesignResult,
    _l_req,
    architectures,
    draw_samples,
    evaluate_exact,
    pullout_patterns_for,
)
from dma_opt.design.spec import DesignSpec
from dma_opt.errors import InfeasibleError

METHOD = ("convexity in the shared lobe stiffness k: every force and stiffness is proportional to "
          "k and critical lengths do not depend on it, so each error is affine in k and the "
          "objective convex on the feasible interval of k; minimised exactly (linear program / "
          "comparison of every vertex and crossing)")


def applicable(spec: DesignSpec) -> str:
    """Empty string when :func:`shared_stiffness_design` covers the spec, else why not.

    Parameters
    ----------
    spec : DesignSpec
        The problem.
    """
    if spec.stiffness != "shared":
        return f"design.stiffness is {spec.stiffness!r}, not \"shared\""
    if spec.rest_active_bounds is not None or spec.stroke_bounds is not None:
        return "rest lengths or strokes are free"
    return ""


def _design(spec: DesignSpec, arch: Architecture, k: float) -> Design:
    P, N = arch.n_units, arch.n_motor_units
    return Design(arch, np.full((P, N), float(k)), np.full(P, spec.rest_active),
                  np.full(P, spec.stroke), spec.holding_force)


def _k_interval(spec: DesignSpec, arch: Architecture) -> tuple[float, float, list[str]]:
    """``[k_min, k_max]`` of the constraints, and the constraints that bound it (names)."""
    lo, hi = spec.stiffness_bounds
    lo_by, hi_by = ["stiffness_bounds (lower)"], ["stiffness_bounds (upper)"]
    eps, shift = draw_samples(spec, arch)
    d1 = _design(spec, arch, 1.0)
    lreq = _l_req(spec)
    c = spec.constraints
    full = [arch.n_motor_units] * arch.n_units
    for s in range(eps.shape[0]):
        chain = d1.chain(eps[s], shift[s])
        if lreq is not None:
            pats = pullout_patterns_for(spec, arch, identical=spec.robust is None)
            if pats:
                tab = chain.table(np.asarray(pats))
                lf = np.where(tab.active, tab.lobe_forces(lreq), 0.0).reshape(len(pats), -1).max(axis=1)
                for p, v in zip(pats, lf, strict=True):
                    if v > 0 and spec.holding_force / v < hi:
                        hi, hi_by = spec.holding_force / v, [f"no pull-out of {list(p)} up to {lreq:.6g} m"]
        lo_sum = float(np.sum(d1.rest_active + shift[s] + d1.stroke))
        bf1 = arch.n_chains * float(chain.force(lo_sum, full))
        if c.blocked_force_min is not None and bf1 > 0 and c.blocked_force_min / bf1 > lo:
            lo, lo_by = c.blocked_force_min / bf1, [f"blocked_force_min = {c.blocked_force_min} N"]
        if c.blocked_force_max is not None and bf1 > 0 and c.blocked_force_max / bf1 < hi:
            hi, hi_by = c.blocked_force_max / bf1, [f"blocked_force_max = {c.blocked_force_max} N"]
    rest = arch.n_units * (spec.rest_active + spec.stroke)
    if c.length_min is not None and rest < c.length_min - FEAS_TOL:
        return 1.0, 0.0, [f"length_min = {c.length_min} m (the rest length is {rest:.6g} m)"]
    if c.length_max is not None and rest > c.length_max + FEAS_TOL:
        return 1.0, 0.0, [f"length_max = {c.length_max} m (the rest length is {rest:.6g} m)"]
    return lo, hi, (lo_by + hi_by) if lo > hi else []


def _affine_errors(spec: DesignSpec, arch: Architecture) -> tuple[np.ndarray, np.ndarray]:
    """``(a, b)`` of shape (S, E): the errors are ``a k + b`` (exact model at k = 1 and k = 2)."""
    e1 = evaluate_exact(spec, _design(spec, arch, 1.0)).errors
    e2 = evaluate_exact(spec, _design(spec, arch, 2.0)).errors
    a = e2 - e1
    return a, e1 - a


def minimise(a: np.ndarray, b: np.ndarray, lo: float, hi: float, norm: str, mode: str) -> tuple[float, float]:
    r"""Minimise a convex objective of affine errors ``e_{sj}(k) = a_{sj} k + b_{sj}`` over ``[lo, hi]``.

    ``J(k) = agg_s N_s(k)`` with ``N_s = max_j |e_sj|`` (``norm = "max"``) or ``sum_j e_sj^2``, and
    ``agg`` the maximum (``mode = "worst"``) or the mean (``"expected"``).  The max norm is a linear
    program; the sum of squares is minimised by evaluating ``J`` at every point where the minimum
    of a maximum (or the mean) of convex quadratics can lie.

    Parameters
    ----------
    a, b : ndarray, shape (S, E)
        Slopes and intercepts of the errors.
    lo, hi : float
        The feasible interval of ``k`` (``lo <= hi``).
    norm : {"max", "sum_squares"}
        The error norm.
    mode : {"worst", "expected"}
        How the samples combine.

    Returns
    -------
    tuple of float
        The minimiser ``k*`` and ``J(k*)``.
    """
    S = a.shape[0]

    def J(k: np.ndarray) -> np.ndarray:
        e = a[None] * k[:, None, None] + b[None]  # (K, S, E)
        per = np.abs(e).max(axis=2, initial=0.0) if norm == "max" else (e * e).sum(axis=2)
        return per.max(axis=1) if mode == "worst" else per.mean(axis=1)

    if a.shape[1] == 0:
        return float(np.sqrt(lo * hi)), 0.0
    if norm == "max":
        from scipy.optimize import linprog

        nu = 1 if mode == "worst" else S
        # variables (k, u_1..u_nu): -u_s <= a k + b <= u_s for every error of sample s
        rows, rhs = [], []
        for s in range(S):
            us = 0 if mode == "worst" else s
            for j in range(a.shape[1]):
                r = np.zeros(1 + nu)
                r[0], r[1 + us] = a[s, j], -1.0
                rows.append(r)
                rhs.append(-b[s, j])
                r2 = np.zeros(1 + nu)
                r2[0], r2[1 + us] = -a[s, j], -1.0
                rows.append(r2)
                rhs.append(b[s, j])
        cost = np.concatenate([[0.0], np.full(nu, 1.0 / nu)])
        res = linprog(cost, A_ub=np.array(rows), b_ub=np.array(rhs),
                      bounds=[(lo, hi)] + [(0.0, None)] * nu, method="highs")
        if res.status != 0:  # pragma: no cover - a bounded feasible LP
            raise InfeasibleError(f"the linear program in k failed: {res.message}")
        cands = np.array([float(res.x[0])])
    else:
        A = (a * a).sum(axis=1)
        B = (a * b).sum(axis=1)
        C = (b * b).sum(axis=1)
        if mode == "expected":
            A, B, C = A.mean(keepdims=True), B.mean(keepdims=True), C.mean(keepdims=True)
        cands = [lo, hi]
        with np.errstate(divide="ignore", invalid="ignore"):
            cands += list(-B[A > 0] / A[A > 0])  # vertices of N_s = A k^2 + 2 B k + C
        for s in range(A.size):  # crossings N_s = N_t
            for t in range(s + 1, A.size):
                qa, qb, qc = A[s] - A[t], 2 * (B[s] - B[t]), C[s] - C[t]
                if abs(qa) > 1e-300:
                    disc = qb * qb - 4 * qa * qc
                    if disc >= 0:
                        r = np.sqrt(disc)
                        cands += [(-qb - r) / (2 * qa), (-qb + r) / (2 * qa)]
                elif abs(qb) > 1e-300:
                    cands.append(-qc / qb)
        cands = np.asarray(cands, dtype=float)
        cands = cands[np.isfinite(cands)]
    cands = np.clip(cands, lo, hi)
    vals = J(cands)
    i = int(np.argmin(vals))
    return float(cands[i]), float(vals[i])


def _diagnose_shared(spec: DesignSpec, conflicts: list[str]) -> str:
    return f"{spec.source}: infeasible spec: " + " | ".join(conflicts or ["no feasible design found"])


def shared_stiffness_design(spec: DesignSpec) -> DesignResult:
    """The globally optimal shared lobe stiffness of every integer choice, and the best of them.

    Parameters
    ----------
    spec : DesignSpec
        A spec with ``stiffness = "shared"`` and fixed rest lengths and stroke.

    Returns
    -------
    DesignResult
        The design (re-checked with the exact model) with a ``global`` certificate by convexity.

    Raises
    ------
    InfeasibleError
        No integer choice has a stiffness meeting every constraint; the message names the
        constraints that bound ``k`` from both sides.
    """
    from dma_opt.design.certify import Certificate

    why = applicable(spec)
    if why:
        raise InfeasibleError(f"{spec.source}: the exact shared-stiffness method does not apply: {why}")
    t0 = time.perf_counter()
    archs = architectures(spec)
    if not archs:
        raise InfeasibleError(
            f"{spec.source}: no integer choice fits: every (n_units, n_chains, n_motor_units) in "
            f"{list(spec.n_units)} x {list(spec.n_chains)} x {list(spec.n_motor_units)} either exceeds "
            f"motor_unit_budget = {spec.constraints.motor_unit_budget} or cannot realise the targets")
    mode = "worst" if spec.robust is None else spec.robust.mode
    best, cands, conflicts = None, [], []
    for arch in archs:
        lo, hi, bound_by = _k_interval(spec, arch)
        if lo > hi:
            cands.append({"architecture": arch, "objective": None, "status": "infeasible"})
            conflicts.append(f"n_units={arch.n_units}, n_chains={arch.n_chains}, "
                             f"n_motor_units={arch.n_motor_units}: " + " conflicts with ".join(bound_by))
            continue
        a, b = _affine_errors(spec, arch)
        k, j_model = minimise(a, b, lo, hi, spec.norm, mode)
        d = _design(spec, arch, k)
        ev = evaluate_exact(spec, d)
        if not ev.feasible:  # a bound met to rounding: step inside the interval
            k = min(max(k * (1 - 1e-12) if k >= hi else k * (1 + 1e-12), lo), hi)
            d = _design(spec, arch, k)
            ev = evaluate_exact(spec, d)
        if not ev.feasible:
            cands.append({"architecture": arch, "objective": None, "status": "infeasible",
                          "note": "; ".join(ev.violations)})
            conflicts.append(f"n_units={arch.n_units}: " + "; ".join(ev.violations))
            continue
        cands.append({"architecture": arch, "objective": ev.objective, "status": "feasible",
                      "starts_at_best": 1, "starts": 1, "k_interval": (lo, hi)})
        if best is None or ev.objective < best[0]:
            best = (ev.objective, j_model, d, ev, lo, hi)
    if best is None:
        raise InfeasibleError(_diagnose_shared(spec, conflicts))
    obj, j_model, d, ev, lo, hi = best
    elapsed = time.perf_counter() - t0
    # every integer choice was solved to its global optimum: the lower bound is the least of them
    lb = min(min(j_model, obj) if c["architecture"] == d.arch else c["objective"]
             for c in cands if c["status"] == "feasible")
    cert = Certificate("global", METHOD, float(min(lb, obj)), float(obj), float(max(0.0, obj - min(lb, obj))),
                       0, elapsed, f"feasible k in [{lo:.9g}, {hi:.9g}] N/m for the chosen integers; "
                       f"{len(archs)} integer choice(s) enumerated")
    res = DesignResult(spec, d, ev, j_model, cands, 0, elapsed, 1, 1)
    return replace(res, certificate=cert)
