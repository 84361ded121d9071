"""Tests of autopilot.config: layering, validation messages, round trips and the docs."""
from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, strategies as st

from autopilot.config import (DERIVED_KEYS, Config, ConfigError, get_value, iter_params, load_config,
                              params_markdown, to_toml, with_values)

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "x.toml"
    path.write_text(text)
    return path


# --- defaults and shipped files -------------------------------------------------------------

def test_cybership2_file_is_exactly_the_defaults():
    assert load_config(CONFIGS / "cybership2.toml") == Config()


def test_cybership2_file_lists_every_key():
    data = tomllib.loads((CONFIGS / "cybership2.toml").read_text())
    listed = {f"{s}.{k}" for s, table in data.items() for k in table}
    assert listed == {p.key for p in iter_params()}


def test_defaults_pass_validation():
    assert with_values(Config(), {}) == Config()
    assert load_config() == Config()


def test_realistic_overrides_only_the_listed_keys():
    expected = {
        "plant.max_shaft_speed_rps": 30.0, "plant.motor_time_constant_s": 0.1,
        "plant.reverse_ratio": 0.5, "plant.kt_zero_advance_ratio": 1.0,
        "sensors.position_noise_m": 0.02, "sensors.position_rate_hz": 10.0,
        "sensors.heading_noise_rad": 0.008727, "loop.rate_hz": 20.0,
        # The estimator tuned for that sensor suite (robust-control issue).
        "estimator.type": "kalman_input", "estimator.position_std_m": 0.02,
        "estimator.heading_std_rad": 0.008727, "estimator.accel_std_mps2": 0.005,
        "estimator.yaw_accel_std_radps2": 0.005, "estimator.bias_std_mps2": 0.0005,
        "estimator.yaw_bias_std_radps2": 0.0005,
    }
    cfg = load_config(CONFIGS / "realistic.toml")
    for key, value in expected.items():
        assert get_value(cfg, key) == value, key
    assert cfg == with_values(Config(), expected)
    assert math.degrees(cfg.sensors.heading_noise_rad) == pytest.approx(0.5, abs=1e-4)


def test_config_is_immutable_and_hashable():
    cfg = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.controller.k = 1.0  # type: ignore[misc]
    assert isinstance(cfg.thrusters.configuration[0], tuple)
    assert hash(cfg) == hash(Config())


# --- file errors ------------------------------------------------------------------------------

