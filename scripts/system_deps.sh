#!/usr/bin/env bash
# Debian packages the console's browser tests and the voice loop need: Chromium (driven headless by
# Playwright, which downloads no browser of its own) and espeak-ng (speech out, and the test fixtures'
# spoken commands). Installed once, only where missing; needs root and Debian's registry.
set -euo pipefail
# axe-core for the console's accessibility checks (test-only, pinned in tests/console/a11y/package-lock.json).
A11Y="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)/tests/console/a11y"
if [ ! -f "$A11Y/node_modules/axe-core/axe.min.js" ]; then
  if ! command -v npm >/dev/null 2>&1; then
    echo "system_deps: npm is missing (the console's accessibility tests install axe-core with it)" >&2
    exit 1
  fi
  echo "system_deps: installing axe-core for the accessibility tests" >&2
  (cd "$A11Y" && npm ci --no-audit --no-fund --silent)
fi
missing=()
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
command -v espeak-ng >/dev/null 2>&1 || missing+=(espeak-ng)
[ "${#missing[@]}" -eq 0 ] && exit 0
if ! command -v apt-get >/dev/null 2>&1; then
  echo "system_deps: ${missing[*]} missing and no apt-get here; install them by hand" >&2
  exit 1
fi
echo "system_deps: installing ${missing[*]}" >&2
SUDO=()
[ "$(id -u)" -eq 0 ] || SUDO=(sudo)
("${SUDO[@]}" apt-get update -qq && DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}") >/dev/null
