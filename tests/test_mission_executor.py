"""Mission execution for AUTO mode: the legs, each item's meaning, and one mission sailed in the
closed loop."""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.guidance.legs import Arc
from autopilot.messages import NavState
from autopilot.mission import items as mi
from autopilot.guidance.executor import MissionExecutor, MissionSettings
from autopilot.mission.geo import LocalFrame
from autopilot.guidance.legs import Hold, Line, Turn
from autopilot.model import wrap_angle

FRAME = LocalFrame(63.43, 10.39)
DT_S = 0.05


def local(seq, x_n_m, y_e_m, command=mi.NAV_WAYPOINT, **params) -> mi.MissionItem:
    return mi.MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=command, x=round(x_n_m * 1e4),
                          y=round(y_e_m * 1e4), **params)


def do(seq, command, **params) -> mi.MissionItem:
    return mi.MissionItem(seq=seq, frame=mi.FRAME_MISSION, command=command, **params)


def nav_at(pose, t_s=0.0) -> NavState:
    return NavState(t_s=t_s, eta=np.array(pose, dtype=float), nu=np.zeros(3))


def samples(leg, t0_s, t1_s, dt_s=0.01):
    t = t0_s + dt_s * np.arange(int(round((t1_s - t0_s) / dt_s)) + 1)
    refs = [leg.reference(float(ti)) for ti in t]
    return t, np.array([r.eta_d for r in refs]), np.array([r.eta_d_dot for r in refs])


class Sail:
    """Drive an executor with a vessel that is exactly where the reference is (or offset_m off)."""

    def __init__(self, executor, pose0=(0.0, 0.0, 0.0), offset_m=(0.0, 0.0)):
        self.ex, self.offset_m = executor, np.array([offset_m[0], offset_m[1], 0.0])
        self.pose = np.array(pose0, dtype=float)
        self.tick = 0
        self.events: list[tuple[float, str, int]] = []
        self.t_s, self.eta_d, self.eta_d_dot, self.seq, self.kinds = [], [], [], [], []

    def now(self) -> float:
        return self.tick * DT_S

    def run(self, duration_s: float):
        for _ in range(int(round(duration_s / DT_S))):
            t_s = self.now()
            self.ex.observe(nav_at(self.pose + self.offset_m, t_s), t_s)
            self.events += [(t_s, name, seq) for name, seq in self.ex.drain_events()]
            ref = self.ex.reference(t_s)
            self.t_s.append(t_s)
            self.seq.append(self.ex.current_seq)
            self.kinds.append(type(self.ex.leg).__name__ if ref is not None else None)
            if ref is None:
                self.eta_d.append(np.full(3, np.nan))
                self.eta_d_dot.append(np.full(3, np.nan))
            else:
                self.eta_d.append(ref.eta_d)
                self.eta_d_dot.append(ref.eta_d_dot)
                self.pose = ref.eta_d.copy()
            self.tick += 1
        return self

    def arrays(self):
        return np.array(self.t_s), np.array(self.eta_d), np.array(self.eta_d_dot)

    def reached(self) -> list[int]:
        return [seq for _, name, seq in self.events if name == "reached"]

    def event_time(self, name: str, seq: int) -> float:
        return next(t for t, n, s in self.events if (n, s) == (name, seq))

    def assert_continuous(self, max_speed_mps=0.5, max_rate_radps=0.5):
        _, eta_d, _ = self.arrays()
        ok = ~np.isnan(eta_d[:, 0])
        steps = np.diff(eta_d[ok], axis=0)
        assert np.max(np.hypot(steps[:, 0], steps[:, 1]), initial=0.0) <= max_speed_mps * DT_S + 1e-9
        heading_steps = np.abs([wrap_angle(d) for d in steps[:, 2]])
        assert np.max(heading_steps, initial=0.0) <= max_rate_radps * DT_S + 1e-9


# ---------------------------------------------------------------------------------------------
# legs

