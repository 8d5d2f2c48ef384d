"""Identification: recovery of known parameters from synthetic force-length data (noise-free to
1e-9, noisy within the fit's own intervals), pull-out, identifiability and non-convergence."""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.design import FitSettings, Measurements, fit_parameters, synthesize
from dma_opt.errors import InfeasibleError
from dma_opt.model import Chain, UnitParams

TRUE_K = (98.0, 110.0, 104.0, 95.0)
TRUE_T = (0.0041, 0.0039, 0.0040, 0.0042)
TRUE_LA = 0.0191
PATTERNS = [[4, 0, 1, 3], [6, 2, 0, 0], [3, 3, 1, 1], [2, 2, 2, 2], [0, 0, 0, 0], [5, 1, 0, 2]]
LENGTHS = np.linspace(0.075, 0.100, 40)


def _true_chain(per_lobe: np.ndarray | None = None) -> Chain:
    units = []
    for i in range(4):
        k = TRUE_K[i] if per_lobe is None else tuple(per_lobe[i])
        units.append(UnitParams(stiffness=k, rest_active=TRUE_LA, rest_inactive=TRUE_LA + TRUE_T[i]))
    return Chain(units)


def _truth_vector() -> np.ndarray:
    return np.array([*TRUE_K, TRUE_LA, *TRUE_T])


BASE = [UnitParams()] * 4  # the default actuator as the starting point


def test_noise_free_recovery_to_1e9() -> None:
    data = synthesize(_true_chain(), PATTERNS, LENGTHS)  # stops at each pattern's pull-out
    fit = fit_parameters(data, BASE)
    np.testing.assert_allclose(fit.values, _truth_vector(), rtol=1e-9)
    assert fit.rms < 1e-12 and fit.unidentified == [] and fit.pullout_excluded == 0
    # the data stop at pull-out: the largest active-lobe force is at most the holding force
    assert 0.45 < fit.holding_force_lower_bound <= 0.5 + 1e-12


def test_noisy_fit_is_within_its_own_intervals() -> None:
    data = synthesize(_true_chain(), PATTERNS, LENGTHS, noise=0.004, seed=11)
    fit = fit_parameters(data, BASE)
    z = (fit.values - _truth_vector()) / fit.std
    assert np.all(np.abs(z) < 3.0), dict(zip(fit.names, z, strict=True))
    assert fit.sigma == pytest.approx(0.004, rel=0.15)


def test_interval_coverage_over_noise_replicates() -> None:
    # 95 % intervals: over 30 replicates each parameter is covered at least 24 times
    # (binomial(30, 0.95) is below 25 with probability 1.6e-3)
    truth = _truth_vector()
    pats = PATTERNS[:4]
    L = np.linspace(0.075, 0.100, 20)
    covered = np.zeros(truth.size, dtype=int)
    for seed in range(30):
        data = synthesize(_true_chain(), pats, L, noise=0.004, seed=1000 + seed)
        fit = fit_parameters(data, BASE)
        covered += (fit.ci_low <= truth) & (truth <= fit.ci_high)
    assert np.all(covered >= 24), covered


def test_points_beyond_pullout_are_recognised() -> None:
    chain = _true_chain()
    good = synthesize(chain, PATTERNS, LENGTHS)
    # beyond pull-out the weakest active lobe drops: the measured force follows another pattern;
    # append such points for [4, 0, 1, 3] (its ultimate length is inside the sweep)
    tab = chain.table([4, 0, 1, 3])
    lu = float(tab.ultimate_length()[0])
    Lb = np.linspace(lu + 0.0005, lu + 0.004, 8)
    fb = chain.table([3, 0, 1, 3]).force(Lb)[0]
    mask = chain.active_masks(np.array([4, 0, 1, 3]))[0]
    data = Measurements(np.concatenate([good.length, Lb]), np.concatenate([good.force, fb]),
                        np.concatenate([good.masks, np.repeat(mask, Lb.size, axis=0)]),
                        np.zeros(good.length.size + Lb.size, dtype=int))
    fit = fit_parameters(data, BASE)
    assert fit.pullout_excluded == Lb.size
    assert not fit.used[-Lb.size:].any() and fit.used[:-Lb.size].all()
    np.testing.assert_allclose(fit.values, _truth_vector(), rtol=1e-9)
    # without the exclusion the same data bias the fit
    biased = fit_parameters(data, BASE, FitSettings(exclude_pullout=False))
    assert np.max(np.abs(biased.values / _truth_vector() - 1)) > 1e-3


def test_per_unit_rest_lengths_are_reported_unidentified() -> None:
    data = synthesize(_true_chain(), PATTERNS, LENGTHS)
    fit = fit_parameters(data, BASE, FitSettings(shared_rest_active=False))
    # only the sum of the active rest lengths is determined: 3 free directions among 4 units
    assert len(fit.unidentified) == 3
    assert all("rest_active" in u for u in fit.unidentified)
    for i in range(4):
        assert not np.isfinite(fit.std[fit.names.index(f"rest_active[{i}]")])
    la_sum = sum(fit.values[fit.names.index(f"rest_active[{i}]")] for i in range(4))
    assert la_sum == pytest.approx(4 * TRUE_LA, rel=1e-9)
    np.testing.assert_allclose(fit.values[:4], TRUE_K, rtol=1e-9)


def test_per_lobe_stiffness_from_motor_unit_choices() -> None:
    # the paper's Section 4 protocol: the same level with different motor units switched on
    rng = np.random.default_rng(5)
    kl = rng.uniform(90.0, 120.0, (4, 6))
    chain = _true_chain(kl)
    masks = []
    for _ in range(24):
        m = np.zeros((4, 6), dtype=bool)
        for i in range(4):
            c = int(rng.integers(0, 7))
            m[i, rng.choice(6, c, replace=False)] = True
        masks.append(m)
    data = synthesize(chain, [], LENGTHS, masks=masks)
    fit = fit_parameters(data, BASE, FitSettings(per_lobe_stiffness=True))
    assert fit.unidentified == []
    np.testing.assert_allclose(fit.values[:24], kl.ravel(), rtol=1e-9)
    # counts alone (first motor units only) cannot separate the lobes of a unit
    counts = synthesize(chain, PATTERNS, LENGTHS)
    fit2 = fit_parameters(counts, BASE, FitSettings(per_lobe_stiffness=True))
    assert fit2.unidentified and any("stiffness[" in u for u in fit2.unidentified)


def test_robust_loss_resists_outliers() -> None:
    data = synthesize(_true_chain(), PATTERNS, LENGTHS, noise=0.002, seed=3)
    f = data.force.copy()
    f[::25] += 0.3  # gross outliers
    bad = Measurements(data.length, f, data.masks, data.repeat)
    plain = fit_parameters(bad, BASE)
    robust = fit_parameters(bad, BASE, FitSettings(loss="soft_l1", f_scale=0.005))
    err_plain = np.max(np.abs(plain.values / _truth_vector() - 1))
    err_robust = np.max(np.abs(robust.values / _truth_vector() - 1))
    assert err_robust < 0.2 * err_plain


def test_fit_that_does_not_converge_says_so() -> None:
    data = synthesize(_true_chain(), PATTERNS, LENGTHS, noise=0.002, seed=3)
    with pytest.raises(InfeasibleError, match="did not converge"):
        fit_parameters(data, BASE, FitSettings(max_nfev=1))
