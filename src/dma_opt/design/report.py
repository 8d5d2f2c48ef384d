"""Text reports and summaries of designs and fits (pure string building; the CLI writes them)."""

from __future__ import annotations

import math

import numpy as np

from dma_opt.design.identify import FitResult
from dma_opt.design.optimize import DesignResult, _l_req
from dma_opt.design.stiffness import RangeResult


def optimum_kind(result: DesignResult) -> tuple[str, str]:
    """``(kind, explanation)`` of the design's optimum: ``global``, ``global_gap`` or ``local``.

    Parameters
    ----------
    result : DesignResult
        The optimised design.
    """
    c = result.certificate
    starts = f"best of {result.n_starts} IPOPT starts ({result.starts_at_best} reached it)"
    if c is not None and getattr(c, "kind", "") == "global" and str(getattr(c, "method", "")).startswith("convexity"):
        return "global", (f"global optimum by {c.method}; objective {c.upper_bound:.9g} ({c.reason})")
    if c is not None and getattr(c, "kind", "") == "global" and getattr(c, "better_design", None) is None:
        return "global", (f"global optimum certified by {c.method}: proven lower bound "
                          f"{c.lower_bound:.9g}, gap {c.gap:.2e}, {c.boxes} boxes in {c.time_s:.2f} s")
    if c is not None and getattr(c, "kind", "") == "gap":
        return "global_gap", (f"within {c.gap:.3g} of the global optimum (proven lower bound "
                              f"{c.lower_bound:.9g} by {c.method}; {c.reason}); {starts}")
    why = getattr(c, "reason", "no certificate was computed") if c is not None else "no certificate was computed"
    moves = [c.get("order_moves") for c in result.candidates if c.get("order_moves") is not None]
    if moves:  # a stiffness target: the neighbouring orders were searched too
        if sum(moves):
            starts = (f"{result.n_starts} IPOPT starts, then the search over neighbouring orders from "
                      "the best of them")
        return "local", (f"local optimum (KKT point of the NLP within its order of class transitions, "
                         "and no neighbouring order, one class transition moved by one sample length, "
                         f"improves it; {sum(moves)} such move{'s' if sum(moves) != 1 else ''} made after the starts); "
                         f"{starts}; "
                         f"not certified globally: {why}")
    return "local", (f"local optimum (KKT point of the NLP within its order of class transitions); "
                     f"{starts}; not certified globally: {why}")


def design_summary(result: DesignResult) -> dict:
    """The JSON summary printed by ``dma-opt design``.

    Parameters
    ----------
    result : DesignResult
        The optimised design.
    """
    d, ev, a = result.design, result.evaluation, result.design.arch
    kind, expl = optimum_kind(result)
    c = result.certificate
    return {
        "status": "feasible" if ev.feasible else "infeasible",
        "objective": ev.objective,
        "nlp_objective": result.nlp_objective,
        "optimum": kind,
        "certificate": expl,
        "lower_bound": getattr(c, "lower_bound", None),
        "n_units": a.n_units, "n_chains": a.n_chains, "n_motor_units": a.n_motor_units,
        "motor_units": a.motor_units,
        "stiffness": d.lobe_k.tolist(),
        "rest_active": d.rest_active.tolist(),
        "stroke": d.stroke.tolist(),
        "critical_lengths": [c_.tolist() for c_ in ev.critical[0]],
        "blocked_force": float(ev.blocked_force[0]),
        "violations": ev.violations,
        "n_solves": result.n_solves,
        "solve_time_s": result.solve_time_s,
    }


def _f(x: float, unit: str = "", digits: int = 6) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return str(x)
    return f"{x:.{digits}g}{(' ' + unit) if unit else ''}"