def test_turn_goes_the_short_way_round_at_the_rate():
    turn = Turn((1.0, 2.0, 3.0), -3.0, 0.1, t0_s=5.0)
    delta = 2 * math.pi - 6.0  # +0.283 rad through pi, not -6 rad
    assert turn.duration_s == pytest.approx(delta / 0.1)
    t, eta_d, eta_d_dot = samples(turn, 4.0, 5.0 + turn.duration_s + 1.0)
    assert np.all(eta_d[:, :2] == [1.0, 2.0])
    assert np.all(eta_d_dot[:, :2] == 0.0)
    heading_steps = np.array([wrap_angle(d) for d in np.diff(eta_d[:, 2])])
    assert np.all(heading_steps >= 0) and np.max(heading_steps) <= 0.1 * 0.01 + 1e-12
    moving = (t >= 5.0) & (t < 5.0 + turn.duration_s)
    assert np.all(eta_d_dot[moving, 2] == 0.1) and np.all(eta_d_dot[~moving, 2] == 0.0)
    assert eta_d[0, 2] == 3.0 and eta_d[-1, 2] == -3.0
    assert not turn.done(5.0 + turn.duration_s - 1e-6) and turn.done(5.0 + turn.duration_s)
    assert np.all(np.abs(eta_d[:, 2]) <= math.pi)


def test_turn_to_the_same_heading_is_done_at_once():
    turn = Turn((0.0, 0.0, 1.0), 1.0 + 2 * math.pi, 0.1, t0_s=2.0)
    assert turn.duration_s == pytest.approx(0.0, abs=1e-12) and turn.done(2.0)
    assert turn.reference(2.0).eta_d[2] == pytest.approx(1.0)


@pytest.mark.parametrize("length_m, triangular", [(5.0, False), (0.5, True)])
def test_line_speed_profile_is_accel_limited_and_consistent(length_m, triangular):
    speed, accel = 0.2, 0.02
    bearing = math.radians(30)
    start = np.array([1.0, -2.0])
    end = start + length_m * np.array([math.cos(bearing), math.sin(bearing)])
    line = Line(start, end, speed, accel, bearing, t0_s=3.0)
    if triangular:
        assert length_m < speed ** 2 / accel
        assert line.peak_speed_mps == pytest.approx(math.sqrt(accel * length_m))
        assert line.duration_s == pytest.approx(2 * math.sqrt(length_m / accel))
    else:
        assert line.peak_speed_mps == speed
        assert line.duration_s == pytest.approx(length_m / speed + speed / accel)
    dt = 0.01
    t, eta_d, eta_d_dot = samples(line, 2.0, 3.0 + line.duration_s + 2.0, dt)
    speed_along = np.hypot(eta_d_dot[:, 0], eta_d_dot[:, 1])
    assert np.max(speed_along) <= line.peak_speed_mps + 1e-12
    assert np.max(speed_along) == pytest.approx(line.peak_speed_mps, rel=1e-2)
    assert np.max(np.abs(np.diff(speed_along))) <= accel * dt + 1e-12
    # eta_d_dot is the derivative of eta_d: the midpoint rule matches it to O(dt^2 * jerk)
    numeric = np.diff(eta_d[:, :2], axis=0) / dt
    mid = 0.5 * (eta_d_dot[1:, :2] + eta_d_dot[:-1, :2])
    assert np.max(np.abs(numeric - mid)) < 1e-9
    # the velocity points along the segment; the heading is the bearing throughout
    moving = speed_along > 0
    assert np.allclose(np.arctan2(eta_d_dot[moving, 1], eta_d_dot[moving, 0]), bearing)
    assert np.all(eta_d[:, 2] == bearing) and np.all(eta_d_dot[:, 2] == 0.0)
    # at rest before, exactly at the end after
    assert np.all(eta_d[t <= 3.0, :2] == start) and speed_along[0] == 0.0
    assert np.all(eta_d[t >= 3.0 + line.duration_s, :2] == end) and speed_along[-1] == 0.0
    assert not line.done(3.0 + line.duration_s - 1e-6) and line.done(3.0 + line.duration_s)


