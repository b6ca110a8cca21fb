#!/usr/bin/env bash
# Scenario grid: swarmloc's methods against a researcher's baseline, as markdown tables.
#
# Usage: scripts/grid.sh [--seeds "1 2 3"] [--baseline PATH/researcher_baseline.py]
#                        [--python PATH] [--out DIR] [--bin PATH] [--quick]
#                        [--reuse-baseline DIR]
#
#   --seeds "A B .."  seeds of the simulated scenarios (default "1 2 3")
#   --quick           seeds "1" only
#   --baseline FILE   pass the path of researcher_baseline.py; without it the baseline columns are "-"
#   --python PATH     Python that runs the baseline (needs numpy, scipy, filterpy; default python3)
#   --out DIR         output folder (default target/grid)
#   --bin PATH        swarmloc binary (default target/release/swarmloc)
#   --reuse-baseline DIR  take a baseline result from an earlier run's OUT folder DIR instead of
#                     running the baseline again, when its key matches: the SHA-256 of the baseline
#                     script, its arguments and every file of the trace (and calibration trace)
#                     it ran on (SCEN-sS.baseline.key). The baseline is most of the run's time.
#
# Paths given as options are relative to the current directory; the defaults are relative to the
# repository root (the script runs from there). Build the binary first: cargo build --release.
#
# What it does:
#   1. Simulated scenarios (swarm preset unless stated): for each scenario and seed
#      `swarmloc simulate OUT/SCEN-sS --seed S FLAGS`, `swarmloc evaluate --json
#      --calibrate-seconds N` (all methods) and the baseline's `filterpy` and `centroid` methods
#      (with --calib-seconds N when N > 0). "baseline best" is the lower of their position p80.
#   2. Real traces (data/): P0/γ from `swarmloc calibrate` and the noise from `swarmloc allan` on
#      the calibration trace (danis-static, kolakowski-robot-calibration), scored on the others;
#      the baseline gets the same calibration trace (--calib).
#   3. Real traces, online calibration: nothing from the calibration trace; P0/γ are learned
#      from the first 20 s of truth used as GPS (evaluate --calibrate-seconds 20, baseline
#      --calib-seconds 20), scored after them.
#
# Output: the tables on stdout (progress on stderr); under OUT a copy of the binary that the whole
# run uses (a rebuild during the run does not mix versions), every trace, every JSON
# (SCEN-sS.evaluate.json, SCEN-sS.baseline.json, ...) and grid.csv with one row per
# (table, scenario, seed, method).
#
# Columns: p80 = 80th percentile of the 3-D position error (m); "best swarmloc" = the method with
# the lowest p80 averaged over seeds; default = evaluate's default_method; coverage95 = share of
# fixes whose error is inside the 95 % ellipsoid; NEES = mean normalised estimation error squared
# (3 is consistent in 3-D); default / baseline = mean over seeds of the per-seed ratio
# default p80 / baseline-best p80 with its min–max; default / best swarmloc = ratio of the
# seed-averaged p80s.
set -euo pipefail

usage() { sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; }
die() { echo "grid.sh: error: $*" >&2; exit 1; }
log() { echo "grid.sh: $*" >&2; }
abspath() { case "$1" in /*) printf '%s\n' "$1" ;; *) printf '%s\n' "$PWD/$1" ;; esac; }

SEEDS="1 2 3"
BASELINE=""
PY="python3"
OUT=""
BIN=""
REUSE=""
while [ $# -gt 0 ]; do
    case "$1" in
        --seeds) [ $# -ge 2 ] || die "--seeds needs a value"; SEEDS="$2"; shift 2 ;;
        --baseline) [ $# -ge 2 ] || die "--baseline needs a value"; BASELINE="$(abspath "$2")"; shift 2 ;;
        --python)
            [ $# -ge 2 ] || die "--python needs a value"
            case "$2" in */*) PY="$(abspath "$2")" ;; *) PY="$2" ;; esac
            shift 2 ;;
        --out) [ $# -ge 2 ] || die "--out needs a value"; OUT="$(abspath "$2")"; shift 2 ;;
        --bin) [ $# -ge 2 ] || die "--bin needs a value"; BIN="$(abspath "$2")"; shift 2 ;;
        --quick) SEEDS="1"; shift ;;
        --reuse-baseline) [ $# -ge 2 ] || die "--reuse-baseline needs a value"; REUSE="$(abspath "$2")"; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) usage >&2; die "unknown argument: $1" ;;
    esac
done

cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT="$PWD"
: "${OUT:=$ROOT/target/grid}"
: "${BIN:=$ROOT/target/release/swarmloc}"

[ -x "$BIN" ] || die "swarmloc binary not found at $BIN: build it first: cargo build --release"
command -v python3 >/dev/null || die "python3 not found (it parses the JSON results)"
[ -n "$(echo $SEEDS)" ] || die "--seeds is empty"
for s in $SEEDS; do case "$s" in ''|*[!0-9]*) die "seed '$s' is not a non-negative integer" ;; esac; done
if [ -n "$BASELINE" ]; then
    [ -f "$BASELINE" ] || die "baseline script not found: $BASELINE"
    command -v "$PY" >/dev/null || die "python for the baseline not found: $PY"
