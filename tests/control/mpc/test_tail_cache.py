"""The on-disk cache of the search's tail value tables: reuse, integrity, the size bound.

Small solvers (two units, horizon 3, an 8 x 4 tail grid) keep each build quick.  The reference is
a table built with the disk cache off: a table read back must equal it bit for bit, and a solve
with it must give the same optimum.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_search import small_settings, two_units

from dma_opt.control.mpc import search as search_mod
from dma_opt.control.mpc.cache import (
    TAIL_CACHE_MB,
    cached_tail_table,
    evict_tail_tables,
    load_tail_table,
    save_tail_table,
    tail_cache_bytes,
    tail_cache_dir,
    tail_table_key,
)
from dma_opt.control.mpc.problem import MPCProblem
from dma_opt.control.mpc.search import SearchSolver
from dma_opt.errors import ConfigError

KW = {"grid": (5, 7, 3), "tail_steps": 2, "tail_grid": (8, 4), "tail_dist_step": 0.2}


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A fresh cache folder and an empty in-process tail cache (so the disk is consulted)."""
    monkeypatch.setenv("DMA_OPT_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("DMA_OPT_CACHE", raising=False)
    monkeypatch.delenv("DMA_OPT_TAIL_CACHE_MB", raising=False)
    monkeypatch.setattr(search_mod, "_TAIL_CACHE", OrderedDict())
    return tmp_path / "tails-v1"


def _fresh_process(monkeypatch: pytest.MonkeyPatch) -> SearchSolver:
    """A solver as a new process would build it: nothing in the in-process cache."""
    monkeypatch.setattr(search_mod, "_TAIL_CACHE", OrderedDict())
    return SearchSolver(two_units(), small_settings(horizon=3), **KW)


def _uncached(monkeypatch: pytest.MonkeyPatch, ref: float = 0.045, d: float = 0.0):
    with monkeypatch.context() as mp:
        mp.setenv("DMA_OPT_TAIL_CACHE_MB", "0")
        s = _fresh_process(mp)
        tab = s.tail_table(ref, d)
        assert s.tail_origin == "built-uncached"
    return tab


def test_a_table_read_back_equals_the_built_one_and_solves_the_same(cache: Path, monkeypatch):
    ref_tab = _uncached(monkeypatch)
    a = _fresh_process(monkeypatch)
    built = a.tail_table(0.045, 0.0)
    assert a.tail_origin == "built" and len(list(cache.glob("*.npz"))) == 1
    b = _fresh_process(monkeypatch)
    read = b.tail_table(0.045, 0.0)
    assert b.tail_origin == "disk"
    for tab in (built, read):
        assert tab.W.dtype == np.float32
        np.testing.assert_array_equal(tab.W, ref_tab.W)
        assert (tab.x0, tab.dx, tab.v0, tab.dv) == (ref_tab.x0, ref_tab.dx, ref_tab.v0, ref_tab.dv)
    # the same optimum from a solver that read its table as from one that built it (cache off)
    prev = tuple(np.zeros(ch.n_units, dtype=np.int64) for ch in b.model.chains)
    prob = MPCProblem(b.model, b.settings, 0.046, 0.01, prev)
    with monkeypatch.context() as mp:
        mp.setenv("DMA_OPT_TAIL_CACHE_MB", "0")
        own = _fresh_process(mp)
        r_own = own.solve(prob)
    r_disk = b.solve(prob)
    assert r_disk.status == r_own.status == "optimal"
    assert r_disk.objective == r_own.objective
    # another disturbance bin is another file; the same bin's other disturbance is the same one
    b.tail_table(0.045, 0.3)
    assert b.tail_origin == "built" and len(list(cache.glob("*.npz"))) == 2
    c = _fresh_process(monkeypatch)
    c.tail_table(0.045, 0.05)  # bin 0 holds [-0.1, 0.1]
    assert c.tail_origin == "disk"


def _with_dt(model, dt: float):
    from dma_opt.model.prediction import PredictionModel

    return PredictionModel(model.chains, model.load, dt)


def test_the_key_names_every_ingredient():
    m, s = two_units(), small_settings(horizon=3)
    pats = [np.zeros((1, ch.n_units), dtype=np.int64) for ch in m.chains]
    base = tail_table_key(m, s, pats, 2, (8, 4), 0.08, 0.2, (0.045, 0))
    assert tail_table_key(m, replace(s, time_limit=1.0, mip_gap=1e-3), pats, 2, (8, 4), 0.08,
                          0.2, (0.045, 0)) == base  # stopping criteria do not enter a table
    others = [
        tail_table_key(m, replace(s, min_dwell=2), pats, 2, (8, 4), 0.08, 0.2, (0.045, 0)),
        tail_table_key(m, replace(s, r_toggle=s.r_toggle + 1.0), pats, 2, (8, 4), 0.08, 0.2,
                       (0.045, 0)),
        tail_table_key(m, s, [p + 1 for p in pats], 2, (8, 4), 0.08, 0.2, (0.045, 0)),
        tail_table_key(m, s, pats, 3, (8, 4), 0.08, 0.2, (0.045, 0)),
        tail_table_key(m, s, pats, 2, (8, 5), 0.08, 0.2, (0.045, 0)),
        tail_table_key(m, s, pats, 2, (8, 4), 0.09, 0.2, (0.045, 0)),
        tail_table_key(m, s, pats, 2, (8, 4), 0.08, 0.1, (0.045, 0)),
        tail_table_key(m, s, pats, 2, (8, 4), 0.08, 0.2, (0.046, 0)),
        tail_table_key(m, s, pats, 2, (8, 4), 0.08, 0.2, (0.045, 1)),
        tail_table_key(_with_dt(m, 0.02), s, pats, 2, (8, 4), 0.08, 0.2, (0.045, 0)),
    ]
    assert len(set(others)) == len(others) and base not in others


@pytest.mark.parametrize("damage", ["truncate", "garbage", "other_key", "negative", "nan",
                                    "w0_nonzero", "float64", "zero_dx"])
def test_a_damaged_file_is_rebuilt_not_trusted(cache: Path, monkeypatch, damage: str):
    ref_tab = _uncached(monkeypatch)
    a = _fresh_process(monkeypatch)
    a.tail_table(0.045, 0.0)
    (path,) = cache.glob("*.npz")
    with np.load(path) as z:
        fields = {k: np.array(z[k]) for k in z.files}
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:200])
    elif damage == "garbage":
        path.write_bytes(b"not a numpy archive")
    else:
        if damage == "other_key":
            fields["key"] = np.array(str(fields["key"]) + "\nx=1")
        elif damage == "negative":
            fields["W"][1, 0, 0, 0] = -1.0
        elif damage == "nan":
            fields["W"][1, 0, 0, 0] = np.nan
        elif damage == "w0_nonzero":
            fields["W"][0, 0, 0, 0] = 1.0
        elif damage == "float64":
            fields["W"] = fields["W"].astype(np.float64)
        elif damage == "zero_dx":
            fields["dx"] = np.array(0.0)
        with open(path, "wb") as fh:
            np.savez(fh, **fields)
    b = _fresh_process(monkeypatch)
    tab = b.tail_table(0.045, 0.0)
    assert b.tail_origin == "built"  # not trusted: built again, and the file overwritten
    np.testing.assert_array_equal(tab.W, ref_tab.W)
    c = _fresh_process(monkeypatch)
    np.testing.assert_array_equal(c.tail_table(0.045, 0.0).W, ref_tab.W)
    assert c.tail_origin == "disk"


