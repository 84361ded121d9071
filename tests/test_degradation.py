"""Beyond capacity: the integrators stop (anti-windup), the reference slows along its path
(governor), and the path metrics measure the distance to the path itself."""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.config import load_config
from autopilot.controllers import make_controller
from autopilot.offline.experiments.path_metrics import PathMetrics, PathProjector
from autopilot.offline.experiments.scenarios import REPO_CONFIGS
from autopilot.guidance.governor import GovernorSettings, PathSpeedGovernor
from autopilot.guidance.legs import Arc
from autopilot.messages import NavState, Reference

REALISTIC = REPO_CONFIGS / "realistic.toml"
DT_S = 0.05


def _nav(t_s, bias):
    return NavState(t_s=t_s, eta=np.zeros(3), nu=np.zeros(3), accel_bias_ned=np.array(bias, dtype=float))


def _run_episode(anti_windup_s: float):
    """60 s far from the reference with an estimator bias that keeps growing (what the bias of
    thrusters at their limits does), then 30 s at the reference with the bias back to small."""
    cfg = load_config(REALISTIC, overrides=["controller.type=robust", f"robust.anti_windup_s={anti_windup_s}"])
    ctl = make_controller(cfg, DT_S)
    far = Reference(t_s=0.0, eta_d=np.array([30.0, 0.0, 0.0]), eta_d_dot=np.zeros(3))
    here = Reference(t_s=0.0, eta_d=np.zeros(3), eta_d_dot=np.zeros(3))
    episode = []
    for i in range(1200):
        out = ctl.step(_nav(i * DT_S, (-0.002 * i * DT_S, 0.0, 0.0)), far, DT_S)
        episode.append((out.beyond_capacity, ctl.held_bias_ned, float(out.tau_n[0]),
                        ctl.gain_forward.tolist() + ctl.gain_reverse.tolist()))
    after = []
    for i in range(600):
        out = ctl.step(_nav(60.0 + i * DT_S, (-0.001, 0.0, 0.0)), here, DT_S)
        after.append((out.beyond_capacity, ctl.held_bias_ned))
    return episode, after


def test_held_integrators_are_bounded_through_a_long_beyond_capacity_episode_and_come_back():
    episode, after = _run_episode(anti_windup_s=math.inf)
    beyond = [e for e in episode[1:] if e[0]]
    assert len(beyond) > 1000, "the episode must really be beyond capacity"
    # The compensated bias is the one from before the episode; the gains do not move.
    held = {e[1] for e in beyond}
    assert len(held) == 1 and abs(next(iter(held))[0]) < 0.001
    assert {tuple(e[3]) for e in beyond} == {tuple(beyond[0][3])}
    # After it: within capacity, and the force law uses the estimator's bias again.
    assert not any(b for b, _ in after[-400:])
    assert after[-1][1] == pytest.approx((-0.001, 0.0, 0.0))


def test_without_anti_windup_the_demand_winds_up_with_the_bias():
    held_tau = [e[2] for e in _run_episode(anti_windup_s=math.inf)[0][100:]]
    wound_tau = [e[2] for e in _run_episode(anti_windup_s=0.0)[0][100:]]
    assert max(held_tau) - min(held_tau) < 0.05  # bounded: the PD on a fixed error, filtered
    assert max(wound_tau) - min(wound_tau) > 2.0  # grows with the 0.12 m/s^2 bias, times the mass


def test_back_calculation_tracks_the_bias_only_slowly_beyond_capacity_and_exactly_after():
    tracking_s = load_config(REALISTIC).robust.anti_windup_s
    assert 0.0 < tracking_s < math.inf  # the default is back-calculation
    episode, after = _run_episode(anti_windup_s=tracking_s)
    beyond = [e for e in episode[1:] if e[0]]
    assert len(beyond) > 1000
    # The estimate falls at 0.002 m/s^2 per second; a first-order tracker with time constant T
    # lags it by 0.002 T in the end, and never overtakes it.
    t_end_s, compensated = 1199 * DT_S, beyond[-1][1][0]
    assert -0.002 * t_end_s < compensated < -0.002 * t_end_s + 0.002 * tracking_s * 1.05
    assert {tuple(e[3]) for e in beyond} == {tuple(beyond[0][3])}  # the gains stay frozen
    assert not any(b for b, _ in after[-400:])
    assert after[-1][1] == pytest.approx((-0.001, 0.0, 0.0))


