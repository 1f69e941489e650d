#!/usr/bin/env bash
# Container smoke test of the capsule cluster, on one machine, loopback only.
#
#   deploy/smoke.sh [--binary PATH] [--mode dev|prod|both] [--seconds S]
#
# 1. Builds the image from deploy/Dockerfile with a prebuilt binary (BINARY=prebuilt) on the
#    base BASE (default capsule-base:bookworm, made by deploy/base-image.sh when missing).
# 2. For each mode, renders that Kubernetes overlay (deploy/k8s/overlays/dev: plaintext;
#    prod: TLS, mutual TLS to preprocess/magloc, bearer tokens) and starts the four services as
#    four containers, each with its Deployment's environment, user, read-only root filesystem,
#    dropped capabilities, no-new-privileges, CPU and memory limits and volumes (Secrets from a
#    scratch directory, made here with `capsule certs` and `capsule token new`), every
#    address moved to a 127.0.0.1 port (`docker run --network host`; nothing else is reached).
# 3. Checks the probes the manifests give (gRPC health, or TCP and HTTP in prod), gRPC health
#    over TLS in prod, streams a simulated session through fusion with the host's
#    `capsule stream --realtime`, checks the returned trajectory and every service's
#    Prometheus metrics, samples `docker stats`, then stops each container with `docker stop`
#    (SIGTERM) and checks it exited 0 within the grace period.
# Prints every check; exits non-zero at the first failure (containers removed either way).
#
# Needs: a docker daemon (`dockerd --bridge=none`), python3 (grpcio-health-checking and PyYAML
# are installed into a virtualenv from PyPI the first time), curl, `kubectl kustomize` or
# `kustomize`, and the `capsule` binary built for Debian bookworm (glibc 2.36):
#   cargo build --release --locked -p capsule-cli
# Environment: CAPSULE_BIN (the binary; default target/release/capsule), BASE, IMAGE
# (default capsule:smoke), SMOKE_PORT (first of 8 loopback ports, default 51050),
# CAPSULE_DEPLOY_VENV (the virtualenv, as deploy/k8s/check.sh).
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/.." && pwd)
bin=${CAPSULE_BIN:-$root/target/release/capsule}
base=${BASE:-capsule-base:bookworm}
image=${IMAGE:-capsule:smoke}
mode=both
seconds=20
port0=${SMOKE_PORT:-51050}
while [ $# -gt 0 ]; do
    case $1 in
        --binary) bin=$2; shift 2 ;;
        --mode) mode=$2; shift 2 ;;
        --seconds) seconds=$2; shift 2 ;;
        -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
        *) echo "smoke: unknown argument $1" >&2; exit 2 ;;
    esac
done
case $mode in dev) modes=(dev) ;; prod) modes=(prod) ;; both) modes=(dev prod) ;; *) echo "smoke: --mode dev|prod|both" >&2; exit 2 ;; esac

t0=$EPOCHREALTIME
since() { awk -v a="$1" -v b="$EPOCHREALTIME" -v f="${2:-%.1f}" 'BEGIN { printf f, b - a }'; }
say() { printf '[%6ss] %s\n' "$(since "$t0")" "$*"; }
ok() { say "ok   $*"; }
fail() { say "FAIL $*"; exit 1; }

services=(preprocess magloc fusion trainer)
started=()
work=$(mktemp -d /tmp/capsule-smoke.XXXXXX)
cleanup() {
    local status=$?
    for c in "${started[@]}"; do
        "${docker[@]}" rm -f "$c" >/dev/null 2>&1 || true
    done
    rm -rf "$work" "$here/prebuilt"
    say "load average $(cut -d' ' -f1-3 /proc/loadavg)"
    [ $status = 0 ] && say "smoke test passed" || say "smoke test FAILED (status $status)"
}
trap cleanup EXIT

# ---- tools ------------------------------------------------------------------------------------
command -v curl >/dev/null || fail "curl is missing"
[ -x "$bin" ] || fail "no capsule binary at $bin (cargo build --release --locked -p capsule-cli, or --binary)"
if command -v kubectl >/dev/null 2>&1 && kubectl kustomize --help >/dev/null 2>&1; then
    render=(kubectl kustomize)
elif command -v kustomize >/dev/null 2>&1; then
    render=(kustomize build)