def test_line_of_zero_length_and_instant_acceleration():
    empty = Line((1.0, 1.0), (1.0, 1.0), 0.2, 0.02, 0.5, t0_s=1.0)
    assert empty.duration_s == 0.0 and empty.done(1.0)
    assert np.all(empty.reference(1.0).eta_d == [1.0, 1.0, 0.5])
    instant = Line((0.0, 0.0), (2.0, 0.0), 0.2, math.inf, 0.0)
    assert instant.duration_s == pytest.approx(10.0)
    assert instant.reference(1e-6).eta_d_dot[0] == 0.2


def test_hold_is_constant_and_ends_after_its_duration():
    hold = Hold((1.0, 2.0, 0.3), 4.0, heading_free=True, t0_s=10.0)
    refs = [hold.reference(t) for t in (10.0, 12.0, 20.0)]
    assert all(np.all(r.eta_d == [1.0, 2.0, 0.3]) and np.all(r.eta_d_dot == 0) and r.heading_free for r in refs)
    assert not hold.done(13.999) and hold.done(14.0)
    assert not Hold((0.0, 0.0, 0.0), t0_s=0.0).done(1e12)


@pytest.mark.parametrize("turns", [math.inf, 3.0])
def test_arc_equals_the_experiment_circle(turns):
    # The HIL demo compares its circle with the in-process Experiment I circle.
    circle = Arc.circle(radius_m=10.0, speed_mps=0.2)
    t0 = 7.3
    arc = Arc((0.0, 0.0), 10.0, 0.2, 0.0, turns, clockwise=True, t0_s=t0)
    for t in np.linspace(t0, t0 + 600.0, 2001):
        a, c = arc.reference(float(t)), circle.reference(float(t) - t0)
        assert np.max(np.abs(a.eta_d - c.eta_d)) <= 1e-12
        assert np.max(np.abs(a.eta_d_dot - c.eta_d_dot)) <= 1e-12


def test_arc_counter_clockwise_fractional_turns():
    center, radius, speed = (2.0, -1.0), 3.0, 0.3
    arc = Arc(center, radius, speed, 0.5, 0.25, clockwise=False, t0_s=1.0)
    assert arc.duration_s == pytest.approx(0.25 * 2 * math.pi * radius / speed)
    dt = 0.01
    t, eta_d, eta_d_dot = samples(arc, 1.0, 1.0 + arc.duration_s + 1.0, dt)
    on = t < 1.0 + arc.duration_s
    r = np.hypot(eta_d[:, 0] - center[0], eta_d[:, 1] - center[1])
    assert np.allclose(r, radius)
    phase = np.unwrap(np.arctan2(eta_d[:, 1] - center[1], eta_d[:, 0] - center[0]))
    assert np.all(np.diff(phase) <= 1e-12)  # counter-clockwise: phase decreasing
    assert phase[-1] == pytest.approx(0.5 - 0.25 * 2 * math.pi)
    assert np.allclose(np.hypot(eta_d_dot[on, 0], eta_d_dot[on, 1]), speed)
    assert np.allclose(eta_d[on, 2], np.arctan2(eta_d_dot[on, 1], eta_d_dot[on, 0]))
    assert np.all(eta_d_dot[on, 2] == -speed / radius) and np.all(eta_d_dot[~on] == 0.0)
    numeric = np.diff(eta_d[on, :2], axis=0) / dt
    assert np.max(np.abs(numeric - 0.5 * (eta_d_dot[on][1:, :2] + eta_d_dot[on][:-1, :2]))) < 1e-6
    assert np.allclose(eta_d[-1], arc.end_pose) and arc.done(1.0 + arc.duration_s)


# ---------------------------------------------------------------------------------------------
# the executor, with a vessel on its reference

SETTINGS = MissionSettings()  # 0.2 m/s, 0.02 m/s^2, 0.1 rad/s, 0.5 m


def line_s(length_m, speed=0.2, accel=0.02):
    return Line((0.0, 0.0), (length_m, 0.0), speed, accel, 0.0).duration_s


