"""The package builds with colcon into the layout `ros2 run` uses; the core stays ROS-free."""

import ast
import json
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parent.parent
EXECUTABLES = [
    "posegraph_node",
    "posegraph-node",
    "posegraph-optimize",
    "posegraph-bench",
    "posegraph-bench-online",
    "posegraph-simulate",
    "posegraph-replay",
    "posegraph-record",
    "posegraph-play",
]
ROSDEP = REPO / "test" / "data" / "rosdep"
# Third-party modules the installed packages import -> the package.xml key providing them.
MODULE_KEYS = {
    "ament_index_python": "ament_index_python",
    "builtin_interfaces": "builtin_interfaces",
    "cvxopt": "python3-cvxopt",
    "diagnostic_msgs": "diagnostic_msgs",
    "geometry_msgs": "geometry_msgs",
    "lifecycle_msgs": "lifecycle_msgs",
    "matplotlib": "python3-matplotlib",
    "nav_msgs": "nav_msgs",
    "numba": "python3-numba",
    "numpy": "python3-numpy",
    "posegraph_msgs": "posegraph_msgs",
    "rcl_interfaces": "rcl_interfaces",
    "rclpy": "rclpy",
    "rosbags": "python3-rosbags-pip",
    "rosgraph_msgs": "rosgraph_msgs",
    "scipy": "python3-scipy",
    "sensor_msgs": "sensor_msgs",
    "std_msgs": "std_msgs",
    "std_srvs": "std_srvs",
    "tf2_msgs": "tf2_msgs",
    "visualization_msgs": "visualization_msgs",
    "yaml": "python3-yaml",
}
# Imported only by `posegraph-bench` behind the optional [bench] extra (pip), not a ROS dependency.
# pymetis: a pip wheel (requirements.txt) with no rosdep key; without it a large rebuild is
# ordered by CAMD instead of METIS (core/top_ordering.py, doc/dependencies.md).
OPTIONAL_MODULES = {"gtsam", "pymetis"}
# The wings of the package, lowest first: a module imports only from its own wing and the ones
# before it (bench -> ros -> offline -> driver -> backend -> core).
WINGS = ("core", "backend", "driver", "offline", "ros", "bench")
# Wings that may import rclpy (the node and the tools that talk DDS) and msg_adapters.
DDS_WINGS = {"ros", "bench"}
ADAPTER_WINGS = {"driver", "offline", "ros", "bench"}
# Old flat module paths kept as `python -m posegraph_ros.<name>` entry points (README, Makefile).
ENTRY_SHIMS = {
    "bag_convert",
    "bench_node",
    "bench_online",
    "bench_replay",
    "bench_robust",
    "bench_soak",
}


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
    assert (prefix / "share" / "posegraph_ros" / "launch" / "posegraph.launch.py").is_file()
    assert (prefix / "share" / "posegraph_ros" / "rviz" / "posegraph.rviz").is_file()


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
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def _depends(package_xml: Path, tags: tuple[str, ...]) -> set[str]:
    root = ET.parse(package_xml).getroot()
    return {e.text.strip() for e in root if e.tag in tags}


def _resolvable_keys() -> set[str]:
    """rosdep keys of rosdistro, Jazzy's released packages, and this repository's packages."""
    keys: set[str] = set()
    for name in ("base.yaml", "python.yaml"):
        keys |= set(yaml.safe_load((ROSDEP / name).read_text()))
    keys |= set((ROSDEP / "jazzy-packages.txt").read_text().split())
    own = [p for p in REPO.glob("*/package.xml") if not (p.parent / "COLCON_IGNORE").exists()]
    return keys | {ET.parse(p).getroot().findtext("name") for p in own}


ALL_DEPENDS = (
    "depend",
    "exec_depend",
    "build_depend",
    "buildtool_depend",
    "build_export_depend",
    "test_depend",
)


