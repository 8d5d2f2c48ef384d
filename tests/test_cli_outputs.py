"""CLI streams and files: warnings on stderr in text mode too; result files written atomically."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from dma_opt.cli import main


def test_force_text_mode_warning_is_on_stderr_not_stdout(capsys: pytest.CaptureFixture[str]) -> None:
    # 0.095 m is past the ultimate length of pattern 4,0,1,3 (the JSON test in test_cli_model.py)
    code = main(["force", "--pattern", "4,0,1,3", "--length", "0.095"])
    out, err = capsys.readouterr()
    assert code == 0
    assert "pull out" in err and err.startswith("warning: ")
    assert "warning" not in out and "pull out" not in out
    assert out.startswith("pattern 4,0,1,3 at chain length 0.095 m")


def test_force_text_mode_below_ultimate_has_empty_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["force", "--pattern", "4,0,1,3", "--length", "0.0835"])
    out, err = capsys.readouterr()
    assert code == 0 and err == "" and "ultimate length" in out


def test_simulate_table_failing_midway_leaves_no_partial_csv(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def partial(self: pd.DataFrame, path: str | Path, **kwargs: object) -> None:
        Path(path).write_text("t,x\n0.0")
        raise KeyboardInterrupt

    monkeypatch.setattr(pd.DataFrame, "to_csv", partial)
    # Ctrl-C mid-write: one line, exit 130, and the output folder never appears (whole or nothing)
    assert main(["simulate", "--pattern", "3,3,3,3", "--x0", "0.095", "--t-final", "0.05",
                 "--no-plots", "--out", str(tmp_path / "o")]) == 130
    assert capsys.readouterr().err.count("\n") == 1
    assert [f.name for f in tmp_path.iterdir()] == []
