"""Autopilot configuration: every tunable parameter, declared once.

Each section is a frozen dataclass whose fields carry unit, range and a one-line meaning in
their metadata, so validation, ``to_toml`` and docs/configuration.md all come from the same
declaration; adding a key is adding a field. The defaults are Cybership II
(configs/cybership2.toml spells them out). Values are layered: defaults, a vessel file,
presets, then ``--set key=value`` overrides; every layer is validated, and errors name the
source and the dotted key.
"""
from __future__ import annotations

import difflib
import inspect
import json
import math
import os
import re
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

__all__ = ["Config", "ConfigError", "MavlinkParam", "ParamInfo", "get_value", "iter_params", "load_config",
           "mavlink_params", "param", "params_markdown", "to_toml", "with_values"]


class ConfigError(ValueError):
    """A configuration value, file or override is invalid; the message says where and why."""


def param(default: Any, unit: str = "", doc: str = "", *, gt: float | None = None,
          ge: float | None = None, lt: float | None = None, le: float | None = None,
          choices: tuple[str, ...] | None = None, length: int | None = None,
          per_thruster: bool = False, unique: bool = False, inf_ok: bool = False,
          mavlink: str = "", mavlink_values: tuple[str, ...] | None = None, restart: bool = False) -> Any:
    """A dataclass field with its metadata; bounds apply to each element of a list.

    mavlink: the MAVLink parameter name (at most 16 characters) when the ground link exposes the
    key; a choice travels as its index in mavlink_values (default: choices), so ArduPilot's
    numbering (MIS_DONE_BEHAVE 0 hold, 1 loiter) need not be the order the choices read best in.
    restart: a MAVLink parameter that is stored when set but takes effect at the next start (as
    ArduPilot's SYSID_THISMAV: a system id that changed mid-session would orphan every ground station).
    """
    if len(mavlink) > 16:
        raise ValueError(f"MAVLink parameter name {mavlink!r} is longer than 16 characters")
    return field(default=default, metadata={
        "mavlink": mavlink, "mavlink_values": mavlink_values or choices, "restart": restart,
        "unit": unit, "doc": doc, "choices": choices, "length": length,
        "min": ge if gt is None else gt, "min_exclusive": gt is not None,
        "max": le if lt is None else lt, "max_exclusive": lt is not None,
        # Lengths tied to len(thrusters.names) can only be checked once every layer is in.
        "per_thruster": per_thruster, "unique": unique,
        # inf is opt-in: in most places it would silently poison the simulation.
        "finite": not inf_ok})


@dataclass(frozen=True)
class VesselConfig:
    """Which vessel this is, and the nominal model known to the controller: Table 1 of Skjetne et al.
    (2004), Cybership II."""

    name: str = param("cybership2", "", "the vessel's name: with vessel.number it makes link.vessel_id, "
                      "mavlink.system_id and storage.state_dir unless those are set (docs/fleet.md)")
    number: int = param(1, "", "the vessel's number in its fleet, 1-255: its MAVLink system id unless "
                        "mavlink.system_id is set; vessel 1 keeps the single-vessel id (vessel.name) and "
                        "state folder, vessel n > 1 gets <name>-<n> and a subfolder of its own", ge=1, le=255)
    mass_kg: float = param(23.8, "kg", "rigid-body mass m", gt=0)
    x_g_m: float = param(0.046, "m", "longitudinal position of the centre of gravity x_g")
    i_z_kgm2: float = param(1.76, "kg m^2", "moment of inertia about the z axis I_z", gt=0)
    x_udot: float = param(-2.0, "kg", "X_udot, surge added mass")
    y_vdot: float = param(-10.0, "kg", "Y_vdot, sway added mass")
    y_rdot: float = param(0.0, "kg m", "Y_rdot, sway added mass due to yaw")
    n_vdot: float = param(0.0, "kg m", "N_vdot, yaw added inertia due to sway")
    n_rdot: float = param(-1.0, "kg m^2", "N_rdot, yaw added inertia (not in Table 1; "
                          "Skjetne et al. give about -1.0)")
    x_u: float = param(-0.722, "kg/s", "X_u, linear surge damping")
    y_v: float = param(-0.889, "kg/s", "Y_v, linear sway damping")
    y_r: float = param(-7.25, "kg m/s", "Y_r, linear sway damping due to yaw")
    n_v: float = param(0.0313, "kg m/s", "N_v, linear yaw damping due to sway")
    n_r: float = param(-1.9, "kg m^2/s", "N_r, linear yaw damping")
    x_uu: float = param(-1.327, "kg/m", "X_|u|u, quadratic surge damping")
    x_uuu: float = param(-5.866, "kg s/m^2", "X_uuu, cubic surge damping")
    y_vv: float = param(-36.472, "kg/m", "Y_|v|v")
    y_rv: float = param(-0.805, "kg", "Y_|r|v")
    y_vr: float = param(-0.845, "kg", "Y_|v|r")
    y_rr: float = param(-3.45, "kg m", "Y_|r|r")
    n_vv: float = param(3.956, "kg", "N_|v|v")
    n_rv: float = param(0.13, "kg m", "N_|r|v")
    n_vr: float = param(0.08, "kg m", "N_|v|r")
    n_rr: float = param(-0.75, "kg m^2", "N_|r|r")
    rho_kgpm3: float = param(1024.0, "kg/m^3", "water density", gt=0)


@dataclass(frozen=True)
class ThrustersConfig:
    """Thruster layout and nominal thrust coefficients."""

    names: tuple[str, ...] = param(("port", "starboard", "stern", "bow"), "",
                                   "thruster names, in the order of every per-thruster list",
                                   unique=True)
    configuration: tuple[tuple[float, ...], ...] = param(
        ((1.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 1.0), (-0.1, 0.1, 0.2, 0.5)), "",
        "thrust configuration matrix (eq. 69): surge, sway and yaw rows; the yaw row holds "
        "lever arms in m",
        length=3, per_thruster=True)
    diameter_m: tuple[float, ...] = param((0.08, 0.08, 0.05, 0.05), "m", "propeller diameters",
                                          gt=0, per_thruster=True)
    k_t: tuple[float, ...] = param((0.08, 0.08, 0.07, 0.07), "", "nominal thrust coefficients K_T",
                                   gt=0, per_thruster=True)


@dataclass(frozen=True)
class ControllerConfig:
    """Which controller runs, and the paper's adaptive neural-network controller (Algorithms 1 and 2)."""

    type: str = param("robust", "", "which controller runs: the paper's adaptive NN (Algorithm 1, "
                      "paper-faithful), its robust variant (docs/robust_controller.md: Corollary 1 made "
                      "to survive real thrusters), or the paper's PID baseline",
                      choices=("adaptive", "robust", "pid"))
    k: float = param(500.0, "", "gain K of the control law (eq. 64)", gt=0, le=1e4, mavlink="ANN_K")
    mu: float = param(0.1, "", "weight leakage mu (eq. 33)", ge=0, le=10, mavlink="ANN_MU")
    gamma: float = param(1.0, "", "learning rate: Gamma = gamma * I", gt=0, le=1000, mavlink="ANN_GAMMA")
    neurons: int = param(300, "", "number of neurons N", ge=1, le=10000)
    activation_gain: float = param(0.05, "", "amplitude of the activation function (eq. 70)", gt=0)
    update_sign: str = param("corrected", "", "sign of the weight update; the paper's printed "
                             "sign of eqs. 33/67 diverges", choices=("corrected", "printed"))
    lookahead_s: float = param(0.0, "s", "Delta-t of eq. 62; 0 means one loop period, as in "
                               "the paper", ge=0)
    input_scale_per_n: float = param(0.0025, "1/N", "largest fixed input-layer gain: neuron j "
                                     "sees c_j * tau_d with c_j = scale * j / N", gt=0)
    state_uncertainty: bool = param(False, "", "enable Algorithm 2's state-dependent "
                                    "uncertainty network (eqs. 52, 56, 65)")
    mu_f: float = param(0.1, "", "weight leakage of the uncertainty network", ge=0)
    gamma_f: float = param(1.0, "", "learning rate of the uncertainty network", gt=0)
    seed: int = param(1, "", "seed of the fixed input layer", ge=0)


