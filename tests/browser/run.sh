#!/usr/bin/env bash
# Browser test of the live map: headless Chromium (Debian's package) driven by playwright-core
# against a real `swarmloc demo`. Installs what it needs when missing; run from anywhere.
# Artifact: target/browser/map.png (a screenshot of the page under test).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"

if [ ! -x /usr/bin/chromium ]; then
  echo "installing chromium (Debian packages)"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -q
  apt-get install -y -q chromium chromium-driver
fi
if [ ! -d "$here/node_modules/playwright-core" ]; then
  echo "installing playwright-core (npm ci; no browser download)"
  (cd "$here" && PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 npm ci --no-audit --no-fund)
fi

# The debug binary that `cargo test` already built (a no-op then), else build it. Cargo names its
# target directory (CARGO_TARGET_DIR, build.target-dir of a cargo config, or ./target); node,
# which the test itself needs, reads it from cargo's JSON.
cargo build --bin swarmloc
target_dir="$(cargo metadata --format-version 1 --no-deps \
  | node -e 'let s = ""; process.stdin.on("data", (d) => (s += d)).on("end", () => console.log(JSON.parse(s).target_directory))')"
bin="$target_dir/debug/swarmloc"
[ -x "$bin" ] || { echo "no swarmloc binary at $bin after cargo build"; exit 1; }

work="$(mktemp -d)"
demo_pid=""
cleanup() {
  if [ -n "$demo_pid" ] && kill -0 "$demo_pid" 2>/dev/null; then
    kill -INT "$demo_pid" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$demo_pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$demo_pid" 2>/dev/null || true
  fi
  if [ -f "$work/restarted.pid" ]; then
    pid2="$(cat "$work/restarted.pid")"
    kill -INT "$pid2" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$pid2" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$pid2" 2>/dev/null || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT

# Port 0: the kernel picks a free port; the demo prints the URL it got.
"$bin" demo --bind 127.0.0.1:0 --db "$work/demo.sqlite" >"$work/demo.out" 2>"$work/demo.err" &
demo_pid=$!
url=""
for _ in $(seq 600); do
  url="$(sed -n 's/^open \(http:[^ ]*\).*/\1/p' "$work/demo.out" | head -n1)"
  [ -n "$url" ] && break
  if ! kill -0 "$demo_pid" 2>/dev/null; then
    echo "the demo exited before printing its URL:"; cat "$work/demo.out" "$work/demo.err"; exit 1
  fi
  sleep 0.1
done
[ -n "$url" ] || { echo "the demo printed no URL within 60 s"; cat "$work/demo.err"; exit 1; }
for _ in $(seq 300); do
  curl -fsS "${url}healthz" >/dev/null 2>&1 && break
  sleep 0.1
done
curl -fsS "${url}healthz" >/dev/null || { echo "${url}healthz is not healthy"; cat "$work/demo.err"; exit 1; }
echo "demo at $url"

mkdir -p "$root/target/browser"
status=0
port="${url#http://127.0.0.1:}"; port="${port%/}"
export DEMO_PID="$demo_pid" DEMO_PID_FILE="$work/restarted.pid"
export DEMO_RESTART="[\"$bin\", \"demo\", \"--bind\", \"127.0.0.1:$port\", \"--db\", \"$work/demo.sqlite\"]"
node "$here/map.test.mjs" "$url" "$root/target/browser/map.png" || status=$?
if [ "$status" -ne 0 ]; then
  echo "--- demo stderr (last 40 lines)"; tail -n 40 "$work/demo.err"
fi
exit "$status"
