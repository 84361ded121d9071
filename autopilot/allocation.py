"""Thrust allocation for fixed (non-rotatable) actuators (paper eq. 17) and saturation."""
from __future__ import annotations

import numpy as np


class PseudoInverseAllocator:
    """tau_ac = T^T (T T^T)^-1 tau: the least-norm thrust vector that gives tau exactly."""

    def __init__(self, configuration: np.ndarray):
        self.configuration = np.asarray(configuration, dtype=float)
        self.pinv = self.configuration.T @ np.linalg.inv(self.configuration @ self.configuration.T)

    def allocate(self, tau: np.ndarray) -> np.ndarray:
        return self.pinv @ tau


def thrust_to_shaft_speed(thrust_n: np.ndarray, gain_n_per_rps2: np.ndarray) -> np.ndarray:
    """Invert T = gain |n| n, with gain = K_T rho D^4 (the known-thruster map)."""
    return np.sign(thrust_n) * np.sqrt(np.abs(thrust_n) / gain_n_per_rps2)


def saturate(n_rps: np.ndarray, limit_rps: float) -> tuple[np.ndarray, np.ndarray]:
    """Clip shaft speeds to +-limit; also return which thrusters were clipped.

    Non-finite commands become 0 and count as clipped: a thruster must never be sent NaN or inf,
    and the caller must hear that its demand was not met.
    """
    finite = np.isfinite(n_rps)
    n = np.where(finite, n_rps, 0.0)
    clipped = ~finite | (np.abs(n) > limit_rps)
    return np.clip(n, -limit_rps, limit_rps), clipped