@dataclass(frozen=True)
class RobustConfig:
    """The robust adaptive controller (docs/robust_controller.md): Corollary 1 made practical."""

    lookahead_s: float = param(4.0, "s", "look-ahead T_la: position error becomes a speed demand "
                               "error / T_la", ge=0.1, le=60, mavlink="RBST_LOOKAHEAD")
    k_v: float = param(1.0, "1/s", "speed-error gain: acceleration asked per m/s of error", ge=0.01, le=20,
                       mavlink="RBST_KV")
    heading_lookahead_s: float = param(1.5, "s", "look-ahead of the heading: heading error becomes "
                                       "a yaw-rate demand error / T_la,psi", gt=0)
    heading_k_v: float = param(2.0, "1/s", "yaw-rate error gain", gt=0)
    force_filter_s: float = param(2.0, "s", "time constant of the low-pass on the surge and sway "
                                  "force demand", ge=0, le=60, mavlink="RBST_FORCE_TC")
    moment_filter_s: float = param(0.6, "s", "time constant of the low-pass on the yaw moment "
                                   "demand", ge=0)
    gamma: float = param(0.002, "1/N/s", "learning rate of the thruster gain corrections", ge=0, le=100,
                         mavlink="RBST_GAMMA")
    n_ref_rps: float = param(10.0, "rps", "shaft speed that normalises the learning features", gt=0)
    gain_min: float = param(0.3, "", "smallest learned gain (true n per nominal n)", gt=0)
    gain_max: float = param(3.0, "", "largest learned gain", gt=0)
    k_t_nominal: tuple[float, ...] = param((0.12, 0.12, 0.1, 0.1), "", "the known part of the "
                                           "thruster map: the paper's (wrong) K_T", gt=0,
                                           per_thruster=True)
    constrained_allocation: bool = param(True, "", "allocate within thruster limits using the null "
                                         "space of T (else the pseudo-inverse, clipped)")
    allocation_yaw_weight: float = param(1.0e4, "1/m^2", "beyond capacity, the allocation weighs a "
                                         "yaw-moment error against a force error by this", gt=0)
    heading_recovery_rad: float = param(0.2, "rad", "a heading error beyond this is one the thrusters "
                                        "could not hold (at speed and drift the hull's own yaw moment can "
                                        "exceed theirs): the controller then asks for zero speed, allocating "
                                        "with heading_recovery_yaw_weight so that braking gets thrust, until "
                                        "the error is back under half of it (0: off)", ge=0, le=3.2)
    heading_recovery_yaw_weight: float = param(4.0, "1/m^2", "the allocation's yaw weight while the "
                                               "heading is recovered (4 prices a yaw error like the force "
                                               "error that causes it at the bow thruster's 0.5 m arm)", gt=0)
    kt_zero_advance_ratio: float = param(1.0, "", "the open-water curve the controller assumes: "
                                         "advance ratio J at which K_T falls to zero (inf = K_T constant)",
                                         gt=0, inf_ok=True)
    wake_fraction: float = param(0.1, "", "the wake fraction w the controller assumes in "
                                 "J = (1 - w) V_a / (|n| D)", ge=0, lt=1)
    bias_feedforward: bool = param(True, "", "subtract the estimator's bias force (kalman_input): "
                                   "integral action against current, stream force and thrust error")
    thrust_uncertainty: float = param(0.3, "", "1-sigma error of the thrust the known map and the learned "
                                      "gains give, as a fraction: the estimator widens its process noise "
                                      "by this share of the thrust acceleration, so thrusters weaker than "
                                      "believed move its bias, not its innovation gates (0: off)", ge=0, le=2)
    anti_windup_s: float = param(10.0, "s", "while the demand is beyond capacity, the bias the force law "
                                 "compensates tracks the estimator's only with this time constant "
                                 "(back-calculation; inf: held; 0: off, it is the estimate)", ge=0, inf_ok=True)
    weathervane_either_end: bool = param(True, "", "heading-free station keeping points the bow or "
                                         "the stern, whichever is nearer, along the demanded force")
    weathervane_min_force_n: float = param(0.05, "N", "heading-free station keeping turns "
                                           "only towards a demanded force larger than this", ge=0)
    weathervane_rate_radps: float = param(0.02, "rad/s", "how fast the weathervane heading may "
                                          "turn", gt=0)
    weathervane_filter_s: float = param(20.0, "s", "time constant of the low-pass on the force "
                                        "direction the bow turns to; the heading approaches it "
                                        "at 0.5 / this per second of the gap, within the rate limit", ge=0)


@dataclass(frozen=True)
class GovernorConfig:
    """Path-speed governor (autopilot/guidance/governor.py): beyond capacity the reference slows along its
    path instead of running away from the vessel."""

    enabled: bool = param(True, "", "slow the reference along its path while the allocation reports "
                          "the demand beyond the thrusters' capacity (off: the reference keeps its "
                          "schedule, as in the paper)")
    slow_down_s: float = param(20.0, "s", "time the path speed takes from full to a stop while the "
                               "demand stays beyond capacity", gt=0, le=600)
    recover_s: float = param(20.0, "s", "time the path speed takes from a stop back to full once the "
                             "demand is within capacity", gt=0, le=600)
    min_speed_ratio: float = param(0.0, "", "the slowest the governor lets the reference go, as a "
                                   "fraction of its scheduled speed", ge=0, le=1)


@dataclass(frozen=True)
class PidConfig:
    """Baseline nonlinear PID controller (eqs. 73-74)."""

    k_p: float = param(0.8, "", "proportional gain", ge=0, le=1000, mavlink="PID_KP")
    k_d: float = param(1.0, "", "derivative gain", ge=0, le=1000, mavlink="PID_KD")
    k_i: float = param(0.0, "", "integral gain", ge=0, le=1000, mavlink="PID_KI")
    k_m: float = param(4.0, "", "gain k_m of eqs. 73-74", ge=0, le=1000, mavlink="PID_KM")
    k_t_assumed: tuple[float, ...] = param((0.12, 0.12, 0.1, 0.1), "", "thrust coefficients the "
                                           "PID assumes (the paper's wrong values)",
                                           gt=0, per_thruster=True)


@dataclass(frozen=True)
class EstimatorConfig:
    """State estimator turning position and heading samples into pose and velocity."""

    type: str = param("auto", "", "the controller's own (kalman_input for robust, whose integral "
                      "action is the bias; kalman otherwise), Kalman filter, the same filter on "
                      "filterpy's general KalmanFilter (the slower reference), Kalman filter with the "
                      "commanded acceleration as input and a bias state, the filterpy reference of "
                      "kalman_input, or plain difference quotients",
                      choices=("auto", "kalman", "kalman_filterpy", "kalman_input", "kalman_input_filterpy",
                               "difference"))
    position_std_m: float = param(0.01, "m", "assumed position measurement noise", gt=0)
    heading_std_rad: float = param(0.005, "rad", "assumed heading measurement noise", gt=0)
    accel_std_mps2: float = param(0.2, "m/s^2", "process noise: linear acceleration", gt=0)
    yaw_accel_std_radps2: float = param(0.2, "rad/s^2", "process noise: yaw acceleration", gt=0)
    velocity_meas_std_mps: float = param(0.05, "m/s", "noise of the difference-quotient speed "
                                         "measurement", gt=0)
    bias_std_mps2: float = param(0.01, "m/s^2/sqrt(s)", "kalman_input: random walk of the bias "
                                 "acceleration", gt=0)
    yaw_bias_std_radps2: float = param(0.01, "rad/s^2/sqrt(s)", "kalman_input: random walk of the "
                                       "yaw bias", gt=0)
    gate_sigma: float = param(5.0, "", "innovation gate in standard deviations: a position or heading "
                              "sample further from the estimate than this is rejected (EKF2's default)",
                              ge=1, le=100)
    gate_floor_m: float = param(0.5, "m", "a position sample closer than this to the estimate is never "
                                "a glitch, however sure the filter is (its covariance is only as honest as "
                                "its tuning)", ge=0, le=100)
    gate_floor_rad: float = param(0.35, "rad", "a heading closer than this to the estimate is never a "
                                  "glitch", ge=0, le=3.2)
    glitch_reset_s: float = param(5.0, "s", "samples that have disagreed with the estimate for this "
                                  "long, with none accepted, are believed: the estimate is reset to them",
                                  gt=0, le=600)
    max_speed_mps: float = param(5.0, "m/s", "an estimate faster than this is inconsistent: it is "
                                 "reset to the last accepted samples", gt=0)
    max_yaw_rate_radps: float = param(3.0, "rad/s", "an estimated yaw rate beyond this is "
                                      "inconsistent: it is reset to the last accepted samples", gt=0)