def test_waypoints_turn_line_reach_and_hold():
    items = [local(0, 0, 0), local(1, 4, 0), local(2, 4, 3, param1=5.0), local(3, 0, 3)]
    ex = MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS)
    sail = Sail(ex).run(150.0)
    assert sail.reached() == [1, 2, 3]
    assert sail.events[-1][1:] == ("finished", 3) and ex.finished
    t1 = sail.event_time("reached", 1)
    t2 = sail.event_time("reached", 2)
    t3 = sail.event_time("reached", 3)
    quarter_turn_s = (math.pi / 2) / SETTINGS.turn_rate_radps
    assert t1 == pytest.approx(line_s(4.0), abs=DT_S)  # already heading north: no turn
    assert t2 - t1 == pytest.approx(quarter_turn_s + line_s(3.0), abs=2 * DT_S)
    assert t3 - t2 == pytest.approx(5.0 + quarter_turn_s + line_s(4.0), abs=3 * DT_S)
    t, eta_d, _ = sail.arrays()
    at_2 = (t >= t2) & (t < t2 + 5.0)
    assert np.allclose(eta_d[at_2], [4.0, 3.0, math.pi / 2])  # param1: hold 5 s at the waypoint
    assert np.allclose(eta_d[-1], [0.0, 3.0, math.pi])  # done_action loiter: the last pose
    sail.assert_continuous(max_speed_mps=SETTINGS.cruise_speed_mps, max_rate_radps=SETTINGS.turn_rate_radps)
    seqs = np.array(sail.seq)
    assert np.all(seqs[t < t1] == 1) and np.all(seqs[(t > t1) & (t < t2)] == 2)


def test_waypoint_waits_for_the_vessel_within_the_acceptance_radius():
    items = [local(0, 0, 0), local(1, 3, 0), local(2, 3, 2, param2=1.5)]
    # the vessel trails its reference by 1 m: outside the default 0.5 m, inside item 2's 1.5 m
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS), offset_m=(-1.0, 0.0)).run(120.0)
    assert sail.reached() == []
    assert sail.seq[-1] == 1 and sail.kinds[-1] == "Hold"
    sail.offset_m[:2] = (-0.3, 0.3)  # 0.42 m off: within 0.5 m
    sail.run(1.0)
    assert sail.reached() == [1]
    sail.offset_m[:2] = (-1.0, 0.0)
    sail.run(80.0)
    assert sail.reached() == [1, 2]


def test_item_positions_in_a_global_frame():
    lat, lon = FRAME.to_global(3.0, 4.0)
    item = mi.MissionItem(seq=1, frame=mi.FRAME_GLOBAL_RELATIVE_ALT_INT, command=mi.NAV_WAYPOINT,
                          x=round(lat * 1e7), y=round(lon * 1e7))
    sail = Sail(MissionExecutor([local(0, 0, 0), item], FRAME, (0.0, 0.0), SETTINGS)).run(60.0)
    assert sail.reached() == [1]
    assert np.allclose(sail.eta_d[-1][:2], [3.0, 4.0], atol=0.02)  # 1e-7 degree is 1.1 cm


@pytest.mark.parametrize("heading_deg, expected_rad", [(math.nan, math.pi / 2), (-90.0, -math.pi / 2), (180.0, math.pi)])
def test_loiter_unlimited_holds_for_ever(heading_deg, expected_rad):
    items = [local(0, 0, 0), local(1, 0, 2, command=mi.NAV_LOITER_UNLIM, param4=heading_deg), local(2, 5, 5)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS)).run(400.0)
    assert sail.reached() == [1] and not sail.ex.finished and sail.ex.current_seq == 1
    assert sail.event_time("reached", 1) == pytest.approx(math.pi / 2 / 0.1 + line_s(2.0), abs=2 * DT_S)
    assert np.allclose(sail.eta_d[-1], [0.0, 2.0, expected_rad])
    assert sail.kinds[-1] == "Hold"
    sail.assert_continuous()


def test_loiter_time_holds_then_continues():
    items = [local(0, 0, 0), local(1, 2, 0, command=mi.NAV_LOITER_TIME, param1=12.0), local(2, 4, 0)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS)).run(60.0)
    assert sail.reached() == [1, 2]
    t1, t2 = sail.event_time("reached", 1), sail.event_time("reached", 2)
    assert t2 - t1 == pytest.approx(12.0 + line_s(2.0), abs=2 * DT_S)


