"""The paper's adaptive neural-network controller (Algorithm 3, with Algorithm 2 switchable).

Per control step, with loop period dt (docs/interpretation.md explains every choice):
    V_d   = R(psi)^T (eta_d - eta) / Delta_t                      eq. (62), Delta_t = look-ahead
    e_s   = V_d - V                                               eq. (63)
    tau   = k e_s + C(V) V + D(V) V  [+ f_hat(V)]                 eq. (64) force form, (65)
    tau_d = T^+ tau                                               eq. (17)
    n_i   = w_i . psi(c * tau_d,i)          each actuator's own network, eq. (66)
    W    += dt * (s Gamma psi diag(T^+ e_s) - mu Gamma W)         eq. (67), s = +1 corrected
The network has one hidden layer of N neurons per actuator with fixed input gains c_j (the paper
gives none; without distinct gains all N neurons are one) and the activation of eq. (70).
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.allocation import PseudoInverseAllocator, saturate
from autopilot.controllers.base import ControlOutput
from autopilot.messages import NavState, Reference
from autopilot.model import VesselModel, wrap_angle

UPDATE_SIGNS = {"corrected": 1.0, "printed": -1.0}

# Typical body speeds that scale the state network's inputs (m/s, m/s, rad/s).
_STATE_INPUT_SCALE = np.array([0.3, 0.1, 0.1])


def activation(z: np.ndarray, gain: float) -> np.ndarray:
    """Eq. (70): gain (1 - e^-z) / (1 + e^-z), which is gain tanh(z / 2) (no overflow)."""
    return gain * np.tanh(0.5 * z)


class AdaptiveNNController:
    def __init__(self, params, model: VesselModel, configuration: np.ndarray, limit_rps: float, dt_s: float):
        self.dt_s = dt_s
        self._set_gains(params)
        self.activation_gain = float(params.activation_gain)
        self.sign = UPDATE_SIGNS[params.update_sign]
        self.model = model
        self.allocator = PseudoInverseAllocator(configuration)
        self.limit_rps = float(limit_rps)
        neurons, actuators = int(params.neurons), self.allocator.configuration.shape[1]
        # Evenly spread input gains: small ones stay linear for large demands, large ones
        # resolve small demands; together they shape an odd, monotone map tau_d -> n.
        self.input_gain = float(params.input_scale_per_n) * np.arange(1, neurons + 1)[:, None] / neurons
        self.weights = np.zeros((neurons, actuators))
        # Work buffers for step(), so that a tick allocates no (N, m) arrays, and the input
        # gains laid out as (N, m): a contiguous operand broadcasts much faster than (N, 1).
        self._input_gain_nm = np.ascontiguousarray(np.broadcast_to(self.input_gain, self.weights.shape))
        self._psi_nn = np.empty_like(self.weights)
        self._dw = np.empty_like(self.weights)
        self._leak = np.empty_like(self.weights)
        self.state_network = None
        if params.state_uncertainty:
            self.state_network = StateUncertaintyNetwork(
                neurons, params.mu_f, params.gamma_f, self.activation_gain, self.sign, params.seed
            )

    def _set_gains(self, params) -> None:
        self.k, self.mu, self.gamma = float(params.k), float(params.mu), float(params.gamma)
        self.lookahead_s = float(params.lookahead_s) or self.dt_s

    def update_params(self, cfg) -> None:
        """New gains between ticks (PX4's updateParams()); the weights learned so far are kept.
        The network's shape (neurons, input gains, sign) is fixed when it is built."""
        self._set_gains(cfg.controller)

    def params_in_use(self) -> dict:
        return {"controller.k": self.k, "controller.mu": self.mu, "controller.gamma": self.gamma}

    def reset(self) -> None:
        self.weights[:] = 0.0
        if self.state_network is not None:
            self.state_network.reset()

    def step(self, nav: NavState, ref: Reference, dt_s: float) -> ControlOutput:
        # The 3-vectors are done in float scalars (numpy's per-call cost dwarfs 3 flops), the
        # (N, m) network in numpy into preallocated buffers. Every operation and its order is
        # the one the formulas above state, so results are bit for bit those of the plain
        # numpy expressions (elementwise float64 arithmetic is the same in both).
        x, y, psi = nav.eta.tolist()
        u, v, r = nav.nu.tolist()
        x_d, y_d, psi_d = ref.eta_d.tolist()
        dx, dy = x_d - x, y_d - y
        dpsi = wrap_angle(psi_d - psi)
        c, s = math.cos(psi), math.sin(psi)
        lookahead_s = self.lookahead_s
        e_u = (c * dx + s * dy) / lookahead_s - u           # eq. (62)-(63): e_s = V_d - V
        e_v = (-s * dx + c * dy) / lookahead_s - v
        e_r = dpsi / lookahead_s - r
        f_x, f_y, f_n = self.model.hydro_force_xyn(u, v, r)
        k = self.k
        e_s = np.array([e_u, e_v, e_r])
        tau = np.array([k * e_u + f_x, k * e_v + f_y, k * e_r + f_n])  # eq. (64)
        if self.state_network is not None:
            tau = tau + self.state_network.output(nav.nu)
        tau_d = self.allocator.allocate(tau)
        psi_nn = self._psi_nn                                # activation(input_gain * tau_d)
        np.multiply(self._input_gain_nm, tau_d, out=psi_nn)
        np.multiply(psi_nn, 0.5, out=psi_nn)
        np.tanh(psi_nn, out=psi_nn)
        np.multiply(psi_nn, self.activation_gain, out=psi_nn)
        n_cmd = np.einsum("ij,ij->j", self.weights, psi_nn)
        n_rps, saturated = saturate(n_cmd, self.limit_rps)

        drive = self.allocator.allocate(e_s)                 # eq. (67), in place:
        dw, leak = self._dw, self._leak                      # W += dt gamma (s psi drive - mu W)
        if self.sign == 1.0:                                 # (x * 1.0 is x exactly)
            np.multiply(psi_nn, drive, out=dw)
        else:
            np.multiply(psi_nn, self.sign, out=dw)
            np.multiply(dw, drive, out=dw)
        np.multiply(self.weights, self.mu, out=leak)
        np.subtract(dw, leak, out=dw)
        np.multiply(dw, dt_s * self.gamma, out=dw)
        self.weights += dw
        if self.state_network is not None:
            self.state_network.update(nav.nu, e_s, dt_s)
        return ControlOutput(n_rps=n_rps, tau_n=tau, thrust_n=tau_d, saturated=saturated)


class StateUncertaintyNetwork:
    """Algorithm 2's f_hat(x) = W_f^T psi(x) (eqs. 52, 56): a learned force for the model error.

    Its input is the body velocity (hydrodynamic uncertainty depends on how the hull moves, not
    where it is), through fixed random gains and biases drawn from `seed`.
    """

    def __init__(self, neurons: int, mu_f: float, gamma_f: float, activation_gain: float, sign: float, seed: int):
        rng = np.random.default_rng(seed)
        self.input_gain = rng.standard_normal((neurons, 3)) / _STATE_INPUT_SCALE
        self.bias = rng.uniform(-1.0, 1.0, neurons)
        self.mu_f, self.gamma_f, self.activation_gain, self.sign = float(mu_f), float(gamma_f), activation_gain, sign
        self.weights = np.zeros((neurons, 3))
        self._features = np.zeros(neurons)

    def reset(self) -> None:
        self.weights[:] = 0.0

    def output(self, nu: np.ndarray) -> np.ndarray:
        self._features = activation(self.input_gain @ nu + self.bias, self.activation_gain)
        return self._features @ self.weights

    def update(self, nu: np.ndarray, e_s: np.ndarray, dt_s: float) -> None:
        """Eq. (56)/(67) with the corrected sign; uses the features from this step's output()."""
        self.weights += (dt_s * self.gamma_f) * (
            self.sign * np.outer(self._features, e_s) - self.mu_f * self.weights
        )
