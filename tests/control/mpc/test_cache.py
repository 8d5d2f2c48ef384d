"""The on-disk cache of the search's cut tables: reuse across processes, invalidation, integrity.

The solver is small (horizon 3, a 3 x 3 x 2 sample grid: 36 LPs) so each build is quick; the
reference is a solver built with the cache disabled, whose tables must equal the cached ones
exactly and whose solve must give the same optimum.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dma_opt.control.mpc import MPCProblem, MPCSettings
from dma_opt.control.mpc import search as search_mod
from dma_opt.control.mpc.cache import (
    CACHE_VERSION,
    cache_dir,
    cut_table_key,
    load_cut_table,
)
from dma_opt.control.mpc.search import SearchSolver
from dma_opt.errors import ConfigError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import HangingLoad, ReturnSpringLoad
from dma_opt.model.prediction import PredictionModel
from dma_opt.model.unit import UnitParams

GRID = (3, 3, 2)
SETTINGS = MPCSettings(horizon=3, min_dwell=1)


def _model(stiffness: float = 105.0) -> PredictionModel:
    chain = Chain(UnitParams(stiffness=stiffness), n_units=4)
    return PredictionModel((chain,), ReturnSpringLoad(mass=0.5, return_stiffness=100.0,
                                                       return_length=0.1), 0.01)


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A fresh cache folder, and an empty in-process table cache (so the disk is consulted)."""
    monkeypatch.setenv("DMA_OPT_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("DMA_OPT_CACHE", raising=False)
    monkeypatch.setattr(search_mod, "_CUT_CACHE", {})
    return tmp_path / f"cuts-v{CACHE_VERSION}"


def _solver(model: PredictionModel | None = None, settings: MPCSettings = SETTINGS) -> SearchSolver:
    return SearchSolver(model or _model(), settings, grid=GRID)


def _files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.npz"))


def _same_table(a, b) -> None:
    for name in ("x_grid", "v_grid", "l_grid", "grad", "const"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.n_chains, a.n_lp, a.interval) == (b.n_chains, b.n_lp, b.interval)


def test_tables_stored_then_read_back_equal(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    first = _solver()
    assert first.cut_origin == "built"
    assert len(_files(cache)) == 1
    monkeypatch.setattr(search_mod, "_CUT_CACHE", {})
    second = _solver()
    assert second.cut_origin == "disk"
    _same_table(first.tables.cuts, second.tables.cuts)
    monkeypatch.setenv("DMA_OPT_CACHE", "off")
    monkeypatch.setattr(search_mod, "_CUT_CACHE", {})
    fresh = _solver()
    assert fresh.cut_origin == "built-uncached"
    _same_table(fresh.tables.cuts, second.tables.cuts)
    prob = MPCProblem(first.model, SETTINGS, 0.095, 0.0, (np.zeros(4, dtype=np.int64),))
    r1, r2 = second.solve(prob), fresh.solve(prob)
    assert r1.status == r2.status == "optimal"
    assert r1.objective == pytest.approx(r2.objective, rel=0, abs=1e-12)
    np.testing.assert_array_equal(r1.plan, r2.plan)


def test_second_process_reuses_the_table(tmp_path: Path) -> None:
    script = textwrap.dedent(f"""
        from dma_opt.control.mpc import MPCSettings
        from dma_opt.control.mpc.search import SearchSolver
        from dma_opt.model import default_chain
        from dma_opt.model.loads import ReturnSpringLoad
        from dma_opt.model.prediction import PredictionModel
        m = PredictionModel((default_chain(),), ReturnSpringLoad(0.5, 100.0, 0.1), 0.01)
        s = SearchSolver(m, MPCSettings(horizon=3, min_dwell=1), grid={GRID!r})
        print(s.cut_origin, float(s.tables.cuts.const[0].max()))
    """)
    env = dict(os.environ, DMA_OPT_CACHE_DIR=str(tmp_path))
    env.pop("DMA_OPT_CACHE", None)
    outs = [subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                           text=True, check=True, timeout=300).stdout.split()
            for _ in range(2)]
    assert outs[0][0] == "built" and outs[1][0] == "disk"
    assert outs[0][1] == outs[1][1]


@pytest.mark.parametrize("change", ["q_x", "horizon", "reference", "stiffness", "load",
                                    "max_level", "grid"])
def test_a_changed_ingredient_is_another_key(change: str) -> None:
    m, s, grid = _model(), SETTINGS, GRID
    pats = SearchSolver(m, s, cuts=False)._pats
    base = cut_table_key(m, s, pats, grid, None)
    if change == "q_x":
        s = replace(s, q_x=101.0)
    elif change == "horizon":
        s = replace(s, horizon=4)
    elif change == "reference":
        s = replace(s, reference=0.091)
    elif change == "stiffness":
        m = _model(stiffness=106.0)
    elif change == "load":  # (the disturbance is problem data: the tables are built at d = 0)
        m = PredictionModel(m.chains, HangingLoad(mass=0.1), m.dt)
    elif change == "max_level":
        s = replace(s, max_level=12)
        pats = SearchSolver(m, s, cuts=False)._pats
    elif change == "grid":
        grid = (3, 3, 3)
    assert cut_table_key(m, s, pats, grid, None) != base
    # the solver's stopping criteria do not enter the tables, so they do not change the key
    quiet = replace(SETTINGS, time_limit=0.5, mip_gap=1e-3)
    assert cut_table_key(_model(), quiet, SearchSolver(_model(), quiet, cuts=False)._pats,
                         GRID, None) == base


def test_changed_parameter_builds_a_new_table(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _solver()
    monkeypatch.setattr(search_mod, "_CUT_CACHE", {})
    other = _solver(settings=replace(SETTINGS, q_x=50.0))
    assert other.cut_origin == "built"
    assert len(_files(cache)) == 2


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "other_key", "bad_shape"])
def test_damaged_file_is_rebuilt_not_trusted(cache: Path, monkeypatch: pytest.MonkeyPatch,
                                             damage: str) -> None:
    good = _solver()
    (path,) = _files(cache)
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(b"not a numpy archive" * 100)
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        with np.load(path) as z:
            arrs = dict(z)
        if damage == "other_key":
            arrs["key"] = np.array(str(arrs["key"]) + "\nsomething else")
        else:
            arrs["const"] = arrs["const"][:, :-1]
        with open(path, "wb") as fh:
            np.savez(fh, **arrs)
    key = cut_table_key(good.model, SETTINGS, good._pats, GRID, (SETTINGS.reference,) * 2)
    assert load_cut_table(key, cache) is None
    monkeypatch.setattr(search_mod, "_CUT_CACHE", {})
    again = _solver()
    assert again.cut_origin == "built"
    _same_table(good.tables.cuts, again.tables.cuts)
    assert load_cut_table(key, cache) is not None  # the damaged file was replaced by a good one


