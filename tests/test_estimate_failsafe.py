"""Glitches, jumps, the estimate failsafe and non-finite demands against the real Daemon, in-process
on the simulated clock (testing/inprocess_rig.py), with the true vessel's displacement measured."""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot import vehicle as v
from autopilot.messages import PositionFix
from testing.inprocess_rig import InProcessVessel

pytestmark = pytest.mark.hil

CURRENT = "current.velocity_mps=[0.1, 0.1]"  # Experiment II's: zero thrust would drift 0.14 m/s
SETTLE_S, AFTER_S = 5.0, 3.0


def _glitch(offset_m: float, start_s: float, end_s: float, beside: bool):
    """Fixes offset_m north-east of the truth in [start, end): every other tick (a second source
    publishing beside the receiver) or all of them (the receiver itself)."""
    ticks = {"n": 0}

    def position(t_s, fix):
        ticks["n"] += 1
        if start_s <= t_s < end_s and (not beside or ticks["n"] % 2):
            return PositionFix(fix.t_s, fix.x_n_m + offset_m, fix.y_e_m + offset_m)
        return fix

    return position


@pytest.mark.parametrize("beside", [True, False], ids=["beside", "replacing"])
@pytest.mark.parametrize("armed", [True, False], ids=["armed", "disarmed"])
@pytest.mark.parametrize("duration_s", [0.3, 1.0, 4.0])
@pytest.mark.parametrize("offset_m", [5.0, 100.0, 1000.0])
def test_a_glitch_moves_the_vessel_less_than_half_a_metre(offset_m, duration_s, armed, beside):
    vessel = InProcessVessel(extra=[CURRENT] if armed else [], guidance="station_keeping" if armed else "hold")
    d = vessel.daemon
    try:
        vessel.run(SETTLE_S)
        assert d.state == "active" and d.armed == armed
        start_xy = vessel.true_xy
        t0 = vessel.clock.now_s()
        vessel.position = _glitch(offset_m, t0, t0 + duration_s, beside)
        worst = {"m": 0.0, "nav_m": 0.0}
        arm_refused = []

        def watch(vs):
            worst["m"] = max(worst["m"], vs.distance_from(start_xy))
            nav = d.last_nav
            assert nav is not None and np.all(np.isfinite(nav.eta)) and np.all(np.isfinite(nav.nu))
            worst["nav_m"] = max(worst["nav_m"], math.hypot(nav.eta[0] - vs.true_xy[0], nav.eta[1] - vs.true_xy[1]))
            if not armed and t0 + 0.1 < vs.clock.now_s() < t0 + duration_s:
                assert not any(d.last_n_rps)  # disarmed: nothing ever turns
                if not arm_refused:  # an arm while the fixes are being rejected is refused
                    d.requests.put(v.Arm(True))
                    arm_refused.append(True)

        vessel.run(duration_s + AFTER_S, each=watch)
        assert worst["m"] < 0.5, worst
        assert worst["nav_m"] < 0.5, worst
        assert not d.armed if not armed else d.armed
        assert d.state == "active" and d.pipeline.estimator.health(vessel.clock.now_s(), 1.0).ok
        kinds = [e["kind"] for e in d.estimator_events]
        assert kinds.count("glitch") == 1 and "reset" not in kinds, kinds
        estimator = d.pipeline.estimator
        assert estimator.position.rejected >= (duration_s / d.dt_s) * (0.5 if beside else 1.0) - 2
    finally:
        vessel.close()


def test_a_permanent_20_m_jump_ends_in_a_reset_and_is_then_believed():
    vessel = InProcessVessel(guidance="hold")
    d = vessel.daemon
    try:
        vessel.run(SETTLE_S)
        t0 = vessel.clock.now_s()
        vessel.position = _glitch(20.0 / math.sqrt(2), t0, math.inf, beside=False)
        vessel.run(d.cfg.estimator.glitch_reset_s - 0.5)
        assert not [e for e in d.estimator_events if e["kind"] == "reset"]
        assert d.state == "fault"  # disagreeing fixes: no position accepted, the estimate is unhealthy
        vessel.run(1.5)
        resets = [e for e in d.estimator_events if e["kind"] == "reset"]
        assert len(resets) == 1 and resets[0]["channel"] == "position", list(d.estimator_events)
        assert abs(resets[0]["t_s"] - (t0 + d.cfg.estimator.glitch_reset_s)) < 0.05
        vessel.run(1.0)
        nav = d.last_nav
        x, y = vessel.true_xy
        assert math.hypot(nav.eta[0] - (x + 14.142), nav.eta[1] - (y + 14.142)) < 0.05
        assert d.state == "active" and any(f["reason"].startswith("estimate") for f in d.faults)
    finally:
        vessel.close()


