#!/usr/bin/env bash
# The viewer's tests, called by tests/run.sh with TUBEDOCK_BIN set (default: target/debug/tubedock).
#  1. installs what is missing: Debian's chromium (only if /usr/bin/chromium is absent) and the
#     npm packages from web/package-lock.json (npm ci);
#  2. rebuilds static/ from web/ and fails if it differs from the committed build;
#  3. runs the browser tests: test/protocol.mjs (the client against test/mock-server.mjs) and
#     test/e2e.mjs (the page against the real server) and test/replay.mjs (the replay bar on a
#     run recorded by the real server).
set -euo pipefail
cd "$(dirname "$0")"
web="$(pwd)"
repo="$(cd .. && pwd)"

if [ ! -x /usr/bin/chromium ]; then
  echo "==> installing Debian's chromium (for the headless browser tests)"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq chromium >/dev/null
fi

if [ ! -d node_modules ] || [ package-lock.json -nt node_modules/.package-lock.json ]; then
  echo "==> npm ci (web/)"
  npm ci --no-audit --no-fund --loglevel=error
fi

echo "==> rebuilding static/ from web/ (npm run build)"
npm run --silent build >/dev/null
cd "$repo"
if ! git diff --quiet -- static/ || [ -n "$(git ls-files --others --exclude-standard -- static/)" ]; then
  echo "static/ differs from the committed build: the viewer's sources (web/) changed without" >&2
  echo "rebuilding, or the build is not reproducible. Run 'cd web && npm run build' and commit" >&2
  echo "static/ with the sources. The difference:" >&2
  git status --short -- static/ >&2
  git diff --stat -- static/ >&2
  exit 1
fi
echo "static/ matches the committed build"

bin="${TUBEDOCK_BIN:-$repo/target/debug/tubedock}"
if [ ! -x "$bin" ] && [[ "$bin" != *.mjs ]]; then
  echo "no server binary at $bin: build it (cargo build) or set TUBEDOCK_BIN" >&2
  exit 1
fi
echo "==> browser tests (node --test; server: $bin)"
cd "$web"
TUBEDOCK_BIN="$bin" node --test --test-concurrency=1 test/protocol.mjs test/e2e.mjs test/replay.mjs