fi
[ -z "$REUSE" ] || [ -d "$REUSE" ] || die "--reuse-baseline: no folder $REUSE"
for t in danis-static danis-straight-01 kolakowski-robot-calibration kolakowski-robot-test; do
    [ -d "data/$t" ] || die "data/$t missing (run from a full clone of the repository)"
done

mkdir -p "$OUT"
# Run one snapshot of the binary throughout, so that a rebuild during the run cannot mix versions.
cp "$BIN" "$OUT/swarmloc.bin.tmp" && mv -f "$OUT/swarmloc.bin.tmp" "$OUT/swarmloc"
BIN="$OUT/swarmloc"
log "using $("$BIN" --version) (copied to $BIN)"
MANIFEST="$OUT/manifest.tsv"   # table, scenario, seed, evaluate json, baseline json (or -)
: > "$MANIFEST"
BASELINE_FAILED=0
T0=$(date +%s)

# run_baseline TRACE JSON [ARGS..]: the baseline's filterpy and centroid on TRACE into JSON;
# sets BJ to the JSON path, or to "-" without a baseline or when it failed (then it warns).
run_baseline() {
    local trace="$1" json="$2"; shift 2
    BJ="-"
    [ -n "$BASELINE" ] || return 0
    local logf="${json%.json}.log" keyf="${json%.json}.key" key old
    key="$(baseline_key "$trace" "$@")"
    old="$REUSE/$(basename "$json")"
    if [ -n "$REUSE" ] && [ -f "$old" ] && [ "$(cat "${old%.json}.key" 2>/dev/null)" = "$key" ]; then
        cp "$old" "$json"
        echo "$key" > "$keyf"
        log "baseline on $trace: reused $old (same key)"
        BJ="$json"
        return 0
    fi
    if "$PY" "$BASELINE" "$trace" filterpy centroid "$@" > "$json" 2> "$logf"; then
        echo "$key" > "$keyf"
        BJ="$json"
    else
        log "warning: baseline failed on $trace (see $logf); its columns are '-'"
        rm -f "$json"
        BASELINE_FAILED=$((BASELINE_FAILED + 1))
    fi
}

# baseline_key TRACE [ARGS..]: what a baseline result depends on — the script, its arguments (the
# trace by name), the content of every file of the trace folder and of a --calib trace folder.
baseline_key() {
    local trace="$1"; shift
    {
        sha256sum < "$BASELINE"
        printf '%s\n' "$(basename "$trace")" "$@"
        local dirs=("$trace") prev=""
        for a in "$@"; do [ "$prev" = "--calib" ] && dirs+=("$a"); prev="$a"; done
        for d in "${dirs[@]}"; do (cd "$d" && find . -type f | LC_ALL=C sort | xargs sha256sum); done
    } | sha256sum | cut -d' ' -f1
}

# evaluate TRACE JSON [ARGS..]
evaluate() {
    local trace="$1" json="$2"; shift 2
    "$BIN" evaluate "$trace" --json "$@" > "$json" 2> "${json%.json}.log" \
        || die "swarmloc evaluate $trace $* failed (see ${json%.json}.log)"
}

