"""Every figure of dma_opt (the drawing edge).

Every function returns a matplotlib Figure and never shows it; :func:`save_figure` writes it
atomically.  matplotlib is imported lazily, with the Agg backend when no display backend was
chosen.  Lengths are drawn in mm, velocities in mm/s, times in s.

* :func:`force_length_figure`: force, stiffness and unit classes against chain length (paper
  Figs. 8a and 17).
* :func:`phase_portrait`: velocity against position of one or more trajectories, with the
  critical, slack and ultimate lengths (paper Figs. 8-12, 15).
* :func:`time_plot`: position, per-unit counts and the energy ledger against time (open loop).
* :func:`closed_loop_figure`: a closed-loop run against time: position with reference and
  bounds, velocity, per-unit counts commanded and effective, solenoid toggles, and the solve
  time of every step when the controller recorded one.
* :func:`horizon_figure`: one MPC solve: the predicted positions and velocities over the horizon
  against the bounds and the reference, and the planned pattern of every step.

Legends never cover data: :func:`legend_outside` (beside one panel), :func:`figure_legend_below`
(one legend for several panels) and :func:`place_labels` (point labels that do not overlap).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dma_opt.model.chain import Chain
from dma_opt.model.unit import UnitClass

if TYPE_CHECKING:
    from dma_opt.sim.trajectory import Trajectory


def _plt() -> Any:
    import matplotlib

    if "MPLBACKEND" not in os.environ:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 120) -> Path:
    """Save a figure atomically (temporary file, then rename; mode from the umask) and close it.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.
    path : path-like
        Destination; the format follows its suffix (``.png`` when it has none).
    dpi : int
        Resolution of raster formats.

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    from dma_opt.io import _write_atomic

    p = Path(path)
    fmt = p.suffix[1:].lower() or "png"
    try:
        return _write_atomic(p, lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight",
                                                         format=fmt))
    finally:
        _plt().close(fig)


def legend_outside(ax: Any, *, fontsize: float = 7, **kwargs: Any) -> Any:
    """The legend of ``ax`` to the right of the axes, where it cannot cover data.

    :func:`save_figure` saves with a tight bounding box, so the legend is in the file.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axes whose labelled artists are listed.
    fontsize : float
        Font size of the entries.
    **kwargs
        Passed on to :meth:`matplotlib.axes.Axes.legend` (``title``, ``ncol``, ...).

    Returns
    -------
    matplotlib.legend.Legend
    """
    return ax.legend(fontsize=fontsize, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                     borderaxespad=0.0, **kwargs)


def figure_legend_below(fig: Any, axes: Sequence[Any], *, fontsize: float = 8,
                        ncol: int | None = None) -> Any:
    """One legend for several panels, below them: each label once, none over the data.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.
    axes : sequence of matplotlib.axes.Axes
        The panels whose labelled artists are collected (the first occurrence of a label wins).
    fontsize : float
        Font size of the entries.
    ncol : int, optional
        Columns (default: all entries in one row when there are at most three, else two rows).

    Returns
    -------
    matplotlib.legend.Legend
    """
    handles: dict[str, Any] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    n = len(handles)
    cols = ncol if ncol is not None else (n if n <= 3 else int(np.ceil(n / 2)))
    return fig.legend(list(handles.values()), list(handles), loc="upper center",
                      bbox_to_anchor=(0.5, 0.0), ncol=max(1, cols), fontsize=fontsize,
                      frameon=False)


def _overlaps(a: Any, boxes: Sequence[Any]) -> bool:
    return any(a.overlaps(b) for b in boxes)


