"""A robust variant of the adaptive controller: the paper's Corollary 1 made to survive real
thrusters (docs/robust_controller.md has the reasoning and the evidence).

    V_d    = R^T eta_d_dot + [e_x / T_la, e_y / T_la, e_psi / T_psi]   body-frame errors; look-
                                                               aheads, not the loop period
    e_s    = V_d - V
    tau    = lowpass_Tf( M (K e_s + dV_ff/dt) + C(V) V + D(V) V ) - M R^T b
                                                               K = diag(k_v, k_v, k_psi); T_f one
                                                               for surge and sway, a shorter one
                                                               for yaw; b: the estimator's bias
                                                               acceleration (integral action),
                                                               beyond capacity tracked only with
                                                               a time constant (back-calculation)
    f      = constrained allocation of tau within the thrust the thrusters have (null space of T),
             the heading first when the demand is beyond them
    n      = g'^-1(f, V_a): the known open-water curve T = K_T(J) rho D^4 |n| n, with the
             paper's (wrong) K_T0 and J = (1 - w) V_a / (|n| D), inverted; a+ (ahead) and
             a- (astern) per thruster scale it: the learned part of eq. (48)
    a_dot  = gamma (dn/da) (T^+ M e_s) / n_ref                  eq. (33)'s corrected update, frozen
                                                               while a thruster is at a limit,
                                                               beyond capacity and without a bias
                                                               estimate, boxed
The commanded acceleration handed to the estimator carries its own 1-sigma error, a share of
the thrust acceleration: the map is only so good, and the estimator must not take true fixes
for glitches when the thrusters are weaker than believed.
Heading-free station keeping (weathervaning) turns the line of the main propellers, bow or
stern, towards the force the vessel has to make, so the main propellers hold it against the
current instead of the weak tunnel thrusters.
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.allocation import PseudoInverseAllocator
from autopilot.controllers.base import ControlOutput
from autopilot.messages import NavState, Reference
from autopilot.model import VesselModel, wrap_angle


class KnownThrusterMap:
    """The controller's model of its thrusters: T = (g / a^2) k(J) |n| n ahead and
    -(g / a^2) k(J) n^2 astern, where g = K_T0,nominal rho D^4 and k(J) = clip(1 - J/J0, 0, 1)
    is the straight-line open-water curve, J = (1 - w) V_a / (|n| D), V_a the speed of the water
    into the propeller along its thrust direction. a (one ahead, one astern, per thruster) is
    the learned correction, in true shaft speed per shaft speed the nominal map would give.

    With u0 = (1 - w) V_a / (D J0) (rev/s; positive when the inflow unloads the blade),
    T = (g / a^2) (|n|^2 - u0 |n|) for |n| >= u0 and no thrust below: the inverse is
    |n| = (u0 + sqrt(u0^2 + 4 a^2 |T| / g)) / 2 (with u0 <= 0 clipped to 0: K_T is not
    taken to rise above K_T0 with the flow against the blade). J0 = inf is a constant K_T.
    """

    def __init__(self, gain_n_per_rps2, diameter_m, zero_advance_ratio: float, wake_fraction: float):
        self.gain = np.asarray(gain_n_per_rps2, dtype=float)
        diameter = np.asarray(diameter_m, dtype=float)
        self.speed_to_rps = ((1.0 - wake_fraction) / (diameter * zero_advance_ratio)
                             if math.isfinite(zero_advance_ratio) else np.zeros_like(diameter))
        # Per-thruster loops over a few floats beat numpy's per-call overhead (same IEEE
        # operations in the same order, so the same results bit for bit).
        self._gain = self.gain.tolist()

    def unloading_rps(self, axial_mps: np.ndarray) -> np.ndarray:
        """u0 per thruster for ahead thrust; astern it is -u0 (the inflow loads the blade)."""
        return self.speed_to_rps * axial_mps

    def limits(self, unloading_rps, gain_forward, gain_reverse, max_rps: float) -> tuple[np.ndarray, np.ndarray]:
        """The thrust (lower, upper) each thruster has at +-max_rps, by this map."""
        lower, upper = self.limit_lists(_floats(unloading_rps), _floats(gain_forward), _floats(gain_reverse), max_rps)
        return np.array(lower), np.array(upper)

    def limit_lists(self, unloading_rps: list, gain_forward: list, gain_reverse: list,
                    max_rps: float) -> tuple[list, list]:
        n2 = max_rps * max_rps
        lower, upper = [], []
        # `0.0 if k < 0.0 else k` is max(k, 0.0) to the bit (NaN and -0.0 included), without the call.
        for g, u0, a_f, a_r in zip(self._gain, unloading_rps, gain_forward, gain_reverse):
            k = 1.0 - u0 / max_rps
            k = 0.0 if k < 0.0 else k
            upper.append(g / (a_f * a_f) * n2 * (1.0 if k > 1.0 else k))
            k = 1.0 + u0 / max_rps
            k = 0.0 if k < 0.0 else k
            lower.append(-g / (a_r * a_r) * n2 * (1.0 if k > 1.0 else k))
        return lower, upper

    def shaft_speed(self, thrust_n, unloading_rps, gain_forward, gain_reverse) -> tuple[np.ndarray, np.ndarray]:
        """Shaft speeds for the thrusts, and dn/da: how much more shaft speed a larger learned
        gain gives (>= 0 ahead; <= 0 astern, where a larger gain means more reverse speed)."""
        speed, slope = self.shaft_speed_lists(_floats(thrust_n), _floats(unloading_rps), _floats(gain_forward),
                                              _floats(gain_reverse))
        return np.array(speed), np.array(slope)

    def shaft_speed_lists(self, thrust_n: list, unloading_rps: list, gain_forward: list,
                          gain_reverse: list) -> tuple[list, list]:
        speeds, slopes = [], []
        for f, g, u0, a_f, a_r in zip(thrust_n, self._gain, unloading_rps, gain_forward, gain_reverse):
            if f > 0.0:
                a, u, sign = a_f, (0.0 if u0 < 0.0 else u0), 1
            else:
                a, u, sign = a_r, (0.0 if -u0 < 0.0 else -u0), -(f < 0.0)
            q = abs(f) * a * a / g  # |n|^2 - u0 |n|
            root = math.sqrt(u * u + 4.0 * q)
            speed = 0.5 * (u + root) if f != 0.0 else 0.0
            slope = 2.0 * q / (a * root) if root > 0.0 else 0.0
            speeds.append(sign * speed)
            slopes.append(sign * slope)
        return speeds, slopes


def _floats(values) -> list:
    return np.asarray(values, dtype=float).tolist()


def _rows(matrix) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(row) for row in np.asarray(matrix, dtype=float).tolist())


def _mv3(m, x: float, y: float, z: float) -> tuple[float, float, float]:
    """A 3x3 matrix (rows of floats) times [x, y, z]."""
    (a, b, c), (d, e, f), (g, h, i) = m
    return a * x + b * y + c * z, d * x + e * y + f * z, g * x + h * y + i * z


class RobustAdaptiveController:
    """The force law, the allocation and the learned map of the module doc, in plain floats:
    the operands are 3- and 4-vectors, and numpy's per-call overhead was most of a step (45 us
    with numpy, 18 us in floats, on the circle's recorded inputs). The results are the same to
    rounding: numpy's matrix products round a few ulp differently. The arrays it returns and
    exposes are built at the edges."""

    def __init__(self, params, model: VesselModel, configuration: np.ndarray, diameter_m, rho_kgpm3: float,
                 limit_rps: float, allocator=None, recovery_allocator=None):
        self.model = model
        self.mass = model.mass_matrix()
        self.mass_inv = np.linalg.inv(self.mass)
        self.configuration = np.asarray(configuration, dtype=float)
        self.pinv = PseudoInverseAllocator(self.configuration).pinv
        self.allocator = allocator
        self.recovery_allocator = recovery_allocator  # neutral yaw weight: while the heading is recovered
        self.gain_nominal = np.asarray(params.k_t_nominal) * rho_kgpm3 * np.asarray(diameter_m, dtype=float) ** 4
        self.thruster_map = KnownThrusterMap(self.gain_nominal, diameter_m, params.kt_zero_advance_ratio,
                                             params.wake_fraction)
        self.limit_rps = float(limit_rps)
        self._mass_rows, self._mass_inv_rows = _rows(self.mass), _rows(self.mass_inv)
        self._pinv_rows = _rows(self.pinv)
        # Per thruster: the map's inflow factor and its column of T (u0 = factor * column . nu).
        self._unloading_cols = tuple((k, *col) for k, col in
                                     zip(np.broadcast_to(self.thruster_map.speed_to_rps,
                                                         self.configuration.shape[1]).tolist(),
                                         self.configuration.T.tolist()))
        self._set_gains(params)
        self.reset()

    def _set_gains(self, params) -> None:
        self.p = params
        self.k_v = np.array([params.k_v, params.k_v, params.heading_k_v])
        self.filter_s = np.array([params.force_filter_s, params.force_filter_s, params.moment_filter_s])
        self._k_v, self._filter_s = self.k_v.tolist(), self.filter_s.tolist()

    def update_params(self, cfg) -> None:
        """New gains between ticks (PX4's updateParams()); the learned thruster gains and the
        filter states are kept. The thruster map and the allocator are fixed when it is built."""
        self._set_gains(cfg.robust)

    def params_in_use(self) -> dict:
        return {"robust.lookahead_s": self.p.lookahead_s, "robust.k_v": float(self.k_v[0]),
                "robust.force_filter_s": float(self.filter_s[0]), "robust.gamma": self.p.gamma}

    def reset(self) -> None:
        m = self.configuration.shape[1]
        self._gain_forward = [1.0] * m  # a+ : true n per nominal n, ahead
        self._gain_reverse = [1.0] * m  # a- : the same astern
        self._tau_filtered: list | None = None
        self.previous_v_ff: tuple[float, float, float] | None = None
        self.weathervane_psi: float | None = None
        self.weathervane_force: tuple[float, float] | None = None  # local frame, N
        self.demand_beyond_capacity = False
        self.recovering_heading = False  # the commander says and counts the episodes
        self.held_bias_ned: tuple[float, float, float] | None = None  # the bias the force law uses

    # The learned state, as arrays for whoever reads it (copies: the step keeps floats).
    @property
    def gain_forward(self) -> np.ndarray:
        return np.array(self._gain_forward)

    @property
    def gain_reverse(self) -> np.ndarray:
        return np.array(self._gain_reverse)

    @property
    def tau_filtered(self) -> np.ndarray | None:
        """The filtered force demand [X N, Y N, N N m] before the bias; None before a step."""
        return None if self._tau_filtered is None else np.array(self._tau_filtered)

    @tau_filtered.setter
    def tau_filtered(self, value) -> None:
        self._tau_filtered = None if value is None else _floats(value)

    def _heading_reference(self, ref: Reference, psi: float, force_body, dt_s: float) -> float:
        if not ref.heading_free:
            self.weathervane_psi = self.weathervane_force = None
            return float(ref.eta_d[2])
        if self.weathervane_psi is None:
            self.weathervane_psi = psi
        if force_body is not None:
            c, s = math.cos(psi), math.sin(psi)
            fx, fy = force_body[0], force_body[1]
            fn, fe = c * fx - s * fy, s * fx + c * fy  # demanded force, local frame
            # Only the steady part says where the weather comes from; position corrections swing.
            if self.weathervane_force is None:
                self.weathervane_force = (fn, fe)
            alpha = dt_s / (self.p.weathervane_filter_s + dt_s)
            wn, we = self.weathervane_force
            self.weathervane_force = fn, fe = wn + alpha * (fn - wn), we + alpha * (fe - we)
            if math.hypot(fn, fe) > self.p.weathervane_min_force_n:
                step = wrap_angle(math.atan2(fe, fn) - self.weathervane_psi)
                if self.p.weathervane_either_end and abs(step) > 0.5 * math.pi:
                    step = wrap_angle(step + math.pi)  # the stern is nearer: push astern
                # Proportional, then rate-limited: the force direction reaches this heading only
                # through the filter, and an integrator behind a lag T_f is damped (zeta = 0.71)
                # with gain 0.5 / T_f; at the rate limit alone (bang-bang) it limit-cycled.
                filter_s = self.p.weathervane_filter_s
                if filter_s > 0.0:
                    step *= min(1.0, 0.5 * dt_s / filter_s)
                limit = self.p.weathervane_rate_radps * dt_s
                self.weathervane_psi = wrap_angle(self.weathervane_psi + max(-limit, min(limit, step)))
        return self.weathervane_psi

    def step(self, nav: NavState, ref: Reference, dt_s: float) -> ControlOutput:
        p = self.p
        x, y, psi = nav.eta.tolist()
        u, v, r = nav.nu.tolist()
        c, s = math.cos(psi), math.sin(psi)
        bias_force = None
        if p.bias_feedforward and nav.accel_bias_ned is not None:
            bx, by, bpsi = self._integral_action(nav.accel_bias_ned, dt_s)
            bias_force = _mv3(self._mass_rows, c * bx + s * by, -s * bx + c * by, bpsi)
        tau_f = self._tau_filtered
        weather = None  # the force (body frame) the weathervane turns to: the steady part of the demand
        if ref.heading_free and tau_f is not None:
            weather = tau_f if bias_force is None else [f - b for f, b in zip(tau_f, bias_force)]
        psi_d = self._heading_reference(ref, psi, weather, dt_s)
        x_d, y_d, _ = ref.eta_d.tolist()
        dx, dy = x_d - x, y_d - y
        dpsi = wrap_angle(psi_d - psi)
        xd, yd, rd = ref.eta_d_dot.tolist()
        vf_u, vf_v = c * xd + s * yd, -s * xd + c * yd
        e_u = (vf_u + (c * dx + s * dy) / p.lookahead_s) - u
        e_v = (vf_v + (-s * dx + c * dy) / p.lookahead_s) - v
        # The heading has the thrusters first (allocation_yaw_weight), which holds it while they
        # can. An error beyond heading_recovery_rad says they could not: at speed and drift the
        # hull's own yaw moment (the Munk moment) exceeded theirs, and with every thruster on the
        # heading none was left to brake with, so a heavy hull on weak thrusters ran away
        # (docs/robust_controller.md). Then stop first, with a neutral yaw weight, until it is back.
        limit = p.heading_recovery_rad
        if limit > 0.0:
            if abs(dpsi) > limit:
                self.recovering_heading = True
            elif abs(dpsi) < 0.5 * limit:
                self.recovering_heading = False
        if self.recovering_heading:
            e_u, e_v = -u, -v
        e_r = (rd + dpsi / p.heading_lookahead_s) - r
        previous = self.previous_v_ff
        if previous is None:
            af_u = af_v = af_r = 0.0
        else:
            af_u, af_v, af_r = (vf_u - previous[0]) / dt_s, (vf_v - previous[1]) / dt_s, (rd - previous[2]) / dt_s
        self.previous_v_ff = (vf_u, vf_v, rd)
        h_x, h_y, h_n = self.model.hydro_force_xyn(u, v, r)
        k_u, k_v, k_r = self._k_v
        m_x, m_y, m_n = _mv3(self._mass_rows, k_u * e_u + af_u, k_v * e_v + af_v, k_r * e_r + af_r)
        raw = (m_x + h_x, m_y + h_y, m_n + h_n)
        if tau_f is None:
            tau_f = list(raw)
        else:
            tau_f = [f + dt_s / (t_f + dt_s) * (w - f) for f, t_f, w in zip(tau_f, self._filter_s, raw)]
        self._tau_filtered = tau_f
        # The bias is already a slow estimate: it is compensated after the filter, not through it.
        tau = tau_f if bias_force is None else [f - b for f, b in zip(tau_f, bias_force)]

        unloading = [k * (a * u + b * v + t * r) for k, a, b, t in self._unloading_cols]
        gain_forward, gain_reverse = self._gain_forward, self._gain_reverse
        thrust, achieved, at_limit = self._allocate(tau, unloading, gain_forward, gain_reverse)
        n_cmd, slope = self.thruster_map.shaft_speed_lists(thrust, unloading, gain_forward, gain_reverse)
        limit = self.limit_rps
        # A thruster the allocator has put at its limit is as saturated as a clipped one: its
        # gain must not learn from an error it cannot act on (anti-windup).
        saturated = [abs(n) > limit or held for n, held in zip(n_cmd, at_limit)]
        n_rps = [limit if n > limit else (-limit if n < -limit else n) for n in n_cmd]  # (limit > 0)

        d_x, d_y, d_n = _mv3(self._mass_rows, e_u, e_v, e_r)
        # Beyond capacity the error says nothing about the map: every thruster gives what the
        # allocation asked and the vessel still falls short. Without the bias (integral action)
        # a standing force leaves a standing error that the gains would integrate as if it were
        # thrust error: on the ideal river they wound up until the loop went unstable at speed.
        if not self.demand_beyond_capacity and bias_force is not None:
            rate = p.gamma * dt_s / p.n_ref_rps
            g_min, g_max = p.gain_min, p.gain_max
            for i, (clipped, d_n_da, (a, b, k)) in enumerate(zip(saturated, slope, self._pinv_rows)):
                if clipped:
                    continue
                drive = a * d_x + b * d_y + k * d_n  # T^+ M e_s
                gains = gain_forward if d_n_da > 0.0 else gain_reverse
                g = gains[i] + rate * d_n_da * drive
                g = g_min if g < g_min else g  # min(max(g, g_min), g_max) to the bit
                gains[i] = g_max if g > g_max else g

        # What the vessel is being asked to accelerate by, for an estimator that uses it.
        f_x, f_y, f_n = achieved
        a_bx, a_by, a_bn = _mv3(self._mass_inv_rows, f_x - h_x, f_y - h_y, f_n - h_n)
        a_x, a_y = a_bx - r * v, a_by + r * u
        accel_ned = np.array([c * a_x - s * a_y, s * a_x + c * a_y, a_bn])
        return ControlOutput(n_rps=np.array(n_rps), tau_n=np.array(tau), thrust_n=np.array(thrust),
                             saturated=np.array(saturated), accel_cmd_ned=accel_ned,
                             beyond_capacity=self.demand_beyond_capacity,
                             accel_cmd_std_ned=self._thrust_accel_std(achieved, c, s),
                             recovering_heading=self.recovering_heading)

    def _thrust_accel_std(self, achieved, c: float, s: float) -> np.ndarray | None:
        """1 sigma of the commanded acceleration: the thrust part is only as good as the map.
        Unmodelled, a thrust error that varies faster than the bias can follow (thrust x0.7
        against the paper's K_T is a factor of 2, reverse x0.3 of 7) drove the heading and
        position estimates more than 5 sigma off the fixes: the innovation gates then rejected
        true samples, reset the filter and its bias with it, and the vessel was lost."""
        rel = self.p.thrust_uncertainty
        if rel == 0.0:
            return None
        t_x, t_y, t_psi = _mv3(self._mass_inv_rows, *achieved)  # body frame, m/s^2 and rad/s^2
        return np.array([rel * abs(c * t_x - s * t_y), rel * abs(s * t_x + c * t_y), rel * abs(t_psi)])

    def _integral_action(self, accel_bias_ned, dt_s: float) -> tuple[float, float, float]:
        """The bias acceleration the force law compensates: the estimator's, except while the
        last demand was beyond capacity. There the estimator's bias takes up the shortfall of
        thrusters at their limits (the believed thrust is what the allocation asked, the vessel
        gets less), and compensating it at once asks still more of thrusters that have no more:
        integrator windup. Back-calculation: beyond capacity the compensated bias only tracks
        the estimate with the time constant robust.anti_windup_s (inf: held); within capacity
        it is the estimate again."""
        bias = (float(accel_bias_ned[0]), float(accel_bias_ned[1]), float(accel_bias_ned[2]))
        held, tracking_s = self.held_bias_ned, self.p.anti_windup_s
        if tracking_s > 0.0 and self.demand_beyond_capacity and held is not None:
            if math.isinf(tracking_s):
                return held
            alpha = dt_s / (tracking_s + dt_s)
            held = tuple(h + alpha * (b - h) for h, b in zip(held, bias))
        else:
            held = bias
        self.held_bias_ned = held
        return held

    def _allocate(self, tau: list, unloading_rps: list, gain_forward: list,
                  gain_reverse: list) -> tuple[list, list, list]:
        """Thrust per thruster, the force it gives, and which thrusters sit at a limit."""
        if self.allocator is None:
            self.demand_beyond_capacity = False
            t0, t1, t2 = tau
            return [a * t0 + b * t1 + k * t2 for a, b, k in self._pinv_rows], list(tau), [False] * len(self._pinv_rows)
        # The thrust each thruster has at its shaft-speed limit, by the map learned so far.
        lower, upper = self.thruster_map.limit_lists(unloading_rps, gain_forward, gain_reverse, self.limit_rps)
        allocator = self.recovery_allocator if self.recovering_heading and self.recovery_allocator else self.allocator
        thrust, achieved, feasible = allocator.allocate_floats(tau, lower, upper)
        self.demand_beyond_capacity = not feasible
        at_limit = [f >= hi * (1.0 - 1e-9) or f <= lo * (1.0 - 1e-9) for f, lo, hi in zip(thrust, lower, upper)]
        return thrust, achieved, at_limit