@pytest.mark.parametrize("package_xml", ["package.xml", "posegraph_msgs/package.xml"])
def test_every_dependency_key_resolves_with_rosdep(package_xml):
    keys = _resolvable_keys()
    assert "python3-mcap-pip" not in keys  # the data really is rosdistro's
    unknown = sorted(_depends(REPO / package_xml, ALL_DEPENDS) - keys)
    assert unknown == [], f"not a rosdep key or Jazzy package: {unknown}"


def test_every_imported_module_is_declared():
    files = [
        *REPO.glob("posegraph_ros/**/*.py"),
        *REPO.glob("msg_adapters/*.py"),
        *REPO.glob("launch/*.py"),
    ]
    third_party = set().union(*(_imports(f) for f in files)) - set(sys.stdlib_module_names)
    third_party -= {"posegraph_ros", "msg_adapters", "launch", "launch_ros"} | OPTIONAL_MODULES
    unmapped = sorted(third_party - set(MODULE_KEYS))
    assert unmapped == [], f"add these imports to MODULE_KEYS and package.xml: {unmapped}"
    declared = _depends(REPO / "package.xml", ("depend", "exec_depend"))
    missing = sorted({MODULE_KEYS[m] for m in third_party} - declared)
    assert missing == [], f"imported but not declared in package.xml: {missing}"


def test_launch_dependencies_declared():
    declared = _depends(REPO / "package.xml", ("depend", "exec_depend"))
    launch_imports = set().union(*(_imports(f) for f in REPO.glob("launch/*.py")))
    assert {"launch", "launch_ros"} <= launch_imports
    assert {"launch", "launch_ros"} <= declared


def test_both_python_packages_are_documented():
    root = ET.parse(REPO / "package.xml").getroot()
    assert "msg_adapters" in root.findtext("description")
    readme = (REPO / "README.md").read_text()
    assert any("msg_adapters" in line and "top-level" in line for line in readme.splitlines())


