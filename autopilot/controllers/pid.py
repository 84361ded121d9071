"""The paper's baseline: MIMO nonlinear PID with acceleration feedback (eqs. 73-74, Fossen 2011).

    tau     = -K_m nu_dot + R(psi)^T tau_PID
    tau_PID = K_p (eta_d - eta) - K_d eta_dot + K_i integral(eta_d - eta)

The printed eq. (74) puts a minus sign on the proportional term of (eta_d - eta), which pushes
the vessel away from its reference; Fossen's form, used here, has -K_p (eta - eta_d). The force is
allocated with eq. (17) and turned into shaft speeds with the paper's *wrong* thrust coefficients
(0.12 / 0.1 against the true 0.08 / 0.07): the point of the comparison is a controller that does
not know its propellers.
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.allocation import PseudoInverseAllocator, saturate, thrust_to_shaft_speed
from autopilot.controllers.base import ControlOutput
from autopilot.messages import NavState, Reference
from autopilot.model import wrap_angle


class PIDController:
    def __init__(self, params, configuration: np.ndarray, diameter_m, rho_kgpm3: float, limit_rps: float):
        self._set_gains(params)
        self.allocator = PseudoInverseAllocator(configuration)
        self.gain = np.array(params.k_t_assumed) * rho_kgpm3 * np.asarray(diameter_m, dtype=float) ** 4
        self.limit_rps = float(limit_rps)
        self.reset()

    def _set_gains(self, params) -> None:
        self.k_p, self.k_d, self.k_i, self.k_m = (float(params.k_p), float(params.k_d), float(params.k_i), float(params.k_m))

    def update_params(self, cfg) -> None:
        """New gains between ticks (PX4's updateParams()); the integral is kept."""
        self._set_gains(cfg.pid)

    def params_in_use(self) -> dict:
        return {"pid.k_p": self.k_p, "pid.k_d": self.k_d, "pid.k_i": self.k_i, "pid.k_m": self.k_m}

    def reset(self) -> None:
        self.integral = np.zeros(3)
        self.previous_nu: np.ndarray | None = None

    def step(self, nav: NavState, ref: Reference, dt_s: float) -> ControlOutput:
        eta, nu = nav.eta, nav.nu
        psi = float(eta[2])
        error = np.array([ref.eta_d[0] - eta[0], ref.eta_d[1] - eta[1], wrap_angle(float(ref.eta_d[2]) - psi)])
        self.integral += error * dt_s
        c, s = math.cos(psi), math.sin(psi)
        eta_dot = np.array([c * nu[0] - s * nu[1], s * nu[0] + c * nu[1], nu[2]])
        nu_dot = np.zeros(3) if self.previous_nu is None else (nu - self.previous_nu) / dt_s
        self.previous_nu = nu.copy()
        tau_pid = self.k_p * error - self.k_d * eta_dot + self.k_i * self.integral
        tau_body = np.array([c * tau_pid[0] + s * tau_pid[1], -s * tau_pid[0] + c * tau_pid[1], tau_pid[2]])
        tau = tau_body - self.k_m * nu_dot
        thrust = self.allocator.allocate(tau)
        n_rps, saturated = saturate(thrust_to_shaft_speed(thrust, self.gain), self.limit_rps)
        return ControlOutput(n_rps=n_rps, tau_n=tau, thrust_n=thrust, saturated=saturated)
