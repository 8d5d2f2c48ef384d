"""Legends and labels never cover data: the helpers of :mod:`dma_opt.plots` that place them.

Checked in display coordinates after drawing, the way a reader sees the saved figure: no two
point labels overlap, no label covers a marker, a legend put outside lies outside the axes, and
the Pareto figure of a crowded front (the robustness study's) has its labels apart.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dma_opt.plots import (
    _plt,
    figure_legend_below,
    legend_outside,
    place_labels,
    study_pareto_figure,
)


def _boxes(fig, artists):
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    return [a.get_window_extent(r) for a in artists]


def test_crowded_labels_do_not_overlap_each_other_or_the_markers() -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 4))
    # five points within a few points of each other (as "2, 0.05" / "4, 0.0" / "4, 0.05" were)
    x = np.array([6.05, 6.08, 6.10, 6.12, 6.35])
    y = np.array([224.0, 211.0, 206.0, 197.0, 157.0])
    ax.scatter(x, y, s=46)
    ax.set_xlim(0, 7)
    ax.set_ylim(0, 270)
    fig.tight_layout()
    labels = place_labels(ax, x, y, [f"{k}, 0.05" for k in range(5)])
    boxes = _boxes(fig, labels)
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            assert not boxes[i].overlaps(boxes[j]), (labels[i].get_text(), labels[j].get_text())
    frame = ax.get_window_extent()
    pts = ax.transData.transform(np.column_stack([x, y]))
    r = 4.0 * fig.dpi / 72.0  # the marker half-width place_labels keeps free
    for k, bb in enumerate(boxes):
        assert frame.contains(bb.x0, bb.y0) and frame.contains(bb.x1, bb.y1)
        for m, (u, v) in enumerate(pts):
            if m != k:
                assert not (bb.x0 < u + r and bb.x1 > u - r and bb.y0 < v + r and bb.y1 > v - r)
    plt.close(fig)


def test_lone_label_sits_beside_its_point_without_a_leader() -> None:
    plt = _plt()
    fig, ax = plt.subplots()
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    (t,) = place_labels(ax, [0.5], [0.5], ["a"])
    assert t.xyann == (7.0, 7.0) and t.arrow_patch is None  # the first place: up and right
    plt.close(fig)


def test_legend_outside_and_below_do_not_overlap_the_axes() -> None:
    plt = _plt()
    fig, axs = plt.subplots(1, 2)
    for ax in axs:
        ax.plot([0, 1], [0, 1], label="MPC")
        ax.plot([0, 1], [1, 0], label="baseline")
    fig.tight_layout()
    leg = figure_legend_below(fig, axs)
    assert [t.get_text() for t in leg.get_texts()] == ["MPC", "baseline"]  # each label once
    (lb,) = _boxes(fig, [leg])
    for ax in axs:
        assert not lb.overlaps(ax.get_window_extent())
    fig2, ax2 = plt.subplots()
    ax2.plot([0, 1], [0, 1], label="true state")
    (lb2,) = _boxes(fig2, [legend_outside(ax2)])
    assert lb2.x0 > ax2.get_window_extent().x1
    plt.close(fig)
    plt.close(fig2)


def test_pareto_labels_of_a_crowded_front_are_apart() -> None:
    # like the robustness study's paper-baseline front: five points within 0.7 mm and 70 toggles/s,
    # all on the 2-D front (none is lower in both); the tuned row at 1.2 mm is dominated
    df = pd.DataFrame({
        "controller": ["paper"] * 5 + ["tuned"] * 2,
        "failed": [0, 2, 4, 4, 4, 0, 2], "spread": [0.05, 0.05, 0.0, 0.05, 0.1, 0.0, 0.0],
        "radius": np.array([5.7, 6.07, 6.09, 6.1, 6.35, 0.23, 1.2]) * 1e-3,
        "toggles_per_second": [224.0, 211.0, 206.0, 197.0, 157.0, 19.0, 24.0],
        "coil_on_time": [20.0, 18.0, 17.0, 17.5, 16.0, 35.0, 36.0]})
    fig = study_pareto_figure(df, annotate=("failed", "spread"))
    ax = fig.axes[0]
    texts = [c for c in ax.get_children() if type(c).__name__ == "Annotation"]
    assert sorted(t.get_text() for t in texts) == sorted(
        ["0, 0.05", "2, 0.05", "4, 0.0", "4, 0.05", "4, 0.1", "0, 0.0"])
    boxes = _boxes(fig, texts)
    assert not any(boxes[i].overlaps(boxes[j]) for i in range(len(boxes))
                   for j in range(i + 1, len(boxes)))
    leg = ax.get_legend()
    assert "labels on the 2-D front: failed, spread" in leg.get_title().get_text()
    (lb,) = _boxes(fig, [leg])
    assert lb.y1 <= ax.get_window_extent().y0  # below the axes, not over the points
    _plt().close(fig)


if __name__ == "__main__":  # pragma: no cover
    pytest.main([__file__])
