"""The estimator's front end (autopilot/estimation/integrity.py): gates, glitch episodes, resets, state checks,
and the sensor link's time checks (drivers/sensor_link.py), as tables of cases."""
from __future__ import annotations

import math
import re
from types import SimpleNamespace

import numpy as np
import pytest

from autopilot.config import load_config
from autopilot.estimation.integrity import CheckedEstimator, gate_settings
from autopilot.estimation.registry import make_checked_estimator, make_estimator
from autopilot.messages import HeadingSample, PositionFix
from drivers.sensor_intake import (
    FUTURE,
    NO_FIX,
    NOT_FINITE,
    OUT_OF_ORDER,
    TOO_OLD,
    stamp_rejection,
)

TYPES = ("kalman", "kalman_filterpy", "kalman_input", "kalman_input_filterpy", "difference")
DT_S = 0.01


def _checked(kind="kalman", **overrides):
    cfg = load_config(overrides=[f"estimator.type={kind}", *(f"estimator.{k}={v}" for k, v in overrides.items())])
    est = make_checked_estimator(cfg.estimator)
    est.reset(0.0, (10.0, 0.0, 1.57))
    return est


def _track(t_s: float) -> tuple[float, float, float]:
    """A vessel going north at 0.2 m/s, heading north-east-ish, slowly turning."""
    return 10.0 + 0.2 * t_s, 0.0, 1.57 + 0.01 * t_s


def _run(est, t0_s, t1_s, position=None, heading=None):
    """Feed 100 Hz fixes and headings from _track over [t0, t1); `position(t, x, y)` and
    `heading(t, psi)` may replace them (return None to drop the sample)."""
    results = []
    for k in range(int(round((t1_s - t0_s) / DT_S))):
        t = t0_s + k * DT_S
        x, y, psi = _track(t)
        fix = (x, y) if position is None else position(t, x, y)
        if fix is not None:
            results.append(est.update_position(t, *fix))
        psi_meas = psi if heading is None else heading(t, psi)
        if psi_meas is not None:
            est.update_heading(t, psi_meas)
        est.state(t)
    return results


@pytest.mark.parametrize("kind", TYPES)
def test_consistent_samples_pass_unchanged(kind):
    """Behind the gate, a clean track gives exactly the inner estimator's results."""
    cfg = load_config(overrides=[f"estimator.type={kind}"])
    bare = make_estimator(cfg.estimator)
    checked = make_checked_estimator(cfg.estimator)
    for est in (bare, checked):
        est.reset(0.0, (10.0, 0.0, 1.57))
    for k in range(1, 2000):
        t = k * DT_S
        x, y, psi = _track(t)
        for est in (bare, checked):
            est.update_position(t, x, y)
            est.update_heading(t, psi)
        a, b = bare.state(t), checked.state(t)
        assert np.array_equal(a.eta, b.eta) and np.array_equal(a.nu, b.nu)
    assert checked.position.rejected == checked.heading.rejected == 0
    assert checked.events() == []
    assert checked.health(20.0, 1.0).ok


@pytest.mark.parametrize("kind", TYPES)
@pytest.mark.parametrize("offset_m", [5.0, 100.0, 1000.0])
@pytest.mark.parametrize("duration_s", [0.3, 1.0, 4.0])
def test_a_glitch_beside_true_fixes_is_rejected_and_the_estimate_stays(kind, offset_m, duration_s):
    est = _checked(kind)
    _run(est, 0.0, 5.0)
    start, end = 5.0, 5.0 + duration_s
    # Every other fix is off by offset_m, as a second, broken source publishing beside the receiver.
    glitch = lambda t, x, y: (x + offset_m, y - offset_m) if start <= t < end and round(t / DT_S) % 2 else (x, y)
    accepted = _run(est, 5.0, end + 2.0, position=glitch)
    n_glitch = sum(1 for k in range(int(round(duration_s / DT_S))) if round((start + k * DT_S) / DT_S) % 2)
    assert accepted.count(False) == n_glitch == est.position.rejected
    x, y, _ = _track(end + 2.0 - DT_S)
    nav = est.state(end + 2.0 - DT_S)
    assert math.hypot(nav.eta[0] - x, nav.eta[1] - y) < 0.01
    kinds = [e.kind for e in est.events()]
    assert kinds == ["glitch", "glitch_over"], kinds  # one episode, not one per sample
    assert est.position.resets == 0 and est.health(end + 2.0, 1.0).ok


