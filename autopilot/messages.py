"""Small typed messages exchanged between the loop's stages.

Frames: positions are in a local north-east frame (x north, y east, metres), heading psi is
measured from north towards east (radians), body velocities are surge u (forward), sway v
(starboard) and yaw rate r. NaN in a field means "no value".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class PositionFix:
    """A position sample in the local frame; NaN when the receiver has no fix."""

    t_s: float
    x_n_m: float
    y_e_m: float


@dataclass(frozen=True, slots=True)
class HeadingSample:
    """A compass heading sample (radians, wrapped to (-pi, pi])."""

    t_s: float
    psi_rad: float


@dataclass(frozen=True, slots=True)
class NavState:
    """Estimated vessel state.

    eta: [x_n_m, y_e_m, psi_rad]; nu: body velocity [u_mps, v_mps, r_radps].
    accel_bias_ned: the estimator's bias acceleration [m/s^2, m/s^2, rad/s^2] in the local
    frame, what moves the vessel beyond the commanded acceleration (current, stream force,
    thrust and model error); None when the estimator has no bias state.
    """

    t_s: float
    eta: np.ndarray
    nu: np.ndarray
    accel_bias_ned: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class Reference:
    """What guidance asks for at time t_s.

    eta_d: desired pose [x_n_m, y_e_m, psi_rad]; eta_d_dot: its time derivative in the local
    frame [m/s, m/s, rad/s] (zeros for station keeping). heading_free: the heading in eta_d is
    only a suggestion; a controller may choose its own (weathervaning).
    """

    t_s: float
    eta_d: np.ndarray
    eta_d_dot: np.ndarray
    heading_free: bool = False


@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """Shaft-speed commands, one per thruster (rev/s), and the thrust the controller meant (N)."""

    t_s: float
    n_rps: np.ndarray
    thrust_n: np.ndarray
