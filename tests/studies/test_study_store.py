"""The store: resume, SIGKILL safety, the lock, and bit-identical results across engines."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from dma_opt.errors import ParameterError
from dma_opt.studies.engine import TIMING_COLUMNS, EngineError, run_study
from dma_opt.studies.spec import spec_from_dict
from dma_opt.studies.store import StoreError, StudyStore, load_runs, load_steps, load_study

SRC = Path(__file__).resolve().parents[2] / "src"


def _comparable(df: pd.DataFrame) -> pd.DataFrame:
    return (df.drop(columns=[c for c in TIMING_COLUMNS if c in df.columns])
            .sort_values("run_id").reset_index(drop=True))


def test_resume_skips_finished_runs(spec_dict, tmp_path, caplog):
    spec_dict["scenarios"].append({"name": "b", "x0": 0.094})
    spec = spec_from_dict(spec_dict)  # 4 runs
    with caplog.at_level(logging.INFO, logger="dma_opt.studies"):
        first = run_study(spec, tmp_path / "s", engine="serial", max_runs=3)
    # none had finished: 0 skipped as finished, 1 left for later by max_runs
    assert (first.n_run, first.n_skipped, first.n_left) == (3, 0, 1)
    assert any("1 left for later" in r.message for r in caplog.records)
    assert not any("1 skipped as finished" in r.message for r in caplog.records)
    assert any("runs/s" in r.message and "ETA" in r.message for r in caplog.records)
    assert len(load_runs(tmp_path / "s")) == 3
    second = run_study(spec, tmp_path / "s", engine="serial", progress=False)
    assert (second.n_run, second.n_skipped, second.n_failed, second.n_left) == (1, 3, 0, 0)
    third = run_study(spec, tmp_path / "s", engine="serial", progress=False)
    assert third.n_run == 0
    df = load_runs(tmp_path / "s")
    assert list(df.run_id) == [r.run_id for r in spec.runs()]  # spec order
    # an extended grid reuses the runs it shares
    spec_dict["axes"][0]["values"].append(115.0)
    ext = run_study(spec_from_dict(spec_dict), tmp_path / "s", engine="serial", progress=False)
    assert (ext.n_run, ext.n_skipped) == (2, 4)
    steps = load_steps(tmp_path / "s", df.run_id[0])
    assert len(steps) == 50 and (steps.run_id == df.run_id[0]).all()
    assert set(load_steps(tmp_path / "s").run_id) == set(load_runs(tmp_path / "s").run_id)
    # spec text and resolved configurations beside the results
    assert (tmp_path / "s" / "study.json").is_file()
    assert len(list((tmp_path / "s" / "configs").glob("*.toml"))) == 3


def test_second_writer_is_refused(spec_dict, tmp_path):
    spec = spec_from_dict(spec_dict)
    with (StudyStore.open(tmp_path / "s", spec, spec.runs()),
          pytest.raises(StoreError, match="in use")):
        run_study(spec, tmp_path / "s", engine="serial", progress=False)
    run_study(spec, tmp_path / "s", engine="serial", progress=False)  # released


def test_a_folder_of_other_files_is_refused_and_left_as_it_was(spec_dict, tmp_path):
    spec = spec_from_dict(spec_dict)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(StoreError, match=r"already holds 1 file\(s\) and is not a study store"):
        run_study(spec, mine, engine="serial", progress=False)
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run_study(spec, empty, engine="serial", progress=False).n_run == 2  # empty is fine
    assert run_study(spec, empty, engine="serial", progress=False).n_skipped == 2  # resumed


def test_another_study_is_refused_and_a_changed_spec_says_so(spec_dict, tmp_path, caplog):
    store = tmp_path / "s"
    run_study(spec_from_dict(spec_dict), store, engine="serial", progress=False)
    other = dict(spec_dict, study=dict(spec_dict["study"], name="other"))
    with pytest.raises(StoreError, match="holds the study 'tiny', not 'other'"):
        run_study(spec_from_dict(other), store, engine="serial", progress=False)
    assert load_study(store)["name"] == "tiny" and len(load_runs(store)) == 2  # untouched
    spec_dict["axes"][0]["values"].append(115.0)  # the same study, extended: resumed, and said
    with caplog.at_level(logging.INFO, logger="dma_opt.studies"):
        o = run_study(spec_from_dict(spec_dict), store, engine="serial")
    assert (o.n_run, o.n_skipped) == (1, 2)
    assert any("held another spec of this study (2 runs, 2 shared" in r.message
               for r in caplog.records)


def test_report_is_a_whole_folder_with_a_manifest(spec_dict, tmp_path):
    from dma_opt.io import verify_output_folder
    from dma_opt.studies.report import write_report

    spec = spec_from_dict(spec_dict)
    store = tmp_path / "s"
    run_study(spec, store, engine="serial", progress=False)
    files = write_report(store)
    rep = store / "report"
    assert {f.parent for f in files} == {rep} and all(f.is_file() for f in files)
    assert verify_output_folder(rep) == []
    (rep / "stale.png").write_bytes(b"x")  # a file an earlier report had: replaced, not mixed in
    write_report(store)
    assert not (rep / "stale.png").exists() and verify_output_folder(rep) == []
    other = tmp_path / "other"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    with pytest.raises(ParameterError, match="not a dma_opt output"):
        write_report(store, other)
    assert sorted(p.name for p in other.iterdir()) == ["mine.txt"]


def _write_spec(path: Path, n: int) -> Path:
    vals = ", ".join(f"{90 + i}.0" for i in range(n))
    path.write_text(
        '[study]\nname = "kill"\nseed = 1\nt_final = 2.0\n[[axes]]\nkey = "unit.stiffness"\n'
        f'values = [{vals}]\n[[scenarios]]\nname = "s"\n'
        '[[controllers]]\nname = "b"\ntype = "baseline"\n')
    return path


def test_sigkill_loses_only_runs_in_flight(tmp_path):
    spec = _write_spec(tmp_path / "kill.toml", 12)
    out = tmp_path / "s"
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    proc = subprocess.Popen([sys.executable, "-m", "dma_opt", "study", "run", str(spec), "--out",
                             str(out), "--engine", "serial"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if len(list((out / "runs").glob("*.parquet"))) >= 3 if (out / "runs").is_dir() else 0:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    done = list((out / "runs").glob("*.parquet"))
    assert 3 <= len(done) < 12, "the kill came too late to test anything"
    for f in done:  # every finished row is whole
        assert pd.read_parquet(f).status.iloc[0] == "ok"
    again = run_study(spec, out, engine="serial", progress=False)
    assert again.n_skipped == len(done) and again.n_run == 12 - len(done)
    assert not [f for f in out.rglob("*.tmp")]
    fresh = run_study(spec, tmp_path / "fresh", engine="serial", progress=False)
    assert fresh.n_run == 12
    pd.testing.assert_frame_equal(_comparable(load_runs(out)),
                                  _comparable(load_runs(tmp_path / "fresh")))


def _children(pid: int) -> list[int]:
    """Live processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def _semaphores(pid: int) -> set[int]:
    """The inodes of the POSIX semaphores ``pid`` has mapped from /dev/shm (the path in its
    maps is glibc's temporary name, linked to the semaphore's name and removed at creation)."""
    maps = Path(f"/proc/{pid}/maps").read_text().splitlines()
    return {int(f[4]) for f in map(str.split, maps)
            if len(f) > 5 and f[5].startswith("/dev/shm/sem.")}


