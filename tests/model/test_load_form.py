"""The one affine form of every load: hand values of each load's form, the registry, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.errors import ParameterError
from dma_opt.model.loads import (
    GRAVITY,
    LOADS,
    AntagonisticLoad,
    HangingLoad,
    LoadForm,
    ReturnSpringLoad,
    load_from_name,
)

X = np.array([0.0, 0.04, 0.0875, 0.19])


def test_return_spring_form_hand_values() -> None:
    f = ReturnSpringLoad(mass=0.5, return_stiffness=100.0, return_length=0.1, damping=0.2).form
    assert (f.mass, f.damping, f.force, f.stiffness, f.rest) == (0.5, 0.2, 0.0, 100.0, 0.1)
    assert (f.alpha, f.beta, f.sigma) == ((0.0,), (1.0,), (-1.0,))
    # s(x) = k (x_r - x), bit for bit
    np.testing.assert_array_equal(f.spring_force(X), 100.0 * (0.1 - X))
    assert f.spring_force(0.0875) == pytest.approx(1.25, abs=1e-12)
    np.testing.assert_array_equal(f.chain_lengths(X)[0], X)
    assert f.position_range() == (0.0, np.inf)


def test_antagonistic_form_hand_values() -> None:
    f = AntagonisticLoad(mass=0.3, fixture_distance=0.19).form
    assert (f.force, f.stiffness) == (0.0, 0.0)
    a, b = f.chain_lengths(X)
    np.testing.assert_array_equal(a, X)
    np.testing.assert_array_equal(b, 0.19 - X)  # D + (-1) x is exactly D - x
    assert f.sigma == (-1.0, 1.0)
    assert f.position_range() == (0.0, 0.19)
    assert f.position_of(1, 0.1) == pytest.approx(0.09, abs=1e-15)


def test_hanging_form_hand_values() -> None:
    load = HangingLoad(mass=0.1)
    f = load.form
    assert f.force == pytest.approx(0.1 * 9.80665, abs=1e-15) and GRAVITY == 9.80665
    assert (f.stiffness, f.sigma, f.alpha, f.beta) == (0.0, (-1.0,), (0.0,), (1.0,))
    np.testing.assert_allclose(f.spring_force(X), 0.980665, rtol=0, atol=1e-15)
    # gravity potential -m g x: -dE/dx = m g
    np.testing.assert_allclose(f.spring_energy(X), -0.980665 * X, rtol=0, atol=1e-15)
    assert load.n_chains == 1 and load.signs == (-1.0,) and load.spring_stiffness == 0.0


@pytest.mark.parametrize("load", [ReturnSpringLoad(), AntagonisticLoad(), HangingLoad()])
def test_spring_energy_is_the_potential_of_the_spring_force(load) -> None:
    f = load.form
    x = np.linspace(0.05, 0.12, 15)
    h = 1e-6
    dE = (f.spring_energy(x + h) - f.spring_energy(x - h)) / (2 * h)
    np.testing.assert_allclose(-dE, f.spring_force(x), rtol=0, atol=1e-6)


def test_registry_names_every_load() -> None:
    assert set(LOADS) == {"return_spring", "antagonistic", "hanging"}
    assert load_from_name("hanging", mass=0.2, gravity=1.62) == HangingLoad(0.2, 1.62)
    with pytest.raises(ParameterError, match="must be one of"):
        load_from_name("lever")
    with pytest.raises(ParameterError, match=r"takes the parameters .* but got \['fixture_distance'\]"):
        load_from_name("hanging", fixture_distance=0.1)


def test_bad_form_and_loads_are_refused() -> None:
    with pytest.raises(ParameterError, match="beta"):
        LoadForm(1.0, 0.0, 0.0, 0.0, 0.0, (0.0,), (2.0,), (-1.0,))
    with pytest.raises(ParameterError, match="one value per chain"):
        LoadForm(1.0, 0.0, 0.0, 0.0, 0.0, (0.0, 1.0), (1.0,), (-1.0,))
    with pytest.raises(ParameterError, match="gravity"):
        HangingLoad(gravity=-1.0)
    with pytest.raises(ParameterError, match="mass"):
        HangingLoad(mass=0.0)


def test_loads_compare_and_hash_by_their_parameters() -> None:
    assert HangingLoad(0.1) == HangingLoad(0.1) and HangingLoad(0.1) != HangingLoad(0.2)
    assert len({ReturnSpringLoad(), ReturnSpringLoad(), AntagonisticLoad()}) == 2
    assert "form" not in repr(HangingLoad())


def test_position_range_reads_the_form_for_every_load() -> None:
    """Each chain's length alpha + beta x in [0, STRETCH x its longest scale], intersected: the
    return spring and the hanging mass [0, h]; the pair between max(0, D - h_B) and min(D, h_A)
    (the formula written out per load before the form existed)."""
    from dma_opt.model import Chain, UnitParams, default_chain
    from dma_opt.model.ranges import STRETCH, chain_scales, position_range

    ch = default_chain()
    short = Chain(UnitParams(n_motor_units=3), n_units=2)
    h, hs = STRETCH * chain_scales(ch)[1], STRETCH * chain_scales(short)[1]
    assert position_range((ch,), ReturnSpringLoad()) == (0.0, h)
    assert position_range((ch,), HangingLoad()) == (0.0, h)
    D = 0.19
    lo, hi = position_range((ch, short), AntagonisticLoad(fixture_distance=D))
    assert lo == pytest.approx(max(0.0, D - hs), abs=1e-15)
    assert hi == pytest.approx(min(D, h), abs=1e-15)
    assert hi > lo
