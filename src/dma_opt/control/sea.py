r"""The series elastic actuator (SEA) model that stands in for the DMA in the paper's controller.

Paper Sec. 3.3: a linear motor, a spring of the actuator's nominal stiffness ``K`` and the load
mass.  The motor is a position source ``y`` (the "rest length" the solenoids impose), so the spring
pulls the mass with the net actuator force ``G = K (y - x)``; with the load's own spring
``s(x) = s_0 - k_s x`` (the load form's spring: return spring ``k_s = k_r``, ``s_0 = k_r x_r``;
hanging mass ``k_s = 0``, ``s_0 = m g``; antagonistic: 0) and a
disturbance ``d``:

.. math::
    m \ddot x = s_0 - k_s x + K (y - x) + d - c \dot x
    \quad\Longrightarrow\quad
    \dot z = \begin{pmatrix} 0 & 1 \\ -(k_s + K)/m & -c/m \end{pmatrix} z
           + \begin{pmatrix} 0 \\ K/m \end{pmatrix} y
           + \begin{pmatrix} 0 \\ (s_0 + d)/m \end{pmatrix},\qquad x = (1\;0)\, z .

For the antagonistic pair the two chains act as one SEA whose stiffness is the sum of the two
nominal stiffnesses and whose motor position is the stiffness-weighted combination
``y = (K_A y_A + K_B (D - y_B)) / (K_A + K_B)`` (the paper keeps the single-SEA observer there).

Why a nominal stiffness is meaningful: past Class II every unit obeys
``f = N k l - k (M l_a + (N - M) l_o)`` (``docs/actuator.md``), so a taut chain of identical units
is exactly ``F = K_III (L - L_r(n))`` with ``K_III = N k / P`` and a rest length that falls linearly
with the activation level ``n``: ``L_r(n) = P l_o - n l_t / N``.  That is a linear SEA whose motor
position is ``L_r``.  Below the critical lengths the chain is softer (Class II), which the linear
model ignores; that is the paper's point.

Stiffness controllability (paper Sec. 3.3.3, corrected Eq. 13, ``docs/actuator.md``): two linear
springs give ``F = -2 k x + k (x_{0A} + x_{0B})`` whatever the motor positions, so ``dF/dx = -2k``
cannot be changed by the input.  :func:`stiffness_controllability` makes that a rank statement:
it appends the stiffness ``s`` to the state, lets the input move it only as far as the achievable
(force, stiffness) pairs at the current length allow, and computes the controllability rank.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from dma_opt.control.feedback import (
    controllability_matrix,
    matrix_rank,
    observability_matrix,
)
from dma_opt.errors import ParameterError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load, as_chains
from dma_opt.model.pattern_sets import chain_patterns


# --- nominal stiffness -----------------------------------------------------------------------
def taut_stiffness(chain: Chain) -> float:
    r"""Chain stiffness once every lobe carries load: ``(sum_i 1 / sum_j k_ij)^{-1}``.

    For identical units of ``N`` lobes of stiffness ``k`` this is ``N k / P`` (157.5 N/m for the
    default actuator); every pattern reaches it once all its units are past Class II.
    """
    per_unit = [float(np.sum(u.k)) for u in chain.units]
    return 1.0 / float(np.sum([1.0 / k for k in per_unit]))


def nominal_stiffness(
    chain: Chain,
    kind: str = "average",
    lengths: np.ndarray | None = None,
    patterns: np.ndarray | None = None,
) -> float:
    r"""The actuator stiffness the SEA model uses.

    Parameters
    ----------
    chain : Chain
        The actuator.
    kind : {"average", "taut"}
        ``"taut"``: :func:`taut_stiffness`.  ``"average"`` (the paper's "average stiffness"): the
        mean of the exact chain stiffness ``dF/dL`` over every pattern and a grid of lengths, counting
        only the points where the chain is taut and not beyond the pattern's ultimate length (the
        region a controller can use).
    lengths : ndarray, optional
        Length grid for ``"average"`` (default: 400 points from the shortest slack length to the
        last force breakpoint of any pattern).
    patterns : ndarray, optional
        Patterns to average over (default: all of :func:`chain_patterns`).
    """
    if kind == "taut":
        return taut_stiffness(chain)
    if kind != "average":
        raise ParameterError(f"kind must be 'average' or 'taut' but is {kind!r}")
    pats = chain_patterns(chain) if patterns is None else np.asarray(patterns)
    tab = chain.table(pats)
    if lengths is None:
        bl = tab.breaks_length
        hi = float(np.max(np.where(np.isfinite(bl), bl, -np.inf)))
        lo = float(tab.slack_length.min())
        if hi <= lo:
            hi = lo + 0.01
        lengths = np.linspace(lo, hi, 400)
    lengths = np.asarray(lengths, dtype=float)
    S = tab.stiffness(lengths)  # (B, n)
    F = tab.force(lengths)
    ult = tab.ultimate_length()[:, None]
    use = (F > 0) & (lengths[None, :] <= ult)
    if not use.any():
        raise ParameterError("no pattern is taut below its ultimate length on the length grid")
    return float(S[use].mean())


# --- the SEA model ---------------------------------------------------------------------------
@dataclass(frozen=True)
class DiscreteSEA:
    r"""The SEA model sampled with a zero-order hold at period ``dt``.

    ``z+ = A z + B y + e`` and ``x = C z``.  With ``with_disturbance`` the state is ``(x, v, d)``
    (a constant disturbance to estimate), otherwise ``(x, v)``.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    e: np.ndarray
    dt: float
    with_disturbance: bool

    @property
    def n_states(self) -> int:
        """State dimension (2, or 3 with the disturbance state)."""
        return int(self.A.shape[0])

    def step(self, z: np.ndarray, y: float) -> np.ndarray:
        """One step of the sampled model."""
        return self.A @ z + self.B[:, 0] * y + self.e


