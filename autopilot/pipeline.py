"""One control tick's algorithms, wired: estimate -> guide -> control. No clocks, no I/O.

The in-process experiment runner and the onboard daemon both drive this object; only where the
samples come from and where the commands go differ.
"""
from __future__ import annotations

import numpy as np

from autopilot.controllers.base import ControlOutput, Controller
from autopilot.estimation.protocol import InputEstimator
from autopilot.messages import HeadingSample, NavState, PositionFix, Reference


class ControlPipeline:
    def __init__(self, estimator, guidance, controller: Controller):
        self.estimator = estimator
        self._takes_input = isinstance(estimator, InputEstimator)
        self.guidance = guidance
        self.controller = controller

    def on_position(self, fix: PositionFix) -> None:
        self.estimator.update_position(fix.t_s, fix.x_n_m, fix.y_e_m, fix.std_m)

    def on_heading(self, sample: HeadingSample) -> None:
        self.estimator.update_heading(sample.t_s, sample.psi_rad, sample.std_rad)

    def tick(self, t_s: float, dt_s: float) -> tuple[NavState, Reference, ControlOutput]:
        nav = self.estimate(t_s)
        observe = getattr(self.guidance, "observe", None)
        if observe is not None:  # guidance that depends on where the vessel is (a mission)
            observe(nav, t_s)
        ref = self.guidance.reference(t_s)
        out = self.control(nav, ref, dt_s)
        on_control = getattr(self.guidance, "on_control", None)
        if on_control is not None:  # guidance that paces itself by the capacity (the governor)
            on_control(out, dt_s)
        return nav, ref, out

    def estimate(self, t_s: float) -> NavState:
        self.estimator.predict(t_s)
        return self.estimator.state(t_s)

    def control(self, nav: NavState, ref: Reference, dt_s: float) -> ControlOutput:
        out = self.controller.step(nav, ref, dt_s)
        if out.accel_cmd_ned is not None and self._takes_input:
            if out.accel_cmd_std_ned is None:
                self.estimator.set_input(out.accel_cmd_ned)
            else:
                self.estimator.set_input(out.accel_cmd_ned, out.accel_cmd_std_ned)
        return out

    def update_params(self, cfg) -> None:
        """A parameter change, between ticks: each stage takes what it uses from cfg."""
        for stage in (self.estimator, self.guidance, self.controller):
            update = getattr(stage, "update_params", None)
            if update is not None:
                update(cfg)

    def params_in_use(self) -> dict:
        used = {}
        for stage in (self.estimator, self.guidance, self.controller):
            used.update(getattr(stage, "params_in_use", dict)())
        return used

    def coast(self) -> None:
        """The thrusters are off (disarmed, HOLD, a fault): the estimator's input is zero."""
        if self._takes_input:
            self.estimator.set_input(np.zeros(3))