def _named_in_shm(inodes: set[int]) -> list[str]:
    """The names in /dev/shm of the given inodes."""
    names = []
    for p in Path("/dev/shm").iterdir():
        try:
            if p.stat().st_ino in inodes:
                names.append(p.name)
        except FileNotFoundError:  # another process's, removed meanwhile
            continue
    return names


def test_sigkill_leaves_no_pool_workers_behind(tmp_path):
    """Nor its semaphores: the pool's queues hold named ones (spawned workers open them by
    name); the resource tracker, which outlives the study, unlinks them and says so in its
    'leaked semaphore objects' warning (docs/studies.md)."""
    spec = _write_spec(tmp_path / "kill.toml", 12)
    out = tmp_path / "s"
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    with open(tmp_path / "stderr.txt", "wb") as err:
        proc = subprocess.Popen([sys.executable, "-m", "dma_opt", "study", "run", str(spec),
                                 "--out", str(out), "--engine", "local", "--workers", "2"],
                                env=env, stdout=subprocess.DEVNULL, stderr=err)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # both workers up and at work
            if (out / "runs").is_dir() and list((out / "runs").glob("*.parquet")):
                break
            time.sleep(0.02)
        kids = _children(proc.pid)
        assert len(kids) >= 2, "the pool's workers were not found"
        sems = _semaphores(proc.pid)
        assert len(_named_in_shm(sems)) == len(sems) > 0, "the pool's semaphores were not found"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.1)
    left = [k for k in kids if _alive(k)]
    for k in left:  # do not leak them from the test either
        os.kill(k, signal.SIGKILL)
    # the workers (and the resource tracker, which ends when its pipe closes) are gone
    assert not left, f"processes {left} outlived the killed study"
    assert not _named_in_shm(sems), "the study's semaphores were left in /dev/shm"
    text = (tmp_path / "stderr.txt").read_text()
    assert "Traceback" not in text
    assert f"There appear to be {len(sems)} leaked semaphore objects" in text, text


