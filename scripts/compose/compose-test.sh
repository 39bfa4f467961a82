#!/usr/bin/env bash
# make compose-test: the stack as containers, end to end, on a Docker engine (long: builds every image).
#
#  1. an engine: the one DOCKER_HOST (or the default socket) names if it answers; otherwise, as root, a dockerd
#     of its own (own data root, exec root, socket and pid file; no iptables) that it stops at the end;
#  2. Compose v2 (`docker compose`) if present, else v1 (`docker-compose` >= 1.28);
#  3. the base: LABPOUR_BASE_IMAGE if set, else python:3.11-slim (pulled), else a local stand-in
#     (scripts/compose/standin-base.sh);
#  4. builds the images (legacy builder, build network host), prints their sizes, and checks that every Python
#     extension module in each image finds the system libraries it links;
#  5. `compose up -d`, waits until every service is healthy, checks that each runs as a non-root user;
#  6. runs the demo (profile demo) as the calling user, checks its report;
#  7. `compose down` and `up` again: the orchestrator's runs and the gateway's executions are still there;
#  8. tears down: containers, volumes, images (and the stand-in base and engine if it made them);
#     COMPOSE_TEST_KEEP_IMAGES=1 keeps the images (on an engine that outlives the run, for a faster next one).
# Prints the time of each phase. Exit status 0 only if every check passed.
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$PWD
PROJECT=labpour-compose-test
HEALTH_TIMEOUT_S=${HEALTH_TIMEOUT_S:-300}
work=$(mktemp -d /var/tmp/labpour-compose-test.XXXXXX)
engine_pid="" standin_built="" compose_ready=""
declare -a timings=()

log() { printf '[compose-test %s] %s\n' "$(date -u +%H:%M:%S)" "$*"; }
fail() { log "FAILED: $*"; exit 1; }
phase() {  # phase NAME COMMAND...: run it, record its wall time
    local name=$1 start=$SECONDS; shift
    log "$name ..."
    "$@"
    timings+=("$(printf '%-28s %5d s' "$name" $((SECONDS - start)))")
}

