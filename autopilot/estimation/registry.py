"""The one registry of estimators: a name from config to an `Estimator`, and the estimator each
controller is built around."""
from __future__ import annotations

from autopilot.estimation.common import (
    DEFAULT_BIAS_STD_MPS2,
    DEFAULT_YAW_BIAS_STD_RADPS2,
)
from autopilot.estimation.decoupled import DecoupledKalmanEstimator
from autopilot.estimation.decoupled_input import DecoupledInputKalmanEstimator
from autopilot.estimation.difference import DifferenceEstimator
from autopilot.estimation.filterpy_reference import (
    InputKalmanEstimator,
    KalmanEstimator,
)
from autopilot.estimation.integrity import CheckedEstimator, gate_settings

# The estimator a controller is built around, for `estimator.type = "auto"`. The robust
# controller's integral action is the bias of kalman_input; without one the learned thruster
# gains are the only integrator, wind up against a standing force and, at the river's top speed
# in the ideal plant, drive the loop unstable (docs/robust_controller.md).
ESTIMATORS: dict[str, str] = {"adaptive": "kalman", "pid": "kalman", "robust": "kalman_input"}


def estimator_for(cfg) -> str:
    """The estimator type `cfg.estimator.type` resolves to for the configured controller."""
    kind = cfg.estimator.type
    return ESTIMATORS[cfg.controller.type] if kind == "auto" else kind


def make_estimator(cfg, auto: str = "kalman"):
    """Build the estimator named by cfg.type: "kalman", "kalman_filterpy", "kalman_input",
    "kalman_input_filterpy" or "difference"; "auto" builds the one named by `auto` (the
    controller's choice: ESTIMATORS).

    "kalman" is the constant-velocity filter run per axis in scalars
    (decoupled.py); "kalman_filterpy" is the same filter on filterpy's
    KalmanFilter, the reference it is tested against (agreement to 1e-12), several times
    slower. Likewise "kalman_input" is the known-input filter with bias run per axis
    (decoupled_input.py) and "kalman_input_filterpy" its filterpy reference
    (InputKalmanEstimator). Attribute access only; the kalman_input types also read the optional
    bias_std_mps2 and yaw_bias_std_radps2 (random-walk rates of the bias, per sqrt(s)).
    """
    kind = str(cfg.type).strip().lower()
    if kind == "auto":
        kind = auto
    if kind in ("kalman", "kalman_filterpy"):
        cls = DecoupledKalmanEstimator if kind == "kalman" else KalmanEstimator
        return cls(position_std_m=cfg.position_std_m, heading_std_rad=cfg.heading_std_rad,
                   accel_std_mps2=cfg.accel_std_mps2, yaw_accel_std_radps2=cfg.yaw_accel_std_radps2,
                   velocity_meas_std_mps=cfg.velocity_meas_std_mps)
    if kind in ("kalman_input", "kalman_input_filterpy"):
        cls = DecoupledInputKalmanEstimator if kind == "kalman_input" else InputKalmanEstimator
        return cls(
            position_std_m=cfg.position_std_m, heading_std_rad=cfg.heading_std_rad,
            accel_std_mps2=cfg.accel_std_mps2, yaw_accel_std_radps2=cfg.yaw_accel_std_radps2,
            velocity_meas_std_mps=cfg.velocity_meas_std_mps,
            bias_std_mps2_per_sqrt_s=getattr(cfg, "bias_std_mps2", DEFAULT_BIAS_STD_MPS2),
            yaw_bias_std=getattr(cfg, "yaw_bias_std_radps2", DEFAULT_YAW_BIAS_STD_RADPS2))
    if kind == "difference":
        return DifferenceEstimator()
    raise ValueError(f"unknown estimator type {cfg.type!r}; expected 'auto', 'kalman', 'kalman_filterpy', "
                     "'kalman_input', 'kalman_input_filterpy' or 'difference'")


def make_checked_estimator(estimator_cfg, auto: str = "kalman") -> CheckedEstimator:
    """The configured estimator behind its gates: what the daemon and the experiments run."""
    return CheckedEstimator(make_estimator(estimator_cfg, auto=auto), gate_settings(estimator_cfg))