FILE_ERRORS = [
    ("unknown key", "[controller]\nkk = 5\n",
     "controller.kk: unknown key (did you mean controller.k?)"),
    ("key in the wrong section", "[controller]\nk_p = 1.0\n",
     "controller.k_p: unknown key (did you mean pid.k_p?)"),
    ("unknown section", "[contoller]\nk = 5\n",
     "contoller: unknown section (did you mean controller?)"),
    ("section not a table", "controller = 5\n",
     "controller: expected a table [controller], got 5"),
    ("wrong type", '[controller]\nk = "fast"\n',
     "controller.k: expected a number > 0 and <= 10000, got 'fast'"),
    ("bool for float", "[controller]\nk = true\n",
     "controller.k: expected a number > 0 and <= 10000, got True"),
    ("bool for int", "[controller]\nneurons = true\n",
     "controller.neurons: expected an integer >= 1 and <= 10000, got True"),
    ("float for int", "[controller]\nneurons = 50.0\n",
     "controller.neurons: expected an integer >= 1 and <= 10000, got 50.0"),
    ("number for bool", "[controller]\nstate_uncertainty = 1\n",
     "controller.state_uncertainty: expected true or false, got 1"),
    ("out of range", "[controller]\nk = -5\n",
     "controller.k: expected a number > 0 and <= 10000, got -5"),
    ("exclusive upper bound", "[plant]\nwake_fraction = 1.0\n",
     "plant.wake_fraction: expected a number >= 0 and < 1, got 1.0"),
    ("above maximum", "[controller]\nneurons = 10001\n",
     "controller.neurons: expected an integer >= 1 and <= 10000, got 10001"),
    ("bad choice", '[controller]\nupdate_sign = "foo"\n',
     "controller.update_sign: expected one of 'corrected', 'printed', got 'foo'"),
    ("NaN", "[controller]\nk = nan\n", "controller.k: expected a number > 0 and <= 10000, got nan"),
    ("NaN where inf is fine", "[plant]\nmax_shaft_speed_rps = nan\n",
     "plant.max_shaft_speed_rps: expected a number > 0, got nan"),
    ("inf not allowed", "[vessel]\nmass_kg = inf\n",
     "vessel.mass_kg: expected a finite number > 0, got inf"),
    ("inf in an unbounded float", "[vessel]\nx_u = -inf\n",
     "vessel.x_u: expected a finite number, got -inf"),
    ("fixed list length", "[current]\nvelocity_mps = [0.1]\n",
     "current.velocity_mps: expected a list of 2 numbers, got 1"),
    ("scalar for list", "[disturbance]\nforce_n = 1.0\n",
     "disturbance.force_n: expected a list of 3 numbers, got 1.0"),
    ("per-thruster length", "[thrusters]\nk_t = [0.1, 0.1, 0.1]\n",
     "thrusters.k_t: expected a list of 4 numbers, got 3"),
    ("per-thruster length in another section", "[pid]\nk_t_assumed = [0.1, 0.1]\n",
     "pid.k_t_assumed: expected a list of 4 numbers, got 2"),
    ("list element out of range", "[thrusters]\ndiameter_m = [0.08, -1, 0.05, 0.05]\n",
     "thrusters.diameter_m[1]: expected a number > 0, got -1"),
    ("matrix rows", "[thrusters]\nconfiguration = [[1, 1, 0, 0]]\n",
     "thrusters.configuration: expected a list of 3 rows, got 1"),
    ("matrix row length", "[thrusters]\nconfiguration = [[1, 1, 0, 0], [0, 0, 1, 1], [1, 2, 3]]\n",
     "thrusters.configuration[2]: expected a list of 4 numbers, got 3"),
    ("matrix element", '[thrusters]\nconfiguration = [[1, 1, 0, 0], [0, "a", 1, 1], [1, 2, 3, 4]]\n',
     "thrusters.configuration[1][1]: expected a number, got 'a'"),
    ("duplicate names", '[thrusters]\nnames = ["a", "a"]\n',
     "thrusters.names: expected a non-empty list of unique strings, got ['a', 'a']"),
    ("no names", "[thrusters]\nnames = []\n",
     "thrusters.names: expected a non-empty list of unique strings, got []"),
    ("fewer names than lists", '[thrusters]\nnames = ["a", "b", "c"]\n',
     "thrusters.configuration[0]: expected a list of 3 numbers, got 4"),
]


@pytest.mark.parametrize("text, message", [c[1:] for c in FILE_ERRORS],
                         ids=[c[0] for c in FILE_ERRORS])
