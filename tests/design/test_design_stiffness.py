"""Widest stiffness range and fewest motor units: the breakpoint enumeration against a dense
brute-force scan of the lobe stiffness with the exact model, and the scaling law it rests on."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dma_opt.design.optimize import Architecture
from dma_opt.design.spec import spec_from_dict
from dma_opt.design.stiffness import _chain, evaluate_range, stiffness_range_design
from dma_opt.errors import ConfigError, InfeasibleError
from dma_opt.model.patterns import enumerate_patterns

SPEC = {"design": {"stiffness": "shared", "n_units": [4], "n_motor_units": [4, 6],
                   "stiffness_bounds": [60.0, 200.0]},
        "stiffness_range": {"length": 0.090, "force_window": [0.3, 1.5], "pullout_margin": 0.0005}}


def test_force_and_stiffness_scale_with_the_lobe_stiffness() -> None:
    # the law the enumeration rests on: at a fixed length F(L; c k) = c F(L; k), same for S
    spec = spec_from_dict(SPEC)
    arch = Architecture(4, 1, 6)
    pats = enumerate_patterns(6, 4)
    t1, t2 = _chain(arch, spec, 80.0).table(pats), _chain(arch, spec, 80.0 * 1.7).table(pats)
    np.testing.assert_allclose(t2.force(0.09), 1.7 * t1.force(0.09), rtol=1e-12)
    np.testing.assert_allclose(t2.stiffness(0.09), 1.7 * t1.stiffness(0.09), rtol=1e-12)
    np.testing.assert_allclose(t2.lobe_forces(0.0905), 1.7 * t1.lobe_forces(0.0905), rtol=1e-12, atol=1e-15)


def test_enumeration_beats_or_ties_a_dense_exact_scan() -> None:
    spec = spec_from_dict(SPEC)
    res = stiffness_range_design(spec)
    best = res.evaluation.ratio
    # brute force: 150 stiffness values per architecture, each evaluated with the exact model
    # (one-sided: a scan can miss a narrow interval, it can never beat a complete enumeration)
    scan = 0.0
    for N in (4, 6):
        arch = Architecture(4, 1, N)
        for k in np.geomspace(60.0, 200.0, 150):
            scan = max(scan, evaluate_range(spec, arch, float(k)).ratio)
    assert best >= scan - 1e-9
    # and the design itself, re-evaluated with the exact model at its own stiffness, has it
    again = evaluate_range(spec, res.design.arch, float(res.design.lobe_k[0, 0]))
    assert again.ratio == pytest.approx(best, rel=1e-12)
    lo, hi = res.k_interval
    for k in np.geomspace(lo, hi, 7)[1:-1]:  # the whole reported interval has the optimum
        assert evaluate_range(spec, res.design.arch, float(k)).ratio == pytest.approx(best, rel=1e-12)
    # every counted pattern is in the window and holds to length + margin
    ev = res.evaluation
    assert np.all(ev.force[ev.available] >= 0.3 - 1e-12) and np.all(ev.force[ev.available] <= 1.5 + 1e-12)
    assert np.all(ev.ultimate[ev.available] >= 0.0905 - 1e-12)


def test_fewest_motor_units_meeting_a_ratio() -> None:
    data = {**SPEC, "design": {**SPEC["design"], "n_units": [3, 4], "n_motor_units": [2, 3, 4, 5, 6],
                               "minimize": "motor_units"},
            "stiffness_range": {**SPEC["stiffness_range"], "min_ratio": 3.5}}
    spec = spec_from_dict(data)
    res = stiffness_range_design(spec)
    assert res.evaluation.ratio >= 3.5
    # every architecture with fewer motor units fails on a dense exact scan
    for row in res.candidates:
        a = row["architecture"]
        if a.motor_units < res.design.arch.motor_units:
            scan = max(evaluate_range(spec, a, float(k)).ratio for k in np.geomspace(60, 200, 120))
            assert scan < 3.5


def test_stiffness_range_infeasible_and_bad_specs() -> None:
    data = {**SPEC, "stiffness_range": {**SPEC["stiffness_range"], "force_window": [40.0, 50.0]}}
    with pytest.raises(InfeasibleError, match=r"force in \[40.0, 50.0\] N"):
        stiffness_range_design(spec_from_dict(data, "r.toml"))
    with pytest.raises(ConfigError, match='needs design.stiffness = "shared"'):
        spec_from_dict({**SPEC, "design": {"stiffness": "per_unit"}}, "r.toml")
    with pytest.raises(ConfigError, match="needs \\[stiffness_range\\] with 'min_ratio'"):
        spec_from_dict({**SPEC, "design": {**SPEC["design"], "minimize": "motor_units"}}, "r.toml")


@pytest.mark.parametrize("P, N", [(1, 1), (2, 3), (3, 6), (4, 6), (5, 2)])
def test_closed_form_profile_equals_the_exact_model(P: int, N: int) -> None:
    # the enumeration's vectorised law (force, right-derivative stiffness, largest active-lobe
    # load) against dma_opt.model.Chain on every pattern, at lengths 1 nm either side of the
    # slack length and of every breakpoint of the exact table (where the right derivative
    # changes; exactly at one, the side is a matter of the last bit of two roundings)
    from dma_opt.design.stiffness import _closed_form, _unit_profile

    rng = np.random.default_rng(P * 10 + N)
    la, t = float(rng.uniform(0.015, 0.022)), float(rng.uniform(0.002, 0.006))
    spec = spec_from_dict({"design": {"stiffness": "shared", "n_units": [P], "n_motor_units": [N],
                                      "rest_active": la, "stroke": t},
                           "stiffness_range": {"length": P * (la + 0.6137 * t), "force_window": [0.1, 1.0],
                                               "pullout_margin": 0.0004}})
    arch = Architecture(P, 1, N)
    pats = enumerate_patterns(N, P)
    tab = _chain(arch, spec, 1.0).table(pats)
    bl = tab.breaks_length[np.isfinite(tab.breaks_length)]
    lengths = np.unique(np.concatenate([bl - 1e-9, bl + 1e-9, rng.uniform(P * la * 0.98, P * (la + t) * 1.05, 40)]))
    f, s = _closed_form(pats, N, la, t, lengths)
    np.testing.assert_allclose(f, tab.force(lengths), rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(s, tab.stiffness(lengths), rtol=1e-11, atol=1e-13)
    _, phi, kap, lam = _unit_profile(spec, P, N)  # one chain at k = 1
    L, Lp = spec.stiffness_range.length, spec.stiffness_range.length + 0.0004
    np.testing.assert_allclose(phi, tab.force(L), rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(kap, tab.stiffness(L), rtol=1e-11, atol=1e-13)
    lf = np.where(tab.active, tab.lobe_forces(Lp), 0.0).reshape(len(pats), -1).max(axis=1)
    np.testing.assert_allclose(lam, lf, rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("P, N", [(1, 1), (2, 3), (3, 6), (4, 6), (4, 5)])
def test_exact_recheck_equals_the_tables_own_methods(P: int, N: int) -> None:
    # the re-check evaluates every pattern's exact table at once; it must give what the table's
    # own pattern-by-pattern methods give (force, right-derivative stiffness, ultimate length),
    # at lengths 1 nm either side of every breakpoint and at random lengths
    from dma_opt.design.stiffness import _table_at, _table_length_at

    rng = np.random.default_rng(7 * P + N)
    la, t = float(rng.uniform(0.015, 0.022)), float(rng.uniform(0.002, 0.006))
    spec = spec_from_dict({"design": {"stiffness": "shared", "n_units": [P], "n_motor_units": [N],
                                      "rest_active": la, "stroke": t},
                           "stiffness_range": {"length": P * (la + 0.5 * t), "force_window": [0.1, 1.0]}})
    tab = _chain(Architecture(P, 1, N), spec, float(rng.uniform(60, 200))).table(enumerate_patterns(N, P))
    bl = tab.breaks_length[np.isfinite(tab.breaks_length)]
    lengths = np.concatenate([bl - 1e-9, bl + 1e-9, rng.uniform(P * la * 0.98, P * (la + t) * 1.05, 20)])
    for x in lengths:
        f, s = _table_at(tab, float(x))
        np.testing.assert_allclose(f, tab.force(x), rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(s, tab.stiffness(x))
    fu = tab.ultimate_force
    fin = np.isfinite(fu)
    lu = np.where(fin, _table_length_at(tab, np.where(fin, fu, 0.0)), np.inf)
    np.testing.assert_allclose(lu, tab.ultimate_length(), rtol=1e-13, atol=0)
    # forces inside segments too: the inverse of the force law
    F = rng.uniform(0.0, 3.0, tab.n_patterns)
    L = _table_length_at(tab, F)
    for b in rng.choice(tab.n_patterns, min(10, tab.n_patterns), replace=False):
        assert L[b] == pytest.approx(float(tab.length_at_force(F[b])[b]), abs=1e-14)


@settings(max_examples=12, deadline=None, derandomize=True)
@given(length_frac=st.floats(0.2, 0.9), f_lo=st.floats(0.05, 0.6), width=st.floats(1.5, 6.0),
       margin=st.floats(0.0, 0.001), hold=st.floats(0.3, 0.8), n_list=st.sampled_from([[3, 4], [4, 5], [3, 5]]),
       bf_max=st.one_of(st.none(), st.floats(1.5, 4.0)))
def test_pruning_by_the_bound_returns_the_unpruned_optimum(length_frac, f_lo, width, margin, hold, n_list,
                                                           bf_max) -> None:
    # the bound (R_max, G_min) of every integer choice holds for its enumerated optimum, and
    # skipping the choices it rules out returns the same design as enumerating every choice;
    # both beat or tie a scan of the exact model over k
    from dma_opt.design.stiffness import _profile, _score

    la, t = 0.019, 0.004
    data = {"design": {"stiffness": "shared", "n_units": [4], "n_chains": [1, 2], "n_motor_units": n_list,
                       "stiffness_bounds": [50.0, 200.0], "holding_force": hold},
            "stiffness_range": {"length": 4 * (la + length_frac * t), "force_window": [f_lo, f_lo * width],
                                "pullout_margin": margin}}
    if bf_max is not None:
        data["constraints"] = {"blocked_force_max": bf_max}
    spec = spec_from_dict(data)
    try:
        full = stiffness_range_design(spec, prune=False)
    except InfeasibleError:
        with pytest.raises(InfeasibleError):
            stiffness_range_design(spec)
        return
    fast = stiffness_range_design(spec)
    assert fast.design.arch == full.design.arch
    assert fast.k_interval == full.k_interval
    assert (fast.evaluation.ratio, fast.evaluation.max_gap) == (full.evaluation.ratio, full.evaluation.max_gap)
    assert fast.breakpoints <= full.breakpoints
    for row in full.candidates:
        if row["status"] != "feasible":
            continue
        a = row["architecture"]
        r_max, g_min = _profile(spec, a.n_units, a.n_motor_units).bound
        assert row["ratio"] <= r_max * (1 + 1e-12)
        if round(row["ratio"], 9) == round(r_max, 9):
            assert row["max_gap"] >= g_min - 1e-12
    best = _score(full.evaluation.ratio, full.evaluation.max_gap)
    for a in {row["architecture"] for row in full.candidates}:
        for k in np.geomspace(50.0, 200.0, 25):
            ev = evaluate_range(spec, a, float(k))
            if ev.ratio == 0.0 or (bf_max is not None and ev.blocked_force > bf_max):
                continue
            assert _score(ev.ratio, ev.max_gap) >= best


@settings(max_examples=40, deadline=None, derandomize=True)
@given(P=st.integers(1, 5), N=st.integers(1, 8), la=st.floats(0.012, 0.025), t=st.floats(0.001, 0.008),
       frac=st.floats(0.0, 1.1), margin=st.floats(0.0, 0.002), seed=st.integers(0, 2**16))
def test_histogram_closed_form_equals_the_exact_model_on_random_chains(P, N, la, t, frac, margin, seed) -> None:
    # the enumeration's law in histogram form (every pattern's breakpoints in the one set q t)
    # against dma_opt.model.Chain's tables on every pattern of random chains: force and
    # right-derivative stiffness at random lengths and 1 nm either side of every exact
    # breakpoint, and the profile's force, stiffness and largest active-lobe load
    from dma_opt.design.stiffness import _closed_form, _unit_profile

    rng = np.random.default_rng(seed)
    spec = spec_from_dict({"design": {"stiffness": "shared", "n_units": [P], "n_motor_units": [N],
                                      "rest_active": la, "stroke": t},
                           "stiffness_range": {"length": P * (la + frac * t), "force_window": [0.1, 1.0],
                                               "pullout_margin": margin}})
    pats = enumerate_patterns(N, P)
    tab = _chain(Architecture(P, 1, N), spec, 1.0).table(pats)
    bl = tab.breaks_length[np.isfinite(tab.breaks_length)]
    lengths = np.unique(np.concatenate([bl - 1e-9, bl + 1e-9, rng.uniform(P * la * 0.97, P * (la + t) * 1.1, 15)]))
    f, s = _closed_form(pats, N, la, t, lengths)
    np.testing.assert_allclose(f, tab.force(lengths), rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(s, tab.stiffness(lengths), rtol=1e-11, atol=1e-13)
    _, phi, kap, lam = _unit_profile(spec, P, N)
    L = spec.stiffness_range.length
    np.testing.assert_allclose(phi, tab.force(L), rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(kap, tab.stiffness(L), rtol=1e-11, atol=1e-13)
    lf = np.where(tab.active, tab.lobe_forces(L + margin), 0.0).reshape(len(pats), -1).max(axis=1)
    np.testing.assert_allclose(lam, lf, rtol=1e-11, atol=1e-13)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(length_frac=st.floats(0.2, 0.9), f_lo=st.floats(0.05, 0.6), width=st.floats(1.5, 6.0),
       margin=st.floats(0.0, 0.001), hold=st.floats(0.3, 0.8), n_list=st.sampled_from([[3, 4], [4, 6], [2, 5]]),
       n_units=st.integers(2, 4))
def test_every_enumerated_optimum_is_what_the_exact_model_gives_in_its_interval(
        length_frac, f_lo, width, margin, hold, n_list, n_units) -> None:
    # the enumeration's ratio and largest ln-gap of every integer choice (from its boolean matrix
    # of available patterns) are those of the exact model (its own tables, evaluate_range) at
    # three stiffness values inside the interval it reports
    la, t = 0.019, 0.004
    spec = spec_from_dict({"design": {"stiffness": "shared", "n_units": [n_units], "n_chains": [1, 2],
                                      "n_motor_units": n_list, "stiffness_bounds": [50.0, 200.0],
                                      "holding_force": hold},
                           "stiffness_range": {"length": n_units * (la + length_frac * t),
                                               "force_window": [f_lo, f_lo * width], "pullout_margin": margin}})
    try:
        res = stiffness_range_design(spec, prune=False)
    except InfeasibleError:
        return
    for row in res.candidates:
        if row["status"] != "feasible":
            continue
        lo, hi = row["k_interval"]
        for k in np.geomspace(lo, hi, 5)[1:-1]:
            ev = evaluate_range(spec, row["architecture"], float(k))
            assert ev.ratio == pytest.approx(row["ratio"], rel=1e-9)
            assert ev.max_gap == pytest.approx(row["max_gap"], rel=1e-9)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(rows=st.integers(1, 12), cols=st.integers(1, 15), density=st.floats(0.05, 1.0),
       ties=st.booleans(), seed=st.integers(0, 2**16))
def test_row_gaps_equal_a_plain_loop(rows, cols, density, ties, seed) -> None:
    # the vectorised largest ln-gap per row against the definition, row by row; rows whose
    # values jump above the previous row's (where a step across rows would count) included
    from dma_opt.design.stiffness import _row_gaps

    rng = np.random.default_rng(seed)
    av = rng.random((rows, cols)) < density
    av[np.arange(rows), rng.integers(0, cols, rows)] = True  # every row has one
    lk = np.sort(rng.uniform(0.0, 3.0, cols))
    if ties:
        lk = np.round(lk, 1)  # equal values are one level
    want = []
    for r in range(rows):
        vals = lk[av[r]]
        d = np.diff(vals)
        g = float(d.max()) if d.size else 0.0
        want.append(g if g > 1e-12 else np.inf)
    np.testing.assert_array_equal(_row_gaps(av, lk), want)
    # disjoint rows in increasing order: the second row's first value is above the first's last
    if cols >= 4:
        av2 = np.zeros((2, cols), dtype=bool)
        av2[0, :2] = True
        av2[1, -2:] = True
        lk2 = np.arange(cols, dtype=float) * np.array([1.0] + [3.0] * (cols - 1))
        np.testing.assert_array_equal(_row_gaps(av2, lk2), [lk2[1] - lk2[0], lk2[-1] - lk2[-2]])


@pytest.mark.parametrize("width, hold", [(1.5, 0.5), (2.0, 0.375)])
def test_breakpoints_equal_up_to_rounding_are_one(width, hold) -> None:
    # round numbers make breakpoints equal in exact arithmetic (a pattern entering the force
    # window at the stiffness where another leaves it); rounded a few ulp apart they bounded
    # "intervals" of width 1e-16 whose set of patterns exists at no stiffness, where the
    # enumeration's ratio or gap disagreed with the exact model's (found by the test above).
    # Now every reported interval is wider than BREAK_RTOL and agrees with the exact model,
    # and the optimum is two chains of 3 x 4 motor units on [135.417, 138.889] N/m
    from dma_opt.design.stiffness import BREAK_RTOL

    spec = spec_from_dict({"design": {"stiffness": "shared", "n_units": [3], "n_chains": [1, 2],
                                      "n_motor_units": [3, 4], "stiffness_bounds": [50.0, 200.0],
                                      "holding_force": hold},
                           "stiffness_range": {"length": 3 * (0.019 + 0.5 * 0.004),
                                               "force_window": [0.5, 0.5 * width], "pullout_margin": 0.0}})
    res = stiffness_range_design(spec, prune=False)
    for row in res.candidates:
        if row["status"] == "feasible":
            lo, hi = row["k_interval"]
            assert hi > lo * (1 + BREAK_RTOL)
            ev = evaluate_range(spec, row["architecture"], float(np.sqrt(lo * hi)))
            assert ev.ratio == pytest.approx(row["ratio"], rel=1e-9)
            assert ev.max_gap == pytest.approx(row["max_gap"], rel=1e-9)
    assert res.design.arch == Architecture(3, 2, 4)
    assert res.k_interval == pytest.approx((135.41666666666666, 138.88888888888889), rel=1e-12)
    assert res.evaluation.ratio == pytest.approx(4.0, rel=1e-12)
