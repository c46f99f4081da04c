"""posegraph_msgs and tf2_msgs as generated into the venv: definitions, type hashes, types."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import sys
from pathlib import Path

from rosbags.typesys import Stores, get_typestore

import msg_adapters as ma

REPO = Path(__file__).resolve().parent.parent
MSGS = REPO / "posegraph_msgs"
VENV = Path(sys.prefix)
RECORD = json.loads((REPO / "tools" / "interface_hashes.json").read_text())


def _check_module():
    spec = importlib.util.spec_from_file_location(
        "check_interfaces", REPO / "tools" / "check_interfaces.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_embedded_definitions_are_the_package_files():
    files = {f"posegraph_msgs/msg/{p.stem}": p.read_text() for p in (MSGS / "msg").glob("*.msg")}
    assert files == ma.definitions.MESSAGE_DEFINITIONS


def test_cmakelists_generates_every_interface_file():
    listed = set(
        re.findall(r'"((?:msg|srv)/\w+\.(?:msg|srv))"', (MSGS / "CMakeLists.txt").read_text())
    )
    on_disk = {str(p.relative_to(MSGS)) for p in [*MSGS.glob("msg/*.msg"), *MSGS.glob("srv/*.srv")]}
    assert listed == on_disk


def test_recorded_hashes_equal_an_independent_computation():
    """rosbags hashes the definitions itself; rosidl's generator wrote the record."""
    store = get_typestore(Stores.ROS2_JAZZY)
    assert RECORD["tf2_msgs/msg/TFMessage"] == store.hash_rihs01("tf2_msgs/msg/TFMessage")
    ma.register_posegraph_types(store)
    assert RECORD[ma.LOOP_CLOSURE] == store.hash_rihs01(ma.LOOP_CLOSURE)
    assert RECORD[ma.LOOP_CLOSURE_DECISION] == store.hash_rihs01(ma.LOOP_CLOSURE_DECISION)
    services = {f"posegraph_msgs/srv/{p.stem}" for p in (MSGS / "srv").glob("*.srv")}
    assert services <= set(RECORD)


def test_installed_packages_match_the_record_and_round_trip():
    check = _check_module()
    assert check.check(VENV, "tf2_msgs") == []
    assert check.check(VENV, "posegraph_msgs") == []


def test_check_reports_a_changed_definition(tmp_path):
    """A hash that differs from the record (a field changed) fails the install check."""
    check = _check_module()
    share = tmp_path / "share" / "posegraph_msgs"
    shutil.copytree(VENV / "share" / "posegraph_msgs" / "msg", share / "msg")
    shutil.copytree(VENV / "share" / "posegraph_msgs" / "srv", share / "srv")
    doc_path = share / "msg" / "LoopClosure.json"
    doc = json.loads(doc_path.read_text())
    for entry in doc["type_hashes"]:
        if entry["type_name"] == ma.LOOP_CLOSURE:
            entry["hash_string"] = "RIHS01_" + "0" * 64
    doc_path.write_text(json.dumps(doc))
    problems = check.check(tmp_path, "posegraph_msgs")
    assert len(problems) == 1 and "LoopClosure" in problems[0] and "recorded" in problems[0]
    (share / "srv" / "SetMode.json").unlink()
    assert any("SetMode: not installed" in p for p in check.check(tmp_path, "posegraph_msgs"))


def test_generated_python_types_carry_the_constants():
    from posegraph_msgs.msg import LoopClosure
    from posegraph_msgs.srv import AddLoopClosure, LoadGraph, SaveGraph, SetMode

    assert (SetMode.Request.MODE_MAPPING, SetMode.Request.MODE_LOCALIZATION) == (0, 1)
    assert (LoadGraph.Request.MODE_REPLACE, LoadGraph.Request.MODE_APPEND) == (0, 1)
    assert set(LoadGraph.Request.get_fields_and_field_types()) == {
        "filename",
        "mode",
        "has_initial_pose",
        "initial_pose",
    }
    assert set(SaveGraph.Response.get_fields_and_field_types()) == {
        "success",
        "message",
        "filename",
    }
    assert AddLoopClosure.Request.get_fields_and_field_types()["loop_closure"] == (
        "posegraph_msgs/LoopClosure"
    )
    assert LoopClosure.get_fields_and_field_types()["pose"] == "geometry_msgs/PoseWithCovariance"