@pytest.mark.parametrize("kind", TYPES)
def test_glitch_replacing_the_fixes_dead_reckons_then_recovers(kind):
    est = _checked(kind)
    _run(est, 0.0, 5.0)
    glitch = lambda t, x, y: (x + 100.0, y) if 5.0 <= t < 9.0 else (x, y)
    _run(est, 5.0, 7.0, position=glitch)
    health = est.health(7.0, 1.0)
    assert not health.ok and health.position_glitch and "no position accepted" in health.reason
    _run(est, 7.0, 11.0, position=glitch)
    assert est.health(11.0, 1.0).ok
    # The Kalman filters' covariance grows while they predict, so the true fixes fit the gate
    # again at once. The raw difference quotient has none: it takes the fixes back by a reset.
    assert est.position.resets == (1 if kind == "difference" else 0)
    nav = est.state(11.0 - DT_S)
    x, y, _ = _track(11.0 - DT_S)
    assert math.hypot(nav.eta[0] - x, nav.eta[1] - y) < 0.05


@pytest.mark.parametrize("kind", TYPES)
def test_a_permanent_jump_ends_in_a_reset_to_the_new_fixes(kind):
    est = _checked(kind, glitch_reset_s=5.0)
    _run(est, 0.0, 5.0)
    jump = lambda t, x, y: (x + 20.0, y) if t >= 5.0 else (x, y)
    _run(est, 5.0, 9.9, position=jump)
    assert est.position.resets == 0  # still disagreeing, not yet believed
    _run(est, 9.9, 12.0, position=jump)
    assert est.position.resets == 1
    events = est.events()
    reset = [e for e in events if e.kind == "reset"]
    assert len(reset) == 1 and reset[0].channel == "position"
    # 20 m, plus what the vessel moved meanwhile where the estimator does not dead-reckon.
    assert 19.9 <= float(re.search(r"jump ([0-9.]+) m", reset[0].text).group(1)) <= 21.1
    assert 10.0 - DT_S <= reset[0].t_s <= 10.0 + DT_S
    nav = est.state(12.0 - DT_S)
    x, _, _ = _track(12.0 - DT_S)
    assert abs(nav.eta[0] - (x + 20.0)) < 0.05
    assert est.health(12.0, 1.0).ok


def test_a_heading_glitch_is_rejected_and_a_wrap_is_not_a_glitch():
    est = CheckedEstimator(make_estimator(SimpleNamespace(
        type="kalman", position_std_m=0.01, heading_std_rad=0.005, accel_std_mps2=0.2,
        yaw_accel_std_radps2=0.2, velocity_meas_std_mps=0.05)),
        gate_settings(load_config().estimator))
    est.reset(0.0, (0.0, 0.0, math.pi - 0.002))
    for k in range(1, 200):  # heading crosses +-pi: measurements wrap, the innovation does not
        t = k * DT_S
        est.update_position(t, 0.0, 0.0)
        assert est.update_heading(t, math.remainder(math.pi - 0.002 + 0.002 * t, 2 * math.pi))
    assert not est.update_heading(2.0, 0.5)  # 2.6 rad off
    assert est.heading.rejected == 1 and est.events()[0].kind == "glitch"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_samples_are_counted_and_never_fused(bad):
    est = _checked()
    _run(est, 0.0, 1.0)
    before = est.state(1.0)
    assert not est.update_position(1.0, bad, 0.0)
    assert not est.update_position(1.0, 10.2, bad)
    assert not est.update_position(bad, 10.2, 0.0)
    assert not est.update_heading(1.0, bad)
    assert not est.update_heading(bad, 1.0)
    after = est.state(1.0)
    assert np.array_equal(before.eta, after.eta) and est.position.not_finite == 3 and est.heading.not_finite == 2


@pytest.mark.parametrize("corrupt", [
    lambda inner: inner.p.__setitem__(0, math.nan),  # a non-finite position
    lambda inner: inner.v.__setitem__(0, 1e6),  # faster than any vessel
    lambda inner: inner.v.__setitem__(2, math.inf),  # a yaw rate of inf
    lambda inner: inner.paa.__setitem__(1, -1.0),  # a negative variance
])
def test_an_inconsistent_state_is_reset_and_never_returned(corrupt):
    est = _checked("kalman")
    _run(est, 0.0, 2.0)
    corrupt(est.inner)
    nav = est.state(2.0)
    assert np.all(np.isfinite(nav.eta)) and np.all(np.isfinite(nav.nu))
    x, _, _ = _track(2.0 - DT_S)
    assert abs(nav.eta[0] - x) < 0.05  # the last accepted fix
    assert [e.kind for e in est.events()] == ["inconsistent"] and est.inconsistent_resets == 1
    health = est.health(2.0, 1.0)
    assert not health.ok and "inconsistent" in health.reason
    _run(est, 2.0, 2.1)
    assert est.health(2.1, 1.0).ok