def test_file_errors_name_the_file_and_key(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(err.value) == f"{path}: {message}"


def test_invalid_toml_gives_the_line(tmp_path):
    path = write(tmp_path, "[controller]\nk = 5\nmu = \n")
    with pytest.raises(ConfigError, match=r"line 3: invalid TOML: Invalid value") as err:
        load_config(path)
    assert str(err.value).startswith(f"{path}: line 3: invalid TOML: ")


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(err.value) == f"no such config file: {path}"


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


def test_a_vessel_with_three_thrusters(tmp_path):
    path = write(tmp_path, """
[thrusters]
names = ["port", "starboard", "bow"]
configuration = [[1, 1, 0], [0, 0, 1], [-0.1, 0.1, 0.5]]
diameter_m = [0.08, 0.08, 0.05]
k_t = [0.08, 0.08, 0.07]
[pid]
k_t_assumed = [0.12, 0.12, 0.1]
[esc]
indices = [0, 1, 2]
node_ids = [20, 21, 22]
[robust]
k_t_nominal = [0.12, 0.12, 0.1]
""")
    cfg = load_config(path)
    assert cfg.thrusters.configuration[2] == (-0.1, 0.1, 0.5)
    assert all(isinstance(x, float) for row in cfg.thrusters.configuration for x in row)


def test_missing_keys_keep_defaults(tmp_path):
    cfg = load_config(write(tmp_path, "[controller]\nk = 250\n"))
    assert cfg == dataclasses.replace(
        Config(), controller=dataclasses.replace(Config().controller, k=250.0))
    assert type(cfg.controller.k) is float


# --- --set ------------------------------------------------------------------------------------

SET_CASES = [
    ("controller.k=750", "controller.k", 750.0),
    ("controller.k = 1e3", "controller.k", 1000.0),
    ("controller.neurons=50", "controller.neurons", 50),
    ("current.velocity_mps=[0.1,0.1]", "current.velocity_mps", (0.1, 0.1)),
    ("plant.max_shaft_speed_rps=inf", "plant.max_shaft_speed_rps", math.inf),
    ("controller.update_sign=printed", "controller.update_sign", "printed"),
    ('controller.type="pid"', "controller.type", "pid"),
    ("controller.state_uncertainty=true", "controller.state_uncertainty", True),
    ("disturbance.force_n=[1, -2, 0.5]", "disturbance.force_n", (1.0, -2.0, 0.5)),
]


@pytest.mark.parametrize("text, key, value", SET_CASES)
def test_set_parses_toml_values_or_bare_strings(text, key, value):
    got = get_value(load_config(overrides=[text]), key)
    assert got == value and type(got) is type(value)


SET_ERRORS = [
    ("controller.k", "--set controller.k: expected key=value"),
    ("=5", "--set =5: expected key=value"),
    ("controller.k=abc", "--set controller.k=abc: expected a number > 0 and <= 10000, got 'abc'"),
    ("controller.k=0", "--set controller.k=0: expected a number > 0 and <= 10000, got 0"),
    ("controller.kk=5", "--set controller.kk=5: unknown key (did you mean controller.k?)"),
    ("neurons=5", "--set neurons=5: unknown key (did you mean controller.neurons?)"),
    ("controller.update_sign=foo",
     "--set controller.update_sign=foo: expected one of 'corrected', 'printed', got 'foo'"),
    ("thrusters.k_t=[0.1,-1,0.1,0.1]",
     "--set thrusters.k_t=[0.1,-1,0.1,0.1]: thrusters.k_t[1]: expected a number > 0, got -1"),
    ("thrusters.k_t=[0.1,0.1]",
     "--set thrusters.k_t=[0.1,0.1]: expected a list of 4 numbers, got 2"),
    # A key left at its default but made inconsistent by the override is blamed on the override.
    ('thrusters.names=["a","b","c","d","e"]',
     '--set thrusters.names=["a","b","c","d","e"]: thrusters.configuration[0]: '
     "expected a list of 5 numbers, got 4"),
]


@pytest.mark.parametrize("text, message", SET_ERRORS)
def test_set_errors(text, message):
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[text])
    assert str(err.value) == message


NODE_ID_ERRORS = [
    ("esc.indices=[0,1,1,2]", "--set esc.indices=[0,1,1,2]: expected a list of unique integers, got [0, 1, 1, 2]"),
    ("esc.node_ids=[20,21,21,23]",
     "--set esc.node_ids=[20,21,21,23]: expected a list of unique integers, got [20, 21, 21, 23]"),
    ("can.node_id=22", "--set can.node_id=22: the autopilot's can.node_id 22 is also an ESC's "
                       "(esc.node_ids = [20, 21, 22, 23]): expected node ids that differ"),
    ("esc.node_ids=[20,10,22,23]", "--set esc.node_ids=[20,10,22,23]: the autopilot's can.node_id 10 is also an "
                                   "ESC's (esc.node_ids = [20, 10, 22, 23]): expected node ids that differ"),
    ("esc.battery_node_id=23", "--set esc.battery_node_id=23: esc.battery_node_id 23 is also an ESC's node id: "
                               "expected node ids that differ"),
    ("esc.battery_node_id=10", "--set esc.battery_node_id=10: esc.battery_node_id 10 is also the autopilot's "
                               "node id: expected node ids that differ"),
]