# ---- 1. simulated scenarios: name | simulate flags | calibrate seconds --------------------------
SCENARIOS=(
    "nominal||0"
    "hetero-nodes|--p0-spread-db 1.5 --path-loss-exponent 2.5 --gamma-spread 0.25|0"
    "gamma-drift|--gamma-drift 0.15|0"
    "unknown-channel-gps60|--uncalibrated --p0-spread-db 1.5 --path-loss-exponent 2.5 --gamma-spread 0.25|60"
    "no-relay|--no-moving-node|0"
    "no-imu|--no-imu|0"
    "no-baro|--no-baro|0"
    "three-nodes-baro|--nodes 3 --no-moving-node|0"
    "deep-fades-5pct|--fade-prob 0.05|0"
    "clock-jitter-30ms|--clock-jitter-s 0.03|0"
    "paper|--preset paper|0"
)
nseeds=$(echo $SEEDS | wc -w)
total=$(( ${#SCENARIOS[@]} * nseeds ))
i=0
for entry in "${SCENARIOS[@]}"; do
    IFS='|' read -r name flags calib <<< "$entry"
    for s in $SEEDS; do
        i=$((i + 1)); t1=$(date +%s)
        dir="$OUT/$name-s$s"
        log "[$i/$total] $name seed $s: simulate ${flags:-(swarm preset)}"
        # shellcheck disable=SC2086  # flags are word lists
        "$BIN" simulate "$dir" --seed "$s" $flags > "$OUT/$name-s$s.simulate.log" 2>&1 \
            || die "swarmloc simulate $dir --seed $s $flags failed (see $OUT/$name-s$s.simulate.log)"
        evaluate "$dir" "$OUT/$name-s$s.evaluate.json" --calibrate-seconds "$calib"
        bargs=()
        if [ "$calib" != 0 ]; then bargs=(--calib-seconds "$calib"); fi
        if [ -n "$BASELINE" ]; then log "[$i/$total] $name seed $s: baseline"; fi
        run_baseline "$dir" "$OUT/$name-s$s.baseline.json" ${bargs[@]+"${bargs[@]}"}
        printf 'sim\t%s\t%s\t%s\t%s\n' "$name" "$s" "$OUT/$name-s$s.evaluate.json" "$BJ" >> "$MANIFEST"
        log "[$i/$total] $name seed $s: done in $(( $(date +%s) - t1 )) s"
    done
done

# ---- 2./3. real traces ------------------------------------------------------------------------
REAL=(   # calibration trace | scored traces
    "danis|danis-static|danis-straight-01 danis-straight-02 danis-straight-03 danis-rectangular-without-rotation danis-zigzagging-without-rotation"
    "kolakowski|kolakowski-robot-calibration|kolakowski-robot-test"
)
for entry in "${REAL[@]}"; do
    IFS='|' read -r tag calib traces <<< "$entry"
    log "real: calibrate and allan on data/$calib"
    "$BIN" calibrate "data/$calib" --out "$OUT/$tag-nodes.csv" > "$OUT/$tag-calibrate.log" 2>&1 \
        || die "swarmloc calibrate data/$calib failed (see $OUT/$tag-calibrate.log)"
    "$BIN" allan "data/$calib" --nodes "$OUT/$tag-nodes.csv" --out "$OUT/$tag-allan" > "$OUT/$tag-allan.log" 2>&1 \
        || die "swarmloc allan data/$calib failed (see $OUT/$tag-allan.log)"
    [ -f "$OUT/$tag-allan/noise.toml" ] || die "swarmloc allan wrote no $OUT/$tag-allan/noise.toml"
    for t in $traces; do
        t1=$(date +%s)
        log "real: $t (calibrated on $calib)"
        evaluate "data/$t" "$OUT/real-$t.evaluate.json" --nodes "$OUT/$tag-nodes.csv" --config "$OUT/$tag-allan/noise.toml"
        run_baseline "data/$t" "$OUT/real-$t.baseline.json" --calib "data/$calib"
        printf 'real\t%s\t-\t%s\t%s\n' "$t" "$OUT/real-$t.evaluate.json" "$BJ" >> "$MANIFEST"
        log "real: $t online calibration (first 20 s as GPS)"
        evaluate "data/$t" "$OUT/online-$t.evaluate.json" --calibrate-seconds 20
        run_baseline "data/$t" "$OUT/online-$t.baseline.json" --calib-seconds 20
        printf 'online\t%s\t-\t%s\t%s\n' "$t" "$OUT/online-$t.evaluate.json" "$BJ" >> "$MANIFEST"
        log "real: $t done in $(( $(date +%s) - t1 )) s"
    done
done

# ---- tables and grid.csv ----------------------------------------------------------------------
GRID_SEEDS="$SEEDS" python3 - "$MANIFEST" "$OUT/grid.csv" <<'PY'
import csv, json, math, os, sys

manifest, csv_path = sys.argv[1], sys.argv[2]
rows = [l.rstrip("\n").split("\t") for l in open(manifest) if l.strip()]

def num(x):
    return x if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None

def mean(xs):
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None

def baseline_best(path):
    if path == "-":
        return None
    ms = json.load(open(path)).get("methods", {})
    vals = [num(ms.get(m, {}).get("position_p80_m")) for m in ("filterpy", "centroid")]
    vals = [v for v in vals if v is not None]
    return min(vals) if vals else None

def f(x, nd=2):
    return "-" if x is None else f"{x:.{nd}f}"

groups = {}   # (table, scenario) -> list of per-trace results, in manifest order
order = []
with open(csv_path, "w", newline="") as fh:
    w = csv.writer(fh)
    w.writerow(["table", "scenario", "seed", "method", "default", "p80_m", "coverage95", "nees_mean",
                "baseline_best_p80_m"])
    for table, scen, seed, ej, bj in rows:
        ev = json.load(open(ej))
        dm = ev.get("default_method")
        bb = baseline_best(bj)
        per = {}
        for m, r in sorted(ev.get("methods", {}).items()):
            p = r.get("position", {}) or {}
            per[m] = dict(p80=num(p.get("p80_m")), cov=num(p.get("coverage95")), nees=num(p.get("nees_mean")))
            w.writerow([table, scen, seed, m, int(m == dm),
                        *("" if per[m][k] is None else repr(per[m][k]) for k in ("p80", "cov", "nees")),
                        "" if bb is None else repr(bb)])
        key = (table, scen)
        if key not in groups:
            groups[key] = []; order.append(key)
        groups[key].append(dict(seed=seed, default=dm, methods=per, baseline=bb))

def row(scen, runs):
    methods = sorted({m for r in runs for m in r["methods"]})
    avg = {m: mean([r["methods"].get(m, {}).get("p80") for r in runs]) for m in methods}
    ranked = sorted((v, m) for m, v in avg.items() if v is not None)
    best_p80, best_m = ranked[0] if ranked else (None, "-")
    defaults = sorted({r["default"] or "-" for r in runs})
    d = lambda r, k: r["methods"].get(r["default"], {}).get(k)
    dp80 = mean([d(r, "p80") for r in runs])
    dcov = mean([d(r, "cov") for r in runs])
    dnees = mean([d(r, "nees") for r in runs])
    bbest = mean([r["baseline"] for r in runs])
    ratios = [d(r, "p80") / r["baseline"] for r in runs
              if d(r, "p80") is not None and r["baseline"] not in (None, 0)]
    if ratios:
        rb = f"{mean(ratios):.2f}"
        if len(ratios) > 1:
            rb += f" ({min(ratios):.2f}–{max(ratios):.2f})"
    else:
        rb = "-"
    rs = f(dp80 / best_p80) if dp80 is not None and best_p80 else "-"
    return (f"| {scen} | {best_m} {f(best_p80)} | {f(dp80)} ({'/'.join(defaults)}) | {f(dcov)} "
            f"| {f(dnees)} | {f(bbest)} | {rb} | {rs} |")

HEAD = ("| {first} | best swarmloc (p80 m) | default p80 m (method) | default coverage95 "
        "| default NEES | baseline best p80 m | default / baseline | default / best swarmloc |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- |")
TITLES = {
    "sim": "Simulated scenarios (seeds {seeds}; mean over seeds, ratio range over seeds)",
    "real": "Real traces, calibrated on the calibration trace (danis-static / kolakowski-robot-calibration)",
    "online": "Real traces, online calibration (first 20 s of truth as GPS, scored after them)",
}
first = True
for table in ("sim", "real", "online"):
    keys = [k for k in order if k[0] == table]
    if not keys:
        continue
    if not first:
        print()
    first = False
    print("### " + TITLES[table].format(seeds=" ".join(os.environ.get("GRID_SEEDS", "").split())))
    print()
    print(HEAD.format(first="scenario" if table == "sim" else "trace"))
    for k in keys:
        print(row(k[1], groups[k]))
PY

log "wrote $OUT/grid.csv; total $(( $(date +%s) - T0 )) s"
if [ "$BASELINE_FAILED" -gt 0 ]; then
    log "warning: the baseline failed on $BASELINE_FAILED trace(s); see the *.baseline.log files under $OUT"
fi
