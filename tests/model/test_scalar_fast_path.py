"""The plain-Python scalar path of Chain.force agrees with the batched table evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from dma_opt.errors import ParameterError
from dma_opt.model import Chain, UnitParams, default_chain, enumerate_patterns


def test_scalar_force_equals_array_force_on_every_pattern() -> None:
    chain = default_chain()
    pats = enumerate_patterns(6, 4)
    rng = np.random.default_rng(7)
    lengths = np.concatenate([rng.uniform(0.05, 0.12, 60), [0.076, 0.080, 0.084, 0.087, 0.092]])
    arr = chain.table(pats).force(lengths)
    for b, p in enumerate(pats):
        for j, x in enumerate(lengths):
            assert chain.force(float(x), p) == pytest.approx(arr[b, j], abs=1e-13)


def test_scalar_path_zero_while_slack_and_exact_at_breakpoints() -> None:
    chain = Chain([UnitParams(n_motor_units=3), UnitParams(n_motor_units=5)])
    p = [1, 2]
    tab = chain.table(p)
    assert chain.force(float(tab.slack_length[0]), p) == 0.0
    assert chain.force(0.0, p) == 0.0
    for L, F in zip(tab.breaks_length[0], tab.breaks_force[0], strict=True):
        if np.isfinite(L):
            assert chain.force(float(L), p) == pytest.approx(F, abs=1e-13)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -0.01])
def test_scalar_path_rejects_bad_lengths(bad: float) -> None:
    with pytest.raises(ParameterError, match="length"):
        default_chain().force(bad, [1, 1, 1, 1])