@dataclass(frozen=True)
class LoopConfig:
    """Control loop timing."""

    rate_hz: float = param(100.0, "Hz", "control loop rate", gt=0, le=1000)
    sample_trigger_window: float = param(1.0, "periods", "the daemon starts a tick early, when a fresh "
                                         "position sample arrives at most this many loop periods before "
                                         "its deadline (PX4/ArduPilot run on the sample); 0: the fixed "
                                         "grid only. Experiments on the simulated clock keep the grid", ge=0, le=1)
    sample_gather_s: float = param(0.001, "s", "a triggered tick waits at most this long after the first "
                                   "sample for the other sensors due by their own interval (within the window); "
                                   "it starts as soon as they are in", ge=0, le=0.01)
    sample_phase_lock: bool = param(True, "", "when the samples keep arriving near the edge of the "
                                    "trigger window (waiting for it to open, or just after a deadline), "
                                    "move the loop's grid (at most half a window) to put them mid-window")


@dataclass(frozen=True)
class PlantConfig:
    """The simulator's truth, unknown to the controller."""

    mass_scale: float = param(1.0, "", "true mass and inertia / nominal", gt=0, le=10)
    damping_scale: float = param(1.0, "", "true damping / nominal", gt=0, le=10)
    thrust_scale: float = param(1.0, "", "true thrust / nominal", gt=0, le=10)
    reverse_ratio: float = param(1.0, "", "reverse thrust / forward thrust", ge=0, le=2)
    motor_time_constant_s: float = param(0.0, "s", "first-order shaft-speed lag; 0 = none", ge=0)
    max_shaft_speed_rps: float = param(math.inf, "rps", "shaft-speed limit; the one plant key the "
                                       "controllers also read: a rated speed is a datasheet fact "
                                       "(on the vessel, set it to the thrusters' rating)", gt=0, inf_ok=True)
    kt_zero_advance_ratio: float = param(math.inf, "", "advance ratio J at which K_T has fallen "
                                         "to zero; inf = K_T constant", gt=0, inf_ok=True)
    wake_fraction: float = param(0.1, "", "wake fraction w", ge=0, lt=1)
    integration_step_s: float = param(0.005, "s", "RK4 integration step", gt=0, le=0.005)


@dataclass(frozen=True)
class CurrentConfig:
    """Constant ocean current."""

    velocity_mps: tuple[float, ...] = param((0.0, 0.0), "m/s", "current velocity [north, east] "
                                            "in the local frame", length=2)


@dataclass(frozen=True)
class DisturbanceConfig:
    """Constant environmental force (Experiment III's tau_c)."""

    force_n: tuple[float, ...] = param((0.0, 0.0, 0.0), "N, N, N m", "force [north, east, yaw] "
                                       "in the global frame", length=3)


@dataclass(frozen=True)
class SensorsConfig:
    """Simulated sensors: noise (standard deviations) and sample rates."""

    position_noise_m: float = param(0.0, "m", "position noise", ge=0)
    position_rate_hz: float = param(100.0, "Hz", "position fix rate", gt=0, le=1000)
    heading_noise_rad: float = param(0.0, "rad", "heading noise", ge=0)
    heading_rate_hz: float = param(100.0, "Hz", "heading sample rate", gt=0, le=1000)
    yaw_rate_noise_radps: float = param(0.0, "rad/s", "yaw-rate noise", ge=0)
    seed: int = param(0, "", "seed of the sensor noise", ge=0)


@dataclass(frozen=True)
class CanConfig:
    """The CAN bus to the thrusters (DroneCAN ESCs); one driver, the interface picked here."""

    interface: str = param("zenoh", "", "python-can interface: socketcan (vessel can0, bench vcan0), "
                           "virtual (one process), zenoh (hardware-in-the-loop across processes)",
                           choices=("socketcan", "virtual", "zenoh"))
    channel: str = param("hil0", "", "bus name: can0 on the vessel, vcan0 on a bench")
    bitrate_bps: int = param(1_000_000, "bit/s", "CAN bit rate (set on the interface with ip link; "
                             "used for bus-load figures)", gt=0)
    node_id: int = param(10, "", "the autopilot's DroneCAN node id", ge=1, le=127)
    rx_buffer_bytes: int = param(4 << 20, "B", "SocketCAN receive buffer: frames that arrive while the "
                                 "process is stalled wait here instead of being dropped (the kernel's "
                                 "default, about 200 kB, holds a few hundred frames). Set with "
                                 "SO_RCVBUFFORCE when privileged, else capped at net.core.rmem_max",
                                 ge=16384, le=100_000_000)
    zenoh_endpoint: str = param("tcp/127.0.0.1:7448", "", "zenoh CAN transport: the daemon "
                                "listens here; simulated ESCs and bus monitors connect")


@dataclass(frozen=True)
class EscConfig:
    """DroneCAN ESCs: shaft speed to esc.RawCommand, and when an ESC counts as silent."""

    indices: tuple[int, ...] = param((0, 1, 2, 3), "", "esc.RawCommand array index of each "
                                     "thruster", ge=0, le=19, per_thruster=True, unique=True)
    full_scale_rps: float = param(100.0, "rps", "shaft speed commanded by RawCommand 8191", gt=0)
    status_timeout_s: float = param(0.5, "s", "an ESC whose esc.Status is older than this is "
                                    "reported silent (at least two loop periods)", ge=0.05, le=5,
                                    mavlink="ESC_STATUS_TMO")
    command_timeout_s: float = param(0.5, "s", "a simulated ESC stops its motor when commands "
                                     "stop for this long, as real ESCs do", gt=0)
    status_rate_hz: float = param(20.0, "Hz", "esc.Status rate of each simulated ESC", gt=0, le=100)
    node_ids: tuple[int, ...] = param((20, 21, 22, 23), "", "DroneCAN node id of each thruster's ESC: "
                                      "esc.Status counts for a thruster only from its node (the simulated "
                                      "ESCs take these ids)", ge=1, le=127, per_thruster=True, unique=True)
    battery_node_id: int = param(0, "", "DroneCAN node id of the battery monitor whose "
                                 "uavcan.equipment.power.BatteryInfo is read; 0: none (the battery is "
                                 "known from the ESCs' esc.Status only)", ge=0, le=127)


@dataclass(frozen=True)
class LinkConfig:
    """Sensor samples over Zenoh (docs/runtime.md lists the key expressions)."""

    vessel_id: str = param("", "", "namespace of every key expression: vessel/<id>/...; empty: derived, "
                           "vessel.name for vessel 1, <name>-<number> for the others")
    sensor_endpoint: str = param("tcp/127.0.0.1:7447", "", "the simulator (or a sensor bridge) "
                                 "listens here, the daemon connects")
    telemetry_endpoint: str = param("tcp/127.0.0.1:7449", "", "the daemon listens here for tools "
                                    "that watch its telemetry (Zenoh peers do not relay)")
    max_payload_bytes: int = param(4096, "B", "a sensor sample larger than this is dropped before it is "
                                   "decoded (a sample is about 60 bytes)", ge=64, le=1048576)
    router: str = param("", "", "a Zenoh router's endpoint (tcp/HOST:PORT or tls/HOST:PORT): the daemon, "
                        "simulator and tools are its clients and sensor_endpoint / telemetry_endpoint are "
                        "not used; empty: peers on those endpoints, as on one laptop (docs/fleet.md)")
    allow_remote: bool = param(False, "", "accept Zenoh endpoints that are not loopback (a vessel's "
                               "network); off, only 127.0.0.0/8 and ::1 are accepted")
    tls_root_ca_file: str = param("", "", "tls/ endpoints: the CA certificate (PEM) that signed the "
                                  "router's certificate; a router whose certificate it did not sign is refused")
    tls_certificate_file: str = param("", "", "tls/ endpoints: this client's own certificate (PEM) when the "
                                      "router asks for one (router.tls_mutual); empty: none")
    tls_private_key_file: str = param("", "", "tls/ endpoints: the private key (PEM) of "
                                      "link.tls_certificate_file")
    user: str = param("", "", "Zenoh user name this process authenticates with at the router "
                      "(transport/auth/usrpwd); empty: no user/password authentication")
    password_file: str = param("", "", "file holding link.user's password on its first line (kept out of "
                               "the config, which is printed and logged)")


