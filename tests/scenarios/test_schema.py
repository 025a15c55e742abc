"""Scenario schema and loader: strict validation, errors that name the file and the field
path, overrides, and the recorded form reading back."""

from __future__ import annotations

import math
import tomllib

import pytest

from orthonav.scenarios.loader import LIBRARY, ScenarioError, apply_overrides, library, load_scenario, parse_override, scenario_from_dict
from orthonav.scenarios.schema import Scenario, effects_config
from orthonav.scenarios.world import build_world
from orthonav.sim.effects import EFFECT_PRESETS

BASE = """
name = "t"
duration_s = 60.0
[map]
name = "autzen"
[route]
kind = "racetrack"
length_m = 500.0
turn_radius_m = 180.0
height_agl_m = 150.0
"""


def _write(tmp_path, text: str, name: str = "s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _error(tmp_path, text: str, overrides=()) -> tuple[str, str]:
    p = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p, overrides)
    return str(info.value), str(p)


def test_minimal_scenario_gets_the_component_defaults(tmp_path):
    s = load_scenario(_write(tmp_path, BASE))
    assert isinstance(s, Scenario) and s.seed == 0 and s.estimator.name == "gtsam"
    assert s.sensors.gps.rate_hz == 5.0 and s.sensors.imu.rate_hz == 200.0 and s.matcher.name == "sift"
    assert s.denial_windows() == []


def test_unknown_key_names_file_path_and_the_valid_keys(tmp_path):
    msg, path = _error(tmp_path, BASE + "bogus_key = 3\n")
    assert msg.startswith(path) and "route.bogus_key: unknown key 'bogus_key'" in msg
    assert "turn_radius_m" in msg  # lists what would have been valid
    msg, path = _error(tmp_path, BASE + "[sensors.gps]\nrate = 5\n")
    assert f"{path}: sensors.gps.rate: unknown key 'rate'" in msg and "rate_hz" in msg
    msg, _ = _error(tmp_path, BASE + "[camera.effects]\npreset = 'mild'\n[camera.effects.clouds]\ncover = 0.2\n")
    assert "camera.effects.clouds.cover: unknown key" in msg and "coverage" in msg


def test_wrong_type_is_rejected_not_coerced(tmp_path):
    msg, path = _error(tmp_path, BASE.replace("duration_s = 60.0", 'duration_s = "60"'))
    assert f"{path}: duration_s: Input should be a valid number (got '60')" in msg
    msg, _ = _error(tmp_path, BASE + "[record]\nenabled = 1\n")
    assert "record.enabled" in msg and "boolean" in msg
    msg, _ = _error(tmp_path, "seed = 1.5\n" + BASE)
    assert "seed: Input should be a valid integer" in msg


def test_missing_map_is_a_schema_error(tmp_path):
    msg, path = _error(tmp_path, BASE.replace('name = "autzen"', 'name = "nowhere.tif"'))
    assert msg.startswith(f"{path}: map.name: 'nowhere.tif' is neither a shipped map") and "autzen" in msg
    assert str(tmp_path / "nowhere.tif") in msg  # relative paths resolve against the scenario file
    msg, path = _error(tmp_path, BASE.replace('[map]\nname = "autzen"\n', ""))
    assert f"{path}: map: required but missing" in msg


def test_component_range_checks_come_back_with_their_path(tmp_path):
    msg, _ = _error(tmp_path, BASE + "[sensors.gps]\nrate_hz = -1.0\n")
    assert "sensors.gps.rate_hz: expected a positive number, got -1.0" in msg
    msg, _ = _error(tmp_path, BASE + "[matcher.localizer]\nmin_matches = 2\n")
    assert "matcher.localizer.min_matches: expected an integer >= 4" in msg
    msg, _ = _error(tmp_path, BASE + "[estimator]\nfix_timeout_s = 0.0\n")
    assert "estimator.fix_timeout_s: expected a positive number" in msg
    msg, _ = _error(tmp_path, BASE + "[vehicle]\naircraft = 'B747'\n")
    assert "vehicle.aircraft: unknown aircraft 'B747'" in msg and "J3Cub" in msg


def test_every_problem_is_listed(tmp_path):
    msg, _ = _error(tmp_path, BASE.replace("length_m = 500.0", "length_m = -1.0") + "[faults]\noutlier_rate = 2.0\n")
    lines = msg.splitlines()
    assert len(lines) == 2 and any("route.length_m" in x for x in lines) and any("faults.outlier_rate" in x for x in lines)


