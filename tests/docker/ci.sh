#!/usr/bin/env bash
# The Docker stage of .ci/run (issue 28): a Docker engine from Debian's packages, then the
# image built once and checked as the README runs it (run.sh), nginx's own errors
# (nginx_errors.sh) and the replica stack under kill, partition and down/up (replicas.sh),
# all on the image run.sh built (no second build). Prints each part's time.
#
# Installs docker.io, docker-compose (1.29, Debian's) and debootstrap when missing (needs
# root, as .ci/run's other apt step). Starts dockerd when none answers and stops it at exit
# (only the one it started), so a CI machine is left as it was found. No registry is
# reachable here: run.sh makes the two base images locally (deploy/local-base-images.sh) and
# replicas.sh builds PostgreSQL and nginx from Debian's packages
# (deploy/docker-compose.local.yml). Every container, network and volume those scripts make
# is removed by them, failed or not; the images stay (the engine's data is the machine's).
#
#   MSG_DOCKER_LOG   where dockerd's log goes when this script starts it (default target/dockerd.log)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$ROOT"
start=$(date +%s)
times=()
log() { echo "[docker-ci] $*" >&2; }
timed() { # timed NAME CMD...: runs CMD, records its time
    local name="$1" t rc=0
    shift
    t=$(date +%s)
    log "$name"
    "$@" || rc=$?
    times+=("$(printf '%5ss  %s' $(($(date +%s) - t)) "$name")")
    return "$rc"
}

need=()
command -v dockerd >/dev/null || need+=(docker.io)
command -v docker-compose >/dev/null || docker compose version >/dev/null 2>&1 || need+=(docker-compose)
command -v debootstrap >/dev/null || need+=(debootstrap)
install_tools() {
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
}
[ ${#need[@]} -eq 0 ] || timed "install ${need[*]}" install_tools

started_pid=""
stop_engine() {
    local rc=$?
    trap - EXIT INT TERM
    if [ -n "$started_pid" ]; then
        kill -TERM "$started_pid" 2>/dev/null || true
        for _ in $(seq 60); do kill -0 "$started_pid" 2>/dev/null || break; sleep 0.5; done
        kill -KILL "$started_pid" 2>/dev/null || true
        log "stopped the dockerd it started"
    fi
    [ ${#times[@]} -eq 0 ] || { log "times (total $(($(date +%s) - start)) s):"; printf '%s\n' "${times[@]}" >&2; }
    exit "$rc"
}
trap stop_engine EXIT
trap 'exit 130' INT TERM

if ! docker info >/dev/null 2>&1; then
    engine_log="${MSG_DOCKER_LOG:-$ROOT/target/dockerd.log}"
    mkdir -p "$(dirname "$engine_log")"
    # setsid: the engine does not get the terminal's signals meant for this script.
    setsid dockerd >"$engine_log" 2>&1 &
    started_pid=$!
    for i in $(seq 120); do
        docker info >/dev/null 2>&1 && break
        kill -0 "$started_pid" 2>/dev/null || { tail -n 20 "$engine_log" >&2; log "dockerd exited"; exit 1; }
        [ "$i" -lt 120 ] || { tail -n 20 "$engine_log" >&2; log "dockerd not answering after 60 s"; exit 1; }
        sleep 0.5
    done
    log "started dockerd $(docker version -f '{{.Server.Version}}') (log: ${engine_log#"$ROOT/"})"
fi

timed "image: build and run as the README says (tests/docker/run.sh)" bash tests/docker/run.sh
export MSG_DOCKER_SKIP_BUILD=1
timed "nginx's own errors as JSON (tests/docker/nginx_errors.sh)" bash tests/docker/nginx_errors.sh
timed "replica stack: kill, partition, long uploads, down/up (tests/docker/replicas.sh)" bash tests/docker/replicas.sh