@pytest.mark.slow
def test_same_results_bit_for_bit_on_every_engine(spec_dict, tmp_path):
    pytest.importorskip("distributed", reason="the dask engine needs the [cluster] extra")
    spec_dict["controllers"].append({"name": "mpc", "type": "mpc"})
    spec_dict["scenarios"].append({"name": "noisy", "x0": 0.094, "position_noise": 2e-5,
                                   "failed_count": 1, "failure_time": 0.2,
                                   "stiffness_spread": 0.05})
    spec = spec_from_dict(spec_dict)  # 2 points x 2 scenarios x 2 controllers = 8 runs
    outs = {}
    for engine, workers in (("serial", 1), ("local", 2), ("dask", 2)):
        o = run_study(spec, tmp_path / engine, engine=engine, workers=workers, progress=False)
        assert o.n_run == 8 and o.n_failed == 0
        outs[engine] = load_runs(tmp_path / engine)
    ref = _comparable(outs["serial"])
    assert ref.radius.notna().all()
    for engine in ("local", "dask"):
        pd.testing.assert_frame_equal(_comparable(outs[engine]), ref, check_exact=True)
        a = load_steps(tmp_path / engine).drop(columns=["wall_time_s", "solve_time_s"])
        b = load_steps(tmp_path / "serial").drop(columns=["wall_time_s", "solve_time_s"])
        key = ["run_id", "k"]
        pd.testing.assert_frame_equal(a.sort_values(key).reset_index(drop=True),
                                      b.sort_values(key).reset_index(drop=True), check_exact=True)
    workers = set(outs["local"].worker)
    assert len(workers) >= 1 and all(":" in w for w in workers)


def test_unreachable_scheduler_is_a_clear_error(spec_dict, tmp_path):
    pytest.importorskip("distributed", reason="the dask engine needs the [cluster] extra")
    with pytest.raises(EngineError, match="no Dask scheduler answered"):
        run_study(spec_from_dict(spec_dict), tmp_path / "s", engine="dask",
                  scheduler="tcp://127.0.0.1:9", progress=False)
    assert not (tmp_path / "s").exists()  # refused before the store was made


def _child_env() -> tuple:
    return tuple(os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                             "MKL_NUM_THREADS"))