def place_labels(ax: Any, x: Sequence[float], y: Sequence[float], texts: Sequence[str], *,
                 avoid: tuple[Sequence[float], Sequence[float]] | None = None,
                 fontsize: float = 6, marker_pt: float = 4.0) -> list[Any]:
    """Write ``texts`` beside the points ``(x, y)`` so that no two labels overlap.

    A small greedy de-overlap in the spirit of adjustText: each label in turn takes the first
    of 8 positions around its point (right, left, above, below and the diagonals), at 1, 2.5
    and 4.5 times the base offset, whose box overlaps no label placed before, no marker of
    ``avoid`` (and of the labelled points) and stays inside the axes; a label moved away from
    its point gets a thin leader line.  When no position is free, the least crowded one is
    used.  Call it after the layout is final (``tight_layout``, colour bars): the boxes are
    measured in display coordinates.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axes (with its final limits and position).
    x, y : sequence of float
        The labelled points, in data coordinates.
    texts : sequence of str
        One label per point.
    avoid : (sequence of float, sequence of float), optional
        Further points (data coordinates) no label may cover, e.g. every marker of the plot.
    fontsize : float
        Font size of the labels.
    marker_pt : float
        Half the width of a marker in points (the box kept free around each point).

    Returns
    -------
    list of matplotlib.text.Annotation
        The labels drawn.
    """
    from matplotlib.transforms import Bbox

    fig = ax.figure
    fig.canvas.draw()  # a renderer, and the final transforms
    renderer = fig.canvas.get_renderer()
    px = fig.dpi / 72.0  # points -> display pixels
    r = marker_pt * px
    ox, oy = (list(avoid[0]), list(avoid[1])) if avoid is not None else ([], [])
    pts = ax.transData.transform(np.column_stack([list(x) + ox, list(y) + oy])) \
        if (len(x) + len(ox)) else np.zeros((0, 2))
    markers = [Bbox.from_extents(u - r, v - r, u + r, v + r) for u, v in pts]
    frame = ax.get_window_extent(renderer)
    placed: list[Any] = []
    out: list[Any] = []
    base = 3.0
    dirs = [(1, 1, "left", "bottom"), (1, -1, "left", "top"), (-1, 1, "right", "bottom"),
            (-1, -1, "right", "top"), (1, 0, "left", "center"), (-1, 0, "right", "center"),
            (0, 1, "center", "bottom"), (0, -1, "center", "top")]
    for k, (xk, yk, txt) in enumerate(zip(x, y, texts, strict=True)):
        best = None
        for scale in (1.0, 2.5, 4.5):
            for dx, dy, ha, va in dirs:
                off = (dx * (base + marker_pt) * scale, dy * (base + marker_pt) * scale)
                t = ax.annotate(txt, (xk, yk), xytext=off, textcoords="offset points",
                                fontsize=fontsize, ha=ha, va=va, zorder=4)
                bb = t.get_window_extent(renderer)
                others = [m for i, m in enumerate(markers) if i != k]
                clash = (sum(bb.overlaps(b) for b in placed) + sum(bb.overlaps(m) for m in others)
                         + (0 if frame.contains(bb.x0, bb.y0) and frame.contains(bb.x1, bb.y1)
                            else 1))
                if best is None or clash < best[0]:
                    if best is not None:
                        best[1].remove()
                    best = (clash, t, bb, scale)
                else:
                    t.remove()
                if clash == 0:
                    break
            if best is not None and best[0] == 0:
                break
        _, t, bb, scale = best  # type: ignore[misc]
        if scale > 1.0:
            t.remove()
            t = ax.annotate(txt, (xk, yk), xytext=t.xyann, textcoords="offset points",
                            fontsize=fontsize, ha=t.get_ha(), va=t.get_va(), zorder=4,
                            arrowprops={"arrowstyle": "-", "lw": 0.5, "color": "0.4",
                                        "shrinkA": 0, "shrinkB": 2})
        placed.append(bb)
        out.append(t)
    return out


def _label(pattern: Sequence[int] | np.ndarray) -> str:
    return "[" + " ".join(str(int(v)) for v in np.asarray(pattern).ravel()) + "]"