def design_report(result: DesignResult, spec_path: str = "") -> str:
    """``report.md``: the design against every target and constraint, and the optimum's kind.

    Parameters
    ----------
    result : DesignResult
        The optimised design.
    spec_path : str
        The spec file named in the title.
    """
    spec, d, ev = result.spec, result.design, result.evaluation
    a = d.arch
    kind, expl = optimum_kind(result)
    out = [f"# Design report{(' for ' + spec_path) if spec_path else ''}", ""]
    out += [f"**Optimum: {kind}.** {expl}.", ""]
    out += ["## Architecture", "",
            (f"- units per chain P = {a.n_units}, chains in parallel C = {a.n_chains}, motor units per "
             f"unit N = {a.n_motor_units}: {a.motor_units} motor units"),
            f"- holding force {d.holding_force} N per active lobe", ""]
    if a.n_chains > 1:
        out += [(f"The {a.n_chains} chains are identical and driven with the same pattern; `design.toml` "
                 f"describes the equivalent single chain ({a.n_chains} x lobe stiffness, {a.n_chains} x "
                 "holding force), which has the same force, stiffness, critical and ultimate lengths."), ""]
    out += ["| unit | lobe stiffness (N/m) | rest_active (mm) | stroke (mm) | rest_inactive (mm) |",
            "|---|---|---|---|---|"]
    for i in range(a.n_units):
        ks = np.unique(np.round(d.lobe_k[i], 9))
        kt = ", ".join(f"{v:.6g}" for v in (ks if ks.size > 1 else ks[:1]))
        out.append(f"| {i} | {kt} | {d.rest_active[i] * 1e3:.6g} | {d.stroke[i] * 1e3:.6g} | "
                   f"{(d.rest_active[i] + d.stroke[i]) * 1e3:.6g} |")
    out += ["", "## Targets (exact model)", ""]
    S = len(ev.critical)
    if spec.robust is not None:
        r = spec.robust
        out += [(f"Manufacturing variation: {r.samples} sampled actuators ({r.distribution}, lobe "
                 f"stiffness spread {r.stiffness_spread:g}, rest spread {r.rest_spread:g} m, seed "
                 f"{r.seed}); objective = {r.mode} case over the samples; constraints hold for every "
                 "sample. The columns give sample 0 and the worst over the samples."), ""]
    if spec.critical:
        out += ["| pattern | target (mm) | achieved (mm) | error (mm) |" + (" worst over samples (mm) |" if S > 1 else ""),
                "|---|---|---|---|" + ("---|" if S > 1 else "")]
        for t, tg in enumerate(spec.critical):
            for r_, tv in enumerate(tg.targets):
                vals = np.array([ev.critical[s][t][r_] for s in range(S)])
                row = (f"| {list(tg.pattern)} | {tv * 1e3:.4f} | {vals[0] * 1e3:.4f} | "
                       f"{(vals[0] - tv) * 1e3:+.4f} |")
                if S > 1:
                    row += f" {np.max(np.abs(vals - tv)) * 1e3:.4f} |"
                out.append(row)
        out.append("")
    for quantity, unit in (("force", "N"), ("stiffness", "N/m")):
        rows_c = [(c, cv) for c, cv in enumerate(spec.curves) if cv.quantity == quantity]
        if not rows_c:
            continue
        out += [f"| pattern | length (mm) | target {quantity} ({unit}) | {quantity} ({unit}) | error ({unit}) |",
                "|---|---|---|---|---|"]
        for c, cv in rows_c:
            for q, (L, ft) in enumerate(zip(cv.lengths, cv.forces, strict=True)):
                fv = ev.curve_forces[0][c][q]
                out.append(f"| {cv.label} | {L * 1e3:.3f} | {ft:.5g} | {fv:.5g} | {fv - ft:+.4g} |")
        out.append("")
    out += [(f"Objective ({spec.norm} of weighted errors; mm for lengths, N for forces, N/m for stiffnesses): "
             f"**{ev.objective:.9g}** from the exact model; the "
             f"{'affine model in k' if str(getattr(result.certificate, 'method', '')).startswith('convexity') else 'NLP'} "
             f"reported {result.nlp_objective:.9g} "
             f"(difference {abs(ev.objective - result.nlp_objective):.1e})."), ""]
    out += ["## Constraints (exact model)", ""]
    lreq = _l_req(spec)
    cons = spec.constraints
    rows = []
    if lreq is not None:
        for p in ev.ultimate[0]:  # the spec's pull-out patterns (and a level envelope's)
            lu = min(ev.ultimate[s][p] for s in range(S))
            rows.append(((f"no pull-out of {list(p)} up to {lreq * 1e3:.4f} mm "
                          f"(operating_max {cons.operating_max * 1e3:.4f} + margin {cons.pullout_margin * 1e3:.4f})"),
                         f"ultimate length {lu * 1e3:.4f} mm" + (" (shortest over samples)" if S > 1 else ""),
                         f"{(lu - lreq) * 1e3:+.4f} mm"))
    bf = ev.blocked_force
    if cons.blocked_force_min is not None:
        rows.append((f"blocked force >= {cons.blocked_force_min} N", f"{bf.min():.5g} N", f"{bf.min() - cons.blocked_force_min:+.4g} N"))
    if cons.blocked_force_max is not None:
        rows.append((f"blocked force <= {cons.blocked_force_max} N", f"{bf.max():.5g} N", f"{cons.blocked_force_max - bf.max():+.4g} N"))
    if cons.length_min is not None:
        rows.append((f"rest length >= {cons.length_min * 1e3:.4f} mm", f"{ev.rest_length * 1e3:.4f} mm", f"{(ev.rest_length - cons.length_min) * 1e3:+.4f} mm"))
    if cons.length_max is not None:
        rows.append((f"rest length <= {cons.length_max * 1e3:.4f} mm", f"{ev.rest_length * 1e3:.4f} mm", f"{(cons.length_max - ev.rest_length) * 1e3:+.4f} mm"))
    if cons.motor_unit_budget is not None:
        rows.append((f"motor units <= {cons.motor_unit_budget}", f"{a.motor_units}", f"{cons.motor_unit_budget - a.motor_units:+d}"))
    lo, hi = spec.stiffness_bounds
    rows.append((f"lobe stiffness in [{lo:g}, {hi:g}] N/m", f"[{d.lobe_k.min():.6g}, {d.lobe_k.max():.6g}]",
                 f"{min(d.lobe_k.min() - lo, hi - d.lobe_k.max()):+.4g} N/m"))
    if rows:
        out += ["| constraint | value | margin |", "|---|---|---|"]
        out += [f"| {a_} | {b_} | {c_} |" for a_, b_, c_ in rows]
        out.append("")
    out.append("All constraints hold." if ev.feasible else "**Violated:** " + "; ".join(ev.violations))
    out += ["", f"Blocked force (all motor units on, at the all-off rest length): {bf[0]:.5g} N.", ""]
    c_ = result.certificate
    out += ["## Integer choices", "", "| P | C | N | motor units | status | objective | starts at best |", "|---|---|---|---|---|---|---|"]
    for row in result.candidates:
        ar = row["architecture"]
        obj = "" if row["objective"] is None else f"{row['objective']:.9g}"
        hits = row.get("starts_at_best", "")
        if row.get("order_moves"):  # the best came from the search over orders, not a start
            out.append(f"| {ar.n_units} | {ar.n_chains} | {ar.n_motor_units} | {ar.motor_units} | "
                       f"{row['status']} | {obj} | none: {row['order_moves']} order move"
                       f"{'s' if row['order_moves'] > 1 else ''} from the best of {row.get('starts', '')} |")
            continue
        out.append(f"| {ar.n_units} | {ar.n_chains} | {ar.n_motor_units} | {ar.motor_units} | "
                   f"{row['status']} | {obj} | {hits}/{row.get('starts', '')} |")
    exact_k = c_ is not None and str(getattr(c_, "method", "")).startswith("convexity")
    out += ["", (f"Solved exactly in the shared lobe stiffness in {result.solve_time_s:.2f} s (no NLP)."
                 if exact_k else f"{result.n_solves} IPOPT solves in {result.solve_time_s:.2f} s "
                 "(certificate included when it ran with the starts).")]
    if result.certificate is not None and result.n_starts < spec.starts and not exact_k:
        out.append(f"The starts stopped after {result.n_starts} of {spec.starts}: the certificate had "
                   "proven the design globally optimal.")
    out.append("")
    c = result.certificate
    if c is not None:
        out += ["## Certificate", "", f"- method: {c.method}", f"- kind: {c.kind}",
                f"- proven lower bound: {_f(c.lower_bound)}", f"- best exactly-checked objective: {_f(c.upper_bound)}",
                f"- gap: {_f(c.gap)}", f"- boxes: {c.boxes}, time {c.time_s:.2f} s"]
        if c.reason:
            out.append(f"- note: {c.reason}")
        out.append("")
    return "\n".join(out)


