"""AUTO mode: sail a MAVLink mission as a chain of legs (autopilot.guidance.legs). Pure: no I/O,
no clocks; the caller passes the estimated state and the time on every tick.

Each item becomes a short queue of steps (legs to sail, a wait for arrival, an event) when it
starts. Every leg starts at the tick time at which it begins, from the end pose of the leg before
(the vessel's estimated pose at the first tick and after set_current), so the reference is
continuous. What each MAV_CMD means here:

- NAV_WAYPOINT: Turn to the bearing, Line to the point at the cruise speed, wait until the vessel
  is within the acceptance radius (param2; 0/NaN: the default), "reached", Hold param1 s.
- NAV_LOITER_UNLIM / NAV_LOITER_TIME: as a waypoint ("reached" on arrival), then Turn to param4
  degrees if finite, and Hold for ever / for param1 s.
- NAV_LOITER_TURNS: Turn + Line to the nearest point of the circle (radius |param3|, clockwise
  when param3 > 0), Turn to the tangent, Arc for param1 turns, "reached".
- NAV_RETURN_TO_LAUNCH: as a waypoint to home_xy (None: item 0's position); on arrival "reached"
  and "finished", then Hold at home for ever.
- DO_CHANGE_SPEED: param2 m/s is the cruise speed of the legs built from now on (-1: no change).
- DO_JUMP: to item param1, param2 times (-1: for ever), then on past it. The counts start at zero
  with the executor and are kept across set_current (a new executor starts them afresh).
- CONDITION_DELAY: ArduPilot delays the next DO command while the nav command runs; here items
  run one at a time, so "delay the mission state machine" means: hold the current reference
  pose for param1 s, "reached", then the next item.

"reached" is reported for the nav items, RTL and CONDITION_DELAY, not for DO_CHANGE_SPEED or
DO_JUMP (they are executed, not reached).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from autopilot.messages import NavState, Reference
from autopilot.mission import items as mi
from autopilot.mission.geo import LocalFrame
from autopilot.guidance.legs import Arc, Hold, Line, Turn
from autopilot.model import wrap_angle

DONE_ACTIONS = ("loiter", "hold")
# Closer than this to a leg's target, the transit legs are left out: there is no bearing worth
# turning to, and the controller takes a step this small in its stride.
_SAME_POINT_M = 0.05


@dataclass(frozen=True)
class MissionSettings:
    cruise_speed_mps: float = 0.2
    accel_mps2: float = 0.02
    turn_rate_radps: float = 0.1
    acceptance_radius_m: float = 0.5
    done_action: str = "loiter"  # after the last item: "loiter" holds the last pose, "hold" stops the thrusters

    def __post_init__(self):
        for name in ("cruise_speed_mps", "turn_rate_radps", "acceptance_radius_m"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)}")
        if not self.accel_mps2 > 0:
            raise ValueError(f"accel_mps2 must be > 0, got {self.accel_mps2}")
        if self.done_action not in DONE_ACTIONS:
            raise ValueError(f"done_action must be one of {DONE_ACTIONS}, got {self.done_action!r}")


# An item's steps: legs (_LegFactory, started when their turn comes), arrivals and events.
@dataclass(frozen=True)
class _Arrive:
    """Hold the pose until the vessel's estimate is within radius_m of xy_m."""
    xy_m: tuple[float, float]
    radius_m: float


@dataclass(frozen=True)
class _Event:
    name: str  # "reached" or "finished"


