"""The parameter contract: every parameter the link exposes reaches the running objects between
ticks through their update_params(cfg) (PX4's updateParams()), with no setattr from outside.
Over MAVLink against the daemon and simulator as processes, once per controller; in-process, the
controllers' outputs change with the new value and keep what they learned."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from autopilot.config import Config, ConfigError, get_value, iter_params, load_config, with_values
from autopilot.controllers import make_controller
from autopilot.mavlink.params import PARAMS, to_float
from autopilot.messages import NavState, Reference
from autopilot.mission import items as mi
from autopilot.guidance.executor import MissionExecutor, MissionSettings
from autopilot.mission.geo import LocalFrame
from autopilot.guidance.navigator import Navigator, mission_settings
from autopilot.modes import Mode
from testing.mavlink_rig import Vessel

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0
CONTROLLER_SECTIONS = {"adaptive": "controller", "robust": "robust", "pid": "pid"}


def new_value(spec):
    """A valid value other than the default, for every exposed parameter."""
    default = get_value(Config(), spec.key)
    if spec.key == "mavlink.system_id":
        return 7  # SYSID_THISMAV: not the test's ground station (255)
    if spec.choices:
        return spec.choices[(spec.choices.index(default) + 1) % len(spec.choices)]
    if spec.boolean:
        return not default
    if spec.integer:
        return 255  # SYSID_MYGCS: the test's ground station
    info = next(p for p in iter_params() if p.key == spec.key)
    value = default * 1.5 if default else 0.5
    if "<= " in info.range:
        value = min(value, float(info.range.rsplit("<= ", 1)[1]))
    return value


def test_every_parameter_has_a_new_value_the_checks_accept():
    cfg = with_values(Config(), {p.key: new_value(p) for p in PARAMS}, source="test")
    assert all(get_value(cfg, p.key) != get_value(Config(), p.key) for p in PARAMS)


@pytest.mark.parametrize("controller", ["robust", "adaptive", "pid"])
def test_every_exposed_parameter_set_over_mavlink_is_used_by_the_running_objects(tmp_path, controller):
    rig = Vessel(tmp_path, extra=[f"controller.type={controller}"])
    try:
        with rig.client() as gcs:
            # Sensors fresh: the estimator and the controller are built and running.
            assert gcs.recv({"LOCAL_POSITION_NED"}, 60.0) is not None, rig.logs()
            for spec in PARAMS:
                value = new_value(spec)
                gcs.link.send("param_set", {"target_system": 1, "target_component": 1,
                                            "param_id": spec.name.encode(), "param_value": to_float(spec, value),
                                            "param_type": spec.param_type})
                echo = gcs.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == spec.name)
                assert echo.param_value == pytest.approx(to_float(spec, value), rel=1e-6), spec.name
            # A barrier: the loop applies requests in order and says when it changed the mode.
            gcs.set_mode(Mode.LOITER)
            assert gcs.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: m.text.startswith("Mode LOITER")) is not None
        used = rig.stop_daemon()["params_in_use"]
        if controller == "robust":  # once: a restart parameter is in use from the next start
            rig.start_daemon()
            with rig.client() as gcs:
                assert gcs.target == (7, 1)  # the heartbeat comes from the stored SYSID_THISMAV
            assert rig.stop_daemon()["params_in_use"]["mavlink.system_id"] == 7
    finally:
        rig.close()
    other_controllers = {s for c, s in CONTROLLER_SECTIONS.items() if c != controller}
    for spec in PARAMS:
        if spec.restart:  # stored, not in use until the next start
            assert used[spec.key] == get_value(Config(), spec.key), spec.name
            continue
        if spec.key.split(".")[0] in other_controllers:
            assert spec.key not in used  # not running, nothing to use it
            continue
        assert spec.key in used, (spec.name, sorted(used))
        got, want = used[spec.key], new_value(spec)
        assert got == (pytest.approx(want, rel=1e-6) if isinstance(want, float) else want), spec.name


# -- in-process: the new value changes what the controller does, what it learned stays ----------
def _nav(t_s: float) -> NavState:
    # A bias estimate: the robust controller learns only with one (its integral action).
    w = math.sin(3.0 * t_s)  # moving, so rates and filters have something to act on
    return NavState(t_s=t_s, eta=np.array([10.0 + 0.1 * w, 0.1, 1.5]), nu=np.array([0.05 * w, 0.01, 0.01 * w]),
                    accel_bias_ned=np.array([0.002, -0.001, 0.0]))


def _ref() -> Reference:
    return Reference(t_s=0.0, eta_d=np.array([10.5, 0.3, 1.57]), eta_d_dot=np.zeros(3))


@pytest.mark.parametrize("controller, key, value", [
    ("robust", "robust.k_v", 2.5), ("robust", "robust.force_filter_s", 0.5), ("robust", "robust.lookahead_s", 1.0),
    ("robust", "robust.gamma", 0.5), ("adaptive", "controller.k", 800.0), ("adaptive", "controller.mu", 0.5),
    ("adaptive", "controller.gamma", 3.0), ("pid", "pid.k_p", 3.0), ("pid", "pid.k_d", 2.0),
    ("pid", "pid.k_i", 0.5), ("pid", "pid.k_m", 1.0)])
def test_update_params_changes_the_running_controller_and_keeps_what_it_learned(controller, key, value):
    cfg = load_config(overrides=[f"controller.type={controller}"])
    running = make_controller(cfg, 0.01)
    for i in range(50):
        running.step(_nav(0.01 * i), _ref(), 0.01)
    untouched = copy.deepcopy(running)
    learned = copy.deepcopy(vars(running))
    running.update_params(with_values(cfg, {key: value}))
    assert running.params_in_use()[key] == value
    for name in ("weights", "gain_forward", "gain_reverse", "integral", "tau_filtered"):
        if name in learned:
            assert np.array_equal(getattr(running, name), learned[name]), name
    # The new value shows in the output or in what the controller learns from this step on.
    assert not np.allclose(_fingerprint(running), _fingerprint(untouched), rtol=0, atol=1e-12), key


def _fingerprint(controller) -> np.ndarray:
    parts = []
    for i in range(50, 60):
        out = controller.step(_nav(0.01 * i), _ref(), 0.01)
        parts += [out.tau_n, out.n_rps]
    for name in ("weights", "gain_forward", "gain_reverse", "integral"):
        if hasattr(controller, name):
            parts.append(np.ravel(getattr(controller, name)))
    return np.concatenate(parts)


def test_a_running_mission_takes_new_settings_from_its_next_leg():
    frame = LocalFrame(63.4389, 10.3990)
    items = [mi.MissionItem(seq=i, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=round(x * 1e4), y=0)
             for i, x in enumerate((0.0, 5.0, 10.0))]
    navigator = Navigator(frame, mission_settings(Config()))
    navigator.mission = items
    nav = NavState(t_s=0.0, eta=np.array([0.0, 0.0, 0.0]), nu=np.zeros(3))
    navigator.enter(Mode.AUTO, nav, 0.0)
    navigator.reference(nav, 0.0)
    cfg = with_values(Config(), {"mission.cruise_speed_mps": 0.5, "mission.acceptance_radius_m": 2.0})
    navigator.update_params(cfg)
    used = navigator.params_in_use()
    assert used["mission.cruise_speed_mps"] == 0.5 and used["mission.acceptance_radius_m"] == 2.0
    assert navigator.guidance.settings.acceptance_radius_m == 2.0


def test_a_set_current_to_the_running_item_does_not_restart_its_leg():
    frame = LocalFrame(63.4389, 10.3990)
    items = [mi.MissionItem(seq=i, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=round(x * 1e4), y=0)
             for i, x in enumerate((0.0, 5.0, 10.0))]
    executor = MissionExecutor(items, frame, (0.0, 0.0), MissionSettings())
    nav = NavState(t_s=0.0, eta=np.array([0.0, 0.0, 0.0]), nu=np.zeros(3))
    executor.observe(nav, 0.0)
    leg = executor.leg
    for t in range(1, 100):  # 2000/s from a ground station once kept restarting the leg from rest
        executor.set_current(1, nav, 0.01 * t)
    assert executor.leg is leg and executor.current_seq == 1
    executor.set_current(2, nav, 1.0)
    assert executor.current_seq == 2 and executor.leg is not leg


# -- bounds in the config file too --------------------------------------------------------------
@pytest.mark.parametrize("setting, message", [
    ("failsafe.sensor_timeout_s=1e-45", "failsafe.sensor_timeout_s"), ("failsafe.sensor_timeout_s=3e38", ">= 0.05 and <= 5"),
    ("mission.cruise_speed_mps=99", "<= 5"), ("mission.cruise_speed_mps=1e-45", ">= 0.01"),
    ("mission.cruise_speed_mps=1.5", "at most mission.max_speed_mps (1)"),
    ("failsafe.sensor_timeout_s=0.06", "at least two loop periods"),
])
def test_the_config_file_has_the_same_ranges(setting, message):
    overrides = [setting] + (["loop.rate_hz=20"] if "0.06" in setting else [])
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_config(overrides=overrides)


def test_dependent_values_are_checked_together():
    assert load_config(overrides=["mission.max_speed_mps=2", "mission.cruise_speed_mps=1.5"]).mission.cruise_speed_mps == 1.5
    assert math.isclose(load_config(overrides=["loop.rate_hz=20", "failsafe.sensor_timeout_s=0.1"]).failsafe.sensor_timeout_s, 0.1)
