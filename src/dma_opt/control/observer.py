r"""Luenberger observer on the sampled SEA model, from the measured load position alone.

Current-estimator form (the measurement at ``t`` is used at ``t``, no extra delay):

.. math::
    \hat z_{t|t} &= \hat z_{t|t-1} + M (x_t - C \hat z_{t|t-1}) \\
    \hat z_{t+1|t} &= A \hat z_{t|t} + B y_t + e

With the predictor gain ``L = A M`` the prediction error ``\epsilon_t = z_t - \hat z_{t|t-1}`` of
the linear model obeys ``\epsilon_{t+1} = (A - L C) \epsilon_t``: it decays at the placed poles
(:func:`dma_opt.control.feedback.observer_place`) or the Kalman poles.
"""

from __future__ import annotations

import numpy as np

from dma_opt.control.sea import DiscreteSEA
from dma_opt.errors import ParameterError


class LuenbergerObserver:
    """State observer for a :class:`~dma_opt.control.sea.DiscreteSEA`.

    Parameters
    ----------
    model : DiscreteSEA
        The sampled model (``z = (x, v)`` or ``(x, v, d)``).
    gain : ndarray, shape (n, 1)
        Predictor gain ``L`` (eigenvalues of ``A - L C`` are the observer poles).
    """

    def __init__(self, model: DiscreteSEA, gain: np.ndarray) -> None:
        L = np.asarray(gain, dtype=float).reshape(-1, 1)
        n = model.n_states
        if L.shape != (n, 1):
            raise ParameterError(f"gain must have shape ({n}, 1) but has {L.shape}")
        self.model = model
        self.L = L
        self.M = np.linalg.solve(model.A, L)[:, 0]  # current-form gain, L = A M
        self._c = model.C[0]
        self.z_pred = np.zeros(n)
        self.z = np.zeros(n)

    @property
    def error_matrix(self) -> np.ndarray:
        """``A - L C``: the prediction-error dynamics."""
        return self.model.A - self.L @ self.model.C

    def reset(self, z0: np.ndarray) -> None:
        """Set the prior estimate ``hat z_{0|-1}``."""
        z0 = np.asarray(z0, dtype=float).ravel()
        if z0.shape != self.z_pred.shape:
            raise ParameterError(f"z0 must have {self.z_pred.size} entries but has {z0.size}")
        self.z_pred = z0.copy()
        self.z = z0.copy()

    def correct(self, position: float) -> np.ndarray:
        """Fold in the measured position; returns ``hat z_{t|t}``."""
        innov = float(position) - float(self._c @ self.z_pred)
        self.z = self.z_pred + self.M * innov
        return self.z

    def predict(self, y: float) -> np.ndarray:
        """Propagate with the motor position applied over the step; returns ``hat z_{t+1|t}``."""
        self.z_pred = self.model.step(self.z, float(y))
        return self.z_pred
