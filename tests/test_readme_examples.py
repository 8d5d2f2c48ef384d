"""The README's Python examples run as written (a user's first contact with the library).

Every ```python block of README.md is executed in order in one namespace (a later block may use
the names of an earlier one), in a temporary folder so that the files they save land there, with
a non-interactive matplotlib backend.  The first block's comments state results: the printed
radius must be a regulation radius of the MPC at the reference (under a millimetre), and the
model block's commented values must match.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _blocks() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return re.findall(r"```python\n(.*?)```", text, flags=re.DOTALL)


def test_the_readme_has_python_examples() -> None:
    assert len(_blocks()) >= 3


@pytest.mark.slow
def test_every_readme_python_block_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    for i, block in enumerate(_blocks()):
        try:
            exec(compile(block, f"README.md python block {i + 1}", "exec"), ns)  # noqa: S102
        except Exception as exc:  # noqa: BLE001 - any failure: name the block
            pytest.fail(f"README.md python block {i + 1} fails: {type(exc).__name__}: {exc}\n"
                        f"{block}")
    out = capsys.readouterr().out.split()
    radius, solve_ms = float(out[0]), float(out[1])
    assert 0 < radius < 1e-3 and solve_ms > 0
    assert (tmp_path / "out" / "run").is_dir() and os.listdir(tmp_path / "out" / "run")
    # the model block's commented values
    chain = ns["chain"]
    np.testing.assert_allclose(chain.critical_lengths([4, 0, 1, 3]), [0.087, 0.09433, 0.09733],
                               atol=5e-6)
    assert chain.ultimate_length([4, 0, 1, 3]) == pytest.approx(0.09119, abs=5e-6)
    assert ns["F"].shape == (210, 10_000)
    assert ns["r"].status == "optimal"