def fit_report(fit: FitResult, data_path: str = "") -> str:
    """The fit's text report: parameters with intervals, residuals, identifiability, pull-out.

    Parameters
    ----------
    fit : FitResult
        The fit.
    data_path : str
        The data file named in the title.
    """
    out = [f"# Fit report{(' for ' + data_path) if data_path else ''}", ""]
    n = fit.residuals.size
    used = int(fit.used.sum())
    out += [(f"{used} of {n} points used; {fit.pullout_excluded} excluded as beyond the fitted "
             f"pull-out length. Residual RMS {fit.rms:.4g} N, sigma {fit.sigma:.4g} N. "
             f"{fit.nfev} model evaluations ({fit.status})."), ""]
    out += ["| parameter | estimate | std. error | 95 % interval |", "|---|---|---|---|"]
    for name, v, s, lo, hi in zip(fit.names, fit.values, fit.std, fit.ci_low, fit.ci_high, strict=True):
        unit = "N/m" if name.startswith("stiffness") else "m"
        iv = "not identified" if not math.isfinite(s) else f"[{lo:.8g}, {hi:.8g}]"
        out.append(f"| {name} | {v:.8g} {unit} | {s:.3g} | {iv} |")
    out += ["", "## Identifiability", ""]
    sv = fit.singular_values
    if sv.size:
        out.append(f"Singular values of the scaled Jacobian: largest {sv[0]:.3g}, smallest {sv[-1]:.3g} "
                   f"(ratio {sv[-1] / sv[0] if sv[0] > 0 else 0:.2e}).")
    if fit.unidentified:
        out += [""] + [f"- {u}" for u in fit.unidentified]
    else:
        out += ["", "Every parameter is determined by the data."]
    if fit.correlated:
        out += ["", "Strongly correlated pairs (|r| > 0.99):"]
        out += [f"- {a} and {b}: {r:+.4f}" for a, b, r in fit.correlated]
    out += ["", "## Pull-out", "",
            (f"Largest active-lobe force carried at a used point: {fit.holding_force_lower_bound:.4g} N "
             "(the holding force is at least this).")]
    hold = [float(np.max(u.f_hold)) for u in fit.units]
    if hold and fit.holding_force_lower_bound > max(hold) + 1e-9:
        out.append(f"This exceeds the configured holding force {max(hold):g} N: the configuration "
                   "under-states it.")
    out += ["", "## Residuals", "",
            f"max |residual| {np.max(np.abs(fit.residuals[fit.used])):.4g} N over used points."]
    return "\n".join(out) + "\n"