@pytest.mark.parametrize("text, message", NODE_ID_ERRORS)
def test_duplicate_esc_indices_and_node_ids_are_refused(text, message):
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[text])
    assert str(err.value) == message


def test_a_node_id_clash_in_a_file_names_the_file_and_the_key(tmp_path):
    path = write(tmp_path, "[can]\nnode_id = 21\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(err.value).startswith(f"{path}: can.node_id: the autopilot's can.node_id 21 is also an ESC's")
    assert load_config(path, overrides=["esc.node_ids=[30,31,32,33]"]).can.node_id == 21  # a later layer fixes it


def test_a_state_dir_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "state").write_text("not a folder")
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[f"storage.state_dir={tmp_path / 'state'}"])
    assert str(err.value) == (f"--set storage.state_dir={tmp_path / 'state'}: expected a folder (or a path to "
                              f"create one at), but {tmp_path / 'state'} exists and is not a folder")
    path = write(tmp_path, f'[storage]\nstate_dir = "{tmp_path / "state"}"\n')
    with pytest.raises(ConfigError, match=f"^{path}: storage.state_dir: expected a folder"):
        load_config(path)
    # A folder, or one not made yet, is fine.
    assert load_config(overrides=[f"storage.state_dir={tmp_path}"]).storage.state_dir == str(tmp_path)
    assert load_config(overrides=[f"storage.state_dir={tmp_path / 'new'}"])


def test_layers_apply_file_then_presets_then_set(tmp_path):
    path = write(tmp_path, "[controller]\nk = 600\nmu = 0.2\n[loop]\nrate_hz = 50\n")
    presets = {"controller.k": 700, "controller.mu": 0.3}
    cfg = load_config(path, overrides=["controller.k=800", "controller.k=900"], presets=presets)
    assert (cfg.controller.k, cfg.controller.mu, cfg.loop.rate_hz) == (900.0, 0.3, 50.0)
    assert load_config(path, presets=presets).controller.k == 700.0
    assert load_config(path).controller.k == 600.0


def test_consistency_is_checked_after_all_layers(tmp_path):
    # Each override alone is inconsistent with the defaults; together they are fine.
    sets = ['thrusters.names=["a","b"]', "thrusters.configuration=[[1,1],[0,0],[-0.1,0.1]]",
            "thrusters.diameter_m=[0.1,0.1]", "thrusters.k_t=[0.1,0.1]",
            "pid.k_t_assumed=[0.1,0.1]", "esc.indices=[0,1]", "esc.node_ids=[20,21]", "robust.k_t_nominal=[0.1,0.1]"]
    assert load_config(overrides=sets).thrusters.names == ("a", "b")


def test_preset_errors_name_the_preset():
    with pytest.raises(ConfigError) as err:
        load_config(presets={"controller.k": -1})
    assert str(err.value) == "preset: controller.k: expected a number > 0 and <= 10000, got -1"


# --- with_values, get_value, to_toml --------------------------------------------------------

def test_with_values_returns_a_new_validated_config():
    base = Config()
    sweep = [with_values(base, {"controller.k": k}) for k in (100, 500, 1000)]
    assert [c.controller.k for c in sweep] == [100.0, 500.0, 1000.0]
    assert base.controller.k == 500.0 and sweep[1] == base
    with pytest.raises(ConfigError) as err:
        with_values(base, {"controller.k": -1.0})
    assert str(err.value) == "override: controller.k: expected a number > 0 and <= 10000, got -1.0"
    with pytest.raises(ConfigError, match=r"^sweep: controller\.mu: expected a number >= 0"):
        with_values(base, {"controller.mu": -1}, source="sweep")


def test_with_values_accepts_numpy_values():
    cfg = with_values(Config(), {"controller.k": np.float64(250), "controller.neurons": np.int64(7),
                                 "current.velocity_mps": np.array([0.1, 0.2])})
    assert cfg.controller.neurons == 7 and type(cfg.controller.neurons) is int
    assert cfg.current.velocity_mps == (0.1, 0.2)
    hash(cfg)