@dataclass(frozen=True)
class SEAModel:
    r"""Linear SEA: motor (position source) - spring of nominal stiffness - load mass.

    ``m x'' = s_0 - k_s x + K (y - x) + d - c x'`` (see the module docstring).

    Parameters
    ----------
    mass : float
        Load mass ``m`` in kg.
    actuator_stiffness : float
        Nominal actuator stiffness ``K`` in N/m (sum over the chains of an antagonistic pair).
    load_stiffness : float
        Stiffness ``k_s`` of the load's own spring (return spring ``k_r``; 0 antagonistic and
        hanging).
    load_offset : float
        ``s_0 = s(0)``, the load's own force at ``x = 0`` (``k_r x_r``; ``m g`` hanging;
        0 antagonistic), in N.
    damping : float
        Viscous damping ``c`` in N s/m.
    """

    mass: float
    actuator_stiffness: float
    load_stiffness: float = 0.0
    load_offset: float = 0.0
    damping: float = 0.0

    def __post_init__(self) -> None:
        for name in ("mass", "actuator_stiffness"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ParameterError(f"{name} must be > 0 but is {v!r}")
        for name in ("load_stiffness", "damping"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ParameterError(f"{name} must be >= 0 but is {v!r}")
        if not np.isfinite(self.load_offset):
            raise ParameterError(f"load_offset must be finite but is {self.load_offset!r}")

    @classmethod
    def from_load(
        cls,
        chains: Chain | Sequence[Chain],
        load: Load,
        stiffness: str | float = "average",
    ) -> SEAModel:
        """The SEA standing in for ``chains`` driving ``load``.

        ``stiffness`` is a number (N/m, the whole actuator) or a ``kind`` of
        :func:`nominal_stiffness` applied to every chain and summed.
        """
        chs = as_chains(chains, load)
        if isinstance(stiffness, str):
            K = float(sum(nominal_stiffness(c, stiffness) for c in chs))
        else:
            K = float(stiffness)
        form = load.form
        return cls(form.mass, K, form.stiffness, form.spring_offset, form.damping)

    # continuous-time matrices ------------------------------------------------------------------
    @property
    def A(self) -> np.ndarray:
        """Continuous state matrix for ``z = (x, v)``."""
        m = self.mass
        return np.array([[0.0, 1.0], [-(self.load_stiffness + self.actuator_stiffness) / m,
                                      -self.damping / m]])

    @property
    def B(self) -> np.ndarray:
        """Continuous input matrix (input: motor position ``y``)."""
        return np.array([[0.0], [self.actuator_stiffness / self.mass]])

    @property
    def C(self) -> np.ndarray:
        """Output matrix: the load position is measured."""
        return np.array([[1.0, 0.0]])

    def offset(self, disturbance: float = 0.0) -> np.ndarray:
        """Constant term ``(0, (s_0 + d)/m)``."""
        return np.array([0.0, (self.load_offset + disturbance) / self.mass])

    def controllability_matrix(self) -> np.ndarray:
        """``[B, A B]``."""
        return controllability_matrix(self.A, self.B)

    def observability_matrix(self) -> np.ndarray:
        """``[C; C A]``."""
        return observability_matrix(self.A, self.C)

    def ranks(self) -> tuple[int, int]:
        """(controllability rank, observability rank); both 2 for any ``K > 0``, ``m > 0``."""
        return matrix_rank(self.controllability_matrix()), matrix_rank(self.observability_matrix())

    @property
    def natural_frequency(self) -> float:
        """``sqrt((k_s + K) / m)`` in rad/s."""
        return float(np.sqrt((self.load_stiffness + self.actuator_stiffness) / self.mass))

    # equilibrium and force conversions --------------------------------------------------------
    def equilibrium_input(self, x_ref: float, disturbance: float = 0.0) -> float:
        """Motor position holding the mass at ``x_ref``: ``y = x + (k_s x - s_0 - d) / K``."""
        return float(x_ref + (self.load_stiffness * x_ref - self.load_offset - disturbance)
                     / self.actuator_stiffness)

    def net_force(self, x: float, y: float) -> float:
        """Net actuator force on the mass, ``G = K (y - x)``."""
        return float(self.actuator_stiffness * (y - x))

    def motor_position(self, x: float, net_force: float) -> float:
        """The motor position that produces net actuator force ``G`` at ``x``: ``x + G / K``."""
        return float(x + net_force / self.actuator_stiffness)

    # sampling ----------------------------------------------------------------------------------
    def discretize(
        self, dt: float, with_disturbance: bool = False, disturbance: float = 0.0
    ) -> DiscreteSEA:
        r"""Exact zero-order-hold sampling.

        With ``with_disturbance`` the disturbance becomes a constant state ``d`` (``d+ = d``);
        otherwise ``disturbance`` is a known constant folded into the affine term.
        The matrices come from one matrix exponential of ``[[A, B, e], [0, 0, 0]] dt``.
        """
        if not np.isfinite(dt) or dt <= 0:
            raise ParameterError(f"dt must be > 0 (seconds) but is {dt!r}")
        A, B = self.A, self.B
        e = self.offset(0.0 if with_disturbance else disturbance)[:, None]
        if with_disturbance:
            A = np.block([[A, np.array([[0.0], [1.0 / self.mass]])], [np.zeros((1, 3))]])
            B = np.vstack([B, [[0.0]]])
            e = np.vstack([e, [[0.0]]])
        n = A.shape[0]
        M = np.zeros((n + 2, n + 2))
        M[:n, :n] = A
        M[:n, n : n + 1] = B
        M[:n, n + 1 : n + 2] = e
        Ed = scipy.linalg.expm(M * dt)
        C = np.zeros((1, n))
        C[0, 0] = 1.0
        return DiscreteSEA(
            A=Ed[:n, :n], B=Ed[:n, n : n + 1], C=C, e=Ed[:n, n + 1], dt=float(dt),
            with_disturbance=with_disturbance,
        )


# --- stiffness controllability ---------------------------------------------------------------
@dataclass(frozen=True)
class StiffnessControllability:
    r"""The rank test for controllability of position *and* stiffness at one length.

    The state is augmented with the stiffness, ``w = (x - x_0, v, s)``; around ``x_0``

    .. math::
        m \dot v = -\bar s (x - x_0) + \delta G - c v, \qquad \tau \dot s = \delta S - s,

    where the input ``u`` moves the achievable ``(G, S)`` pair (net force on the mass and its
    stiffness ``-dG/dx``) along the directions that the achievable set spans: the columns of
    ``basis``.  ``B = [[0], [basis_G / m], [basis_S / tau]]``.  The stiffness is controllable iff the
    rank of ``[B, A B, A^2 B]`` is 3; the linear-spring pair has ``basis_S = 0`` and rank 2.

    Attributes
    ----------
    points : ndarray, shape (n, 2)
        Achievable ``(G, S)`` at the length (one per input choice).
    input_rank : int
        Dimension of the affine hull of ``points`` (0, 1 or 2).
    basis : ndarray, shape (2, input_rank)
        Orthonormal directions of that hull in the ``(G, S)`` plane (``G`` scaled by ``1/S_ref``).
    A, B : ndarray
        The augmented model.
    controllability : ndarray
        ``[B, A B, A^2 B]``.
    rank : int
        Its rank (3: position and stiffness controllable).
    """

    points: np.ndarray
    input_rank: int
    basis: np.ndarray
    A: np.ndarray
    B: np.ndarray
    controllability: np.ndarray
    rank: int

    @property
    def stiffness_controllable(self) -> bool:
        """True when the rank is full (3)."""
        return self.rank == 3


def stiffness_controllability(
    points: np.ndarray,
    mass: float,
    length_scale: float = 0.004,
    tau: float = 0.03,
    damping: float = 0.0,
    rtol: float = 1e-9,
) -> StiffnessControllability:
    r"""Rank of the stiffness-augmented controllability matrix for achievable ``(G, S)`` pairs.

    Parameters
    ----------
    points : array, shape (n, 2)
        Net force ``G`` (N) and stiffness ``S = -dG/dx`` (N/m) for every input choice at one length.
    mass : float
        Load mass in kg.
    length_scale : float
        Scale that makes force and stiffness comparable (``G / length_scale`` is in N/m); the rank
        does not depend on it, only the conditioning does (default: the stroke, 4 mm).
    tau : float
        Time constant with which the stiffness follows its command (the solenoid switching time).
    damping : float
        Viscous damping of the load.
    rtol : float
        Relative singular-value threshold for the ranks.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1 or not np.all(np.isfinite(pts)):
        raise ParameterError(f"points must be a finite (n, 2) array but has shape {pts.shape}")
    if not mass > 0 or not tau > 0 or not length_scale > 0:
        raise ParameterError("mass, tau and length_scale must be > 0")
    scaled = np.column_stack([pts[:, 0] / length_scale, pts[:, 1]])
    centred = scaled - scaled.mean(axis=0)
    if centred.shape[0] > 1:
        u, s, _ = np.linalg.svd(centred.T, full_matrices=False)
        smax = max(s.max(), np.abs(scaled).max(), 1e-300)
        r = int(np.sum(s > rtol * smax))
    else:
        u, r = np.eye(2), 0
    basis = u[:, :r]
    s_bar = float(max(pts[:, 1].mean(), 0.0))
    A = np.array([[0.0, 1.0, 0.0], [-s_bar / mass, -damping / mass, 0.0], [0.0, 0.0, -1.0 / tau]])
    if r == 0:
        B = np.zeros((3, 1))
    else:
        # a direction (u_G, u_S) in scaled coordinates moves G by u_G * length_scale newtons
        B = np.vstack([np.zeros((1, r)), basis[0:1] * length_scale / mass, basis[1:2] / tau])
    Cm = controllability_matrix(A, B)
    return StiffnessControllability(pts, r, basis, A, B, Cm, matrix_rank(Cm, rtol))


def linear_pair_force(x: np.ndarray | float, k: float, x0A: float, x0B: float) -> np.ndarray | float:
    r"""Corrected paper Eq. 13: two linear springs ``k`` unloaded at ``x_{0A}``, ``x_{0B}``.

    ``F = -k (x - x_{0A}) + k (x_{0B} - x) = -2 k x + k (x_{0A} + x_{0B})``; ``dF/dx = -2k``
    (Eq. 14) whatever the motor positions ``x_{0A}, x_{0B}``.
    """
    return -2.0 * k * np.asarray(x, dtype=float) + k * (x0A + x0B)


def linear_pair_points(
    x: float, k: float, x0A: np.ndarray, x0B: np.ndarray
) -> np.ndarray:
    """Achievable ``(G, S)`` of the linear antagonistic SEA over motor positions (a grid)."""
    a, b = np.meshgrid(np.asarray(x0A, float), np.asarray(x0B, float), indexing="ij")
    G = linear_pair_force(x, k, a.ravel(), b.ravel())
    S = np.full(G.shape, 2.0 * k)  # -dG/dx
    return np.column_stack([G, S])


def dma_points(
    chains: Chain | Sequence[Chain],
    load: Load,
    x: float,
    patterns: Sequence[np.ndarray] | None = None,
    respect_pullout: bool = True,
) -> np.ndarray:
    r"""Achievable ``(G, S)`` of the DMA load at position ``x`` over all patterns (or pairs).

    ``G = s(x) + sum_c sigma_c F_c(lambda_c(x); p_c)`` and ``S = -dG/dx`` (exact, from the tables;
    right derivatives).  With ``respect_pullout`` patterns whose ultimate length is below the
    chain's current length are left out.
    """
    chs = as_chains(chains, load)
    pats = [chain_patterns(c) for c in chs] if patterns is None else [np.asarray(p) for p in patterns]
    form = load.form
    lens = form.chain_lengths(x)
    per_chain = []
    for c, (chain, sign, lam, P) in enumerate(zip(chs, form.sigma, lens, pats, strict=True)):
        tab = chain.table(P)
        lam = float(max(lam, 0.0))
        F = tab.force(lam)
        # dF_c/dx = dF_c/dlambda * dlambda/dx, dlambda/dx = beta_c
        dlam = form.beta[c]
        K = tab.stiffness(lam) * dlam
        ok = tab.ultimate_length() >= lam if respect_pullout else np.ones(len(P), bool)
        per_chain.append((sign * F[ok], sign * K[ok]))
    s = float(form.spring_force(x))
    ks = float(form.stiffness)
    if len(per_chain) == 1:
        G = s + per_chain[0][0]
        S = ks - per_chain[0][1]
    else:
        (ga, ka), (gb, kb) = per_chain
        G = s + (ga[:, None] + gb[None, :]).ravel()
        S = ks - (ka[:, None] + kb[None, :]).ravel()
    return np.column_stack([G, S])


__all__ = [
    "DiscreteSEA",
    "SEAModel",
    "StiffnessControllability",
    "dma_points",
    "linear_pair_force",
    "linear_pair_points",
    "nominal_stiffness",
    "stiffness_controllability",
    "taut_stiffness",
]