else
    fail "neither kubectl kustomize nor kustomize is available to render the overlays"
fi
py=python3
if ! "$py" -c 'import grpc, grpc_health.v1, yaml' 2>/dev/null; then
    venv=${CAPSULE_DEPLOY_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/capsule-deploy-venv}
    if ! "$venv/bin/python" -c 'import grpc, grpc_health.v1, yaml' 2>/dev/null; then
        say "installing grpcio-health-checking and PyYAML into $venv"
        [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
        "$venv/bin/python" -m pip install --quiet --disable-pip-version-check 'grpcio-health-checking>=1.60' 'PyYAML>=6'
    fi
    py=$venv/bin/python
fi
# A docker CLI that builds with BuildKit (which builds only the stages the target needs): the
# buildx plugin, else the classic CLI's own BuildKit client (docker 18.09-22.x), e.g. Debian's
# docker.io at /usr/bin/docker when another CLI without buildx comes first on PATH.
docker=() build=()
for d in docker /usr/bin/docker; do
    command -v "$d" >/dev/null 2>&1 || continue
    if "$d" buildx version >/dev/null 2>&1; then
        docker=("$d") build=("$d" buildx build --load); break
    fi
    probe=$(mktemp -d "$work/probe.XXXX")
    printf 'FROM scratch\nCOPY f /f\n' >"$probe/Dockerfile" && : >"$probe/f"
    if DOCKER_BUILDKIT=1 "$d" build -q -t capsule-smoke-probe "$probe" >/dev/null 2>&1; then
        "$d" rmi capsule-smoke-probe >/dev/null 2>&1 || true
        docker=("$d") build=(env DOCKER_BUILDKIT=1 "$d" build); break
    fi
done
[ ${#docker[@]} -gt 0 ] || fail "no docker CLI that builds with BuildKit (and a running daemon: dockerd --bridge=none)"
say "host: $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg)"
ok "docker: ${build[*]} (daemon $("${docker[@]}" version --format '{{.Server.Version}}'))"

# ---- image ------------------------------------------------------------------------------------
if ! "${docker[@]}" image inspect "$base" >/dev/null 2>&1; then
    [ "$base" = capsule-base:bookworm ] || fail "base image $base is missing"
    say "no $base: building it (deploy/base-image.sh)"
    "$here/base-image.sh" "$base"
fi
install -D -m 0755 "$bin" "$here/prebuilt/capsule"
s=$EPOCHREALTIME
"${build[@]}" --network none -f "$here/Dockerfile" --build-arg BINARY=prebuilt --build-arg "BASE=$base" \
    -t "$image" "$root" >"$work/build.log" 2>&1 || { tail -30 "$work/build.log"; fail "docker build"; }
rm -rf "$here/prebuilt"
size=$("${docker[@]}" image inspect --format '{{.Size}}' "$image")
ok "image $image built on $base in $(since "$s") s, $((size / 1024 / 1024)) MiB"
user=$("${docker[@]}" image inspect --format '{{.Config.User}}' "$image")
[ "$user" = 10001:10001 ] || fail "image user is '$user', not 10001:10001"
version=$("${docker[@]}" run --rm --pull never --network none --entrypoint /usr/local/bin/capsule "$image" --version)
ids=$("${docker[@]}" run --rm --pull never --network none --entrypoint /usr/bin/id "$image")
case $ids in "uid=10001(capsule) gid=10001(capsule)"*) ;; *) fail "the image runs as: $ids" ;; esac
ok "image runs as $ids; $version"

# ---- a session to stream ----------------------------------------------------------------------
session=$work/session.mcap
s=$EPOCHREALTIME
# The latency benchmark's session (BENCHMARKS.md "Fusion service"): stomach 2, camera 1,
# trajectory 3, which moves enough for keyframes every few frames.
"$bin" simulate --seconds "$seconds" --stomach 2 --camera 1 --trajectory 3 --seed 7 --out "$session" >"$work/simulate.log" 2>&1 \
    || { cat "$work/simulate.log"; fail "capsule simulate"; }
ok "simulated a ${seconds} s session ($(du -h "$session" | cut -f1)) in $(since "$s") s"

# Loopback ports: gRPC and metrics of each service.
ports=$work/ports
i=0
for svc in "${services[@]}"; do
    echo "capsule-$svc $((port0 + i)) $((port0 + 4 + i))" >>"$ports"
    i=$((i + 1))
done
grpc_port() { awk -v n="capsule-$1" '$1 == n {print $2}' "$ports"; }
metrics_port() { awk -v n="capsule-$1" '$1 == n {print $3}' "$ports"; }
scrape() { curl -fsS --max-time 5 "http://127.0.0.1:$(metrics_port "$1")/metrics"; }
metric() { # metric SVC NAME [LABELS]: the sample's value (first match), empty if absent
    local body; body=$(scrape "$1") || return 0
    awk -v n="$2" -v l="${3:-}" '$1 == n || (l != "" && index($1, n "{") == 1 && index($1, l) > 0) {print $2; exit}' <<<"$body"
}

# ---- Secrets, as the prod overlay mounts them -------------------------------------------------
make_secrets() {
    local dir=$work/secrets
    "$bin" certs --out "$work/certs" --host localhost --host 127.0.0.1 >"$work/certs.log" 2>&1
    mkdir -p "$dir"/{capsule-tls,capsule-fusion-client-tls,capsule-auth-tokens,capsule-fusion-downstream-token}
    cp "$work/certs/server.pem" "$dir/capsule-tls/tls.crt"
    cp "$work/certs/server.key" "$dir/capsule-tls/tls.key"
    cp "$work/certs/ca.pem" "$dir/capsule-tls/ca.crt"
    cp "$work/certs/client.pem" "$dir/capsule-fusion-client-tls/tls.crt"
    cp "$work/certs/client.key" "$dir/capsule-fusion-client-tls/tls.key"
    "$bin" token new --identity smoke-client --scopes stream,read --out "$work/client.token" \
        --append-to "$dir/capsule-auth-tokens/tokens" >"$work/token.log" 2>&1
    "$bin" token new --identity capsule-fusion --scopes stream --out "$dir/capsule-fusion-downstream-token/token" \
        --append-to "$dir/capsule-auth-tokens/tokens" >>"$work/token.log" 2>&1
    # Like a Secret volume with defaultMode 0440 and the pods' fsGroup: root:10001, group-read.
    chown -R 0:10001 "$dir"
    find "$dir" -type d -exec chmod 0750 {} +
    find "$dir" -type f -exec chmod 0440 {} +
}

# ---- one mode ---------------------------------------------------------------------------------
run_mode() {
    local env=$1
    local rendered=$work/$env.yaml scheme=http tls=()
    say "== $env: deploy/k8s/overlays/$env"
    "${render[@]}" "$here/k8s/overlays/$env" >"$rendered"
    if [ "$env" = prod ]; then
        [ -d "$work/secrets" ] || make_secrets
        scheme=https
        tls=(--ca "$work/certs/ca.pem")
    fi

    for svc in "${services[@]}"; do
        local name=capsule-smoke-$env-$svc args
        mapfile -t args < <("$py" "$here/smoke.py" docker-args --rendered "$rendered" --deployment "capsule-$svc" \
            --ports "$ports" --secrets "$work/secrets")
        "${docker[@]}" rm -f "$name" >/dev/null 2>&1 || true
        "${docker[@]}" run --detach --pull never --network host --name "$name" "${args[@]}" \
            --env CAPSULE_SHUTDOWN_GRACE_MS=5000 "$image" "$svc" >/dev/null \
            || fail "docker run $svc"
        started+=("$name")
        say "started $name: gRPC 127.0.0.1:$(grpc_port "$svc"), metrics 127.0.0.1:$(metrics_port "$svc") ($(printf '%s ' "${args[@]}" | grep -o -e '--user=[^ ]*' -e '--read-only' -e '--cpus=[^ ]*' -e '--memory=[^ ]*' -e '--cap-drop=[^ ]*' | tr '\n' ' '))"
    done

    # The probes the overlay gives each Deployment, as a kubelet would run them (30 s to pass).
    for svc in "${services[@]}"; do
        local kind how a b
        while read -r kind how a b; do
            case $how in
                grpc)
                    "$py" "$here/smoke.py" health --addr "127.0.0.1:$(grpc_port "$svc")" --service "$a" --wait 30 >"$work/h" \
                        || fail "$svc $kind probe: gRPC health '${a:-<server>}': $(cat "$work/h")"
                    ok "$svc $kind probe: gRPC health '${a:-<server>}' $(cat "$work/h")" ;;
                tcp)
                    local port; [ "$a" = grpc ] && port=$(grpc_port "$svc") || port=$(metrics_port "$svc")
                    local n=0
                    until (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; do
                        n=$((n + 1)); [ $n -lt 150 ] || fail "$svc $kind probe: TCP 127.0.0.1:$port"; sleep 0.2
                    done
                    ok "$svc $kind probe: TCP connect 127.0.0.1:$port" ;;
                http)
                    local port; [ "$a" = metrics ] && port=$(metrics_port "$svc") || port=$(grpc_port "$svc")
                    curl -fsS --retry 30 --retry-delay 1 --retry-connrefused --max-time 5 -o /dev/null "http://127.0.0.1:$port$b" \
                        || fail "$svc $kind probe: HTTP GET 127.0.0.1:$port$b"
                    ok "$svc $kind probe: HTTP GET 127.0.0.1:$port$b 200" ;;
            esac
        done < <("$py" "$here/smoke.py" probes --rendered "$rendered" --deployment "capsule-$svc")
    done
    if [ "$env" = prod ]; then
        # What the probes cannot ask over TLS: each service's own health, with the CA (and
        # fusion's client certificate where mutual TLS is required).
        local svc health_name
        for svc in "${services[@]}"; do
            case $svc in
                preprocess) health_name=capsule.v1.Preprocess ;;
                magloc) health_name=capsule.v1.MagneticLocalizer ;;
                fusion) health_name=capsule.v1.Fusion ;;
                trainer) health_name=capsule.v1.Trainer ;;
            esac
            local client=()
            case $svc in preprocess|magloc)
                client=(--cert "$work/certs/client.pem" --key "$work/certs/client.key") ;;
            esac
            "$py" "$here/smoke.py" health --addr "127.0.0.1:$(grpc_port "$svc")" --service "$health_name" \
                --ca "$work/certs/ca.pem" "${client[@]}" --wait 30 >"$work/h" \
                || fail "$svc gRPC health over TLS: $(cat "$work/h")"
            ok "$svc gRPC health '$health_name' over TLS${client:+ (mutual)}: $(cat "$work/h")"
        done
        if "$py" "$here/smoke.py" health --addr "127.0.0.1:$(grpc_port preprocess)" --ca "$work/certs/ca.pem" >"$work/h" 2>&1; then
            fail "preprocess answered a client without a certificate"
        fi
        ok "preprocess refuses a client without a certificate ($(tail -n 1 "$work/h"))"
        if "$bin" stream --server "https://127.0.0.1:$(grpc_port fusion)" --ca "$work/certs/ca.pem" \
            --idle-timeout 10 "$session" >"$work/notoken.log" 2>&1; then
            fail "fusion streamed a session without a token"
        fi
        grep -q 'Unauthenticated' "$work/notoken.log" || { cat "$work/notoken.log"; fail "a session without a token failed, but not as Unauthenticated"; }
        ok "fusion refuses a session without a token ($(grep -o 'ended with Unauthenticated' "$work/notoken.log" | head -n 1))"
        tls+=(--token-file "$work/client.token")
    fi

    # The session, at its own pace, sampling each container's CPU and memory meanwhile.
    local stats=$work/$env.stats
    (
        end=$(( $(date +%s) + seconds + 30 ))
        while [ "$(date +%s)" -lt $end ]; do
            "${docker[@]}" stats --no-stream --format '{{.Name}} {{.CPUPerc}} {{.MemUsage}}' \
                "${started[@]: -4}" >>"$stats" 2>/dev/null || true
        done
    ) &
    local sampler=$!
    local s; s=$EPOCHREALTIME
    "$bin" stream --server "$scheme://127.0.0.1:$(grpc_port fusion)" "${tls[@]}" --realtime \
        --out "$work/$env.tum" "$session" >"$work/$env.stream.log" 2>&1 \
        || { kill "$sampler" 2>/dev/null; cat "$work/$env.stream.log"; fail "capsule stream"; }
    kill "$sampler" 2>/dev/null || true
    wait "$sampler" 2>/dev/null || true
    local poses; poses=$(grep -vc '^#' "$work/$env.tum" || true)
    [ "$poses" -gt 0 ] || fail "capsule stream returned no pose"
    # Fused poses need both the magnetic fits and the VO (run by preprocess) to reach fusion.
    local fused; fused=$(sed -n 's/.*received [0-9]* poses (\([0-9]*\) fused.*/\1/p' "$work/$env.stream.log")
    [ "${fused:-0}" -gt 0 ] || fail "no fused pose in the answer"
    ok "streamed the ${seconds} s session through fusion ($scheme) in $(since "$s") s: $poses poses, $fused fused"
    sed 's/^/       | /' "$work/$env.stream.log"

    # Metrics: what each service counted of that session.
    local v
    v=$(metric fusion fusion_sessions_total); [ "${v:-0}" -ge 1 ] 2>/dev/null || fail "fusion_sessions_total is '$v'"
    ok "fusion metrics: fusion_sessions_total $v"
    v=$(metric fusion fusion_sessions_ended_total 'outcome="ok"'); [ "${v:-0}" -ge 1 ] 2>/dev/null || fail "fusion_sessions_ended_total{outcome=ok} is '$v'"
    ok "fusion metrics: fusion_sessions_ended_total{outcome=\"ok\"} $v"
    v=$(metric fusion fusion_sessions_active); [ "$v" = 0 ] || fail "fusion_sessions_active (the autoscaler's metric) is '$v' after the session"
    ok "fusion metrics: fusion_sessions_active $v (the fusion autoscaler's metric)"
    v=$(metric fusion fusion_frames_total); [ "${v:-0}" -ge 1 ] 2>/dev/null || fail "fusion_frames_total is '$v'"
    ok "fusion metrics: fusion_frames_total $v"
    v=$(metric preprocess preprocess_frames_total); [ "${v:-0}" -ge 1 ] 2>/dev/null || fail "preprocess_frames_total is '$v'"
    ok "preprocess metrics: preprocess_frames_total $v"
    v=$(metric magloc magloc_samples_total); [ "${v:-0}" -ge 1 ] 2>/dev/null || fail "magloc_samples_total is '$v'"
    ok "magloc metrics: magloc_samples_total $v"
    scrape trainer >"$work/trainer.metrics" || fail "the trainer's /metrics does not answer"
    grep -q '^# TYPE trainer_' "$work/trainer.metrics" || fail "the trainer's /metrics has no trainer_ metric"
    ok "trainer metrics: /metrics answers with trainer_ metrics"

    # CPU and memory of each container while the session ran (docker stats samples).
    for svc in "${services[@]}"; do
        awk -v n="capsule-smoke-$env-$svc" '$1 == n {
                cpu = $2; sub("%", "", cpu); c += cpu; k++; if (cpu > cmax) cmax = cpu
                mem = $3; unit = mem; gsub("[0-9.]", "", unit); sub("[A-Za-z]+$", "", mem)
                m = mem * (unit == "GiB" ? 1024 : unit == "KiB" ? 1 / 1024 : unit == "B" ? 1 / 1048576 : 1)
                if (m > mmax) mmax = m }
            END { if (k) printf "%s: %d samples, CPU mean %.0f%% max %.0f%% of a core, memory max %.1f MiB\n", n, k, c / k, cmax, mmax }' "$stats" \
            | while read -r line; do say "     $line"; done
    done

    # SIGTERM (docker stop), fusion first; each must exit 0 well within its grace period.
    for svc in fusion preprocess magloc trainer; do
        local name=capsule-smoke-$env-$svc s code oom
        s=$EPOCHREALTIME
        "${docker[@]}" stop -t 20 "$name" >/dev/null
        local took; took=$(since "$s" %.2f)
        code=$("${docker[@]}" inspect --format '{{.State.ExitCode}}' "$name")
        oom=$("${docker[@]}" inspect --format '{{.State.OOMKilled}}' "$name")
        [ "$code" = 0 ] && [ "$oom" = false ] || { "${docker[@]}" logs --tail 20 "$name"; fail "$svc exited $code (OOM killed: $oom) after SIGTERM"; }
        "${docker[@]}" logs "$name" 2>&1 | grep -q "shutting down" || fail "$svc did not log its graceful shutdown"
        ok "$svc stopped by SIGTERM in $took s, exit code 0 (logged 'shutting down')"
        "${docker[@]}" rm "$name" >/dev/null
    done
    started=()
}

for m in "${modes[@]}"; do
    run_mode "$m"
done
