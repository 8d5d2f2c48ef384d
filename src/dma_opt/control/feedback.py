r"""Discrete-time state feedback and observer gains: pole placement, LQR and the steady Kalman gain.

All gains are for the discrete-time system ``z+ = A z + B u``, ``y = C z`` (the SEA model sampled
at the control period, :mod:`dma_opt.control.sea`):

* state feedback ``u = -K z`` places the eigenvalues of ``A - B K``;
* a predictor observer ``zh+ = A zh + B u + L (y - C zh)`` places those of ``A - L C``
  (the dual problem: ``L^T`` is the feedback gain of ``(A^T, C^T)``).

Single-input placement uses Ackermann's formula (exact, and it allows repeated poles such as a
deadbeat design); multi-input placement uses :func:`scipy.signal.place_poles`.  LQR and Kalman
gains solve the discrete algebraic Riccati equation with :func:`scipy.linalg.solve_discrete_are`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal

from dma_opt.errors import ParameterError


class PolePlacementError(ParameterError):
    """The requested poles cannot be placed (uncontrollable pair, bad count, unpaired complex)."""


class UnobservableError(ParameterError):
    """The pair ``(A, C)`` is not observable: no observer can reconstruct the state."""


@dataclass(frozen=True)
class Gain:
    """A designed gain and what it achieves.

    Attributes
    ----------
    gain : ndarray
        ``K`` (shape (m, n), for ``u = -K z``) or ``L`` (shape (n, p), observer injection).
    poles : ndarray of complex
        Eigenvalues of the closed loop ``A - B K`` or of the error dynamics ``A - L C``.
    method : str
        ``"place"``, ``"acker"``, ``"lqr"`` or ``"kalman"``.
    """

    gain: np.ndarray
    poles: np.ndarray
    method: str


def _mat(name: str, value: np.ndarray | Sequence, ndim: int = 2) -> np.ndarray:
    arr = np.atleast_2d(np.asarray(value, dtype=float))
    if arr.ndim != ndim or not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be a finite {ndim}-D array but is {value!r}")
    return arr


def _check_ab(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A = _mat("A", A)
    B = _mat("B", B)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ParameterError(f"A must be square but has shape {A.shape}")
    if B.shape[0] != n:
        if B.shape == (1, n):
            B = B.T
        else:
            raise ParameterError(f"B must have shape ({n}, m) but has shape {B.shape}")
    return A, B


def controllability_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    r"""``[B, A B, ..., A^{n-1} B]`` (shape (n, n m))."""
    A, B = _check_ab(A, B)
    blocks = [B]
    for _ in range(A.shape[0] - 1):
        blocks.append(A @ blocks[-1])
    return np.hstack(blocks)


def observability_matrix(A: np.ndarray, C: np.ndarray) -> np.ndarray:
    r"""``[C; C A; ...; C A^{n-1}]`` (shape (n p, n))."""
    return controllability_matrix(np.asarray(A, float).T, np.atleast_2d(np.asarray(C, float)).T).T


def matrix_rank(M: np.ndarray, rtol: float = 1e-9) -> int:
    """Numerical rank: singular values above ``rtol`` times the largest (scale-free)."""
    s = np.linalg.svd(np.asarray(M, dtype=float), compute_uv=False)
    if s.size == 0 or s[0] == 0:
        return 0
    return int(np.sum(s > rtol * s[0]))


def _check_poles(poles: Sequence[complex] | np.ndarray, n: int, what: str) -> np.ndarray:
    p = np.asarray(poles, dtype=complex).ravel()
    if p.size != n:
        raise PolePlacementError(f"{what}: {n} poles are needed (the state dimension) but {p.size} given")
    if not np.all(np.isfinite(p)):
        raise PolePlacementError(f"{what}: poles must be finite but are {p}")
    # complex poles must come in conjugate pairs
    re = np.sort_complex(p[np.abs(p.imag) > 1e-12])
    if re.size:
        conj = np.sort_complex(np.conj(re))
        if not np.allclose(re, conj, atol=1e-9):
            raise PolePlacementError(
                f"{what}: complex poles must come in conjugate pairs but are {p}"
            )
    mag = np.abs(p)
    if np.any(mag >= 1.0):
        bad = p[mag >= 1.0][0]
        raise PolePlacementError(
            f"{what}: discrete-time poles must lie inside the unit circle but {bad} has |z| = "
            f"{abs(bad):.4g} (map continuous-time poles with continuous_to_discrete_poles)"
        )
    return p


def continuous_to_discrete_poles(poles: Sequence[complex] | np.ndarray, dt: float) -> np.ndarray:
    r"""Map continuous-time poles ``s`` to discrete-time poles ``z = exp(s dt)``."""
    if not np.isfinite(dt) or dt <= 0:
        raise ParameterError(f"dt must be > 0 (seconds) but is {dt!r}")
    s = np.asarray(poles, dtype=complex).ravel()
    z = np.exp(s * dt)
    return np.where(np.abs(z.imag) < 1e-15, z.real, z)


def acker(A: np.ndarray, B: np.ndarray, poles: Sequence[complex] | np.ndarray) -> Gain:
    r"""Single-input pole placement by Ackermann's formula.

    .. math:: K = e_n^T\, \mathcal{C}^{-1}\, \phi(A), \qquad
              \phi(s) = \prod_i (s - p_i),\quad \mathcal{C} = [B, AB, \dots, A^{n-1}B],

    so that ``eig(A - B K) = poles`` (repeated poles allowed).

    Raises
    ------
    PolePlacementError
        If ``B`` has more than one column, the pair is not controllable, or the poles are invalid.
    """
    A, B = _check_ab(A, B)
    n = A.shape[0]
    if B.shape[1] != 1:
        raise PolePlacementError(f"acker needs one input but B has {B.shape[1]} columns; use place")
    p = _check_poles(poles, n, "acker")
    Cm = controllability_matrix(A, B)
    if matrix_rank(Cm) < n:
        raise PolePlacementError(
            f"the pair (A, B) is not controllable (controllability rank {matrix_rank(Cm)} < {n}); "
            "its poles cannot all be placed"
        )
    coeffs = np.real(np.poly(p))  # phi(s) = s^n + c1 s^{n-1} + ... + cn
    phi = np.zeros_like(A)
    for c in coeffs:
        phi = phi @ A + c * np.eye(n)
    en = np.zeros((1, n))
    en[0, -1] = 1.0
    K = en @ np.linalg.solve(Cm, phi)
    return Gain(K, np.linalg.eigvals(A - B @ K), "acker")


def place(A: np.ndarray, B: np.ndarray, poles: Sequence[complex] | np.ndarray) -> Gain:
    r"""State-feedback gain ``K`` with ``eig(A - B K) = poles``.

    Single input: Ackermann (:func:`acker`); several inputs: :func:`scipy.signal.place_poles`.
    """
    A, B = _check_ab(A, B)
    if B.shape[1] == 1:
        return acker(A, B, poles)
    n = A.shape[0]
    p = _check_poles(poles, n, "place")
    if matrix_rank(controllability_matrix(A, B)) < n:
        raise PolePlacementError("the pair (A, B) is not controllable; its poles cannot be placed")
    try:
        res = scipy.signal.place_poles(A, B, p)
    except ValueError as exc:
        raise PolePlacementError(f"place_poles could not place {p}: {exc}") from exc
    K = np.asarray(res.gain_matrix)
    return Gain(K, np.linalg.eigvals(A - B @ K), "place")


def observer_place(A: np.ndarray, C: np.ndarray, poles: Sequence[complex] | np.ndarray) -> Gain:
    r"""Observer gain ``L`` with ``eig(A - L C) = poles`` (dual placement, ``L = K_dual^T``).

    Raises
    ------
    UnobservableError
        If ``(A, C)`` is not observable.
    """
    A = _mat("A", A)
    C = _mat("C", C)
    n = A.shape[0]
    if C.shape[1] != n:
        raise ParameterError(f"C must have {n} columns (the state dimension) but has shape {C.shape}")
    r = matrix_rank(observability_matrix(A, C))
    if r < n:
        raise UnobservableError(
            f"the pair (A, C) is not observable (observability rank {r} < {n}): the measured "
            "output cannot reconstruct the state"
        )
    dual = place(A.T, C.T, poles)
    L = dual.gain.T
    return Gain(L, np.linalg.eigvals(A - L @ C), "acker" if dual.method == "acker" else "place")


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> Gain:
    r"""Discrete LQR gain minimising ``sum z^T Q z + u^T R u``.

    .. math:: K = (R + B^T P B)^{-1} B^T P A,

    ``P`` the stabilising solution of the discrete algebraic Riccati equation
    ``P = A^T P A - A^T P B (R + B^T P B)^{-1} B^T P A + Q``.
    """
    A, B = _check_ab(A, B)
    Q = _mat("Q", Q)
    R = _mat("R", R)
    n, m = B.shape
    if Q.shape != (n, n) or R.shape != (m, m):
        raise ParameterError(f"Q must be ({n}, {n}) and R ({m}, {m}) but are {Q.shape}, {R.shape}")
    if np.any(np.linalg.eigvalsh(0.5 * (R + R.T)) <= 0):
        raise ParameterError("R must be positive definite")
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise PolePlacementError(f"the LQR Riccati equation has no stabilising solution: {exc}") from exc
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return Gain(K, np.linalg.eigvals(A - B @ K), "lqr")


def kalman_gain(A: np.ndarray, C: np.ndarray, Qw: np.ndarray, Rv: np.ndarray) -> Gain:
    r"""Steady-state Kalman gain of the predictor observer (process noise ``Qw``, sensor ``Rv``).

    .. math:: L = A P C^T (C P C^T + R_v)^{-1},

    ``P`` solving the filter Riccati equation (the LQR equation of ``(A^T, C^T, Q_w, R_v)``).
    """
    A = _mat("A", A)
    C = _mat("C", C)
    n = A.shape[0]
    r = matrix_rank(observability_matrix(A, C))
    if r < n:
        raise UnobservableError(
            f"the pair (A, C) is not observable (observability rank {r} < {n})"
        )
    Qw = _mat("Qw", Qw)
    Rv = _mat("Rv", Rv)
    try:
        P = scipy.linalg.solve_discrete_are(A.T, C.T, Qw, Rv)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise PolePlacementError(f"the Kalman Riccati equation has no solution: {exc}") from exc
    L = A @ P @ C.T @ np.linalg.inv(C @ P @ C.T + Rv)
    return Gain(L, np.linalg.eigvals(A - L @ C), "kalman")