def fit_summary(fit: FitResult) -> dict:
    """The JSON summary printed by ``dma-opt fit``.

    Parameters
    ----------
    fit : FitResult
        The fit.
    """
    return {
        "status": "converged",
        "parameters": {n: float(v) for n, v in zip(fit.names, fit.values, strict=True)},
        "std": {n: float(s) for n, s in zip(fit.names, fit.std, strict=True)},
        "rms_N": fit.rms,
        "points": int(fit.residuals.size),
        "points_used": int(fit.used.sum()),
        "pullout_excluded": fit.pullout_excluded,
        "unidentified": fit.unidentified,
        "holding_force_lower_bound_N": fit.holding_force_lower_bound,
    }


def _n_enumerated(result: RangeResult) -> int:
    """Integer choices whose stiffness intervals were enumerated (not ruled out or skipped)."""
    return sum(1 for c in result.candidates if c["status"] in ("feasible", "infeasible"))


def range_summary(result: RangeResult) -> dict:
    """The JSON summary of a stiffness-range (or fewest-motor-units) design.

    Parameters
    ----------
    result : RangeResult
        The enumerated design.
    """
    d, ev, a = result.design, result.evaluation, result.design.arch
    return {
        "status": "feasible",
        "objective": result.objective,
        "stiffness_ratio": ev.ratio,
        "max_log_gap": ev.max_gap,
        "stiffness_levels": ev.n_levels,
        "available_patterns": int(ev.available.sum()),
        "optimum": "global",
        "certificate": (f"exact enumeration of {result.breakpoints} stiffness intervals between "
                        f"breakpoints over {_n_enumerated(result)} integer choices, the other "
                        f"{len(result.candidates) - _n_enumerated(result)} ruled out by a bound"),
        "n_units": a.n_units, "n_chains": a.n_chains, "n_motor_units": a.n_motor_units,
        "motor_units": a.motor_units,
        "stiffness": float(d.lobe_k[0, 0]),
        "stiffness_interval": list(result.k_interval),
        "blocked_force": ev.blocked_force,
        "solve_time_s": result.solve_time_s,
    }


