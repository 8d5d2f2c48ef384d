r"""An independent reference integrator: ``scipy.integrate.solve_ivp`` with event functions.

Used to check the exact plant (tests) and as the speed baseline (``benchmarks/bench_sim.py``).
It shares nothing with :mod:`dma_opt.sim.plant` but the chain tables: the right-hand side
evaluates ``Chain.table(mask).force`` at every call, and the integration is restarted at every
breakpoint and ultimate length of the current patterns (terminal events located by solve_ivp's own
root finder on its dense output), so the Runge-Kutta method never integrates across a kink.

Scope: solenoids without delay (a commanded pattern is effective at once), constant,
piecewise-constant or function-of-time disturbance (the function itself, not sampled), pull-out (active lobes at their holding force drop out).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load
from dma_opt.sim.disturbance import FunctionDisturbance, as_disturbance
from dma_opt.sim.plant import _as_chains, normalize_patterns
from dma_opt.sim.protocol import Measurement


@dataclass
class ReferenceResult:
    """Reference trajectory sampled on ``t``; events as (time, kind) pairs."""

    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    events: list[tuple[float, str]] = field(default_factory=list)
    n_rhs: int = 0


def reference_simulate(
    chains: Chain | Sequence[Chain],
    load: Load,
    controller: Any,
    x0: float,
    v0: float,
    t_final: float,
    t_eval: np.ndarray,
    *,
    control_period: float | None = None,
    disturbance: Any = 0.0,
    method: str = "DOP853",
    rtol: float = 1e-12,
    atol: float = 1e-15,
    restart_at_events: bool = True,
) -> ReferenceResult:
    """Integrate the load with solve_ivp, restarting at every kink of the force law.

    Parameters
    ----------
    chains, load, x0, v0, t_final, disturbance
        As in :func:`dma_opt.sim.run_closed_loop`.
    controller : Controller or pattern
        A controller (called every ``control_period``) or a constant pattern.
    t_eval : ndarray
        Increasing output times in ``[0, t_final]``.
    control_period : float, optional
        Required with a controller.
    method, rtol, atol : solve_ivp settings.
    restart_at_events : bool
        False integrates straight through the kinks (the naive baseline; pull-outs then are not
        modelled).

    Returns
    -------
    ReferenceResult
    """
    from scipy.integrate import solve_ivp

    ch = _as_chains(chains, load)
    dist = as_disturbance(disturbance)
    fn_dist = dist.fn if isinstance(dist, FunctionDisturbance) else None
    if fn_dist is not None:
        dist = as_disturbance(0.0)  # the true function is evaluated in the right-hand side
    is_ctrl = hasattr(controller, "step") and hasattr(controller, "reset")
    if is_ctrl:
        controller.reset()
        masks = tuple(np.zeros(c._k.shape, dtype=bool) for c in ch)
        cp = float(control_period) if control_period is not None else None
        if cp is None:
            raise ValueError("control_period is required with a controller")
    else:
        masks = normalize_patterns(ch, controller)
        cp = None
    form = load.form
    ab = list(zip(form.alpha, form.beta, strict=True))
    sig = list(form.sigma)
    m, c = form.mass, form.damping
    n_rhs = 0
    t_eval = np.asarray(t_eval, dtype=float)
    out_x = np.full(t_eval.shape, np.nan)
    out_v = np.full(t_eval.shape, np.nan)
    events: list[tuple[float, str]] = []

    def tables(ms: tuple[np.ndarray, ...]) -> list:
        return [cc.table(mm) for cc, mm in zip(ch, ms, strict=True)]

    def rhs_factory(tabs: list, d: float):
        def rhs(t: float, y: np.ndarray) -> list[float]:
            nonlocal n_rhs
            n_rhs += 1
            x, v = y
            f = float(form.spring_force(x)) + d - c * v
            if fn_dist is not None:
                f += float(fn_dist(t))
            for tab, (a, b), s in zip(tabs, ab, sig, strict=True):
                f += s * float(tab.force(max(a + b * x, 0.0))[0])
            return [v, f / m]
        return rhs

    def x_points(tabs: list) -> tuple[np.ndarray, np.ndarray]:
        """Kinks in x and whether each is an ultimate length."""
        pts, ult = [], []
        for tab, (a, b) in zip(tabs, ab, strict=True):
            bl = tab.breaks_length[0]
            for L in bl[np.isfinite(bl)]:
                pts.append((L - a) * b)
                ult.append(False)
            u = float(tab.ultimate_length()[0])
            if math.isfinite(u):
                pts.append((u - a) * b)
                ult.append(True)
        order = np.argsort(pts)
        return np.asarray(pts)[order], np.asarray(ult)[order]

    def pullout(ms: tuple[np.ndarray, ...], x: float) -> tuple[tuple[np.ndarray, ...], bool]:
        new = []
        dropped = False
        for cc, mm, (a, b) in zip(ch, ms, ab, strict=True):
            mm = mm.copy()
            L = max(a + b * x, 0.0)
            while mm.any():
                lf = cc.table(mm).lobe_forces(L)[0]
                r = np.where(mm, lf / cc._fh, 0.0)
                if r.max() < 1 - 1e-9:
                    break
                mm &= ~(r >= r.max() * (1 - 1e-9))
                dropped = True
            new.append(mm)
        return tuple(new), dropped

    t, y = 0.0, np.array([float(x0), float(v0)])
    sched = [t_final]
    if cp is not None:
        k = 1
        while k * cp < t_final:
            sched.append(k * cp)
            k += 1
    tc = 0.0
    while True:
        tc = dist.next_change(tc)
        if not (tc < t_final):
            break
        sched.append(tc)
    sched = sorted(set(sched))
    prev_cmd = tuple(mm.sum(-1) for mm in masks)

    cmd_masks = tuple(mm.copy() for mm in masks)

    def control(t: float, y: np.ndarray, ms: tuple) -> tuple:
        # a motor unit pulled out stays off while its command stays on (latches on a new edge)
        nonlocal prev_cmd, cmd_masks
        eff = tuple(mm.sum(-1) for mm in ms)
        meas = Measurement(t=t, position=float(y[0]), velocity=float(y[1]),
                           commanded=prev_cmd, effective=eff)
        new = normalize_patterns(ch, controller.step(meas))
        prev_cmd = tuple(mm.sum(-1) for mm in new)
        out = []
        for old_c, new_c, eff_c in zip(cmd_masks, new, ms, strict=True):
            held = old_c & new_c  # commanded on before and now: keep the effective state
            out.append(np.where(held, eff_c, new_c))
        cmd_masks = new
        return tuple(out)

    if is_ctrl:
        masks = control(0.0, y, masks)
    masks, _ = pullout(masks, float(y[0]))
    for t_s in sched:
        d = dist.value_on(t, t_s)
        while t < t_s:
            tabs = tables(masks)
            rhs = rhs_factory(tabs, d)
            evs = []
            if restart_at_events:
                pts, is_ult = x_points(tabs)
                x = float(y[0])
                direction = np.sign(y[1]) if y[1] != 0 else np.sign(rhs(t, y)[1])
                tol = 1e-13
                if direction >= 0:
                    hi_i = np.searchsorted(pts, x + tol, side="right")
                    lo_i = hi_i - 1
                else:
                    lo_i = np.searchsorted(pts, x - tol, side="left") - 1
                    hi_i = lo_i + 1
                for idx, dirn in ((lo_i, -1), (hi_i, 1)):
                    if 0 <= idx < len(pts):
                        xb = float(pts[idx])

                        def ev(tt: float, yy: np.ndarray, xb: float = xb) -> float:
                            return yy[0] - xb
                        ev.terminal = True  # type: ignore[attr-defined]
                        ev.direction = dirn  # type: ignore[attr-defined]
                        ev.is_ult = bool(is_ult[idx])  # type: ignore[attr-defined]
                        ev.xb = xb  # type: ignore[attr-defined]
                        evs.append(ev)
            mask_eval = (t_eval >= t) & (t_eval <= t_s)
            sol = solve_ivp(rhs, (t, t_s), y, method=method, rtol=rtol, atol=atol,
                            events=evs or None, dense_output=True)
            t_end = float(sol.t[-1])
            sel = mask_eval & (t_eval <= t_end)
            if sel.any():
                yy = sol.sol(t_eval[sel])
                out_x[sel], out_v[sel] = yy[0], yy[1]
            y = sol.y[:, -1].copy()
            if sol.status == 1:
                hit = [i for i, te in enumerate(sol.t_events) if len(te)]
                ev = evs[hit[0]]
                y[0] = ev.xb
                events.append((t_end, "kink"))
                t = t_end
                masks, dropped = pullout(masks, float(y[0]))
                if dropped:
                    events.append((t_end, "pullout"))
            else:
                t = t_s
        if is_ctrl and t_s < t_final and cp is not None and abs(t_s / cp - round(t_s / cp)) < 1e-9:
            masks = control(t_s, y, masks)
            masks, dropped = pullout(masks, float(y[0]))
            if dropped:
                events.append((t_s, "latch_failed"))
    return ReferenceResult(t=t_eval, x=out_x, v=out_v, events=events, n_rhs=n_rhs)
