"""docs/experiments.md's results table, re-measured: the paper's claims at the defaults, full length.

These are the slowest tests (about 10 full 400 s runs, spread over the machine's cores); they keep
every figure it quotes true of the code as it is.
"""
from __future__ import annotations

import pytest

from autopilot.config import load_config
from autopilot.offline.experiments.runner import run_closed_loop
from autopilot.offline.experiments.scenarios import EXPERIMENTS, K_SWEEP_VALUES
from testing import batch

pytestmark = pytest.mark.scenario

RUNS = {
    "circle/adaptive": ("circle", ["controller.type=adaptive"]),
    "circle/robust": ("circle", ["controller.type=robust"]),
    "circle/pid": ("circle", ["controller.type=pid"]),
    "dp/adaptive": ("dp", ["controller.type=adaptive"]),
    "dp/pid": ("dp", ["controller.type=pid"]),
    **{f"k-sweep/{k:g}": ("circle", ["controller.type=adaptive", f"controller.k={k}"])
       for k in K_SWEEP_VALUES if k != 500.0},
}


def _run(name_and_overrides):
    name, overrides = name_and_overrides
    experiment = EXPERIMENTS[name]
    cfg = load_config(overrides=overrides, presets=experiment.presets)
    setup = experiment.build(None, None)
    return run_closed_loop(cfg, setup.guidance, setup.eta0, setup.duration_s).summary


@pytest.fixture(scope="module")
def results() -> dict[str, dict]:
    return batch.results(__name__, RUNS, _run)


def test_circle_adaptive_tracks_and_pid_is_at_least_five_times_worse(results):
    adaptive, pid = results["circle/adaptive"], results["circle/pid"]
    assert not adaptive["diverged"] and not pid["diverged"]
    assert adaptive["rse_steady_mean_m"] <= 0.10
    assert pid["rse_steady_mean_m"] >= 5.0 * adaptive["rse_steady_mean_m"]


def test_on_the_papers_circle_the_robust_default_is_no_worse_than_the_paper_faithful_controller(results):
    robust, adaptive = results["circle/robust"], results["circle/adaptive"]
    assert not robust["diverged"]
    assert robust["rse_steady_mean_m"] <= adaptive["rse_steady_mean_m"]
    assert robust["beyond_capacity_fraction"] == 0.0  # the paper's thrusters have no shaft-speed limit


def test_station_keeping_in_current(results):
    adaptive, pid = results["dp/adaptive"], results["dp/pid"]
    assert adaptive["rse_steady_mean_m"] <= 0.10
    # The PID with wrong thrust coefficients and no integral action holds a standing offset:
    # its error is large and constant (it has stopped moving), not oscillating.
    assert pid["rse_steady_mean_m"] > 0.5
    assert pid["rse_steady_max_m"] - pid["rse_steady_mean_m"] < 0.01


def test_error_falls_strictly_as_k_grows(results):
    by_k = {k: results["circle/adaptive" if k == 500.0 else f"k-sweep/{k:g}"]["rse_steady_mean_m"]
            for k in K_SWEEP_VALUES}
    means = [by_k[k] for k in sorted(by_k)]
    assert all(a > b for a, b in zip(means, means[1:])), by_k
