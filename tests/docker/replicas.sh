#!/usr/bin/env bash
# The replica stack of deploy/docker-compose.yml (PostgreSQL, two replicas, nginx), under
# failure, with docker compose (v2 `docker compose`, or Debian's docker-compose 1.29):
#   - replicas.py: frames from several clients through nginx; `docker kill -s KILL` of a
#     session's owner (the other replica takes over); `docker network disconnect` of an owner
#     with frames flowing (fencing: the cut-off owner acknowledges nothing, its queued writes
#     never land; the other takes over; `docker network connect` and it rejoins). Every
#     acknowledged frame once and in order, graphs == `msg-server infer` in the image;
#     takeover times and answer counts printed;
#   - streams.py: a 70 MB NDJSON /stream upload (over nginx's client_max_body_size, each line
#     far under --max-body-bytes) is taken whole straight by a replica and not refused by
#     nginx (what nginx's half-duplex proxy lets through is reported); the same frames over
#     /ws through nginx are all answered; a 70 MB POST /frames is nginx's 413 as JSON
#     (tests/docker/nginx_errors.sh covers 502 and 504);
#   - `docker compose down` then `up`: every session back from PostgreSQL, graphs unchanged.
# Where the official postgres/nginx images are absent and MSG_DOCKER_PULL is unset, the stack
# runs with deploy/docker-compose.local.yml (both built from Debian's packages). The msg-server
# image is built first when missing (docker build -t msg-server .). nginx is published on
# 127.0.0.1 only; everything made is removed at exit (docker compose down -v).
#
#   MSG_SHARED_DIR     fixtures and data (default ../shared beside the repository)
#   MSG_DOCKER_IMAGE   must stay msg-server (the compose file's image)
#   MSG_DOCKER_PULL=1  use (pull) the official images instead of building local ones
#   REPLICA_CLIENTS, REPLICA_FRAMES   clients at once and frames each (default 3 x 30)
#   MSG_DOCKER_LOGS=DIR  keep the stack's logs (compose logs) and the report there
set -euo pipefail
# The Python helpers import tests/docker/msg_docker.py: no __pycache__ in the tree.
export PYTHONDONTWRITEBYTECODE=1
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$ROOT"
SHARED_IN="${MSG_SHARED_DIR:-$ROOT/../shared}"
if [ ! -d "$SHARED_IN/fixtures" ]; then
    [ -z "${MSG_REQUIRE_SHARED:-}" ] || { echo "FAIL: MSG_REQUIRE_SHARED is set but $SHARED_IN has no fixtures/" >&2; exit 1; }
    echo "skipping: needs the shared fixtures and data at $SHARED_IN" >&2
    exit 0
fi
SHARED="$(cd "$SHARED_IN" && pwd -P)"
IMAGE=msg-server
PROJECT="msg-replicas-$$"
LABEL="msg-server-test=$PROJECT"
SCRATCH="$(mktemp -d)"
SCRATCH="$(cd "$SCRATCH" && pwd -P)"
start=$(date +%s)
passed=0
step() { echo "=== [replicas] $* ($(($(date +%s) - start)) s)" >&2; }
fail() {
    echo "FAIL [replicas]: $*" >&2
    exit 1
}

docker info >/dev/null 2>&1 || fail "no docker daemon (start one: dockerd &)"
if docker compose version >/dev/null 2>&1; then
    COMPOSE=(docker compose)
elif command -v docker-compose >/dev/null; then
    COMPOSE=(docker-compose)
else
    fail "needs docker compose (v2) or docker-compose (apt-get install docker-compose)"
fi
files=(-f deploy/docker-compose.yml)
if [ -z "${MSG_DOCKER_PULL:-}" ] && ! { docker image inspect postgres:16 >/dev/null 2>&1 && docker image inspect nginx:1.27 >/dev/null 2>&1; }; then
    files+=(-f deploy/docker-compose.local.yml)
fi
files+=(-f tests/docker/compose.test.yml)
PORT="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
BASE="http://127.0.0.1:$PORT"
export MSG_PUBLISH="127.0.0.1:$PORT" MSG_TEST_FIXTURE="$SHARED/fixtures/reference/41069025"
compose() { "${COMPOSE[@]}" -p "$PROJECT" "${files[@]}" "$@"; }

cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    if [ -n "${MSG_DOCKER_LOGS:-}" ]; then
        mkdir -p "$MSG_DOCKER_LOGS"
        compose logs --no-color >"$MSG_DOCKER_LOGS/compose.log" 2>&1 || true
        cp "$SCRATCH"/*.json "$MSG_DOCKER_LOGS/" 2>/dev/null || true
    fi
    if [ "$rc" != 0 ]; then
        compose logs --no-color --tail 40 2>&1 | grep -v ' INFO msg_server::engine::worker: batch ' >&2 || true
    fi
    compose down -v --remove-orphans -t 10 >/dev/null 2>&1 || true
    local ids
    for kind in "ps -aq" "volume ls -q" "network ls -q"; do
        for filter in "label=com.docker.compose.project=$PROJECT" "label=$LABEL"; do
            # shellcheck disable=SC2086
            ids="$(docker $kind --filter "$filter" 2>/dev/null || true)"
            [ -z "$ids" ] || case "$kind" in
                ps*) docker rm -f -v $ids >/dev/null 2>&1 || true ;;
                volume*) docker volume rm -f $ids >/dev/null 2>&1 || true ;;
                network*) docker network rm $ids >/dev/null 2>&1 || true ;;
            esac
        done
    done
    rm -rf "$SCRATCH"
    echo "[replicas] cleaned up (compose project $PROJECT); $(($(date +%s) - start)) s in all" >&2
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

step "images"
if ! docker image inspect "$IMAGE" >/dev/null 2>&1; then
    docker image inspect rust:1-bookworm >/dev/null 2>&1 && docker image inspect debian:bookworm-slim >/dev/null 2>&1 \
        || [ -n "${MSG_DOCKER_PULL:-}" ] || bash deploy/local-base-images.sh
    docker build -t "$IMAGE" . >"$SCRATCH/build.log" 2>&1 || { tail -n 40 "$SCRATCH/build.log" >&2; fail "docker build"; }
fi
if [[ " ${files[*]} " == *docker-compose.local.yml* ]]; then
    docker image inspect debian:bookworm-slim >/dev/null 2>&1 || bash deploy/local-base-images.sh
    echo "[replicas] PostgreSQL and nginx from Debian's packages (deploy/docker-compose.local.yml)" >&2
fi

wait_up() { # every service running, the replicas healthy (/ready), nginx answering /ready
    local c i
    for svc in replica-1 replica-2; do
        c="$(compose ps -q "$svc")"
        [ -n "$c" ] || fail "no $svc container"
        for i in $(seq 240); do
            [ "$(docker inspect -f '{{.State.Health.Status}}' "$c")" = healthy ] && break
            [ "$i" -lt 240 ] || fail "$svc not healthy after 120 s"
            sleep 0.5
        done
    done
    for i in $(seq 200); do
        [ "$(curl -s -o /dev/null -w '%{http_code}' "$BASE/ready")" = 200 ] && break
        [ "$i" -lt 200 ] || fail "nginx at $BASE does not answer /ready"
        sleep 0.1
    done
}

step "docker compose up (${files[*]})"
t=$(date +%s)
compose up -d >"$SCRATCH/up.log" 2>&1 || { tail -n 40 "$SCRATCH/up.log" >&2; fail "compose up"; }
wait_up
echo "[replicas] stack up and ready in $(($(date +%s) - t)) s; nginx on $BASE" >&2
R1="$(compose ps -q replica-1)"
R2="$(compose ps -q replica-2)"
NET="$(docker inspect -f '{{range $k, $v := .NetworkSettings.Networks}}{{$k}} {{end}}' "$R1" | awk '{ print $1 }')"
[ "$(docker port "$(compose ps -q nginx)" 8080/tcp)" = "127.0.0.1:$PORT" ] || fail "nginx is not published on 127.0.0.1 only"

step "kill and partition with frames flowing (replicas.py)"
t=$(date +%s)
mkdir -p "$SCRATCH/py"
python3 tests/docker/replicas.py --base "$BASE" --replica-1 "$R1" --replica-2 "$R2" --network "$NET" \
    --postgres "$(compose ps -q postgres)" \
    --shared "$SHARED" --image "$IMAGE" --work "$SCRATCH/py" --label "$LABEL" \
    --clients "${REPLICA_CLIENTS:-3}" --frames "${REPLICA_FRAMES:-30}" --save "$SCRATCH/graphs.json" \
    >"$SCRATCH/report.json" || fail "replicas.py"
echo "[replicas] report: $(cat "$SCRATCH/report.json")" >&2
echo "[replicas] kill + partition in $(($(date +%s) - t)) s" >&2
passed=$((passed + 2))

step "long uploads through nginx: /stream, /ws, and a body over client_max_body_size (streams.py)"
t=$(date +%s)
python3 tests/docker/streams.py --base "$BASE" --replica "$R1" --data "$SHARED/data/arkitscenes-minival/41069025" \
    --work "$SCRATCH" >"$SCRATCH/streams.json" || fail "streams.py"
echo "[replicas] streams: $(cat "$SCRATCH/streams.json")" >&2
echo "[replicas] long uploads in $(($(date +%s) - t)) s" >&2
passed=$((passed + 1))

step "docker compose down, then up: the sessions from PostgreSQL"
t=$(date +%s)
[ -z "${MSG_DOCKER_LOGS:-}" ] || { mkdir -p "$MSG_DOCKER_LOGS"; compose logs --no-color >"$MSG_DOCKER_LOGS/compose-before-down.log" 2>&1 || true; }
compose down -t 30 >"$SCRATCH/down.log" 2>&1 || { cat "$SCRATCH/down.log" >&2; fail "compose down"; }
[ -z "$(docker ps -aq --filter "label=com.docker.compose.project=$PROJECT")" ] || fail "containers left after down"
compose up -d >"$SCRATCH/up2.log" 2>&1 || { tail -n 40 "$SCRATCH/up2.log" >&2; fail "compose up (again)"; }
wait_up
python3 - "$BASE" "$SCRATCH/graphs.json" <<'PY' || fail "sessions after down/up"
import json, os, sys
sys.path.insert(0, os.path.join("tests", "docker"))
from msg_docker import graph
base, saved = sys.argv[1], json.load(open(sys.argv[2]))
for sid, before in saved.items():
    after, places = graph(base, sid)
    assert after == before, f"session {sid} differs after down/up"
print(f"[replicas] ok: all {len(saved)} sessions back from PostgreSQL with the same graphs", file=sys.stderr)
PY
echo "[replicas] down + up + check in $(($(date +%s) - t)) s" >&2
passed=$((passed + 1))

step "done"
echo "replicas: $passed passed, 0 failed"
