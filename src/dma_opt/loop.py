r"""The closed-loop API: a controller on a plant, run, and one result to inspect, save and plot.

Build a configuration (the actuator, load and plant), a controller, run them, get a
:class:`ClosedLoopResult`::

    from dma_opt.config import default_config
    from dma_opt.control.mpc import HybridMPCOptions, make_mpc
    from dma_opt.loop import closed_loop

    cfg = default_config()
    mpc = make_mpc(cfg.chains(), cfg.load(), cfg.mpc,
                   HybridMPCOptions(control_period=cfg.plant.control_period))
    res = closed_loop(mpc, cfg, x0=0.095, t_final=0.5)
    res.metrics.position_radius      # closed-loop metrics (dma_opt.control.metrics)
    res.to_frame()                   # the trajectory as a pandas DataFrame
    res.to_frame("records")          # one row per control step: solve time, status, gap, ...
    res.plot()                       # position, velocity, counts, toggles, solve times vs time
    res.save("out/run")              # trajectory.csv, records.csv, metrics.json, figures

Any controller with ``reset()`` and ``step(measurement)`` works (the paper's baseline,
:class:`~dma_opt.control.mpc.HybridMPC`, a switching law); a controller's ``records`` (one per
step) and ``settings`` are picked up when it has them.  The plant is the exact simulator built
from the configuration; to drive another plant (a device, a replayed log) call
:func:`dma_opt.sim.run_loop` with it and wrap its trajectory with :meth:`ClosedLoopResult.of`.

Files written by :meth:`ClosedLoopResult.save` (all atomic, mode from the umask, strict JSON,
patterns as ``4,0,1,3`` / ``A+B``, units in the column names: ``t_s``, ``x_m``, ``v_m_s``,
``force_A_N``, ``energy_total_J``, see :func:`dma_opt.io.column_units`):

``trajectory.csv``
    Every recorded instant (column ``kind``: ``start``, ``sample``, ``end`` rows lie on the
    uniform grid ``sample_dt``; ``event``, ``control`` and ``switch`` rows lie between; a pattern
    change gives two ``switch`` rows at the same time, before and after).
    ``trajectory_grid.csv`` holds the uniform-grid rows alone.
``records.csv``
    The controller's per-step records, if it keeps any.
``steps.csv``, ``events.csv``
    The harness's per-step view (commanded, effective, wall time) and the events.
``metrics.json``
    Metrics, settings and the solver statistics (``null`` where a value is missing).
``closed_loop.png``, ``phase.png``
    :func:`dma_opt.plots.closed_loop_figure` and :func:`dma_opt.plots.phase_portrait`.
``manifest.json``
    Written last: every file with its size and SHA-256.  The folder appears whole or not at
    all (:class:`dma_opt.io.OutputFolder`, as for the command line's runs), so a failed or
    interrupted save leaves an earlier output untouched and never mixes old and new files.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dma_opt.errors import ParameterError

__all__ = ["ClosedLoopResult", "closed_loop", "records_frame"]

GRID_KINDS = ("start", "sample", "end")
"""Row kinds of a trajectory that lie on the uniform sample grid."""


def _field(record: Any, name: str, default: Any = None) -> Any:
    if isinstance(record, dict):
        return record.get(name, default)
    return getattr(record, name, default)


def records_frame(records: Sequence[Any]) -> Any:
    """Per-step controller records as a pandas DataFrame, one row per step.

    Parameters
    ----------
    records : sequence
        Typed records (dataclasses with ``to_dict``) or mappings.  A ``pattern`` field is
        written in the one pattern encoding (``4,0,1,3``, ``A+B``).

    Returns
    -------
    pandas.DataFrame
        One column per field; an empty frame for no records.
    """
    import pandas as pd

    from dma_opt.io import format_pattern

    rows = []
    for r in records:
        if isinstance(r, dict):
            row = dict(r)
        elif hasattr(r, "to_dict"):
            row = dict(r.to_dict())
        elif dataclasses.is_dataclass(r):
            row = dataclasses.asdict(r)
        else:
            raise ParameterError(f"records must be mappings or dataclasses but one is "
                                 f"{type(r).__name__}")
        if "pattern" in row:
            row["pattern"] = format_pattern(row["pattern"])
        rows.append(row)
    return pd.DataFrame(rows)


def _settings_of(controller: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"controller": type(controller).__name__}
    for name in ("settings", "options"):
        s = getattr(controller, name, None)
        if dataclasses.is_dataclass(s) and not isinstance(s, type):
            out[name] = {f.name: getattr(s, f.name) for f in dataclasses.fields(s)}
    return out


def _reference_of(controller: Any) -> float | None:
    if hasattr(controller, "reference_at"):
        return float(controller.reference_at(0.0))
    s = getattr(controller, "settings", None)
    ref = getattr(s, "reference", None)
    return None if ref is None else float(ref)


@dataclass(frozen=True)
class ClosedLoopResult:
    """One closed-loop run: trajectory, per-step records, settings and metrics.

    Attributes
    ----------
    trajectory : Trajectory
        The recorded motion (:class:`dma_opt.sim.Trajectory`).
    records : tuple
        The controller's per-step records (empty if it keeps none).
    settings : dict
        What produced the run: the controller's class, its ``settings`` (and ``options``) as
        mappings, and the plant's (initial state, control period, solenoid delays, disturbance).
    metrics : TrajectoryMetrics or None
        Closed-loop metrics about ``reference`` (:func:`dma_opt.control.metrics.trajectory_metrics`);
        None without a reference.
    reference : float or None
        The position reference in m.
    bounds : tuple of float or None
        The position bounds ``(x_min, x_max)`` in m, from the controller's settings if it has
        them.
    """

    trajectory: Any
    records: tuple = ()
    settings: dict[str, Any] = field(default_factory=dict)
    metrics: Any = None
    reference: float | None = None
    bounds: tuple[float, float] | None = None

    @classmethod
    def of(cls, trajectory: Any, controller: Any = None, *, reference: float | None = None,
           plant_settings: dict[str, Any] | None = None) -> ClosedLoopResult:
        """Wrap a trajectory (from any plant) and the controller that produced it.

        Parameters
        ----------
        trajectory : Trajectory
            From :func:`dma_opt.sim.run_loop` or :func:`dma_opt.sim.run_closed_loop`.
        controller : object, optional
            The controller; its ``records``, ``settings`` and reference are read.
        reference : float, optional
            The position reference in m (default: the controller's).
        plant_settings : dict, optional
            Plant settings to record.

        Returns
        -------
        ClosedLoopResult
            The result; metrics are computed when a reference is known.
        """
        from dma_opt.control.metrics import trajectory_metrics

        ref = reference if reference is not None else (
            _reference_of(controller) if controller is not None else None)
        settings = _settings_of(controller) if controller is not None else {}
        if plant_settings:
            settings["plant"] = dict(plant_settings)
        s = getattr(controller, "settings", None)
        bounds = None
        if hasattr(s, "x_min") and hasattr(s, "x_max"):
            bounds = (float(s.x_min), float(s.x_max))
        metrics = None
        if ref is not None and len(trajectory.t) >= 2:
            metrics = trajectory_metrics(trajectory, ref)
        records = tuple(getattr(controller, "records", ()) or ())
        return cls(trajectory=trajectory, records=records, settings=settings, metrics=metrics,
                   reference=ref, bounds=bounds)

    # --- views ---------------------------------------------------------------------------------
    def to_frame(self, which: Literal["trajectory", "grid", "records", "steps", "events",
                                      "metrics"] = "trajectory") -> Any:
        """A pandas DataFrame view of the run.

        Parameters
        ----------
        which : {"trajectory", "grid", "records", "steps", "events", "metrics"}
            ``trajectory``: every recorded instant (see the module docstring for the row kinds);
            ``grid``: only the rows on the uniform sample grid (one row per time);
            ``records``: the controller's per-step records; ``steps``: the harness's per-step
            view; ``events``: the events; ``metrics``: one row of metrics.

        Returns
        -------
        pandas.DataFrame
            The table.
        """
        import pandas as pd

        tr = self.trajectory
        if which == "trajectory":
            return tr.to_frame()
        if which == "grid":
            df = tr.to_frame()
            return df[df["kind"].isin(GRID_KINDS)].drop_duplicates("t").reset_index(drop=True)
        if which == "records":
            return records_frame(self.records)
        if which == "steps":
            return tr.steps_frame()
        if which == "events":
            return tr.events_frame()
        if which == "metrics":
            return pd.DataFrame([self.metrics.to_dict()]) if self.metrics is not None \
                else pd.DataFrame()
        raise ParameterError("which must be 'trajectory', 'grid', 'records', 'steps', 'events' "
                             f"or 'metrics' but is {which!r}")

    def solve_stats(self) -> dict[str, Any]:
        """Solve-time statistics over the records that carry a solve time.

        Returns
        -------
        dict
            ``steps``, ``solve_ms_median``, ``solve_ms_p95``, ``solve_ms_max``, ``statuses``
            (count per status) and ``fallbacks``; empty without solve records.
        """
        st = [_field(r, "solve_time_s") for r in self.records]
        if not st or any(v is None for v in st):
            return {}
        ms = np.array(st, dtype=float) * 1e3
        statuses: dict[str, int] = {}
        for r in self.records:
            k = str(_field(r, "status", ""))
            statuses[k] = statuses.get(k, 0) + 1
        return {"steps": len(st), "solve_ms_median": float(np.median(ms)),
                "solve_ms_p95": float(np.percentile(ms, 95)), "solve_ms_max": float(ms.max()),
                "statuses": statuses,
                "fallbacks": sum(1 for r in self.records if _field(r, "fallback"))}

    # --- output --------------------------------------------------------------------------------
    def plot(self, kind: Literal["time", "phase"] = "time", *, title: str = "") -> Any:
        """Draw the run.

        Parameters
        ----------
        kind : {"time", "phase"}
            ``time``: :func:`dma_opt.plots.closed_loop_figure` (position with reference and
            bounds, velocity, per-unit counts, toggles, solve times); ``phase``:
            :func:`dma_opt.plots.phase_portrait`.
        title : str
            Figure title.

        Returns
        -------
        matplotlib.figure.Figure
            The figure (not shown; save it with :func:`dma_opt.plots.save_figure`).
        """
        from dma_opt.plots import closed_loop_figure, phase_portrait

        if kind == "time":
            recs = self.records if self.solve_stats() else None
            return closed_loop_figure(self.trajectory, reference=self.reference,
                                      bounds=self.bounds, records=recs, title=title)
        if kind == "phase":
            label = self.settings.get("controller", "run")
            return phase_portrait([(self.trajectory, label)], title=title)
        raise ParameterError(f"kind must be 'time' or 'phase' but is {kind!r}")

    def save(self, folder: str | os.PathLike[str], *, fmt: Literal["csv", "parquet"] = "csv",
             plots: bool = True) -> list[Path]:
        """Write the run's tables, metrics and figures to ``folder`` (see the module docstring).

        The folder appears as a whole or not at all, as the command line's outputs do
        (:class:`dma_opt.io.OutputFolder`): the files go into a hidden temporary folder, a
        ``manifest.json`` listing each with its size and SHA-256 is written last, and the folder
        then replaces ``folder`` by renames.  An error or Ctrl-C on the way leaves ``folder``
        as it was, and an earlier output there is replaced whole, never mixed with new files.

        Parameters
        ----------
        folder : path-like
            Output folder: new, empty, or an earlier dma_opt output (it holds a
            ``manifest.json``); a folder with other files is refused so nothing is overwritten.
        fmt : {"csv", "parquet"}
            Table format (Parquet needs the ``parquet`` extra).
        plots : bool
            Also write ``closed_loop.png`` and ``phase.png``.

        Returns
        -------
        list of pathlib.Path
            The files written, at their final place in ``folder`` (the manifest not listed).
        """
        from dma_opt.errors import require
        from dma_opt.io import (
            OutputFolder,
            column_units,
            keys_with_units,
            write_frame_atomic,
            write_json_atomic,
        )

        if fmt not in ("csv", "parquet"):
            raise ParameterError(f"fmt must be 'csv' or 'parquet' but is {fmt!r}")
        if fmt == "parquet":
            require("pyarrow", "parquet", "writing Parquet files")
        out = OutputFolder(folder, "folder")  # checked before any work
        tables = ["trajectory", "grid"] + (["steps"] if self.trajectory.steps else []) + (
            ["events"] if self.trajectory.events else []) + (["records"] if self.records else [])
        summary = {"metrics": None if self.metrics is None else keys_with_units(
                       self.metrics.to_dict()),
                   "solver": self.solve_stats() or None, "reference_m": self.reference,
                   "bounds_m": self.bounds, "settings": self.settings}
        with out as od:
            files = []
            for which in tables:
                name = "trajectory_grid" if which == "grid" else which
                files.append(write_frame_atomic(column_units(self.to_frame(which)),  # type: ignore[arg-type]
                                                od / f"{name}.{fmt}", fmt))
            files.append(write_json_atomic(summary, od / "metrics.json", default=str))
            if plots:
                from dma_opt.plots import save_figure

                files.append(save_figure(self.plot("time"), od / "closed_loop.png"))
                files.append(save_figure(self.plot("phase"), od / "phase.png"))
            return [od.final(f) for f in files]


def closed_loop(
    controller: Any,
    config: Any = None,
    *,
    x0: float,
    t_final: float,
    v0: float = 0.0,
    disturbance: Any = None,
    reference: float | None = None,
    ideal_solenoids: bool = False,
    sample_dt: float | None = 1e-3,
) -> ClosedLoopResult:
    """Run ``controller`` in closed loop on the exact plant of ``config``.

    Parameters
    ----------
    controller : object
        ``reset()`` and ``step(measurement) -> pattern`` (:mod:`dma_opt.sim.protocol`).
    config : Config, optional
        Actuator, load and plant (:mod:`dma_opt.config`; default: the built-in default).
    x0 : float
        Initial position in m.
    t_final : float
        Simulated time in s.
    v0 : float
        Initial velocity in m/s.
    disturbance : float or Disturbance, optional
        Disturbance force in N (default: the configuration's).
    reference : float, optional
        Position reference for the metrics in m (default: the controller's).
    ideal_solenoids : bool
        Switch instantly (default: the configuration's switch-on/off times).
    sample_dt : float or None
        Uniform output grid in s (None: events and control instants only).

    Returns
    -------
    ClosedLoopResult
        Trajectory, records, settings, metrics.
    """
    from dma_opt.config import default_config
    from dma_opt.progress import ProgressController, progress
    from dma_opt.sim.closed_loop import run_closed_loop

    cfg = default_config() if config is None else config
    pl = cfg.plant
    chains = cfg.chains()
    d = pl.disturbance if disturbance is None else disturbance
    on, off = (0.0, 0.0) if ideal_solenoids else (pl.switch_on_time, pl.switch_off_time)
    n = int(np.ceil(float(t_final) / pl.control_period)) if t_final > 0 else 0
    with progress(n, "closed loop", unit="step") as bar:
        traj = run_closed_loop(chains, cfg.load(),
                               ProgressController(controller, bar), x0, v0, t_final,
                               control_period=pl.control_period, disturbance=d,
                               switch_on_time=on, switch_off_time=off, sample_dt=sample_dt)
    plant = {"x0_m": float(x0), "v0_m_s": float(v0), "t_final_s": float(t_final),
             "control_period_s": pl.control_period, "switch_on_time_s": on,
             "switch_off_time_s": off,
             "disturbance_N": d if isinstance(d, (int, float)) else repr(d)}
    return ClosedLoopResult.of(traj, controller, reference=reference, plant_settings=plant)