def force_length_figure(
    chain: Chain,
    patterns: Sequence[Sequence[int]] | np.ndarray,
    lengths: np.ndarray | None = None,
    *,
    stiffness: bool = True,
    classes: bool = False,
) -> Any:
    """Force (and stiffness, and unit classes) against chain length for some patterns.

    The critical lengths of each pattern are drawn as dotted vertical lines and its ultimate length
    (pull-out) as a dashed one, as in the paper's Figures 8a and 17.

    Parameters
    ----------
    chain : Chain
        The chain.
    patterns : array_like, shape (B, P)
        Patterns to draw.
    lengths : ndarray, optional
        Chain lengths in m (default: from below the slack length to past the ultimate length).
    stiffness : bool
        Add a stiffness panel.
    classes : bool
        Add a unit-class strip per pattern.

    Returns
    -------
    matplotlib.figure.Figure
        The figure.
    """
    plt = _plt()
    pats = np.atleast_2d(np.asarray(patterns))
    if lengths is None:
        lo = float(np.min(chain.slack_length(pats))) - 0.002
        ult = np.asarray(chain.ultimate_length(pats), dtype=float)
        hi = float(np.max(np.where(np.isfinite(ult), ult, lo + 0.03))) + 0.003
        lengths = np.linspace(max(lo, 0.0), hi, 1200)
    nrows = 1 + int(stiffness) + int(classes) * len(pats)
    heights = [3.0] + ([2.2] if stiffness else []) + [0.9] * (int(classes) * len(pats))
    fig, axes = plt.subplots(nrows, 1, sharex=True, figsize=(7.0, sum(heights)),
                             gridspec_kw={"height_ratios": heights}, squeeze=False)
    axes = axes[:, 0]
    tab = chain.table(pats)
    F = tab.force(lengths)
    K = tab.stiffness(lengths)
    crit = tab.critical_lengths()
    ult = tab.ultimate_length()
    for b, p in enumerate(pats):
        (line,) = axes[0].plot(lengths * 1e3, F[b], label=_label(p))
        col = line.get_color()
        for c in np.unique(crit[b][~np.isnan(crit[b])]):
            for ax in axes[: 1 + int(stiffness)]:
                ax.axvline(c * 1e3, color=col, ls=":", lw=1)
        if np.isfinite(ult[b]):
            for ax in axes[: 1 + int(stiffness)]:
                ax.axvline(ult[b] * 1e3, color=col, ls="--", lw=1)
        if stiffness:
            axes[1].step(lengths * 1e3, K[b], where="post", color=col)
    axes[0].set_ylabel("chain force (N)")
    axes[0].legend(title="pattern (dotted: critical, dashed: ultimate)", fontsize=8)
    axes[0].grid(alpha=0.3)
    if stiffness:
        axes[1].set_ylabel("stiffness (N/m)")
        axes[1].grid(alpha=0.3)
    if classes:
        C = tab.unit_classes(lengths)
        cmap = plt.get_cmap("viridis", 4)
        for b, p in enumerate(pats):
            ax = axes[1 + int(stiffness) + b]
            ax.imshow(C[b].T, aspect="auto", cmap=cmap, vmin=-0.5, vmax=3.5, interpolation="nearest",
                      extent=(lengths[0] * 1e3, lengths[-1] * 1e3, chain.n_units - 0.5, -0.5))
            ax.set_yticks(range(chain.n_units))
            ax.set_ylabel(f"{_label(p)}\nunit", fontsize=8)
        handles = [plt.Rectangle((0, 0), 1, 1, color=cmap(int(c))) for c in UnitClass]
        axes[-1].legend(handles, [f"Class {c.name}" for c in UnitClass], ncol=4, fontsize=7,
                        loc="upper center", bbox_to_anchor=(0.5, -0.6))
    axes[-1].set_xlabel("chain length (mm)")
    fig.tight_layout()
    return fig


def _pattern_lines(traj: Trajectory, chain: int = 0) -> dict[str, list[float]]:
    """Critical, slack and ultimate lengths of every effective pattern, as positions x."""
    ch = traj.chains[chain]
    form = traj.load.form
    a, b = form.alpha[chain], form.beta[chain]
    out: dict[str, list[float]] = {"critical": [], "slack": [], "ultimate": []}
    for masks in traj.effective_masks:
        mk = masks[chain]
        tab = ch.table(mk)
        crit = tab.critical_lengths()[0]
        out["critical"] += [(L - a) * b for L in crit[np.isfinite(crit)]]
        out["slack"].append((float(tab.slack_length[0]) - a) * b)
        u = float(tab.ultimate_length()[0])
        if np.isfinite(u):
            out["ultimate"].append((u - a) * b)
    return {k: sorted(set(np.round(v, 12))) for k, v in out.items()}


