#!/usr/bin/env bash
# The whole test suite: install if needed, make sure Redis answers, run pytest (real model, real Redis).
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/bootstrap.sh" || exit 1
bash "$ROOT/scripts/ensure_redis.sh" || exit 1
bash "$ROOT/scripts/system_deps.sh" || exit 1
export HF_HUB_OFFLINE=1 USPILOT_LLM__TORCH_THREADS=1
cd "$ROOT"
"$ROOT/.venv/bin/python" -m pytest "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "test.sh: pytest collected no tests; that is a failure here" >&2
  exit 1
fi
exit "$rc"
