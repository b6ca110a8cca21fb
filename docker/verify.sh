#!/usr/bin/env bash
# Optional CI tier (`.ci/run` runs it when SWARMLOC_CI_CONTAINER=1): build the image of
# docker/Dockerfile with podman and check it as a deployment would use it.
#
# No image registry is reachable here, so the two base images are made locally from Debian's
# packages (debootstrap, variant minbase, bookworm) and passed as build arguments; the build stage
# gets the host's Rust toolchain and crate cache as read-only bind mounts and builds with
# `--network none` (CARGO_NET_OFFLINE=true is set in the local build base). The Dockerfile itself
# is the committed one, unchanged; its defaults (rust:…-slim-bookworm, debian:bookworm-slim) are
# what a normal registry build uses.
#
# Checks: the dependency layer builds (no `|| true`), and after a source change only the
# swarmloc crate is compiled; the image runs as a non-root user, exposes 8080, declares /data as a
# volume and a HEALTHCHECK (whose command fails when no server answers); a container with a
# tokens file becomes healthy through that HEALTHCHECK, answers /healthz on the published port,
# runs the server as uid 10001, refuses a request without a token (401) and a read token that
# writes (403), stores a node and a report in a database file on the named volume; after a
# graceful stop (exit 0) a new container on the same named volume still serves the node and
# holds the report; docker/compose.yaml, run by podman-compose on that image, gives a healthy
# server with its named volume at /data and the tokens secret.
#
# Environment: SWARMLOC_CI_CACHE (default /var/tmp/swarmloc-ci) keeps the base-image tarballs, so
# a second run skips debootstrap; SWARMLOC_CI_DEBIAN_MIRROR overrides the archive read from the
# machine's apt sources; SWARMLOC_CI_CPUSET (e.g. "0") pins the image build to some CPUs.
set -Eeuo pipefail
cd "$(dirname "$0")/.."

CACHE=${SWARMLOC_CI_CACHE:-/var/tmp/swarmloc-ci}
RECIPE=r1 # bump when the base-image recipe below changes
RUNTIME_BASE=localhost/swarmloc-ci-runtime-base:bookworm-$RECIPE
BUILD_BASE=localhost/swarmloc-ci-build-base:bookworm-$RECIPE
IMAGE=localhost/swarmloc:ci
RUN_OPTS=(--runtime runc --ulimit nofile=1024:1024 --ulimit nproc=1024:1024)
START=$(date +%s)
# Any command that fails without a `fail` message still says where.
trap 'printf "[verify] FAIL at line %s: %s\n" "$LINENO" "$BASH_COMMAND" >&2' ERR

# podman, without its complaint that no systemd runs here to time health checks.
podman() { command podman "$@" 2> >(grep -v 'unable to get systemd connection' >&2 || true); }
say() { printf '[verify %3ds] %s\n' "$(($(date +%s) - START))" "$*"; }
fail() {
  printf '[verify] FAIL: %s\n' "$*" >&2
  exit 1
}