def phase_portrait(
    trajs: Sequence[tuple[Trajectory, str]],
    *,
    origin: float = 0.0,
    title: str = "",
    lines_from: int = 0,
    draw_ultimate: bool = True,
    extra: Sequence[tuple[np.ndarray, np.ndarray, str, str]] = (),
    ax: Any = None,
) -> Any:
    """Velocity against position (mm, mm/s, relative to ``origin``) for one or more trajectories.

    Vertical lines: the critical lengths (Class II -> III, solid grey) of the effective patterns of
    trajectory ``lines_from``, its slack lengths (dotted) and ultimate lengths (red dashed).
    Pull-out events are marked with a red x.

    Parameters
    ----------
    trajs : sequence of (Trajectory, str)
        The runs and their legend labels.
    origin : float
        Position (m) drawn as 0.
    title : str
        Axes title.
    lines_from : int
        Index of the run whose patterns give the vertical lines.
    draw_ultimate : bool
        Draw the ultimate (pull-out) lengths.
    extra : sequence of (ndarray, ndarray, str, str)
        Further curves ``(x, v, label, style)`` in m and m/s.
    ax : matplotlib.axes.Axes, optional
        Draw into these axes instead of a new figure.

    Returns
    -------
    matplotlib.figure.Figure
        The figure holding the axes.
    """
    plt = _plt()
    if ax is None:
        fig, ax = plt.subplots(figsize=(8.6, 4.6))
    else:
        fig = ax.figure
    for k, (tr, label) in enumerate(trajs):
        ax.plot(1e3 * (tr.x - origin), 1e3 * tr.v, lw=1.0, label=label, color=f"C{k}")
        po = tr.events_of("pullout") + tr.events_of("latch_failed")
        if po:
            ax.plot([1e3 * (e.x - origin) for e in po], [1e3 * e.v for e in po], "rx", ms=8,
                    mew=2, label="pull-out" if k == 0 else None)
    for x, v, label, style in extra:
        ax.plot(1e3 * (np.asarray(x) - origin), 1e3 * np.asarray(v), style, lw=1.0, label=label)
    if trajs:
        ln = _pattern_lines(trajs[lines_from][0])
        for i, xc in enumerate(ln["critical"]):
            ax.axvline(1e3 * (xc - origin), color="0.45", lw=0.9,
                       label="critical lengths" if i == 0 else None)
        for i, xs in enumerate(ln["slack"]):
            ax.axvline(1e3 * (xs - origin), color="0.45", lw=0.9, ls=":",
                       label="slack length" if i == 0 else None)
        if draw_ultimate:
            for i, xu in enumerate(ln["ultimate"]):
                ax.axvline(1e3 * (xu - origin), color="tab:red", lw=0.9, ls="--",
                           label="ultimate length (pull-out)" if i == 0 else None)
    ax.axhline(0.0, color="0.8", lw=0.6, zorder=0)
    ax.set_xlabel("position x [mm]" if origin == 0.0
                  else f"position x - {1e3 * origin:.1f} mm  [mm]")
    ax.set_ylabel("velocity [mm/s]")
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.grid(alpha=0.25)
    fig.tight_layout()
    return fig


def time_plot(traj: Trajectory, *, title: str = "") -> Any:
    """Position, effective counts per unit and the energy ledger against time.

    Parameters
    ----------
    traj : Trajectory
        The run.
    title : str
        Title of the top panel.

    Returns
    -------
    matplotlib.figure.Figure
        Three panels sharing the time axis.
    """
    from dma_opt.sim.trajectory import CHAIN_NAMES

    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(7.0, 7.0), sharex=True)
    ax = axes[0]
    ax.plot(traj.t, 1e3 * traj.x, lw=1.0)
    ax.set_ylabel("x [mm]")
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.25)
    ax = axes[1]
    for c in range(traj.n_chains):
        eff = traj.effective_counts(c)
        for i in range(eff.shape[1]):
            ax.step(traj.t, eff[:, i], where="post", lw=1.0,
                    label=f"chain {CHAIN_NAMES[c]} unit {i}")
    ax.set_ylabel("active motor units")
    legend_outside(ax)  # a fixed place: "best" searches every sample (slow on long runs)
    ax.grid(alpha=0.25)
    ax = axes[2]
    ax.plot(traj.t, 1e3 * traj.total_energy(), label="total stored + kinetic", lw=1.0)
    ax.plot(traj.t, 1e3 * traj.kinetic_energy(), label="kinetic", lw=0.7)
    ax.plot(traj.t, 1e3 * traj.work_switch, label="work of pattern switches", lw=1.0)
    if np.any(traj.work_pullout):
        ax.plot(traj.t, 1e3 * traj.work_pullout, label="lost at pull-outs", lw=1.0)
    if np.any(traj.work_disturbance):
        ax.plot(traj.t, 1e3 * traj.work_disturbance, label="work of the disturbance", lw=1.0)
    if np.any(traj.work_damping):
        ax.plot(traj.t, -1e3 * traj.work_damping, label="lost to damping", lw=1.0)
    ax.set_ylabel("energy [mJ]")
    ax.set_xlabel("t [s]")
    legend_outside(ax)
    ax.grid(alpha=0.25)
    fig.tight_layout()
    return fig


def _field(record: Any, name: str) -> Any:
    """A field of a step record: a typed record (attribute) or a mapping (key)."""
    return record[name] if isinstance(record, dict) else getattr(record, name)


