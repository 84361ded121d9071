"""End to end, short: the closed loop on the paper's experiments and the `autopilot` CLI."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from autopilot import cli
from autopilot.config import Config, ConfigError, load_config
from autopilot.offline.experiments.runner import DIVERGED_ERROR_M, run_closed_loop
from autopilot.offline.experiments.scenarios import DEFAULT_RIVER_TRACK, EXPERIMENTS, K_SWEEP_VALUES

REPO = Path(__file__).resolve().parents[1]
SUMMARY_KEYS = {"experiment", "controller", "duration_s", "control_period_s", "diverged",
                "rse_steady_mean_m", "rse_steady_max_m", "rse_max_m", "settling_time_s",
                "shaft_speed_abs_max_rps", "shaft_accel_mean_rps2", "wall_time_s", "realtime_factor"}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def run(name: str, duration_s: float, overrides=(), path=None):
    experiment = EXPERIMENTS[name]
    cfg = load_config(path, overrides=list(overrides), presets=experiment.presets)
    setup = experiment.build(duration_s, None)
    return cfg, run_closed_loop(cfg, setup.guidance, setup.eta0, setup.duration_s)


def assert_healthy(result, duration_s: float):
    s = result.summary
    assert not result.diverged and result.diverged_at_s is None
    assert s["diverged"] is False and s["diverged_at_s"] is None
    assert s["duration_s"] == duration_s
    for key in ("rse_steady_mean_m", "rse_steady_max_m", "rse_max_m", "shaft_speed_abs_max_rps",
                "shaft_accel_mean_rps2"):
        assert math.isfinite(s[key]), key
    rec = result.recording.arrays()
    assert rec["t_s"][-1] == pytest.approx(duration_s)
    assert np.all(np.isfinite(rec["eta"])) and np.all(np.isfinite(rec["n_rps"]))
    assert rec["eta"].shape == (len(rec["t_s"]), 3) and rec["n_cmd_rps"].shape == (len(rec["t_s"]), 4)


# ---------------------------------------------------------------------------------------------
# run_closed_loop

def test_adaptive_circle_tracks():
    cfg, result = run("circle", 30.0, ["controller.type=adaptive"])
    assert cfg.controller.type == "adaptive" and cfg.controller.update_sign == "corrected"
    assert_healthy(result, 30.0)
    s = result.summary
    # loose bounds, robust to tuning: the 30 s run settles to ~0.1 m (PID: ~1.4 m)
    assert s["rse_max_m"] < 5.0
    assert s["rse_steady_mean_m"] < 0.5
    assert s["control_period_s"] == pytest.approx(1.0 / cfg.loop.rate_hz)
    assert s["steady_start_s"] == pytest.approx(7.5)
    assert s["realtime_factor"] > 1.0


def test_printed_update_sign_diverges():
    _, result = run("circle", 40.0, ["controller.type=adaptive", "controller.update_sign=printed"])
    assert result.diverged is True and result.summary["diverged"] is True
    assert 5.0 < result.diverged_at_s < 30.0
    assert result.summary["diverged_at_s"] == result.diverged_at_s
    assert result.summary["settling_time_s"] is None
    assert result.summary["rse_max_m"] < DIVERGED_ERROR_M  # the diverging sample is not recorded
    assert result.recording.t_s[-1] <= result.diverged_at_s


def test_pid_circle_runs():
    cfg, result = run("circle", 30.0, ["controller.type=pid"])
    assert cfg.controller.type == "pid"
    assert_healthy(result, 30.0)
    assert result.summary["rse_max_m"] < 5.0


def test_station_keeping_in_a_current():
    cfg, result = run("dp", 20.0)
    assert cfg.current.velocity_mps == (0.1, 0.1)
    assert_healthy(result, 20.0)
    assert result.summary["rse_max_m"] < 1.0
    rec = result.recording.arrays()
    np.testing.assert_allclose(rec["eta_d"], np.tile([0.0, 0.0, 1.57], (len(rec["t_s"]), 1)))


def test_station_keeping_current_can_be_overridden():
    cfg = load_config(overrides=["current.velocity_mps=[0,0]"], presets=EXPERIMENTS["dp"].presets)
    assert cfg.current.velocity_mps == (0.0, 0.0)


def test_river_runs_on_the_synthetic_track():
    assert DEFAULT_RIVER_TRACK == REPO / "configs" / "river_synthetic_c70.csv"
    assert DEFAULT_RIVER_TRACK.is_file()
    cfg, result = run("river", 20.0)
    assert cfg.disturbance.force_n == (0.1, -0.1, 0.0)
    assert_healthy(result, 20.0)
    assert result.summary["rse_max_m"] < 1.0
    full = EXPERIMENTS["river"].build(None, None)
    assert full.duration_s == pytest.approx(6400.0, rel=1e-3)


def test_realistic_preset_runs():
    path = REPO / "configs" / "realistic.toml"
    cfg, result = run("circle", 20.0, path=path)
    assert cfg != load_config() and math.isfinite(cfg.plant.max_shaft_speed_rps)
    assert result.summary["control_period_s"] == pytest.approx(1.0 / cfg.loop.rate_hz)
    assert result.summary["shaft_speed_abs_max_rps"] <= cfg.plant.max_shaft_speed_rps + 1e-9
    assert isinstance(result.diverged, bool)


def test_runs_are_deterministic():
    _, a = run("circle", 10.0)
    _, b = run("circle", 10.0)
    assert a.recording.eta == b.recording.eta
    assert a.summary["rse_steady_mean_m"] == b.summary["rse_steady_mean_m"]


def test_progress_callback_reaches_one():
    exp = EXPERIMENTS["circle"]
    setup = exp.build(2.0, None)
    seen = []
    run_closed_loop(load_config(), setup.guidance, setup.eta0, 2.0, progress=seen.append)
    assert seen[0] == 0.0 and seen[-1] == 1.0 and seen == sorted(seen)


# ---------------------------------------------------------------------------------------------
# CLI

def test_cli_experiment_writes_json_and_png(tmp_path, capsys):
    json_path, png_path = tmp_path / "out" / "c.json", tmp_path / "c.png"
    code = cli.main(["experiment", "circle", "--duration", "20", "--json", str(json_path),
                     "--plot", str(png_path)])
    assert code == 0
    payload = json.loads(json_path.read_text())
    assert SUMMARY_KEYS <= payload.keys()
    assert payload["experiment"] == "circle" and payload["controller"] == "robust"  # the default
    assert payload["duration_s"] == 20.0 and payload["control_period_s"] == pytest.approx(
        1.0 / load_config().loop.rate_hz)
    assert payload["diverged"] is False
    assert png_path.read_bytes()[:8] == PNG_SIGNATURE
    out = capsys.readouterr().out
    assert "circle (robust)" in out and f"plot: {png_path}" in out


def test_cli_json_has_no_nan(tmp_path):
    # A diverged run has NaN/inf-free JSON: non-finite numbers become null.
    path = tmp_path / "p.json"
    assert cli.main(["experiment", "circle", "--duration", "40", "--quiet", "--json", str(path),
                     "--controller", "adaptive", "--set", "controller.update_sign=printed"]) == 0
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    payload = json.loads(text)
    assert payload["diverged"] is True and 5.0 < payload["diverged_at_s"] < 30.0


def test_cli_controller_flag(tmp_path):
    path = tmp_path / "pid.json"
    assert cli.main(["experiment", "dp", "--controller", "pid", "--duration", "5", "--json",
                     str(path)]) == 0
    assert json.loads(path.read_text())["controller"] == "pid"


def test_cli_k_sweep(tmp_path):
    path = tmp_path / "k.json"
    assert cli.main(["experiment", "k-sweep", "--duration", "10", "--json", str(path)]) == 0
    payload = json.loads(path.read_text())
    assert payload["experiment"] == "k-sweep"
    assert payload["controller"] == "adaptive"  # the paper's k, whatever the default controller
    assert len(payload["runs"]) == 4
    assert [r["k"] for r in payload["runs"]] == list(K_SWEEP_VALUES)
    assert payload["k_values"] == list(K_SWEEP_VALUES)
    assert all(r["experiment"] == "circle" and r["duration_s"] == 10.0 for r in payload["runs"])
    assert isinstance(payload["error_falls_with_k"], bool)


def test_cli_unknown_set_key(capsys):
    code = cli.main(["experiment", "circle", "--duration", "1", "--set", "controller.kk=3"])
    assert code == 2
    with pytest.raises(ConfigError) as info:
        load_config(overrides=["controller.kk=3"])
    err = capsys.readouterr().err
    assert str(info.value) in err
    assert "unknown key" in err and "controller.k" in err


@pytest.mark.parametrize("args", [
    ["--set", "controller.k=-1"],
    ["--set", "controller.update_sign=sideways"],
    ["--set", "noequals"],
    ["--config", "/nonexistent/vessel.toml"],
])
def test_cli_config_errors_return_2(args, capsys):
    assert cli.main(["experiment", "circle", "--duration", "1", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ")


@pytest.mark.parametrize("duration", ["0", "-5", "nan", "inf", "-inf"])
def test_cli_bad_duration(duration, capsys):
    assert cli.main(["experiment", "circle", f"--duration={duration}"]) == 2
    assert "--duration must be a positive number" in capsys.readouterr().err


def test_cli_non_numeric_duration_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["experiment", "circle", "--duration", "abc"])
    assert info.value.code == 2


def test_cli_config_prints_toml_that_loads_back(tmp_path, capsys):
    assert cli.main(["config"]) == 0
    text = capsys.readouterr().out
    path = tmp_path / "effective.toml"
    path.write_text(text)
    assert load_config(path) == load_config() == Config()


def test_cli_config_with_overrides_round_trips(tmp_path, capsys):
    overrides = ["controller.k=250", "plant.max_shaft_speed_rps=inf", "current.velocity_mps=[0.1,-0.2]"]
    argv = ["config"]
    for o in overrides:
        argv += ["--set", o]
    assert cli.main(argv) == 0
    path = tmp_path / "effective.toml"
    path.write_text(capsys.readouterr().out)
    loaded = load_config(path)
    assert loaded == load_config(overrides=overrides)
    assert loaded.controller.k == 250.0 and math.isinf(loaded.plant.max_shaft_speed_rps)


def test_cli_config_bad_key(capsys):
    assert cli.main(["config", "--set", "vessel.mass=3"]) == 2
    assert "unknown key" in capsys.readouterr().err


def test_cli_track_import_writes_a_scaled_local_track(tmp_path, capsys):
    from autopilot.cli import main
    from autopilot.guidance.track import load_track_csv

    ais = tmp_path / "ais.csv"
    # Two fixes 700 m apart due north, 70 s apart: at 1:70, 10 m and 70 / sqrt(70) s.
    ais.write_text("time,lat,lon\n0,51.88,4.35\n70,51.886294,4.35\n")
    out = tmp_path / "track.csv"
    assert main(["track", "import", str(ais), "--out", str(out)]) == 0
    track = load_track_csv(out)
    assert track.x_n_m[-1] == pytest.approx(10.0, rel=2e-3)
    assert track.t_s[-1] == pytest.approx(70.0 / 70.0**0.5, rel=1e-6)
    assert main(["track", "import", str(tmp_path / "missing.csv"), "--out", str(out)]) != 0
    assert "missing.csv" in capsys.readouterr().err


@pytest.mark.scenario
def test_robustness_sweep_runs_every_controller_on_every_departure(tmp_path, capsys):
    from autopilot.cli import main

    out = tmp_path / "robustness.json"
    png = tmp_path / "robustness.png"
    assert main(["experiment", "robustness", "--duration", "4", "--json", str(out), "--plot", str(png)]) == 0
    import json

    from autopilot.offline.experiments.robustness import CONTROLLERS, SWEEPS

    runs = json.loads(out.read_text())["runs"]
    assert len(runs) == len(CONTROLLERS) * sum(len(v) for v in SWEEPS.values())
    assert {(r["controller"], r["parameter"]) for r in runs} == {(c, k) for c in CONTROLLERS for k in SWEEPS}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = capsys.readouterr().out
    assert "motor lag 0.3 s" in table and "reverse ratio 0.3" in table