def governed(guidance, g: PathSpeedGovernor, t_s: float):
    """The reference on the governor's path time, as the navigator composes it for every mode."""
    return g.scale(guidance.reference(g.path_time(t_s)), t_s)


def test_governor_is_exact_while_never_beyond_capacity():
    g = PathSpeedGovernor()
    circle = Arc.circle(10.0, 0.2)
    for i in range(1000):
        t = i * 0.01
        a, b = governed(circle, g, t), circle.reference(t)
        assert a.eta_d.tolist() == b.eta_d.tolist() and a.eta_d_dot.tolist() == b.eta_d_dot.tolist()
        g.note_capacity(False, 0.01)
    assert g.lag_s == 0.0 and g.active_ticks == 0


def test_governor_slows_to_a_stop_beyond_capacity_and_recovers():
    settings = GovernorSettings(slow_down_s=4.0, recover_s=20.0)
    g = PathSpeedGovernor(settings)
    circle = Arc.circle(10.0, 0.2)
    t, dt = 0.0, 0.05
    taus = []
    for _ in range(int(30 / dt)):  # 30 s beyond capacity
        taus.append(g.path_time(t))
        governed(circle, g, t)
        g.note_capacity(True, dt)
        t += dt
    assert g.speed_ratio == 0.0
    assert taus[-1] == pytest.approx(2.0, abs=0.06)  # the area under the 4 s ramp from 1 to 0
    assert np.all(governed(circle, g, t).eta_d_dot == 0.0)  # stopped on the path, not off it
    for _ in range(int(25 / dt)):  # capacity back: 20 s to full speed
        governed(circle, g, t)
        g.note_capacity(False, dt)
        t += dt
    assert g.speed_ratio == 1.0
    ref = governed(circle, g, t)
    assert math.hypot(*ref.eta_d_dot[:2]) == pytest.approx(0.2)
    assert math.hypot(ref.eta_d[0], ref.eta_d[1]) == pytest.approx(10.0)  # still on the circle


def test_path_error_is_the_distance_to_the_path_and_lag_the_schedule_lost():
    circle = Arc.circle(10.0, 0.2)
    metrics = PathMetrics(PathProjector(circle, 0.0, 400.0), 400.0)
    # A vessel 0.3 m outside the circle and 20 s behind its schedule (4 m of arc).
    for i in range(4000):
        t = i * 0.1
        phase = 0.02 * max(0.0, t - 20.0)
        metrics.add(t, 10.3 * math.cos(phase), 10.3 * math.sin(phase), t)
    s = metrics.summary()
    assert s["path_error_mean_m"] == pytest.approx(0.3, abs=1e-3)
    assert s["along_track_lag_s"] == pytest.approx(20.0, abs=0.05)


# --- the commanded acceleration's own uncertainty -----------------------------------------------

def _input_filters():
    from autopilot.estimation.decoupled_input import DecoupledInputKalmanEstimator
    from autopilot.estimation.filterpy_reference import InputKalmanEstimator

    args = (0.02, 0.008727, 0.005, 0.005, 0.05, 0.0005, 0.0005)
    return InputKalmanEstimator(*args), DecoupledInputKalmanEstimator(*args)


