#!/usr/bin/env bash
# Build the openpi comparison environment for palm-bench's `openpi` mode: its own virtual
# environment, because openpi-client 0.1.2 pins numpy<2, which clashes with the project's
# opencv-python-headless 5 (numpy 2). The project itself is not installed there: palm-bench runs
# one small stand-alone script in it (palm_client/bench/openpi_peer.py) as the openpi client.
#
#   bash scripts/setup_openpi_env.sh            # -> .venv-openpi (git-ignored by .venv*/)
#   OPENPI_VENV=/opt/openpi bash scripts/setup_openpi_env.sh
#
# Afterwards `palm-bench` finds the venv at .venv-openpi, $OPENPI_VENV or --openpi-python, and
# tests/bench/test_openpi_mode.py runs instead of skipping.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${OPENPI_VENV:-.venv-openpi}"
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null || PY=python3
start=$(date +%s)

if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
# typing_extensions: openpi-client 0.1.2 imports it but does not declare it
"$VENV/bin/python" -m pip install -q "openpi-client==0.1.2" "typing_extensions>=4"
echo "[setup_openpi_env] openpi-client installed after $(( $(date +%s) - start )) s"

"$VENV/bin/python" - <<'PY'
import numpy, websockets
from openpi_client import msgpack_numpy, websocket_client_policy  # noqa: F401
assert numpy.__version__.startswith("1."), f"numpy: expected 1.x (openpi-client pins <2), got {numpy.__version__}"
print(f"[setup_openpi_env] openpi_client imports (numpy {numpy.__version__}, websockets {websockets.__version__})")
PY
echo "[setup_openpi_env] done in $(( $(date +%s) - start )) s: $VENV"
