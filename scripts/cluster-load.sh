#!/usr/bin/env bash
# Load a local swarmloc cluster and report throughput, latency and CPU per report per role
# (README "Cluster"). Starts, in a temporary folder, PostgreSQL (Debian's postgresql: initdb and
# pg_ctl), one NATS server with JetStream (Debian's nats-server), FRONTENDS front ends and
# WORKERS workers of target/release/swarmloc, drives the front ends with `swarmloc load`, then
# stops everything.
#
#   cargo build --release
#   scripts/cluster-load.sh [FRONTENDS] [WORKERS] -- [swarmloc load options]
#   scripts/cluster-load.sh 2 2 -- --uavs 250 --nodes 8 --rate 10 --duration 15 --max-wait-ms 10 --concurrency 16
# PARTITIONS (default 16) sets --nats-partitions.
#
# CPU per report: each process's user + system time over the run (/proc/PID/stat) divided by the
# reports the generator had accepted. Without `--`, the load options are those of the example.
set -euo pipefail
cd "$(dirname "$0")/.."

FRONTENDS=${1:-1}
WORKERS=${2:-1}
shift $(( $# >= 2 ? 2 : $# ))
[ "${1:-}" = "--" ] && shift
LOAD_ARGS=("$@")
if [ ${#LOAD_ARGS[@]} -eq 0 ]; then
  LOAD_ARGS=(--uavs 250 --nodes 8 --rate 10 --duration 15 --batch 500 --max-wait-ms 10 --concurrency 16)
fi
BIN=target/release/swarmloc
[ -x "$BIN" ] || { echo "build first: cargo build --release" >&2; exit 1; }
PG_BIN=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1)
[ -n "$PG_BIN" ] || { echo "needs PostgreSQL's server binaries (apt-get install postgresql)" >&2; exit 1; }
command -v nats-server >/dev/null || [ -x /usr/sbin/nats-server ] || { echo "needs nats-server (apt-get install nats-server)" >&2; exit 1; }
NATS_SERVER=$(command -v nats-server || echo /usr/sbin/nats-server)

DIR=$(mktemp -d)
PIDS=()
cleanup() {
  for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  [ -n "${PGRUN:-}" ] && $PGRUN "$PG_BIN/pg_ctl" -D "$DIR/pg" -m immediate stop >/dev/null 2>&1 || true
  rm -rf "$DIR"
}
trap cleanup EXIT
port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

# PostgreSQL refuses to run as root: as user postgres then.
PGRUN=""
if [ "$(id -u)" = 0 ]; then
  chown postgres "$DIR"
  PGRUN="setpriv --reuid=postgres --regid=postgres --clear-groups"
fi
PGPORT=$(port)
$PGRUN "$PG_BIN/initdb" -D "$DIR/pg" -U postgres --auth=trust -E UTF8 --no-sync >/dev/null
$PGRUN "$PG_BIN/pg_ctl" -D "$DIR/pg" -l "$DIR/pg.log" -w \
  -o "-p $PGPORT -k $DIR -c listen_addresses=127.0.0.1 -c max_connections=200" start >/dev/null
psql -h 127.0.0.1 -p "$PGPORT" -U postgres -qc "CREATE DATABASE swarmloc" >/dev/null
DB="postgres://postgres@127.0.0.1:$PGPORT/swarmloc"

NATSPORT=$(port)
"$NATS_SERVER" -a 127.0.0.1 -p "$NATSPORT" -js -sd "$DIR/nats" >"$DIR/nats.log" 2>&1 &
PIDS+=($!)
NATS_PID=$!
sleep 1

declare -A ROLE_OF
URLS=()
start() { # name role
  local p; p=$(port)
  RUST_LOG=warn "$BIN" serve --bind "127.0.0.1:$p" --db "$DB" --nats "nats://127.0.0.1:$NATSPORT" \
    --role "$2" --nats-instance "$1" --nats-partitions "${PARTITIONS:-16}" --rate-limit-per-s inf >"$DIR/$1.log" 2>&1 &
  PIDS+=($!)
  ROLE_OF[$!]=$2
  for _ in $(seq 100); do curl -fsS "http://127.0.0.1:$p/healthz" >/dev/null 2>&1 && break; sleep 0.1; done
  [ "$2" = frontend ] && URLS+=("http://127.0.0.1:$p")
  return 0
}
for i in $(seq "$FRONTENDS"); do start "fe$i" frontend; done
for i in $(seq "$WORKERS"); do start "w$i" worker; done
sleep 3 # the workers share out the partitions

cpu() { awk '{print $14 + $15}' "/proc/$1/stat"; }
declare -A CPU0
for p in "${PIDS[@]}"; do CPU0[$p]=$(cpu "$p"); done
# PostgreSQL's processes (the postmaster and its backends), in clock ticks.
pgcpu() { for p in $(pgrep -u postgres); do awk '{print $14 + $15}' "/proc/$p/stat" 2>/dev/null; done | awk '{s+=$1} END {print s+0}'; }
PGCPU0=$(pgcpu)
URL_LIST=$(IFS=,; echo "${URLS[*]}")
"$BIN" load --url "$URL_LIST" --json "${LOAD_ARGS[@]}" >"$DIR/load.json"
TICKS=$(getconf CLK_TCK)
PGCPU1=$(pgcpu)
python3 - "$DIR/load.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
keys = ("accepted_reports_per_s", "reports_accepted", "ack", "report_to_fix", "due_to_fix",
        "fixes_per_uav_per_s", "late_reports", "generator_behind")
print(json.dumps({k: r.get(k) for k in keys}, indent=1))
PY
ACCEPTED=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["reports_accepted"])' "$DIR/load.json")
echo "CPU per accepted report (µs), by process:"
for p in "${PIDS[@]}"; do
  name=${ROLE_OF[$p]:-nats-server}
  c1=$(cpu "$p")
  python3 -c "import sys; print(f'  {sys.argv[1]:<12} {(int(sys.argv[3])-int(sys.argv[2]))/int(sys.argv[5])*1e6/max(int(sys.argv[4]),1):8.2f}')" \
    "$name" "${CPU0[$p]}" "$c1" "$ACCEPTED" "$TICKS"
done
python3 -c "import sys; print(f'  {\"postgresql\":<12} {(int(sys.argv[2])-int(sys.argv[1]))/int(sys.argv[4])*1e6/max(int(sys.argv[3]),1):8.2f}')" "$PGCPU0" "$PGCPU1" "$ACCEPTED" "$TICKS"
