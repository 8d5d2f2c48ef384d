r"""The report of a study store: ``report.md`` with tables, and the figures a reader looks at.

``write_report(DIR)`` (``dma-opt study report DIR``) reads ``DIR/runs.parquet`` and
``DIR/study.json`` and writes ``DIR/report/``:

* ``report.md``: the study's description and size (runs, points, scenarios, controllers,
  repeats, the compute time the runs took), failed runs with their errors, per-controller means
  of the spec's metrics, one table per metric over the axis points (mean, and the standard
  deviation over repeats when there are any), the solve statistics per controller, the Pareto
  front per controller (radius, toggles per second and coil on-time, all minimised) and, for each
  numeric axis, a power-law fit ``metric ~ c * value^b`` of the means (the slope ``b`` of
  ``log metric`` against ``log value`` by least squares).
* ``metric_<axis>.png``: the metrics against each axis, one line per controller (and scenario), the band from
  the smallest to the largest run at each value (:func:`dma_opt.plots.study_metric_figure`);
* ``heatmap_<metric>.png``: over the first two axes, one panel per controller (and scenario)
  (:func:`dma_opt.plots.study_heatmap_figure`);
* ``pareto.png``: radius against toggles per second coloured by coil on-time, one front per
  controller (:func:`dma_opt.plots.study_pareto_figure`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from dma_opt.io import write_text_atomic
from dma_opt.studies.spec import axis_label
from dma_opt.studies.store import load_runs, load_study

__all__ = ["pareto_table", "power_law_slope", "write_report"]

_FMT_MM = {"radius", "position_radius", "offset", "limit_cycle_amplitude", "final_centre",
           "reference"}


def _fmt(metric: str, v: float) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if metric in _FMT_MM:
        return f"{v * 1e3:.3f}"
    if metric == "switch_work":
        return f"{v * 1e3:.2f}"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return f"{v:.3g}"


def _unit(metric: str) -> str:
    if metric in _FMT_MM:
        return f"{metric} (mm)"
    if metric == "switch_work":
        return "switch_work (mJ)"
    return metric


def power_law_slope(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope ``b`` of ``log y = log c + b log x`` (nan with < 2 positive points).

    Parameters
    ----------
    x, y : array_like
        The values; pairs with a non-positive or non-finite entry are left out.

    Returns
    -------
    float
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if ok.sum() < 2 or np.ptp(np.log(x[ok])) == 0:
        return math.nan
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


def pareto_table(means: Any, objectives: tuple[str, ...] = ("radius", "toggles_per_second",
                                                            "coil_on_time"),
                 by: str = "controller") -> Any:
    """The rows of ``means`` on the Pareto front of ``objectives`` (all minimised), per controller.

    Parameters
    ----------
    means : pandas.DataFrame
        One row per point and controller, with a ``controller`` column and the objectives.
    objectives : tuple of str
        The columns to minimise.
    by : str
        One front per value of this column.

    Returns
    -------
    pandas.DataFrame
        The front's rows, per controller, sorted by the first objective.
    """
    import pandas as pd

    from dma_opt.plots import pareto_mask

    parts = []
    for _, g in means.groupby(by, sort=False):
        mask = pareto_mask(g[list(objectives)].to_numpy(dtype=float))
        parts.append(g[mask].sort_values(objectives[0]))
    return pd.concat(parts) if parts else means.iloc[:0]


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(r) + " |" for r in rows])


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name)


def write_report(store: str | os.PathLike[str], out: str | os.PathLike[str] | None = None
                 ) -> list[Path]:
    """Write the report of a study store (see the module docstring); returns the files written.

    Parameters
    ----------
    store : path-like
        The study's results folder.
    out : path-like, optional
        The report folder (default ``store/report``), written whole or not at all with a
        ``manifest.json`` (:class:`dma_opt.io.OutputFolder`); an earlier report there is replaced.

    Raises
    ------
    ConfigError
        ``store`` is not a study store or has no finished run.
    """
    from dma_opt.io import OutputFolder

    info = load_study(store)
    df = load_runs(store)
    folder = OutputFolder(Path(out) if out is not None else Path(store) / "report")
    with folder:  # whole or not at all, with a manifest; an earlier report is replaced
        files = [folder.final(f) for f in _write(info, df, Path(folder / "."))]
    return files


def _write(info: dict[str, Any], df: Any, out_dir: Path) -> list[Path]:
    from dma_opt.plots import (
        save_figure,
        study_heatmap_figure,
        study_metric_figure,
        study_pareto_figure,
    )

    files: list[Path] = []
    axes = [a for a in info["axes"] if a["key"] in df.columns]
    keys = [a["key"] for a in axes]
    # an axis the spec gave no label of its own is labelled with its key (and unit)
    labels = {a["key"]: (a["label"] if a.get("label") not in (None, "", a["key"])
                         else axis_label(a["key"])) for a in axes}
    metrics = list(info["metrics"])
    ok = df[df["status"] == "ok"].copy()
    failed = df[df["status"] != "ok"]
    controllers = [c["name"] for c in info["controllers"]]
    scenarios = [s["name"] for s in info["scenarios"]]
    compute = float(np.nansum(df.get("setup_s", 0.0)) + np.nansum(df.get("run_s", 0.0)))
    lines = [f"# Study `{info['name']}`", ""]
    if info.get("description"):
        lines += [info["description"].strip(), ""]
    n_pts = math.prod(len(a["values"]) for a in info["axes"]) if info["axes"] else 1
    lines += [
        "## Size", "",
        (f"{info['n_runs']} runs = {n_pts} axis points x {len(scenarios)} scenario(s) x "
        f"{len(controllers)} controller(s) x {info['repeats']} repeat(s); {len(df)} finished "
        f"({len(failed)} failed). Each run: {info['t_final']} s of closed loop, metrics over "
        f"the last {info['window']} s. The runs took {compute:.0f} s of compute in total "
        f"(setup and loop, summed over workers)."), "",
        "Axes: " + (", ".join(f"`{a['key']}` = {a['values']}" for a in info["axes"]) or "none")
        + ".", "",
        "Scenarios: " + ", ".join(f"`{s}`" for s in scenarios) + ". Controllers: "
        + ", ".join(f"`{c['name']}` ({c['type']}"
                    + (f", {c['settings']}" if c["settings"] else "")
                    + (f", {c['options']}" if c["options"] else "") + ")"
                    for c in info["controllers"]) + ".", "",
    ]
    if len(failed):
        lines += ["## Failed runs", ""]
        rows = [
            [str(r["run_id"]), str(r["controller"]), str(r["scenario"])]
            + [str(r[k]) for k in keys] + [str(r["error"])[:160]]
            for _, r in failed.head(20).iterrows()]
        lines += _md_table(["run", "controller", "scenario", *[labels[k] for k in keys], "error"],
                           rows) + [""]
    if ok.empty:
        lines += ["No run finished without error."]
        files.append(write_text_atomic(out_dir / "report.md", "\n".join(lines) + "\n"))
        return files
    # --- means per controller (and scenario)
    by_cs = ["controller"] + (["scenario"] if len(scenarios) > 1 else [])
    lines += ["## Means over every run", "",
              "Lengths in mm; each cell the mean over axis points and repeats.", ""]
    rows = []
    for key, g in ok.groupby(by_cs, sort=False):
        key = key if isinstance(key, tuple) else (key,)
        rows.append([str(k) for k in key] + [_fmt(m, float(g[m].mean())) for m in metrics])
    lines += _md_table(by_cs + [_unit(m) for m in metrics], rows) + [""]
    # --- per-point tables
    group_cols = keys + (["scenario"] if len(scenarios) > 1 else [])
    if group_cols:
        lines += ["## Per axis point", ""]
        if info["repeats"] > 1:
            lines += [(f"Mean ± standard deviation over the {info['repeats']} repeats "
                      "(each its own seed)."), ""]
        for m in metrics:
            lines += [f"### {_unit(m)}", ""]
            stats = ok.groupby(group_cols + ["controller"], sort=False)[m].agg(["mean", "std"])
            rows = []
            for pt, _ in ok.groupby(group_cols, sort=False):
                pt = pt if isinstance(pt, tuple) else (pt,)
                cells = []
                for c in controllers:
                    try:
                        mean, std = stats.loc[(*pt, c)]
                    except KeyError:
                        cells.append("-")
                        continue
                    cell = _fmt(m, float(mean))
                    if info["repeats"] > 1 and np.isfinite(std):
                        cell += " ± " + _fmt(m, float(std))
                    cells.append(cell)
                rows.append([str(v) for v in pt] + cells)
            lines += _md_table([labels.get(k, k) for k in group_cols] + controllers, rows) + [""]
    # --- solver statistics
    lines += ["## Solve statistics per controller", "",
              ("Per-step wall time of the controller (all) and of the MPC solve (MPC only): "
              "median of the runs' medians, largest p95 and maximum; fraction of steps solved to "
              "proven optimality and fallbacks over every run."), ""]
    rows = []
    for c, g in ok.groupby("controller", sort=False):
        rows.append([str(c), _fmt("", float(g["step_ms_median"].median())),
                     _fmt("", float(g["step_ms_p95"].max())),
                     _fmt("", float(g["step_ms_max"].max())),
                     _fmt("", float(g["solve_ms_median"].median())),
                     _fmt("", float(g["solve_ms_max"].max())),
                     _fmt("", float(g["optimal_fraction"].min())),
                     _fmt("", float(g["fallbacks"].sum(min_count=1)))])
    lines += _md_table(["controller", "step ms median", "step ms p95 (max)", "step ms max",
                        "solve ms median", "solve ms max", "optimal fraction (min)",
                        "fallbacks"], rows) + [""]
    # --- Pareto fronts
    means = (ok.groupby(group_cols + ["controller"], sort=False)
             [["radius", "toggles_per_second", "coil_on_time", *[m for m in metrics if m not in
                                                                  ("radius", "toggles_per_second",
                                                                   "coil_on_time")]]]
             .mean().reset_index()) if group_cols else (
        ok.groupby(["controller"], sort=False)[["radius", "toggles_per_second", "coil_on_time"]]
        .mean().reset_index())
    # one front, line and panel per controller, and per scenario when there are several
    by = "controller"
    if len(scenarios) > 1:
        by = "controller / scenario"
        ok[by] = ok["controller"].astype(str) + " / " + ok["scenario"].astype(str)
        means[by] = means["controller"].astype(str) + " / " + means["scenario"].astype(str)
    front = pareto_table(means, by=by)
    lines += ["## Pareto fronts", "",
              ("Points (means over repeats) not dominated in phase-plane radius, toggles per "
              "second and coil on-time (all three minimised), per controller (and scenario)."), ""]
    rows = [[str(r["controller"])] + [str(r[k]) for k in group_cols]
            + [_fmt("radius", r["radius"]), _fmt("", r["toggles_per_second"]),
               _fmt("", r["coil_on_time"])] for _, r in front.iterrows()]
    lines += _md_table(["controller", *[labels.get(k, k) for k in group_cols], "radius (mm)",
                        "toggles/s",
                        "coil on-time (coil-s)"], rows) + [""]
    fig = study_pareto_figure(means, annotate=keys[:2], by=by)
    files.append(save_figure(fig, out_dir / "pareto.png", dpi=120))
    # --- power laws
    numeric = [k for k in keys if np.issubdtype(ok[k].dtype, np.number)
               and (ok[k] > 0).all() and ok[k].nunique() >= 3]
    if numeric:
        lines += ["## Power-law fits", "",
                  ("Slope b of a least-squares fit log(mean metric) = log c + b log(value) over "
                  "each numeric axis (means over everything else); b < 0: the metric shrinks as "
                  "the value grows."), ""]
        rows = []
        for k in numeric:
            for c, g in ok.groupby("controller", sort=False):
                mm = g.groupby(k)[metrics].mean()
                rows.append([labels[k], str(c)] + [
                    f"{power_law_slope(mm.index.to_numpy(), mm[m].to_numpy()):.2f}"
                    for m in metrics])
        lines += _md_table(["axis", "controller", *metrics], rows) + [""]
    # --- figures
    lines += ["## Figures", ""]
    show = metrics[:4]
    for k in keys:
        if not np.issubdtype(ok[k].dtype, np.number):
            continue
        fig = study_metric_figure(ok, k, show, axis_label=labels[k], by=by)
        name = f"metric_{_safe(k)}.png"
        files.append(save_figure(fig, out_dir / name, dpi=110))
        lines.append(f"![{k}]({name})")
    if len(keys) >= 2:
        for m in metrics[:2]:
            fig = study_heatmap_figure(ok, keys[0], keys[1], m, x_label=labels[keys[0]],
                                       y_label=labels[keys[1]], by=by)
            name = f"heatmap_{_safe(m)}.png"
            files.append(save_figure(fig, out_dir / name, dpi=110))
            lines.append(f"![{m}]({name})")
    lines.append("![pareto](pareto.png)")
    files.append(write_text_atomic(out_dir / "report.md", "\n".join(lines) + "\n"))
    return files
