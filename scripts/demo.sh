#!/usr/bin/env bash
# The main job, end to end: install if needed, start Redis and the server, send sample requests.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/bootstrap.sh"
export HF_HUB_OFFLINE=1
cd "$ROOT"
exec "$ROOT/.venv/bin/uspilot" demo "$@"