def test_local_pool_workers_get_one_math_thread_and_the_caller_env_is_restored(monkeypatch):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from dma_opt.studies.engine import _ChildEnv

    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # a caller's own choice is kept
    with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
        with _ChildEnv():
            fut = pool.submit(_child_env)
        assert fut.result(timeout=60) == ("3", "1", "1")
    assert _child_env() == ("3", None, None)


def _worker_env() -> dict:
    import dask

    return {**{k: os.environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS")},
            "tick": dask.config.get("distributed.admin.tick.interval")}


def test_the_engines_dask_workers_keep_glibcs_adaptive_malloc_and_one_math_thread():
    """The nanny's MALLOC_TRIM_THRESHOLD_ is removed (it costs every run thousands of page
    faults), its math-library thread limits stay, the servers' diagnostics run at the engine's
    intervals (in the workers and in the scheduler), and the caller's Dask config is restored."""
    distributed = pytest.importorskip("distributed",
                                      reason="the dask engine needs the [cluster] extra")
    import dask

    from dma_opt.studies.engine import local_cluster

    before = dask.config.get("distributed.nanny.pre-spawn-environ")
    assert "MALLOC_TRIM_THRESHOLD_" in before  # Dask's default: what the engine takes out
    with local_cluster(1) as cl, distributed.Client(cl) as client:
        env = client.submit(_worker_env, pure=False).result()
        sched_tick = cl.scheduler._tick_interval
    assert env["MALLOC_TRIM_THRESHOLD_"] is None
    assert str(env["OMP_NUM_THREADS"]) == "1"
    assert env["tick"] == "1s" and sched_tick == 1.0  # Dask's default: 20 ms
    assert dask.config.get("distributed.nanny.pre-spawn-environ") == before
    assert dask.config.get("distributed.worker.profile.enabled") is True
    assert dask.config.get("distributed.admin.tick.interval") == "20ms"


@pytest.mark.parametrize("n_workers", [1, 2])
def test_dask_engine_keeps_a_window_of_tasks_per_worker(spec_dict, tmp_path, n_workers):
    """At most DASK_TASKS_PER_WORKER tasks per worker thread of the cluster are submitted and
    not yet released at any time, a larger cluster gets a larger window, and each task's
    results leave the workers' memory once the store has them (a study holding every future to
    its end keeps all its runs' results on the workers)."""
    distributed = pytest.importorskip("distributed",
                                      reason="the dask engine needs the [cluster] extra")
    from distributed.diagnostics.plugin import SchedulerPlugin

    from dma_opt.studies.engine import DASK_TASKS_PER_WORKER

    class Tasks(SchedulerPlugin):
        def __init__(self) -> None:
            self.alive: set = set()  # submitted and not yet forgotten
            self.memory: set = set()
            self.most_alive = self.most_memory = self.finished = 0

        def transition(self, key, start, finish, *args, **kwargs) -> None:
            if start == "released" and finish != "forgotten":
                self.alive.add(key)
            if finish == "forgotten":
                self.alive.discard(key)
            if finish == "memory":
                self.memory.add(key)
                self.finished += 1
            elif start == "memory":
                self.memory.discard(key)
            self.most_alive = max(self.most_alive, len(self.alive))
            self.most_memory = max(self.most_memory, len(self.memory))

    spec_dict["axes"][0]["values"] = [100.0, 105.0, 110.0, 115.0]
    spec_dict["scenarios"].append({"name": "b", "x0": 0.094})
    spec = spec_from_dict(spec_dict)  # 4 points x 2 scenarios = 8 runs, 8 one-run tasks
    plugin = Tasks()
    # the scheduler's HTTP server on a free port, as the engine's own cluster (local_cluster):
    # the default 8787 clashes with a cluster of another test running at the same time
    with distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=False,
                                  dashboard_address=None,
                                  scheduler_kwargs={"dashboard_address": ":0"}) as cl:
        cl.scheduler.add_plugin(plugin)
        o = run_study(spec, tmp_path / "s", engine="dask", scheduler=cl.scheduler_address,
                      workers=2, progress=False)
    assert o.n_run == 8 and o.n_failed == 0
    assert plugin.finished == 8
    window = DASK_TASKS_PER_WORKER * n_workers
    assert window - DASK_TASKS_PER_WORKER < plugin.most_alive <= window
    assert 1 <= plugin.most_memory <= window


