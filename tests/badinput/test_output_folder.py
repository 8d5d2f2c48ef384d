"""Whole output folders: a run's files appear together with their manifest, or not at all; an
earlier run's files are never mixed with a new one's; nothing but a dma_opt output is replaced."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from dma_opt.errors import ParameterError
from dma_opt.io import (
    MANIFEST,
    OutputFolder,
    check_output_folder,
    verify_output_folder,
    write_text_atomic,
)


def _write(dest: Path, files: dict[str, str]) -> None:
    with OutputFolder(dest) as out:
        for name, text in files.items():
            write_text_atomic(out / name, text)


def test_commit_writes_manifest_and_files(tmp_path: Path) -> None:
    dest = tmp_path / "run"
    _write(dest, {"a.csv": "1\n", "b.json": "{}\n"})
    assert sorted(p.name for p in dest.iterdir()) == ["a.csv", "b.json", MANIFEST]
    m = json.loads((dest / MANIFEST).read_text())
    assert [f["path"] for f in m["files"]] == ["a.csv", "b.json"]
    assert m["files"][0]["bytes"] == 2
    assert verify_output_folder(dest) == []
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # no temporary left


def test_failure_leaves_earlier_output_whole(tmp_path: Path) -> None:
    dest = tmp_path / "run"
    _write(dest, {"old.csv": "old\n", "keep.csv": "k\n"})
    with pytest.raises(KeyboardInterrupt), OutputFolder(dest) as out:
        write_text_atomic(out / "new.csv", "new\n")
        raise KeyboardInterrupt
    assert sorted(p.name for p in dest.iterdir()) == ["keep.csv", MANIFEST, "old.csv"]
    assert verify_output_folder(dest) == []
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


def test_rerun_replaces_never_mixes(tmp_path: Path) -> None:
    dest = tmp_path / "run"
    _write(dest, {"old_only.csv": "x\n", "shared.csv": "1\n"})
    _write(dest, {"shared.csv": "2\n"})
    assert sorted(p.name for p in dest.iterdir()) == [MANIFEST, "shared.csv"]
    assert (dest / "shared.csv").read_text() == "2\n"


def test_refuses_folders_it_did_not_write(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("...")
    with pytest.raises(ParameterError, match="not a dma_opt output"):
        check_output_folder(mine)
    (tmp_path / "f").write_text("")
    with pytest.raises(ParameterError, match="is an existing file"):
        check_output_folder(tmp_path / "f")
    with pytest.raises(ParameterError, match="must name an output folder but is empty"):
        check_output_folder("")
    (tmp_path / "empty").mkdir()
    assert check_output_folder(tmp_path / "empty") == tmp_path / "empty"
    monkeypatch.chdir(tmp_path / "empty")
    with pytest.raises(ParameterError, match="current or root folder"):
        check_output_folder(".")


def test_stale_temporary_of_a_killed_run_is_removed(tmp_path: Path) -> None:
    dead = tmp_path / ".run.tmp-999999999-abcd"  # no such process: a SIGKILLed run's leftover
    dead.mkdir()
    (dead / "trajectory.csv").write_text("")
    live = tmp_path / f".run.tmp-{os.getpid()}-live"  # this process: kept
    live.mkdir()
    _write(tmp_path / "run", {"a": "1"})
    assert not dead.exists() and live.exists()


def test_verify_reports_changes(tmp_path: Path) -> None:
    dest = tmp_path / "run"
    _write(dest, {"a.csv": "1\n", "b.csv": "2\n"})
    (dest / "a.csv").write_text("tampered\n")
    (dest / "b.csv").unlink()
    (dest / "c.csv").write_text("stray\n")
    assert sorted(verify_output_folder(dest)) == [
        "a.csv: changed since it was written", "b.csv: missing",
        "c.csv: not listed in the manifest"]
    assert "no manifest.json" in verify_output_folder(tmp_path)[0]
