"""A robust variant of the adaptive controller: the paper's Corollary 1 made to survive real
thrusters (docs/robust_controller.md has the reasoning and the evidence).

    V_d    = R^T (eta_d_dot + (eta_d - eta) / T_la)            look-ahead T_la, not the loop period
    e_s    = V_d - V
    tau    = lowpass_Tf( M (k_v e_s + dV_ff/dt) + C(V) V + D(V) V )
    f      = constrained allocation of tau within the thrust the thrusters have (null space of T)
    n_nom  = sign(f) sqrt(|f| / (K_T,nom rho D^4))             the known part g'^-1 of eq. (48)
    n      = a+ . max(n_nom, 0) - a- . max(-n_nom, 0)         the learned part: forward and
                                                               reverse gains per thruster
    a_dot  = gamma [n_nom+, -n_nom-] (T^+ M e_s) / n_ref        eq. (33)'s corrected update, frozen
                                                               while a thruster is clipped, boxed
Heading-free station keeping (weathervaning) turns the bow towards the force the vessel has to
make, so the main propellers hold it against the current instead of the weak tunnel thrusters.
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.allocation import PseudoInverseAllocator
from autopilot.controllers.base import ControlOutput
from autopilot.messages import NavState, Reference
from autopilot.model import VesselModel, wrap_angle


class RobustAdaptiveController:
    def __init__(self, params, model: VesselModel, configuration: np.ndarray, diameter_m, rho_kgpm3: float,
                 limit_rps: float, allocator=None):
        self.p = params
        self.model = model
        self.mass = model.mass_matrix()
        self.mass_inv = np.linalg.inv(self.mass)
        self.configuration = np.asarray(configuration, dtype=float)
        self.pinv = PseudoInverseAllocator(self.configuration).pinv
        self.allocator = allocator
        self.gain_nominal = np.asarray(params.k_t_nominal) * rho_kgpm3 * np.asarray(diameter_m, dtype=float) ** 4
        self.limit_rps = float(limit_rps)
        self.reset()

    def reset(self) -> None:
        m = self.configuration.shape[1]
        self.gain_forward = np.ones(m)  # a+ : true n per nominal n, forward
        self.gain_reverse = np.ones(m)  # a- : the same in reverse
        self.tau_filtered: np.ndarray | None = None
        self.previous_v_ff: np.ndarray | None = None
        self.weathervane_psi: float | None = None
        self.weathervane_force: np.ndarray | None = None
        self.demand_beyond_capacity = False

    def _heading_reference(self, ref: Reference, psi: float, dt_s: float) -> float:
        if not ref.heading_free:
            self.weathervane_psi = self.weathervane_force = None
            return float(ref.eta_d[2])
        if self.weathervane_psi is None:
            self.weathervane_psi = psi
        if self.tau_filtered is not None:
            c, s = math.cos(psi), math.sin(psi)
            fx, fy = self.tau_filtered[0], self.tau_filtered[1]
            force_ned = np.array([c * fx - s * fy, s * fx + c * fy])  # demanded force, local frame
            # Only the steady part says where the weather comes from; position corrections swing.
            if self.weathervane_force is None:
                self.weathervane_force = force_ned
            alpha = dt_s / (self.p.weathervane_filter_s + dt_s)
            self.weathervane_force = self.weathervane_force + alpha * (force_ned - self.weathervane_force)
            fn, fe = self.weathervane_force
            if math.hypot(fn, fe) > self.p.weathervane_min_force_n:
                step = wrap_angle(math.atan2(fe, fn) - self.weathervane_psi)
                limit = self.p.weathervane_rate_radps * dt_s
                self.weathervane_psi = wrap_angle(self.weathervane_psi + max(-limit, min(limit, step)))
        return self.weathervane_psi

    def step(self, nav: NavState, ref: Reference, dt_s: float) -> ControlOutput:
        p = self.p
        eta, nu = nav.eta, nav.nu
        psi = float(eta[2])
        psi_d = self._heading_reference(ref, psi, dt_s)
        c, s = math.cos(psi), math.sin(psi)
        dx, dy = float(ref.eta_d[0] - eta[0]), float(ref.eta_d[1] - eta[1])
        dpsi = wrap_angle(psi_d - psi)
        xd, yd, rd = (float(v) for v in ref.eta_d_dot)
        v_ff = np.array([c * xd + s * yd, -s * xd + c * yd, rd])
        v_d = v_ff + np.array([c * dx + s * dy, -s * dx + c * dy, dpsi]) / p.lookahead_s
        e_s = v_d - nu
        a_ff = np.zeros(3) if self.previous_v_ff is None else (v_ff - self.previous_v_ff) / dt_s
        self.previous_v_ff = v_ff
        hydro = self.model.hydro_force(nu)
        tau_raw = self.mass @ (p.k_v * e_s + a_ff) + hydro
        if self.tau_filtered is None:
            self.tau_filtered = tau_raw
        else:
            self.tau_filtered = self.tau_filtered + (dt_s / (p.force_filter_s + dt_s)) * (tau_raw - self.tau_filtered)
        tau = self.tau_filtered

        thrust, achieved, at_limit = self._allocate(tau)
        n_nom = np.sign(thrust) * np.sqrt(np.abs(thrust) / self.gain_nominal)
        n_plus, n_minus = np.maximum(n_nom, 0.0), np.maximum(-n_nom, 0.0)
        n_cmd = self.gain_forward * n_plus - self.gain_reverse * n_minus
        # A thruster the allocator has put at its limit is as saturated as a clipped one: its
        # gain must not learn from an error it cannot act on (anti-windup).
        saturated = (np.abs(n_cmd) > self.limit_rps) | at_limit
        n_rps = np.clip(n_cmd, -self.limit_rps, self.limit_rps)

        drive = self.pinv @ (self.mass @ e_s)
        learning = ~saturated
        rate = p.gamma * dt_s / p.n_ref_rps
        self.gain_forward = np.where(learning, self.gain_forward + rate * n_plus * drive, self.gain_forward)
        self.gain_reverse = np.where(learning, self.gain_reverse - rate * n_minus * drive, self.gain_reverse)
        np.clip(self.gain_forward, p.gain_min, p.gain_max, out=self.gain_forward)
        np.clip(self.gain_reverse, p.gain_min, p.gain_max, out=self.gain_reverse)

        # What the vessel is being asked to accelerate by, for an estimator that uses it.
        a_body = self.mass_inv @ (achieved - hydro)
        u, v, r = (float(x) for x in nu)
        a_x, a_y = a_body[0] - r * v, a_body[1] + r * u
        accel_ned = np.array([c * a_x - s * a_y, s * a_x + c * a_y, a_body[2]])
        return ControlOutput(n_rps=n_rps, tau_n=tau, thrust_n=thrust, saturated=saturated, accel_cmd_ned=accel_ned)

    def _allocate(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Thrust per thruster, the force it gives, and which thrusters sit at a limit."""
        if self.allocator is None:
            self.demand_beyond_capacity = False
            return self.pinv @ tau, tau, np.zeros(self.configuration.shape[1], dtype=bool)
        # The thrust each thruster has at its shaft-speed limit, by the map learned so far.
        upper = self.gain_nominal / self.gain_forward**2 * self.limit_rps**2
        lower = -self.gain_nominal / self.gain_reverse**2 * self.limit_rps**2
        allocation = self.allocator.allocate(tau, lower, upper)
        self.demand_beyond_capacity = not allocation.feasible
        thrust = allocation.thrust_n
        at_limit = (thrust >= upper * (1.0 - 1e-9)) | (thrust <= lower * (1.0 - 1e-9))
        return thrust, allocation.achieved_tau, at_limit