class MissionExecutor:
    def __init__(self, items, frame: LocalFrame, home_xy, settings: MissionSettings = MissionSettings(),
                 start_seq: int = 1):
        self.items = list(items)
        if start_seq < 1:
            raise ValueError(f"start_seq must be >= 1 (item 0 is home), got {start_seq}")
        self.frame = frame
        self.home_xy_m = None if home_xy is None else (float(home_xy[0]), float(home_xy[1]))
        self.settings = settings
        self.cruise_speed_mps = settings.cruise_speed_mps
        self.current_seq = int(start_seq)
        self.finished = False
        self._jumps_done: dict[int, int] = {}  # DO_JUMP seq -> jumps made
        self._events: list[tuple[str, int]] = []
        self._next_seq = self.current_seq + 1  # the item after the current one (DO_JUMP changes it)
        self._steps: deque = deque()  # the current item's steps still to come
        self._leg = None  # the leg being sailed; None before the first observe and once stopped
        self._arrive: _Arrive | None = None  # the arrival the current leg (a Hold) waits for
        self._over = False  # the current leg is over (sticky until the next leg starts)
        self._pose: np.ndarray | None = None  # end pose of the last leg started
        self._stopped = False  # finished with done_action "hold": no reference

    # -- the tick interface ------------------------------------------------------------------

    def observe(self, nav: NavState, t_s: float) -> None:
        """Advance the state machine to t_s; nav is the estimated state (for arrival checks)."""
        if self._leg is None and not self._stopped:
            if not np.all(np.isfinite(nav.eta)):
                return  # no estimate to start from yet
            self._begin(self.current_seq, nav, t_s)
        # Bounded, so that a DO_JUMP loop without a nav item cannot hang a tick.
        for _ in range(4 * len(self.items) + 16):
            if self._stopped:
                return
            if not self._over:
                self._over = self._leg_over(nav, t_s)
                if not self._over:
                    return
            if self._steps:
                self._run_step(self._steps.popleft(), t_s)
            else:
                self._start_item(self._next_seq)

    def reference(self, t_s: float) -> Reference | None:
        """The reference at t_s; None: thrusters off (finished with done_action "hold")."""
        if self._stopped:
            return None
        if self._leg is None:
            raise RuntimeError("MissionExecutor.reference before the first observe")
        return self._leg.reference(t_s)

    def set_current(self, seq: int, nav: NavState, t_s: float) -> bool:
        """Go to item seq now (MISSION_SET_CURRENT), from the vessel's estimated pose. The item
        already being sailed is left alone (False): restarting its leg on every repeat of the
        request would stop the vessel's progress."""
        if not 1 <= seq < len(self.items):
            raise ValueError(f"no mission item {seq} to go to (items 1..{len(self.items) - 1})")
        if seq == self.current_seq and self._leg is not None and not self.finished and not self._stopped:
            return False
        self._begin(seq, nav, t_s)
        self.observe(nav, t_s)  # run its DO items and empty legs now
        return True

    def update_params(self, settings: MissionSettings) -> None:
        """New settings between ticks: the legs still to be built use them; the one being sailed
        keeps its own (a leg's speed profile cannot change under it without a jump)."""
        self.settings, self.cruise_speed_mps = settings, settings.cruise_speed_mps

    @property
    def leg(self):
        """The leg being sailed (Turn, Line, Hold, Arc), None before the start and once stopped."""
        return self._leg

    def drain_events(self) -> list[tuple[str, int]]:
        events, self._events = self._events, []
        return events

    # -- the state machine -------------------------------------------------------------------

    def _begin(self, seq: int, nav: NavState, t_s: float) -> None:
        """Restart at item seq from the estimated pose (held until the item's first leg)."""
        if not np.all(np.isfinite(nav.eta)):
            raise ValueError(f"the mission needs a finite estimated pose to start from, got {nav.eta}")
        self.finished = self._stopped = False
        self._pose = np.array(nav.eta, dtype=float)
        self._pose[2] = wrap_angle(self._pose[2])
        self._steps.clear()
        self._arrive = None
        self._leg, self._over = Hold(self._pose, t0_s=t_s), True
        self._start_item(seq)

    def _leg_over(self, nav: NavState, t_s: float) -> bool:
        if self._arrive is not None:
            dx, dy = nav.eta[0] - self._arrive.xy_m[0], nav.eta[1] - self._arrive.xy_m[1]
            return bool(math.hypot(dx, dy) <= self._arrive.radius_m)
        return self._leg.done(t_s)

    def _run_step(self, step, t_s: float) -> None:
        if isinstance(step, _Event):  # instant: the leg before stays over
            self._events.append((step.name, self.current_seq))
            self.finished = self.finished or step.name == "finished"
            return
        if isinstance(step, _Arrive):
            self._leg, self._arrive = Hold(self._pose, t0_s=t_s), step
        else:
            self._leg, self._arrive = step(t_s), None
        self._pose = self._leg.end_pose
        self._over = False

    def _start_item(self, seq: int) -> None:
        """Queue item seq's steps; DO items have none (observe then moves on at once)."""
        if self.finished:  # after RTL: hold at home for ever
            self._add_leg(Hold, self._planned_pose())
            return
        if seq >= len(self.items):
            self._finish()
            return
        self.current_seq, self._next_seq = seq, seq + 1
        item = self.items[seq]
        c = item.command
        if c == mi.DO_CHANGE_SPEED:
            if item.param2 != -1 and item.param2 > 0:
                self.cruise_speed_mps = float(item.param2)
        elif c == mi.DO_JUMP:
            target, repeats = int(item.param1), int(item.param2)
            done = self._jumps_done.get(seq, 0)
            if repeats == -1 or done < repeats:
                self._jumps_done[seq] = done + 1
                self._next_seq = target
        elif c == mi.CONDITION_DELAY:
            self._hold_for(_finite_or(item.param1, 0.0))
            self._steps.append(_Event("reached"))
        elif c == mi.NAV_WAYPOINT:
            self._go_to(self.frame.item_position(item), _radius_or(item.param2, self.settings.acceptance_radius_m))
            self._steps.append(_Event("reached"))
            self._hold_for(_finite_or(item.param1, 0.0))
        elif c in (mi.NAV_LOITER_UNLIM, mi.NAV_LOITER_TIME):
            self._go_to(self.frame.item_position(item), self.settings.acceptance_radius_m)
            self._steps.append(_Event("reached"))
            if math.isfinite(item.param4):
                self._turn_to(math.radians(item.param4))
            self._hold_for(math.inf if c == mi.NAV_LOITER_UNLIM else _finite_or(item.param1, 0.0))
        elif c == mi.NAV_LOITER_TURNS:
            self._loiter_turns(self.frame.item_position(item), float(item.param1), float(item.param3))
            self._steps.append(_Event("reached"))
        elif c == mi.NAV_RETURN_TO_LAUNCH:
            self._go_to(self._home_xy(), self.settings.acceptance_radius_m)
            self._steps.append(_Event("reached"))
            self._steps.append(_Event("finished"))
        else:
            raise ValueError(f"mission item {item.describe()}: command {c} is not supported")

    def _home_xy(self) -> tuple[float, float]:
        """home_xy; without one, item 0's position (the home ArduPilot keeps there); without
        that, where the vessel is bound anyway (RTL then only finishes the mission)."""
        if self.home_xy_m is not None:
            return self.home_xy_m
        if self.items:
            x, y = self.frame.item_position(self.items[0])
            if math.isfinite(x) and math.isfinite(y):
                return x, y
        pose = self._planned_pose()
        return float(pose[0]), float(pose[1])

    def _finish(self) -> None:
        self._events.append(("finished", self.current_seq))
        self.finished = True
        if self.settings.done_action == "hold":
            self._stopped, self._leg = True, None
        else:
            self._add_leg(Hold, self._planned_pose())

    # -- building an item's steps; each leg is planned from the end pose of the one before ---

    def _planned_pose(self) -> np.ndarray:
        for step in reversed(self._steps):
            if isinstance(step, _LegFactory):
                return step.end_pose
        return self._pose

    def _add_leg(self, cls, *args, end_pose=None, **kwargs) -> None:
        self._steps.append(_LegFactory(cls, args, kwargs, end_pose if end_pose is not None else args[0]))

    def _turn_to(self, psi_rad: float) -> None:
        start = self._planned_pose()
        end = np.array([start[0], start[1], wrap_angle(psi_rad)])
        self._add_leg(Turn, start, psi_rad, self.settings.turn_rate_radps, end_pose=end)

    def _transit(self, xy_m) -> None:
        """Turn to the bearing, then Line there; nothing when already there."""
        start = self._planned_pose()
        dx, dy = xy_m[0] - start[0], xy_m[1] - start[1]
        if math.hypot(dx, dy) <= _SAME_POINT_M:
            return
        bearing = math.atan2(dy, dx)
        self._turn_to(bearing)
        self._add_leg(Line, (start[0], start[1]), xy_m, self.cruise_speed_mps, self.settings.accel_mps2, bearing,
                      end_pose=np.array([xy_m[0], xy_m[1], bearing]))

    def _go_to(self, xy_m, radius_m: float) -> None:
        xy_m = (float(xy_m[0]), float(xy_m[1]))
        self._transit(xy_m)
        self._steps.append(_Arrive(xy_m, radius_m))

    def _hold_for(self, duration_s: float) -> None:
        if duration_s > 0:
            self._add_leg(Hold, self._planned_pose(), duration_s)

    def _loiter_turns(self, center_xy, turns: float, signed_radius_m: float) -> None:
        """Enter the circle at the point nearest the planned pose (the reference's end, which is the
        vessel's estimate when the item is the first after a start or set_current), then sail."""
        radius_m, clockwise = abs(signed_radius_m), signed_radius_m > 0
        start = self._planned_pose()
        phase = math.atan2(start[1] - center_xy[1], start[0] - center_xy[0])
        self._transit((center_xy[0] + radius_m * math.cos(phase), center_xy[1] + radius_m * math.sin(phase)))
        self._turn_to(phase + (math.pi / 2 if clockwise else -math.pi / 2))  # the tangent
        arc_args = (center_xy, radius_m, self.cruise_speed_mps, phase, turns, clockwise)
        self._add_leg(Arc, *arc_args, end_pose=Arc(*arc_args).end_pose)


class _LegFactory:
    """A leg waiting for its start time; its end pose is known in advance, to plan the next."""

    def __init__(self, cls, args, kwargs, end_pose):
        self.cls, self.args, self.kwargs, self.end_pose = cls, args, kwargs, np.array(end_pose, dtype=float)

    def __call__(self, t0_s: float):
        return self.cls(*self.args, t0_s=t0_s, **self.kwargs)


def _finite_or(value: float, default: float) -> float:
    return float(value) if math.isfinite(value) else default


def _radius_or(value: float, default: float) -> float:
    return float(value) if math.isfinite(value) and value > 0 else default
