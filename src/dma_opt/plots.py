"""Figures (the drawing edge).  Every function returns a matplotlib Figure and never shows it;
``save_figure`` writes atomically.  matplotlib is imported lazily with the Agg backend when no
display backend was chosen."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dma_opt.model.chain import Chain
from dma_opt.model.unit import UnitClass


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
