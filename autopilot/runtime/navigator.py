"""Which reference the controller follows, by mode: the guidance half of the vehicle modes.

    HOLD, MANUAL  none (the daemon commands zero, or the sticks)
    LOITER        station keeping at the pose the mode began at
    CIRCLE        Experiment I's circle (radius 10 m, 0.2 m/s, clockwise around the local origin),
                  joined at the point nearest the vessel: from Experiment I's start pose it is
                  exactly the paper's reference
    AUTO          the mission (autopilot.guidance.executor), resumed at its current item
    RTL           a mission of one NAV_RETURN_TO_LAUNCH: to home, then station keeping there
    GUIDED        station keeping until a target comes, then to the target and station keeping there

Pure: the daemon passes the estimated state and the time. With a path-speed governor
(autopilot/guidance/governor.py) every reference runs on its path time: beyond capacity the mode's
reference slows along its path, and the daemon reports the capacity after each tick.
"""
from __future__ import annotations

import math
from dataclasses import replace

from autopilot.guidance.governor import PathSpeedGovernor
from autopilot.messages import NavState, Reference
from autopilot.mission import items as mi
from autopilot.guidance.executor import MissionExecutor, MissionSettings
from autopilot.mission.geo import LocalFrame
from autopilot.guidance.legs import Arc, Hold
from autopilot.modes import Mode

CIRCLE_RADIUS_M, CIRCLE_SPEED_MPS = 10.0, 0.2  # Experiment I


def mission_settings(cfg) -> MissionSettings:
    m = cfg.mission
    return MissionSettings(cruise_speed_mps=m.cruise_speed_mps, accel_mps2=m.accel_mps2,
                           turn_rate_radps=m.turn_rate_radps, acceptance_radius_m=m.acceptance_radius_m,
                           done_action=m.done_action)


def _local_item(seq: int, command: int, x_m: float, y_m: float, **params) -> mi.MissionItem:
    return mi.MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=command, x=round(x_m * 1e4),
                          y=round(y_m * 1e4), **params)


class Navigator:
    def __init__(self, frame: LocalFrame, settings: MissionSettings, governor: PathSpeedGovernor | None = None):
        self.frame, self.settings = frame, settings
        self.governor = governor
        self.mode = Mode.HOLD
        self.guidance = None  # a leg or an executor; None: no reference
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

    def enter(self, mode: Mode, nav: NavState | None, t_s: float) -> None:
        t_s = self._path_time(t_s)
        self.mode = mode
        self.guidance = None
        if nav is None or mode in (Mode.HOLD, Mode.MANUAL):
            return
        if mode in (Mode.LOITER, Mode.GUIDED):
            self.guidance = Hold(nav.eta, t0_s=t_s)
        elif mode == Mode.CIRCLE:
            x, y = float(nav.eta[0]), float(nav.eta[1])
            phase = math.atan2(y, x) if math.hypot(x, y) > 1e-9 else 0.0
            self.guidance = Arc((0.0, 0.0), CIRCLE_RADIUS_M, CIRCLE_SPEED_MPS, phase, math.inf, True, t0_s=t_s)
        elif mode == Mode.AUTO:
            if self.mission_finished:
                self.mission_seq, self.mission_finished = 1, False  # AUTO again after the end: from the top
            self.guidance = MissionExecutor(self.mission, self.frame, self.home_xy, self.settings,
                                            start_seq=self.mission_seq)
        elif mode == Mode.RTL:
            if self.home_xy is None:  # mode_refusal keeps RTL out without a home; hold if it slips in
                self.guidance = Hold(nav.eta, t0_s=t_s)
                return
            x, y = self.home_xy
            rtl = [_local_item(0, mi.NAV_WAYPOINT, x, y), _local_item(1, mi.NAV_RETURN_TO_LAUNCH, 0.0, 0.0)]
            self.guidance = MissionExecutor(rtl, self.frame, self.home_xy, self.settings)

    def guided_target(self, x_n_m: float, y_e_m: float, psi_rad: float | None, nav: NavState, t_s: float) -> None:
        t_s = self._path_time(t_s)
        heading = math.nan if psi_rad is None else math.degrees(psi_rad)
        items = [_local_item(0, mi.NAV_WAYPOINT, *(self.home_xy or (0.0, 0.0))),
                 _local_item(1, mi.NAV_LOITER_UNLIM, x_n_m, y_e_m, param4=heading)]
        self.guidance = MissionExecutor(items, self.frame, self.home_xy or (0.0, 0.0), self.settings)
        self.guidance.observe(nav, t_s)

    def set_mission(self, items: list[mi.MissionItem], nav: NavState | None, t_s: float) -> None:
        """A new mission: in AUTO it starts over from item 1 at once."""
        self.mission, self.mission_seq, self.mission_finished = list(items), 1, False
        if self.mode == Mode.AUTO:
            self.enter(Mode.AUTO, nav, t_s) if len(items) > 1 else self.enter(Mode.LOITER, nav, t_s)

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
    def reference(self, nav: NavState, t_s: float) -> Reference | None:
        g = self.guidance
        if g is None:
            return None
        path_t_s = self._path_time(t_s)
        if isinstance(g, MissionExecutor):
            g.observe(nav, path_t_s)
            if self.mode == Mode.AUTO:
                self.mission_seq, self.mission_finished = g.current_seq, g.finished
        ref = g.reference(path_t_s)
        return ref if self.governor is None else self.governor.scale(ref, t_s)

    def leg(self):
        """The leg the reference comes from now (Turn, Line, Hold, Arc), or None."""
        g = self.guidance
        return g.leg if isinstance(g, MissionExecutor) else g

    def events(self) -> list[tuple[str, int]]:
        """Mission events of the stored mission (AUTO only): ("reached", seq), ("finished", seq)."""
        g = self.guidance
        if not isinstance(g, MissionExecutor):
            return []
        events = g.drain_events()
        return events if self.mode == Mode.AUTO else []
