"""Figures of simulated trajectories; they live in :mod:`dma_opt.plots` (which owns every figure)
and are re-exported here for the studies that import them from this module."""

from dma_opt.plots import phase_portrait, time_plot

__all__ = ["phase_portrait", "time_plot"]
