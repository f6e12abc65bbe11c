#!/usr/bin/env bash
# Build .venv-openpi: the official openpi client (openpi-client 0.1.2 from PyPI) in its own venv, so
# tests/sim_eval/test_openpi_client.py drives `coral-eval serve-policy` with exactly what an openpi user
# runs, and its pins never meet ours. Our project is not installed there: the client needs none of it.
# openpi-client 0.1.2 imports typing_extensions without declaring it, hence the explicit install.
# Usage: bash scripts/setup_openpi.sh [PYTHON]
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${1:-${PYTHON:-python3}}"
VENV=.venv-openpi
test -x "$VENV/bin/python" || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q "openpi-client==0.1.2" "typing_extensions>=4"
"$VENV/bin/python" -c "import importlib.metadata as m, numpy, msgpack, websockets
from openpi_client import action_chunk_broker, msgpack_numpy, websocket_client_policy
print('openpi-client ready:', m.version('openpi-client'), 'websockets', websockets.__version__, 'numpy', numpy.__version__)"
