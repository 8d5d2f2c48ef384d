"""The numbers quoted in results/README.md are generated from the results files, not typed.

The findings block between ``<!-- findings:baseline -->`` markers must equal what
``dma_opt.studies.findings`` produces from ``results/baseline/metrics.csv`` and
``fig12_window.json``: re-running a study without regenerating the block fails here.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from dma_opt.studies.findings import END, START, findings_markdown, replace_block

RESULTS = Path(__file__).resolve().parents[1] / "results"


def test_findings_block_matches_the_results_files() -> None:
    text = (RESULTS / "README.md").read_text()
    block = findings_markdown(RESULTS / "baseline" / "metrics.csv",
                              RESULTS / "baseline" / "fig12_window.json")
    assert replace_block(text, block) == text, (
        "results/README.md is stale: run python -m dma_opt.studies.make_results findings")


def test_block_quotes_the_csv_values() -> None:
    import pandas as pd

    m = pd.read_csv(RESULTS / "baseline" / "metrics.csv").set_index("scenario")
    block = findings_markdown(RESULTS / "baseline" / "metrics.csv",
                              RESULTS / "baseline" / "fig12_window.json")
    tps = m.loc["antag_II", "toggles_per_second"]
    assert "| antag_II (fig15a) | paper as written |" in block
    assert f"{tps:.0f} toggles/s" in block


def test_replace_block_needs_both_markers() -> None:
    assert replace_block(f"a\n{START}\nold\n{END}\nb", "new") == f"a\n{START}\nnew\n{END}\nb"
    with pytest.raises(ValueError, match="must hold"):
        replace_block("no markers", "new")