teardown() {
    local status=$?
    set +e
    if [[ -n $compose_ready ]]; then
        log "tearing down: containers, volumes, images"
        local rmi=(--rmi all)
        [[ -n ${COMPOSE_TEST_KEEP_IMAGES:-} ]] && rmi=()
        compose --profile demo down -v "${rmi[@]}" --remove-orphans >"$work/down.log" 2>&1 || tail -5 "$work/down.log"
    fi
    [[ -n $standin_built && -z ${COMPOSE_TEST_KEEP_IMAGES:-} ]] && docker image rm -f "$BASE_IMAGE" >/dev/null 2>&1
    if [[ -n $engine_pid ]]; then
        log "stopping the Docker engine it started (pid $engine_pid)"
        kill "$engine_pid" 2>/dev/null
        for _ in $(seq 60); do kill -0 "$engine_pid" 2>/dev/null || break; sleep 1; done
        grep -o " $work/engine/[^ ]*" /proc/mounts | sort -r | xargs -r umount 2>/dev/null  # what it left mounted
    fi
    rm -rf "$work"
    if ((${#timings[@]})); then
        log "times:"; printf '    %s\n' "${timings[@]}"
    fi
    ((status == 0)) && log "all checks passed" || log "compose-test failed (exit $status)"
    exit $status
}
trap teardown EXIT

# ---------------------------------------------------------------- 1. engine
start_engine() {
    [[ $(id -u) == 0 ]] || fail "no Docker engine answers and starting one needs root"
    command -v dockerd >/dev/null || fail "no Docker engine answers and dockerd is not installed"
    mkdir -p "$work/engine"
    export DOCKER_HOST="unix://$work/engine/docker.sock"
    nice -n 5 dockerd --iptables=false --bridge=none --data-root "$work/engine/data" --exec-root "$work/engine/exec" \
        -H "$DOCKER_HOST" -p "$work/engine/docker.pid" >"$work/engine/dockerd.log" 2>&1 &
    engine_pid=$!
    for _ in $(seq 60); do docker info >/dev/null 2>&1 && return 0; sleep 1; done
    tail -20 "$work/engine/dockerd.log"; fail "the Docker engine it started did not answer within 60 s"
}
if docker info >/dev/null 2>&1; then
    log "using the Docker engine at ${DOCKER_HOST:-the default socket}"
else
    phase "start a Docker engine" start_engine
fi
log "engine $(docker version --format '{{.Server.Version}}')"

# ---------------------------------------------------------------- 2. compose
if docker compose version >/dev/null 2>&1; then
    compose_cmd=(docker compose)
elif command -v docker-compose >/dev/null; then
    compose_cmd=(docker-compose)
else
    fail "neither docker compose (v2) nor docker-compose (v1) is installed"
fi
log "compose: $("${compose_cmd[@]}" version | head -1)"
# The override: builds on the host network (an engine without iptables gives build containers no route out) and
# the demo's report into a folder of this run.
cat >"$work/override.yaml" <<EOF
services:
  vision: {build: {network: host}}
  pour-planner: {build: {network: host}}
  robot-gateway: {build: {network: host}}
  orchestrator: {build: {network: host}}
  demo:
    build: {network: host}
    volumes: ["$work/reports:/reports"]
EOF
compose() { nice -n 5 "${compose_cmd[@]}" -p "$PROJECT" -f "$ROOT/compose.yaml" -f "$work/override.yaml" "$@"; }
export DOCKER_BUILDKIT=0 COMPOSE_DOCKER_CLI_BUILD=0  # the legacy builder: no BuildKit on old engines
export COMPOSE_HTTP_TIMEOUT=${COMPOSE_HTTP_TIMEOUT:-300}  # v1 gives up on a busy engine after 60 s

for port in 8000 8001 8002 8003 29999 30001 30002 30003 30004; do
    if (echo >"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then fail "127.0.0.1:$port is in use (make down?)"; fi
done

# ---------------------------------------------------------------- 3. base image
if [[ -n ${LABPOUR_BASE_IMAGE:-} ]]; then
    BASE_IMAGE=$LABPOUR_BASE_IMAGE
elif docker image inspect python:3.11-slim >/dev/null 2>&1 || docker pull -q python:3.11-slim >/dev/null 2>&1; then
    BASE_IMAGE=python:3.11-slim
else
    BASE_IMAGE=labpour/python-standin:3.11-slim
    log "python:3.11-slim cannot be pulled: building a stand-in ($BASE_IMAGE)"
    phase "build the stand-in base" scripts/compose/standin-base.sh "$BASE_IMAGE"
    standin_built=1
fi
export LABPOUR_BASE_IMAGE=$BASE_IMAGE
log "base image $BASE_IMAGE ($(docker image inspect -f '{{.Size}}' "$BASE_IMAGE" | awk '{printf "%.0f MB", $1 / 1e6}'))"

# ---------------------------------------------------------------- 4. images
compose_ready=1
build_images() { compose --profile demo build >"$work/build.log" 2>&1 || { tail -40 "$work/build.log"; return 1; }; }
phase "build the images" build_images
log "image sizes:"
docker image ls --format '{{.Repository}}:{{.Tag}}  {{.Size}}' 'labpour/*' | sort | sed 's/^/    /'

# Each Python extension module, with the libraries it loads (through their own RPATHs), resolves in the image.
check_libraries() {
    local image missing
    for image in labpour/vision:0.1.0 labpour/pour-planner:0.1.0 labpour/robot-gateway:0.1.0 \
                 labpour/orchestrator:0.1.0 labpour/demo:0.1.0; do
        missing=$(docker run --rm --entrypoint sh "$image" -c \
            'find /opt/labpour \( -name "*.cpython-*.so" -o -name "*.abi3.so" \) -type f -exec ldd {} + 2>/dev/null |
             grep "not found" | sort -u')
        [[ -z $missing ]] || fail "$image: shared libraries without their system libraries:"$'\n'"$missing"
    done
}
phase "check shared libraries" check_libraries

# ---------------------------------------------------------------- 5. up, healthy, non-root
SERVICES=(vision pour-planner robot-gateway orchestrator)
container_of() { compose ps -a -q "$1"; }  # -a: an exited container too
wait_healthy() {
    local deadline=$((SECONDS + HEALTH_TIMEOUT_S)) service status
    for service in "${SERVICES[@]}"; do
        while :; do
            status=$(docker inspect -f '{{.State.Status}}/{{.State.Health.Status}}' "$(container_of "$service")" \
                     2>/dev/null || echo missing)
            [[ $status == running/healthy ]] && break
            if ((SECONDS > deadline)) || [[ $status == exited/* || $status == */unhealthy ]]; then
                compose logs --tail 30 "$service"; fail "$service is $status after $HEALTH_TIMEOUT_S s"
            fi
            sleep 2
        done
    done
}
bring_up() { compose up -d >"$work/up.log" 2>&1 || { cat "$work/up.log"; return 1; }; wait_healthy; }
phase "up until healthy" bring_up
running=$(compose ps --services --filter status=running 2>/dev/null || compose ps --services)
[[ $running != *demo* ]] || fail "compose up started the demo"
for service in "${SERVICES[@]}"; do
    uid=$(docker exec "$(container_of "$service")" id -u)
    [[ $uid != 0 ]] || fail "$service runs as root"
    log "$service healthy, runs as uid $uid"
done

# ---------------------------------------------------------------- 6. the demo
demo_uid=${SUDO_UID:-$(id -u)} demo_gid=${SUDO_GID:-$(id -g)}
if [[ $demo_uid == 0 ]]; then demo_uid=1000 demo_gid=1000; fi  # as root: run it as an ordinary user all the same
mkdir -p "$work/reports" && chown "$demo_uid:$demo_gid" "$work/reports"
run_demo() {
    LABPOUR_UID=$demo_uid LABPOUR_GID=$demo_gid compose --profile demo run --rm demo >"$work/demo.log" 2>&1 \
        || { tail -30 "$work/demo.log"; return 1; }
}
phase "run the demo" run_demo
grep -E '^(report:|  [a-z-]+ +finished)' "$work/demo.log" | sed 's/^/    /'
[[ -s $work/reports/index.html ]] || fail "the demo wrote no report"
owner=$(stat -c %u "$work/reports/index.html")
[[ $owner == "$demo_uid" ]] || fail "the report belongs to uid $owner, not to the user who ran the demo ($demo_uid)"
figures=$(find "$work/reports" -name '*.png' | wc -l)
((figures > 0)) || fail "the report has no figures"
grep -q 'finishedSuccessfully' "$work/demo.log" || fail "no workflow of the demo finished successfully"
log "report: index.html and $figures figures, owned by uid $owner"

# ---------------------------------------------------------------- 7. persistence across down / up
runs_now() { curl -fsS 'http://127.0.0.1:8000/runs?limit=500' | python3 -c 'import json,sys; print(" ".join(sorted(r["run_id"] for r in json.load(sys.stdin)["runs"])))'; }
executions_now() { curl -fsS 'http://127.0.0.1:8003/executions?limit=1000' | python3 -c 'import json,sys; print(" ".join(sorted(e["id"] for e in json.load(sys.stdin))))'; }
runs_before=$(runs_now) executions_before=$(executions_now)
[[ -n $runs_before && -n $executions_before ]] || fail "no runs or executions recorded after the demo"
restart() { compose down >"$work/down1.log" 2>&1 && bring_up; }
phase "down, up until healthy" restart
[[ $(runs_now) == "$runs_before" ]] || fail "the orchestrator's runs did not survive down / up"
[[ $(executions_now) == "$executions_before" ]] || fail "the gateway's executions did not survive down / up"
log "after down / up: $(wc -w <<<"$runs_before") runs and $(wc -w <<<"$executions_before") executions still there"