@pytest.mark.parametrize("kind", TYPES)
def test_the_reported_accuracy_is_the_measurement_noise(kind):
    """A fix 0.3 m off is a glitch for a receiver claiming 1 cm, and fine for one claiming 10 cm."""
    for std_m, accepted in ((0.01, False), (0.1, True), (math.nan, False)):
        est = _checked(kind, gate_floor_m=0.0)  # the sigma gate alone
        _run(est, 0.0, 2.0)
        x, y, _ = _track(2.0)
        assert est.update_position(2.0, x + 0.3, y, std_m) is accepted
        assert (est.position.test_ratio <= 1.0) is accepted


@pytest.mark.parametrize("offset_m, accepted", [(0.45, True), (0.6, False)])
def test_the_floor_keeps_an_overconfident_filter_from_rejecting_plausible_fixes(offset_m, accepted):
    """However small P + R, a fix within gate_floor_m (0.5 m) of the prediction is believed."""
    est = _checked("kalman")
    _run(est, 0.0, 2.0)
    x, y, _ = _track(2.0)
    assert est.update_position(2.0, x + offset_m, y, 0.001) is accepted


def test_update_params_changes_the_gate_and_keeps_the_state():
    est = _checked("kalman")
    _run(est, 0.0, 2.0)
    before = est.state(2.0)
    x, y, _ = _track(2.0)
    assert not est.update_position(2.0, x + 0.8, y)  # 0.8 m off: a glitch at 5 sigma, floor 0.5 m
    est.update_params(load_config(overrides=["estimator.gate_floor_m=1.0"]))
    assert est.params_in_use()["estimator.gate_floor_m"] == 1.0
    assert np.array_equal(est.state(2.0).eta, before.eta)  # what it estimated stays
    assert est.update_position(2.0, x + 0.8, y)  # within the new floor


def test_health_names_what_is_missing():
    est = _checked()
    _run(est, 0.0, 1.0, heading=lambda t, psi: None if t > 0.5 else psi)
    health = est.health(1.6, 1.0)
    assert not health.ok and health.reason == "no heading accepted for 1 s"
    assert est.health(1.4, 1.0).ok
    summary = est.summary(1.6)
    assert summary["heading"]["age_s"] == pytest.approx(1.6 - 0.5, abs=DT_S)


# -- the link's time checks ------------------------------------------------------------------
NOW_S = 1000.0


@pytest.mark.parametrize("sample, last_t_s, expected", [
    (PositionFix(NOW_S - 0.01, 1.0, 2.0), NOW_S - 0.02, None),
    (PositionFix(NOW_S + 0.04, 1.0, 2.0), None, None),  # within the tolerance
    (PositionFix(NOW_S + 3600.0, 1.0, 2.0), None, FUTURE),
    (PositionFix(NOW_S + 0.06, 1.0, 2.0), None, FUTURE),
    (PositionFix(NOW_S - 1e6, 1.0, 2.0), None, TOO_OLD),
    (PositionFix(NOW_S - 0.6, 1.0, 2.0), None, TOO_OLD),
    (PositionFix(NOW_S - 0.02, 1.0, 2.0), NOW_S - 0.01, OUT_OF_ORDER),
    (PositionFix(NOW_S - 0.01, 1.0, 2.0), NOW_S - 0.01, OUT_OF_ORDER),  # a repeat
    (PositionFix(NOW_S, math.nan, 2.0), None, NOT_FINITE),
    (PositionFix(NOW_S, 1.0, math.inf), None, NOT_FINITE),
    (HeadingSample(NOW_S, -math.inf), None, NOT_FINITE),
    (HeadingSample(math.nan, 1.0), None, NOT_FINITE),
    (HeadingSample(NOW_S, 1.0, math.nan), None, None),  # no reported accuracy: the configured one
    (PositionFix(NOW_S, 1.0, 2.0, std_m=math.nan, satellites=-1), None, None),
    (PositionFix(NOW_S, 1.0, 2.0, fix_type=2), None, NO_FIX),  # a 2D fix is not enough to steer by
])
def test_stamp_rejection(sample, last_t_s, expected):
    assert stamp_rejection(sample, NOW_S, last_t_s, max_age_s=0.5, max_future_s=0.05) == expected


@pytest.mark.parametrize("kind", ["kalman", "kalman_filterpy", "kalman_input", "kalman_input_filterpy", "difference"])
def test_every_registered_estimator_and_its_gate_satisfy_the_protocol(kind):
    from autopilot.estimation.protocol import Estimator, InputEstimator

    cfg = load_config(overrides=[f"estimator.type={kind}"])
    bare = make_estimator(cfg.estimator)
    assert isinstance(bare, Estimator)
    assert isinstance(bare, InputEstimator) == kind.startswith("kalman_input")
    assert isinstance(make_checked_estimator(cfg.estimator), InputEstimator)