def range_report(result: RangeResult, spec_path: str = "") -> str:
    """``report.md`` of a stiffness-range design.

    Parameters
    ----------
    result : RangeResult
        The enumerated design.
    spec_path : str
        The spec file named in the title.
    """
    spec, d, ev, a = result.spec, result.design, result.evaluation, result.design.arch
    sr = spec.stiffness_range
    assert sr is not None
    out = [f"# Design report{(' for ' + spec_path) if spec_path else ''}", ""]
    goal = ("the fewest motor units with a stiffness ratio of at least "
            f"{sr.min_ratio:g}" if result.objective == "motor_units"
            else "the widest stiffness range, then the most even spread")
    out += [(f"Goal: {goal} at {sr.length * 1e3:.3f} mm, counting the patterns whose bundle force "
             f"there lies in [{sr.force_window[0]:g}, {sr.force_window[1]:g}] N and that do not pull "
             f"out up to {(sr.length + sr.pullout_margin) * 1e3:.3f} mm."), ""]
    out += [(f"**Optimum: global.** Exact enumeration: with identical units of one lobe stiffness "
             "the forces, stiffnesses and lobe loads at a fixed length are proportional to it, so "
             "the set of counted patterns changes only at finitely many stiffness values; one "
             f"stiffness inside each of the {result.breakpoints} intervals between them was evaluated "
             "(with the chain law in closed form, vectorised over the patterns and tested against "
             f"the exact model) for {_n_enumerated(result)} of the {len(result.candidates)} integer "
             + ("choices, in increasing number of motor units; each of the others has more motor "
                "units than the chosen one (status \"not needed\" below) or cannot reach the ratio "
                "(\"infeasible (bound ...)\": no design of it has a ratio above that of its "
                "stiffest to its most compliant taut pattern). The "
                if result.objective == "motor_units" else
                "choices; no design of the others can beat the chosen one (its ratio is at most the "
                "ratio of its stiffest to its most compliant taut pattern, and at that ratio its "
                "largest ln-gap is at least theirs; a tie goes to the fewer motor units: status "
                "\"ruled out by its bound\" below). The ")
             + "chosen design was evaluated again with the exact model, whose numbers are reported "
             "below."), ""]
    out += ["## Design", "",
            (f"- units per chain P = {a.n_units}, chains in parallel C = {a.n_chains}, motor units "
             f"per unit N = {a.n_motor_units}: {a.motor_units} motor units"),
            (f"- lobe stiffness {d.lobe_k[0, 0]:.6g} N/m (the same optimum holds on "
             f"[{result.k_interval[0]:.6g}, {result.k_interval[1]:.6g}] N/m; the design takes its "
             "geometric middle)"),
            (f"- rest_active {spec.rest_active * 1e3:g} mm, stroke {spec.stroke * 1e3:g} mm, holding "
             f"force {spec.holding_force:g} N"),
            f"- blocked force {ev.blocked_force:.5g} N", ""]
    K = ev.stiffness[ev.available]
    out += ["## Available stiffness (exact model)", "",
            (f"{int(ev.available.sum())} patterns counted, {ev.n_levels} distinct stiffness values from "
             f"{K.min():.5g} to {K.max():.5g} N/m: ratio **{ev.ratio:.6g}**, largest gap between "
             f"neighbouring values {ev.max_gap:.4g} in ln K (a factor {np.exp(ev.max_gap):.4g})."), "",
            "| pattern | force (N) | stiffness (N/m) | ultimate length (mm) |", "|---|---|---|---|"]
    order = np.argsort(ev.stiffness[ev.available], kind="stable")
    idx = np.flatnonzero(ev.available)[order]
    for b in idx:
        out.append(f"| {list(map(int, ev.patterns[b]))} | {ev.force[b]:.4g} | {ev.stiffness[b]:.5g} | "
                   f"{ev.ultimate[b] * 1e3:.4f} |")
    out += ["", "## Integer choices", "", "| P | C | N | motor units | status | ratio | largest ln-gap |",
            "|---|---|---|---|---|---|---|"]
    for row in result.candidates:
        ar = row["architecture"]
        ratio = "" if row.get("ratio") is None else f"{row['ratio']:.6g}"
        gap = "" if row.get("max_gap") is None else f"{row['max_gap']:.4g}"
        if row.get("bound") is not None:  # ruled out: what the bound allows at most
            ratio = f"at most {row['bound'][0]:.6g}"
            gap = f"at least {row['bound'][1]:.4g} at that ratio"
        out.append(f"| {ar.n_units} | {ar.n_chains} | {ar.n_motor_units} | {ar.motor_units} | "
                   f"{row['status']} | {ratio} | {gap} |")
    out += ["", f"Solved in {result.solve_time_s:.2f} s.", ""]
    return "\n".join(out)
