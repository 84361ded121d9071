"""The vehicle modes as objects, and the navigator that holds them (ArduPilot Rover's `Mode`:
`enter()`, `update()`, `exit()`, one class per mode). A mode owns its reference:

    MANUAL        the ground station's sticks as force demands, open loop (OpenLoop: no controller)
    HOLD          none (the daemon commands zero)
    LOITER        station keeping at the pose the mode began at
    CIRCLE        Experiment I's circle (radius 10 m, 0.2 m/s, clockwise around the local origin),
                  joined at the point nearest the vessel: from Experiment I's start pose it is
                  exactly the paper's reference
    AUTO          the mission (autopilot.guidance.executor), resumed at its current item
    RTL           a mission of one NAV_RETURN_TO_LAUNCH: to home, then station keeping there
    GUIDED        station keeping until a target comes, then to the target and station keeping there

The commander (autopilot/runtime/commander.py) decides which mode runs; the navigator enters it
and calls its `update()` once a tick. Pure: the daemon passes the estimated state and the time.
With a path-speed governor (autopilot/guidance/governor.py) every reference runs on its path
time: beyond capacity the mode's reference slows along its path, and the daemon reports the
capacity after each tick.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from autopilot.allocation import PseudoInverseAllocator, saturate, thrust_to_shaft_speed
from autopilot.guidance.governor import PathSpeedGovernor
from autopilot.messages import NavState, Reference
from autopilot.mission import items as mi
from autopilot.guidance.executor import MissionExecutor, MissionSettings
from autopilot.mission.geo import LocalFrame
from autopilot.guidance.legs import Arc, Hold
from autopilot.modes import Mode

CIRCLE_RADIUS_M, CIRCLE_SPEED_MPS = 10.0, 0.2  # Experiment I
MANUAL_TIMEOUT_S = 1.0  # sticks older than this count as released


@dataclass(frozen=True)
class OpenLoop:
    """A mode's output that goes to the thrusters as it is (MANUAL): shaft speeds, rev/s."""

    n_rps: np.ndarray


class ManualMap:
    """MANUAL's stick map: stick fractions -> force demand -> shaft speeds, open loop, through the
    pseudo-inverse and the nominal thruster map (the paper's K_T): no controller, no learning."""

    def __init__(self, cfg):
        self.max_force = np.array(cfg.mavlink.manual_max_force_n)
        self.allocator = PseudoInverseAllocator(np.array(cfg.thrusters.configuration))
        self.gain = np.array(cfg.pid.k_t_assumed) * cfg.vessel.rho_kgpm3 * np.asarray(cfg.thrusters.diameter_m) ** 4
        self.limit_rps = min(cfg.plant.max_shaft_speed_rps, cfg.esc.full_scale_rps)

    def shaft_speeds(self, sticks) -> np.ndarray:
        if sticks is None:
            return np.zeros(len(self.gain))
        tau = self.max_force * np.array([sticks.surge, sticks.sway, sticks.yaw])
        n_rps, _ = saturate(thrust_to_shaft_speed(self.allocator.allocate(tau), self.gain), self.limit_rps)
        return n_rps


def mission_settings(cfg) -> MissionSettings:
    m = cfg.mission
    return MissionSettings(cruise_speed_mps=m.cruise_speed_mps, accel_mps2=m.accel_mps2,
                           turn_rate_radps=m.turn_rate_radps, acceptance_radius_m=m.acceptance_radius_m,
                           done_action=m.done_action)


def _local_item(seq: int, command: int, x_m: float, y_m: float, **params) -> mi.MissionItem:
    return mi.MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=command, x=round(x_m * 1e4),
                          y=round(y_m * 1e4), **params)


class VehicleMode:
    """One mode. `enter` starts its reference from where the vessel is (nav) at path time t_s;
    `update` gives this tick's output: a Reference for the controller, an OpenLoop command, or
    None (zero thrust); `exit` drops what it held."""

    number: Mode

    def __init__(self, navigator: "Navigator"):
        self.navigator = navigator  # the shared mission, home and settings
        self.guidance = None  # the leg or executor the reference comes from; None: no reference

    def enter(self, nav: NavState, t_s: float) -> None:
        self.guidance = None

    def update(self, nav: NavState, t_s: float):
        return None if self.guidance is None else self.guidance.reference(t_s)

    def exit(self) -> None:
        self.guidance = None


