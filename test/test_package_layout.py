"""The package builds with colcon into the layout `ros2 run` uses; the core stays ROS-free."""

import ast
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
EXECUTABLES = [
    "posegraph_node",
    "posegraph-node",
    "posegraph-optimize",
    "posegraph-bench",
    "posegraph-simulate",
    "posegraph-replay",
    "posegraph-record",
    "posegraph-play",
]
# Modules allowed to import rclpy: the node and the tools that talk DDS.
DDS_MODULES = {"node", "record", "play", "bench_node", "bench_soak"}


def _colcon() -> Path:
    colcon = Path(sys.executable).parent / "colcon"
    if not colcon.exists():
        found = shutil.which("colcon")
        if found is None:
            pytest.skip("colcon is not installed in this environment")
        colcon = Path(found)
    return colcon


def test_colcon_build_installs_ros2_run_layout(tmp_path):
    src = tmp_path / "src" / "posegraph_ros"
    shutil.copytree(
        REPO,
        src,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "build", "install", "log", "__pycache__", "*.egg-info", "bags"
        ),
    )
    proc = subprocess.run(
        [str(_colcon()), "--log-base", str(tmp_path / "log"), "build", "--base-paths", "src"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    prefix = tmp_path / "install" / "posegraph_ros"
    for name in EXECUTABLES:
        exe = prefix / "lib" / "posegraph_ros" / name
        assert exe.is_file(), f"missing {exe}"
    assert (prefix / "share" / "posegraph_ros" / "package.xml").is_file()
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / "posegraph_ros"
    assert marker.is_file()
    assert list((prefix / "share" / "posegraph_ros" / "config").glob("*.yaml"))


def test_package_xml_declares_runtime_dependencies():
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.get("format") == "3"
    deps = {e.text for e in root if e.tag in ("exec_depend", "depend")}
    required = {
        "rclpy",
        "nav_msgs",
        "geometry_msgs",
        "std_msgs",
        "std_srvs",
        "visualization_msgs",
        "diagnostic_msgs",
        "python3-numpy",
        "python3-scipy",
    }
    assert required <= deps, required - deps
    assert root.find("export/build_type").text == "ament_python"


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_core_and_adapters_import_no_rclpy():
    files = list((REPO / "posegraph_ros").glob("*.py")) + list((REPO / "msg_adapters").glob("*.py"))
    offenders = [
        f.name
        for f in files
        if f.stem not in DDS_MODULES and not f.stem.startswith("node_") and "rclpy" in _imports(f)
    ]
    assert offenders == [], f"rclpy imported outside the node and DDS tools: {offenders}"


def _package_imports(path: Path) -> set[str]:
    """Full names of every ``posegraph_ros`` module ``path`` imports (in functions too)."""
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
            # ``from posegraph_ros import backend_solve``: the names may be modules.
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return {n for n in names if n.startswith("posegraph_ros.")}


def _module_path(name: str) -> Path | None:
    path = REPO.joinpath(*name.split(".")).with_suffix(".py")
    return path if path.exists() else None


def _core_closure() -> dict[str, Path]:
    """The back end and the session with everything they import from the package, recursively."""
    todo = ["posegraph_ros.backend", "posegraph_ros.session"]
    seen: dict[str, Path] = {}
    while todo:
        name = todo.pop()
        path = _module_path(name)
        if name in seen or path is None:
            continue
        seen[name] = path
        todo.extend(_package_imports(path))
    return seen


def test_core_imports_no_ros_and_no_message_adapters():
    """The rule of the core by its imports: what the back end and the session pull in.

    Every module reachable by import from ``backend`` and ``session`` (the math
    core they use included) imports no rclpy, no ``*_msgs`` package and no
    ``msg_adapters``: messages are turned into plain values outside it.
    """
    closure = _core_closure()
    # The closure is found, not listed: it reaches the solver and the input checks.
    assert {"posegraph_ros.solver", "posegraph_ros.validation", "posegraph_ros.graph"} <= set(
        closure
    )
    offenders = {
        name: sorted(bad)
        for name, path in closure.items()
        if (
            bad := {
                top
                for top in _imports(path)
                if top == "rclpy" or top.endswith("_msgs") or top == "msg_adapters"
            }
        )
    }
    assert offenders == {}, f"the core imports ROS or message code: {offenders}"
