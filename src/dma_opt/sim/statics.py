r"""Static equilibrium of a DMA-driven load, exactly.

The net force on the mass at rest, ``f(x) = s(x) + sum_c sigma_c F_c(lambda_c(x); p_c) + d``, is
piecewise linear and non-increasing in ``x`` (the return spring and chain A pull towards smaller
``x`` harder as ``x`` grows, chain B pulls towards larger ``x`` less), so its zero is found exactly
by evaluating ``f`` at the breakpoints and interpolating linearly on the one bracketing segment.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from dma_opt.errors import InfeasibleError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load
from dma_opt.sim.plant import _as_chains, _finite, normalize_patterns


def static_equilibrium(
    chains: Chain | Sequence[Chain],
    load: Load,
    patterns: Any,
    disturbance: float = 0.0,
    *,
    require_taut: bool = False,
    allow_pullout: bool = False,
) -> float:
    """The position ``x*`` at which the mass rests: ``f(x*) = 0``.

    Parameters
    ----------
    chains, load : as in :func:`dma_opt.sim.simulate`.
    patterns : pattern or tuple of patterns
    disturbance : float
        Constant disturbance force (N).
    require_taut : bool
        Raise if a chain is slack at the equilibrium (the return spring cannot hold it taut).
    allow_pullout : bool
        Unless True, raise if a chain is beyond the ultimate length of its pattern there.

    Returns
    -------
    float
        ``x*`` in m.

    Raises
    ------
    InfeasibleError
        No unique equilibrium (no restoring force anywhere), a chain length would be negative, a
        chain is slack with ``require_taut``, or a pattern would pull out.
    """
    ch = _as_chains(chains, load)
    d = _finite("disturbance", disturbance)
    masks = normalize_patterns(ch, patterns, "patterns")
    tabs = [c.table(mk) for c, mk in zip(ch, masks, strict=True)]
    form = load.form
    ab = list(zip(form.alpha, form.beta, strict=True))

    def f(x: float) -> float:
        tot = float(form.spring_force(x)) + d
        for tab, (a, b), s in zip(tabs, ab, form.sigma, strict=True):
            tot += s * float(tab.force(max(a + b * x, 0.0))[0])
        return tot

    pts = []
    for tab, (a, b) in zip(tabs, ab, strict=True):
        bl = tab.breaks_length[0]
        pts += [(L - a) * b for L in bl[np.isfinite(bl)]]
    pts = sorted(pts)
    lo_pt, hi_pt = pts[0], pts[-1]
    f_lo, f_hi = f(lo_pt), f(hi_pt)

    def slope_beyond(x: float, dx: float) -> float:
        return (f(x + dx) - f(x)) / dx

    if f_lo < 0:
        sl = slope_beyond(lo_pt, -1e-3)  # slope of f left of every breakpoint
        if sl >= 0:
            raise InfeasibleError(
                f"no equilibrium: the net force is {f_lo:.6g} N < 0 at x = {lo_pt:.6g} m and "
                "nothing restores the mass for smaller x"
            )
        x_star = lo_pt - f_lo / sl
    elif f_hi > 0:
        sl = slope_beyond(hi_pt, 1e-3)
        if sl >= 0:
            raise InfeasibleError(
                f"no equilibrium: the net force is {f_hi:.6g} N > 0 at x = {hi_pt:.6g} m and "
                "nothing restores the mass for larger x"
            )
        x_star = hi_pt - f_hi / sl
    else:
        vals = [f(p) for p in pts]
        x_star = math.nan
        for i in range(len(pts) - 1):
            if vals[i] >= 0 >= vals[i + 1]:
                if vals[i] == vals[i + 1]:
                    x_star = pts[i]
                else:
                    x_star = pts[i] + (pts[i + 1] - pts[i]) * vals[i] / (vals[i] - vals[i + 1])
                break
        if math.isnan(x_star):
            x_star = pts[0]
    for c, (tab, (a, b)) in enumerate(zip(tabs, ab, strict=True)):
        L = a + b * x_star
        if L < 0:
            raise InfeasibleError(
                f"no equilibrium with non-negative chain lengths: chain {'AB'[c]} would have "
                f"length {L:.6g} m"
            )
        if require_taut and L <= float(tab.slack_length[0]):
            raise InfeasibleError(
                f"the load cannot hold chain {'AB'[c]} taut with this pattern: at the equilibrium "
                f"x = {x_star:.6g} m its length {L:.6g} m is below its slack length "
                f"{float(tab.slack_length[0]):.6g} m"
            )
        if not allow_pullout and L > float(tab.ultimate_length()[0]):
            raise InfeasibleError(
                f"chain {'AB'[c]} would be pulled out at the equilibrium: length {L:.6g} m beyond "
                f"the ultimate length {float(tab.ultimate_length()[0]):.6g} m of its pattern"
            )
    return float(x_star)