class ManualMode(VehicleMode):
    number = Mode.MANUAL

    def __init__(self, navigator, stick_map: ManualMap | None):
        super().__init__(navigator)
        self.stick_map = stick_map
        self.sticks = None  # the latest ManualSticks (t_s on the loop's clock)

    def update(self, nav: NavState, t_s: float):
        if self.stick_map is None:
            return None
        sticks = self.sticks if self.sticks and t_s - self.sticks.t_s <= MANUAL_TIMEOUT_S else None
        return OpenLoop(self.stick_map.shaft_speeds(sticks))


class HoldMode(VehicleMode):
    number = Mode.HOLD


class LoiterMode(VehicleMode):
    number = Mode.LOITER

    def enter(self, nav: NavState, t_s: float) -> None:
        self.guidance = Hold(nav.eta, t0_s=t_s)


class CircleMode(VehicleMode):
    number = Mode.CIRCLE

    def enter(self, nav: NavState, t_s: float) -> None:
        x, y = float(nav.eta[0]), float(nav.eta[1])
        phase = math.atan2(y, x) if math.hypot(x, y) > 1e-9 else 0.0
        self.guidance = Arc((0.0, 0.0), CIRCLE_RADIUS_M, CIRCLE_SPEED_MPS, phase, math.inf, True, t0_s=t_s)


class _MissionMode(VehicleMode):
    def update(self, nav: NavState, t_s: float):
        g = self.guidance
        if g is None:
            return None
        g.observe(nav, t_s)
        return g.reference(t_s)


class AutoMode(_MissionMode):
    number = Mode.AUTO

    def enter(self, nav: NavState, t_s: float) -> None:
        n = self.navigator
        if n.mission_finished:
            n.mission_seq, n.mission_finished = 1, False  # AUTO again after the end: from the top
        self.guidance = MissionExecutor(n.mission, n.frame, n.home_xy, n.settings, start_seq=n.mission_seq)

    def update(self, nav: NavState, t_s: float):
        ref = super().update(nav, t_s)
        if self.guidance is not None:
            self.navigator.mission_seq, self.navigator.mission_finished = self.guidance.current_seq, self.guidance.finished
        return ref


class RtlMode(_MissionMode):
    number = Mode.RTL

    def enter(self, nav: NavState, t_s: float) -> None:
        n = self.navigator
        if n.home_xy is None:  # the commander keeps RTL out without a home; hold if it slips in
            self.guidance = Hold(nav.eta, t0_s=t_s)
            return
        x, y = n.home_xy
        rtl = [_local_item(0, mi.NAV_WAYPOINT, x, y), _local_item(1, mi.NAV_RETURN_TO_LAUNCH, 0.0, 0.0)]
        self.guidance = MissionExecutor(rtl, n.frame, n.home_xy, n.settings)

    def update(self, nav: NavState, t_s: float):
        g = self.guidance
        return g.reference(t_s) if isinstance(g, Hold) else super().update(nav, t_s)


class _Followed:
    """Any time-parametrised guidance, as GUIDED follows it."""

    def __init__(self, guidance):
        self.guidance = guidance
        self.observe = getattr(guidance, "observe", None) or (lambda nav, t_s: None)
        self.reference = guidance.reference
        self.leg = getattr(guidance, "leg", guidance)


class GuidedMode(_MissionMode):
    number = Mode.GUIDED

    def enter(self, nav: NavState, t_s: float) -> None:
        self.guidance = Hold(nav.eta, t0_s=t_s)

    def update(self, nav: NavState, t_s: float):
        g = self.guidance
        return g.reference(t_s) if isinstance(g, Hold) else super().update(nav, t_s)

    def follow(self, reference) -> None:
        """A whole reference to follow (reference(t_s), optionally observe(nav, t_s)) instead of a target."""
        self.guidance = _Followed(reference)

    def target(self, x_n_m: float, y_e_m: float, psi_rad: float | None, nav: NavState, t_s: float) -> None:
        n = self.navigator
        heading = math.nan if psi_rad is None else math.degrees(psi_rad)
        items = [_local_item(0, mi.NAV_WAYPOINT, *(n.home_xy or (0.0, 0.0))),
                 _local_item(1, mi.NAV_LOITER_UNLIM, x_n_m, y_e_m, param4=heading)]
        self.guidance = MissionExecutor(items, n.frame, n.home_xy or (0.0, 0.0), n.settings)
        self.guidance.observe(nav, t_s)


