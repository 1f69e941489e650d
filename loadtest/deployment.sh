#!/usr/bin/env bash
# The load test against the multi-process deployment (issue 20 item 6): R preprocess replicas,
# one magnetic localizer and one fusion service, each its own process on loopback, fusion
# balancing its sessions' preprocessing streams over the R replicas (`--preprocess-addr` as a
# comma-separated list, services/fusion/src/balance.rs); then `capsule-loadtest --server`
# against fusion, accounting for every service process's CPU and memory (`--watch-pid`).
#
#   cargo build --release -p capsule-loadtest -p capsule-fusion-service \
#       -p capsule-preprocess-service -p capsule-magloc-service --bins
#   loadtest/deployment.sh --replicas 1 -- --sessions 1,2,3,4 --seconds 10 --warmup 2 --clip-seconds 3
#   loadtest/deployment.sh --replicas 2 -- --sessions 1,2,3,4 --seconds 10 --warmup 2 --clip-seconds 3
#
# Everything after `--` goes to capsule-loadtest. Options before it:
#   --replicas R        preprocess replicas (default 1)
#   --magloc-replicas M magnetic localizer replicas (default 1)
#   --bin DIR           where the release binaries are (default target/release)
#   --models DIR        fusion's model registry (default models)
#   --base-port P       fusion listens on P, magloc on P+10.., preprocess on P+20.. (default 51051)
#   --fusion-arg ARG    one more argument for capsule-fusion (repeatable)
#   --preprocess-arg ARG one more argument for each capsule-preprocess (repeatable)
# Fusion answers every frame (`--estimate-every-frame`), as the in-process load test does, and
# records every session into a temporary data directory removed at the end. Only loopback
# addresses are used. The services are stopped with SIGTERM when the test ends (or fails).
set -euo pipefail
# The services read these from the environment; the script sets every address itself.
unset CAPSULE_GRPC_ADDR CAPSULE_METRICS_ADDR FUSION_PREPROCESS_ADDR FUSION_MAGLOC_ADDR FUSION_HTTP_ADDR FUSION_FOXGLOVE_ADDR

replicas=1
magloc_replicas=1
bin=target/release
models=models
base=51051
fusion_extra=()
preprocess_extra=()
while [ $# -gt 0 ]; do
    case "$1" in
        --replicas) replicas="$2"; shift 2 ;;
        --magloc-replicas) magloc_replicas="$2"; shift 2 ;;
        --bin) bin="$2"; shift 2 ;;
        --models) models="$2"; shift 2 ;;
        --base-port) base="$2"; shift 2 ;;
        --fusion-arg) fusion_extra+=("$2"); shift 2 ;;
        --preprocess-arg) preprocess_extra+=("$2"); shift 2 ;;
        --) shift; break ;;
        -h|--help) sed -n '2,24p' "$0"; exit 0 ;;
        *) echo "deployment.sh: unknown option $1 (loadtest options go after --)" >&2; exit 2 ;;
    esac
done
for n in "$replicas" "$magloc_replicas"; do
    if ! [[ "$n" =~ ^[1-9]$ ]]; then
        echo "deployment.sh: replicas must be 1-9, got $n" >&2
        exit 2
    fi
done
for b in capsule-fusion capsule-preprocess capsule-magloc capsule-loadtest; do
    if [ ! -x "$bin/$b" ]; then
        echo "deployment.sh: $bin/$b is missing: build it first (see the top of this script)" >&2
        exit 2
    fi
done

work=$(mktemp -d "${TMPDIR:-/tmp}/capsule-deployment.XXXXXX")
pids=()
names=()
stop_all() {
    for pid in ${pids[@]+"${pids[@]}"}; do kill -TERM "$pid" 2>/dev/null || true; done
    # SIGKILL what has not stopped within 20 s.
    for _ in $(seq 200); do
        alive=0
        for pid in ${pids[@]+"${pids[@]}"}; do kill -0 "$pid" 2>/dev/null && alive=1; done
        [ $alive = 0 ] && break
        sleep 0.1
    done
    for pid in ${pids[@]+"${pids[@]}"}; do kill -KILL "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; done
    rm -rf "$work"
}
trap stop_all EXIT

wait_port() { # port, name, pid: until the process listens there (15 s)
    for _ in $(seq 150); do
        if ! kill -0 "$3" 2>/dev/null; then
            echo "deployment.sh: $2 exited at start; its log:" >&2
            cat "$work/$2.log" >&2
            exit 1
        fi
        if (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; then return 0; fi
        sleep 0.1
    done
    echo "deployment.sh: $2 did not listen on 127.0.0.1:$1 within 15 s; its log:" >&2
    cat "$work/$2.log" >&2
    exit 1
}

start() { # name, port, command...
    local name="$1" port="$2"
    shift 2
    if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
        echo "deployment.sh: 127.0.0.1:$port is already in use (choose another --base-port)" >&2
        exit 1
    fi
    "$@" >"$work/$name.log" 2>&1 &
    pids+=("$!")
    names+=("$name=$!")
    wait_port "$port" "$name" "$!"
}

preprocess_addrs=()
for i in $(seq 0 $((replicas - 1))); do
    port=$((base + 20 + i))
    start "preprocess$i" "$port" "$bin/capsule-preprocess" --grpc-addr "127.0.0.1:$port" \
        --metrics-addr "127.0.0.1:$((base + 40 + i))" ${preprocess_extra[@]+"${preprocess_extra[@]}"}
    preprocess_addrs+=("http://127.0.0.1:$port")
done
magloc_addrs=()
for i in $(seq 0 $((magloc_replicas - 1))); do
    port=$((base + 10 + i))
    start "magloc$i" "$port" "$bin/capsule-magloc" --grpc-addr "127.0.0.1:$port"
    magloc_addrs+=("http://127.0.0.1:$port")
done
join() { local IFS=,; echo "$*"; }
mkdir -p "$work/data"
start fusion "$base" "$bin/capsule-fusion" --grpc-addr "127.0.0.1:$base" \
    --preprocess-addr "$(join "${preprocess_addrs[@]}")" --magloc-addr "$(join "${magloc_addrs[@]}")" \
    --models-dir "$models" --models-poll-ms 0 --data-dir "$work/data" --estimate-every-frame \
    ${fusion_extra[@]+"${fusion_extra[@]}"}

watch=()
for n in "${names[@]}"; do watch+=(--watch-pid "$n"); done
echo "deployment: $replicas preprocess, $magloc_replicas magloc, 1 fusion (${names[*]})"
status=0
"$bin/capsule-loadtest" --server "http://127.0.0.1:$base" "${watch[@]}" "$@" || status=$?
# How fusion's balancer spread the sessions: each replica's own counters.
for i in $(seq 0 $((replicas - 1))); do
    counts=$(curl -s "http://127.0.0.1:$((base + 40 + i))/metrics" |
        grep -E '^[a-z_]*(process_streams_total|frames_total|keyframes_total) ' | tr '\n' ' ' || true)
    echo "preprocess$i: $counts"
done
exit $status
