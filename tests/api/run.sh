#!/usr/bin/env bash
# The API against its own OpenAPI document: schemathesis (pinned, from PyPI, in a venv under the
# target directory) runs every check (`--checks all`) on a real `swarmloc serve`, twice — without
# tokens and without an origin, then with tokens and a WGS84 origin — and must find nothing.
# tests/api/hooks.py says what it adapts (times into the server's window, unique batch ids) and
# which refusals it accepts (those the document lists as beyond any schema). The WebSocket routes
# are left out: an HTTP client cannot complete their upgrade (tests/server_ws*.rs test them).
# Run from anywhere; needs python3 with venv.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
SCHEMATHESIS_VERSION=4.32.5

cargo build --bin swarmloc
target_dir="$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')"
bin="$target_dir/debug/swarmloc"
venv="$target_dir/schemathesis-venv"
if ! "$venv/bin/schemathesis" --version 2>/dev/null | grep -q "$SCHEMATHESIS_VERSION"; then
  echo "installing schemathesis $SCHEMATHESIS_VERSION into $venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check "schemathesis==$SCHEMATHESIS_VERSION"
fi

work="$(mktemp -d)"
pid=""
stop() {
  if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
    kill -INT "$pid" 2>/dev/null || true
    for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$pid" 2>/dev/null || true
  fi
  pid=""
}
trap 'stop; rm -rf "$work"' EXIT

token="admin-$(python3 -c 'import secrets; print(secrets.token_hex(16))')"

# run NAME [serve flags...]: one server, one schemathesis run.
run() {
  local name="$1"; shift
  local dir="$work/$name"; mkdir -p "$dir"
  "$bin" serve --bind 127.0.0.1:0 --db "$dir/api.sqlite" "$@" >"$dir/serve.out" 2>"$dir/serve.err" &
  pid=$!
  local addr=""
  for _ in $(seq 300); do
    addr="$(sed -n 's/.*listening addr=\([0-9.:]*\).*/\1/p' "$dir/serve.err" | head -n1)"
    [ -n "$addr" ] && break
    kill -0 "$pid" 2>/dev/null || { echo "the server exited:"; cat "$dir/serve.err"; exit 1; }
    sleep 0.1
  done
  [ -n "$addr" ] || { echo "the server did not listen within 30 s"; cat "$dir/serve.err"; exit 1; }
  local url="http://$addr"
  local auth=()
  [ "$name" = tokens ] && auth=(-H "Authorization: Bearer $token")
  # Two fixed nodes and a moving one, so that reports and positions can be accepted.
  for n in gs-a gs-b; do
    curl -sf -X PUT "${auth[@]}" -H 'Content-Type: application/json' -d '{"x": 10, "y": 0, "z": 2}' "$url/api/v1/nodes/$n" >/dev/null
  done
  curl -sf -X PUT "${auth[@]}" -H 'Content-Type: application/json' -d '{"x": null, "y": null, "z": null}' "$url/api/v1/nodes/relay" >/dev/null
  echo "schemathesis $SCHEMATHESIS_VERSION against $url ($name: $*)"
  local rc=0
  (cd "$dir" && SWARMLOC_API="$url" SWARMLOC_API_TOKEN="${auth:+$token}" SWARMLOC_API_DROPPED="$dir/dropped.txt" \
    PYTHONPATH="$here" SCHEMATHESIS_HOOKS=hooks \
    "$venv/bin/schemathesis" run "$url/api/v1/openapi.json" --checks all "${auth[@]}" \
      --exclude-path-regex '^/api/v1/(live|ingest)$' --no-color) || rc=$?
  echo "refusals accepted as beyond any schema (count, operation, reasons):"
  cat "$dir/dropped.txt" 2>/dev/null || echo "  none"
  stop
  [ "$rc" = 0 ] || { echo "schemathesis found failures ($name); the server's log:"; tail -n 20 "$dir/serve.err"; exit "$rc"; }
}

run tokenless
SWARMLOC_TOKENS="admin:$token" run tokens --origin 47.3769,8.5417,408 --auth-failures-per-min 1000000
echo "API conformance: no failures"
