"""launch/posegraph.launch.py, loaded with a minimal stand-in for launch / launch_ros.

``launch`` and ``launch_ros`` are not on PyPI, so the stand-in below mirrors the
Jazzy constructors the file uses (keyword-only where Jazzy's are, so a wrong
keyword fails) and records what they receive. The checks then compare the
node's package, executable and parameter names with setup.py and config.py,
and follow the autostart transitions.
"""

from __future__ import annotations

import ast
import configparser
import importlib.util
import sys
import types
from pathlib import Path
from typing import Any

import pytest
import yaml
from lifecycle_msgs.msg import Transition

from posegraph_ros.backend import config

REPO = Path(__file__).resolve().parent.parent
LAUNCH_FILE = REPO / "launch" / "posegraph.launch.py"
RVIZ_FILE = REPO / "rviz" / "posegraph.rviz"
LIFECYCLE_STATES = {
    "unconfigured",
    "inactive",
    "active",
    "finalized",
    "configuring",
    "cleaningup",
    "shuttingdown",
    "activating",
    "deactivating",
    "errorprocessing",
}


class _Recorded:
    def __init__(self, **kwargs: Any) -> None:
        self.kwargs = kwargs


class LaunchDescription:
    def __init__(self, initial_entities: list[Any] | None = None) -> None:
        self.entities = list(initial_entities or [])


class LaunchContext:
    def __init__(self, launch_configurations: dict[str, str]) -> None:
        self.launch_configurations = launch_configurations


class DeclareLaunchArgument(_Recorded):
    def __init__(self, name: str, *, default_value: Any = None, description: str = "") -> None:
        super().__init__(default_value=default_value, description=description)
        self.name = name


class EmitEvent(_Recorded):
    def __init__(self, *, event: Any) -> None:
        super().__init__(event=event)


class OpaqueFunction(_Recorded):
    def __init__(self, *, function: Any, args: Any = None, kwargs: Any = None) -> None:
        super().__init__(function=function, args=args, kwargs=kwargs)


class RegisterEventHandler(_Recorded):
    def __init__(self, event_handler: Any) -> None:
        super().__init__(event_handler=event_handler)


class LaunchConfiguration:
    def __init__(self, variable_name: str, *, default: Any = None) -> None:
        self.variable_name = variable_name

    def perform(self, context: LaunchContext) -> str:
        return context.launch_configurations[self.variable_name]


class PathJoinSubstitution:
    def __init__(self, substitutions: list[Any]) -> None:
        self.substitutions = substitutions


class FindPackageShare:
    def __init__(self, package: str) -> None:
        self.package = package


class LifecycleNode(_Recorded):
    # Jazzy: LifecycleNode(*, name, namespace, **Node kwargs); Node(*, executable, package, ...)
    # plus ExecuteProcess's `output`.
    def __init__(
        self,
        *,
        name: str,
        namespace: str,
        executable: str,
        package: str | None = None,
        exec_name: str | None = None,
        parameters: list[Any] | None = None,
        remappings: list[tuple[str, str]] | None = None,
        ros_arguments: list[str] | None = None,
        arguments: list[str] | None = None,
        output: str = "log",
    ) -> None:
        super().__init__(
            name=name,
            namespace=namespace,
            executable=executable,
            package=package,
            parameters=parameters,
            remappings=remappings,
            output=output,
        )


class OnStateTransition(_Recorded):
    def __init__(
        self,
        *,
        entities: list[Any],
        target_lifecycle_node: Any = None,
        transition: str | None = None,
        start_state: str | None = None,
        goal_state: str | None = None,
        matcher: Any = None,
    ) -> None:
        super().__init__(
            entities=entities,
            target_lifecycle_node=target_lifecycle_node,
            start_state=start_state,
            goal_state=goal_state,
        )


class ChangeState(_Recorded):
    def __init__(self, *, lifecycle_node_matcher: Any, transition_id: int) -> None:
        super().__init__(lifecycle_node_matcher=lifecycle_node_matcher, transition_id=transition_id)


def matches_action(target_action: Any) -> Any:
    return lambda action: action is target_action


def _module(name: str, **attrs: Any) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__dict__.update(attrs)
    return module