@pytest.mark.parametrize("signed_radius_m", [2.0, -2.0])
def test_loiter_turns_enters_at_the_nearest_point(signed_radius_m):
    center = (5.0, 0.0)
    items = [local(0, 0, 0), local(1, *center, command=mi.NAV_LOITER_TURNS, param1=1.5, param3=signed_radius_m),
             local(2, 0, 0)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS)).run(250.0)
    assert sail.reached() == [1, 2]
    t, eta_d, eta_d_dot = sail.arrays()
    arc = np.array([k == "Arc" for k in sail.kinds])
    # transit to (3, 0), the circle's nearest point to the start, first
    assert np.allclose(eta_d[arc][0], [3.0, 0.0, wrap_angle(math.pi + (math.pi / 2 if signed_radius_m > 0 else -math.pi / 2))], atol=0.01)
    r = np.hypot(eta_d[arc, 0] - center[0], eta_d[arc, 1] - center[1])
    assert np.allclose(r, 2.0)
    phase = np.unwrap(np.arctan2(eta_d[arc, 1] - center[1], eta_d[arc, 0] - center[0]))
    swept = phase[-1] - phase[0]
    assert math.copysign(1.0, swept) == math.copysign(1.0, signed_radius_m)  # positive: clockwise
    assert abs(swept) == pytest.approx(1.5 * 2 * math.pi, abs=0.01)
    arc_s = 1.5 * 2 * math.pi * 2.0 / 0.2
    assert np.sum(arc) * DT_S == pytest.approx(arc_s, abs=2 * DT_S)
    assert sail.event_time("reached", 1) == pytest.approx(t[arc][-1] + DT_S, abs=DT_S)
    sail.assert_continuous()


def test_loiter_turns_from_the_circle_sails_the_arc_at_once():
    # on the circle's west point, heading along the clockwise tangent (west -> north is pi + pi/2)
    pose0 = (3.0, 0.0, wrap_angle(math.pi + math.pi / 2))
    items = [local(0, 0, 0), local(1, 5, 0, command=mi.NAV_LOITER_TURNS, param1=1.0, param3=2.0)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS), pose0=pose0).run(5.0)
    assert set(sail.kinds) == {"Arc"}


def test_do_change_speed_sets_the_cruise_speed_of_later_legs():
    items = [local(0, 0, 0), local(1, 3, 0), do(2, mi.DO_CHANGE_SPEED, param1=1, param2=0.1), local(3, 6, 0),
             do(4, mi.DO_CHANGE_SPEED, param2=-1), local(5, 9, 0)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS)).run(200.0)
    assert sail.reached() == [1, 3, 5]  # DO items execute, they are not "reached"
    t, _, eta_d_dot = sail.arrays()
    speed = eta_d_dot[:, 0]
    t1, t3 = sail.event_time("reached", 1), sail.event_time("reached", 3)
    assert np.max(speed[t < t1]) == pytest.approx(0.2)
    assert np.max(speed[(t > t1) & (t < t3)]) == pytest.approx(0.1)
    assert np.max(speed[t > t3]) == pytest.approx(0.1)  # -1: unchanged
    assert sail.event_time("reached", 5) - t3 == pytest.approx(line_s(3.0, 0.1), abs=DT_S)


@pytest.mark.parametrize("repeats, expected", [(0, [1, 2, 4]), (1, [1, 2, 1, 2, 4]), (2, [1, 2, 1, 2, 1, 2, 4])])
def test_do_jump_repeats_then_goes_on(repeats, expected):
    items = [local(0, 0, 0), local(1, 1, 0), local(2, 0, 0), do(3, mi.DO_JUMP, param1=1, param2=repeats), local(4, 0, 1)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS)).run(600.0)
    assert sail.reached() == expected
    assert sail.events[-1][1:] == ("finished", 4)


def test_do_jump_for_ever_never_finishes():
    items = [local(0, 0, 0), local(1, 1, 0), local(2, 0, 0), do(3, mi.DO_JUMP, param1=1, param2=-1), local(4, 0, 1)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS)).run(600.0)
    reached = sail.reached()
    assert len(reached) >= 10 and set(reached) == {1, 2} and not sail.ex.finished