def test_read_only_cache_folder_still_solves(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder should be")
    monkeypatch.setenv("DMA_OPT_CACHE_DIR", str(blocker))
    monkeypatch.setattr(search_mod, "_CUT_CACHE", {})
    assert _solver().cut_origin == "built-uncached"


def test_cache_dir_switches(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("DMA_OPT_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("DMA_OPT_CACHE", "on")
    assert cache_dir() == tmp_path / f"cuts-v{CACHE_VERSION}"
    monkeypatch.setenv("DMA_OPT_CACHE", "off")
    assert cache_dir() is None
    monkeypatch.setenv("DMA_OPT_CACHE", "sometimes")
    with pytest.raises(ConfigError, match="DMA_OPT_CACHE"):
        cache_dir()


def test_force_tables_are_shared_by_solvers_of_the_same_problem_data(monkeypatch):
    """A second solver on equal problem data reuses the first one's padded force tables and force
    envelopes (a study builds one controller per run), and finds the same optimum as a solver that
    built its own; other chains or another horizon get their own."""
    monkeypatch.setattr(search_mod, "_PAD_CACHE", {})
    s1 = SearchSolver(_model(), SETTINGS, cuts=False)
    s2 = SearchSolver(_model(), SETTINGS, cuts=False)
    assert s2._BF is s1._BF and s2._TOG is s1._TOG and s2._kreach is s1._kreach
    other = SearchSolver(_model(stiffness=95.0), SETTINGS, cuts=False)
    longer = SearchSolver(_model(), replace(SETTINGS, horizon=4), cuts=False)
    assert other._BF is not s1._BF and not np.array_equal(other._BF, s1._BF)
    assert longer._kreach is not s1._kreach
    monkeypatch.setattr(search_mod, "_PAD_CACHE", {})
    own = SearchSolver(_model(), SETTINGS, cuts=False)
    assert own._BF is not s1._BF
    for name in ("_BF", "_BL", "_SL", "_NQ", "_NP", "_ULT", "_LVC", "_TOG"):
        np.testing.assert_array_equal(getattr(own, name), getattr(s1, name))
    prob = MPCProblem(s1.model, SETTINGS, 0.094, 0.02, (np.array([2, 1, 1, 0]),))
    a, b = s2.solve(prob), own.solve(prob)
    assert a.status == b.status == "optimal"
    assert a.objective == b.objective
    assert [p.tolist() for p in a.plan[0]] == [p.tolist() for p in b.plan[0]]