# --- tools -------------------------------------------------------------------------------------
need=()
command -v podman >/dev/null || need+=(podman)
command -v runc >/dev/null || need+=(runc)
command -v debootstrap >/dev/null || need+=(debootstrap)
command -v curl >/dev/null || need+=(curl)
command -v jq >/dev/null || need+=(jq)
if [ ${#need[@]} -gt 0 ]; then
  say "installing ${need[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
command -v cargo >/dev/null || fail "no cargo on PATH (the build stage uses the host toolchain)"
SYSROOT=$(rustc --print sysroot)
REGISTRY=${CARGO_HOME:-$HOME/.cargo}/registry
say "toolchain $(rustc --version) at $SYSROOT"

# --- base images -------------------------------------------------------------------------------
# The Debian archive this machine's apt uses (first deb822 or one-line source of suite bookworm).
debian_mirror() {
  if [ -n "${SWARMLOC_CI_DEBIAN_MIRROR:-}" ]; then
    echo "$SWARMLOC_CI_DEBIAN_MIRROR"
    return
  fi
  local m=""
  shopt -s nullglob
  for f in /etc/apt/sources.list.d/*.sources; do
    m=$(awk 'BEGIN { RS = ""; FS = "\n" }
      { uri = ""; suite = 0; off = 0
        for (i = 1; i <= NF; i++) {
          if ($i ~ /^URIs:/) { split($i, a, /[ \t]+/); uri = a[2] }
          if ($i ~ /^Suites:/ && $i ~ /[ \t]bookworm([ \t]|$)/) suite = 1
          if ($i ~ /^Enabled:[ \t]*no/) off = 1
        }
        if (uri != "" && suite && !off) { print uri; exit } }' "$f")
    [ -n "$m" ] && break
  done
  if [ -z "$m" ] && [ -f /etc/apt/sources.list ]; then
    m=$(awk '$1 == "deb" && $3 == "bookworm" { print $2; exit }' /etc/apt/sources.list)
  fi
  shopt -u nullglob
  [ -n "$m" ] || fail "no bookworm archive in /etc/apt sources; set SWARMLOC_CI_DEBIAN_MIRROR"
  echo "$m"
}

# base_image IMAGE NAME INCLUDE ENV... : import IMAGE from $CACHE/NAME.tar, debootstrapping it first
# when the tarball is missing.
base_image() {
  local image=$1 name=$2 include=$3
  shift 3
  podman image exists "$image" && return
  local tar=$CACHE/$name-$RECIPE.tar
  if [ ! -f "$tar" ]; then
    local root=$CACHE/$name-$RECIPE.rootfs mirror
    mirror=$(debian_mirror)
    say "debootstrap $name (minbase${include:+ + $include})"
    rm -rf "$root"
    mkdir -p "$CACHE/debs"
    debootstrap --variant=minbase ${include:+--include="$include"} --cache-dir="$CACHE/debs" \
      bookworm "$root" "$mirror" >"$CACHE/$name.debootstrap.log" 2>&1 ||
      fail "debootstrap $name failed (log: $CACHE/$name.debootstrap.log)"
    # What debian:bookworm-slim leaves out too; the host's resolver/hostname are not the image's.
    rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/archives/*.deb \
      "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* \
      "$root"/etc/resolv.conf "$root"/etc/hostname
    tar -C "$root" --numeric-owner -cf "$tar.part" .
    mv "$tar.part" "$tar"
    rm -rf "$root"
  fi
  local changes=()
  for e in "$@"; do changes+=(--change "ENV $e"); done
  say "podman import $image"
  podman import -q "${changes[@]}" "$tar" "$image" >/dev/null
}

mkdir -p "$CACHE"
PATH_STD=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
base_image "$RUNTIME_BASE" runtime-base "" "PATH=$PATH_STD"
base_image "$BUILD_BASE" build-base gcc,libc6-dev,pkg-config \
  "PATH=/usr/local/rust/bin:/usr/local/cargo/bin:$PATH_STD" "CARGO_HOME=/usr/local/cargo" \
  "CARGO_NET_OFFLINE=true"

# --- image build -------------------------------------------------------------------------------
say "cargo fetch --locked (the build runs offline from this crate cache)"
cargo fetch --locked --quiet
BUILD_LOG=$CACHE/build.log
say "podman build (log: $BUILD_LOG)"
build_opts=("${RUN_OPTS[@]}" --format docker --network none --layers --force-rm
  --build-arg "RUST_IMAGE=$BUILD_BASE" --build-arg "RUNTIME_IMAGE=$RUNTIME_BASE"
  --volume "$SYSROOT:/usr/local/rust:ro" --volume "$REGISTRY:/usr/local/cargo/registry:ro")
[ -n "${SWARMLOC_CI_CPUSET:-}" ] && build_opts+=(--cpuset-cpus "$SWARMLOC_CI_CPUSET")
podman build "${build_opts[@]}" -f docker/Dockerfile -t "$IMAGE" . >"$BUILD_LOG" 2>&1 ||
  {
    tail -40 "$BUILD_LOG" >&2
    fail "podman build failed"
  }
{ grep -h ' Finished .release. profile' "$BUILD_LOG" || true; } | while read -r line; do say "cargo in the build stage: $line"; done
# The step after `COPY src src` compiles the real sources: when it ran (not cached), it must have
# compiled the swarmloc crate and nothing else — the dependencies come from the stub layer.
compiled=$(awk '/STEP [0-9]+\/[0-9]+: COPY src src/ { real = 1 } real && /^ *Compiling / { print $2 }' \
  "$BUILD_LOG" | sort -u | tr '\n' ' ')
if [ -n "$compiled" ]; then
  [ "$compiled" = "swarmloc " ] || fail "the source step recompiled dependencies: $compiled"
  say "dependency layer reused: the source step compiled only: $compiled"
else
  say "source step cached (no source change since the last build)"
fi

# --- image metadata ----------------------------------------------------------------------------
podman image inspect "$IMAGE" | jq '.[0]' >"$CACHE/image.json"
meta() { jq -c "$1" "$CACHE/image.json"; }
[ "$(meta .Config.User)" = '"swarmloc"' ] || fail "image user is $(meta .Config.User), not swarmloc"
meta '.Config.ExposedPorts | has("8080/tcp")' | grep -qx true || fail "8080/tcp is not exposed"
meta '.Config.Volumes | has("/data")' | grep -qx true || fail "/data is not a volume"
hc=$(meta .Healthcheck.Test)
[ "$hc" = '["CMD","swarmloc","healthcheck","--url","http://127.0.0.1:8080/healthz"]' ] ||
  fail "unexpected HEALTHCHECK: $hc"
say "image $(meta .Id | cut -c2-13): $(meta .Size | awk '{printf "%.1f MB", $1/1e6}'), user swarmloc, EXPOSE 8080, VOLUME /data, HEALTHCHECK $hc"
podman run --rm "${RUN_OPTS[@]}" "$IMAGE" --help | grep -q '^ *serve' || fail "'swarmloc --help' lists no serve"
# The HEALTHCHECK command can fail: with no server in the container it must exit non-zero.
if podman run --rm "${RUN_OPTS[@]}" "$IMAGE" healthcheck --url http://127.0.0.1:8080/healthz >/dev/null 2>&1; then
  fail "'swarmloc healthcheck' passed with no server running"
fi
say "'swarmloc --help' lists serve; 'swarmloc healthcheck' with no server exits non-zero"

# --- run ---------------------------------------------------------------------------------------
TAG=swarmloc-ci-$$
VOLUME=$TAG-data
WORK=$(mktemp -d)
cleanup() {
  podman rm -f -t 0 "$TAG-1" "$TAG-2" >/dev/null 2>&1 || true
  podman volume rm -f "$VOLUME" >/dev/null 2>&1 || true
  rm -rf "$WORK"
}
trap cleanup EXIT

ADMIN=$(head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n')
INGEST=$(head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n')
READ=$(head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n')
printf 'admin:%s\ningest:%s\nread:%s\n' "$ADMIN" "$INGEST" "$READ" >"$WORK/tokens.txt"
# Readable by the image's user (uid 10001) only, as a deployment's secret file would be.
chown 10001 "$WORK/tokens.txt"
chmod 0400 "$WORK/tokens.txt"
podman volume create "$VOLUME" >/dev/null

# start NAME: a detached server container on the named volume, the port published on loopback.
# No systemd runs here to schedule podman's health checks (podman logs that it cannot add the
# timer); the image's own HEALTHCHECK command is run with `podman healthcheck run` below.
start() {
  podman run -d --name "$1" "${RUN_OPTS[@]}" \
    -p 127.0.0.1::8080 -v "$VOLUME:/data" \
    -v "$WORK/tokens.txt:/run/secrets/swarmloc_tokens:ro" \
    -e SWARMLOC_TOKENS_FILE=/run/secrets/swarmloc_tokens "$IMAGE" >/dev/null
  BASE=http://$(podman port "$1" 8080/tcp)
}
# wait_healthy NAME: run the image's HEALTHCHECK until it passes (60 s at most).
wait_healthy() {
  local deadline=$(($(date +%s) + 60))
  until podman healthcheck run "$1" >/dev/null 2>&1; do
    if [ "$(podman inspect --format '{{.State.Running}}' "$1")" != true ]; then
      podman logs "$1" >&2 || true
      fail "container $1 exited"
    fi
    [ "$(date +%s)" -lt "$deadline" ] || {
      podman logs "$1" >&2 || true
      fail "container $1 not healthy within 60 s"
    }
    sleep 0.5
  done
  [ "$(podman inspect --format '{{.State.Health.Status}}' "$1")" = healthy ] ||
    fail "podman does not record $1 as healthy"
}
# http EXPECTED_STATUS METHOD PATH TOKEN [BODY]: the response body; fails on another status.
http() {
  local want=$1 method=$2 path=$3 token=$4 body=${5:-} args=() code
  [ -n "$token" ] && args+=(-H "Authorization: Bearer $token")
  [ -n "$body" ] && args+=(-H 'Content-Type: application/json' --data "$body")
  code=$(curl -sS -o "$WORK/body" -w '%{http_code}' -X "$method" "${args[@]}" "$BASE$path") ||
    fail "$method $path: no answer"
  [ "$code" = "$want" ] || fail "$method $path answered $code, expected $want: $(cat "$WORK/body")"
  cat "$WORK/body"
}

start "$TAG-1"
say "started $TAG-1 (volume $VOLUME, port 8080 published at $BASE)"
wait_healthy "$TAG-1"
say "HEALTHCHECK passed: $(podman inspect --format '{{.State.Health.Status}}' "$TAG-1")"
http 200 GET /healthz "" >/dev/null
say "GET /healthz on the published port: 200"

pid=$(podman inspect --format '{{.State.Pid}}' "$TAG-1")
uid=$(awk '/^Uid:/ { print $2 }' "/proc/$pid/status")
[ "$uid" = 10001 ] || fail "the server process runs as uid $uid, not 10001"
say "server process $pid ($(tr '\0' ' ' <"/proc/$pid/cmdline")) runs as uid $uid ($(podman exec "$TAG-1" id -un))"

http 401 GET /api/v1/nodes "" >/dev/null
http 401 GET /api/v1/nodes "wrong-token-0123456789abcdef" >/dev/null
T=$(date +%s.%N | cut -c1-14)
REPORT="{\"reports\": [{\"t\": $T, \"uav\": \"uav-ci\", \"node\": \"gs-ci\", \"rssi_dbm\": -71}]}"
http 401 POST /api/v1/reports "" "$REPORT" >/dev/null
http 403 POST /api/v1/reports "$READ" "$REPORT" >/dev/null
say "no token: 401; wrong token: 401; read token writing: 403"
NODE='{"x": 12.5, "y": -3.0, "z": 1.5, "p0_dbm": -42.0, "gamma": 2.1}'
http 200 PUT /api/v1/nodes/gs-ci "$ADMIN" "$NODE" | jq -e '.node == "gs-ci" and .x == 12.5' >/dev/null ||
  fail "PUT /api/v1/nodes/gs-ci: unexpected body $(cat "$WORK/body")"
http 200 POST /api/v1/reports "$INGEST" "$REPORT" | jq -e '.accepted == 1' >/dev/null ||
  fail "POST /api/v1/reports: unexpected body $(cat "$WORK/body")"
say "PUT node gs-ci (admin token): 200; POST report t=$T (ingest token): accepted 1"

db=$(podman volume inspect --format '{{.Mountpoint}}' "$VOLUME")/swarmloc.db
[ "$(stat -c %u "$db")" = 10001 ] || fail "$db is missing or not owned by uid 10001"
say "the database is on the named volume: $db ($(stat -c '%s bytes, uid %u' "$db"))"

podman stop -t 30 "$TAG-1" >/dev/null
code=$(podman inspect --format '{{.State.ExitCode}}' "$TAG-1")
[ "$code" = 0 ] || fail "$TAG-1 exited with $code after SIGTERM"
podman rm "$TAG-1" >/dev/null
say "stopped $TAG-1 (SIGTERM, exit 0) and removed it"

start "$TAG-2"
say "started $TAG-2 on the same volume, at $BASE"
wait_healthy "$TAG-2"
http 200 GET /api/v1/nodes "$READ" | jq -e --argjson t "$T" '[.[] | select(.node == "gs-ci" and .x == 12.5
    and .y == -3.0 and .z == 1.5 and .gamma == 2.1 and .last_heard_t == $t)] | length == 1' >/dev/null ||
  fail "GET /api/v1/nodes after restart lacks gs-ci as stored, last heard at $T: $(cat "$WORK/body")"
say "GET /api/v1/nodes after restart: gs-ci at (12.5, -3.0, 1.5), gamma 2.1, last_heard_t $T"
podman exec "$TAG-2" swarmloc export --db /data/swarmloc.db /tmp/export >/dev/null 2>&1 ||
  fail "swarmloc export in $TAG-2 failed"
rows=$(podman exec "$TAG-2" cat /tmp/export/rssi.csv)
echo "$rows" | awk -F, -v t="$T" 'NR > 1 && $1 + 0 == t + 0 && $4 + 0 == -71 { found = 1 } END { exit !found }' ||
  fail "the stored report is not in the export after restart: $rows"
say "swarmloc export after restart holds the report: $(echo "$rows" | tail -n +2 | tr '\n' ' ')"
podman stop -t 30 "$TAG-2" >/dev/null
podman rm "$TAG-2" >/dev/null
say "container check passed"

# --- compose -----------------------------------------------------------------------------------
# docker/compose.yaml under podman-compose (Debian's 1.0.3), on the image just built: a copy of the
# file whose only change is `image:` naming that image (so `up` does not build, and no user's
# swarmloc:latest is replaced); its tokens.txt beside it; published on a free loopback port.
command -v podman-compose >/dev/null || {
  say "installing podman-compose"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman-compose >/dev/null
}
mkdir "$WORK/compose"
sed "s|^    image: swarmloc:latest$|    image: $IMAGE|" docker/compose.yaml >"$WORK/compose/compose.yaml"
grep -q "image: $IMAGE" "$WORK/compose/compose.yaml" || fail "compose.yaml names no image: swarmloc:latest"
cp -p "$WORK/tokens.txt" "$WORK/compose/tokens.txt"
port=$(ss -Htln | awk '{ n = split($4, a, ":"); print a[n] }' | sort -u >"$WORK/ports"
  for p in $(seq 20000 20999 | shuf); do grep -qx "$p" "$WORK/ports" || { echo "$p"; break; }; done)
PROJECT=$TAG-compose
compose() {
  (cd "$WORK/compose" && SWARMLOC_PUBLISH=127.0.0.1:$port podman-compose -p "$PROJECT" \
    --podman-args "--runtime runc" --podman-run-args "--ulimit nofile=1024:1024 --ulimit nproc=1024:1024" \
    -f compose.yaml "$@") >>"$CACHE/compose.log" 2>&1
}
cleanup_compose() {
  compose down || true
  podman volume rm -f "${PROJECT}_swarmloc-data" >/dev/null 2>&1 || true
  podman network rm -f "${PROJECT}_default" >/dev/null 2>&1 || true
  cleanup
}
trap cleanup_compose EXIT
: >"$CACHE/compose.log"
compose up -d || fail "podman-compose up failed (log: $CACHE/compose.log)"
CTR=${PROJECT}_swarmloc_1
wait_healthy "$CTR"
BASE=http://127.0.0.1:$port
http 200 GET /healthz "" >/dev/null
http 401 GET /api/v1/nodes "" >/dev/null
http 200 GET /api/v1/nodes "$READ" >/dev/null
mounts=$(podman inspect "$CTR" | jq -c '[.[0].Mounts[] | {Name, Destination}]')
echo "$mounts" | jq -e --arg v "${PROJECT}_swarmloc-data" 'any(.[]; .Name == $v and .Destination == "/data")' \
  >/dev/null || fail "compose did not mount the named volume at /data: $mounts"
podman exec "$CTR" test -r /run/secrets/swarmloc_tokens || fail "compose secret not readable in $CTR"
say "compose: $CTR healthy, /healthz 200 at $BASE, no token 401, read token 200; volume ${PROJECT}_swarmloc-data at /data; secret at /run/secrets/swarmloc_tokens"
compose down || fail "podman-compose down failed (log: $CACHE/compose.log)"
say "compose check passed"
