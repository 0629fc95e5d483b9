#!/usr/bin/env bash
# nginx's own error answers with deploy/nginx/msg-server.conf, unchanged: 502 (the replicas
# refuse connections), 504 (they cannot be reached in time) and 413 (a body over
# client_max_body_size) answer {"error": ..., "error_type": ...} as application/json, as the
# service's errors do; 502/504 carry Retry-After. Two nginx containers (the compose file's
# image: nginx:1.27, or msg-local/nginx:1.22 from deploy/docker-compose.local.yml) on an
# internal network of their own, whose upstream names replica-1/replica-2 point at a
# container with nothing listening (502) or at an unused address of that network (504);
# requests come from a container on the same network (the msg-server image, for its curl).
# Nothing leaves that network. Everything made is labelled and removed at exit.
#
#   MSG_NGINX_IMAGE   nginx image (default: nginx:1.27 if present, else msg-local/nginx:1.22)
#   MSG_DOCKER_IMAGE  client image with curl (default msg-server)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$ROOT"
CLIENT_IMAGE="${MSG_DOCKER_IMAGE:-msg-server}"
if [ -n "${MSG_NGINX_IMAGE:-}" ]; then
    NGINX_IMAGE="$MSG_NGINX_IMAGE"
elif docker image inspect nginx:1.27 >/dev/null 2>&1; then
    NGINX_IMAGE=nginx:1.27
else
    NGINX_IMAGE=msg-local/nginx:1.22
    docker image inspect "$NGINX_IMAGE" >/dev/null 2>&1 || docker build -q -t "$NGINX_IMAGE" deploy/local/nginx >/dev/null
fi
RUN_ID="msg-nginx-$$"
WORK="$(mktemp -d)"
LABEL="msg-server-test=$RUN_ID"
start=$(date +%s)
fail() {
    echo "FAIL [nginx]: $*" >&2
    exit 1
}
cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    local ids
    if [ "$rc" != 0 ]; then
        for c in $(docker ps -aq --filter "label=$LABEL" 2>/dev/null); do
            echo "--- $(docker inspect -f '{{.Name}}' "$c") ---" >&2
            docker logs --tail 20 "$c" 2>&1 | sed 's/^/    /' >&2 || true
        done
    fi
    ids="$(docker ps -aq --filter "label=$LABEL" 2>/dev/null || true)"
    [ -z "$ids" ] || docker rm -f -v $ids >/dev/null 2>&1 || true
    ids="$(docker network ls -q --filter "label=$LABEL" 2>/dev/null || true)"
    [ -z "$ids" ] || docker network rm $ids >/dev/null 2>&1 || true
    rm -rf "$WORK"
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

NET="$RUN_ID-net"
docker network create --internal --label "$LABEL" "$NET" >/dev/null
# The client, and the address with nothing listening on 8080.
CLIENT="$RUN_ID-client"
docker run -d --name "$CLIENT" --label "$LABEL" --network "$NET" --read-only --tmpfs /tmp \
    --entrypoint sleep "$CLIENT_IMAGE" 300 >/dev/null
ip_of() { docker inspect -f "{{(index .NetworkSettings.Networks \"$NET\").IPAddress}}" "$1"; }
REFUSING="$(ip_of "$CLIENT")"
SUBNET="$(docker network inspect -f '{{(index .IPAM.Config 0).Subnet}}' "$NET")"
# Two addresses of that network no container has (it holds three): connecting to either
# times out (no ARP answer) rather than being refused.
unused() { python3 -c 'import ipaddress, sys; print(ipaddress.ip_network(sys.argv[1])[int(sys.argv[2])])' "$SUBNET" "$1"; }
nginx_to() { # nginx_to NAME ADDRESS1 ADDRESS2: nginx whose replica-1 and replica-2 are there
    docker run -d --name "$1" --label "$LABEL" --network "$NET" \
        --add-host "replica-1:$2" --add-host "replica-2:$3" \
        -v "$ROOT/deploy/nginx/msg-server.conf:/etc/nginx/conf.d/default.conf:ro" "$NGINX_IMAGE" >/dev/null
}
nginx_to "$RUN_ID-refused" "$REFUSING" "$REFUSING"
nginx_to "$RUN_ID-timeout" "$(unused 250)" "$(unused 251)"
# Listening (port 8080 = 1F90 in /proc/net/tcp), checked without a request: a request would
# meet the upstreams and mark them failed for fail_timeout.
for n in refused timeout; do
    for i in $(seq 100); do
        docker exec "$RUN_ID-$n" grep -q ':1F90 ' /proc/net/tcp 2>/dev/null && break
        [ "$i" -lt 100 ] || fail "nginx $n did not listen"
        sleep 0.1
    done
done

# check NAME STATUS ERROR_TYPE CURL_ARGS...: the answer's status, JSON body and content type.
check() {
    local name="$1" want="$2" type="$3"
    shift 3
    local status
    status="$(docker exec "$CLIENT" curl -s -D /tmp/headers -o /tmp/body -w '%{http_code}' --max-time 30 "$@")" || true
    docker exec "$CLIENT" cat /tmp/headers >"$WORK/headers" 2>/dev/null || true
    docker exec "$CLIENT" cat /tmp/body >"$WORK/body" 2>/dev/null || true
    python3 - "$status" "$want" "$type" "$name" "$WORK/headers" "$WORK/body" <<'PY' \
        || fail "$name: status $status, headers $(tr '\r\n' '  ' <"$WORK/headers"), body $(head -c 500 "$WORK/body")"
import json, sys
status, want, etype, name, hpath, bpath = sys.argv[1:7]
lines = open(hpath).read().replace("\r", "").split("\n")
headers = {l.split(":", 1)[0].lower(): l.split(":", 1)[1].strip() for l in lines[1:] if ":" in l}
doc = json.load(open(bpath))
assert status == want, f"status {status}, wanted {want}"
assert headers.get("content-type", "").startswith("application/json"), headers
assert doc["error_type"] == etype and isinstance(doc["error"], str) and doc["error"], doc
if want in ("502", "504"):
    assert headers.get("retry-after") == "1", headers
print(f"[nginx] ok: {name}: {status} {headers['content-type']} {json.dumps(doc)}", file=sys.stderr)
PY
}
t0=$(date +%s%N)
check "replicas unreachable" 504 gateway_timeout "http://$RUN_ID-timeout:8080/v1/sessions/abc/graph"
echo "[nginx] the 504 came $((($(date +%s%N) - t0) / 1000000)) ms after the request (proxy_connect_timeout 2s, 2 tries)" >&2
check "replicas refuse connections" 502 bad_gateway -X POST "http://$RUN_ID-refused:8080/v1/sessions/abc/frames" \
    -H 'Content-Type: application/json' -d '{"frames": []}'
docker exec "$CLIENT" sh -c 'head -c 70000000 /dev/zero > /tmp/big'
check "a 70 MB body" 413 payload_too_large -X POST "http://$RUN_ID-refused:8080/v1/sessions/abc/frames" \
    -H 'Content-Type: application/json' --data-binary @/tmp/big
echo "[nginx] $NGINX_IMAGE, $(($(date +%s) - start)) s"
echo "nginx: 3 passed, 0 failed"
