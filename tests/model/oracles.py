r"""Independent reference implementations of the chain model, written from ``docs/actuator.md`` only.

Nothing here calls ``dma_opt.model`` internals: every function takes raw per-lobe arrays
(stiffness ``k_j``, active rest ``l_a_j``, inactive rest ``l_o_j``, holding force, activity mask)
and works from the physics directly, by numerical root finding instead of tables:

* unit force ``f_i(l) = sum_j k_j max(0, l - r_j)`` with ``r_j = l_a_j`` if lobe ``j`` is active
  else ``l_o_j`` (a failed lobe is simply never active);
* unit length at force ``g_i(F)``: ``brentq`` on ``f_i(l) - F`` (``F > 0``), ``min_j r_j`` at
  ``F = 0`` (the slack rest length);
* chain length ``L(F) = sum_i g_i(F)``; chain force ``F(L)``: ``brentq`` on ``L(F) - L``;
* the paper's matrix form (Eqs. 9-12) plus the closure row ``sum_i l_i = L``, with classes iterated
  to consistency (identical lobes within a unit, common ``l_a``/``l_o``).

``brentq`` is run with ``xtol = 1e-300`` and ``rtol = 4 eps`` so that it stops only at the
floating-point resolution of the root (``2 eps |x|``); on these piecewise-linear functions it
converges in a few secant steps once it brackets the right segment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

EPS = np.finfo(float).eps
_XTOL = 1e-300
_RTOL = 4 * EPS


@dataclass(frozen=True)
class OUnit:
    """One unit for the oracle: plain Python tuples, one entry per lobe."""

    k: tuple[float, ...]
    l_a: tuple[float, ...]
    l_o: tuple[float, ...]
    f_hold: tuple[float, ...]
    active: tuple[bool, ...]

    @property
    def rest(self) -> tuple[float, ...]:
        return tuple(a if on else o for a, o, on in zip(self.l_a, self.l_o, self.active))

    @property
    def k_total(self) -> float:
        return math.fsum(self.k)

    def force(self, length: float) -> float:
        """f_i(l) = sum_j k_j max(0, l - r_j)."""
        return math.fsum(kj * max(0.0, length - rj) for kj, rj in zip(self.k, self.rest))

    def stiffness_at_length(self, length: float) -> float:
        """Right derivative of f_i: sum of k_j over lobes with r_j <= l."""
        return math.fsum(kj for kj, rj in zip(self.k, self.rest) if rj <= length)

    def length_at_force(self, force: float) -> float:
        """g_i(F): the unit length carrying ``force`` (slack rest length at F = 0)."""
        r = self.rest
        lo = min(r)
        if force <= 0.0:
            return lo
        # f(l) >= K_tot (l - max r) so f(max r + F/K_tot) >= F: a valid upper bracket
        hi = max(r) + force / self.k_total
        hi = hi * (1 + 1e-12) + 1e-15
        return brentq(lambda x: self.force(x) - force, lo, hi, xtol=_XTOL, rtol=_RTOL, maxiter=500)

    def lobe_forces(self, length: float) -> list[float]:
        return [kj * max(0.0, length - rj) for kj, rj in zip(self.k, self.rest)]

    def klass(self, length: float, force: float) -> int:
        """Class (0, 1, 2, 3) from docs/actuator.md, decided from the unit length itself."""
        if force <= 0.0:
            return 0
        if not any(self.active):
            return 1
        inactive_loaded = any((not on) and length > o for o, on in zip(self.l_o, self.active))
        return 3 if inactive_loaded else 2

    def critical_force(self) -> float | None:
        """Unit force at which the first inactive lobe starts to load (Class II -> III)."""
        if not any(self.active) or all(self.active):
            return None
        l_first = min(o for o, on in zip(self.l_o, self.active) if not on)
        return self.force(l_first)

    def breakpoint_forces(self) -> list[float]:
        """Unit forces at which a lobe starts to load (the kinks of g_i)."""
        return sorted({self.force(r) for r in self.rest})


class OChain:
    """Units in series, solved by nested root finding."""

    def __init__(self, units: list[OUnit]):
        self.units = units

    @property
    def slack_length(self) -> float:
        return math.fsum(min(u.rest) for u in self.units)

    def length_at_force(self, force: float) -> float:
        return math.fsum(u.length_at_force(force) for u in self.units)

    def unit_lengths_at_force(self, force: float) -> list[float]:
        return [u.length_at_force(force) for u in self.units]

    def force(self, length: float) -> float:
        """F(L): 0 while slack, else the root of L(F) = L."""
        l0 = self.slack_length
        if length <= l0:
            return 0.0
        # g_i(F) >= min r_i + F / K_i,tot, so L(F_hi) >= L for this F_hi
        inv = math.fsum(1.0 / u.k_total for u in self.units)
        f_hi = (length - l0) / inv
        f_hi = f_hi * (1 + 1e-9) + 1e-12
        return brentq(
            lambda f: self.length_at_force(f) - length,
            0.0,
            f_hi,
            xtol=_XTOL,
            rtol=_RTOL,
            maxiter=500,
        )

    def unit_lengths(self, length: float) -> list[float]:
        return self.unit_lengths_at_force(self.force(length))

    def breakpoint_forces(self) -> list[float]:
        return sorted({f for u in self.units for f in u.breakpoint_forces()})

    def breakpoint_lengths(self) -> list[float]:
        return [self.length_at_force(f) for f in self.breakpoint_forces()]

    def stiffness(self, length: float) -> float:
        """1 / sum_i 1/K_i from the unit lengths (right derivative); 0 while slack."""
        f = self.force(length)
        if f <= 0.0:
            return 0.0
        ks = [u.stiffness_at_length(li) for u, li in zip(self.units, self.unit_lengths(length))]
        return 1.0 / math.fsum(1.0 / kk for kk in ks)

    def critical_lengths(self) -> list[float]:
        out = []
        for u in self.units:
            fc = u.critical_force()
            if fc is not None:
                out.append(self.length_at_force(fc))
        return sorted(out)

    def ultimate_length(self) -> float:
        """Largest L with every active lobe at most its holding force: brentq on L."""

        def excess(length: float) -> float:
            f = self.force(length)
            worst = -math.inf
            for u, li in zip(self.units, self.unit_lengths_at_force(f)):
                for fl, fh, on in zip(u.lobe_forces(li), u.f_hold, u.active):
                    if on:
                        worst = max(worst, fl - fh)
            return worst

        if not any(on for u in self.units for on in u.active):
            return math.inf
        lo = self.slack_length  # no lobe loaded: excess = -min f_hold < 0
        hi = lo + 0.01
        while excess(hi) <= 0:
            hi = lo + 2 * (hi - lo)
        return brentq(excess, lo, hi, xtol=_XTOL, rtol=_RTOL, maxiter=500)


def paper_matrix_unit_lengths(
    length: float,
    counts: list[int],
    n: list[int],
    k: list[float],
    l_a: float,
    l_o: float,
    max_iter: int = 50,
) -> tuple[np.ndarray, list[int]]:
    r"""Unit lengths from the paper's Eqs. (9)-(12) with the closure row, classes iterated.

    Unit ``i`` has ``n[i]`` identical lobes of stiffness ``k[i]``, ``counts[i]`` of them active, and
    the common rest lengths ``l_a``, ``l_o``.  In its class the unit law is linear,
    ``f_i = (k^a_i + k^in_i) l_i - (k^a_i l^a + k^in_i l^o)`` with
    Class I: ``k^a = 0, k^in = N k``; Class II: ``k^a = M k, k^in = 0``;
    Class III: ``k^a = M k, k^in = (N - M) k``.  Eq. (8) for consecutive units,

    .. math:: \ell_i - a_i \ell_{i+1} = \frac{k^a_i - k^a_{i+1}}{k^a_i + k^{in}_i} \ell^a
              + \frac{k^{in}_i - k^{in}_{i+1}}{k^a_i + k^{in}_i} \ell^o,
              \qquad a_i = \frac{k^a_{i+1} + k^{in}_{i+1}}{k^a_i + k^{in}_i},

    gives ``P - 1`` rows (Eqs. 10, 12); the closure row ``sum_i l_i = L`` makes ``A`` square.
    Start with every active unit in Class II (inactive ones in Class I), solve, reclassify a unit
    with ``0 < M < N`` as III if ``l_i > l^o`` (II otherwise), repeat until the classes repeat.
    Valid only while every unit is taut (no Class 0: a zero denominator).
    """
    P = len(counts)
    cls = [1 if m == 0 else 2 for m in counts]
    for _ in range(max_iter):
        ka = np.array([0.0 if c == 1 else counts[i] * k[i] for i, c in enumerate(cls)])
        kin = np.array(
            [
                n[i] * k[i] if c == 1 else ((n[i] - counts[i]) * k[i] if c == 3 else 0.0)
                for i, c in enumerate(cls)
            ]
        )
        kt = ka + kin
        A = np.zeros((P, P))
        C = np.zeros(P)
        for i in range(P - 1):
            A[i, i] = 1.0
            A[i, i + 1] = -kt[i + 1] / kt[i]
            C[i] = (ka[i] - ka[i + 1]) / kt[i] * l_a + (kin[i] - kin[i + 1]) / kt[i] * l_o
        A[P - 1, :] = 1.0
        C[P - 1] = length
        ell = np.linalg.solve(A, C)
        new = []
        for i, m in enumerate(counts):
            if m == 0:
                new.append(1)
            elif m == n[i]:
                new.append(2)
            else:
                new.append(3 if ell[i] > l_o else 2)
        if new == cls:
            return ell, cls
        cls = new
    raise RuntimeError(f"classes did not settle after {max_iter} iterations: {cls}")


def paper_matrix_force(
    length: float, counts: list[int], n: list[int], k: list[float], l_a: float, l_o: float
) -> float:
    """Chain force from the matrix-form unit lengths: unit 0's law in its class (Eq. 4)."""
    ell, _ = paper_matrix_unit_lengths(length, counts, n, k, l_a, l_o)
    m, nn, kk, l0 = counts[0], n[0], k[0], ell[0]
    return kk * (m * max(0.0, l0 - l_a) + (nn - m) * max(0.0, l0 - l_o))


