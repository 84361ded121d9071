"""The robust adaptive controller: bounds, anti-windup, weathervaning, and the measured claims
the README quotes for it (full-length runs, in parallel)."""
from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from autopilot.config import load_config
from autopilot.controllers import make_controller
from autopilot.experiments.runner import run_closed_loop
from autopilot.experiments.scenarios import EXPERIMENTS, REPO_CONFIGS
from autopilot.messages import NavState, Reference

REALISTIC = REPO_CONFIGS / "realistic.toml"


def controller(overrides=(), config=None):
    cfg = load_config(config, overrides=["controller.type=robust", *overrides])
    return cfg, make_controller(cfg, 1.0 / cfg.loop.rate_hz)


def nav(eta=(0.0, 0.0, 0.0), nu=(0.0, 0.0, 0.0)):
    return NavState(0.0, np.array(eta, dtype=float), np.array(nu, dtype=float))


def ref(eta_d, heading_free=False):
    return Reference(0.0, np.array(eta_d, dtype=float), np.zeros(3), heading_free=heading_free)


def test_learned_gains_stay_in_their_box():
    cfg, c = controller(["robust.gamma=50"])
    rng = np.random.default_rng(3)
    for _ in range(2000):
        c.step(nav(nu=rng.normal(0, 1.0, 3)), ref(rng.normal(0, 20.0, 3)), 0.05)
    for gains in (c.gain_forward, c.gain_reverse):
        assert np.all(gains >= cfg.robust.gain_min) and np.all(gains <= cfg.robust.gain_max)
    assert np.any(c.gain_forward == cfg.robust.gain_max) or np.any(c.gain_forward == cfg.robust.gain_min)


@pytest.mark.parametrize("constrained", [True, False])
def test_commands_never_exceed_the_shaft_speed_limit_and_a_clipped_thruster_does_not_learn(constrained):
    _, c = controller([f"robust.constrained_allocation={str(constrained).lower()}", "plant.max_shaft_speed_rps=30",
                       "robust.gamma=1"])
    before = c.gain_forward.copy(), c.gain_reverse.copy()
    out = c.step(nav(), ref((0.0, 50.0, 0.0)), 0.05)  # 50 m to starboard: far beyond capacity
    assert np.all(np.abs(out.n_rps) <= 30.0)
    assert out.saturated.any()
    for gains, previous in zip((c.gain_forward, c.gain_reverse), before):
        np.testing.assert_array_equal(gains[out.saturated], previous[out.saturated])
    if constrained:
        assert c.demand_beyond_capacity


def test_unsaturated_allocation_is_the_pseudo_inverse():
    _, constrained = controller(["robust.constrained_allocation=true"])
    _, plain = controller(["robust.constrained_allocation=false"])
    a = constrained.step(nav(), ref((0.05, 0.02, 0.01)), 0.05)
    b = plain.step(nav(), ref((0.05, 0.02, 0.01)), 0.05)
    np.testing.assert_allclose(a.thrust_n, b.thrust_n, rtol=1e-12, atol=1e-15)
    assert not a.saturated.any()


def test_the_commanded_acceleration_is_m_inverse_tau_at_rest():
    cfg, c = controller()
    out = c.step(nav(eta=(0.0, 0.0, math.pi / 2)), ref((1.0, 0.0, math.pi / 2)), 0.05)
    a_body = np.linalg.solve(c.mass, out.tau_n)
    # At rest the body frame is only rotated: heading north-east 90 deg means body x points east.
    np.testing.assert_allclose(out.accel_cmd_ned, [-a_body[1], a_body[0], a_body[2]], atol=1e-12)


def test_weathervaning_turns_the_bow_towards_the_demanded_force_at_the_rate_limit():
    cfg, c = controller(["robust.weathervane_filter_s=0"])
    heading = 0.0
    # The station lies 5 m east: the force the vessel must make points east (psi = pi/2).
    for _ in range(200):
        c.step(nav(eta=(0.0, 0.0, heading)), ref((0.0, 5.0, 0.0), heading_free=True), 0.05)
    turned = c.weathervane_psi
    assert 0.0 < turned <= 200 * 0.05 * cfg.robust.weathervane_rate_radps + 1e-9
    for _ in range(3000):
        c.step(nav(eta=(0.0, 0.0, heading)), ref((0.0, 5.0, 0.0), heading_free=True), 0.05)
    assert c.weathervane_psi == pytest.approx(math.pi / 2, abs=0.05)


# --- the README's figures, re-measured ---------------------------------------------------------

RUNS = {
    "ideal/robust": ("circle", None, ["controller.type=robust"]),
    "ideal/adaptive": ("circle", None, []),
    "realistic": ("circle", REALISTIC, ["controller.type=robust"]),
    "thrust x0.7": ("circle", REALISTIC, ["controller.type=robust", "plant.thrust_scale=0.7"]),
    "thrust x1.5": ("circle", REALISTIC, ["controller.type=robust", "plant.thrust_scale=1.5"]),
    "reverse 0.3": ("circle", REALISTIC, ["controller.type=robust", "plant.reverse_ratio=0.3"]),
}


def _run(job):
    name, config, overrides = job
    experiment = EXPERIMENTS[name]
    cfg = load_config(config, overrides=overrides, presets=experiment.presets)
    setup = experiment.build(None, None)
    return run_closed_loop(cfg, setup.guidance, setup.eta0, setup.duration_s).summary


@pytest.fixture(scope="module")
def claims():
    with ProcessPoolExecutor(max_workers=2) as pool:
        return dict(zip(RUNS, pool.map(_run, RUNS.values())))


def test_realistic_circle_meets_its_targets(claims):
    run = claims["realistic"]
    assert not run["diverged"]
    assert run["rse_steady_mean_m"] <= 0.05
    assert run["shaft_accel_mean_rps2"] <= 5.0


@pytest.mark.parametrize("name", ["thrust x0.7", "thrust x1.5", "reverse 0.3"])
def test_it_learns_a_wrong_thruster_map_online(claims, name):
    assert not claims[name]["diverged"]
    assert claims[name]["rse_steady_mean_m"] <= 0.10


def test_in_the_papers_ideal_setting_it_is_no_worse_than_the_paper_faithful_controller(claims):
    assert claims["ideal/robust"]["rse_steady_mean_m"] <= claims["ideal/adaptive"]["rse_steady_mean_m"]
