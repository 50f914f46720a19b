#!/usr/bin/env bash
# The policy runtime without torch: peak RSS per runtime process and lockstep parity with evaluate.
#
#   bash benchmarks/runtime_rss.sh            # prints one JSON object on stdout, progress on stderr
#
# 1. Creates (if missing) a venv OUTSIDE the repository with `pip install -e ".[runtime]"` only
#    (a constraint `torch<0` makes any dependency on torch fail instead of installing it) and
#    checks that `import torch` fails there.
# 2. Flies lockstep sessions on 127.0.0.1: the world from the main venv (.venv), 4 runtimes per
#    session (scenarios/paper.toml, --waypoints slot) from the torch-free venv, then, for
#    comparison, from the main venv (auto backend = ONNX Runtime, and --backend torchscript).
# 3. Peak RSS of each runtime process (GNU time's maximum resident set size, i.e. VmHWM) and the
#    world's summary against `lbdsil evaluate --episodes 1 --json` (peak AoI, mean AoI, deaths),
#    and from each runtime's last status line its decision latency, its jit mode and whether it
#    loaded numba. A fleet policy's tour is planned once beforehand (`lbdsil plan`, main venv) and
#    given to every runtime (`--plan`), as `lbdsil launch` should; the session's equality with
#    evaluate (which plans for itself) is then also the plan's. Before the sessions, one warm-up
#    runtime per venv and policy (`--max-wall 1`, no world) fills the caches a deployed unit has
#    after its first start: with BYTECODE=1 the generated dialect's .pyc (and numba's compiled
#    kernels when a runtime runs with numba: a first start compiles them, about +30 MB peak).
#
# Environment: RTVENV (default /tmp/lbdsil-rtvenv), MAIN_PY (default .venv/bin/python), OUT (a new
# /tmp/runtime_rss.XXXXXX), SESSION_TIMEOUT_S (wall bound of every process, default 300),
# RSS_TARGET_MB (200), POLICIES (default: both shipped policies), MAIN_COMPARE (1: also fly the
# runtimes from the main venv; 0: torch-free only), PLAN (1, default: fleet runtimes fly the plan
# file; 0: each plans at its start, with numba if installed), RUNTIME_ARGS (more flags for every
# runtime, split at spaces, e.g. "--jit numba"), BYTECODE (1, default: as a deployed unit,
# Python writes and reuses .pyc files, PYTHONDONTWRITEBYTECODE is dropped; 0: keep the caller's
# setting: with PYTHONDONTWRITEBYTECODE=1 and no .pyc written yet, every runtime compiles the 1.8 MB
# generated MAVLink dialect from source, about +53 MB peak RSS). Every process runs under
# `timeout`; all of them are stopped on exit (trap). Exit status 0 only if every session equals
# evaluate, every torch-free runtime flew ONNX Runtime and torch is not importable in that venv;
# "rss_within_target" in the JSON tells whether every torch-free runtime stayed within RSS_TARGET_MB
# and "torch_free_runtimes_loaded_no_numba" whether none of them imported numba (neither is part of
# the exit status). About 7-10 minutes with both policies and MAIN_COMPARE=1.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
RTVENV=${RTVENV:-/tmp/lbdsil-rtvenv}
MAIN_PY=${MAIN_PY:-$ROOT/.venv/bin/python}
OUT=${OUT:-$(mktemp -d /tmp/runtime_rss.XXXXXX)}
T=${SESSION_TIMEOUT_S:-300}
RSS_TARGET_MB=${RSS_TARGET_MB:-200}
POLICIES=${POLICIES:-"policies/fleet_mappo_tm.lbdpolicy policies/paper_mappo_tm.lbdpolicy"}
MAIN_COMPARE=${MAIN_COMPARE:-1}
PLAN=${PLAN:-1}
read -r -a EXTRA <<< "${RUNTIME_ARGS:-}"
BYTECODE=${BYTECODE:-1}
SCENARIO=$ROOT/scenarios/paper.toml
SYSIDS=(1 2 3 4)                      # scenarios/paper.toml: uav.count = 4
RTPY=$RTVENV/bin/python
mkdir -p "$OUT"

