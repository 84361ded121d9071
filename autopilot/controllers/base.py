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
    saturated: which thrusters hit their shaft-speed limit.
    """

    n_rps: np.ndarray
    tau_n: np.ndarray
    thrust_n: np.ndarray
    saturated: np.ndarray


class Controller(Protocol):
    def step(self, nav: NavState, ref: Reference, dt_s: float) -> ControlOutput: ...

    def reset(self) -> None: ...
