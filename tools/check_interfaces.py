"""Check a generated interface package in a venv against the recorded type hashes.

Usage: VENV/bin/python tools/check_interfaces.py VENV PKG [--update]

For every interface of PKG installed in VENV (``share/PKG/msg|srv/*.json``,
written by the rosidl generator) the RIHS01 type hash must equal the one in
``tools/interface_hashes.json``; every message and service type must import,
and a default instance must survive an rclpy serialize/deserialize round trip;
the first message type is published once and the hash the middleware reports
for the endpoint must equal the recorded one too. ``--update`` writes the
installed hashes into the record instead (after a deliberate change of a
definition; the wire format then changes).
Exit code 0 when everything matches, 1 otherwise (each mismatch printed).
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from pathlib import Path

RECORD = Path(__file__).resolve().parent / "interface_hashes.json"


def installed_hashes(venv: Path, package: str) -> dict[str, str]:
    """``{"pkg/msg/Name": "RIHS01_..."}`` of every interface the generator described."""
    out: dict[str, str] = {}
    for kind in ("msg", "srv"):
        for path in sorted((venv / "share" / package / kind).glob("*.json")):
            doc = json.loads(path.read_text())
            name = f"{package}/{kind}/{path.stem}"
            hashes = {h["type_name"]: h["hash_string"] for h in doc["type_hashes"]}
            out[name] = hashes[name]
    return out


def _round_trip(cls: type) -> str:
    """Empty when a default instance of ``cls`` survives serialization, else why not."""
    from rclpy.serialization import deserialize_message, serialize_message

    msg = cls()
    back = deserialize_message(serialize_message(msg), cls)
    return "" if back == msg else f"{cls.__name__} changed in a serialization round trip"


def _runtime_hash(cls: type) -> str:
    """Hash the middleware reports for a publisher of ``cls``, after one publish."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=os.getpid() % 90 + 10)
    try:
        node = rclpy.create_node("check_interfaces", context=ctx)
        pub = node.create_publisher(cls, "check_interfaces", 1)
        pub.publish(cls())
        info = node.get_publishers_info_by_topic("check_interfaces")
        node.destroy_node()
        return str(info[0].topic_type_hash)
    finally:
        ctx.try_shutdown()


def check(venv: Path, package: str) -> list[str]:
    """Every mismatch between the installed package and the record (empty: all fine)."""
    record = json.loads(RECORD.read_text())
    want = {k: v for k, v in record.items() if k.startswith(f"{package}/")}
    got = installed_hashes(venv, package)
    if not want:
        return [f"no {package} types recorded in {RECORD.name} (run with --update once)"]
    problems = [f"{name}: not installed" for name in sorted(set(want) - set(got))]
    problems += [f"{name}: installed but not recorded" for name in sorted(set(got) - set(want))]
    problems += [
        f"{name}: type hash {got[name]} != recorded {want[name]}"
        for name in sorted(set(want) & set(got))
        if got[name] != want[name]
    ]
    if problems:
        return problems
    first_msg = None
    for name in sorted(want):
        _, kind, type_name = name.split("/")
        try:
            cls = getattr(importlib.import_module(f"{package}.{kind}"), type_name)
        except (ImportError, AttributeError) as err:
            problems.append(f"{name}: does not import ({err})")
            continue
        if kind == "msg":
            first_msg = first_msg or (name, cls)
            problems += [p for p in [_round_trip(cls)] if p]
        else:
            problems += [p for p in (_round_trip(cls.Request), _round_trip(cls.Response)) if p]
    if first_msg is not None and not problems:
        name, cls = first_msg
        runtime = _runtime_hash(cls)
        if runtime != want[name]:
            problems.append(f"{name}: middleware reports hash {runtime} != recorded {want[name]}")
    return problems


def main(argv: list[str]) -> int:
    """CLI entry: see the module docstring."""
    if len(argv) not in (2, 3) or (len(argv) == 3 and argv[2] != "--update"):
        print(__doc__, file=sys.stderr)
        return 2
    venv, package = Path(argv[0]).resolve(), argv[1]
    os.environ.setdefault("AMENT_PREFIX_PATH", str(venv))
    if len(argv) == 3:
        record = json.loads(RECORD.read_text())
        record = {k: v for k, v in record.items() if not k.startswith(f"{package}/")}
        record.update(installed_hashes(venv, package))
        RECORD.write_text(json.dumps(dict(sorted(record.items())), indent=2) + "\n")
        print(f"check_interfaces: recorded {package}'s hashes in {RECORD}", file=sys.stderr)
        return 0
    problems = check(venv, package)
    for line in problems:
        print(f"check_interfaces: {line}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
