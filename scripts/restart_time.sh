#!/usr/bin/env bash
# Time a restart of the server on an existing database: from the start of `swarmloc serve` to
# its first HTTP answer on /healthz (any status; 503 "starting" while the engine replays the last
# --resume-s of stored inputs) and to /healthz 200. Polls every 20 ms.
#
# Usage: scripts/restart_time.sh DB [BIN] [PORT]   (BIN: target/release/swarmloc, PORT: 18201)
# Run it on a copy of a database a server is not using.
set -euo pipefail
DB="${1:?usage: scripts/restart_time.sh DB [BIN] [PORT]}"
BIN="${2:-target/release/swarmloc}"
PORT="${3:-18201}"
[ -f "$DB" ] || { echo "restart_time.sh: no database at $DB" >&2; exit 1; }
[ -x "$BIN" ] || { echo "restart_time.sh: no binary at $BIN (cargo build --release)" >&2; exit 1; }
command -v curl >/dev/null || { echo "restart_time.sh: curl not found" >&2; exit 1; }
LOG="$(mktemp)"
t0=$(date +%s.%N)
"$BIN" serve --bind "127.0.0.1:$PORT" --db "$DB" > "$LOG" 2>&1 &
P=$!
trap 'kill -TERM $P 2>/dev/null || true; wait $P 2>/dev/null || true; rm -f "$LOG"' EXIT
first="" firstc="" ok=""
while [ -z "$ok" ]; do
    kill -0 $P 2>/dev/null || { echo "restart_time.sh: the server stopped:" >&2; cat "$LOG" >&2; exit 1; }
    c=$(curl -s -o /dev/null -w '%{http_code}' --max-time 1 "http://127.0.0.1:$PORT/healthz" || true)
    now=$(date +%s.%N)
    if [ "$c" != "000" ] && [ -z "$first" ]; then first=$(awk "BEGIN{print $now - $t0}"); firstc=$c; fi
    if [ "$c" = "200" ]; then ok=$(awk "BEGIN{print $now - $t0}"); fi
    sleep 0.02
done
echo "first answer after ${first} s (status $firstc); healthy after ${ok} s"
grep -o "resuming the engine from stored inputs.*" "$LOG" | cut -c1-120 || true
