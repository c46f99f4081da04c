#!/usr/bin/env bash
# Former name, kept because messages of the node still name it: generates only
# tools/tf2_msgs. tools/gen_interfaces.sh (what `make install` runs) does the work.
# Usage: tools/gen_tf2_msgs.sh VENV
set -euo pipefail
[[ $# -eq 1 ]] || { echo "usage: $0 VENV" >&2; exit 2; }
TOOLS_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
exec bash "$TOOLS_DIR/gen_interfaces.sh" "$1" "$TOOLS_DIR/tf2_msgs"
