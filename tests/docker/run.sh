#!/usr/bin/env bash
# The Docker image, end to end (issue 28): builds it once, runs it as the README's Docker
# section says, and checks it:
#   - base images: made locally by deploy/local-base-images.sh when missing (no registry
#     here; MSG_DOCKER_PULL=1 pulls them instead);
#   - `docker build -t msg-server .`; the image's size and layers (docker history);
#   - a container with the fixture weights mounted read-only, sessions on a named volume, the
#     image's non-root user (uid 10001), HF_HUB_OFFLINE=1, --detector off, a read-only root
#     file system (tmpfs /tmp), port published on 127.0.0.1 only; /ready; HEALTHCHECK healthy;
#   - the curl walk-through (tests/curl/run_all.sh) with every server and CLI run in the image
#     (tests/docker/in-docker.sh), so graph_parity.sh compares the served graph with
#     `msg-server infer` run inside the image;
#   - durability.py: `docker restart` keeps the session (volume); `docker kill -s KILL` with
#     a frame in flight, `docker start`: every acknowledged frame present, in order, none
#     twice; final graph == `msg-server infer` in the image.
# Every container, volume and network it makes carries one label and is removed at exit,
# failed or not. Needs a running docker daemon, python3, curl and ../shared.
#
#   MSG_SHARED_DIR   fixtures and data (default ../shared beside the repository)
#   MSG_DOCKER_IMAGE image tag (default msg-server)
#   MSG_DOCKER_PULL=1  pull missing base images instead of making them locally
#   MSG_DOCKER_SKIP_BUILD=1  test the existing image (no docker build)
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
# Resolved: containers mount it at the same path, so no `..` may stay in it.
SHARED="$(cd "$SHARED_IN" && pwd -P)"
IMAGE="${MSG_DOCKER_IMAGE:-msg-server}"
RUN_ID="msg-docker-$$"
LABEL="msg-server-test=$RUN_ID"
SCRATCH="$(mktemp -d)"
SCRATCH="$(cd "$SCRATCH" && pwd -P)"
FIXTURE="$SHARED/fixtures/reference/41069025"
start=$(date +%s)
passed=0
step() { echo "=== [docker] $* ($(($(date +%s) - start)) s)" >&2; }
fail() {
    echo "FAIL [docker]: $*" >&2
    exit 1
}

cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    if [ "$rc" != 0 ] && [ -n "$(docker ps -aq --filter "label=$LABEL" 2>/dev/null)" ]; then
        for c in $(docker ps -aq --filter "label=$LABEL"); do
            echo "--- $(docker inspect -f '{{.Name}}' "$c") (last 30 log lines) ---" >&2
            docker logs --tail 30 "$c" 2>&1 | sed 's/^/    /' >&2 || true
        done
    fi
    local ids
    ids="$(docker ps -aq --filter "label=$LABEL" 2>/dev/null || true)"
    [ -z "$ids" ] || docker rm -f -v $ids >/dev/null 2>&1 || true
    ids="$(docker volume ls -q --filter "label=$LABEL" 2>/dev/null || true)"
    [ -z "$ids" ] || docker volume rm -f $ids >/dev/null 2>&1 || true
    ids="$(docker network ls -q --filter "label=$LABEL" 2>/dev/null || true)"
    [ -z "$ids" ] || docker network rm $ids >/dev/null 2>&1 || true
    rm -rf "$SCRATCH"
    echo "[docker] cleaned up (containers, volumes, networks labelled $LABEL); $(($(date +%s) - start)) s in all" >&2
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

docker info >/dev/null 2>&1 || fail "no docker daemon (start one: dockerd &)"
free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

step "base images"
missing=()
for base in rust:1-bookworm debian:bookworm-slim; do
    docker image inspect "$base" >/dev/null 2>&1 || missing+=("$base")