@pytest.fixture
def launch_module(monkeypatch: pytest.MonkeyPatch) -> types.ModuleType:
    stand_ins = {
        "launch": _module(
            "launch", LaunchDescription=LaunchDescription, LaunchContext=LaunchContext
        ),
        "launch.actions": _module(
            "launch.actions",
            DeclareLaunchArgument=DeclareLaunchArgument,
            EmitEvent=EmitEvent,
            OpaqueFunction=OpaqueFunction,
            RegisterEventHandler=RegisterEventHandler,
        ),
        "launch.events": _module("launch.events", matches_action=matches_action),
        "launch.substitutions": _module(
            "launch.substitutions",
            LaunchConfiguration=LaunchConfiguration,
            PathJoinSubstitution=PathJoinSubstitution,
        ),
        "launch_ros": _module("launch_ros"),
        "launch_ros.actions": _module("launch_ros.actions", LifecycleNode=LifecycleNode),
        "launch_ros.event_handlers": _module(
            "launch_ros.event_handlers", OnStateTransition=OnStateTransition
        ),
        "launch_ros.events": _module("launch_ros.events"),
        "launch_ros.events.lifecycle": _module(
            "launch_ros.events.lifecycle", ChangeState=ChangeState
        ),
        "launch_ros.substitutions": _module(
            "launch_ros.substitutions", FindPackageShare=FindPackageShare
        ),
    }
    for name, module in stand_ins.items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("posegraph_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _arguments(description: LaunchDescription) -> dict[str, DeclareLaunchArgument]:
    return {e.name: e for e in description.entities if isinstance(e, DeclareLaunchArgument)}


def _run(launch_module: types.ModuleType, **overrides: str) -> list[Any]:
    """Evaluate the description with default arguments (params file: the repo's)."""
    description = launch_module.generate_launch_description()
    values = {name: arg.kwargs["default_value"] for name, arg in _arguments(description).items()}
    values["params_file"] = str(REPO / "config" / "posegraph.yaml")
    values.update(overrides)
    (setup,) = [e for e in description.entities if isinstance(e, OpaqueFunction)]
    return setup.kwargs["function"](LaunchContext(values))


def _node(actions: list[Any]) -> LifecycleNode:
    (node,) = [a for a in actions if isinstance(a, LifecycleNode)]
    return node


def _console_scripts() -> set[str]:
    tree = ast.parse((REPO / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "CONSOLE_SCRIPTS":
            return {ast.literal_eval(e).split("=")[0].strip() for e in node.value.elts}
    raise AssertionError("setup.py has no CONSOLE_SCRIPTS")


def test_arguments_and_default_parameter_file(launch_module):
    arguments = _arguments(launch_module.generate_launch_description())
    assert set(arguments) == {"params_file", "use_sim_time", "namespace", "remappings", "autostart"}
    default = arguments["params_file"].kwargs["default_value"]
    assert isinstance(default, PathJoinSubstitution)
    share, *rest = default.substitutions
    assert isinstance(share, FindPackageShare) and share.package == "posegraph_ros"
    assert (REPO / Path(*rest)).is_file()  # config/posegraph.yaml, installed by data_files
    assert 'glob("config/*.yaml")' in (REPO / "setup.py").read_text()


def test_node_is_the_installed_executable_of_the_package(launch_module):
    node = _node(_run(launch_module))
    package_xml = (REPO / "package.xml").read_text()
    assert node.kwargs["package"] == "posegraph_ros" and "<name>posegraph_ros</name>" in package_xml
    assert node.kwargs["executable"] in _console_scripts()
    cfg = configparser.ConfigParser()
    cfg.read(REPO / "setup.cfg")
    assert cfg["install"]["install_scripts"] == "$base/lib/posegraph_ros"  # where ros2 run looks
    assert node.kwargs["name"] == config.NODE_NAME


def test_every_parameter_name_is_declared_by_the_node(launch_module):
    (parameters,) = _node(_run(launch_module, use_sim_time="true")).kwargs["parameters"]
    declared = {s.name for s in config.Config.parameter_specs()} | set(config._ROS_STANDARD_PARAMS)
    unknown = sorted(set(parameters) - declared)
    assert unknown == []
    assert parameters["use_sim_time"] is True and parameters["autostart"] is False
    shipped = yaml.safe_load((REPO / "config" / "posegraph.yaml").read_text())
    assert set(shipped[config.NODE_NAME]["ros__parameters"]) <= set(parameters)


def test_namespace_and_remappings(launch_module):
    node = _node(_run(launch_module, namespace="robot1", remappings="odom:=/wheel/odom, a:=b c:=d"))
    assert node.kwargs["namespace"] == "robot1"
    assert node.kwargs["remappings"] == [("odom", "/wheel/odom"), ("a", "b"), ("c", "d")]
    assert _node(_run(launch_module)).kwargs["remappings"] == []
    with pytest.raises(ValueError, match="old:=new"):
        _run(launch_module, remappings="odom")
    with pytest.raises(ValueError, match="use_sim_time"):
        _run(launch_module, use_sim_time="maybe")


def test_autostart_configures_then_activates(launch_module):
    actions = _run(launch_module)
    node = _node(actions)
    (configure,) = [a for a in actions if isinstance(a, EmitEvent)]
    assert configure.kwargs["event"].kwargs["transition_id"] == Transition.TRANSITION_CONFIGURE
    assert configure.kwargs["event"].kwargs["lifecycle_node_matcher"](node)
    (register,) = [a for a in actions if isinstance(a, RegisterEventHandler)]
    handler = register.kwargs["event_handler"]
    assert handler.kwargs["target_lifecycle_node"] is node
    assert handler.kwargs["start_state"] in LIFECYCLE_STATES
    assert handler.kwargs["goal_state"] == "inactive"
    (activate,) = handler.kwargs["entities"]
    assert activate.kwargs["event"].kwargs["transition_id"] == Transition.TRANSITION_ACTIVATE
    # Registered before the configure request, so the inactive event cannot be missed.
    assert actions.index(register) < actions.index(configure)


def test_no_autostart_leaves_the_node_to_a_manager(launch_module):
    actions = _run(launch_module, autostart="false")
    assert [type(a) for a in actions] == [LifecycleNode]


def test_parameters_under_a_wildcard_or_namespaced_key(launch_module, tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(
        "/**:\n  ros__parameters:\n    map_frame: world\n"
        "/robot1/posegraph_node:\n  ros__parameters:\n    odom_frame: odom1\n"
        "other_node:\n  ros__parameters:\n    base_frame: nope\n"
    )
    (parameters,) = _node(_run(launch_module, params_file=str(path))).kwargs["parameters"]
    assert parameters["map_frame"] == "world" and parameters["odom_frame"] == "odom1"
    assert "base_frame" not in parameters
    path.write_text("other_node:\n  ros__parameters:\n    base_frame: nope\n")
    with pytest.raises(ValueError, match="no 'posegraph_node:'"):
        _run(launch_module, params_file=str(path))


def test_launch_and_rviz_files_are_installed_to_share():
    text = (REPO / "setup.py").read_text()
    assert '(f"share/{PACKAGE}/launch", glob("launch/*.launch.py"))' in text
    assert '(f"share/{PACKAGE}/rviz", glob("rviz/*.rviz"))' in text


def test_rviz_config_shows_the_node_outputs_in_map():
    from posegraph_ros.offline import bags

    doc = yaml.safe_load(RVIZ_FILE.read_text())
    manager = doc["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == "map"
    displays = {d["Class"]: d for d in manager["Displays"]}
    expected = {
        "rviz_default_plugins/Path": bags.PATH,
        "rviz_default_plugins/MarkerArray": bags.MARKER_ARRAY,
        "rviz_default_plugins/PoseWithCovariance": bags.POSE_WITH_COVARIANCE_STAMPED,
    }
    for cls, msgtype in expected.items():
        topic = displays[cls]["Topic"]
        assert bags.NODE_TOPIC_TYPES[topic["Value"]] == msgtype
        # The node publishes these latched: a volatile display would miss the last one.
        assert topic["Durability Policy"] == "Transient Local"
    assert "rviz_default_plugins/TF" in displays