def _consolidated_by_pandas(store: StudyStore, tmp_path: Path) -> pd.DataFrame:
    """``runs.parquet`` as the first store wrote it, read back: every row file read with pandas,
    ``pd.concat``, written and read with pandas (the oracle of :meth:`StudyStore.consolidate`)."""
    frames = [pd.read_parquet(store.path / "runs" / f"{rid}.parquet") for rid in store.run_ids
              if (store.path / "runs" / f"{rid}.parquet").exists()]
    pd.concat(frames, ignore_index=True).to_parquet(tmp_path / "oracle.parquet", index=False)
    return pd.read_parquet(tmp_path / "oracle.parquet")


def test_consolidated_rows_from_memory_equal_the_files_read_with_pandas(spec_dict, tmp_path):
    from dma_opt.studies.engine import RunResult

    spec_dict["scenarios"].append({"name": "b", "x0": 0.094})
    spec_dict["axes"][0]["values"].append(115.0)
    spec = spec_from_dict(spec_dict)
    runs = spec.runs()  # 6
    assert len(runs) == 6
    base = {"study": "tiny", "controller": "baseline", "radius_m": 1e-4, "toggles": 12,
            "proven": True, "note": "x", "error": "", "status": "ok", "extra": None}
    rows = [
        dict(base, run_id=runs[0].run_id),
        # an error row: no metrics, an error text, a column the others lack
        {"run_id": runs[1].run_id, "study": "tiny", "controller": "baseline", "status": "error",
         "error": "RuntimeError: boom", "only_here": 3.5},
        dict(base, run_id=runs[2].run_id, radius_m=float("nan"), extra="now a text"),
        dict(base, run_id=runs[4].run_id, toggles=0, proven=False),
    ]
    # a row finished by an earlier version of the store (pandas, with its metadata), which a
    # resumed study reads from its file
    legacy = pd.DataFrame([dict(base, run_id=runs[3].run_id, radius_m=2e-4)])
    legacy.to_parquet(tmp_path / "legacy.parquet", index=False)
    with StudyStore.open(tmp_path / "s", spec, runs) as store:
        (tmp_path / "legacy.parquet").rename(store.path / "runs" / f"{runs[3].run_id}.parquet")
        for row in rows:
            store.write(RunResult(row["run_id"], row))
        store.consolidate()
        new = load_runs(tmp_path / "s")
        # spec order, the unfinished run (runs[5]) left out
        assert list(new.run_id) == [r.run_id for r in runs[:5]]
        pd.testing.assert_frame_equal(new, _consolidated_by_pandas(store, tmp_path))
        # the toggles column has a null (the error row): a float column, as pandas makes it
        assert new.toggles.dtype == float and new.toggles.isna().tolist() == [
            False, True, False, False, False]
    # a second process (a resume) reads every row from its file and writes the same table
    with StudyStore.open(tmp_path / "s", spec, runs) as again:
        again.consolidate()
        pd.testing.assert_frame_equal(load_runs(tmp_path / "s"), new)


def test_consolidated_table_of_a_real_study_equals_the_files_read_with_pandas(spec_dict,
                                                                             tmp_path):
    spec_dict["controllers"].append({"name": "mpc", "type": "mpc"})
    spec = spec_from_dict(spec_dict)
    run_study(spec, tmp_path / "s", engine="serial", progress=False)
    with StudyStore.open(tmp_path / "s", spec, spec.runs()) as store:
        pd.testing.assert_frame_equal(load_runs(tmp_path / "s"),
                                      _consolidated_by_pandas(store, tmp_path))
