#!/usr/bin/env bash
# `msg-server` for the curl tests (MSG_SERVER_BIN / MSG_SERVE_BIN), run in the image instead:
#
#   in-docker.sh serve --host H --port P --dinov2 DIR --aomsg FILE --data-dir X [flags...]
#     runs the service as README's Docker section does: `docker run` in the foreground,
#     port H:P published to the container's 8080, the model folders (and a --detector DIR)
#     mounted read-only under /weights, sessions on a fresh named volume instead of X (removed
#     when the server stops), read-only root file system with a tmpfs /tmp and HF cache, the
#     image's non-root user. SIGTERM/SIGINT stop the container gracefully (SIGTERM to
#     msg-server, as `docker stop` does) and the script exits with the server's status.
#   in-docker.sh COMMAND ARGS...   (infer, detect, eval, ...)
#     `docker run --rm` of the image with no network, the caller's uid (so what it writes
#     belongs to the caller), the paths in MSG_DOCKER_RO (read-only) and MSG_DOCKER_RW
#     (colon-separated) mounted at the same paths, so arguments need no rewriting.
#
#   MSG_DOCKER_IMAGE   image (default msg-server)
#   MSG_DOCKER_LABEL   label put on every container and volume made (default msg-server-test=1),
#                      so a caller's cleanup can remove them all
set -euo pipefail

IMAGE="${MSG_DOCKER_IMAGE:-msg-server}"
LABEL="${MSG_DOCKER_LABEL:-msg-server-test=1}"

same_path_mounts() { # prints -v flags for MSG_DOCKER_RO (ro) and MSG_DOCKER_RW
    local dir
    local IFS=:
    for dir in ${MSG_DOCKER_RO:-}; do [ -n "$dir" ] && printf -- '-v\n%s:%s:ro\n' "$dir" "$dir"; done
    for dir in ${MSG_DOCKER_RW:-}; do [ -n "$dir" ] && printf -- '-v\n%s:%s\n' "$dir" "$dir"; done
    return 0
}

if [ "${1:-}" != serve ]; then
    mapfile -t mounts < <(same_path_mounts)
    exec docker run --rm --label "$LABEL" --network none --read-only --tmpfs /tmp \
        --user "$(id -u):$(id -g)" -e HF_HUB_OFFLINE=1 -e RUST_LOG="${RUST_LOG:-warn}" \
        "${mounts[@]}" "$IMAGE" "$@"
fi
shift

host=127.0.0.1
port=""
args=()
mounts=()
# weights ARG: a host folder or file is mounted read-only under /weights and wpath is set to
# its path there; anything else (a hub id, `off`) is kept as it is.
weights() {
    local p="$1" dir name
    wpath="$p"
    if [ -d "$p" ]; then
        dir="$(cd "$p" && pwd)"
        name="$(basename "$dir")"
        mounts+=(-v "$dir:/weights/$name:ro")
        wpath="/weights/$name"
    elif [ -f "$p" ]; then
        dir="$(cd "$(dirname "$p")" && pwd)"
        name="$(basename "$dir")"
        mounts+=(-v "$dir:/weights/$name:ro")
        wpath="/weights/$name/$(basename "$p")"
    fi
}
while [ $# -gt 0 ]; do
    case "$1" in
        --host) host="$2"; shift 2 ;;
        --port) port="$2"; shift 2 ;;
        # Sessions go to the named volume mounted at the image's MSG_DATA_DIR.
        --data-dir) shift 2 ;;
        --dinov2 | --aomsg | --detector)
            weights "$2"
            args+=("$1" "$wpath")
            shift 2
            ;;
        *) args+=("$1"); shift ;;
    esac
done
[ -n "$port" ] || { echo "in-docker.sh: serve needs --port" >&2; exit 2; }
# Only loopback is published, whatever --host says.
case "$host" in 127.* | localhost) ;; *) host=127.0.0.1 ;; esac

name="msg-test-serve-$port-$$"
volume="$name-sessions"
docker volume create --label "$LABEL" "$volume" >/dev/null
child=""
stop() {
    # As `docker stop`: SIGTERM to msg-server; the foreground `docker run` then returns.
    docker kill -s TERM "$name" >/dev/null 2>&1 || true
}
trap stop TERM INT
docker run --rm --name "$name" --label "$LABEL" \
    --read-only --tmpfs /tmp --tmpfs /data/hf:uid=10001,gid=10001 \
    -v "$volume:/data/sessions" "${mounts[@]}" \
    -e HF_HUB_OFFLINE=1 -e MSG_DETECTOR="${MSG_DETECTOR:-off}" \
    -p "$host:$port:8080" \
    "$IMAGE" serve "${args[@]}" &
child=$!
rc=0
wait "$child" || rc=$?
# A trapped signal ends the first wait early: wait for docker run itself to return.
if kill -0 "$child" 2>/dev/null; then
    rc=0
    wait "$child" || rc=$?
fi
# --rm removes the container as docker run returns; the volume goes once it is free.
for _ in $(seq 50); do
    docker volume rm "$volume" >/dev/null 2>&1 && break
    sleep 0.2
done
exit "$rc"