log() { echo "runtime_rss: $*" >&2; }
die() { log "error: $*"; exit 1; }

PIDS=()     # `timeout` processes started here and not yet reaped; each leads its own process group
forget() {  # a reaped pid may be reused by another process: never signal it again
    local keep=() p
    for p in "${PIDS[@]}"; do [ "$p" = "$1" ] || keep+=("$p"); done
    PIDS=("${keep[@]}")
}
cleanup() {
    local pid
    for pid in "${PIDS[@]}"; do
        kill -TERM "$pid" 2>/dev/null || true      # timeout passes it on to its process group
    done
    for _ in $(seq 50); do
        local alive=0
        for pid in "${PIDS[@]}"; do kill -0 "$pid" 2>/dev/null && alive=1; done
        [ $alive = 0 ] && break
        sleep 0.1
    done
    for pid in "${PIDS[@]}"; do
        kill -KILL -- "-$pid" 2>/dev/null || true  # the group of that timeout, by its id
    done
}
trap cleanup EXIT
trap 'exit 130' INT TERM

[ -x /usr/bin/time ] || die "/usr/bin/time (GNU time) is missing: apt-get install time"
[ -x "$MAIN_PY" ] || die "main venv python not found: $MAIN_PY (make install)"

# --- 1. the torch-free venv -----------------------------------------------------------------------
if ! (cd / && "$RTPY" -c "import policy_runtime.process, onnxruntime" 2>/dev/null); then
    log "creating $RTVENV: pip install -e \"$ROOT[runtime]\" (no torch)"
    python3 -m venv "$RTVENV"
    echo "torch<0" > "$OUT/no-torch.txt"          # any requirement on torch becomes unsatisfiable
    timeout 1200 "$RTPY" -m pip install --quiet -c "$OUT/no-torch.txt" -e "$ROOT[runtime]" >"$OUT/pip.log" 2>&1 \
        || { tail -20 "$OUT/pip.log" >&2; die "pip install failed (log: $OUT/pip.log)"; }
fi
if (cd / && "$RTPY" -c "import torch" 2>/dev/null); then
    die "torch is importable in $RTVENV: not a torch-free venv"
fi
[ "$BYTECODE" = 1 ] && unset PYTHONDONTWRITEBYTECODE
(cd / && "$RTPY" -c "import numba" 2>/dev/null) \
    && log "note: numba is installed in $RTVENV (a [runtime] install no longer brings it; the runtime need not import it)"
