#!/usr/bin/env bash
# The whole test suite, as the README gives it. Installs what the tests need when it is
# missing, so it passes on a fresh machine; CI (.ci/run) calls exactly this.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

step "formatting (cargo fmt --check)"
cargo fmt --check

step "lints (cargo clippy --all-targets -- -D warnings)"
cargo clippy --all-targets --locked -- -D warnings

step "docs (cargo doc, warnings are errors)"
RUSTDOCFLAGS="-D warnings" cargo doc --no-deps --locked --quiet

step "tests (cargo test)"
cargo test --locked

step "recordings: read by the Python mcap reader (tests/mcap_python.py)"
target="${CARGO_TARGET_DIR:-$(pwd)/target}"
venv="$target/py-mcap"
if ! "$venv/bin/python" -c "import mcap" 2>/dev/null; then
  if ! command -v python3 >/dev/null || ! python3 -m venv "$venv" 2>/dev/null; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq python3 python3-venv >/dev/null
    python3 -m venv "$venv"
  fi
  "$venv/bin/pip" install --quiet --disable-pip-version-check "mcap>=1.2,<2"
fi
"$venv/bin/python" tests/mcap_python.py "$target/debug/tubedock"
step "API fuzzing against the OpenAPI document (tests/fuzz_api.sh)"
TUBEDOCK_BIN="${CARGO_TARGET_DIR:-$(pwd)/target}/debug/tubedock" bash tests/fuzz_api.sh

step "viewer: rebuild check and browser tests (web/test.sh)"
TUBEDOCK_BIN="${CARGO_TARGET_DIR:-$(pwd)/target}/debug/tubedock" bash web/test.sh
