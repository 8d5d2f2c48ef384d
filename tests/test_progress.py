"""Progress bars: on stderr only, off without a terminal, off with --quiet or DMA_OPT_PROGRESS=off."""

from __future__ import annotations

import io
import json
import sys

import pytest

from dma_opt import progress as pg
from dma_opt.errors import ConfigError


@pytest.fixture(autouse=True)
def _restore():
    pg.set_enabled(None)
    yield
    pg.set_enabled(None)


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_without_a_terminal_on_with_one(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DMA_OPT_PROGRESS", raising=False)
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert pg.enabled() is False
    monkeypatch.setattr(sys, "stderr", _Tty())
    assert pg.enabled() is True
    monkeypatch.setenv("DMA_OPT_PROGRESS", "off")
    assert pg.enabled() is False
    monkeypatch.setenv("DMA_OPT_PROGRESS", "loud")
    with pytest.raises(ConfigError, match="DMA_OPT_PROGRESS"):
        pg.enabled()
    pg.set_enabled(False)  # --quiet wins over everything
    monkeypatch.setenv("DMA_OPT_PROGRESS", "on")
    assert pg.enabled() is False


def test_bar_draws_on_stderr_with_eta(monkeypatch: pytest.MonkeyPatch) -> None:
    err = _Tty()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(pg, "DELAY_S", 0.0)
    monkeypatch.setattr(pg, "MININTERVAL_S", 0.0)
    with pg.progress(4, "work", unit="step") as bar:
        for _ in range(4):
            bar.update(1)
    text = err.getvalue()
    assert "work" in text and "4/4" in text and "step" in text
    assert "<" in text  # tqdm's elapsed<remaining (the ETA)


def test_silent_stand_in_accepts_the_same_calls(monkeypatch: pytest.MonkeyPatch) -> None:
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with pg.progress(3, "work") as bar:
        bar.update(2)
        bar.set_postfix_str("x")
    assert err.getvalue() == ""


def test_progress_controller_forwards_everything() -> None:
    class Inner:
        records = (1, 2)

        def reset(self) -> None:
            self.was_reset = True

        def step(self, m):
            return ("pattern", m)

    counts = []

    class Bar:
        def update(self, n: int = 1) -> None:
            counts.append(n)

        def set_postfix_str(self, text: str) -> None:
            counts.append(text)

    inner = Inner()
    pc = pg.ProgressController(inner, Bar(), status=lambda c: f"{len(c.records)} records")
    pc.reset()
    assert inner.was_reset and pc.records == (1, 2)
    assert pc.step(7) == ("pattern", 7)
    assert counts == [1, "2 records"]


def test_cli_quiet_and_forced_bars_never_touch_stdout(tmp_path, capsys, monkeypatch) -> None:
    from dma_opt.cli import main

    monkeypatch.setenv("DMA_OPT_PROGRESS", "on")
    monkeypatch.setattr(pg, "DELAY_S", 0.0)
    monkeypatch.setattr(pg, "MININTERVAL_S", 0.0)
    args = ["simulate", "--pattern", "3,3,3,3", "--switch", "velocity:3,3,3,3/5,1,0,0",
            "--x0", "0.085", "--t-final", "0.05", "--no-plots", "--out", str(tmp_path), "--json"]
    assert main(args) == 0
    out, err = capsys.readouterr()
    json.loads(out)  # stdout: the one object, no bar
    assert "simulate" in err and "5/5" in err
    assert main([*args, "--quiet"]) == 0
    out, err = capsys.readouterr()
    json.loads(out)
    assert err == ""
    assert pg.enabled() is True  # --quiet held for that call only
