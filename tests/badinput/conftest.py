"""Helpers of the bad-input tests: run the CLI in-process and check the one-line error contract."""

from __future__ import annotations

from pathlib import Path

import pytest

from dma_opt.cli import main


class CliRun:
    """Runs ``dma_opt.cli.main`` with captured output; ``tmp`` is the working folder."""

    def __init__(self, capsys: pytest.CaptureFixture[str], tmp: Path) -> None:
        self.capsys = capsys
        self.tmp = tmp

    def __call__(self, *argv: str) -> tuple[int, str, str]:
        self.capsys.readouterr()
        rc = main(list(argv))
        cap = self.capsys.readouterr()
        return rc, cap.out, cap.err

    def error(self, *argv: str) -> str:
        """Run a command that must fail cleanly; return its one stderr line."""
        rc, out, err = self(*argv)
        assert rc != 0, f"{argv} exited 0: {out[:200]}"
        assert "Traceback" not in err
        lines = err.splitlines()
        assert len(lines) == 1, f"{argv}: expected one stderr line, got {lines}"
        return lines[0]

    def toml(self, name: str, text: str) -> str:
        p = self.tmp / name
        p.write_text(text)
        return str(p)


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> CliRun:
    monkeypatch.chdir(tmp_path)
    return CliRun(capsys, tmp_path)
