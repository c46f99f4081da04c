#!/usr/bin/env bash
# Generate tf2_msgs/msg/TFMessage and install it into a venv.
#
# tf2_msgs has no PyPI wheel, and rclpy can only publish a type whose type
# support was generated, so /tf needs this step. It takes the CMake route of
# rosidl (the `rosidl generate` CLI is broken in the wheels): install the pinned
# generator wheels, point their Python export files at this interpreter's
# include directories, then configure/build/install tools/tf2_msgs into VENV.
# Finally it checks that the generated type hash equals upstream Jazzy's, so
# the messages are wire-compatible with any ROS 2 Jazzy /tf listener.
#
# Usage: tools/gen_tf2_msgs.sh VENV      (FORCE=1 rebuilds even if installed)
# Idempotent: exits early when VENV already has a matching tf2_msgs.
set -euo pipefail

if [[ $# -ne 1 ]]; then
    echo "usage: $0 VENV" >&2
    exit 2
fi
VENV="$(cd "$1" && pwd)"
PY="$VENV/bin/python"
TOOLS_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO_DIR="$(dirname "$TOOLS_DIR")"
PKG_DIR="$TOOLS_DIR/tf2_msgs"

log() { echo "gen_tf2_msgs: $*" >&2; }
die() { log "ERROR: $*"; exit 1; }

[[ -x "$PY" ]] || die "no interpreter at $PY"
command -v cmake >/dev/null || die "cmake not found on PATH (apt-get install cmake)"
command -v c++ >/dev/null || die "no C++ compiler on PATH (apt-get install g++)"

# Upstream Jazzy's hash of tf2_msgs/msg/TFMessage, from rosbags' typestore (no
# ROS needed); the generated type must carry exactly this one.
expected_hash() {
    "$PY" - <<'EOF'
from rosbags.typesys import Stores, get_typestore
print(get_typestore(Stores.ROS2_JAZZY).hash_rihs01("tf2_msgs/msg/TFMessage"))
EOF
}

# The hash the generator wrote next to the installed interface (the same string
# the C type support hands to the middleware).
installed_hash() {
    "$PY" - "$VENV" <<'EOF'
import json, pathlib, sys
path = pathlib.Path(sys.argv[1]) / "share/tf2_msgs/msg/TFMessage.json"
doc = json.loads(path.read_text())
hashes = {h["type_name"]: h["hash_string"] for h in doc["type_hashes"]}
print(hashes["tf2_msgs/msg/TFMessage"])
EOF
}

# Import the generated Python type and publish it once, so a broken install
# (missing shared library, unmatched include) fails here and not in the node.
# The hash reported by the middleware for the endpoint is printed.
runtime_hash() {
    AMENT_PREFIX_PATH="$VENV" "$PY" - <<'EOF'
import os
import rclpy
from rclpy.context import Context
from geometry_msgs.msg import TransformStamped
from tf2_msgs.msg import TFMessage

ctx = Context()
rclpy.init(context=ctx, domain_id=os.getpid() % 90 + 10)
try:
    node = rclpy.create_node("gen_tf2_msgs_check", context=ctx)
    pub = node.create_publisher(TFMessage, "gen_tf2_msgs_check", 1)
    pub.publish(TFMessage(transforms=[TransformStamped()]))
    info = node.get_publishers_info_by_topic("gen_tf2_msgs_check")
    print(info[0].topic_type_hash)
    node.destroy_node()
finally:
    ctx.try_shutdown()
EOF
}

check_installed() {
    local want got_file got_runtime
    want="$(expected_hash)"
    got_file="$(installed_hash 2>/dev/null)" || return 1
    got_runtime="$(runtime_hash 2>/dev/null)" || return 1
    [[ "$got_file" == "$want" && "$got_runtime" == "$want" ]]
}

if [[ "${FORCE:-0}" != "1" ]] && check_installed; then
    log "tf2_msgs already installed in $VENV with the upstream hash; nothing to do"
    exit 0
fi

log "installing the pinned rosidl/ament generator wheels"
"$PY" -m pip install --quiet -r "$REPO_DIR/requirements-gen.txt" -c "$REPO_DIR/constraints.txt"

log "rewriting build-machine include paths in the *__rosidl_generator_pyExport.cmake files"
"$PY" - "$VENV" <<'EOF'
import pathlib, re, sys, sysconfig
import numpy

venv = pathlib.Path(sys.argv[1])
py_include = sysconfig.get_paths()["include"]
np_include = numpy.get_include()
# The wheels were built in manylinux images whose CPython lives in /opt/python;
# rewriting only those paths keeps the step idempotent.
numpy_pattern = re.compile(r"/opt/python/[^;\"]*/site-packages/numpy/[^;\"]*include")
python_pattern = re.compile(r"/opt/python/[^;\"]*/include/python3\.\d+")
changed = 0
for path in venv.glob("share/*/cmake/*__rosidl_generator_pyExport.cmake"):
    text = path.read_text()
    new = python_pattern.sub(py_include, numpy_pattern.sub(np_include, text))
    if new != text:
        path.write_text(new)
        changed += 1
print(f"gen_tf2_msgs: rewrote {changed} export file(s)", file=sys.stderr)
EOF

BUILD_DIR="$(mktemp -d "${TMPDIR:-/tmp}/gen_tf2_msgs.XXXXXX")"
trap 'rm -rf "$BUILD_DIR"' EXIT

# The generators are Python scripts and CMake packages inside the venv: put the
# venv first on every search path so nothing from the host leaks in.
export AMENT_PREFIX_PATH="$VENV"
export CMAKE_PREFIX_PATH="$VENV"
export PATH="$VENV/bin:$PATH"

log "configuring (build dir $BUILD_DIR)"
cmake -S "$PKG_DIR" -B "$BUILD_DIR" \
    -DCMAKE_BUILD_TYPE=Release \
    -DCMAKE_INSTALL_PREFIX="$VENV" \
    -DCMAKE_PREFIX_PATH="$VENV" \
    -DPython3_EXECUTABLE="$PY" \
    -DPYTHON_EXECUTABLE="$PY" \
    -DBUILD_TESTING=OFF >"$BUILD_DIR/configure.log" 2>&1 \
    || { cat "$BUILD_DIR/configure.log" >&2; die "cmake configure failed"; }

log "building"
cmake --build "$BUILD_DIR" -j "$(nproc 2>/dev/null || echo 2)" >"$BUILD_DIR/build.log" 2>&1 \
    || { tail -n 60 "$BUILD_DIR/build.log" >&2; die "cmake build failed"; }

log "installing into $VENV"
cmake --install "$BUILD_DIR" >"$BUILD_DIR/install.log" 2>&1 \
    || { cat "$BUILD_DIR/install.log" >&2; die "cmake install failed"; }

want="$(expected_hash)"
got_file="$(installed_hash)" || die "installed tf2_msgs has no type description"
got_runtime="$(runtime_hash)" || die "generated tf2_msgs does not import or publish"
[[ "$got_file" == "$want" ]] || die "type hash $got_file != upstream Jazzy $want"
[[ "$got_runtime" == "$want" ]] || die "runtime type hash $got_runtime != upstream Jazzy $want"
log "tf2_msgs/msg/TFMessage installed; type hash $want matches upstream Jazzy"