class Navigator:
    def __init__(self, frame: LocalFrame, settings: MissionSettings, governor: PathSpeedGovernor | None = None,
                 stick_map: ManualMap | None = None):
        self.frame, self.settings = frame, settings
        self.governor = governor
        self.modes: dict[Mode, VehicleMode] = {m.number: m for m in (
            ManualMode(self, stick_map), HoldMode(self), LoiterMode(self), CircleMode(self), AutoMode(self),
            RtlMode(self), GuidedMode(self))}
        self.current: VehicleMode = self.modes[Mode.HOLD]
        self.mission: list[mi.MissionItem] = []
        self.mission_seq = 1  # the current item of the stored mission, kept across modes
        self.mission_finished = False
        self.home_xy: tuple[float, float] | None = None

    # -- mode changes ------------------------------------------------------------------------
    def _path_time(self, t_s: float) -> float:
        return t_s if self.governor is None else self.governor.path_time(t_s)

    def note_capacity(self, beyond_capacity: bool, dt_s: float) -> None:
        """After each tick: whether the demand was beyond the thrusters' capacity."""
        if self.governor is not None:
            self.governor.note_capacity(beyond_capacity, dt_s)

    @property
    def mode(self) -> Mode:
        return self.current.number

    @property
    def guidance(self):
        """The running mode's leg or executor (None: no reference)."""
        return self.current.guidance

    def enter(self, mode: Mode, nav: NavState | None, t_s: float) -> None:
        """Leave the running mode and enter `mode` from where the vessel is; without an estimate
        (disarmed) it holds no reference until it is entered again."""
        self.current.exit()
        self.current = self.modes[mode]
        if nav is not None:
            self.current.enter(nav, self._path_time(t_s))

    def guided_target(self, x_n_m: float, y_e_m: float, psi_rad: float | None, nav: NavState, t_s: float) -> None:
        self.modes[Mode.GUIDED].target(x_n_m, y_e_m, psi_rad, nav, self._path_time(t_s))

    def set_mission(self, items: list[mi.MissionItem]) -> None:
        """A new mission, from item 1 (in AUTO the commander re-enters AUTO: it starts over at once)."""
        self.mission, self.mission_seq, self.mission_finished = list(items), 1, False

    def set_current(self, seq: int, nav: NavState | None, t_s: float) -> bool:
        """The mission's current item; False when it already was (and is running): nothing changes."""
        if self.mode == Mode.AUTO and isinstance(self.guidance, MissionExecutor) and nav is not None:
            changed = self.guidance.set_current(seq, nav, self._path_time(t_s))
        else:
            changed = (seq, False) != (self.mission_seq, self.mission_finished)
        self.mission_seq, self.mission_finished = seq, False
        return changed

    def update_params(self, cfg) -> None:
        """WP_SPEED, WP_RADIUS, ... between ticks: the running mission takes them from its next leg."""
        self.settings = mission_settings(cfg)
        if isinstance(self.guidance, MissionExecutor):
            self.guidance.update_params(self.settings)

    def params_in_use(self) -> dict:
        g = self.guidance
        s = g.settings if isinstance(g, MissionExecutor) else self.settings
        speed = g.cruise_speed_mps if isinstance(g, MissionExecutor) else s.cruise_speed_mps
        return {"mission.cruise_speed_mps": speed, "mission.acceptance_radius_m": s.acceptance_radius_m,
                "mission.accel_mps2": s.accel_mps2, "mission.turn_rate_radps": s.turn_rate_radps,
                "mission.done_action": s.done_action}

    def change_speed(self, speed_mps: float) -> None:
        self.settings = replace(self.settings, cruise_speed_mps=speed_mps)
        if isinstance(self.guidance, MissionExecutor):
            self.guidance.cruise_speed_mps = speed_mps

    # -- every tick --------------------------------------------------------------------------
    def update(self, nav: NavState, t_s: float) -> Reference | OpenLoop | None:
        """The running mode's output this tick (called once a tick, armed)."""
        out = self.current.update(nav, self._path_time(t_s))
        if isinstance(out, Reference) and self.governor is not None:
            return self.governor.scale(out, t_s)
        return out

    def reference(self, nav: NavState, t_s: float) -> Reference | None:
        """The reference the controller follows this tick (None: none, or an open-loop mode)."""
        out = self.update(nav, t_s)
        return out if isinstance(out, Reference) else None

    def leg(self):
        """The leg the reference comes from now (Turn, Line, Hold, Arc), or None."""
        g = self.guidance
        return g.leg if isinstance(g, (MissionExecutor, _Followed)) else g

    def events(self) -> list[tuple[str, int]]:
        """Mission events of the stored mission (AUTO only): ("reached", seq), ("finished", seq)."""
        g = self.guidance
        if not isinstance(g, MissionExecutor):
            return []
        events = g.drain_events()
        return events if self.mode == Mode.AUTO else []