def test_a_jump_loop_without_nav_items_does_not_hang_a_tick():
    items = [local(0, 0, 0), do(1, mi.DO_CHANGE_SPEED, param2=0.3), do(2, mi.DO_JUMP, param1=1, param2=-1)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS), pose0=(1.0, 2.0, 0.5)).run(1.0)
    assert np.all(np.array(sail.eta_d) == [1.0, 2.0, 0.5]) and not sail.ex.finished


def test_condition_delay_holds_the_position():
    items = [local(0, 0, 0), local(1, 2, 0), do(2, mi.CONDITION_DELAY, param1=8.0), local(3, 4, 0)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS)).run(80.0)
    assert sail.reached() == [1, 2, 3]
    t1, t2 = sail.event_time("reached", 1), sail.event_time("reached", 2)
    assert t2 - t1 == pytest.approx(8.0, abs=DT_S)
    t, eta_d, _ = sail.arrays()
    assert np.allclose(eta_d[(t >= t1) & (t < t2)], [2.0, 0.0, 0.0])


def test_return_to_launch_without_a_home_goes_to_item_0():
    items = [local(0, 1, 1), local(1, 0, 3), do(2, mi.NAV_RETURN_TO_LAUNCH)]
    sail = Sail(MissionExecutor(items, FRAME, None, SETTINGS)).run(120.0)
    assert sail.reached() == [1, 2] and sail.ex.finished
    assert np.allclose(sail.eta_d[-1][:2], [1.0, 1.0])


@pytest.mark.parametrize("done_action", ["loiter", "hold"])
def test_return_to_launch_holds_at_home(done_action):
    items = [local(0, 0, 0), local(1, 0, 3), do(2, mi.NAV_RETURN_TO_LAUNCH), local(3, 9, 9)]
    settings = MissionSettings(done_action=done_action)
    sail = Sail(MissionExecutor(items, FRAME, (-1.0, 0.5), settings)).run(200.0)
    assert sail.reached() == [1, 2]
    assert sail.events[-1][1:] == ("finished", 2) and sail.ex.finished
    assert sail.event_time("finished", 2) == sail.event_time("reached", 2)
    assert sail.ex.reference(1e6) is not None  # at home for ever, whatever done_action says
    assert np.allclose(sail.eta_d[-1][:2], [-1.0, 0.5]) and sail.kinds[-1] == "Hold"
    sail.assert_continuous()


def test_done_action_hold_turns_the_thrusters_off():
    items = [local(0, 0, 0), local(1, 2, 0)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), MissionSettings(done_action="hold"))).run(40.0)
    assert sail.events[-2:] == [(sail.event_time("reached", 1), "reached", 1), (sail.event_time("reached", 1), "finished", 1)]
    assert sail.ex.finished and sail.ex.reference(sail.now()) is None
    assert np.isnan(sail.eta_d[-1]).all()


def test_settings_are_checked():
    with pytest.raises(ValueError, match="done_action"):
        MissionSettings(done_action="drift")
    with pytest.raises(ValueError, match="cruise_speed_mps"):
        MissionSettings(cruise_speed_mps=0.0)


def test_set_current_restarts_from_the_estimated_pose():
    items = [local(0, 0, 0), local(1, 4, 0), local(2, 4, 4), local(3, 0, 4), local(4, 0, 0)]
    ex = MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS)
    sail = Sail(ex).run(10.0)  # half way to item 1
    assert ex.current_seq == 1 and sail.reached() == []
    pose = np.array([1.0, -0.5, 0.2])  # the estimate, off the reference
    ex.set_current(3, nav_at(pose, sail.now()), sail.now())
    assert ex.current_seq == 3
    assert np.allclose(ex.reference(sail.now()).eta_d, pose)  # continuous from the estimate
    sail.pose = pose
    sail.run(150.0)
    assert sail.reached() == [3, 4] and ex.finished
    with pytest.raises(ValueError):
        ex.set_current(0, nav_at(pose), sail.now())
    with pytest.raises(ValueError):
        ex.set_current(5, nav_at(pose), sail.now())
    # after the end, set_current starts again
    ex.set_current(1, nav_at(sail.pose, sail.now()), sail.now())
    assert not ex.finished and ex.current_seq == 1
    sail.run(60.0)
    assert sail.reached()[-1] == 1


