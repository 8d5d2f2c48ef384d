r"""Closed-form motion of the load between events, and exact event location (scalar kernel).

Between two events every force on the mass is affine in the position, so the motion obeys

.. math:: m\,x'' + c\,x' + K\,x = F_0,

with ``K >= 0`` the summed stiffness of the return spring and of the chain segments the chains are
on, and ``F_0`` the constant part (spring preload, chain segment offsets, disturbance).  With
``K > 0``, ``y = x - F_0/K``, ``\sigma = c / 2m``, ``\omega_0^2 = K/m`` and
``\lambda = \omega_0^2 - \sigma^2``:

.. math::
    y(t) &= e^{-\sigma t}\big(y_0\,C(t) + (v_0 + \sigma y_0)\,S(t)\big),\\
    v(t) &= e^{-\sigma t}\big(v_0\,C(t) - (\sigma v_0 + \omega_0^2 y_0)\,S(t)\big),

where ``C = cos(sqrt(lambda) t)``, ``S = sin(sqrt(lambda) t)/sqrt(lambda)`` when ``lambda > 0``
(cosh/sinh when ``lambda < 0``, ``C = 1``, ``S = t`` at critical damping).  With ``K = 0`` the mass
is free: ``v = v_inf + (v_0 - v_inf) e^{-c t/m}``, ``v_inf = F_0/c`` (or ``x = x_0 + v_0 t + F_0
t^2/2m`` without damping).

Events are found on monotone pieces: the velocity zeros are known in closed form (``tan`` /
``tanh`` equations), so between the start and the first velocity zero the position is monotone and
a boundary ahead is crossed at most once.  The crossing is bracketed and then located by a
safeguarded Newton iteration on the closed form (Newton step inside the bracket, else bisection)
until the step is below a few ulps: event times are exact to machine precision and no event can be
stepped over.
"""

from __future__ import annotations

import math

_EPS = 2.220446049250313e-16


