"""What an estimator is to the rest of the code: the methods the pipeline, the gate and the
daemon call. Every class of the registry satisfies `Estimator`; the filters that take the
controller's commanded acceleration as a known input also satisfy `InputEstimator`."""
from __future__ import annotations

from typing import Protocol, runtime_checkable

from autopilot.messages import NavState


@runtime_checkable
class Estimator(Protocol):
    rejected_samples: int  # samples dropped as non-finite (the gate counts its own rejections)

    def reset(self, t_s: float, eta) -> None:
        """Start at a known pose [x_n_m, y_e_m, psi_rad], roughly at rest."""

    def predict(self, t_s: float) -> None:
        """Propagate to t_s; a stale or repeated time is a no-op."""

    def update_position(self, t_s: float, x_n_m: float, y_e_m: float, std_m: float = ...) -> None:
        """Fuse a position fix; std_m NaN means "use the configured accuracy"."""

    def update_heading(self, t_s: float, psi_rad: float, std_rad: float = ...) -> None:
        """Fuse a compass heading; std_rad NaN means "use the configured accuracy"."""

    def state(self, t_s: float) -> NavState:
        """The estimate at t_s (extrapolated, never backwards); no mutation."""

    def pose(self) -> tuple[float, float, float]:
        """The pose the state is at: (x_n_m, y_e_m, psi_rad)."""

    def pose_variances(self) -> tuple[float, float, float]:
        """The pose's variances: (m^2, m^2, rad^2)."""


@runtime_checkable
class InputEstimator(Estimator, Protocol):
    def set_input(self, accel_ned, accel_std_ned=None) -> None:
        """The commanded acceleration (local frame), held until the next call."""