def test_start_seq_and_reference_before_observe():
    items = [local(0, 0, 0), local(1, 4, 0), local(2, 0, 0)]
    ex = MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS, start_seq=2)
    with pytest.raises(RuntimeError):
        ex.reference(0.0)
    ex.observe(nav_at((math.nan, math.nan, 0.0)), 0.0)  # no estimate yet: not started
    with pytest.raises(RuntimeError):
        ex.reference(0.0)
    with pytest.raises(ValueError):
        ex.set_current(1, nav_at((math.nan, 0.0, 0.0)), 0.0)
    with pytest.raises(ValueError):
        MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS, start_seq=0)
    sail = Sail(ex, pose0=(3.0, 0.0, 0.0)).run(60.0)
    assert sail.reached() == [2]
    assert sail.ex.drain_events() == []  # drained


def test_a_mixed_mission_is_continuous():
    items = [local(0, 0, 0), do(1, mi.DO_CHANGE_SPEED, param2=0.25), local(2, 3, 1),
             local(3, 3, 4, command=mi.NAV_LOITER_TURNS, param1=0.75, param3=-1.5), do(4, mi.CONDITION_DELAY, param1=3),
             local(5, -2, 2, command=mi.NAV_LOITER_TIME, param1=4, param4=45), do(6, mi.DO_JUMP, param1=2, param2=1),
             do(7, mi.NAV_RETURN_TO_LAUNCH)]
    sail = Sail(MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS), pose0=(0.0, 0.0, 2.0)).run(600.0)
    assert sail.reached() == [2, 3, 4, 5, 2, 3, 4, 5, 7] and sail.ex.finished
    sail.assert_continuous(max_speed_mps=0.25, max_rate_radps=0.25 / 1.5)


# ---------------------------------------------------------------------------------------------
# closed loop

def test_closed_loop_mission_with_the_adaptive_controller():
    """Home, DO_CHANGE_SPEED 0.2, three waypoints 3 m apart, LOITER_TIME 10 s: the paper's
    controller in the ideal plant reaches every item (the pipeline calls observe() each tick)."""
    from autopilot.config import load_config
    from autopilot.offline.experiments import runner

    items = [local(0, 0, 0), do(1, mi.DO_CHANGE_SPEED, param2=0.2), local(2, 3, 0), local(3, 3, 3), local(4, 0, 3),
             local(5, 0, 0, command=mi.NAV_LOITER_TIME, param1=10.0)]
    ex = MissionExecutor(items, FRAME, (0.0, 0.0), SETTINGS)
    events = []

    class Guidance:
        def observe(self, nav, t_s):
            ex.observe(nav, t_s)
            events.extend((t_s, *e) for e in ex.drain_events())

        def reference(self, t_s):
            return ex.reference(t_s)

    cfg = load_config(overrides=["controller.type=adaptive"])
    result = runner.run_closed_loop(cfg, Guidance(), (0.0, 0.0, 0.0), 180.0)
    assert not result.diverged
    assert [(name, seq) for _, name, seq in events] == [("reached", 2), ("reached", 3), ("reached", 4),
                                                          ("reached", 5), ("finished", 5)]
    rec = result.recording.arrays()
    heading_error = np.abs([wrap_angle(a - b) for a, b in zip(rec["eta"][:, 2], rec["eta_d"][:, 2])])
    # Measured: position error max 0.644 m, mean 0.173 m; heading error max 0.245 rad. The
    # paper's controller hunts (Experiment II's station keeping: ~0.09 m) and turning on the
    # spot is its worst leg; slower or faster ramps and turns did not do better.
    assert result.summary["rse_max_m"] < 0.8
    assert float(np.mean(rec["error_m"])) < 0.25
    assert float(np.max(heading_error)) < 0.35
    # the last reference is the loiter point's hold
    assert np.allclose(rec["eta_d"][-1][:2], [0.0, 0.0])
