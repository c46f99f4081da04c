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