def _count_changes(steps: Sequence[Any]) -> np.ndarray:
    """Motor-unit count changes commanded at each control step (sum over units and chains)."""
    out = np.zeros(len(steps))
    for k in range(1, len(steps)):
        out[k] = sum(int(np.abs(np.asarray(a) - np.asarray(b)).sum())
                     for a, b in zip(steps[k].commanded, steps[k - 1].commanded, strict=True))
    return out


def closed_loop_figure(
    traj: Trajectory,
    *,
    reference: float | None = None,
    bounds: tuple[float, float] | None = None,
    records: Sequence[dict] | None = None,
    title: str = "",
) -> Any:
    """A closed-loop run against time.

    Panels, sharing the time axis: position (with the reference and the position bounds when
    given), velocity, the effective count of every unit (solid) with the commanded count
    (dotted, the solenoids lag; unit k is drawn 0.07 k higher so equal counts stay visible), the motor-unit count changes commanded per step with their
    running total, and the solve time of every step when ``records`` are given (log scale; the
    marker shows the status: dots for ``optimal``, crosses otherwise).

    Parameters
    ----------
    traj : Trajectory
        The run (:func:`dma_opt.sim.run_closed_loop`).
    reference : float, optional
        Position reference in m.
    bounds : tuple of float, optional
        Position bounds ``(x_min, x_max)`` in m.
    records : sequence, optional
        Per-step solve records with fields ``t``, ``solve_time_s`` and ``status`` (typed
        records or mappings: :attr:`dma_opt.control.mpc.controller.HybridMPC.records`).
    title : str
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
        Four panels, five with ``records``.
    """
    from dma_opt.sim.trajectory import CHAIN_NAMES

    plt = _plt()
    n = 5 if records else 4
    fig, axes = plt.subplots(n, 1, figsize=(8.0, 1.9 * n + 0.6), sharex=True)
    ax = axes[0]
    ax.plot(traj.t, 1e3 * traj.x, lw=1.0, color="C0", label="position")
    if reference is not None:
        ax.axhline(1e3 * reference, color="tab:red", ls="--", lw=0.9, label="reference")
    if bounds is not None:
        for i, b in enumerate(bounds):
            ax.axhline(1e3 * b, color="0.4", ls=":", lw=0.9,
                       label="position bounds" if i == 0 else None)
    ax.set_ylabel("x [mm]")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.25)
    axes[1].plot(traj.t, 1e3 * traj.v, lw=0.9, color="C1")
    axes[1].axhline(0.0, color="0.7", lw=0.6)
    axes[1].set_ylabel("v [mm/s]")
    axes[1].grid(alpha=0.25)
    ax = axes[2]
    k = 0
    ts = np.array([s.t for s in traj.steps])
    for c in range(traj.n_chains):
        eff = traj.effective_counts(c)
        for i in range(eff.shape[1]):
            col = f"C{k % 10}"
            off = 0.07 * k  # units with equal counts would hide each other
            ax.step(traj.t, eff[:, i] + off, where="post", lw=1.0, color=col,
                    label=f"{CHAIN_NAMES[c]}{i}" if traj.n_chains > 1 else f"unit {i}")
            if traj.steps:
                cmd = np.array([int(np.asarray(s.commanded[c])[i]) for s in traj.steps])
                ax.step(ts, cmd + off, where="post", lw=0.8, ls=":", color=col)
            k += 1
    ax.set_ylabel("active motor units\n(dotted: commanded)", fontsize=8)
    ax.legend(fontsize=6, ncol=min(8, k), loc="upper right")
    ax.grid(alpha=0.25)
    ax = axes[3]
    if traj.steps:
        ch = _count_changes(traj.steps)
        ax.bar(ts, ch, width=0.8 * (ts[1] - ts[0]) if len(ts) > 1 else 0.01, color="C2",
               label="per step")
        ax2 = ax.twinx()
        ax2.plot(ts, np.cumsum(ch), color="C3", lw=1.0)
        ax2.set_ylabel("running total", color="C3", fontsize=8)
    ax.set_ylabel("count changes\ncommanded", fontsize=8)
    ax.grid(alpha=0.25)
    if records:
        ax = axes[4]
        t_r = np.array([_field(r, "t") for r in records])
        st = np.array([_field(r, "solve_time_s") for r in records]) * 1e3
        ok = np.array([_field(r, "status") == "optimal" for r in records])
        ax.plot(t_r[ok], st[ok], ".", ms=3, color="C0", label="optimal")
        if (~ok).any():
            ax.plot(t_r[~ok], st[~ok], "x", ms=4, color="tab:red", label="other status")
        ax.set_yscale("log")
        ax.set_ylabel("solve time [ms]")
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.25)
    axes[-1].set_xlabel("t [s]")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def horizon_figure(result: Any, problem: Any, *, title: str = "") -> Any:
    """One MPC solve: the predicted horizon against the bounds, the reference and pull-out.

    Top: predicted position at steps ``0..T`` with the reference over the horizon, the position
    bounds, and, per step, the ultimate length of the planned pattern (the pull-out limit the
    plan keeps below; chain A only).  Middle: predicted velocity.  Bottom: the planned count of
    every unit per step.

    Parameters
    ----------
    result : MPCResult
        The solve (``plan`` (T, n_chains, P), ``states`` (T+1, 2), ``status``, ``objective``).
    problem : MPCProblem
        The problem it solved (its settings, reference, model and previous pattern).
    title : str
        Figure title (default: status and objective).

    Returns
    -------
    matplotlib.figure.Figure
        Three panels over the step index.
    """
    plt = _plt()
    s = problem.settings
    T = s.horizon
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 7.0), sharex=True)
    steps = np.arange(T + 1)
    ax = axes[0]
    if result.states.size:
        ax.plot(steps, 1e3 * result.states[:, 0], "o-", ms=3, lw=1.0, label="predicted x")
    ax.step(np.arange(1, T + 1), 1e3 * np.asarray(problem.reference), where="mid",
            color="tab:red", ls="--", lw=0.9, label="reference")
    ax.axhline(1e3 * s.x_min, color="0.4", ls=":", lw=0.9, label="position bounds")
    ax.axhline(1e3 * s.x_max, color="0.4", ls=":", lw=0.9)
    if result.plan.size and s.pullout:
        chain = problem.model.chains[0]
        ult = np.array([float(chain.ultimate_length(p[0])) for p in result.plan])
        fin = np.isfinite(ult)
        if fin.any():
            ax.hlines(1e3 * ult[fin], np.arange(T)[fin], np.arange(T)[fin] + 1,
                      color="tab:orange", lw=1.5, label="ultimate length of the plan")
    ax.set_ylabel("x [mm]")
    legend_outside(ax)
    ax.grid(alpha=0.25)
    ax = axes[1]
    if result.states.size:
        ax.plot(steps, 1e3 * result.states[:, 1], "o-", ms=3, lw=1.0, color="C1")
    ax.axhline(0.0, color="0.7", lw=0.6)
    ax.set_ylabel("v [mm/s]")
    ax.grid(alpha=0.25)
    ax = axes[2]
    if result.plan.size:
        plan = np.asarray(result.plan)
        k = 0
        for c in range(plan.shape[1]):
            for i in range(plan.shape[2]):
                prev = int(np.asarray(problem.previous[c])[i])
                y = np.concatenate([[prev], plan[:, c, i]])
                ax.step(np.arange(-1, T), y + 0.06 * k, where="post", lw=1.0,
                        label=("AB"[c] if plan.shape[1] > 1 else "unit ") + str(i))
                k += 1
        ax.legend(fontsize=6, ncol=min(8, k), loc="upper right")
    ax.set_ylabel("planned active\nmotor units", fontsize=8)
    ax.set_xlabel("step of the horizon (step -1: the pattern applied now)")
    ax.grid(alpha=0.25)
    fig.suptitle(title or f"MPC solve: {result.status}, objective {result.objective:.6g}, "
                 f"horizon {T}", fontsize=10)
    fig.tight_layout()
    return fig


