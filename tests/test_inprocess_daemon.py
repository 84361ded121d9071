"""The real Daemon on its in-process ports (simulator/inprocess.py): arm refusals, the GCS failsafe,
a fault to zero thrust and the recovery, checked on what the simulated ESCs decoded from the
daemon's own esc.RawCommand frames."""
from __future__ import annotations

import tempfile

import numpy as np
import pytest

from autopilot import vehicle as v
from autopilot.config import load_config
from autopilot.messages import PositionFix
from autopilot.modes import Mode
from simulator.inprocess import InProcessVessel


def vessel(guidance="hold", *extra) -> InProcessVessel:
    cfg = load_config(overrides=[f"storage.state_dir={tempfile.mkdtemp(prefix='inprocess-')}", *extra])
    return InProcessVessel(cfg, guidance=guidance)


@pytest.fixture
def hold():
    vs = vessel("hold")
    yield vs
    vs.close()


def test_the_daemon_runs_its_own_loop_on_the_in_process_ports_and_the_escs_decode_its_frames():
    import threading

    vs = vessel("circle")
    try:
        report = vs.daemon.run(threading.Event(), duration_s=5.0)
        assert report["ticks"] == 500 and report["state"] == "active" and report["armed"]
        assert report["tasks"]["plant"]["runs"] == 500 and report["tasks"]["control"]["errors"] == 0
        assert vs.escs.commands_rx >= 499 and report["can_frames_rx"] > 0 and report["can_bad_frames"] == 0
        assert report["can_rx_kernel_drops"] is None  # no kernel between the in-process ports
        assert vs.distance_from(vs.cfg.simulator.initial_pose[:2]) > 0.1  # the circle moved it
        assert vs.deliver() >= 3 and vs.escs.shaft_targets() == [0.0] * 4  # run() ends with zero, three times
    finally:
        vs.close()


def test_arming_is_refused_while_the_escs_are_silent_then_accepted(hold):
    hold.esc_silent = {0, 1, 2, 3}
    hold.run(1.0)
    hold.ground.send(v.Arm(True))
    hold.run(0.1)
    assert not hold.daemon.armed and "PreArm: ESCs silent" in hold.ground.texts()
    assert not np.any(hold.n_cmd_rps) and hold.escs.shaft_targets() == [0.0] * 4
    hold.esc_silent = set()
    hold.run(0.2)
    hold.ground.send(v.Arm(True))
    hold.run(0.1)
    assert hold.daemon.armed and "Armed (ground station)" in hold.ground.texts()


def test_auto_without_a_mission_is_refused_and_rtl_goes_home(hold):
    hold.run(1.0)
    hold.ground.send(v.SetMode(Mode.AUTO))
    hold.run(0.05)
    assert hold.daemon.commander.mode == Mode.HOLD and "Mode AUTO refused: AUTO needs a mission" in hold.ground.texts()
    hold.ground.send(v.Arm(True))
    hold.ground.send(v.SetMode(Mode.RTL))  # home was set at the first fix
    hold.run(0.05)
    assert hold.daemon.commander.mode == Mode.RTL and hold.daemon.armed


def test_losing_the_ground_station_in_guided_switches_to_loiter():
    vs = vessel("hold", "mavlink.gcs_timeout_s=2", "mavlink.gcs_failsafe_action=loiter")
    try:
        vs.ground.heartbeat(vs.clock.now_s())
        vs.run(1.0)
        vs.ground.send(v.Arm(True))
        vs.ground.send(v.SetMode(Mode.GUIDED))
        heard_s = vs.clock.now_s()
        vs.ground.heartbeat(heard_s)
        vs.run(1.9)
        assert vs.daemon.commander.mode == Mode.GUIDED
        vs.run(0.3)
        assert vs.daemon.commander.mode == Mode.LOITER and vs.daemon.armed
        assert "Failsafe: GCS lost, loiter" in vs.ground.texts()
        assert [f["reason"] for f in vs.daemon.faults] == ["ground station lost"]
    finally:
        vs.close()


def test_a_stale_position_stops_the_thrusters_in_the_tick_it_is_found_and_fresh_data_recovers():
    vs = vessel("circle")
    try:
        vs.run(3.0)
        assert vs.daemon.state == "active" and np.any(vs.n_cmd_rps)
        vs.position = lambda t_s, fix: PositionFix(t_s, float("nan"), fix.y_e_m)  # rejected: not finite
        seen = []
        vs.run(1.0, each=lambda s: seen.append((s.daemon.state, bool(np.any(s.n_cmd_rps)))))
        first_fault = next(i for i, (state, _) in enumerate(seen) if state == "fault")
        assert all(not thrust for _, thrust in seen[first_fault:])  # zero in the very tick
        assert "Fault: position: not finite: thrusters stopped" in vs.ground.texts()
        vs.run(0.1)
        assert vs.escs.shaft_targets() == [0.0] * 4  # and the ESCs decoded the zeros
        vs.position = None
        vs.run(0.5)
        assert vs.daemon.state == "active" and np.any(vs.n_cmd_rps) and "Sensors fresh again" in vs.ground.texts()
    finally:
        vs.close()


def test_a_can_bus_off_is_a_fault_episode_the_escs_stop_and_it_recovers():
    vs = vessel("circle", "esc.command_timeout_s=0.5")
    try:
        vs.run(3.0)
        vs.bus.off = True
        vs.run(1.0)
        assert vs.daemon.commander.current_faults() == ["can: send failed"]
        assert vs.escs.timed_out and vs.escs.shaft_targets() == [0.0] * 4  # no command for 0.5 s: motors cut
        vs.bus.off = False
        vs.run(0.5)
        assert vs.daemon.commander.current_faults() == [] and not vs.escs.timed_out
        assert [f["reason"] for f in vs.daemon.faults] == ["can: send failed"]
        assert vs.daemon.driver.send_errors == 100
    finally:
        vs.close()