def test_no_reference_to_a_missing_design_document():
    """No tracked text file (bag READMEs, sources, tests) cites a file not in the repo."""
    if (REPO / "DESIGN.md").exists():
        return
    listed = subprocess.run(
        ["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=False
    )
    if listed.returncode != 0:  # not a git checkout (an sdist): the two user-facing files
        paths = ["README.md", "config/posegraph.yaml"]
    else:
        paths = [p for p in listed.stdout.split() if p.endswith((".md", ".py", ".yaml", ".txt"))]
    this_file = Path(__file__).relative_to(REPO).as_posix()
    citing = [p for p in paths if p != this_file and "DESIGN.md" in (REPO / p).read_text()]
    assert not citing


def test_only_the_ros_and_bench_wings_import_rclpy():
    files = [
        *(f for f in (REPO / "posegraph_ros").rglob("*.py") if _wing(f) not in DDS_WINGS),
        *(REPO / "msg_adapters").glob("*.py"),
    ]
    offenders = [str(f.relative_to(REPO)) for f in files if "rclpy" in _imports(f)]
    assert offenders == [], f"rclpy imported outside ros/ and bench/: {offenders}"


def _wing(path: Path) -> str | None:
    """The wing a package file is in (None: the package's top level)."""
    parts = path.relative_to(REPO / "posegraph_ros").parts
    return parts[0] if len(parts) > 1 else None


def _module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _wing_files() -> list[Path]:
    return sorted((REPO / "posegraph_ros").rglob("*.py"))


def test_every_module_is_in_a_wing():
    """At the top level only ``__init__`` and the 4-line ``python -m`` entry points."""
    top = {f.stem for f in (REPO / "posegraph_ros").glob("*.py")} - {"__init__"}
    assert top == ENTRY_SHIMS, f"modules outside the wings: {sorted(top - ENTRY_SHIMS)}"
    folders = {p.name for p in (REPO / "posegraph_ros").iterdir() if p.is_dir()} - {"__pycache__"}
    assert folders == set(WINGS), f"folders that are not wings: {sorted(folders - set(WINGS))}"
    for name in ENTRY_SHIMS:
        path = REPO / "posegraph_ros" / f"{name}.py"
        targets = _package_imports(path)
        assert len(targets) <= 2 and len(path.read_text().splitlines()) <= 6, path
        (target,) = {t.rsplit(".", 1)[0] if t.endswith(".main") else t for t in targets}
        assert target.split(".")[1] in WINGS and (REPO / _module_path(target)).is_file(), target


def _wing_offences(files: list[Path]) -> dict[str, list[str]]:
    """Per module, the imports that break the rules of its wing (see WINGS)."""
    offences: dict[str, list[str]] = {}
    for f in files:
        wing = _wing(f)
        if wing is None:
            continue
        rank = WINGS.index(wing)
        bad = [
            name
            for name in sorted(_package_imports(f))
            if ((target := name.split(".")[1]) in WINGS and WINGS.index(target) > rank)
            or (target not in WINGS and target != "__version__")
        ]
        tops = _imports(f)
        if wing not in ADAPTER_WINGS and "msg_adapters" in tops:
            bad.append("msg_adapters")
        if wing in ("core", "backend"):
            bad += sorted(t for t in tops if t.endswith("_msgs") or t == "rclpy")
        if bad:
            offences[_module_name(f)] = bad
    return offences


def test_wings_import_downward_only():
    """bench -> ros -> offline -> driver -> backend -> core, by every import (in functions too).

    core and backend import no rclpy, no ``*_msgs`` package and no ``msg_adapters``; only
    driver, offline, ros and bench use ``msg_adapters``; nothing imports the old flat paths.
    """
    files = _wing_files()
    assert {_wing(f) for f in files} >= set(WINGS)
    assert _wing_offences(files) == {}


def test_the_wing_rule_catches_an_upward_import(tmp_path, monkeypatch):
    """The check itself: a core module importing the back end, rclpy or msg_adapters is named."""
    core = tmp_path / "posegraph_ros" / "core"
    core.mkdir(parents=True)
    bad = core / "bad.py"
    bad.write_text(
        "import rclpy\nimport msg_adapters\nfrom posegraph_ros.backend import keyframes\n"
    )
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    assert _wing_offences([bad]) == {
        "posegraph_ros.core.bad": [
            "posegraph_ros.backend",
            "posegraph_ros.backend.keyframes",
            "msg_adapters",
            "rclpy",
        ]
    }


def test_msg_adapters_import_only_the_core_of_the_package():
    """msg_adapters sits beside the wings, above core: it may take core's values, nothing else."""
    offenders = {}
    for f in (REPO / "msg_adapters").glob("*.py"):
        tree = ast.parse(f.read_text())
        mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {
            n.module
            for n in ast.walk(tree)
            if isinstance(n, ast.ImportFrom) and n.module and n.level == 0
        }
        bad = sorted(
            m
            for m in mods
            if m.split(".")[0] == "posegraph_ros" and not m.startswith("posegraph_ros.core")
        )
        if bad:
            offenders[f.name] = bad
    assert offenders == {}


def _runtime_nodes(tree: ast.AST) -> list[ast.AST]:
    """Every node except those under ``if TYPE_CHECKING:`` (imports for annotations only)."""
    out: list[ast.AST] = []
    todo = [tree]
    while todo:
        node = todo.pop()
        out.append(node)
        for child in ast.iter_child_nodes(node):
            test = getattr(child, "test", None)
            if (
                isinstance(child, ast.If)
                and isinstance(test, ast.Name)
                and test.id == "TYPE_CHECKING"
            ):
                todo.extend(child.orelse)
                continue
            todo.append(child)
    return out


def _import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports when it runs (in functions too).

    ``from pkg import name`` counts as the submodule ``pkg.name`` when there is one, else as
    ``pkg`` itself (its ``__init__``, which may import more). Imports under ``TYPE_CHECKING``
    do not run and are left out.
    """
    graph: dict[str, set[str]] = {}
    for f in _wing_files():
        deps = set()
        for node in _runtime_nodes(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                for alias in node.names:
                    sub = f"{node.module}.{alias.name}"
                    deps.add(sub if _module_path(sub) else node.module)
        own = _module_name(f)
        graph[own] = {d for d in deps if d.startswith("posegraph_ros") and _module_path(d)} - {own}
    return graph


def test_no_import_cycle():
    """No module imports itself back through others when it runs (in functions too)."""
    graph = _import_graph()
    cycles = []
    state: dict[str, int] = {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                cycles.append(" -> ".join([*stack[stack.index(dep) :], dep]))
            elif dep not in state:
                visit(dep, [*stack, dep])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert cycles == []


def test_colcon_builds_the_interfaces_with_the_package(tmp_path):
    """The workspace command of doc/install.md: posegraph_msgs is found, built first, and works."""
    src = tmp_path / "src" / "posegraph_ros"
    shutil.copytree(
        REPO,
        src,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "build", "install", "log", "__pycache__", "*.egg-info", "bags"
        ),
    )
    venv = Path(sys.prefix)
    # In a ROS installation the sourced setup provides these; here the venv holds
    # the ament/rosidl CMake packages (installed by `make install`).
    env = {
        **os.environ,
        "AMENT_PREFIX_PATH": str(venv),
        "CMAKE_PREFIX_PATH": str(venv),
        "PATH": f"{venv / 'bin'}{os.pathsep}{os.environ['PATH']}",
    }
    paths = ["--paths", "src/posegraph_ros", "src/posegraph_ros/posegraph_msgs"]
    listed = subprocess.run(
        [str(_colcon()), "list", "--topological-order", "--names-only", *paths],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert listed.stdout.split() == ["posegraph_msgs", "posegraph_ros"]
    cmake_args = ["--cmake-args", f"-DPython3_EXECUTABLE={sys.executable}", "-DBUILD_TESTING=OFF"]
    build = [str(_colcon()), "--log-base", str(tmp_path / "log"), "build", *paths, *cmake_args]
    proc = subprocess.run(
        build, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600, check=False
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    prefix = tmp_path / "install" / "posegraph_msgs"
    record = json.loads((REPO / "tools" / "interface_hashes.json").read_text())
    doc = json.loads((prefix / "share" / "posegraph_msgs" / "msg" / "LoopClosure.json").read_text())
    hashes = {h["type_name"]: h["hash_string"] for h in doc["type_hashes"]}
    assert hashes["posegraph_msgs/msg/LoopClosure"] == record["posegraph_msgs/msg/LoopClosure"]
    assert (
        tmp_path / "install" / "posegraph_ros" / "lib" / "posegraph_ros" / "posegraph_node"
    ).is_file()
    # The workspace's generated Python types (not the venv's) import and round-trip.
    (site,) = prefix.glob("lib/python3*/site-packages")
    probe = (
        "import posegraph_msgs, sys\n"
        "from posegraph_msgs.msg import LoopClosure\n"
        "from rclpy.serialization import deserialize_message, serialize_message\n"
        "m = LoopClosure(source='ws', has_score=True, score=0.5)\n"
        "assert deserialize_message(serialize_message(m), LoopClosure) == m\n"
        "print(posegraph_msgs.__file__)\n"
    )
    run_env = {
        **env,
        "PYTHONPATH": str(site),
        "LD_LIBRARY_PATH": f"{prefix / 'lib'}{os.pathsep}{os.environ.get('LD_LIBRARY_PATH', '')}",
        "AMENT_PREFIX_PATH": f"{prefix}{os.pathsep}{venv}",
    }
    run_env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    out = subprocess.run(
        [sys.executable, "-c", probe], env=run_env, capture_output=True, text=True, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().startswith(str(prefix))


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
    """The file of a package module (a subpackage's ``__init__.py``), None if not one."""
    base = REPO.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.exists():
            return path
    return None


def _core_closure() -> dict[str, Path]:
    """The back end and the session with everything they import from the package, recursively."""
    todo = ["posegraph_ros.backend", "posegraph_ros.driver.session"]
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
    assert {
        "posegraph_ros.core.solver",
        "posegraph_ros.backend.checks",
        "posegraph_ros.core.graph",
    } <= set(closure)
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