# --- studies (dma_opt.studies.report) --------------------------------------------------------
#: Units and scale factors for study metrics on plots: column -> (label, factor).
STUDY_UNITS: dict[str, tuple[str, float]] = {
    "radius": ("phase-plane radius (mm)", 1e3),
    "position_radius": ("position radius (mm)", 1e3),
    "offset": ("offset (mm)", 1e3),
    "limit_cycle_amplitude": ("limit-cycle amplitude (mm)", 1e3),
    "toggles_per_second": ("toggles per second", 1.0),
    "coil_on_time": ("coil on-time (coil-s)", 1.0),
    "switch_work": ("switch work (mJ)", 1e3),
    "settling_time": ("settling time (s)", 1.0),
    "solve_ms_median": ("median solve time (ms)", 1.0),
    "solve_ms_max": ("largest solve time (ms)", 1.0),
}


def _study_label(metric: str) -> tuple[str, float]:
    return STUDY_UNITS.get(metric, (metric, 1.0))


def study_metric_figure(df: Any, axis: str, metrics: Sequence[str], *, by: str = "controller",
                        axis_label: str | None = None, log_x: bool = False,
                        log_y: Sequence[str] = ()) -> Any:
    """A metric against one swept value: one line per ``by`` group, mean and spread over seeds.

    Parameters
    ----------
    df : pandas.DataFrame
        Study rows (``dma_opt.studies.store.load_runs``), finished runs only.
    axis : str
        The swept column on the x axis.
    metrics : sequence of str
        One panel per metric.
    by : str
        Column whose values get one line each (default the controller).
    axis_label : str, optional
        x-axis label (default the column name).
    log_x : bool
        Logarithmic x axis.
    log_y : sequence of str
        Metrics drawn on a logarithmic y axis.

    Returns
    -------
    matplotlib.figure.Figure
        Line: the mean over every run at that value (seeds, scenarios and other axes); band: the
        smallest to the largest of them; dots: each run.
    """
    plt = _plt()
    n = len(metrics)
    fig, axs = plt.subplots(1, n, figsize=(4.6 * n, 3.6), squeeze=False)
    for ax, metric in zip(axs[0], metrics, strict=True):
        label, f = _study_label(metric)
        for i, (name, g) in enumerate(df.groupby(by, sort=False)):
            col = f"C{i}"
            y = g[metric].astype(float) * f
            ok = np.isfinite(y)
            st = (g[ok].assign(_y=y[ok]).groupby(axis)["_y"].agg(["mean", "min", "max"])
                  .sort_index())
            if st.empty:
                continue
            x = st.index.to_numpy(dtype=float)
            ax.plot(x, st["mean"], "-o", color=col, ms=3, label=str(name))
            ax.fill_between(x, st["min"], st["max"], color=col, alpha=0.15, lw=0)
            ax.plot(g[axis][ok].astype(float), y[ok], ".", color=col, ms=2, alpha=0.5)
        ax.set_xlabel(axis_label or axis)
        ax.set_ylabel(label)
        if log_x:
            ax.set_xscale("log")
        if metric in log_y:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axs[0][0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def study_heatmap_figure(df: Any, x: str, y: str, metric: str, *, by: str = "controller",
                         x_label: str | None = None, y_label: str | None = None) -> Any:
    """A metric over two swept values: one heat map per ``by`` group (mean over seeds).

    Parameters
    ----------
    df : pandas.DataFrame
        Study rows, finished runs only.
    x, y : str
        The two swept columns.
    metric : str
        The metric (cell colour and printed value; one colour scale for every panel).
    by : str
        One panel per value of this column.
    x_label, y_label : str, optional
        Axis labels.

    Returns
    -------
    matplotlib.figure.Figure
    """
    plt = _plt()
    label, f = _study_label(metric)
    groups = list(df.groupby(by, sort=False))
    fig, axs = plt.subplots(1, len(groups), figsize=(4.4 * len(groups) + 0.8, 3.8), squeeze=False)
    tabs = [g.assign(_m=g[metric].astype(float) * f).pivot_table(index=y, columns=x, values="_m",
                                                                  aggfunc="mean")
            for _, g in groups]
    vals = np.concatenate([t.to_numpy().ravel() for t in tabs])
    vals = vals[np.isfinite(vals)]
    vmin, vmax = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
    im = None
    for k, (ax, (name, _), tab) in enumerate(zip(axs[0], groups, tabs, strict=True)):
        arr = tab.to_numpy(dtype=float)
        im = ax.imshow(arr, origin="lower", aspect="auto", cmap="viridis", vmin=vmin, vmax=vmax)
        ax.set_xticks(range(arr.shape[1]), [f"{v:g}" for v in tab.columns])
        ax.set_yticks(range(arr.shape[0]), [f"{v:g}" for v in tab.index])
        for (i, j), v in np.ndenumerate(arr):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.3g}", ha="center", va="center", fontsize=7,
                        color="w" if v < 0.5 * (vmin + vmax) else "k")
        ax.set_title(str(name), fontsize=9)
        ax.set_xlabel(x_label or x)
        if k == 0:  # one y label for the row of panels (beside every panel it ran into the next)
            ax.set_ylabel(y_label or y)
    if im is not None:
        fig.colorbar(im, ax=axs[0].tolist(), label=label, shrink=0.9)
    return fig


