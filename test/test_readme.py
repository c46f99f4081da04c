"""The README keeps its promises: the two set-up commands first, the parameter table, the
module map and the topic and service tables as the code has them, and no reference (in the
README or doc/) to a file, module or section that does not exist."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

from posegraph_ros.backend.config import Config

REPO = Path(__file__).resolve().parent.parent
README = (REPO / "README.md").read_text()
DOCS = [REPO / "README.md", *sorted((REPO / "doc").glob("*.md"))]


def section(text: str, heading: str) -> str:
    """The body of the ``## heading`` section (up to the next ``## ``)."""
    start = text.index(f"\n## {heading}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end >= 0 else len(text)]


def table_rows(text: str) -> list[list[str]]:
    """Cells of every markdown table body row (header and rule skipped)."""
    rows = []
    for line in text.splitlines():
        if not line.startswith("|") or set(line) <= set("|-: "):
            continue
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
        rows.append(cells)
    return [r for r in rows if r[0] not in ("name", "topic", "service")]


def test_readme_opens_with_the_two_commands():
    first_block = README.split("```", 2)[1]
    commands = [line.split("#")[0].strip() for line in first_block.splitlines()[1:] if line.strip()]
    assert commands == ["make demo", "make test"]


# ------------------------------------------------------------------ parameters


def _shown(value: object) -> str:
    """A default as the table shows it (a tuple parameter as the list a YAML file writes)."""
    return repr(list(value) if isinstance(value, tuple) else value)


def parameter_table() -> dict[str, tuple[str, bool, str]]:
    """name -> (default as written, read-only mark, meaning) from the README's table."""
    table: dict[str, tuple[str, bool, str]] = {}
    for names_cell, defaults_cell, meaning in table_rows(section(README, "Parameters")):
        names = re.findall(r"`(\w+)`(¹?)", names_cell)
        defaults = re.findall(r"`([^`]*)`", defaults_cell)
        assert len(names) == len(defaults), f"one default per name: {names_cell}"
        for (name, mark), default in zip(names, defaults, strict=True):
            assert name not in table, f"{name} is in the table twice"
            table[name] = (default, mark == "¹", meaning)
    return table


def test_every_parameter_is_in_the_table_and_nothing_else():
    documented = set(parameter_table())
    declared = {s.name for s in Config.parameter_specs()}
    assert sorted(declared - documented) == [], "declared but not in the README's table"
    assert sorted(documented - declared) == [], "in the README's table but not declared"


def test_every_parameter_is_documented():
    missing = [s.name for s in Config.parameter_specs() if f"`{s.name}`" not in README]
    assert missing == []


@pytest.mark.parametrize("spec", Config.parameter_specs(), ids=lambda s: s.name)
def test_parameter_row_states_default_read_only_and_choices(spec):
    default, read_only, meaning = parameter_table()[spec.name]
    assert default == _shown(spec.default)
    assert read_only == spec.read_only, "¹ marks exactly the read-only parameters"
    assert meaning
    for choice in spec.choices or ():
        assert re.search(rf"(^|[\s|]){choice}($|[\s|;,])", meaning), f"choice {choice!r}"


# ------------------------------------------------------------------ module map


def module_map() -> dict[str, str]:
    """Repository path -> description, from the fenced block of "## Module map"."""
    block = section(README, "Module map").split("```")[1]
    entries: dict[str, str] = {}
    parents: list[tuple[int, str]] = []
    waiting: list[str] = []  # names of a line continued on the next one
    for line in block.splitlines():
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        match = re.match(r"(.*?\S)(?: {2,}(\S.*))?$", line.strip())
        names_part, desc = match.group(1), match.group(2) or ""
        names = [n.strip() for n in names_part.split(",") if n.strip()]
        while parents and parents[-1][0] >= indent:
            parents.pop()
        base = parents[-1][1] if parents else ""
        paths = waiting + [base + n for n in names]
        is_dir = len(names) == 1 and names[0].endswith("/")
        if not desc and not is_dir:
            waiting = paths  # the description is on the next line
            continue
        waiting = []
        for p in paths:
            entries[p] = desc
        if is_dir:
            parents.append((indent, base + names[0]))
    assert not waiting, f"names without a description: {waiting}"
    return entries


def _python_modules() -> set[str]:
    found = set()
    for package in ("posegraph_ros", "msg_adapters"):
        for f in (REPO / package).rglob("*.py"):
            if f.name != "__init__.py" and "__pycache__" not in f.parts:
                found.add(f.relative_to(REPO).as_posix())
    return found


def test_module_map_names_only_what_exists():
    missing = [p for p in module_map() if not (REPO / p).exists()]
    assert missing == [], "the README's module map names paths that do not exist"


def test_module_map_lists_every_module_once_with_what_it_holds():
    entries = module_map()
    listed = {p for p in entries if p.endswith(".py")}
    assert sorted(_python_modules() - listed) == [], "modules missing from the README's map"
    assert all(entries[p] for p in listed)


def test_both_python_packages_and_the_wings_are_in_the_map():
    entries = module_map()
    assert "msg_adapters/" in entries and "top-level" in entries["msg_adapters/"]
    wings = {p for p in entries if re.fullmatch(r"posegraph_ros/\w+/", p)}
    on_disk = {
        f"posegraph_ros/{d.name}/"
        for d in (REPO / "posegraph_ros").iterdir()
        if d.is_dir() and (d / "__init__.py").exists()
    }
    assert wings == on_disk


# ------------------------------------------------------------------ references

# First path components of the repository (what a repository path starts with).
TOP_LEVEL = {p.name for p in REPO.iterdir()} - {".git", ".venv", "build", "install", "log"}
WINGS = ("core", "backend", "driver", "offline", "ros", "bench")
PATH_RE = re.compile(r"(?<![\w./$-])((?:\.\./|[\w.-]+/)[\w./*<>{}-]*)")
MODULE_RE = re.compile(r"(?<![\w.])((?:posegraph_ros|msg_adapters)(?:\.\w+)+)")
LINK_RE = re.compile(r"\]\(([^)\s]+)\)")


def _paths_in(text: str) -> list[str]:
    found = []
    for match in PATH_RE.finditer(text):
        token = match.group(1).rstrip(".,;:")
        first = token.split("/", 1)[0]
        if "<" in token or "{" in token or token.startswith(("http", "www.")):
            continue
        if token.startswith("../"):
            found.append(token)
        elif first in TOP_LEVEL:
            rest = token.split("/", 1)[1]
            if first == "posegraph_msgs" and rest and "." not in rest and "/" not in rest:
                continue  # a message type (posegraph_msgs/LoopClosure), not a file
            found.append(token)
        elif first in WINGS and token.endswith(".py"):
            found.append(f"posegraph_ros/{token}")  # module paths inside the package
    return found


def _exists(token: str) -> bool:
    if token.startswith("../"):
        return False  # outside the repository: not on a user's machine
    if "*" in token:
        return any(REPO.glob(token))
    return (REPO / token).exists()


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(REPO).as_posix())
def test_every_repository_path_mentioned_exists(doc):
    text = LINK_RE.sub("]", doc.read_text())  # links are checked relative to their file below
    missing = sorted({t for t in _paths_in(text) if not _exists(t)})
    assert missing == [], f"{doc.name} names paths that are not in the repository"