@dataclass(frozen=True)
class GnssConfig:
    """Where the position comes from (docs/sensors.md)."""

    source: str = param("zenoh", "", "the wire: zenoh (JSON samples in local metres, from the "
                        "simulator or a custom bridge), nmea_serial or nmea_udp (NMEA 0183 GGA/RMC), "
                        "ubx_serial (u-blox NAV-PVT), mavlink (ODOMETRY, VISION_POSITION_ESTIMATE, "
                        "ATT_POS_MOCAP or GPS_INPUT on the ground link: motion capture, a companion computer), "
                        "dronecan (uavcan.equipment.gnss.Fix2 on the thruster bus)",
                        choices=("zenoh", "nmea_serial", "nmea_udp", "ubx_serial", "mavlink", "dronecan"))
    can_node_id: int = param(40, "", "dronecan: the GNSS receiver's DroneCAN node id; Fix2 from any other "
                             "node is counted and ignored (the simulated receiver takes this id)", ge=1, le=127)
    device: str = param("/dev/ttyACM0", "", "serial device of the receiver (a udev symlink such as "
                        "/dev/gnss0 survives replugging); the simulator creates a pseudo-terminal there")
    baud_bps: int = param(115200, "bit/s", "serial bit rate", ge=300, le=4000000)
    udp_host: str = param("127.0.0.1", "", "nmea_udp: the address to listen on (0.0.0.0 for a "
                          "multiplexer on the vessel's network)")
    udp_port: int = param(10110, "", "nmea_udp: the port to listen on (10110: the marine convention)",
                          ge=1, le=65535)
    delay_s: float = param(0.0, "s", "the receiver's latency (as ArduPilot's GPS_DELAY_MS): a "
                           "sample is stamped at its arrival time less this", ge=0, le=1)
    uere_m: float = param(1.0, "m", "user equivalent range error: NMEA's horizontal accuracy is "
                          "HDOP times this (about 0.01 for RTK fixed, 1-3 for a plain receiver)", gt=0, le=100)
    mavlink_system_id: int = param(0, "", "mavlink: the system whose position messages count (0: any "
                                   "other than this vessel; with signing on, only signed ones count)",
                                   ge=0, le=255)
    origin: str = param("config", "", "the local frame's origin: config (mavlink.origin_lat_deg / "
                        "_lon_deg) or first_fix (the first good fix of an NMEA, UBX or DroneCAN receiver, as ArduPilot "
                        "sets its EKF origin: a mission on any lake works without editing the config)",
                        choices=("config", "first_fix"))
    min_rate_hz: float = param(5.0, "Hz", "the slowest the receiver may send: no fix for two of its "
                               "periods (and at least failsafe.sensor_timeout_s) is a stale-sensor fault",
                               gt=0, le=1000)


@dataclass(frozen=True)
class HeadingConfig:
    """Where the heading comes from (docs/sensors.md)."""

    source: str = param("zenoh", "", "the wire: zenoh (JSON), nmea (HDT or THS from a gyrocompass or "
                        "dual-antenna receiver, on the gnss wire), ubx (NAV-RELPOSNED of a moving-base "
                        "pair, on the gnss wire), mavlink (the yaw of ODOMETRY, VISION_POSITION_ESTIMATE, "
                        "ATT_POS_MOCAP or GPS_INPUT), dronecan_mag (a DroneCAN compass's MagneticFieldStrength2 on "
                        "the thruster bus, with any gnss.source), dronecan_ahrs (a DroneCAN AHRS's "
                        "ahrs.Solution yaw, on the thruster bus)",
                        choices=("zenoh", "nmea", "ubx", "mavlink", "dronecan_mag", "dronecan_ahrs"))
    can_node_id: int = param(41, "", "dronecan_mag / dronecan_ahrs: the compass's (or AHRS's) DroneCAN node id; "
                             "others are counted and ignored. A GNSS/compass module in one node: set it to "
                             "gnss.can_node_id", ge=1, le=127)
    mag_sensor_id: int = param(0, "", "dronecan_mag: which of the node's magnetometers "
                               "(MagneticFieldStrength2.sensor_id); the others are counted and ignored", ge=0, le=255)
    declination_deg: float = param(0.0, "deg", "dronecan_mag: magnetic declination at the site, east positive "
                                   "(true = magnetic + this; about +4.5 in Trondheim in 2025, from a WMM "
                                   "calculator); the simulator's field follows it too", ge=-180, le=180)
    hard_iron_ga: tuple[float, ...] = param((0.0, 0.0, 0.0), "G", "dronecan_mag: hard-iron offsets [x, y, z] "
                                            "in the sensor's frame, subtracted from each reading (the centre of "
                                            "the readings' circle when the boat turns; z does not enter the "
                                            "level heading); the simulated compass adds them", length=3,
                                            ge=-16, le=16)
    mount_yaw_deg: float = param(0.0, "deg", "dronecan_mag / dronecan_ahrs: how far the sensor's x axis "
                                 "points clockwise (to starboard) of the bow; subtracted from its heading",
                                 ge=-180, le=180)
    mag_std_rad: float = param(0.035, "rad", "dronecan_mag: the compass heading's 1-sigma accuracy, given to "
                               "the estimator with each sample (a calibrated magnetometer is good to 1-3 "
                               "degrees; 0.035 is 2)", gt=0, le=3.2)
    min_rate_hz: float = param(5.0, "Hz", "the slowest the heading may come: none for two of its "
                               "periods (and at least failsafe.sensor_timeout_s) is a stale-sensor fault",
                               gt=0, le=1000)


@dataclass(frozen=True)
class FailsafeConfig:
    """What puts the daemon in its fault state: stale or implausible sensors, an unhealthy estimate;
    and the battery failsafe."""

    sensor_timeout_s: float = param(0.5, "s", "a position fix or heading older than this is "
                                    "stale (at least two loop periods): beyond 5 s a dead sensor "
                                    "would go unnoticed too long, below 50 ms no fix is ever fresh",
                                    ge=0.05, le=5, mavlink="FS_SENSOR_TMO")
    max_future_s: float = param(0.05, "s", "a sample stamped later than now by more than this is "
                                "rejected (stamps are the host's CLOCK_MONOTONIC)", ge=0, le=10)
    estimate_timeout_s: float = param(1.0, "s", "FS_EKF_TIMEOUT: no position or heading accepted by "
                                      "the estimator's gates for this long makes the estimate unhealthy "
                                      "(a fault); never shorter than a sensor's own timeout", gt=0, le=60,
                                      mavlink="FS_EKF_TIMEOUT")
    estimate_action: str = param("dead_reckon", "", "FS_EKF_ACTION: what an unhealthy estimate does "
                                 "while armed: stop (thrusters at zero) or dead_reckon (station keeping "
                                 "where the estimate went bad, on the prediction, for "
                                 "failsafe.dead_reckon_s, then stop)", choices=("stop", "dead_reckon"),
                                 mavlink="FS_EKF_ACTION")
    dead_reckon_s: float = param(5.0, "s", "FS_EKF_DR_TIME: longest station keeping on dead reckoning "
                                 "before the thrusters stop", ge=0, le=60, mavlink="FS_EKF_DR_TIME")
    batt_voltage_v: float = param(0.0, "V", "FS_BATT_VOLTAGE: the battery failsafe triggers when "
                                  "the battery's voltage stays below this for batt_timer_s; it latches "
                                  "until restart and refuses arming. 0: off, the default, since the "
                                  "threshold belongs to the battery (10.5 V suits the simulator's and a "
                                  "3S LiPo: 3.5 V a cell)", ge=0, le=100, mavlink="FS_BATT_VOLTAGE")
    batt_timer_s: float = param(10.0, "s", "FS_BATT_TIMER: how long the voltage must stay below "
                                "batt_voltage_v, so that a sag under load does not trigger", gt=0, le=600,
                                mavlink="FS_BATT_TIMER")
    batt_action: str = param("rtl", "", "FS_BATT_ACTION: what the battery failsafe does while armed: "
                             "none (warn only), hold (thrusters off), loiter (station keeping where it "
                             "is), rtl (home, then station keeping)",
                             choices=("none", "hold", "loiter", "rtl"), mavlink="FS_BATT_ACTION")


