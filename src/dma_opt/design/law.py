r"""The chain law as smooth expressions within a fixed order of class transitions.

A design unit ``i`` has ``N_i`` lobes of stiffness ``k_{ij}``, one active rest length ``l^a_i`` and
one stop ``l^o_i = l^a_i + t_i`` (rest lengths shared by the unit's lobes).  With the first ``M_i``
lobes active, write ``K^a_i = sum_{j<M_i} k_{ij}`` and ``K_i = sum_j k_{ij}``.  The unit length
carrying a chain force ``F > 0`` is the concave piecewise-linear

.. math:: g_i(F) = \min\big(l^a_i + F / K^a_i,\; l^o_i + (F - K^a_i t_i) / K_i\big)
          \quad (0 < M_i < N_i),

``g_i = l^o_i + F/K_i`` for ``M_i = 0`` and ``g_i = l^a_i + F/K_i`` for ``M_i = N_i``; the two
lines of a partially active unit cross at its critical force ``F^c_i = K^a_i t_i`` (Class II below,
Class III above).  Once it is fixed which line each unit is on (a *branch*), every quantity the
design needs is a smooth rational function of the parameters:

- chain length at force ``F``: ``L(F) = sum_i (a_i + b_i F)`` with ``g_i = a_i + b_i F`` the
  chosen line;
- force and stiffness at chain length ``L``: ``F = (L - sum a_i) / sum b_i``,
  ``S = 1 / sum b_i``;
- critical length of unit ``i``: ``L(F^c_i)`` with every other unit ``j`` on its Class II line
  if ``F^c_i <= F^c_j`` and on its Class III line otherwise (the order of the critical forces);
- force in an active lobe: ``k_{ij} (g_i(F) - l^a_i)``; pull-out when it exceeds the holding force.

The branch is valid while the inequalities that chose it hold (``F <= F^c_j`` for a Class II
branch, and so on).  :class:`Branch` records the choice and :func:`branch_residuals` the
inequalities, so that an NLP can keep them as constraints and the derivatives are exact.  The same
functions run on floats (NumPy) and on CasADi symbols: they use only arithmetic.

``C`` identical chains in parallel, all driven with the same pattern, carry ``C`` times the force
and stiffness of one chain at the same lengths; quantities here are per chain unless named
``bundle``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

II = 2
III = 3

Expr = Any  # a float or a CasADi SX/MX expression


@dataclass(frozen=True)
class LawUnits:
    """Parameters of the ``P`` units of one chain as expressions (floats or CasADi symbols).

    Parameters
    ----------
    lobe_k : sequence of sequence of Expr
        ``lobe_k[i][j]``: stiffness of lobe ``j`` of unit ``i`` in N/m (``N_i`` entries per unit).
    rest_active : sequence of Expr
        ``l^a_i`` per unit in m.
    stroke : sequence of Expr
        ``t_i = l^o_i - l^a_i`` per unit in m.
    holding_force : float
        Holding force of an active lobe in N (one value for the chain).
    """

    lobe_k: Sequence[Sequence[Expr]]
    rest_active: Sequence[Expr]
    stroke: Sequence[Expr]
    holding_force: float

    @property
    def n_units(self) -> int:
        """Number of units ``P``."""
        return len(self.lobe_k)

    def sums(self, pattern: Sequence[int]) -> tuple[list[Expr], list[Expr]]:
        """``(K^a_i, K_i)`` per unit for a count pattern (first ``M_i`` lobes active).

        Parameters
        ----------
        pattern : sequence of int
            Active motor units per unit.
        """
        ka, kt = [], []
        for i, m in enumerate(pattern):
            row = list(self.lobe_k[i])
            kt.append(_sum(row))
            ka.append(_sum(row[: int(m)]) if m > 0 else 0.0)
        return ka, kt

    def n_lobes(self, i: int) -> int:
        """Lobes of unit ``i``.

        Parameters
        ----------
        i : int
            Unit index.
        """
        return len(self.lobe_k[i])


def _sum(items: Sequence[Expr]) -> Expr:
    if not items:
        return 0.0
    out: Expr = items[0]  # not 0.0 + items[0]: on symbols, one operation fewer
    for v in items[1:]:
        out = out + v
    return out


def partial_units(law: LawUnits, pattern: Sequence[int]) -> list[int]:
    """Units that are partially active (``0 < M_i < N_i``): the ones with a critical length.

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    """
    return [i for i, m in enumerate(pattern) if 0 < m < law.n_lobes(i)]


def lines(law: LawUnits, pattern: Sequence[int], branch: dict[int, int]) -> list[tuple[Expr, Expr]]:
    """``(a_i, b_i)`` with ``g_i(F) = a_i + b_i F`` on the chosen line of every unit.

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    branch : dict of int to int
        ``II`` or ``III`` for every partially active unit.
    """
    ka, kt = law.sums(pattern)
    out = []
    for i, m in enumerate(pattern):
        la, t = law.rest_active[i], law.stroke[i]
        if m == 0:
            out.append((la + t, 1.0 / kt[i]))
        elif m >= law.n_lobes(i):
            out.append((la, 1.0 / kt[i]))
        elif branch[i] == II:
            out.append((la, 1.0 / ka[i]))
        else:
            out.append((la + t - ka[i] * t / kt[i], 1.0 / kt[i]))
    return out


def critical_forces(law: LawUnits, pattern: Sequence[int]) -> dict[int, Expr]:
    """``F^c_i = K^a_i t_i`` for every partially active unit.

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    """
    ka, _ = law.sums(pattern)
    return {i: ka[i] * law.stroke[i] for i in partial_units(law, pattern)}


@dataclass(frozen=True)
class Branch:
    """Which line every partially active unit is on, for one evaluation.

    Attributes
    ----------
    kind : str
        ``"length"`` (force at a given chain length), ``"critical"`` (the critical length of
        unit ``unit``) or ``"slack"`` (the chain is slack at the given length: force 0).
    lines : tuple of (int, int)
        ``(unit, II or III)`` pairs for the partially active units.
    unit : int
        The unit whose critical length is evaluated (``kind == "critical"``), else -1.
    """

    kind: str
    lines: tuple[tuple[int, int], ...]
    unit: int = -1

    def as_dict(self) -> dict[int, int]:
        """The line choice as a dict."""
        return dict(self.lines)


def length_at_force(law: LawUnits, pattern: Sequence[int], force: Expr, branch: dict[int, int]) -> Expr:
    """Chain length ``sum_i (a_i + b_i F)`` on the chosen lines.

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    force : Expr
        Chain force (N).
    branch : dict of int to int
        ``II`` or ``III`` for every partially active unit.
    """
    return _sum([a + b * force for a, b in lines(law, pattern, branch)])


def slack_length(law: LawUnits, pattern: Sequence[int]) -> Expr:
    """``L0 = sum_i g_i(0+)``: ``l^a_i`` for units with an active motor unit, ``l^o_i`` otherwise.

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    """
    return _sum([law.rest_active[i] + (law.stroke[i] if m == 0 else 0.0) for i, m in enumerate(pattern)])


def force_at_length(law: LawUnits, pattern: Sequence[int], length: Expr, br: Branch) -> tuple[Expr, Expr]:
    """Chain force and stiffness at ``length`` on a fixed branch: ``((L - A)/B, 1/B)``.

    A ``"slack"`` branch gives ``(0, 0)``.

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    length : Expr
        Chain length (m).
    br : Branch
        The line of every partially active unit.
    """
    if br.kind == "slack":
        return 0.0, 0.0
    ln = lines(law, pattern, br.as_dict())
    a = _sum([v[0] for v in ln])
    b = _sum([v[1] for v in ln])
    return (length - a) / b, 1.0 / b


def critical_length(law: LawUnits, pattern: Sequence[int], br: Branch) -> Expr:
    """Critical length of unit ``br.unit``: ``L(F^c_i)`` with the other units on their lines.

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    br : Branch
        A ``"critical"`` branch naming the unit.
    """
    fc = critical_forces(law, pattern)[br.unit]
    d = br.as_dict()
    d[br.unit] = II  # at F^c_i both lines of unit i give l^o_i
    return length_at_force(law, pattern, fc, d)


def unit_lengths_at_force(law: LawUnits, pattern: Sequence[int], force: Expr, br: Branch) -> list[Expr]:
    """Unit lengths ``a_i + b_i F`` on the branch.

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    force : Expr
        Chain force (N).
    br : Branch
        The line of every partially active unit.
    """
    return [a + b * force for a, b in lines(law, pattern, br.as_dict())]


def lobe_loads(law: LawUnits, pattern: Sequence[int], length: Expr, br: Branch) -> list[Expr]:
    """Force in every active lobe at chain ``length`` on the branch (one entry per active lobe).

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    length : Expr
        Chain length (m).
    br : Branch
        The line of every partially active unit.
    """
    f, _ = force_at_length(law, pattern, length, br)
    if br.kind == "slack":
        return []
    ul = unit_lengths_at_force(law, pattern, f, br)
    out = []
    for i, m in enumerate(pattern):
        for j in range(int(m)):
            out.append(law.lobe_k[i][j] * (ul[i] - law.rest_active[i]))
    return out


def branch_residuals(law: LawUnits, pattern: Sequence[int], length: Expr | None, br: Branch) -> list[Expr]:
    """Expressions that must be ``<= 0`` for the branch to be the true one (exact law).

    Length branches: ``F - F^c_j <= 0`` (Class II) or ``F^c_j - F <= 0`` (Class III) for every
    partially active unit, and ``L0 - L <= 0`` (taut); slack: ``L - L0 <= 0``.  Critical branches:
    ``F^c_i - F^c_j <= 0`` (unit ``j`` still Class II) or the reverse.

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    length : Expr or None
        Chain length (m) of a length or slack branch; unused for a critical branch.
    br : Branch
        The branch.
    """
    fc = critical_forces(law, pattern)
    if br.kind == "slack":
        return [length - slack_length(law, pattern)]
    if br.kind == "critical":
        ref = fc[br.unit]
        res = []
        for j, c in br.lines:
            if j == br.unit:
                continue
            res.append(ref - fc[j] if c == II else fc[j] - ref)
        return res
    f, _ = force_at_length(law, pattern, length, br)
    res = [slack_length(law, pattern) - length]
    for j, c in br.lines:
        res.append(f - fc[j] if c == II else fc[j] - f)
    return res


# --- branch detection at numeric parameters ---------------------------------------------------
def numeric_law(lobe_k: np.ndarray, rest_active: np.ndarray, stroke: np.ndarray,
                holding_force: float) -> LawUnits:
    """A :class:`LawUnits` of plain floats.

    Parameters
    ----------
    lobe_k : array_like
        Lobe stiffnesses per unit (N/m), one row (or list) per unit.
    rest_active, stroke : ndarray
        Per unit (m).
    holding_force : float
        Holding force of an active lobe (N).
    """
    return LawUnits(
        lobe_k=[[float(v) for v in row] for row in lobe_k],
        rest_active=[float(v) for v in rest_active],
        stroke=[float(v) for v in stroke],
        holding_force=float(holding_force),
    )


def detect_length_branch(law: LawUnits, pattern: Sequence[int], length: float,
                         prefer: Branch | None = None, tol: float = 1e-12) -> Branch:
    """The true branch at a chain length, from the concave law (ties keep ``prefer``'s choice).

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    length : float
        Chain length (m).
    prefer : Branch, optional
        The branch to keep for units exactly at their critical force.
    tol : float
        Relative tolerance of the segment test.
    """
    part = partial_units(law, pattern)
    if length <= float(slack_length(law, pattern)):
        return Branch("slack", ())
    fc = critical_forces(law, pattern)
    # F(L) is the max over branch choices of the line forces: try the consistent one directly
    # by walking the critical forces in increasing order.
    order = sorted(part, key=lambda j: float(fc[j]))
    best = None
    for n_iii in range(len(order) + 1):
        d = {j: (III if r < n_iii else II) for r, j in enumerate(order)}
        br = Branch("length", tuple(sorted(d.items())))
        f, _ = force_at_length(law, pattern, length, br)
        lo = float(fc[order[n_iii - 1]]) if n_iii > 0 else 0.0
        hi = float(fc[order[n_iii]]) if n_iii < len(order) else np.inf
        if lo - tol * max(1.0, lo) <= float(f) <= hi + tol * max(1.0, hi):
            best = br
            break
    if best is None:  # pragma: no cover - the segments cover (L0, inf)
        raise RuntimeError("no consistent branch found")
    if prefer is not None and prefer.kind == "length":
        # on a tie, keep the preferred line of the tied units
        f, _ = force_at_length(law, pattern, length, best)
        d = best.as_dict()
        for j, c in prefer.lines:
            if abs(float(f) - float(fc[j])) <= tol * max(1.0, abs(float(f))) * 1e3:
                d[j] = c
        best = Branch("length", tuple(sorted(d.items())))
    return best


def detect_critical_branch(law: LawUnits, pattern: Sequence[int], unit: int) -> Branch:
    """Branch of the critical length of ``unit``: units with a larger critical force are Class II.

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    unit : int
        The partially active unit whose critical length is wanted.
    """
    fc = critical_forces(law, pattern)
    ref = float(fc[unit])
    d = {j: (II if float(fc[j]) >= ref else III) for j in fc}
    return Branch("critical", tuple(sorted(d.items())), unit)


def critical_order(law: LawUnits, pattern: Sequence[int]) -> list[int]:
    """Partially active units in increasing critical force (= increasing critical length).

    Parameters
    ----------
    law : LawUnits
        The chain's parameters.
    pattern : sequence of int
        Active motor units per unit.
    """
    fc = critical_forces(law, pattern)
    return sorted(fc, key=lambda j: (float(fc[j]), j))
