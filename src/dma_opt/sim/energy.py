r"""Elastic energy stored in a chain, exactly, from its piecewise-linear table.

The chain is massless and in equilibrium at every instant, so the energy stored in its lobes equals
the work done on it, ``E(L) = \int_{L_0}^{L} F(\ell)\,d\ell``.  On table segment ``q`` (breakpoint
``(L_q, \Phi_q)``, slope ``S_q``) the integrand is affine, so with
``\Delta_q = \min(\max(L - L_q, 0), L_{q+1} - L_q)``

.. math:: E(L) = \sum_q \big(\Phi_q \Delta_q + \tfrac12 S_q \Delta_q^2\big).

This equals the sum over lobes of ``k_j \max(0, l_i - r_j)^2 / 2`` (checked in the tests).
"""

from __future__ import annotations

import numpy as np

from dma_opt.model.chain import ChainTable


def chain_elastic_energy(table: ChainTable, length: np.ndarray | float) -> np.ndarray:
    """Elastic energy (J) of every pattern of ``table`` at chain lengths ``length``; ``(B, *shape)``."""
    ell = np.asarray(length, dtype=float)
    shp = ell.shape
    L = ell.reshape(1, -1, 1)
    bl = table.breaks_length[:, None, :]  # (B, 1, Q)
    nxt = np.concatenate([table.breaks_length[:, 1:], np.full((table.n_patterns, 1), np.inf)], 1)
    valid = np.isfinite(table.breaks_length)[:, None, :]
    width = np.where(valid, nxt[:, None, :] - np.where(valid, bl, 0.0), 0.0)
    with np.errstate(invalid="ignore"):
        delta = np.where(valid, np.clip(L - np.where(valid, bl, 0.0), 0.0, width), 0.0)
    e = table.breaks_force[:, None, :] * delta + 0.5 * table.slopes[:, None, :] * delta**2
    return e.sum(axis=-1).reshape((table.n_patterns, *shp))


def lobe_elastic_energy(table: ChainTable, length: np.ndarray | float) -> np.ndarray:
    """Sum over lobes of ``k_j max(0, l_i - r_j)^2 / 2`` (J): the same energy, per lobe route."""
    ell = np.asarray(length, dtype=float)
    lu = table.unit_lengths(ell)  # (B, *shp, P)
    lu2 = lu.reshape(table.n_patterns, -1, lu.shape[-1], 1)
    ext = np.maximum(0.0, lu2 - table.lobe_rest[:, None])
    e = np.where(table.lobe_valid[:, None], 0.5 * table.lobe_k[:, None] * ext**2, 0.0)
    return e.sum(axis=(-1, -2)).reshape((table.n_patterns, *ell.shape))