def pareto_mask(points: np.ndarray) -> np.ndarray:
    """Which rows of ``points`` (n, d) are Pareto-optimal when every column is minimised.

    Row ``i`` is dominated when some row ``j`` is ``<=`` in every column and ``<`` in one.
    Rows with a non-finite value are never optimal.

    Parameters
    ----------
    points : array_like, shape (n, d)
        One row per candidate, one column per objective (all minimised).

    Returns
    -------
    ndarray of bool, shape (n,)
        True where the row is on the front.
    """
    p = np.asarray(points, dtype=float)
    ok = np.all(np.isfinite(p), axis=1)
    keep = ok.copy()
    for i in np.flatnonzero(ok):
        le = np.all(p[ok] <= p[i], axis=1)
        lt = np.any(p[ok] < p[i], axis=1)
        if np.any(le & lt):
            keep[i] = False
    return keep


def study_pareto_figure(df: Any, x: str = "radius", y: str = "toggles_per_second",
                        color: str = "coil_on_time", *, by: str = "controller",
                        annotate: Sequence[str] = ()) -> Any:
    """Pareto fronts: ``x`` against ``y`` (both minimised), coloured by ``color``, per group.

    Parameters
    ----------
    df : pandas.DataFrame
        One row per design point and group (e.g. the means over seeds).
    x, y, color : str
        Metrics; the 3-D front minimises all three.
    by : str
        One marker shape and front line per value of this column.
    annotate : sequence of str
        Columns written beside each point of the 2-D front (e.g. the swept values).

    Returns
    -------
    matplotlib.figure.Figure
        Circles: every point; filled black edge: on the 3-D front (x, y, colour); line: the 2-D
        front of ``x`` and ``y``.
    """
    plt = _plt()
    lx, fx = _study_label(x)
    ly, fy = _study_label(y)
    lc, fc = _study_label(color)
    fig, ax = plt.subplots(figsize=(7.0, 4.8))
    markers = "osD^v<>P*X"
    cvals = df[color].astype(float) * fc
    norm = plt.Normalize(float(np.nanmin(cvals)), float(np.nanmax(cvals))) if len(df) else None
    sc = None
    labels: list[tuple[float, float, str]] = []  # (x, y, text) of the 2-D front's points
    every: tuple[list[float], list[float]] = ([], [])  # every marker, kept free of labels
    for i, (name, g) in enumerate(df.groupby(by, sort=False)):
        X = g[x].astype(float).to_numpy() * fx
        Y = g[y].astype(float).to_numpy() * fy
        C = g[color].astype(float).to_numpy() * fc
        m3 = pareto_mask(np.column_stack([X, Y, C]))
        m2 = pareto_mask(np.column_stack([X, Y]))
        sc = ax.scatter(X, Y, c=C, cmap="viridis", norm=norm, marker=markers[i % len(markers)],
                        s=np.where(m3, 46, 18), edgecolors=np.where(m3, "k", "none"),
                        linewidths=0.8, label=str(name), zorder=3)
        order = np.argsort(X[m2])
        ax.plot(X[m2][order], Y[m2][order], "-", color=f"C{i}", lw=1.0, zorder=2)
        if annotate:
            for k in np.flatnonzero(m2):
                labels.append((X[k], Y[k], ", ".join(f"{g[a].iloc[k]}" for a in annotate)))
        every[0].extend(X)
        every[1].extend(Y)
    ax.set_xlabel(lx + " (minimise)")
    ax.set_ylabel(ly + " (minimise)")
    ax.grid(alpha=0.3)
    if sc is not None:
        fig.colorbar(sc, ax=ax, label=lc)
        title = "black edge: 3-D front; line: 2-D front"
        if annotate:
            title += "\nlabels on the 2-D front: " + ", ".join(annotate)
        leg = ax.legend(fontsize=7, title=title, title_fontsize=7, loc="upper center",
                        bbox_to_anchor=(0.5, -0.14), ncol=min(4, df[by].nunique()),
                        frameon=False)
        for h in leg.legend_handles:  # the key shows the shape, not one point's colour
            h.set_facecolor("0.6")
            h.set_edgecolor("k")
    fig.tight_layout()
    if labels:
        lx_, ly_, lt_ = zip(*labels, strict=True)
        place_labels(ax, lx_, ly_, lt_, avoid=(every[0], every[1]))
    return fig
