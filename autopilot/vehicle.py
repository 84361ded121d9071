"""What the control loop and the ground-station link tell each other.

The loop owns the vessel: every tick it publishes a VehicleSnapshot (latest value wins) and it
applies, between ticks, the requests the link queued (arm, mode, mission, parameters, targets).
The link owns MAVLink: it answers from the latest snapshot and turns the loop's events into
STATUSTEXT and MISSION_ITEM_REACHED. Neither waits for the other.
"""
from __future__ import annotations

import queue
from dataclasses import dataclass

from autopilot.battery import BatteryReading
from autopilot.modes import VehicleHealth, Mode

# MISSION_STATE (MISSION_CURRENT.mission_state)
MISSION_STATE_NO_MISSION, MISSION_STATE_NOT_STARTED, MISSION_STATE_ACTIVE = 1, 2, 3
MISSION_STATE_PAUSED, MISSION_STATE_COMPLETE = 4, 5


@dataclass(frozen=True)
class EscReading:
    rpm: int
    voltage_v: float
    current_a: float
    temperature_k: float
    age_s: float


@dataclass(frozen=True)
class GnssReading:
    """The latest position sample as its wire gave it (for GPS_RAW_INT)."""

    age_s: float
    x_n_m: float
    y_e_m: float
    fix_type: int  # GPS_FIX_TYPE
    satellites: int  # -1: unknown
    std_m: float  # horizontal accuracy; NaN: unknown


@dataclass(frozen=True)
class EstimatorReading:
    """The estimator's gates (for ESTIMATOR_STATUS): test ratios (1 is the gate) and glitches."""

    healthy: bool
    position_test_ratio: float  # NaN: no sample tested yet
    heading_test_ratio: float
    position_glitch: bool
    heading_glitch: bool


@dataclass(frozen=True)
class FenceReading:
    """The geofence (for FENCE_STATUS and SYS_STATUS's geofence bits)."""

    enabled: bool
    defined: bool  # zones uploaded, or FENCE_RADIUS > 0
    breached: bool
    breaches: int
    breach_t_s: float | None  # when the latest began (None: never)


@dataclass(frozen=True)
class VehicleSnapshot:
    t_s: float  # the loop's clock (monotonic)
    boot_t_s: float  # when the daemon started, for time_boot_ms
    armed: bool
    mode: Mode
    state: str  # the daemon's waiting / active / fault
    health: VehicleHealth
    eta: tuple[float, float, float] | None = None  # [x_n_m, y_e_m, psi_rad]
    eta_dot: tuple[float, float, float] | None = None  # local-frame velocity [m/s, m/s, rad/s]
    eta_d: tuple[float, float, float] | None = None
    home_xy: tuple[float, float] | None = None
    mission_seq: int = 0
    mission_total: int = 0
    mission_state: int = MISSION_STATE_NO_MISSION
    n_cmd_rps: tuple[float, ...] = ()
    n_limit_rps: float = 100.0
    escs: tuple[EscReading | None, ...] = ()
    loop_load: float = 0.0  # share of the tick budget the control task uses
    battery: BatteryReading | None = None  # None: nothing fresh says what the battery is
    gnss: GnssReading | None = None  # None: no position sample yet
    estimator: EstimatorReading | None = None  # None: not estimating
    fence: FenceReading | None = None


# -- link -> loop --------------------------------------------------------------------------
@dataclass(frozen=True)
class Arm:
    armed: bool
    force: bool = False
    why: str = "ground station"


@dataclass(frozen=True)
class SetMode:
    mode: Mode
    why: str = "ground station"


@dataclass(frozen=True)
class NewMission:
    items: tuple


@dataclass(frozen=True)
class NewFence:
    items: tuple


@dataclass(frozen=True)
class SetMissionCurrent:
    seq: int


@dataclass(frozen=True)
class GuidedTarget:
    x_n_m: float
    y_e_m: float
    psi_rad: float | None = None  # None: keep the heading the leg gives


@dataclass(frozen=True)
class GuidedReference:
    """GUIDED: follow this time-parametrised reference (`reference(t_s)`, optionally
    `observe(nav, t_s)`), from a caller in the same process (the experiment runner)."""

    reference: object


@dataclass(frozen=True)
class ChangeSpeed:
    speed_mps: float


@dataclass(frozen=True)
class NewConfig:
    cfg: object
    key: str


@dataclass(frozen=True)
class ManualSticks:
    t_s: float
    surge: float  # -1..1 of manual_max_force_n
    sway: float
    yaw: float


# -- loop -> link --------------------------------------------------------------------------
@dataclass(frozen=True)
class StatusText:
    severity: int  # MAV_SEVERITY: 0 emergency .. 3 error, 4 warning, 5 notice, 6 info
    text: str


@dataclass(frozen=True)
class ItemReached:
    seq: int


class Inbox:
    """Requests or events from one thread to another, taken all at once by the other."""

    def __init__(self):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()

    def put(self, item) -> None:
        self._queue.put(item)

    def drain(self) -> list:
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out
