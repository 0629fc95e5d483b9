#!/usr/bin/env bash
# Validates deploy/k8s/*.yaml against the schemas of a pinned Kubernetes version, offline:
# kubernetes-validate (PyPI, pinned; the schemas ship in its wheel), strict (unknown fields
# are errors). Then checks what schemas cannot: every Secret key, PVC, Service port and
# label selector the manifests refer to exists in them, the store URL's host is a Service
# defined here, images are pulled IfNotPresent, every long-running container has
# readiness and liveness probes and resource requests.
#
#   K8S_VERSION        default 1.33.0
#   MSG_K8S_VENV       where the validator is installed (default target/k8s-validate-env)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$ROOT"
K8S_VERSION="${K8S_VERSION:-1.33.0}"
VALIDATOR="kubernetes-validate==1.37.0"
VENV="${MSG_K8S_VENV:-target/k8s-validate-env}"
start=$(date +%s)

if ! "$VENV/bin/python" -c 'import kubernetes_validate' 2>/dev/null \
    || [ "$("$VENV/bin/python" -c 'import importlib.metadata as m; print(m.version("kubernetes-validate"))')" != "${VALIDATOR#*==}" ]; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet --no-cache-dir --retries 5 "$VALIDATOR"
fi

files=(deploy/k8s/*.yaml)
"$VENV/bin/kubernetes-validate" --strict --kubernetes-version "$K8S_VERSION" "${files[@]}"

"$VENV/bin/python" - "${files[@]}" <<'PY'
import sys
from urllib.parse import urlparse

import yaml

docs = []
for path in sys.argv[1:]:
    for d in yaml.safe_load_all(open(path)):
        if d:
            docs.append((path, d))
kinds = {}
for path, d in docs:
    kinds.setdefault(d["kind"], {})[d["metadata"]["name"]] = d
errors = []


def err(msg):
    errors.append(msg)


secrets = kinds.get("Secret", {})
services = kinds.get("Service", {})
pvcs = kinds.get("PersistentVolumeClaim", {})


def secret_keys(name):
    s = secrets.get(name)
    if s is None:
        return None
    return set((s.get("stringData") or {})) | set((s.get("data") or {}))


for kind in ("Deployment", "StatefulSet"):
    for name, w in kinds.get(kind, {}).items():
        spec = w["spec"]
        labels = spec["template"]["metadata"].get("labels", {})
        sel = spec["selector"]["matchLabels"]
        if any(labels.get(k) != v for k, v in sel.items()):
            err(f"{kind} {name}: selector {sel} does not match its pod labels {labels}")
        if kind == "StatefulSet" and spec.get("serviceName") not in services:
            err(f"StatefulSet {name}: serviceName {spec.get('serviceName')} is no Service here")
        pod = spec["template"]["spec"]
        claims = {t["metadata"]["name"] for t in spec.get("volumeClaimTemplates", [])}
        volumes = {v["name"]: v for v in pod.get("volumes", [])}
        for v in volumes.values():
            claim = (v.get("persistentVolumeClaim") or {}).get("claimName")
            if claim and claim not in pvcs:
                err(f"{kind} {name}: volume {v['name']} claims {claim}, no PersistentVolumeClaim here")
        for c in pod["containers"]:
            where = f"{kind} {name}, container {c['name']}"
            if c.get("imagePullPolicy") != "IfNotPresent":
                err(f"{where}: imagePullPolicy {c.get('imagePullPolicy')!r}, not IfNotPresent")
            for probe in ("readinessProbe", "livenessProbe"):
                if probe not in c:
                    err(f"{where}: no {probe}")
            if not (c.get("resources") or {}).get("requests"):
                err(f"{where}: no resource requests")
            ports = {p.get("name") for p in c.get("ports", [])}
            for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
                port = ((c.get(probe) or {}).get("httpGet") or {}).get("port")
                if isinstance(port, str) and port not in ports:
                    err(f"{where}: {probe} port {port} is not a named container port")
            for m in c.get("volumeMounts", []):
                if m["name"] not in volumes and m["name"] not in claims:
                    err(f"{where}: mounts {m['name']}, no such volume")
            for e in c.get("env", []):
                ref = (e.get("valueFrom") or {}).get("secretKeyRef")
                if ref:
                    keys = secret_keys(ref["name"])
                    if keys is None:
                        err(f"{where}: env {e['name']} from secret {ref['name']}, no such Secret")
                    elif ref["key"] not in keys:
                        err(f"{where}: env {e['name']} from {ref['name']}/{ref['key']}, no such key")
                if e["name"] == "MSG_STORE" and ref:
                    s = secrets.get(ref["name"], {})
                    url = (s.get("stringData") or {}).get(ref["key"], "")
                    host = urlparse(url).hostname
                    if host not in services:
                        err(f"{where}: MSG_STORE's host {host!r} is no Service defined here ({sorted(services)})")
                    else:
                        port = urlparse(url).port or 5432
                        if port not in [p["port"] for p in services[host]["spec"]["ports"]]:
                            err(f"{where}: MSG_STORE's port {port} is not a port of Service {host}")
        # Every Service selects pods of some workload, on a port they name.
for name, s in services.items():
    sel = s["spec"].get("selector", {})
    targets = []
    for kind in ("Deployment", "StatefulSet"):
        for w in kinds.get(kind, {}).values():
            labels = w["spec"]["template"]["metadata"].get("labels", {})
            if sel and all(labels.get(k) == v for k, v in sel.items()):
                targets.append(w)
    if not targets:
        err(f"Service {name}: selector {sel} matches no workload here")
    for p in s["spec"]["ports"]:
        tp = p.get("targetPort", p["port"])
        for w in targets:
            names = {q.get("name") for c in w["spec"]["template"]["spec"]["containers"] for q in c.get("ports", [])}
            nums = {q["containerPort"] for c in w["spec"]["template"]["spec"]["containers"] for q in c.get("ports", [])}
            if (isinstance(tp, str) and tp not in names) or (isinstance(tp, int) and tp not in nums):
                err(f"Service {name}: targetPort {tp} is not a port of {w['metadata']['name']}")
for e in errors:
    print(f"ERROR {e}", file=sys.stderr)
if errors:
    sys.exit(1)
print(f"INFO references: {len(docs)} resources, every secret key, claim, service, port and selector resolves")
PY
echo "[k8s] $((${#files[@]})) files valid against Kubernetes $K8S_VERSION ($VALIDATOR, strict) in $(($(date +%s) - start)) s"
echo "k8s: 1 passed, 0 failed"