@dataclass(frozen=True)
class FenceConfig:
    """The geofence (docs/runtime.md, "Geofence"): polygons and circles uploaded as MAVLink's
    MISSION_TYPE_FENCE, and a circle about home; what a breach does while armed."""

    enable: bool = param(False, "", "FENCE_ENABLE: check the fence; off by default, as ArduPilot's, "
                         "since a fence belongs to the water the vessel is on", mavlink="FENCE_ENABLE")
    action: str = param("rtl", "", "FENCE_ACTION: what a breach does while armed: report (say it, "
                        "steer on), hold (thrusters off), rtl (home, then station keeping; hold "
                        "without a home). The operator may then steer back in any mode",
                        choices=("report", "hold", "rtl"), mavlink="FENCE_ACTION",
                        mavlink_values=("report", "rtl", "hold"))
    radius_m: float = param(0.0, "m", "FENCE_RADIUS: the vessel must stay this close to home; 0: no "
                            "circle about home, only the uploaded zones", ge=0, le=100_000,
                            mavlink="FENCE_RADIUS")
    margin_m: float = param(2.0, "m", "FENCE_MARGIN: after a breach the vessel is back inside once it "
                            "is this far inside every boundary, so that a vessel on the line does "
                            "not breach again at every wave", ge=0, le=1000, mavlink="FENCE_MARGIN")


@dataclass(frozen=True)
class DaemonConfig:
    """The onboard daemon (`autopilot run`)."""

    guidance: str = param("hold", "", "what the daemon does once sensors are fresh: hold (stay "
                          "disarmed, thrusters off, until a ground station arms it), station_keeping "
                          "(arm and LOITER where the first fix found it), circle (arm and CIRCLE: "
                          "Experiment I)", choices=("hold", "station_keeping", "circle"))
    telemetry_rate_hz: float = param(10.0, "Hz", "rate of the telemetry samples it publishes",
                                     gt=0, le=100)
    status_log_period_s: float = param(10.0, "s", "how often the log gets a status line", gt=0)
    gil_switch_interval_s: float = param(0.0005, "s", "sys.setswitchinterval for the daemon: how long a "
                                         "receive thread may hold the GIL while the control thread waits "
                                         "for it (Python's default is 0.005)", gt=0, le=0.1)


@dataclass(frozen=True)
class MavlinkConfig:
    """The ground-station link (docs/mavlink.md)."""

    endpoints: tuple[str, ...] = param(("udpout:127.0.0.1:14550",), "", "where ground stations are: "
                                       "udpout:HOST:PORT (they listen there, as QGroundControl does on "
                                       "14550) or udpin:HOST:PORT (we listen)")
    system_id: int = param(0, "", "SYSID_THISMAV: this vessel's MAVLink system id; 0: vessel.number. "
                           "Set over MAVLink it is stored and takes effect at the next start", ge=0, le=255,
                           mavlink="SYSID_THISMAV", restart=True)
    component_id: int = param(1, "", "the autopilot's component id (MAV_COMP_ID_AUTOPILOT1)", ge=1, le=255)
    signing_key_file: str = param("", "", "file with the 32-byte MAVLink 2 signing key as 64 hex digits; "
                                  "empty: no signing")
    origin_lat_deg: float = param(63.4389, "deg", "latitude of the local frame's origin (the tank of "
                                  "NTNU's Marine Cybernetics Laboratory, Trondheim)", ge=-90, le=90)
    origin_lon_deg: float = param(10.3990, "deg", "longitude of the local frame's origin", ge=-180, le=180)
    stream_rate_hz: float = param(4.0, "Hz", "default rate of the position, attitude and status "
                                  "streams (SET_MESSAGE_INTERVAL changes each)", gt=0, le=50)
    gcs_timeout_s: float = param(5.0, "s", "FS_GCS_TIMEOUT: no ground-station heartbeat for this long "
                                 "while armed in AUTO or GUIDED triggers the failsafe", ge=0.5, le=300,
                                 mavlink="FS_GCS_TIMEOUT")
    gcs_failsafe_action: str = param("loiter", "", "FS_GCS_ACTION: what the failsafe does: hold "
                                     "(thrusters off), loiter (station keeping where it is), rtl, continue",
                                     choices=("hold", "loiter", "rtl", "continue"), mavlink="FS_GCS_ACTION")
    gcs_system_id: int = param(0, "", "SYSID_MYGCS: the ground station whose heartbeat feeds the GCS "
                               "failsafe, and whose peer slot is never given away; 0: any ground station "
                               "(with signing on, only signed heartbeats count)", ge=0, le=255,
                               mavlink="SYSID_MYGCS")
    telemetry_to: str = param("all", "", "who gets the telemetry streams: every peer heard, or only "
                              "peers whose messages carried a valid signature", choices=("all", "signed"))
    peer_rx_per_s: float = param(200.0, "1/s", "datagrams parsed per second from one UDP source that is "
                                 "neither the configured ground station (a udpout address, SYSID_MYGCS) nor "
                                 "signed (burst: two seconds' worth); the rest are dropped unparsed and counted",
                                 ge=10, le=100_000)
    rx_total_per_s: float = param(300.0, "1/s", "datagrams parsed per second from all such sources together, "
                                  "so a flood cannot take the interpreter from the control loop", ge=10,
                                  le=100_000)
    answers_per_s: float = param(10.0, "1/s", "answers a request can multiply (a refusal's STATUSTEXT, the "
                                 "whole parameter list, the unchanged MISSION_CURRENT), of each kind, to one "
                                 "peer per second; the rest are counted, not sent", ge=1, le=10_000)
    manual_max_force_n: tuple[float, ...] = param((2.0, 1.0, 0.5), "N, N, N m", "MANUAL mode: force "
                                                  "at full stick [surge, sway, yaw]", length=3, ge=0)


@dataclass(frozen=True)
class MissionConfig:
    """Mission checks and execution in AUTO (docs/mavlink.md)."""

    max_items: int = param(1000, "", "largest mission accepted (more: MAV_MISSION_NO_SPACE)", ge=2, le=65535)
    max_range_m: float = param(10_000.0, "m", "items farther from the local origin are refused", gt=0)
    max_speed_mps: float = param(1.0, "m/s", "fastest DO_CHANGE_SPEED and WP_SPEED accepted", gt=0, le=5)
    cruise_speed_mps: float = param(0.2, "m/s", "WP_SPEED: speed between waypoints until a "
                                    "DO_CHANGE_SPEED; at most mission.max_speed_mps", ge=0.01, le=5,
                                    mavlink="WP_SPEED")
    acceptance_radius_m: float = param(0.5, "m", "WP_RADIUS: a waypoint counts as reached within this "
                                       "(when its item gives none)", ge=0.05, le=100, mavlink="WP_RADIUS")
    accel_mps2: float = param(0.02, "m/s^2", "speed-up and slow-down of the reference along a leg",
                              ge=0.001, le=2, mavlink="WP_ACCEL")
    turn_rate_radps: float = param(0.1, "rad/s", "how fast the reference heading turns towards a new leg",
                                   ge=0.005, le=2, mavlink="WP_TURN_RATE")
    done_action: str = param("loiter", "", "MIS_DONE_BEHAVE: after the last item, loiter (station keeping) "
                             "or hold (thrusters off)", choices=("loiter", "hold"), mavlink="MIS_DONE_BEHAVE",
                             mavlink_values=("hold", "loiter"))
    item_timeout_s: float = param(1.5, "s", "upload: an item not received this long after its request "
                                  "is requested again", gt=0)
    item_retries: int = param(5, "", "upload: requests of one item before the upload is cancelled", ge=0)


STATE_ROOT = "~/.local/state/cybership-autopilot"


@dataclass(frozen=True)
class RouterConfig:
    """`autopilot router`: the Zenoh router a fleet's vessels and its shore station meet at (docs/fleet.md)."""

    listen: tuple[str, ...] = param(("tcp/127.0.0.1:7450",), "", "where it listens: tcp/HOST:PORT or "
                                    "tls/HOST:PORT, explicit addresses only (an address other than loopback "
                                    "needs link.allow_remote)")
    tls_certificate_file: str = param("", "", "tls/ listeners: the router's certificate (PEM), signed by the "
                                      "CA its clients hold as link.tls_root_ca_file")
    tls_private_key_file: str = param("", "", "tls/ listeners: the certificate's private key (PEM)")
    tls_mutual: bool = param(False, "", "tls/ listeners: also ask each client for a certificate signed by "
                             "link.tls_root_ca_file (its common name is then an ACL subject)")
    users_file: str = param("", "", "user:password lines (transport/auth/usrpwd's dictionary): a client "
                            "not in it is refused; empty: no user/password authentication")
    acl_file: str = param("", "", "JSON5 file with Zenoh's access_control section (`autopilot fleet acl` "
                          "writes one: a vessel publishes under vessel/<id>/ only, the shore station reads "
                          "all and alone sends requests); empty: no access control")
    count_denied: bool = param(True, "", "count the messages the access control refuses, by user and key "
                               "(from the engine's own decision log; costs a few microseconds a message)")
    stats_period_s: float = param(1.0, "s", "how often it publishes fleet/router/stats and logs changes",
                                  gt=0, le=3600)


