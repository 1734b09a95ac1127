"""Scenario configuration: presets load, values are validated with clear errors."""

import subprocess
import sys

import pytest

from cotrack.config import (ConfigError, Scenario, config_sha256, load_scenario, preset_names,
                            scenario_from_dict, scenario_to_dict)

EXPECTED_PRESETS = {"ekf-static", "ekf-moving", "j2-single", "urban-2x3", "relay-2x1", "urban-5x9", "demo"}


def test_all_required_presets_exist_and_load():
    assert EXPECTED_PRESETS <= set(preset_names())
    for name in preset_names():
        s = load_scenario(name)
        assert isinstance(s, Scenario)
        assert s.name == name


def test_thesis_parameters_in_presets():
    s = load_scenario("urban-5x9")
    assert (s.uavs.count, s.targets.count) == (5, 9)
    assert s.uavs.speed_mps == 15.0
    assert s.camera.rate_hz == 10.0 and s.camera.fov_deg == 50.0 and s.camera.noise_deg == 5.0
    assert s.map.size_m == 500.0 and s.map.road_spacing_m == 100.0
    assert s.planner.period_s == 2.0
    r = load_scenario("relay-2x1")
    assert r.uavs.start == [(250.0, 0.0, 90.0), (490.0, 0.0, 90.0)]
    assert r.targets.start == [(490.0, 0.0)] and r.targets.heading_deg == [90.0]
    assert r.ground_station.position_m == (-275.0, 250.0)
    # Scenario I assumes a flawless radio (thesis section 5.1).
    assert load_scenario("urban-2x3").channel.lossless
    assert not load_scenario("urban-5x9").channel.lossless


def test_round_trip_and_hash_is_stable():
    s = load_scenario("urban-2x3")
    again = scenario_from_dict(scenario_to_dict(s))
    assert again == s
    assert config_sha256(again) == config_sha256(s)
    assert config_sha256(s.replace(**{"mission.seed": 5})) != config_sha256(s)