def _unhealthy_run(action: str):
    """Armed in a current, then every fix 100 m off for 10 s (and never believed: a long reset
    time): (vessel, t0, samples of (t_s, state, any thrust))."""
    vessel = InProcessVessel(extra=[CURRENT, f"failsafe.estimate_action={action}", "estimator.glitch_reset_s=60"])
    vessel.run(SETTLE_S)
    t0 = vessel.clock.now_s()
    vessel.position = _glitch(100.0, t0, t0 + 10.0, beside=False)
    samples = []
    vessel.run(12.0, each=lambda vs: samples.append((vs.clock.now_s() - t0, vs.daemon.state,
                                                     any(vs.daemon.last_n_rps))))
    return vessel, t0, samples


def test_an_unhealthy_estimate_dead_reckons_for_a_bounded_time_then_stops():
    vessel, t0, samples = _unhealthy_run("dead_reckon")
    d, fs = vessel.daemon, vessel.cfg.failsafe
    try:
        assert all(state == "active" for t, state, _ in samples if t < fs.estimate_timeout_s - 0.02)
        fault = [t for t, state, _ in samples if state == "fault"]
        assert fault and abs(fault[0] - fs.estimate_timeout_s) < 0.03
        assert all(thrust for t, state, thrust in samples if fault[0] <= t < fault[0] + fs.dead_reckon_s - 0.02)
        assert not any(thrust for t, _, thrust in samples if fault[0] + fs.dead_reckon_s + 0.02 < t < 10.0)
        assert all(state == "fault" for t, state, _ in samples if fault[0] <= t < 10.0)
        assert samples[-1][1] == "active" and samples[-1][2]  # fixes agree again: control resumes
        assert [f["reason"] for f in d.faults] == [f"estimate: no position accepted for {fs.estimate_timeout_s:g} s"]
    finally:
        vessel.close()


def test_an_unhealthy_estimate_with_action_stop_zeroes_the_thrusters_at_once():
    vessel, t0, samples = _unhealthy_run("stop")
    try:
        fault = [t for t, state, _ in samples if state == "fault"]
        assert fault and not any(thrust for t, _, thrust in samples if fault[0] <= t < 10.0)
        assert samples[-1][1] == "active"
    finally:
        vessel.close()


def test_pre_arm_refuses_and_state_says_fault_while_the_estimate_is_unhealthy():
    vessel = InProcessVessel(guidance="hold")
    d = vessel.daemon
    try:
        vessel.run(SETTLE_S)
        t0 = vessel.clock.now_s()
        vessel.position = _glitch(100.0, t0, t0 + 5.0, beside=False)
        vessel.run(1.5)
        d.publish_snapshot(vessel.clock.now_s())
        snapshot, _ = d.snapshots.get()
        assert snapshot.state == "fault" and not snapshot.health.estimate_ok and not snapshot.health.position_ok
        d.requests.put(v.Arm(True))
        vessel.run(0.1)
        assert not d.armed
        vessel.run(5.0)
        d.requests.put(v.Arm(True))
        vessel.run(0.1)
        assert d.armed and d.state == "active"
    finally:
        vessel.close()


def test_a_non_finite_demand_is_a_fault_with_zero_thrust_not_an_exception():
    vessel = InProcessVessel(extra=[CURRENT])
    d = vessel.daemon
    try:
        vessel.run(SETTLE_S)
        controller = d.pipeline.controller
        controller.tau_filtered = np.array([math.nan, 0.0, 0.0])  # what a broken learned state would give
        vessel.tick()
        assert not any(d.last_n_rps) and d.commander.control_fault
        assert [f["reason"] for f in d.faults] == ["control: non-finite demand"]
        assert controller.tau_filtered is None or np.all(np.isfinite(controller.tau_filtered))
        vessel.run(1.0)
        assert not d.commander.control_fault and any(d.last_n_rps) and d.state == "active"
    finally:
        vessel.close()