def _module_reference_resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        name = ".".join(parts[:k])
        try:
            obj = importlib.import_module(name)
        except ModuleNotFoundError:
            continue
        for attr in parts[k:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(REPO).as_posix())
def test_every_module_named_exists(doc):
    named = set(MODULE_RE.findall(doc.read_text()))
    assert sorted(m for m in named if not _module_reference_resolves(m)) == []


def github_anchor(heading: str) -> str:
    """The id GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(doc: Path) -> set[str]:
    text = re.sub(r"(?ms)^```.*?^```", "", doc.read_text())
    return {github_anchor(h) for h in re.findall(r"(?m)^#{1,6} (.+)$", text)}


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(REPO).as_posix())
def test_every_link_resolves_to_a_file_and_heading(doc):
    broken = []
    for target in LINK_RE.findall(doc.read_text()):
        if re.match(r"[a-z]+://", target):
            continue
        file_part, _, anchor = target.partition("#")
        dest = (doc.parent / file_part).resolve() if file_part else doc
        if (REPO not in dest.parents and dest != REPO) or not dest.exists():
            broken.append(target)
        elif anchor and anchor not in _anchors(dest):
            broken.append(target)
    assert broken == []


def test_every_doc_page_is_linked_from_the_readme():
    linked = {(REPO / t.partition("#")[0]).resolve() for t in LINK_RE.findall(README)}
    assert sorted(p.name for p in DOCS[1:] if p.resolve() not in linked) == []


def test_path_check_catches_a_missing_file():
    """The checks above can fail: a made-up path, a path outside the repository, a module."""
    text = "see `doc/nowhere.md`, `../shared/x.md`, `backend/nothing.py` and config/posegraph.yaml"
    assert [t for t in _paths_in(text) if not _exists(t)] == [
        "doc/nowhere.md",
        "../shared/x.md",
        "posegraph_ros/backend/nothing.py",
    ]
    assert not _module_reference_resolves("posegraph_ros.no_such_module")
    assert not _module_reference_resolves("msg_adapters.no_such_function")
    assert github_anchor("Load: `bench_soak`") == "load-bench_soak"


# ------------------------------------------------------------------ topics and services

GPS_TOPIC = "gps/fix"


def _ros_type(written: str, kind: str) -> str:
    """``nav_msgs/Odometry`` as the graph spells it: ``nav_msgs/msg/Odometry``."""
    package, _, name = written.partition("/")
    return f"{package}/{kind}/{name}" if name else f"{package}/{kind}/"


def _resolve(written: str, namespace: str, node_name: str) -> str:
    if written == "gps_topic":
        written = GPS_TOPIC
    if written.startswith("~/"):
        return f"{namespace}/{node_name}/{written[2:]}"
    return written if written.startswith("/") else f"{namespace}/{written}"


def readme_interfaces() -> tuple[list[tuple[str, str, str, str]], list[tuple[str, str]]]:
    """(name, type, direction, QoS) of each topic and (name, type) of each service."""
    topics, services = [], []
    for cells in table_rows(section(README, "Topics and services")):
        names = re.findall(r"`([^`]+)`", cells[0])
        written_type = re.findall(r"`([^`]+)`", cells[1])[0]
        if len(cells) == 4:
            topics += [(n, written_type, cells[2], cells[3]) for n in names]
        else:
            services += [(n, written_type) for n in names]
    return topics, services


def _expected_qos(text: str) -> tuple[str, str]:
    """(reliability, durability) a QoS cell states, parameter names read at their defaults."""
    defaults = {s.name: s.default for s in Config.parameter_specs()}
    text = re.sub(r"`(\w+)`", lambda m: str(defaults[m.group(1)]), text)
    reliability = "best_effort" if re.search(r"best.effort", text) else "reliable"
    durability = "transient_local" if "transient local" in text else "volatile"
    return reliability, durability


def test_topic_and_service_tables_are_what_the_node_offers():
    """Every row names an entity of the running node with that type, direction and QoS; every
    entity of the node is in a row, but for what every ROS 2 node and lifecycle node has."""
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from rclpy_helpers import RosEnv, make_node

    topics, services = readme_interfaces()
    with RosEnv() as env:
        node = make_node(env, gps_topic=GPS_TOPIC)
        name, ns = node.get_name(), node.get_namespace()
        pubs = dict(node.get_publisher_names_and_types_by_node(name, ns))
        subs = dict(node.get_subscriber_names_and_types_by_node(name, ns))
        srvs = dict(node.get_service_names_and_types_by_node(name, ns))
        for written, written_type, direction, qos in topics:
            topic = _resolve(written, ns, name)
            offered = pubs if direction == "out" else subs
            assert topic in offered, f"{written} ({direction}) is not on the node"
            assert offered[topic] == [_ros_type(written_type, "msg")], written
            infos = (
                node.get_publishers_info_by_topic(topic)
                if direction == "out"
                else node.get_subscriptions_info_by_topic(topic)
            )
            mine = [i.qos_profile for i in infos if i.node_name == name]
            assert mine, written
            reliability, durability = _expected_qos(qos)
            assert mine[0].reliability == ReliabilityPolicy[reliability.upper()], written
            assert mine[0].durability == DurabilityPolicy[durability.upper()], written
        for written, written_type in services:
            service = _resolve(written, ns, name)
            assert service in srvs, f"{written} is not served"
            assert srvs[service][0].startswith(_ros_type(written_type, "srv")), written
        documented_topics = {_resolve(t[0], ns, name) for t in topics}
        documented_services = {_resolve(s[0], ns, name) for s in services}
    standard_topics = {"/rosout", "/parameter_events", f"{ns}/{name}/transition_event"}
    extra_topics = set(pubs) | set(subs)
    assert sorted(extra_topics - documented_topics - standard_topics) == []
    extra = {
        s
        for s, types in srvs.items()
        if s not in documented_services
        and not types[0].startswith(
            ("rcl_interfaces/srv/", "lifecycle_msgs/srv/", "type_description_interfaces/srv/")
        )
    }
    assert sorted(extra) == []