@dataclass(frozen=True)
class StorageConfig:
    """Where the daemon keeps what must survive a restart: the mission and parameters set over MAVLink."""

    state_dir: str = param("", "", "folder of mission.json and params.json (the systemd unit uses "
                           f"/var/lib/autopilot); empty: {STATE_ROOT} for vessel 1, "
                           f"{STATE_ROOT}/<link.vessel_id> for the others")


@dataclass(frozen=True)
class LogConfig:
    """The onboard flight log: DataFlash .bin files in storage.state_dir/logs (docs/logging.md)."""

    when: str = param("armed", "", "when a log is written: one file per arming (ArduPilot's default), one per "
                      "start of the daemon, or none", choices=("armed", "always", "off"))
    max_total_mb: float = param(500.0, "MB", "bound on the logs' total size: the oldest files are removed first; "
                                "a single log that reaches it stops logging", gt=0, le=1e6)
    queue_kb: int = param(1024, "kB", "the writer thread's queue: records beyond it are dropped and counted "
                          "(log_dropped), never waited for", ge=16, le=1_000_000)
    learned_rate_hz: float = param(10.0, "Hz", "rate of the learned-state records (LRN)", gt=0, le=1000)


@dataclass(frozen=True)
class SimulatorConfig:
    """The real-time simulator process (`simulator run`)."""

    initial_pose: tuple[float, ...] = param((10.0, 0.0, 1.57), "m, m, rad", "start pose "
                                            "[x_n_m, y_e_m, psi_rad]: Experiment I's", length=3)
    rate_hz: float = param(200.0, "Hz", "real-time plant loop rate", gt=0, le=1000)
    truth_rate_hz: float = param(50.0, "Hz", "rate of the ground-truth samples it publishes",
                                 gt=0, le=1000)
    sensor_payload: str = param("binary", "", "how it sends its Zenoh sensor samples: the compact binary "
                                "form (one struct.unpack on the daemon's receive thread) or JSON, as a "
                                "custom bridge does; the daemon reads both (drivers/sensor_link.py)",
                                choices=("binary", "json"))
    odometry_to: str = param("127.0.0.1:14560", "", "gnss.source = mavlink: where it sends its pose as "
                             "MAVLink ODOMETRY, as a motion-capture system would (HOST:PORT; the daemon "
                             "listens there with a udpin endpoint in mavlink.endpoints)")
    nmea_decimals: int = param(7, "", "decimals of minutes in the NMEA positions it sends: 4, a common "
                               "default, is 0.19 m; 7 (u-blox high precision) is 0.2 mm", ge=1, le=8)
    battery_capacity_ah: float = param(5.0, "Ah", "simulator truth: capacity of the battery the "
                                       "simulated ESCs draw from (each 2 A per newton of its thrust)", gt=0)
    battery_full_v: float = param(12.6, "V", "simulator truth: the battery's open-circuit voltage when "
                                  "full (a 3S LiPo); it falls linearly with the charge used", gt=0, le=100)
    battery_empty_v: float = param(9.9, "V", "simulator truth: open-circuit voltage with the whole "
                                   "capacity used (3.3 V a cell); must be below battery_full_v", ge=0, le=100)
    battery_resistance_ohm: float = param(0.05, "ohm", "simulator truth: internal resistance: the "
                                          "voltage sags by current x this under load", ge=0, le=10)
    mag_horizontal_ga: float = param(0.14, "G", "simulator truth: horizontal strength of the Earth's "
                                     "magnetic field its compass measures (Trondheim: about 0.14)", gt=0, le=1)
    mag_vertical_ga: float = param(0.50, "G", "simulator truth: its vertical strength, down positive "
                                   "(Trondheim: about 0.50)", ge=-1, le=1)