done
if [ ${#missing[@]} -gt 0 ]; then
    if [ -n "${MSG_DOCKER_PULL:-}" ]; then
        for base in "${missing[@]}"; do docker pull "$base"; done
    else
        t=$(date +%s)
        bash deploy/local-base-images.sh
        echo "[docker] base images made locally in $(($(date +%s) - t)) s" >&2
    fi
fi

if [ -n "${MSG_DOCKER_SKIP_BUILD:-}" ]; then
    step "docker build skipped (MSG_DOCKER_SKIP_BUILD): testing the existing $IMAGE"
    docker image inspect "$IMAGE" >/dev/null 2>&1 || fail "no image $IMAGE"
else
    step "docker build -t $IMAGE ."
    t=$(date +%s)
    # --force-rm: a failed step leaves no container behind (the legacy builder keeps it).
    docker build --force-rm -t "$IMAGE" . >"$SCRATCH/build.log" 2>&1 || { tail -n 40 "$SCRATCH/build.log" >&2; fail "docker build"; }
    echo "[docker] built in $(($(date +%s) - t)) s ($(grep -c 'Using cache' "$SCRATCH/build.log" || true) steps from the cache)" >&2
fi
size="$(docker image inspect -f '{{.Size}}' "$IMAGE")"
echo "[docker] $IMAGE: $((size / 1000000)) MB; layers:" >&2
docker history --format '{{.Size}}\t{{.CreatedBy}}' "$IMAGE" | cut -c1-150 | sed 's/^/    /' >&2
passed=$((passed + 1))

step "the service as the README runs it"
PORT="$(free_port)"
BASE="http://127.0.0.1:$PORT"
NAME="$RUN_ID-serve"
docker volume create --label "$LABEL" "$RUN_ID-sessions" >/dev/null
docker volume create --label "$LABEL" "$RUN_ID-hf" >/dev/null
docker run -d --name "$NAME" --label "$LABEL" \
    --read-only --tmpfs /tmp \
    -v "$RUN_ID-sessions:/data/sessions" -v "$RUN_ID-hf:/data/hf" \
    -v "$FIXTURE/dinov2-tiny:/weights/dinov2-tiny:ro" -v "$FIXTURE/aomsg-tiny:/weights/aomsg-tiny:ro" \
    -e HF_HUB_OFFLINE=1 -p "127.0.0.1:$PORT:8080" \
    "$IMAGE" serve --dinov2 /weights/dinov2-tiny --aomsg /weights/aomsg-tiny/aomsg-tiny.pth --detector off >/dev/null
t=$(date +%s)
for i in $(seq 600); do
    [ "$(curl -s -o /dev/null -w '%{http_code}' "$BASE/ready")" = 200 ] && break
    [ "$(docker inspect -f '{{.State.Running}}' "$NAME")" = true ] || fail "the container exited before it was ready"
    [ "$i" -lt 600 ] || fail "not ready after 60 s"
    sleep 0.1
done
echo "[docker] ready $(($(date +%s) - t)) s after docker run" >&2
[ "$(docker exec "$NAME" id -u)" = 10001 ] || fail "the server does not run as uid 10001"
if docker exec "$NAME" sh -c 'touch /usr/local/bin/x' 2>/dev/null; then fail "the root file system is writable"; fi
docker exec "$NAME" sh -c 'touch /data/sessions/.w && rm /data/sessions/.w' || fail "the sessions volume is not writable by uid 10001"
[ "$(docker port "$NAME" 8080/tcp)" = "127.0.0.1:$PORT" ] || fail "published on $(docker port "$NAME" 8080/tcp), not loopback only"
echo "[docker] uid 10001, read-only root, sessions volume writable, 127.0.0.1:$PORT only" >&2
passed=$((passed + 1))

step "curl walk-through, servers and CLI in the image (tests/curl/run_all.sh)"
t=$(date +%s)
mkdir -p "$SCRATCH/curl"
MSG_SERVER_BIN="$ROOT/tests/docker/in-docker.sh" MSG_SHARED_DIR="$SHARED" MSG_REQUIRE_SHARED=1 \
    MSG_DOCKER_IMAGE="$IMAGE" MSG_DOCKER_LABEL="$LABEL" MSG_DOCKER_RO="$SHARED" MSG_DOCKER_RW="$SCRATCH/curl" \
    TMPDIR="$SCRATCH/curl" bash tests/curl/run_all.sh || fail "curl walk-through"
echo "[docker] curl walk-through in $(($(date +%s) - t)) s" >&2
passed=$((passed + 1))

step "HEALTHCHECK"
t=$(date +%s)
health=""
for _ in $(seq 120); do
    health="$(docker inspect -f '{{.State.Health.Status}}' "$NAME")"
    [ "$health" = healthy ] && break
    [ "$health" != unhealthy ] || fail "HEALTHCHECK unhealthy: $(docker inspect -f '{{json .State.Health}}' "$NAME")"
    sleep 1
done
[ "$health" = healthy ] || fail "HEALTHCHECK still '$health' after 120 s"
echo "[docker] healthy ($(docker inspect -f '{{.State.StartedAt}}' "$NAME") start; waited $(($(date +%s) - t)) s more)" >&2
passed=$((passed + 1))

step "restart and SIGKILL: the session on its volume (durability.py)"
mkdir -p "$SCRATCH/durability"
python3 tests/docker/durability.py --base "$BASE" --container "$NAME" --shared "$SHARED" --image "$IMAGE" \
    --work "$SCRATCH/durability" --label "$LABEL" ${MSG_DOCKER_SEED:+--seed "$MSG_DOCKER_SEED"} || fail "durability"
passed=$((passed + 1))

step "done"
echo "docker: $passed passed, 0 failed"
