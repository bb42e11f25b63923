#!/usr/bin/env bash
# Property-based fuzzing of the REST API against its own OpenAPI document, called by
# tests/run.sh (TUBEDOCK_BIN set; default target/debug/tubedock):
#  1. installs what is missing: a Python venv under the target dir with schemathesis and
#     openapi-spec-validator (pinned, from PyPI);
#  2. starts a real `tubedock serve` on a free port with a fresh database and an admin token;
#  3. validates /api/v1/openapi.json (openapi-spec-validator), checks that the docs page renders
#     every operation of it (tests/docs_page.mjs, node), then runs schemathesis against
#     it with that token: every operation, positive and negative inputs, and fails on any 5xx,
#     any status the document does not list, and any response that breaks its schema.
# FUZZ_MAX_EXAMPLES (default 60) bounds the cases per operation; FUZZ_SEED fixes the run.
set -euo pipefail
cd "$(dirname "$0")/.."
repo="$(pwd)"
target="${CARGO_TARGET_DIR:-$repo/target}"
bin="${TUBEDOCK_BIN:-$target/debug/tubedock}"
venv="$target/fuzz-venv"
SCHEMATHESIS=4.32.5
VALIDATOR=0.9.0

if [ ! -x "$bin" ]; then
  echo "no server binary at $bin: build it (cargo build) or set TUBEDOCK_BIN" >&2
  exit 1
fi
if ! "$venv/bin/python" -c "import schemathesis, openapi_spec_validator" 2>/dev/null \
  || [ "$("$venv/bin/schemathesis" --version 2>/dev/null | awk '{print $NF}')" != "$SCHEMATHESIS" ]; then
  echo "==> installing schemathesis $SCHEMATHESIS and openapi-spec-validator $VALIDATOR in $venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q --disable-pip-version-check \
    "schemathesis==$SCHEMATHESIS" "openapi-spec-validator==$VALIDATOR"
fi

work="$(mktemp -d)"
server_pid=""
cleanup() {
  if [ -n "$server_pid" ]; then
    kill "$server_pid" 2>/dev/null || true
    wait "$server_pid" 2>/dev/null || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT

new_token() {
  "$bin" token create --role "$1" --name "fuzz-$1" --db "$work/fuzz.db" --json \
    | "$venv/bin/python" -c 'import json,sys; print(json.load(sys.stdin)["token"])'
}
token="$(new_token admin)"
viewer_token="$(new_token viewer)"
# The rate limits are lifted: the fuzzer checks every answer against the document, and the
# limits (429) are tested on their own in tests/faults.
RUST_LOG=warn "$bin" serve --addr 127.0.0.1:0 --db "$work/fuzz.db" --sim-speed 100 \
  --rate-limit-token-per-s 100000 --rate-limit-anonymous-per-s 100000 \
  >"$work/serve.out" 2>"$work/serve.err" &
server_pid=$!
url=""
for _ in $(seq 1 100); do
  url="$(sed -n 's/^tubedock serving on \(http[^ ]*\) .*/\1/p' "$work/serve.out")"
  [ -n "$url" ] && break
  if ! kill -0 "$server_pid" 2>/dev/null; then
    echo "the server did not start:" >&2
    cat "$work/serve.err" >&2
    exit 1
  fi
  sleep 0.1
done
[ -n "$url" ] || { echo "the server did not report its address in 10 s" >&2; exit 1; }
echo "==> server at $url"

"$venv/bin/python" - "$url" <<'EOF'
import json, sys, urllib.request
from openapi_spec_validator import validate
doc = json.load(urllib.request.urlopen(sys.argv[1] + "api/v1/openapi.json"))
validate(doc)
ops = sum(1 for item in doc["paths"].values() for m in item if m in ("get", "post", "put", "patch", "delete"))
print(f"openapi.json: OpenAPI {doc['openapi']} document valid, {len(doc['paths'])} paths, {ops} operations")
EOF

node tests/docs_page.mjs server/api/docs.html "${url}api/v1/openapi.json"

# Some data for the read routes to return (job 1 exists for the documented example id).
"$venv/bin/python" - "$url" "$token" <<'EOF'
import json, sys, time, urllib.request
url, token = sys.argv[1], sys.argv[2]
def call(method, path, body=None):
    req = urllib.request.Request(url + path.lstrip("/"), method=method,
        data=None if body is None else json.dumps(body).encode(),
        headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req) as r:
        return json.load(r)
ids = [call("POST", "/api/v1/jobs", {"kind": "move", "params": {"joints_deg": q}})["id"]
       for q in ([10, -30, 60, 0, 60, 0], [0, -30, 60, 0, 60, 0])]
for _ in range(200):
    if all(call("GET", f"/api/v1/jobs/{i}")["state"] not in ("queued", "running") for i in ids):
        break
    time.sleep(0.05)
print("seeded jobs", ids, [call("GET", f"/api/v1/jobs/{i}")["state"] for i in ids])
EOF

# As an admin (everything is allowed, so the handlers' own checks are reached), then as a
# viewer (every command is refused: the refusals must match the document too).
# GET /events is an endless stream: schemathesis reads each answer until 20 events or the
# request timeout, so it has a pass of its own with a short timeout (with the others' 20 s, its
# 60 cases would take 20 minutes of a quiet stream).
cd "$work"
status=0
fuzz() {
  local who="$1" bearer="$2" examples="$3" timeout="$4"
  shift 4
  echo "==> schemathesis $SCHEMATHESIS as $who ($examples cases per operation and phase at most${*:+; $*})"
  "$venv/bin/schemathesis" run "${url}api/v1/openapi.json" \
    --header "Authorization: Bearer $bearer" \
    --checks not_a_server_error,status_code_conformance,content_type_conformance,response_headers_conformance,response_schema_conformance \
    --phases examples,coverage,fuzzing \
    --max-examples "$examples" \
    ${FUZZ_SEED:+--seed "$FUZZ_SEED"} \
    --workers 1 \
    --request-timeout "$timeout" \
    --generation-database none \
    --no-color "$@" || status=$?
}
max="${FUZZ_MAX_EXAMPLES:-60}"
events=/api/v1/events
fuzz admin "$token" "$max" 20 --exclude-path "$events"
fuzz viewer "$viewer_token" "$(( (max + 2) / 3 ))" 20 --exclude-path "$events"
fuzz admin "$token" "$(( (max + 3) / 4 ))" 2 --include-path "$events"
if grep -q "panicked" "$work/serve.err"; then
  echo "the server panicked during the run:" >&2
  grep -A3 "panicked" "$work/serve.err" >&2
  exit 1
fi
exit $status