def test_input_uncertainty_is_the_same_in_the_scalar_filter_and_its_filterpy_reference():
    rng = np.random.default_rng(3)
    ref, fast = _input_filters()
    for e in (ref, fast):
        e.reset(0.0, (1.0, 2.0, 0.3))
    for k in range(1, 2001):
        t = k * 0.05
        accel = rng.normal(0.0, 0.02, 3)
        std = np.abs(rng.normal(0.0, 0.01, 3)) if k % 7 else None  # sometimes none: exact input
        fix = (1.0 + rng.normal(0, 0.02), 2.0 + rng.normal(0, 0.02)) if k % 2 == 0 else None
        for e in (ref, fast):
            e.predict(t)
            if fix is not None:
                e.update_position(t, *fix)
            e.update_heading(t, 0.3 + rng.normal(0, 0.0))
            e.set_input(accel, std)
        assert np.allclose(ref.covariance, fast.covariance, rtol=1e-12, atol=1e-15 * np.max(np.abs(ref.covariance)) + 1e-18)
        assert np.allclose(ref.state_vector, fast.state_vector, rtol=1e-12, atol=1e-13)


def test_input_uncertainty_widens_the_prediction_and_bad_values_are_refused():
    exact, unsure = _input_filters()[1], _input_filters()[1]
    for e in (exact, unsure):
        e.reset(0.0, (0.0, 0.0, 0.0))
    exact.set_input((0.1, 0.0, 0.0))
    unsure.set_input((0.1, 0.0, 0.0), (0.05, 0.0, 0.0))
    for e in (exact, unsure):
        e.predict(1.0)
    assert unsure.pose_variances()[0] > exact.pose_variances()[0]
    assert unsure.pose_variances()[1] == exact.pose_variances()[1]  # only the uncertain axis
    for bad in ((math.nan, 0.0, 0.0), (-0.1, 0.0, 0.0), (0.1, 0.2)):
        before = unsure.rejected_samples
        unsure.set_input((0.2, 0.0, 0.0), bad)
        assert unsure.rejected_samples == before + 1
    unsure.predict(2.0)
    assert unsure.state(2.0).nu is not None


@pytest.fixture(scope="module")
def weak_circle():
    """The realistic circle's summary under robust and the given overrides, each run once: the
    default input uncertainty (0.3) at thrust x0.5 is both tests' case."""
    from functools import cache

    from autopilot.offline.experiments.runner import run_closed_loop
    from autopilot.offline.experiments.scenarios import EXPERIMENTS

    @cache
    def summary(*overrides: str) -> dict:
        cfg = load_config(REALISTIC, overrides=["controller.type=robust", *overrides])
        setup = EXPERIMENTS["circle"].build(None, None)
        return run_closed_loop(cfg, setup.guidance, setup.eta0, setup.duration_s).summary

    return summary


@pytest.mark.scenario
@pytest.mark.parametrize("uncertainty, within_target", [(0.3, True), (0.0, False)])
def test_the_input_uncertainty_is_what_keeps_weak_thrusters_on_the_path(weak_circle, uncertainty, within_target):
    """Thrust x0.5 against the paper's K_T (the thrusters give a third of what the map says):
    with the input's uncertainty the estimator leans on the fixes and the vessel keeps within
    10 cm of the path; without it (governor and back-calculation still on) it does not."""
    assert load_config(REALISTIC).robust.thrust_uncertainty == 0.3  # the default: the next test's run
    overrides = ("plant.thrust_scale=0.5",) + (() if uncertainty == 0.3 else (f"robust.thrust_uncertainty={uncertainty}",))
    assert (weak_circle(*overrides)["path_error_mean_m"] <= 0.10) is within_target


@pytest.mark.parametrize("departures", [("plant.thrust_scale=0.5",),
                                        ("plant.thrust_scale=0.7", "plant.reverse_ratio=0.3")])
@pytest.mark.scenario
def test_issue_16_targets_beyond_capacity_keep_within_10_cm_of_the_path(weak_circle, departures):
    summary = weak_circle(*departures)
    assert not summary["diverged"] and summary["estimator_rejected_samples"] == 0
    assert summary["path_error_mean_m"] <= 0.10
    assert summary["beyond_capacity_fraction"] > 0.0 and summary["governor_active_fraction"] > 0.0
