"""The resource budget: counts computed without enumerating, hand-derived estimates, messages
that name the request, the estimate, the limit and the key, and limits that can be raised."""

from __future__ import annotations

from math import comb

import pytest

from dma_opt import budget
from dma_opt.budget import Budget, check_lookup_table, check_mip, check_search, check_simulation
from dma_opt.errors import BudgetError, ParameterError
from dma_opt.model import Chain, UnitParams
from dma_opt.model.pattern_sets import chain_patterns


def test_pattern_counts_match_the_enumeration() -> None:
    # identical units: C(N + P, P); differing units: prod(N_i + 1), both computed, not enumerated
    with budget.use(Budget(max_patterns=comb(6 + 4, 4))):
        assert len(chain_patterns(Chain(UnitParams(), n_units=4))) == 210
    with budget.use(Budget(max_patterns=209)), pytest.raises(BudgetError) as e:
        chain_patterns(Chain(UnitParams(), n_units=4))
    assert e.value.key == "max_patterns" and "210 candidate patterns" in str(e.value)
    u = UnitParams(failed=(True, False, False, False, False, False))  # 5 healthy
    ch = Chain([u, UnitParams(), UnitParams(), UnitParams()])
    with budget.use(Budget(max_patterns=6 * 7**3)):
        assert len(chain_patterns(ch)) == 6 * 7**3
    with budget.use(Budget(max_patterns=6 * 7**3 - 1)), pytest.raises(BudgetError, match="2058"):
        chain_patterns(ch)


def test_search_estimate_and_keys() -> None:
    # 210 x 210 joint patterns of the pair, horizon 10: 441,000 > a limit of 400,000
    with budget.use(Budget(max_search_size=400_000)), pytest.raises(BudgetError) as e:
        check_search([210, 210], 10)
    assert "horizon 10 x 44100 joint patterns = 441000" in str(e.value)
    assert e.value.key == "max_search_size"
    with budget.use(Budget(max_joint_patterns=44_099)), pytest.raises(BudgetError) as e:
        check_search([210, 210], 1)
    assert e.value.key == "max_joint_patterns" and "210 x 210" in str(e.value)
    check_search([210, 210], 10)  # the default budget holds the default pair
    # memory: toggle tables 2 * 210^2 * 8 + joint index 44100*2*8 + 5*T*J*8 bytes
    need = 2 * 210**2 * 8 + 44100 * 2 * 8 + 5 * 10 * 44100 * 8
    with budget.use(Budget(memory_gib=need / 1024**3 * 0.999)), pytest.raises(BudgetError) as e:
        check_search([210, 210], 10)
    assert e.value.key == "memory_gib"
    with budget.use(Budget(memory_gib=need / 1024**3 * 1.001)):
        check_search([210, 210], 10)


def test_mip_simulation_and_table_limits() -> None:
    with pytest.raises(BudgetError, match="horizon 1000 x 210 patterns = 210000 binaries"):
        check_mip([210], 1000)
    check_mip([210], 10)
    # 10 s at 1 ms samples and 10 ms control: 10,000 + 3,000 rows (+2)
    with budget.use(Budget(max_samples=13_001)), pytest.raises(BudgetError, match="1.3e\\+04 rows"):
        check_simulation(10.0, sample_dt=1e-3, control_period=1e-2)
    with budget.use(Budget(max_samples=13_002)):
        check_simulation(10.0, sample_dt=1e-3, control_period=1e-2)
    with pytest.raises(BudgetError, match="max_table_points"):
        check_lookup_table(210, 10**6)


def test_budget_validates_its_fields_and_use_restores() -> None:
    with pytest.raises(ParameterError, match="budget.max_patterns must be an integer >= 1"):
        Budget(max_patterns=0)
    with pytest.raises(ParameterError, match="budget.memory_gib must be a finite number > 0"):
        Budget(memory_gib=float("nan"))
    with pytest.raises(ParameterError, match="budget.max_samples"):
        Budget(max_samples=True)  # type: ignore[arg-type]
    before = budget.current()
    with budget.use(Budget(max_patterns=5)):
        assert budget.current().max_patterns == 5
    assert budget.current() is before


def test_format_bytes() -> None:
    assert budget.format_bytes(1536) == "1.5 KiB"
    assert budget.format_bytes(3 * 1024**3) == "3 GiB"
    assert budget.format_bytes(10) == "10 B"