# RSS after each import, in the order the runtime needs them (what dominates; docs/performance.md);
# numba last: not imported by a runtime in python mode (absent from a [runtime] install)
probe='import importlib, json, sys
def rss():
    return next(int(x.split()[1]) // 1024 for x in open("/proc/self/status") if x.startswith("VmRSS"))
steps = {"python": rss()}
for m in ("numpy", "scipy.linalg", "filterpy.kalman", "zenoh", "pymavlink.generator.mavgen",
          "policy_runtime.process", "onnxruntime", "numba"):
    try:
        importlib.import_module(m)
    except ImportError:
        steps[m] = None              # not installed
        continue
    steps[m] = rss()
print(json.dumps({"torch_loaded": "torch" in sys.modules, "rss_mb_after": steps}))'
RT_IMPORTS=$(cd / && "$RTPY" -c "$probe")
MAIN_IMPORTS=$(cd "$ROOT" && "$MAIN_PY" -c "$probe")
PACKAGES=$("$RTPY" -m pip list --format=freeze 2>/dev/null | tr '\n' ' ')

free_port() { "$RTPY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
is_fleet() {   # a fleet artifact flies the mission's scenario (--scenario)
    "$RTPY" -c 'import json, sys, zipfile
sys.exit(json.loads(zipfile.ZipFile(sys.argv[1]).read("manifest.json")).get("kind") != "fleet")' "$ROOT/$1"
}
plan_file() { echo "$OUT/plan-$(basename "$1" .lbdpolicy).json"; }
# start_runtime PYTHON CWD LOG_PREFIX POLICY SESSION ENDPOINT SYSID [flags...]: one bounded runtime in the
# background (its `timeout` pid in $!), peak RSS to LOG_PREFIX.maxrss_kb
start_runtime() {
    local py=$1 cwd=$2 pre=$3 pol=$4 sess=$5 ep=$6 sysid=$7; shift 7
    local scen=()
    if is_fleet "$pol"; then
        scen=(--scenario "$SCENARIO")
        [ "$PLAN" = 1 ] && scen+=(--plan "$(plan_file "$pol")")
    fi
    (cd "$cwd" && exec timeout "$T" /usr/bin/time -f %M -o "$pre.maxrss_kb" \
        "$py" -m lbdsil.cli runtime --policy "$ROOT/$pol" --sysid "$sysid" --connect "$ep" --session "$sess" \
        --fix-sigma 0 --battery-sigma 0 --waypoints slot --log "$pre.jsonl" "${scen[@]}" "${EXTRA[@]}" "$@") \
        >"$pre.out" 2>"$pre.err" &
}

# the fleet policy's tour, planned once off the vehicles (main venv, numba)
PLAN_S=()
if [ "$PLAN" = 1 ]; then
    for pol in $POLICIES; do
        is_fleet "$pol" || continue
        log "lbdsil plan $pol"
        start=$(date +%s.%N)
        (cd "$ROOT" && timeout "$T" "$MAIN_PY" -m lbdsil.cli plan --policy "$pol" --scenario "$SCENARIO" \
            -o "$(plan_file "$pol")") >"$OUT/plan.out" 2>"$OUT/plan.err" || die "lbdsil plan failed (see $OUT/plan.err)"
        PLAN_S+=("$(basename "$pol" .lbdpolicy)=$(awk "BEGIN {printf \"%.1f\", $(date +%s.%N) - $start}")")
    done
fi

# warm-up: one runtime per venv and policy, no world: it loads its plan (or plans), compiles or loads
# its kernels when it runs with numba, loads the dialect and leaves after 1 s (--max-wall)
mkdir -p "$OUT/warm-up"
for pol in $POLICIES; do
    name=$(basename "$pol" .lbdpolicy)
    for v in torchfree main; do
        [ $v = main ] && [ "$MAIN_COMPARE" != 1 ] && continue
        py=$RTPY cwd=$OUT/warm-up
        [ $v = main ] && py=$MAIN_PY cwd=$ROOT
        log "warm-up runtime ($v venv) $pol"
        start_runtime "$py" "$cwd" "$OUT/warm-up/$name-$v" "$pol" "warm-$$" "tcp/127.0.0.1:$(free_port)" 1 --max-wall 1
        pid=$!; PIDS+=($pid)
        wait "$pid" || die "warm-up runtime failed (see $OUT/warm-up/$name-$v.err)"
        forget "$pid"
    done
done

# --- 2. references: lbdsil evaluate -----------------------------------------------------------------
for pol in $POLICIES; do
    name=$(basename "$pol" .lbdpolicy)
    log "evaluate $pol"
    (cd "$ROOT" && timeout "$T" "$MAIN_PY" -m lbdsil.cli evaluate --scenario "$SCENARIO" --policy "$pol" \
        --episodes 1 --json --no-bound) >"$OUT/evaluate-$name.json" 2>"$OUT/evaluate-$name.err" \
        || die "evaluate $pol failed (see $OUT/evaluate-$name.err)"
done

# --- 3. lockstep sessions -------------------------------------------------------------------------
# session LABEL PYTHON POLICY [runtime flags...]
session() {
    local label=$1 py=$2 pol=$3; shift 3
    local dir=$OUT/$label port sysid wpid
    mkdir -p "$dir"
    port=$(free_port)
    local ep=tcp/127.0.0.1:$port
    log "session $label: world on $ep, runtimes from $py"
    # the torch-free runtimes start outside the tree (they fly the installed package); the main
    # venv's run from the repository root, as `lbdsil launch` and the tests start them
    local cwd=$dir
    [ "$py" = "$MAIN_PY" ] && cwd=$ROOT
    local rpids=()
    for sysid in "${SYSIDS[@]}"; do      # runtimes first: they keep retrying until the world is up
        start_runtime "$py" "$cwd" "$dir/runtime-$sysid" "$pol" "rss-$label" "$ep" "$sysid" "$@"
        rpids+=($!); PIDS+=($!)
    done
    (cd "$ROOT" && exec timeout "$T" "$MAIN_PY" -m lbdsil.cli world --scenario "$SCENARIO" --listen "$ep" \
        --session "rss-$label" --clock lockstep --airborne --failsafe 0 --wait-for 1,2,3,4 \
        --start-timeout 120 --lockstep-timeout 5 --summary "$dir/world.json") \
        >"$dir/world.out" 2>"$dir/world.err" &
    wpid=$!; PIDS+=($wpid)
    local pid
    # a runtime gone before the world wrote its summary: the session failed, stop it (at the episode's
    # end the runtimes may leave while the world is still closing its session)
    while kill -0 "$wpid" 2>/dev/null; do
        for pid in "${rpids[@]}"; do
            if ! kill -0 "$pid" 2>/dev/null && [ ! -s "$dir/world.json" ]; then
                log "session $label: a runtime exited before the world; stopping the world"
                kill -TERM "$wpid" 2>/dev/null || true
                break 2
            fi
        done
        sleep 0.5
    done
    wait "$wpid" || log "session $label: world exited with $? (see $dir/world.err)"
    forget "$wpid"
    local i
    for i in "${!rpids[@]}"; do          # they leave by themselves at the episode end
        for _ in $(seq 300); do kill -0 "${rpids[$i]}" 2>/dev/null || break; sleep 0.1; done
        kill -TERM "${rpids[$i]}" 2>/dev/null || true
        wait "${rpids[$i]}" || log "session $label: runtime ${SYSIDS[$i]} exited with $? (see $dir/runtime-${SYSIDS[$i]}.err)"
        forget "${rpids[$i]}"
    done
}

LABELS=()
for pol in $POLICIES; do
    name=$(basename "$pol" .lbdpolicy)
    session "$name-torchfree" "$RTPY" "$pol"; LABELS+=("$name-torchfree:torch-free:$pol")
    if [ "$MAIN_COMPARE" = 1 ]; then
        session "$name-main" "$MAIN_PY" "$pol"; LABELS+=("$name-main:main:$pol")
        session "$name-main-torchscript" "$MAIN_PY" "$pol" --backend torchscript
        LABELS+=("$name-main-torchscript:main:$pol")
    fi
done

# --- report -----------------------------------------------------------------------------------------
PLAN="$PLAN" RUNTIME_ARGS="${RUNTIME_ARGS:-}" PLAN_S="${PLAN_S[*]}" \
"$RTPY" - "$OUT" "$RSS_TARGET_MB" "$BYTECODE" "$RTVENV" "$RT_IMPORTS" "$MAIN_IMPORTS" \
    "$PACKAGES" "${SYSIDS[*]}" "${LABELS[@]}" <<'EOF'
import json, os, re, sys
from pathlib import Path

out, target, bytecode = Path(sys.argv[1]), float(sys.argv[2]), sys.argv[3] == "1"
rtvenv, rt_imports, main_imports, packages, sysids = sys.argv[4:9]
rt_imports, main_imports = json.loads(rt_imports), json.loads(main_imports)
sysids = sysids.split()

def status(err: Path) -> dict:
    lines = [ln for ln in err.read_text().splitlines() if ln.startswith("lbdsil runtime ")] if err.exists() else []
    return json.loads(lines[-1].split(": ", 1)[1]) if lines else {}

sessions, ok = [], not rt_imports["torch_loaded"]
for item in sys.argv[9:]:
    label, venv, policy = item.split(":", 2)
    d = out / label
    name = Path(policy).stem
    ref = json.loads((out / f"evaluate-{name}.json").read_text())
    world = json.loads((d / "world.json").read_text()) if (d / "world.json").exists() else {}
    rss, backends, latency, jit, numba = {}, {}, {}, {}, {}
    for s in sysids:
        f = d / f"runtime-{s}.maxrss_kb"
        kb = re.findall(r"^\d+$", f.read_text(), re.M) if f.exists() else []
        rss[s] = round(int(kb[-1]) / 1024, 1) if kb else None
        st = status(d / f"runtime-{s}.err")
        backends[s] = st.get("runtime", {}).get("backend")
        lat = st.get("decision_latency_us", {})
        latency[s] = [lat.get("p50"), lat.get("p99")]
        jit[s], numba[s] = st.get("jit"), st.get("numba_loaded")
    want = {"peak_aoi_s": ref["peak_aoi_s"]["mean"], "mean_aoi_s": ref["mean_aoi_s"]["mean"],
            "dead_uavs": ref["dead_uavs"], "collisions": ref["collisions"]}
    got = {k: world.get(k) for k in want}
    parity = bool(world) and got["peak_aoi_s"] == want["peak_aoi_s"] and got["dead_uavs"] == want["dead_uavs"] \
        and got["collisions"] == want["collisions"] and got["mean_aoi_s"] is not None \
        and abs(got["mean_aoi_s"] - want["mean_aoi_s"]) <= 5e-5 \
        and world.get("slots") == 600 and world.get("lockstep_timeouts") == 0
    # (evaluate prints the mean AoI to 4 decimals; scenarios/paper.toml has 600 slots)
    values = [v for v in rss.values() if v is not None]
    row = {"session": label, "runtime_venv": venv, "policy": policy, "backend": backends, "rss_mb": rss,
           "rss_max_mb": max(values) if values else None, "jit": jit, "numba_loaded": numba,
           "decision_latency_us_p50_p99": latency,
           "within_target": bool(values) and len(values) == len(sysids) and max(values) <= target,
           "world": got | {"slots": world.get("slots"), "lockstep_timeouts": world.get("lockstep_timeouts"),
                           "wall_time_s": round(world["wall_time_s"], 1) if world else None},
           "evaluate": want, "parity": parity}
    sessions.append(row)
    ok = ok and parity
    if venv == "torch-free":
        ok = ok and set(backends.values()) == {"onnxruntime"}

print(json.dumps({"rss_target_mb": target, "bytecode_cache": bytecode, "torch_free_venv": rtvenv, "torch_importable": False,
                  "plan_file": os.environ["PLAN"] == "1", "plan_s": dict(p.split("=") for p in os.environ["PLAN_S"].split()),
                  "runtime_args": os.environ["RUNTIME_ARGS"],
                  "imports": {"torch-free": rt_imports, "main": main_imports},
                  "torch_free_packages": packages.split(), "sessions": sessions,
                  "rss_within_target": all(r["within_target"] for r in sessions if r["runtime_venv"] == "torch-free"),
                  "torch_free_runtimes_loaded_no_numba": all(v is False for r in sessions if r["runtime_venv"] == "torch-free"
                                                             for v in r["numba_loaded"].values()),
                  "ok": ok, "out": str(out)}, indent=1))
sys.exit(0 if ok else 1)
EOF