def _files(folder: Path, sizes: list[int]) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i, n in enumerate(sizes):
        p = folder / f"{i:02d}.npz"
        p.write_bytes(b"x" * n)
        os.utime(p, (1000.0 + i, 1000.0 + i))  # file i is older than file i + 1
        out.append(p)
    return out


def test_eviction_removes_the_least_recently_used_until_under_the_bound(tmp_path: Path):
    ps = _files(tmp_path, [100, 100, 100, 100])
    assert evict_tail_tables(tmp_path, 400) == []
    removed = evict_tail_tables(tmp_path, 250)
    assert removed == ps[:2]  # oldest first, until 200 <= 250 bytes are left
    assert sorted(tmp_path.glob("*.npz")) == ps[2:]
    # the file just written is kept even when it alone is over the bound
    assert evict_tail_tables(tmp_path, 50, keep=ps[3]) == [ps[2]]
    assert sorted(tmp_path.glob("*.npz")) == [ps[3]]


def test_a_read_makes_a_table_the_most_recently_used(cache: Path, monkeypatch):
    a = _fresh_process(monkeypatch)
    for d in (0.0, 0.2, 0.4):
        a.tail_table(0.045, d)
    files = sorted(cache.glob("*.npz"), key=lambda p: p.stat().st_mtime)
    size = files[0].stat().st_size
    for i, p in enumerate(files):  # distinct, old modification times: 0.0 oldest
        os.utime(p, (1000.0 + i, 1000.0 + i))
    b = _fresh_process(monkeypatch)
    b.tail_table(0.045, 0.0)  # read: now the most recently used
    assert b.tail_origin == "disk"
    monkeypatch.setenv("DMA_OPT_TAIL_CACHE_MB", str(2.5 * size / (1 << 20)))
    b.tail_table(0.045, 0.6)  # a fourth table: two must go, the least recently used
    assert b.tail_origin == "built"
    left = set(cache.glob("*.npz"))
    assert files[0] in left and files[1] not in left and files[2] not in left
    assert len(left) == 2