@pytest.mark.parametrize("data, key", [
    ({"camera": {"range_m": -5}}, "camera.range_m"),
    ({"camera": {"rnage_m": 100}}, "camera.rnage_m"),
    ({"planner": {"objective": "j3"}}, "planner.objective"),
    ({"uavs": {"count": 2.5}}, "uavs.count"),
    ({"uavs": {"count": 2, "start": [[0, 0, 0]]}}, "uavs.start"),
    ({"map": {"building_height_m": [70, 10]}}, "map.building_height_m"),
    ({"channel": {"lossless": "yes"}}, "channel.lossless"),
    ({"bogus": {}}, "bogus"),
    ({"uavs": {"altitude_m": [20.0, 90.0]}}, "uavs.altitude_m"),
    ({"targets": {"start_min_north_m": 600.0}}, "targets.start_min_north_m"),
    # a UAV kilometres off the map (a unit slip): its link would be 0 the whole mission
    ({"uavs": {"count": 2, "start": [[0, 0, 0], [5000, 5000, 0]]}}, "uavs.start[1]"),
    # legal one by one, not together (QA, session 12):
    # a command time-out below the agents' resend interval kept live vehicles in the failsafe orbit
    ({"mission": {"command_timeout_s": 0.1}}, "mission.command_timeout_s"),
    ({"camera": {"rate_hz": 0.1}, "planner": {"lead_frames": 0}}, "mission.command_timeout_s"),
    # 'auto' altitudes on flat roofs with no clearance put the UAVs on the ground
    ({"map": {"building_height_m": [0.0, 0.0]}, "uavs": {"altitude_clearance_m": 0.0, "altitude_step_m": 0.0}},
     "uavs.altitude_clearance_m"),
    # 10,000 km up: its GLOBAL_POSITION_INT no longer encodes (int32 mm) and was dropped without a word
    ({"uavs": {"altitude_m": [1e7, 100.0]}}, "uavs.altitude_m"),
    # 10 km city every 20 m: minutes and GBs of road-search cells before the mission starts
    ({"map": {"size_m": 10000.0, "road_spacing_m": 20.0, "road_half_width_m": 5.0}}, "map.road_spacing_m"),
    # a camera whose slant range ends above the street sees nothing, a silent failure (session 13)
    ({"camera": {"range_m": 80.0}}, "camera.range_m"),
    ({"uavs": {"count": 2, "altitude_m": [300.0, 200.0]}, "camera": {"range_m": 150.0}}, "camera.range_m"),
    # a prior wider than the failure threshold: every mission failed at t = 0
    ({"estimator": {"init_sigma_pos_m": 600.0}}, "estimator.init_sigma_pos_m"),
    # zero-width roads put the targets on the walls (RMSE 81 m against 19 m at 10 m)
    ({"map": {"road_half_width_m": 0.0}}, "map.road_half_width_m"),
    # 21^8 roll sequences: the planner took all 24 GB (QA, session 13)
    ({"planner": {"horizon": 8, "roll_levels": 21}}, "planner.roll_levels"),
    # a 610 m turn circle in a 775 m wide keep-in box: the UAVs flew a kilometre out of it
    ({"uavs": {"speed_mps": 40.0, "roll_limit_deg": 15.0}}, "uavs.speed_mps"),
    # a camera looking above the horizon: not one bearing in a mission
    ({"gimbal": {"el_limits_deg": [-90.0, -30.0]}}, "gimbal.el_limits_deg"),
    # the name is the default output folder out/<name>
    ({"name": "../../escaped"}, "name"), ({"name": ""}, "name"), ({"name": "a\u0000b"}, "name"),
    ({"name": ".."}, "name"),
    # the simulation steps whole frames: it ran 11 s and reported 10.6
    ({"camera": {"rate_hz": 1.0}, "mission": {"duration_s": 10.6}}, "mission.duration_s"),
    ({"mission": {"duration_s": 0.14}}, "mission.duration_s"),
    ({"mission": {"duration_s": 86400.05}}, "mission.duration_s"),  # half a frame off, however long
])
def test_bad_values_name_the_key(data, key):
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict(data, source="x.toml")
    msg = str(exc.value)
    assert msg.startswith("x.toml: ") and key in msg
    assert "\n" not in msg


def _file_error(tmp_path, text: str, key: str) -> str:
    """The one-line ConfigError of a scenario file holding ``text``, checked to name the file and ``key``."""
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_scenario(f)
    msg = str(exc.value)
    assert msg.startswith(f"{f}: {key}: ") and "\n" not in msg, msg
    return msg


def test_zero_uavs_is_refused_with_the_key_and_bound(tmp_path):
    msg = _file_error(tmp_path, 'base = "urban-2x3"\n[uavs]\ncount = 0\n', "uavs.count")
    assert "must be >= 1" in msg and "(got 0)" in msg


def test_malformed_start_entry_gives_the_entry_and_its_shape(tmp_path):
    # A list, so the error is about its entry, never "expected 'random' or a list".
    msg = _file_error(tmp_path, "[uavs]\ncount = 1\nstart = [[0.0, 0.0]]\n", "uavs.start[0]")
    assert "expected 3 numbers [north, east, heading_deg], got 2" in msg and "[0.0, 0.0]" in msg
    assert "'random'" not in msg
    # The second entry is the bad one: its index is named.
    with pytest.raises(ConfigError, match=r"uavs\.start\[1\]: expected 3 numbers \[north, east, heading_deg\], got 2"):
        scenario_from_dict({"uavs": {"count": 2, "start": [[0, 0, 90], [1, 1]]}})
    with pytest.raises(ConfigError, match=r"uavs\.start\[0\]\[2\]: expected a number \(got 'x'\)"):
        scenario_from_dict({"uavs": {"count": 1, "start": [[0, 0, "x"]]}})
    with pytest.raises(ConfigError, match=r"targets\.start\[0\]: expected 2 numbers \[north, east\], got 3"):
        scenario_from_dict({"targets": {"count": 1, "motion": "static", "start": [[0, 0, 0]]}})


