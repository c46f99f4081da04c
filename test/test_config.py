"""Config: metadata, validation, the ROS 2 parameter file loader, YAML defaults."""

import dataclasses
import math
from pathlib import Path

import pytest
import yaml

from posegraph_ros.backend.config import Config, ConfigError

REPO = Path(__file__).resolve().parent.parent
DEFAULTS_YAML = REPO / "config" / "posegraph.yaml"

PUBLIC_NAMES = (
    "min_translation_m",
    "min_rotation_rad",
    "max_interval_sec",
    "covariance_mode",
    "optimize_period_sec",
    "stamp_tolerance_sec",
    "save_path",
    "load_path",
    "odom_topic",
    "loop_closure_topic",
    "pose_prior_topic",
    "map_frame",
    "odom_frame",
    "base_frame",
)


def test_public_parameter_names_exist_with_issue_defaults():
    names = {s.name for s in Config.parameter_specs()}
    assert set(PUBLIC_NAMES) <= names
    cfg = Config()
    assert cfg.covariance_mode == "motion_scaled"
    assert cfg.optimize_period_sec == 1.0
    assert cfg.max_interval_sec == 0.0
    assert (cfg.odom_topic, cfg.loop_closure_topic, cfg.pose_prior_topic) == (
        "odom",
        "loop_closures",
        "pose_priors",
    )
    assert (cfg.map_frame, cfg.odom_frame, cfg.base_frame) == ("map", "odom", "base_link")
    # Topic names are relative so that namespaces and remapping apply.
    assert not any(t.startswith("/") for t in (cfg.odom_topic, cfg.loop_closure_topic))


def test_every_spec_has_description_and_consistent_range():
    specs = Config.parameter_specs()
    assert len(specs) == len(dataclasses.fields(Config))
    for spec in specs:
        assert spec.description, spec.name
        if spec.choices is not None:
            assert isinstance(spec.default, str) and spec.default in spec.choices
        if isinstance(spec.default, (int, float)) and not isinstance(spec.default, bool):
            assert spec.min is not None and spec.max is not None, spec.name
            assert spec.min <= spec.default <= spec.max, spec.name
    by_name = {s.name: s for s in specs}
    assert by_name["covariance_mode"].choices == ("fixed", "motion_scaled", "message")
    assert by_name["load_path"].read_only
    assert by_name["odom_topic"].read_only
    assert not by_name["min_translation_m"].read_only


@pytest.mark.parametrize(
    ("name", "value", "expected_fragment"),
    [
        ("min_translation_m", -0.1, "min_translation_m"),
        ("covariance_mode", "bogus", "motion_scaled"),
        ("optimize_period_sec", 0.0, "optimize_period_sec"),
        ("max_iterations", 2.5, "max_iterations"),
        ("odom_qos_depth", "10", "odom_qos_depth"),
        ("publish_tf", 1, "publish_tf"),
        ("stamp_tolerance_sec", math.nan, "stamp_tolerance_sec"),
        ("clock_jump_action", "explode", "reset"),
    ],
)
def test_invalid_values_raise_naming_parameter_and_range(name, value, expected_fragment):
    with pytest.raises(ConfigError) as info:
        Config.from_dict({name: value})
    assert name in str(info.value)
    assert expected_fragment in str(info.value)


def test_unknown_parameter_rejected_and_ros_standard_ignored():
    with pytest.raises(ConfigError, match="min_translaton_m"):
        Config.from_dict({"min_translaton_m": 1.0})
    cfg = Config.from_dict({"use_sim_time": True, "min_translation_m": 1})
    assert cfg.min_translation_m == 1.0 and isinstance(cfg.min_translation_m, float)


def test_direct_construction_validates_too():
    with pytest.raises(ConfigError):
        Config(min_rotation_rad=-1.0)
    assert Config(max_iterations=7).max_iterations == 7


def test_defaults_yaml_matches_dataclass_and_writes_floats_as_floats():
    text = DEFAULTS_YAML.read_text()
    doc = yaml.safe_load(text)
    params = doc["posegraph_node"]["ros__parameters"]
    defaults = Config().to_dict()
    # An array parameter whose default is empty cannot be written (rcl cannot type []):
    # the file shows it as a commented example instead.
    unset = {name for name, value in defaults.items() if value == []}
    assert unset == {"gps_datum", "prior_frames"}
    for name in unset:
        assert f"    # {name}: [" in text, name
    assert set(params) == set(defaults) - unset
    for name, value in params.items():
        if isinstance(defaults[name], list):
            assert defaults[name] == value, name
            assert all(type(v) is float for v in value), name
            continue
        # rclpy fixes the type from the file: an int where a float is expected breaks it.
        assert type(value) is type(defaults[name]), name
        assert value == defaults[name], name
    assert Config.from_yaml(DEFAULTS_YAML) == Config()


def test_yaml_sections_wildcard_then_node_override(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(
        "/**:\n"
        "  ros__parameters:\n"
        "    min_translation_m: 0.7\n"
        "    covariance_mode: fixed\n"
        "    use_sim_time: true\n"
        "/posegraph_node:\n"
        "  ros__parameters:\n"
        "    min_translation_m: 0.3\n"
        "other_node:\n"
        "  ros__parameters:\n"
        "    min_rotation_rad: 0.9\n"
    )
    cfg = Config.from_yaml(path)
    assert cfg.min_translation_m == 0.3
    assert cfg.covariance_mode == "fixed"
    assert cfg.min_rotation_rad == Config().min_rotation_rad
    assert Config.from_yaml(path, node_name="other_node").min_rotation_rad == 0.9


def test_yaml_invalid_value_and_bad_files(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("posegraph_node:\n  ros__parameters:\n    covariance_mode: wrong\n")
    with pytest.raises(ConfigError, match="covariance_mode"):
        Config.from_yaml(bad)
    broken = tmp_path / "broken.yaml"
    broken.write_text("posegraph_node: [unclosed\n")
    with pytest.raises(ConfigError):
        Config.from_yaml(broken)
    with pytest.raises(ConfigError):
        Config.from_yaml(tmp_path / "missing.yaml")


def test_replace_and_to_dict_round_trip():
    cfg = Config().replace(min_translation_m=0.0, covariance_mode="message")
    assert cfg.covariance_mode == "message"
    assert Config.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError):
        cfg.replace(loop_queue_size=0)


def test_one_topic_for_both_closure_conventions_is_refused_with_the_way_out():
    # rcl refuses a second subscription of another type on one topic; the node's
    # activation would fail with "invalid allocator" instead of a message.
    with pytest.raises(ConfigError, match=r"loop_closure_topic.*loop_closure_odom_topic"):
        Config.from_dict({"loop_closure_odom_topic": "/loop_closures"})
    advised = Config.from_dict(
        {"loop_closure_topic": "loop_closures_typed", "loop_closure_odom_topic": "loop_closures"}
    )
    assert advised.loop_closure_odom_topic == "loop_closures"
