"""The model's CLI: exact JSON keys and values, tables, and one-line errors with non-zero exit."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dma_opt.cli import main


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_force_json_has_exactly_the_keys_and_hand_values(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, "force", "--pattern", "4,0,1,3", "--length", "0.0835", "--json")
    assert code == 0 and err == ""
    obj = json.loads(out)
    assert set(obj) == {"force_N", "unit_lengths_m", "classes", "stiffness_N_m", "critical_lengths_m",
                        "ultimate_length_m"}
    # hand: slack 0.080 m, stiffness 60 N/m before the first critical length 0.087 m
    assert obj["force_N"] == pytest.approx(60 * 0.0035, rel=1e-12)
    assert obj["stiffness_N_m"] == pytest.approx(60.0, rel=1e-12)
    assert obj["classes"] == ["II", "I", "II", "II"]
    assert obj["critical_lengths_m"][0] == pytest.approx(0.087, rel=1e-12)
    assert obj["ultimate_length_m"] == pytest.approx(0.0911904761904762, rel=1e-12)
    assert sum(obj["unit_lengths_m"]) == pytest.approx(0.0835, rel=1e-12)


def test_force_past_ultimate_warns_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, "force", "--pattern", "4,0,1,3", "--length", "0.095", "--json")
    assert code == 0 and "pull out" in err
    assert json.loads(out)["classes"] == ["II", "I", "III", "III"]


def test_patterns_level_8_lists_13(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "patterns", "--level", "8", "--csv")
    import io

    import pandas as pd

    df = pd.read_csv(io.StringIO(out), dtype={"pattern": str})
    assert code == 0 and len(df) == 13
    assert list(df.columns[:3]) == ["pattern", "level", "slack_length_m"]
    assert (df["level"] == 8).all()
    assert all(sum(int(c) for c in p.split(",")) == 8 for p in df["pattern"])
    code, out, _ = run(capsys, "patterns")
    assert out.startswith("210 patterns")


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["force", "--pattern", "7,0,1,3", "--length", "0.09"], ["pattern[0] = 7", "6"]),
        (["force", "--pattern", "4,0,1", "--length", "0.09"], ["3 entries", "4 units"]),
        (["force", "--pattern", "4,0,1,3", "--length", "nan"], ["length", "nan"]),
        (["force", "--pattern", "4,0,1,3", "--length", "-0.1"], ["length", "-0.1"]),
        (["force", "--pattern", "x", "--length", "0.09"], ["--pattern", "'x'"]),
        (["force", "--pattern", "4,0,1,3", "--length", "abc"], ["--length", "abc"]),
        (["patterns", "--level", "99"], ["--level must be an activation level from 0 to 24", "99"]),
        (["force", "--config", "/no/such.toml", "--pattern", "1,1,1,1", "--length", "0.09"],
         ["/no/such.toml"]),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    capsys: pytest.CaptureFixture[str], argv: list[str], words: list[str]
) -> None:
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    for w in words:
        assert w in err


def test_config_file_is_used(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "two.toml"
    cfg.write_text("[chain]\nn_units = 2\n[unit]\nstiffness = 200.0\n")
    code, out, _ = run(capsys, "force", "--config", str(cfg), "--pattern", "6,0",
                       "--length", "0.045", "--json")
    obj = json.loads(out)
    # units 6 active (k_II = 1200) and 0 active (Class I, 1200): 600 N/m from slack 0.042 m
    assert code == 0 and obj["force_N"] == pytest.approx(600 * 0.003, rel=1e-12)
    code, out, _ = run(capsys, "config", "show", "--config", str(cfg))
    assert "n_units = 2" in out and "stiffness = 200.0" in out


def test_plot_writes_a_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_file = tmp_path / "fl.png"
    code, _, _ = run(capsys, "plot", "force-length", "--pattern", "4,0,1,3", "--pattern",
                     "6,2,0,0", "--out", str(out_file))
    assert code == 0 and out_file.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_console_script_entry_point_runs() -> None:
    proc = subprocess.run([sys.executable, "-m", "dma_opt", "--help"], capture_output=True,
                          text=True, check=False)
    assert proc.returncode == 0 and "force" in proc.stdout
