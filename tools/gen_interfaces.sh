#!/usr/bin/env bash
# Generate ROS 2 interface packages and install them into a venv.
#
# Two packages, in this order: tools/tf2_msgs (TFMessage only: tf2_msgs has no
# PyPI wheel, and rclpy can only publish a type whose type support was
# generated, so /tf needs it) and posegraph_msgs (this project's interfaces).
# It takes the CMake route of rosidl (the `rosidl generate` CLI is broken in
# the wheels): install the pinned generator wheels, point their Python export
# files at this interpreter's include directories, then configure/build/install
# each package into VENV. Finally tools/check_interfaces.py compares every type
# hash the generator wrote, and the one the middleware reports, with
# tools/interface_hashes.json (tf2_msgs: upstream Jazzy's, so /tf is
# wire-compatible with any Jazzy listener; posegraph_msgs: the recorded one, so
# an accidental change of a definition is caught), and round-trips every type
# through rclpy serialization.
#
# Usage: tools/gen_interfaces.sh VENV [PKG_DIR...]   (default: both packages)
#        FORCE=1 rebuilds even if installed.
# Idempotent: a package whose installed hashes already match is skipped.
set -euo pipefail

if [[ $# -lt 1 ]]; then
    echo "usage: $0 VENV [PKG_DIR...]" >&2
    exit 2
fi
VENV="$(cd "$1" && pwd)"
shift
PY="$VENV/bin/python"
TOOLS_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO_DIR="$(dirname "$TOOLS_DIR")"
CHECK=("$PY" "$TOOLS_DIR/check_interfaces.py" "$VENV")
if [[ $# -gt 0 ]]; then
    PKG_DIRS=("$@")
else
    PKG_DIRS=("$TOOLS_DIR/tf2_msgs" "$REPO_DIR/posegraph_msgs")
fi

log() { echo "gen_interfaces: $*" >&2; }
die() { log "ERROR: $*"; exit 1; }

[[ -x "$PY" ]] || die "no interpreter at $PY"
command -v cmake >/dev/null || die "cmake not found on PATH (apt-get install cmake)"
command -v c++ >/dev/null || die "no C++ compiler on PATH (apt-get install g++)"

# Package name of a package directory (its CMake project name is the same).
pkg_name() {
    "$PY" - "$1/package.xml" <<'EOF2'
import sys, xml.etree.ElementTree as ET
print(ET.parse(sys.argv[1]).getroot().findtext("name"))
EOF2
}

todo=()
for dir in "${PKG_DIRS[@]}"; do
    [[ -f "$dir/package.xml" ]] || die "$dir has no package.xml"
    name="$(pkg_name "$dir")"
    if [[ "${FORCE:-0}" != "1" ]] && "${CHECK[@]}" "$name" >/dev/null 2>&1; then
        log "$name already installed in $VENV with the recorded hashes; nothing to do"
    else
        todo+=("$dir")
    fi
done
[[ ${#todo[@]} -gt 0 ]] || exit 0

log "installing the pinned rosidl/ament generator wheels"
"$PY" -m pip install --quiet -r "$REPO_DIR/requirements-gen.txt" -c "$REPO_DIR/constraints.txt"

log "rewriting build-machine include paths in the *__rosidl_generator_pyExport.cmake files"
"$PY" - "$VENV" <<'EOF2'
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
print(f"gen_interfaces: rewrote {changed} export file(s)", file=sys.stderr)
EOF2

BUILD_ROOT="$(mktemp -d "${TMPDIR:-/tmp}/gen_interfaces.XXXXXX")"
trap 'rm -rf "$BUILD_ROOT"' EXIT

# The generators are Python scripts and CMake packages inside the venv: put the
# venv first on every search path so nothing from the host leaks in.
export AMENT_PREFIX_PATH="$VENV"
export CMAKE_PREFIX_PATH="$VENV"
export PATH="$VENV/bin:$PATH"

for dir in "${todo[@]}"; do
    name="$(pkg_name "$dir")"
    build="$BUILD_ROOT/$name"
    log "$name: configuring (build dir $build)"
    mkdir -p "$build"
    cmake -S "$dir" -B "$build" \
        -DCMAKE_BUILD_TYPE=Release \
        -DCMAKE_INSTALL_PREFIX="$VENV" \
        -DCMAKE_PREFIX_PATH="$VENV" \
        -DPython3_EXECUTABLE="$PY" \
        -DPYTHON_EXECUTABLE="$PY" \
        -DBUILD_TESTING=OFF >"$build/configure.log" 2>&1 \
        || { cat "$build/configure.log" >&2; die "$name: cmake configure failed"; }
    log "$name: building"
    cmake --build "$build" -j "$(nproc 2>/dev/null || echo 2)" >"$build/build.log" 2>&1 \
        || { tail -n 60 "$build/build.log" >&2; die "$name: cmake build failed"; }
    log "$name: installing into $VENV"
    cmake --install "$build" >"$build/install.log" 2>&1 \
        || { cat "$build/install.log" >&2; die "$name: cmake install failed"; }
    "${CHECK[@]}" "$name" || die "$name: generated types do not match tools/interface_hashes.json"
    log "$name installed; type hashes match tools/interface_hashes.json"
done