@dataclass(frozen=True)
class Config:
    """The whole configuration; immutable and hashable, so it can key caches and sweeps."""

    vessel: VesselConfig = field(default_factory=VesselConfig)
    thrusters: ThrustersConfig = field(default_factory=ThrustersConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    pid: PidConfig = field(default_factory=PidConfig)
    robust: RobustConfig = field(default_factory=RobustConfig)
    governor: GovernorConfig = field(default_factory=GovernorConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    current: CurrentConfig = field(default_factory=CurrentConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    can: CanConfig = field(default_factory=CanConfig)
    esc: EscConfig = field(default_factory=EscConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    router: RouterConfig = field(default_factory=RouterConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    heading: HeadingConfig = field(default_factory=HeadingConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    fence: FenceConfig = field(default_factory=FenceConfig)
    autopilot: DaemonConfig = field(default_factory=DaemonConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    storage: StorageConfig = field(default_factory=StorageConfig)
    log: LogConfig = field(default_factory=LogConfig)
    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)

    def __post_init__(self):
        # One vessel.number makes a vessel unique: the ids and the state folder left empty follow it.
        vessel_id, system_id, state = derived_identity(self.vessel.name, self.vessel.number)
        for section, name, value in (("link", "vessel_id", vessel_id), ("mavlink", "system_id", system_id),
                                     ("storage", "state_dir", state)):
            if not getattr(getattr(self, section), name):
                object.__setattr__(self, section, replace(getattr(self, section), **{name: value}))


DERIVED_KEYS = ("link.vessel_id", "mavlink.system_id", "storage.state_dir")


def derived_identity(name: str, number: int) -> tuple[str, int, str]:
    """(link.vessel_id, mavlink.system_id, storage.state_dir) of vessel `number` named `name`: vessel 1
    keeps the single-vessel names, so a one-vessel setup (and its stored state) is unchanged."""
    vessel_id = name if number == 1 else f"{name}-{number}"
    return vessel_id, number, STATE_ROOT if number == 1 else f"{STATE_ROOT}/{vessel_id}"


class ParamInfo(NamedTuple):
    key: str
    type: str
    default: Any
    unit: str
    range: str
    doc: str


class _Spec(NamedTuple):
    key: str
    section: str
    name: str
    kind: str
    default: Any
    meta: Mapping[str, Any]


# Keyed by each field's annotation as written: this module's annotations are strings (from
# __future__), and evaluating them with get_type_hints cost every process start 0.14 s.
_KINDS = {"float": "float", "int": "int", "bool": "bool", "str": "str", "tuple[float, ...]": "list of float",
          "tuple[int, ...]": "list of int", "tuple[str, ...]": "list of str",
          "tuple[tuple[float, ...], ...]": "matrix of float"}
_SECTIONS = {f.name: f.default_factory for f in fields(Config)}
_SPECS = {f"{s}.{f.name}": _Spec(f"{s}.{f.name}", s, f.name, _KINDS[f.type], f.default, f.metadata)
          for s, cls in _SECTIONS.items() for f in fields(cls)}


class _Invalid(Exception):
    def __init__(self, msg: str, sub: str = ""):
        self.msg, self.sub = msg, sub


def _bounds(m: Mapping[str, Any]) -> str:
    parts = []
    if m["min"] is not None:
        parts.append(f"{'>' if m['min_exclusive'] else '>='} {m['min']:g}")
    if m["max"] is not None:
        parts.append(f"{'<' if m['max_exclusive'] else '<='} {m['max']:g}")
    return " and ".join(parts)


def _range_text(spec: _Spec) -> str:
    m, b = spec.meta, _bounds(spec.meta)
    parts = {"float": [b, "" if m["finite"] else "inf allowed"], "int": [b],
             "str": [_choices_text(m)], "bool": [],
             "list of float": [f"length {m['length']}" if m["length"] else "",
                               "one per thruster" if m["per_thruster"] else "",
                               f"each {b}" if b else ""],
             "list of int": [f"length {m['length']}" if m["length"] else "",
                               "one per thruster" if m["per_thruster"] else "",
                               f"each {b}" if b else "", "unique" if m["unique"] else ""],
             "matrix of float": [f"{m['length']} rows" if m["length"] else "",
                                 "one column per thruster" if m["per_thruster"] else ""],
             "list of str": ["non-empty, unique" if m["unique"] else ""]}[spec.kind]
    return ", ".join(p for p in parts if p)


def _choices_text(m: Mapping[str, Any]) -> str:
    return "one of " + ", ".join(map(repr, m["choices"])) if m["choices"] else ""


def _scalar(kind: str, m: Mapping[str, Any], v: Any) -> Any:
    if kind == "bool":
        if not isinstance(v, bool):
            raise _Invalid(f"expected true or false, got {v!r}")
        return v
    if kind == "str":
        if not isinstance(v, str) or (m.get("choices") and v not in m["choices"]):
            raise _Invalid(f"expected {_choices_text(m) or 'a string'}, got {v!r}")
        return v
    integer, b = kind == "int", _bounds(m)
    what = ("an integer" if integer else "a number") + (" " + b if b else "")
    # bool is an int subclass, but `k = true` is surely a mistake.
    is_number = isinstance(v, int) or (not integer and isinstance(v, float))
    if isinstance(v, bool) or not is_number or v != v:
        raise _Invalid(f"expected {what}, got {v!r}")
    try:
        x = v if integer else float(v)
    except OverflowError:
        raise _Invalid(f"expected {what}, got {v!r}") from None
    if math.isinf(x) and m["finite"]:
        raise _Invalid(f"expected a finite number{' ' + b if b else ''}, got {v!r}")
    lo, hi = m["min"], m["max"]
    if (lo is not None and (x <= lo if m["min_exclusive"] else x < lo)) or \
            (hi is not None and (x >= hi if m["max_exclusive"] else x > hi)):
        raise _Invalid(f"expected {what}, got {v!r}")
    return x


def _each(items: Sequence[Any], convert) -> tuple:
    out = []
    for i, item in enumerate(items):
        try:
            out.append(convert(item))
        except _Invalid as e:
            raise _Invalid(e.msg, f"[{i}]{e.sub}") from None
    return tuple(out)


def _floats(v: Any, m: Mapping[str, Any], n: int | None) -> tuple[float, ...]:
    what = f"a list of {n} numbers" if n else "a list of numbers"
    if not isinstance(v, (list, tuple)):
        raise _Invalid(f"expected {what}, got {v!r}")
    if n is not None and len(v) != n:
        raise _Invalid(f"expected {what}, got {len(v)}")
    return _each(v, lambda x: _scalar("float", m, x))


def _convert(spec: _Spec, v: Any) -> Any:
    if hasattr(v, "tolist"):  # numpy scalars and arrays, e.g. from np.linspace in a sweep
        v = v.tolist()
    m = spec.meta
    if spec.kind == "list of float":
        return _floats(v, m, m["length"])
    if spec.kind == "list of int":
        n = m["length"]
        if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n):
            raise _Invalid(f"expected a list of {n or ''} integers, got {v!r}".replace("  ", " "))
        out = _each(v, lambda x: _scalar("int", m, x))
        if m["unique"] and len(set(out)) != len(out):
            raise _Invalid(f"expected a list of unique integers, got {list(out)!r}")
        return out
    if spec.kind == "matrix of float":
        n = m["length"]
        if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n):
            got = len(v) if isinstance(v, (list, tuple)) else repr(v)
            raise _Invalid(f"expected a list of {n} rows, got {got}")
        return _each(v, lambda row: _floats(row, m, None))
    if spec.kind == "list of str":
        what = "a non-empty list of unique strings" if m["unique"] else "a list of strings"
        if not isinstance(v, (list, tuple)):
            raise _Invalid(f"expected {what}, got {v!r}")
        out = _each(v, lambda x: _scalar("str", {}, x))
        if m["unique"] and (not out or len(set(out)) != len(out)):
            raise _Invalid(f"expected {what}, got {list(out)!r}")
        return out
    return _scalar(spec.kind, m, v)


def _prefix(source: str, key: str, sub: str = "") -> str:
    # "--set controller.k=abc" already names the key; repeating it would only be noise.
    if not sub and source.startswith("--set ") and source[6:].partition("=")[0].strip() == key:
        return f"{source}: "
    return f"{source}: {key}{sub}: "


def _suggest(key: str, options=_SPECS) -> str:
    # The right name in the wrong (or no) section beats a near spelling in the same one.
    name = key.rpartition(".")[2]
    close = [k for k in options if k.rpartition(".")[2] == name][:1] or \
        difflib.get_close_matches(key, options, n=1)
    return f" (did you mean {close[0]}?)" if close else ""


def _spec(key: str, source: str) -> _Spec:
    if key not in _SPECS:
        raise ConfigError(f"{_prefix(source, key)}unknown key{_suggest(key)}")
    return _SPECS[key]


class _Layers:
    """Flat key -> value view of a Config being built, remembering who set what."""

    def __init__(self, cfg: Config):
        self.values = {key: get_value(cfg, key) for key in _SPECS}
        self.origin: dict[str, str] = {}
        # A derived value is carried as "derived", so that a later vessel.number derives it anew.
        derived = derived_identity(cfg.vessel.name, cfg.vessel.number)
        for key, value in zip(DERIVED_KEYS, derived):
            if self.values[key] == value:
                self.values[key] = _SPECS[key].default

    def set(self, key: str, value: Any, source: str) -> None:
        spec = _spec(key, source)
        try:
            self.values[key] = _convert(spec, value)
        except _Invalid as e:
            raise ConfigError(_prefix(source, key, e.sub) + e.msg) from None
        self.origin[key] = source

    def build(self) -> Config:
        m = len(self.values["thrusters.names"])
        for spec in _SPECS.values():
            if not spec.meta["per_thruster"]:
                continue
            value = self.values[spec.key]
            matrix = spec.kind == "matrix of float"
            for i, row in enumerate(value if matrix else (value,)):
                if len(row) != m:
                    source = self.origin.get(spec.key) or self.origin.get("thrusters.names",
                                                                          "defaults")
                    raise ConfigError(_prefix(source, spec.key, f"[{i}]" if matrix else "")
                                      + f"expected a list of {m} numbers, got {len(row)}")
        self._check_node_ids()
        self._check_state_dir()
        self._check_battery()
        for key, other, why in _cross_checks(self.values):
            source = self.origin.get(key) or self.origin.get(other, "defaults")
            raise ConfigError(_prefix(source, key) + why)
        return Config(**{s: cls(**{sp.name: self.values[k] for k, sp in _SPECS.items()
                                   if sp.section == s}) for s, cls in _SECTIONS.items()})

    def _blame(self, *keys: str) -> tuple[str, str]:
        """(source, key) of whichever key was set last: the layer that made them clash."""
        set_keys = [k for k in self.origin if k in keys]
        key = set_keys[-1] if set_keys else keys[0]
        return self.origin.get(key, "defaults"), key

    def _check_node_ids(self) -> None:
        """One node id, one node: the autopilot, each ESC and the battery monitor differ."""
        own, escs = self.values["can.node_id"], self.values["esc.node_ids"]
        if own in escs:
            source, key = self._blame("can.node_id", "esc.node_ids")
            raise ConfigError(_prefix(source, key) + f"the autopilot's can.node_id {own} is also an ESC's "
                              f"(esc.node_ids = {list(escs)}): expected node ids that differ")
        battery = self.values["esc.battery_node_id"]
        if battery and (battery == own or battery in escs):
            source, key = self._blame("esc.battery_node_id", "can.node_id", "esc.node_ids")
            raise ConfigError(_prefix(source, key) + f"esc.battery_node_id {battery} is also "
                              f"{'the autopilot' if battery == own else 'an ESC'}'s node id: expected node ids "
                              "that differ")
        for key, used in (("gnss.can_node_id", self.values["gnss.source"] == "dronecan"),
                          ("heading.can_node_id", self.values["heading.source"].startswith("dronecan"))):
            node = self.values[key]
            if used and (node == own or node in escs or node == battery):
                source, blamed = self._blame(key, "can.node_id", "esc.node_ids", "esc.battery_node_id")
                raise ConfigError(_prefix(source, blamed) + f"{key} {node} is also the node id of "
                                  f"{'the autopilot' if node == own else 'an ESC' if node in escs else 'the battery monitor'}"
                                  ": expected node ids that differ")

    def _check_battery(self) -> None:
        full, empty = self.values["simulator.battery_full_v"], self.values["simulator.battery_empty_v"]
        if empty >= full:
            source, key = self._blame("simulator.battery_empty_v", "simulator.battery_full_v")
            raise ConfigError(_prefix(source, key) + f"expected simulator.battery_empty_v below "
                              f"simulator.battery_full_v, got {empty:g} V and {full:g} V")

    def _check_state_dir(self) -> None:
        path = Path(self.values["storage.state_dir"] or derived_identity(
            self.values["vessel.name"], self.values["vessel.number"])[2]).expanduser()
        if path.exists() and not path.is_dir():
            source = self.origin.get("storage.state_dir", "defaults")
            raise ConfigError(_prefix(source, "storage.state_dir") + f"expected a folder (or a path to create "
                              f"one at), but {path} exists and is not a folder")


def _cross_checks(values: Mapping[str, Any]) -> Iterator[tuple[str, str, str]]:
    """(key, the key it depends on, why) for each value its neighbours rule out: ranges alone
    cannot say that a timeout shorter than two ticks is never met."""
    two_ticks_s = 2.0 / values["loop.rate_hz"]
    heading, gnss = values["heading.source"], values["gnss.source"]
    if heading in ("nmea", "ubx") and not gnss.startswith(heading):  # it shares the gnss wire
        yield ("heading.source", "gnss.source", f"{heading!r} is read from the gnss wire, but gnss.source is {gnss!r}")
    if "mavlink" in (heading, gnss) and not values["mavlink.endpoints"]:
        key = "gnss.source" if gnss == "mavlink" else "heading.source"
        yield (key, "mavlink.endpoints", "'mavlink' is read on the ground link, but mavlink.endpoints is empty")
    if values["mission.cruise_speed_mps"] > values["mission.max_speed_mps"]:
        yield ("mission.cruise_speed_mps", "mission.max_speed_mps", f"expected at most mission.max_speed_mps "
               f"({values['mission.max_speed_mps']:g}), got {values['mission.cruise_speed_mps']!r}")
    for key in ("failsafe.sensor_timeout_s", "esc.status_timeout_s"):
        if values[key] < two_ticks_s:
            yield (key, "loop.rate_hz", f"expected at least two loop periods ({two_ticks_s:g} s at "
                   f"loop.rate_hz {values['loop.rate_hz']:g}), got {values[key]!r}")
    if values["robust.gain_min"] >= values["robust.gain_max"]:
        yield ("robust.gain_min", "robust.gain_max", f"expected less than robust.gain_max "
               f"({values['robust.gain_max']:g}), got {values['robust.gain_min']!r}")


def _read_toml(path: str | os.PathLike) -> dict[str, Any]:
    source = os.fspath(path)
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise ConfigError(f"no such config file: {source}") from None
    except OSError as e:
        raise ConfigError(f"{source}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{source}: invalid TOML: not UTF-8 text") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        line = re.search(r"at line (\d+)", str(e))
        where = f" line {line.group(1)}:" if line else ""
        raise ConfigError(f"{source}:{where} invalid TOML: {e}") from None


def _parse_set(text: str) -> tuple[str, Any]:
    key, eq, raw = text.partition("=")
    if not eq or not key.strip():
        raise ConfigError(f"--set {text}: expected key=value")
    try:
        parsed = tomllib.loads("v = " + raw)
        if parsed.keys() == {"v"}:
            return key.strip(), parsed["v"]
    except tomllib.TOMLDecodeError:
        pass
    return key.strip(), raw.strip()  # bare word, so `update_sign=printed` needs no quotes


def load_config(path: str | os.PathLike | None = None, overrides: Sequence[str] = (),
                presets: Mapping[str, object] | None = None) -> Config:
    """Defaults, then the vessel file, then presets, then ``--set key=value`` overrides."""
    layers = _Layers(Config())
    if path is not None:
        source = os.fspath(path)
        for section, table in _read_toml(path).items():
            if section not in _SECTIONS:
                raise ConfigError(f"{source}: {section}: unknown section"
                                  f"{_suggest(section, _SECTIONS)}")
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: {section}: expected a table [{section}], "
                                  f"got {table!r}")
            for name, value in table.items():
                layers.set(f"{section}.{name}", value, source)
    for key, value in (presets or {}).items():
        layers.set(key, value, "preset")
    for text in overrides:
        layers.set(*_parse_set(text), f"--set {text}")
    return layers.build()


def with_values(cfg: Config, values: Mapping[str, object], source: str = "override") -> Config:
    """A new, validated Config with the given dotted keys replaced."""
    layers = _Layers(cfg)
    for key, value in values.items():
        layers.set(key, value, source)
    return layers.build()


def get_value(cfg: Config, key: str) -> Any:
    spec = _spec(key, "get_value")
    return getattr(getattr(cfg, spec.section), spec.name)


class MavlinkParam(NamedTuple):
    name: str  # at most 16 characters
    key: str
    kind: str  # "float", "int" or "str" (a choice, sent as its index in `values`)
    values: tuple[str, ...] | None
    restart: bool = False  # stored when set, used from the next start


def mavlink_params() -> tuple[MavlinkParam, ...]:
    """The keys the ground link exposes as MAVLink parameters, in declaration order."""
    return tuple(MavlinkParam(s.meta["mavlink"], s.key, s.kind, s.meta["mavlink_values"], s.meta["restart"])
                 for s in _SPECS.values() if s.meta["mavlink"])


def iter_params() -> Iterator[ParamInfo]:
    for s in _SPECS.values():
        yield ParamInfo(s.key, s.kind, s.default, s.meta["unit"], _range_text(s), s.meta["doc"])


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, tuple):
        return "[" + ", ".join(map(_toml_value, v)) + "]"
    return repr(v)  # ints, and floats including inf: repr round-trips exactly


def to_toml(cfg: Config) -> str:
    """The full effective configuration as TOML that load_config reads back unchanged."""
    lines = ["# Autopilot configuration. Comments: unit; range; meaning."]
    derived = dict(zip(DERIVED_KEYS, derived_identity(cfg.vessel.name, cfg.vessel.number)))
    params = list(iter_params())  # once: each ParamInfo formats its range text
    for section, cls in _SECTIONS.items():
        lines += ["", f"[{section}]"] + [f"# {ln}".rstrip() for ln in
                                         inspect.cleandoc(cls.__doc__).splitlines()]
        for p in params:
            if not p.key.startswith(section + "."):
                continue
            name, value = p.key.partition(".")[2], get_value(cfg, p.key)
            if derived.get(p.key) == value:  # left to vessel.name / vessel.number, as it came
                value = p.default
            comment = "  # " + "; ".join(x for x in (p.unit, p.range, p.doc) if x)
            if p.type == "matrix of float":
                lines += [f"{name} = [{comment}"] + [f"    {_toml_value(r)}," for r in value] + ["]"]
            else:
                lines.append(f"{name} = {_toml_value(value)}{comment}")
    return "\n".join(lines) + "\n"


def params_markdown() -> str:
    """docs/configuration.md; a test keeps the committed file equal to this."""
    out = ["# Configuration reference", "",
           "<!-- Generated by autopilot.config.params_markdown(); do not edit by hand.",
           "     Regenerate with: python -m autopilot.config > docs/configuration.md -->", "",
           "A configuration is built in layers: the defaults below (Cybership II, also spelled "
           "out in `configs/cybership2.toml`), then a vessel file that overrides some of them "
           "(e.g. `configs/realistic.toml`), then presets chosen by the program, then "
           "`--set key=value` overrides, applied in order. Every layer is validated: unknown "
           "keys and sections, wrong types, out-of-range values and lists of the wrong length "
           "are errors naming the file (or `--set`) and the dotted key.", "",
           "A `--set` value is read as a TOML value, or else as a bare string: "
           "`--set controller.k=750`, `--set current.velocity_mps=[0.1,0.1]`, "
           "`--set plant.max_shaft_speed_rps=inf`, `--set controller.update_sign=printed`.", "",
           "Numbers must be finite unless the range says inf is allowed; NaN is never "
           "accepted. A float key also accepts an integer; an int key rejects floats and "
           "booleans. Per-thruster lists, and the columns of `thrusters.configuration`, must "
           "have one entry per name in `thrusters.names`."]
    params = list(iter_params())
    for section, cls in _SECTIONS.items():
        out += ["", f"## [{section}]", "", inspect.cleandoc(cls.__doc__), "",
                "| Key | Type | Default | Unit | Range | Meaning |",
                "|---|---|---|---|---|---|"]
        for p in params:
            if p.key.startswith(section + "."):
                name = _SPECS[p.key].meta["mavlink"]
                cells = [f"`{p.key}`" + (f" (MAVLink `{name}`)" if name else ""), p.type, f"`{_toml_value(p.default)}`", p.unit, p.range,
                         p.doc]
                out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    print(params_markdown(), end="")
