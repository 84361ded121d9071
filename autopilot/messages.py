"""Small typed messages exchanged between the loop's stages.

Frames: positions are in a local north-east frame (x north, y east, metres), heading psi is
measured from north towards east (radians), body velocities are surge u (forward), sway v
(starboard) and yaw rate r. NaN in a field means "no value".
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


# GPS_FIX_TYPE (MAVLink): what a position fix is worth.
FIX_NONE, FIX_2D, FIX_3D, FIX_DGPS, FIX_RTK_FLOAT, FIX_RTK_FIXED = 1, 2, 3, 4, 5, 6


@dataclass(frozen=True, slots=True)
class PositionFix:
    """A position sample in the local frame; NaN when the receiver has no fix.

    Its quality as the wire reports it: std_m, the horizontal accuracy (1 sigma, m; NaN when the
    wire has none: the estimator then assumes estimator.position_std_m), the GPS_FIX_TYPE and the
    satellites used (-1: unknown; a motion-capture system has none).
    """

    t_s: float
    x_n_m: float
    y_e_m: float
    std_m: float = math.nan
    fix_type: int = FIX_3D
    satellites: int = -1

    VALUES = ("t_s", "x_n_m", "y_e_m")  # the fields that must be finite for the sample to count


@dataclass(frozen=True, slots=True)
class HeadingSample:
    """A compass heading sample (radians, wrapped to (-pi, pi]); std_rad its reported accuracy
    (NaN: the estimator assumes estimator.heading_std_rad)."""

    t_s: float
    psi_rad: float
    std_rad: float = math.nan

    VALUES = ("t_s", "psi_rad")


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