def test_scalar_where_a_list_is_expected_says_so(tmp_path):
    msg = _file_error(tmp_path, '[targets]\ncount = 1\nmotion = "straight"\nheading_deg = 400.0\n',
                      "targets.heading_deg")
    assert "expected a list of numbers or none (got 400.0)" in msg and "[400.0]" in msg
    with pytest.raises(ConfigError, match=r"uavs\.start: expected 'random' or a list of "
                                          r"\[north, east, heading_deg\] \(got 5\)"):
        scenario_from_dict({"uavs": {"start": 5}})


def test_valid_start_and_heading_lists_still_load():
    s = scenario_from_dict({"uavs": {"count": 2, "start": [[0, 0, 90], [10.5, -20, 0]]},
                            "targets": {"count": 2, "motion": "straight", "start": [[100, 0], [0, 100]],
                                        "heading_deg": [400.0, -90]}})
    assert s.uavs.start == [(0.0, 0.0, 90.0), (10.5, -20.0, 0.0)]
    assert s.targets.start == [(100.0, 0.0), (0.0, 100.0)]
    assert s.targets.heading_deg == [400.0, -90.0]
    assert scenario_from_dict({"uavs": {"start": "random"}, "targets": {"heading_deg": None}}).uavs.start == "random"


def test_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nrange_m = 'far'\n")
    with pytest.raises(ConfigError, match=r"bad.toml: camera.range_m: expected a number"):
        load_scenario(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("[camera\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(broken)
    with pytest.raises(ConfigError, match="no such scenario file"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="unknown preset"):
        load_scenario("no-such-preset")


def test_base_preset_inheritance(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('base = "urban-5x9"\n[camera]\nrange_m = 150.0\n')
    s = load_scenario(f)
    assert s.camera.range_m == 150.0 and s.uavs.count == 5 and s.name == "mine"


def test_keep_in_box_covers_city_and_ground_station():
    s = load_scenario("urban-5x9")
    n0, n1, e0, e1 = s.keep_in_box()
    gn, ge = s.ground_station.position_m
    assert n0 < min(0, gn) and n1 > s.map.size_m and e0 < 0 and e1 > s.map.size_m
    assert n0 <= gn <= n1 and e0 <= ge <= e1


def test_cli_bad_file_exits_2_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[planner]\nhorizon = 0\n")
    r = subprocess.run([sys.executable, "-m", "missions.cli", "scenario", "show", str(bad)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "planner.horizon" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_cli_lists_presets():
    r = subprocess.run([sys.executable, "-m", "missions.cli", "scenarios"], capture_output=True, text=True)
    assert r.returncode == 0
    for name in EXPECTED_PRESETS:
        assert name in r.stdout


def test_plan_lead_must_be_shorter_than_a_period():
    assert load_scenario("urban-2x3", {"planner.lead_frames": 19}).planner.lead_frames == 19
    with pytest.raises(ConfigError, match=r"planner.lead_frames: 20 camera frame\(s\) at camera.rate_hz 10 is 2 s, "
                                          r"not less than the control period planner.period_s 2 s"):
        load_scenario("urban-2x3", {"planner.lead_frames": 20})
    # a slow camera alone: the message names its key too
    with pytest.raises(ConfigError, match=r"camera.rate_hz 0.5 is 2 s.*raise camera.rate_hz"):
        load_scenario("urban-2x3", {"camera.rate_hz": 0.5})


@pytest.mark.parametrize("name", ["städte", "東京 テスト", "A\u00a0B", "東京\u3000区", "\u0645\u06cc\u200c\u0634\u0648\u062f",
                                  "so\u00adft", "urban-2x3 (copy)"])
def test_real_file_names_are_scenario_names(name):
    """The name defaults to the file's stem: only control characters, separators and '..' are refused
    (a non-breaking space, an ideographic space or a zero-width non-joiner of Persian spelling were)."""
    assert scenario_from_dict({"name": name}).name == name
