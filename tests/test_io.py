"""Atomic writers of ``dma_opt.io``: content round-trips, and a failure part-way through leaves the
destination as it was (absent, or the previous content) with no temporary file left behind."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from dma_opt.errors import ParameterError
from dma_opt.io import write_bytes_atomic, write_frame_atomic, write_json_atomic, write_text_atomic


def _frame() -> pd.DataFrame:
    return pd.DataFrame({"t": [0.0, 0.5, 1.0], "x": [0.095, 0.0925, 0.09]})


def _partial_then_fail(self: pd.DataFrame, path: str | Path, **kwargs: object) -> None:
    """Stand-in for ``DataFrame.to_csv`` that writes half a table, then dies (a crash mid-write)."""
    Path(path).write_text("t,x\n0.0,0.0")
    raise KeyboardInterrupt


def test_text_bytes_json_and_frame_round_trip(tmp_path: Path) -> None:
    assert write_text_atomic(tmp_path / "a" / "t.md", "héllo\n").read_text("utf-8") == "héllo\n"
    assert write_bytes_atomic(tmp_path / "b.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    p = write_json_atomic({"x": [1, 2.5]}, tmp_path / "c.json", indent=None)
    assert p.read_text() == '{"x": [1, 2.5]}\n'
    p = write_frame_atomic(_frame(), tmp_path / "d.csv", float_format="%.3g")
    assert p.read_text().splitlines() == ["t,x", "0,0.095", "0.5,0.0925", "1,0.09"]
    assert sorted(f.name for f in tmp_path.rglob("*")) == ["a", "b.bin", "c.json", "d.csv", "t.md"]


def test_frame_failing_midway_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(pd.DataFrame, "to_csv", _partial_then_fail)
    with pytest.raises(KeyboardInterrupt):
        write_frame_atomic(_frame(), tmp_path / "steps.csv")
    assert list(tmp_path.iterdir()) == []


def test_frame_failing_midway_keeps_the_previous_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    dest = write_frame_atomic(_frame(), tmp_path / "steps.csv")
    before = dest.read_text()
    monkeypatch.setattr(pd.DataFrame, "to_csv", _partial_then_fail)
    with pytest.raises(KeyboardInterrupt):
        write_frame_atomic(_frame().iloc[:1], dest)
    assert dest.read_text() == before
    assert [f.name for f in tmp_path.iterdir()] == ["steps.csv"]


def test_unserialisable_json_leaves_the_previous_file(tmp_path: Path) -> None:
    dest = write_json_atomic({"ok": 1}, tmp_path / "m.json")
    with pytest.raises(TypeError):
        write_json_atomic({"bad": object()}, dest)
    assert json.loads(dest.read_text()) == {"ok": 1}
    assert [f.name for f in tmp_path.iterdir()] == ["m.json"]


def test_parquet_round_trip(tmp_path: Path) -> None:
    pytest.importorskip("pyarrow")
    p = write_frame_atomic(_frame(), tmp_path / "d.parquet", fmt="parquet")
    pd.testing.assert_frame_equal(pd.read_parquet(p), _frame())


def test_bad_format_names_the_argument(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match="fmt must be 'csv' or 'parquet', got 'xlsx'"):
        write_frame_atomic(_frame(), tmp_path / "d.xlsx", fmt="xlsx")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="float_format applies to csv only"):
        write_frame_atomic(_frame(), tmp_path / "d.parquet", fmt="parquet", float_format="%.3g")
    assert list(tmp_path.iterdir()) == []


def test_config_still_exports_write_text_atomic() -> None:
    from dma_opt import config

    assert config.write_text_atomic is write_text_atomic


# --- file modes, strict JSON, one pattern encoding ------------------------------------------
@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_written_files_follow_the_umask(tmp_path: Path, umask: int, mode: int) -> None:
    import os
    import stat

    from dma_opt.plots import _plt, save_figure

    old = os.umask(umask)
    try:
        paths = [write_text_atomic(tmp_path / "a.md", "x"),
                 write_bytes_atomic(tmp_path / "b.bin", b"x"),
                 write_json_atomic({"x": 1}, tmp_path / "c.json"),
                 write_frame_atomic(_frame(), tmp_path / "d.csv")]
        fig, _ = _plt().subplots()
        paths.append(save_figure(fig, tmp_path / "e.png"))
        reference = tmp_path / "by_open.txt"
        reference.write_text("x")  # what open() gives under the same umask
    finally:
        os.umask(old)
    assert stat.S_IMODE(reference.stat().st_mode) == mode
    for p in paths:
        assert stat.S_IMODE(p.stat().st_mode) == mode, p.name


def _strict_loads(text: str) -> object:
    def reject(const: str) -> None:
        raise ValueError(f"non-standard JSON constant {const}")

    return json.loads(text, parse_constant=reject)


def test_json_is_strict_non_finite_becomes_null(tmp_path: Path) -> None:
    import numpy as np

    from dma_opt.io import dumps_json, to_jsonable

    obj = {"nan": float("nan"), "inf": np.inf, "neg": -np.inf, "arr": np.array([1.0, np.nan]),
           "i": np.int64(6), "f": np.float32(0.5), "b": np.bool_(True), "t": (1, 2)}
    want = {"nan": None, "inf": None, "neg": None, "arr": [1.0, None], "i": 6, "f": 0.5,
            "b": True, "t": [1, 2]}
    assert to_jsonable(obj) == want
    assert _strict_loads(dumps_json(obj)) == want
    p = write_json_atomic(obj, tmp_path / "m.json")
    assert "NaN" not in p.read_text() and "Infinity" not in p.read_text()
    assert _strict_loads(p.read_text()) == want


def test_print_json_is_strict(capsys: pytest.CaptureFixture[str]) -> None:
    import numpy as np

    from dma_opt.cli import print_json

    print_json({"gap": np.nan, "ult": np.inf, "n": np.int64(3)})
    assert _strict_loads(capsys.readouterr().out) == {"gap": None, "ult": None, "n": 3}


def test_one_pattern_encoding() -> None:
    import numpy as np

    from dma_opt.io import format_pattern
    from dma_opt.model.patterns import parse_pattern

    assert format_pattern([4, 0, 1, 3]) == "4,0,1,3"
    assert format_pattern(np.array([4, 0, 1, 3], dtype=np.int64)) == "4,0,1,3"
    assert format_pattern((np.array([3, 3]), np.array([1, 1]))) == "3,3+1,1"
    assert format_pattern([[6, 6, 6, 0]]) == "6,6,6,0"
    assert format_pattern(np.array([[3, 3], [1, 0]])) == "3,3+1,0"
    assert parse_pattern(format_pattern([4, 0, 1, 3])).tolist() == [4, 0, 1, 3]


def test_column_units() -> None:
    from dma_opt.io import column_units

    df = pd.DataFrame(columns=["t", "x", "v", "d", "kind", "pattern_A", "force_B", "energy_total",
                               "work_switch", "wall_time", "solve_time_s", "level_A", "u0_A"])
    assert list(column_units(df).columns) == [
        "t_s", "x_m", "v_m_s", "d_N", "kind", "pattern_A", "force_B_N", "energy_total_J",
        "work_switch_J", "wall_time_s", "solve_time_s", "level_A", "u0_A"]


def test_check_input_file_names_a_folder_a_missing_file_and_passes_a_file(tmp_path):
    from dma_opt.errors import ConfigError
    from dma_opt.io import check_input_file

    f = tmp_path / "c.toml"
    f.write_text("")
    assert check_input_file(f, "config file", ConfigError) == f
    with pytest.raises(ConfigError, match=r"config file '.*' is a folder; give the file itself"):
        check_input_file(tmp_path, "config file", ConfigError)
    with pytest.raises(ConfigError, match=r"'.*nope.toml' does not exist"):
        check_input_file(tmp_path / "nope.toml", "config file", ConfigError)


@pytest.mark.parametrize("args", [
    ["config", "check", "--config", "{d}"],
    ["schedule", "validate", "{d}"],
    ["execute", "--backend", "dry-run", "{d}"],
    ["study", "run", "{d}", "--check"],
])
def test_a_folder_where_a_file_is_expected_is_one_line_that_says_so(tmp_path, capsys, args):
    from dma_opt.cli import main

    assert main([a.format(d=tmp_path) for a in args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("is a folder; give the file itself") and "\n" not in err


def test_an_output_folder_where_nothing_can_be_written_names_the_flag_not_a_temporary():
    import os

    from dma_opt.errors import ParameterError
    from dma_opt.io import OutputFolder

    if not os.path.isdir("/proc/self"):
        pytest.skip("needs Linux /proc (a folder that refuses new entries)")
    with pytest.raises(ParameterError, match=r"^--out '/proc/dma_opt_x': nothing can be written in "
                                             r"'/proc'"), OutputFolder("/proc/dma_opt_x"):
        pass
