"""What every controller takes and returns."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from autopilot.messages import NavState, Reference


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One control step's result.

    n_rps: shaft-speed commands after saturation; tau_n: generalised force the law asked for
    [X N, Y N, N N m] in the body frame; thrust_n: per-thruster thrust it allocated (N);
    saturated: which thrusters hit their shaft-speed limit; accel_cmd_ned: the acceleration the
    command asks of the vessel in the local frame [m/s^2, m/s^2, rad/s^2], for an estimator that
    takes it as its input (None: this controller does not say); beyond_capacity: the force
    asked for is more than the thrusters have, and the allocation gave the nearest it could;
    accel_cmd_std_ned: how uncertain accel_cmd_ned is, 1 sigma per axis in the same frame and
    units (None: as certain as the estimator assumes anyway); recovering_heading: the controller
    is braking to get back a heading its thrusters could not hold (robust.heading_recovery_rad).
    """

    n_rps: np.ndarray
    tau_n: np.ndarray
    thrust_n: np.ndarray
    saturated: np.ndarray
    accel_cmd_ned: np.ndarray | None = None
    beyond_capacity: bool = False
    accel_cmd_std_ned: np.ndarray | None = None
    recovering_heading: bool = False


class Controller(Protocol):
    def step(self, nav: NavState, ref: Reference, dt_s: float) -> ControlOutput: ...

    def reset(self) -> None: ...

    def update_params(self, cfg) -> None:
        """Take the live parameters from cfg between ticks, keeping what was learned."""

    def params_in_use(self) -> dict:
        """The configuration keys this controller reads live, and the values it is using."""
