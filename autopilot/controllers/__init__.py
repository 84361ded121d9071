"""Controllers, chosen by name from config through one registry."""
from __future__ import annotations

from typing import Callable

import numpy as np

from autopilot.controllers.adaptive_nn import AdaptiveNNController
from autopilot.controllers.base import ControlOutput, Controller
from autopilot.controllers.pid import PIDController
from autopilot.controllers.robust import RobustAdaptiveController
from autopilot.model import VesselModel


def _adaptive(cfg, dt_s: float) -> Controller:
    model = VesselModel.from_config(cfg.vessel)
    return AdaptiveNNController(
        cfg.controller, model, np.array(cfg.thrusters.configuration), cfg.plant.max_shaft_speed_rps, dt_s
    )


def _pid(cfg, dt_s: float) -> Controller:
    return PIDController(
        cfg.pid, np.array(cfg.thrusters.configuration), cfg.thrusters.diameter_m, cfg.vessel.rho_kgpm3,
        cfg.plant.max_shaft_speed_rps,
    )


def _robust(cfg, dt_s: float) -> Controller:
    allocator = recovery_allocator = None
    if cfg.robust.constrained_allocation:
        from autopilot.allocation import ConstrainedAllocator

        configuration = np.array(cfg.thrusters.configuration)
        allocator = ConstrainedAllocator(configuration, dof_weights=(1.0, 1.0, cfg.robust.allocation_yaw_weight))
        if cfg.robust.heading_recovery_rad > 0.0:
            recovery_allocator = ConstrainedAllocator(
                configuration, dof_weights=(1.0, 1.0, cfg.robust.heading_recovery_yaw_weight))
    return RobustAdaptiveController(
        cfg.robust, VesselModel.from_config(cfg.vessel), np.array(cfg.thrusters.configuration),
        cfg.thrusters.diameter_m, cfg.vessel.rho_kgpm3, cfg.plant.max_shaft_speed_rps, allocator=allocator,
        recovery_allocator=recovery_allocator,
    )


CONTROLLERS: dict[str, Callable[[object, float], Controller]] = {"adaptive": _adaptive, "pid": _pid, "robust": _robust}


def make_controller(cfg, dt_s: float) -> Controller:
    """The controller `cfg.controller.type` names, built for a loop period of dt_s."""
    return CONTROLLERS[cfg.controller.type](cfg, dt_s)


__all__ = ["CONTROLLERS", "ControlOutput", "Controller", "make_controller"]