class Piece:
    """The closed-form solution of ``m x'' + c x' + K x = F0`` from ``(x0, v0)`` at local time 0.

    Parameters
    ----------
    x0, v0 : float
        Initial position (m) and velocity (m/s).
    m : float
        Mass (kg), > 0.
    c : float
        Viscous damping (N s/m), >= 0.
    K : float
        Stiffness (N/m), >= 0.
    F0 : float
        Constant force (N).
    """

    __slots__ = (
        "F0",
        "K",
        "acc",
        "bcoef",
        "c",
        "g",
        "kind",
        "lam",
        "m",
        "sigma",
        "tau",
        "v0",
        "vinf",
        "w0sq",
        "wcoef",
        "wd",
        "x0",
        "xe",
        "y0",
    )

    def __init__(self, x0: float, v0: float, m: float, c: float, K: float, F0: float) -> None:
        self.x0 = x0
        self.v0 = v0
        self.m = m
        self.c = c
        self.K = K
        self.F0 = F0
        if K > 0.0:
            self.kind = 0
            self.xe = F0 / K
            self.y0 = x0 - self.xe
            sigma = 0.5 * c / m
            w0sq = K / m
            self.sigma = sigma
            self.w0sq = w0sq
            lam = w0sq - sigma * sigma
            self.lam = lam
            self.wd = math.sqrt(lam) if lam > 0.0 else 0.0
            self.g = math.sqrt(-lam) if lam < 0.0 else 0.0
            self.bcoef = v0 + sigma * self.y0  # multiplies S in y(t)
            self.wcoef = sigma * v0 + w0sq * self.y0  # multiplies -S in v(t)
        elif c > 0.0:
            self.kind = 1
            self.vinf = F0 / c
            self.tau = m / c
        else:
            self.kind = 2
            self.acc = F0 / m

    def acceleration0(self) -> float:
        """Acceleration at local time 0."""
        return (self.F0 - self.K * self.x0 - self.c * self.v0) / self.m

    def _ec_es(self, t: float) -> tuple[float, float]:
        """``e^{-sigma t} C(t)`` and ``e^{-sigma t} S(t)`` without overflow."""
        sigma = self.sigma
        if self.lam > 0.0:
            e = math.exp(-sigma * t) if sigma else 1.0
            wd = self.wd
            th = wd * t
            return e * math.cos(th), e * math.sin(th) / wd
        if self.lam < 0.0:
            g = self.g
            gt = g * t
            if gt < 1.0:  # sinh(gt)/g without cancellation (near critical damping)
                e = math.exp(-sigma * t)
                return e * math.cosh(gt), e * math.sinh(gt) / g
            a = math.exp((g - sigma) * t)  # no overflow for large t
            b = math.exp(-(g + sigma) * t)
            return 0.5 * (a + b), 0.5 * (a - b) / g
        e = math.exp(-sigma * t)
        return e, e * t

    def state(self, t: float) -> tuple[float, float]:
        """Position and velocity at local time ``t``."""
        k = self.kind
        if k == 0:
            ec, es = self._ec_es(t)
            y = self.y0 * ec + self.bcoef * es
            v = self.v0 * ec - self.wcoef * es
            return self.xe + y, v
        if k == 1:
            em1 = -math.expm1(-t / self.tau)  # 1 - e^{-t/tau}
            dv = self.v0 - self.vinf
            return self.x0 + self.vinf * t + dv * self.tau * em1, self.vinf + dv * (1.0 - em1)
        return self.x0 + t * (self.v0 + 0.5 * self.acc * t), self.v0 + self.acc * t

    def first_turn(self) -> float:
        """The first time ``t > 0`` at which the velocity vanishes (``inf`` if never)."""
        v0 = self.v0
        k = self.kind
        if k == 0:
            w = self.wcoef
            if self.lam > 0.0:
                wd = self.wd
                if v0 == 0.0 and w == 0.0:
                    return math.inf
                # v ∝ v0 cos(th) - (w/wd) sin(th) = R cos(th + psi)
                psi = math.atan2(w / wd, v0)
                th = (0.5 * math.pi - psi) % math.pi
                if th <= 0.0:
                    # at a turning point: the next one is half a period on; a velocity too small
                    # to move th off 0 turns at once (the caller then restarts from v = 0)
                    th = math.pi if v0 == 0.0 else 0.0
                return th / wd
            if self.lam < 0.0:
                if w == 0.0:
                    return math.inf
                r = v0 * self.g / w
                if 0.0 < r < 1.0:
                    return math.atanh(r) / self.g
                return math.inf
            if w == 0.0:
                return math.inf
            t = v0 / w
            return t if t > 0.0 else math.inf
        if k == 1:
            dv = v0 - self.vinf
            if dv == 0.0:
                return math.inf
            r = -self.vinf / dv
            if 0.0 < r < 1.0:
                return -self.tau * math.log(r)
            return math.inf
        if self.acc == 0.0:
            return math.inf
        t = -v0 / self.acc
        return t if t > 0.0 else math.inf

    def crossing(self, b: float, s: float, t_hi: float) -> float:
        """First time in ``(0, t_hi]`` at which ``x(t) = b``, given that ``x`` moves monotonically
        in direction ``s`` (+1 or -1) on ``[0, t_hi]`` and starts short of ``b``; ``inf`` if the
        boundary is not reached by ``t_hi``.

        Safeguarded Newton on the closed form: the bracket ``[lo, hi]`` always holds the root; a
        Newton step leaving it is replaced by bisection; iteration stops when the step is within a
        few ulps of ``t``.
        """
        x_hi, _ = self.state(t_hi)
        f_hi = s * (x_hi - b)
        if f_hi < 0.0:
            return math.inf
        if f_hi == 0.0:
            return t_hi
        lo, hi = 0.0, t_hi
        # initial guess: secant between the ends (x is monotone)
        f_lo = s * (self.x0 - b)
        t = lo + (hi - lo) * (-f_lo) / (f_hi - f_lo) if f_hi != f_lo else 0.5 * (lo + hi)
        if not (lo < t < hi):
            t = 0.5 * (lo + hi)
        for _ in range(200):
            x, v = self.state(t)
            f = s * (x - b)
            if f == 0.0:
                return t
            if f < 0.0:
                lo = t
            else:
                hi = t
            sv = s * v
            tn = t - f / sv if sv > 0.0 else 0.5 * (lo + hi)
            if not (lo < tn < hi):
                tn = 0.5 * (lo + hi)
            if abs(tn - t) <= 4.0 * _EPS * max(t, tn) or hi - lo <= 4.0 * _EPS * hi:
                return tn  # converged to a few ulps (x is then snapped to b by the caller)
            t = tn
        return hi  # pragma: no cover - bracket shrinks geometrically, 200 steps never needed