# --------------------------------------------------------------------------------------------
# Random heterogeneous chains for hypothesis (the generator, not oracle math)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RawUnit:
    """Raw per-lobe description drawn by a strategy; ``choice`` is a count or a lobe mask."""

    k: tuple[float, ...]
    l_a: tuple[float, ...]
    l_o: tuple[float, ...]
    f_hold: tuple[float, ...]
    failed: tuple[bool, ...]

    @property
    def n(self) -> int:
        return len(self.k)

    @property
    def healthy(self) -> list[int]:
        return [j for j, f in enumerate(self.failed) if not f]

    def active_from_count(self, count: int) -> tuple[bool, ...]:
        """docs/actuator.md / issue 2: the first ``count`` healthy motor units are the active ones."""
        on = set(self.healthy[:count])
        return tuple(j in on for j in range(self.n))

    def oracle(self, active: tuple[bool, ...]) -> OUnit:
        return OUnit(self.k, self.l_a, self.l_o, self.f_hold, active)


def raw_units_strategy(st, max_units: int = 4, max_lobes: int = 6, identical_lobes: bool = False):
    """A hypothesis strategy of lists of :class:`RawUnit` (random per-lobe values and failures)."""

    @st.composite
    def unit(draw):
        n = draw(st.integers(1, max_lobes))
        fl = st.floats(20.0, 400.0, allow_nan=False)
        la = st.floats(0.010, 0.030, allow_nan=False)
        stroke = st.floats(0.001, 0.008, allow_nan=False)
        fh = st.floats(0.2, 3.0, allow_nan=False)
        if identical_lobes:
            ks = (draw(fl),) * n
            las = (draw(la),) * n
            los = tuple(a + draw(stroke) for a in las[:1]) * n
            fhs = (draw(fh),) * n
        else:
            ks = tuple(draw(fl) for _ in range(n))
            las = tuple(draw(la) for _ in range(n))
            los = tuple(a + draw(stroke) for a in las)
            fhs = tuple(draw(fh) for _ in range(n))
        failed = tuple(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
        return RawUnit(ks, las, los, fhs, failed)

    return st.lists(unit(), min_size=1, max_size=max_units)
