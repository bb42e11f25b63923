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

step "API fuzzing against the OpenAPI document (tests/fuzz_api.sh)"
TUBEDOCK_BIN="${CARGO_TARGET_DIR:-$(pwd)/target}/debug/tubedock" bash tests/fuzz_api.sh

step "viewer: rebuild check and browser tests (web/test.sh)"
TUBEDOCK_BIN="${CARGO_TARGET_DIR:-$(pwd)/target}/debug/tubedock" bash web/test.sh