def test_get_value():
    assert get_value(Config(), "controller.k") == 500.0
    assert get_value(Config(), "thrusters.names") == ("port", "starboard", "stern", "bow")
    with pytest.raises(ConfigError, match=r"unknown key \(did you mean controller\.k\?\)"):
        get_value(Config(), "controller.kk")


@pytest.mark.parametrize("cfg", [
    Config(),
    load_config(CONFIGS / "realistic.toml"),
    with_values(Config(), {"controller.type": "pid", "controller.update_sign": "printed",
                           "thrusters.names": ['odd "name" \\ é', "b", "c", "d"],
                           "disturbance.force_n": [1e-300, -1e300, 0.1 + 0.2],
                           "controller.state_uncertainty": True, "controller.neurons": 1}),
], ids=["defaults", "realistic", "odd values"])
def test_to_toml_round_trips(tmp_path, cfg):
    path = tmp_path / "effective.toml"
    path.write_text(to_toml(cfg), encoding="utf-8")
    assert load_config(path) == cfg


@given(st.floats(min_value=0, exclude_min=True, max_value=1e4))  # ANN_K has a range a vessel can live with
def test_to_toml_round_trips_any_gain(k):
    cfg = with_values(Config(), {"controller.k": k})
    assert load_config(overrides=[f"controller.k={cfg.controller.k!r}"]) == cfg
    assert tomllib.loads(to_toml(cfg))["controller"]["k"] == k


# --- parameter table and docs ---------------------------------------------------------------

def test_iter_params_describes_every_field():
    params = {p.key: p for p in iter_params()}
    n_fields = sum(len(dataclasses.fields(getattr(Config(), f.name)))
                   for f in dataclasses.fields(Config))
    assert len(params) == n_fields
    assert all(p.doc for p in params.values())
    k = params["controller.k"]
    assert (k.type, k.default, k.range) == ("float", 500.0, "> 0 and <= 10000")
    assert params["plant.max_shaft_speed_rps"].range == "> 0, inf allowed"
    assert params["thrusters.k_t"].range == "one per thruster, each > 0"
    assert params["controller.update_sign"].range == "one of 'corrected', 'printed'"
    for p in params.values():
        if p.key not in DERIVED_KEYS:  # those are filled in from vessel.name / vessel.number
            assert get_value(Config(), p.key) == p.default


def test_one_vessel_number_makes_a_vessel_unique():
    one, three = Config(), load_config(overrides=["vessel.number=3"])
    assert (one.link.vessel_id, one.mavlink.system_id, one.storage.state_dir) == (
        "cybership2", 1, "~/.local/state/cybership-autopilot")  # vessel 1: the single-vessel names
    assert (three.link.vessel_id, three.mavlink.system_id, three.storage.state_dir) == (
        "cybership2-3", 3, "~/.local/state/cybership-autopilot/cybership2-3")
    # Derived values follow a later change of vessel.number; set ones stay.
    assert with_values(three, {"vessel.number": 4}).link.vessel_id == "cybership2-4"
    fixed = load_config(overrides=["vessel.number=3", "link.vessel_id=alpha", "mavlink.system_id=9"])
    moved = with_values(fixed, {"vessel.number": 5})
    assert (moved.link.vessel_id, moved.mavlink.system_id, moved.storage.state_dir) == (
        "alpha", 9, "~/.local/state/cybership-autopilot/cybership2-5")
    assert load_config(overrides=["vessel.name=kaja", "vessel.number=2"]).link.vessel_id == "kaja-2"
    with pytest.raises(ConfigError, match="vessel.number"):
        load_config(overrides=["vessel.number=0"])
    # The printed configuration leaves them derived, and reads back equal.
    assert 'vessel_id = ""' in to_toml(three)
    assert load_config(overrides=[]) == Config()


def test_allow_remote_is_a_key_off_by_default():
    assert Config().link.allow_remote is False
    assert load_config(overrides=["link.allow_remote=true"]).link.allow_remote is True


def test_docs_are_current():
    committed = (ROOT / "docs" / "configuration.md").read_text(encoding="utf-8")
    assert committed == params_markdown(), "regenerate: python -m autopilot.config > docs/configuration.md"