def test_the_switches(monkeypatch, tmp_path: Path):
    monkeypatch.setenv("DMA_OPT_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("DMA_OPT_CACHE", raising=False)
    monkeypatch.delenv("DMA_OPT_TAIL_CACHE_MB", raising=False)
    assert tail_cache_bytes() == TAIL_CACHE_MB << 20
    assert tail_cache_dir() == tmp_path / "tails-v1"
    monkeypatch.setenv("DMA_OPT_TAIL_CACHE_MB", "0")
    assert tail_cache_dir() is None
    built = []
    tab, origin = cached_tail_table("k", lambda: built.append(1) or "table")
    assert (tab, origin, built) == ("table", "built-uncached", [1])
    monkeypatch.setenv("DMA_OPT_TAIL_CACHE_MB", "64")
    assert tail_cache_bytes() == 64 << 20
    monkeypatch.setenv("DMA_OPT_CACHE", "off")  # off for every table
    assert tail_cache_dir() is None
    monkeypatch.delenv("DMA_OPT_CACHE")
    for bad in ("-1", "lots", "nan", "inf"):
        monkeypatch.setenv("DMA_OPT_TAIL_CACHE_MB", bad)
        with pytest.raises(ConfigError, match=r"DMA_OPT_TAIL_CACHE_MB.*megabytes.*" + repr(bad)):
            tail_cache_dir()


def test_an_unwritable_folder_still_gives_the_table(cache: Path, monkeypatch):
    """The folder's name taken by a file (as unwritable as a read-only folder, also for root):
    the table is built, used and reported as not stored."""
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_bytes(b"")
    ref_tab = _uncached(monkeypatch)
    a = _fresh_process(monkeypatch)
    np.testing.assert_array_equal(a.tail_table(0.045, 0.0).W, ref_tab.W)
    assert a.tail_origin == "built-uncached"


def test_save_and_load_round_trip_direct(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("DMA_OPT_TAIL_CACHE_MB", "0")
    tab = _fresh_process(monkeypatch).tail_table(0.045, 0.0)
    monkeypatch.delenv("DMA_OPT_TAIL_CACHE_MB")
    save_tail_table(tab, "key text", tmp_path)
    back = load_tail_table("key text", tmp_path)
    np.testing.assert_array_equal(back.W, tab.W)
    assert back.from_step == 0 and back.enabled
    assert load_tail_table("another key", tmp_path) is None