def test_cross_section_checks(tmp_path):
    msg, _ = _error(tmp_path, BASE + "[gps_denial]\nwindows = [[0.5, inf]]\n")
    assert "estimator.init: 'gps' aligns from about" in msg and "init = 'prior'" in msg
    s = load_scenario(_write(tmp_path, BASE + "[gps_denial]\nwindows = [[0.0, inf]]\n[estimator]\ninit = 'prior'\n"))
    assert s.denial_windows() == [(0.0, 61.0)]
    msg, _ = _error(tmp_path, BASE + "[gps_denial]\nwindows = [[30.0, 50.0], [40.0, 60.0]]\n")
    assert "gps_denial.windows[1]: starts at 40.0 s before the previous window ends" in msg
    msg, _ = _error(tmp_path, BASE + "[matcher]\nname = 'sift'\nprecision = 'bf16'\n")
    assert "matcher.precision: only applies to name = 'litesam'" in msg
    msg, _ = _error(tmp_path, BASE + "[matcher]\nname = 'litesam'\nweights = 'missing.safetensors'\n")
    assert "matcher.weights: no weights file 'missing.safetensors'" in msg
    noise = ("[sensors.imu.noise]\naccelerometer_noise_density = 1e-3\naccelerometer_random_walk = 1e-4\n"
             "gyroscope_noise_density = 1e-4\ngyroscope_random_walk = 1e-5\n")
    msg, _ = _error(tmp_path, BASE + "[sensors.imu]\npreset = 'industrial'\n" + noise)
    assert "sensors.imu: give either preset or noise" in msg
    s = load_scenario(_write(tmp_path, BASE + noise))
    assert s.sensors.imu.imu_noise().gyroscope_random_walk == 1e-5


def test_effects_preset_or_table(tmp_path):
    s = load_scenario(_write(tmp_path, BASE + "[camera.effects]\npreset = 'mild'\n[camera.effects.clouds]\ncoverage = 0.3\n"
                                               "[faults]\nappearance_shift = 'harsh'\n"))
    cam = effects_config(s.camera.effects)
    assert cam.clouds.coverage == 0.3 and cam.photometric == EFFECT_PRESETS["mild"].photometric
    assert effects_config(s.faults.appearance_shift) == EFFECT_PRESETS["harsh"]
    msg, _ = _error(tmp_path, BASE + "[camera]\neffects = 'bogus'\n")
    assert "camera.effects: unknown effects preset 'bogus'" in msg
    msg, _ = _error(tmp_path, BASE + "[camera]\neffects = 3\n")
    assert "camera.effects: expected an effects preset name or an effects table" in msg


def test_toml_syntax_error_and_missing_file(tmp_path):
    msg, path = _error(tmp_path, BASE + "[route\n")
    assert msg.startswith(path) and "TOML syntax error" in msg
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "absent.toml")


def test_overrides_are_toml_values_and_named_in_errors(tmp_path):
    assert parse_override("seed=3") == (["seed"], 3)
    assert parse_override("gps_denial.windows=[[30, inf]]") == (["gps_denial", "windows"], [[30, math.inf]])
    assert parse_override("estimator.name=ekf") == (["estimator", "name"], "ekf")
    assert parse_override("record.enabled = false") == (["record", "enabled"], False)
    data, origin = apply_overrides({"a": {"b": 1}}, ["a.c.d=2"])
    assert data == {"a": {"b": 1, "c": {"d": 2}}} and origin == {"a.c.d": "a.c.d=2"}
    p = _write(tmp_path, BASE)
    s = load_scenario(p, ["estimator.name=ekf", "duration_s=30", "fix_source.kind=oracle"])
    assert s.estimator.name == "ekf" and s.duration_s == 30.0 and s.fix_source.kind == "oracle"
    msg, _ = _error(tmp_path, BASE, ["route.length_m=-3"])
    assert "route.length_m: Input should be greater than 0 (got -3) (set by --set route.length_m=-3)" in msg
    msg, _ = _error(tmp_path, BASE, ["route.length_m.x=1"])
    assert "route.length_m: is a value, not a table" in msg


def test_recorded_form_reads_back(tmp_path):
    s = load_scenario(_write(tmp_path, BASE + "[gps_denial]\nwindows = [[20.0, inf]]\n[faults]\nclouds = 0.2\n"))
    again = scenario_from_dict(s.as_run())
    assert again.denial_windows() == s.denial_windows() and again.faults == s.faults and again.route == s.route
    assert again.model_copy(update={"gps_denial": s.gps_denial}) == s


def test_shipped_library_loads_and_flies():
    """Every shipped scenario validates, and its route fits its map and vehicle (the flight
    is built: turn radius against wind, margins to the map's edge)."""
    names = library()
    assert {"demo", "fixedwing_denied_10min", "multirotor_denied", "appearance_shift", "outliers"} <= set(names)
    for name in names:
        s = load_scenario(name)
        assert s.name == name, f"{LIBRARY / name}.toml: name should match the file"
        with open(LIBRARY / f"{name}.toml", "rb") as f:
            assert tomllib.load(f)["duration_s"] == s.duration_s
        world = build_world(s.model_copy(update={"faults": s.faults.model_copy(update={"appearance_shift": None})}))
        assert world.flight().aircraft.spec.name == s.vehicle.aircraft
