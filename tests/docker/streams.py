#!/usr/bin/env python3
"""Long uploads through the replica stack (tests/docker/replicas.sh): 50 real frames, each
padded with 1 MiB in a private PNG chunk that decoders skip, about 70 MB in all (over nginx's
64 MiB client_max_body_size; each line far under the server's --max-body-bytes).

1. NDJSON /stream straight to a replica (docker exec curl on its loopback): all 50 answered
   and stored: the server takes the upload.
2. NDJSON /stream through nginx: nginx does not refuse it (no 413: /stream has no body limit
   there). What comes back is reported: nginx's HTTP proxy stops passing the request body on
   once it has passed the server's answer header to the client (ngx_http_upstream.c,
   ngx_http_upstream_send_request_handler: `u->header_sent && !preserve_output`), and the
   server answers a stream at once, so only the first few KB reach the server and it ends the
   upload with a --body-timeout error line. Not fixable in nginx's configuration.
3. The same frames over the WebSocket (/ws) through nginx: an upgraded connection is passed
   both ways, so every frame is answered and stored. /ws is served by a session's owner only,
   and nginx hashes /ws on the session id, so sessions are created until one is owned by the
   replica its id hashes to (each refusal is reported).
4. A 70 MB POST /frames through nginx: nginx's own 413, in the service's JSON shape.
"""

import argparse
import base64
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from typing import Any, Union

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from msg_docker import http, log

TAG = "streams"
N = 50


def padded_frames(data: str) -> list[str]:
    with open(os.path.join(data, "41069025_frames", "lowres_wide", "41069025_589.877.png"), "rb") as f:
        png = f.read()
    pad = os.urandom(1 << 20)
    chunk = (
        struct.pack(">I", len(pad))
        + b"prVt"
        + pad
        + struct.pack(">I", zlib.crc32(b"prVt" + pad) & 0xFFFFFFFF)
    )
    end = png.rindex(b"IEND") - 4
    image = base64.b64encode(png[:end] + chunk + png[end:]).decode()
    return [
        json.dumps({"frame_id": f"pad-{i:03d}", "image_base64": image, "detections": []}) for i in range(N)
    ]


def new_session(base: str) -> str:
    status, body, _ = http("POST", f"{base}/v1/sessions", {"box_source": "ground_truth"})
    assert status == 201, (status, body)
    sid: str = body["id"]
    return sid


def places(base: str, sid: str) -> int:
    status, body, _ = http("GET", f"{base}/v1/sessions/{sid}", timeout=30)
    assert status == 200, (status, body)
    n: int = body["counts"]["places"]
    return n


def answered(out: str) -> tuple[list[Any], list[Any]]:
    lines = [json.loads(line) for line in out.splitlines() if line.strip()]
    ok = [x for x in lines if "error" not in x]
    errors = [x for x in lines if "error" in x]
    return ok, errors


def ws_stream(
    base: str, sid: str, messages: list[str], seconds: float = 300
) -> tuple[str, Union[str, list[Any]]]:
    """Sends each message as a WebSocket text frame (a sender thread), reads the answers;
    returns (handshake status line, answers), or (status line, body) when the upgrade is refused."""
    host, port = base.split("//")[1].split(":")
    s = socket.create_connection((host, int(port)), timeout=30)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        (
            f"GET /v1/sessions/{sid}/ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        got = s.recv(4096)
        if not got:
            break
        head += got
    status_line = head.split(b"\r\n", 1)[0].decode()
    if " 101 " not in status_line + " ":
        s.close()
        return status_line, head.split(b"\r\n\r\n", 1)[-1].decode(errors="replace")
    rest = head.split(b"\r\n\r\n", 1)[1]

    def send_all() -> None:
        for m in messages:
            payload = m.encode()
            mask = os.urandom(4)
            n = len(payload)
            hdr = bytes([0x81]) + (
                bytes([0x80 | n])
                if n < 126
                else bytes([0x80 | 126]) + struct.pack(">H", n)
                if n < 65536
                else bytes([0x80 | 127]) + struct.pack(">Q", n)
            )
            # XOR in large blocks (a per-byte loop over 70 MB would take minutes).
            whole = (mask * (n // 4 + 1))[:n]
            masked = (int.from_bytes(payload, "big") ^ int.from_bytes(whole, "big")).to_bytes(n, "big")
            s.sendall(hdr + mask + masked)

    sender = threading.Thread(target=send_all, daemon=True)
    sender.start()
    buf = bytearray(rest)
    answers: list[Any] = []
    deadline = time.time() + seconds

    def need(k: int) -> None:
        while len(buf) < k:
            assert time.time() < deadline, "WebSocket answers stopped"
            got = s.recv(1 << 16)
            if not got:
                raise ConnectionError("the WebSocket closed")
            buf.extend(got)

    while len(answers) < len(messages):
        need(2)
        op, ln = buf[0] & 0x0F, buf[1] & 0x7F
        off = 2
        if ln == 126:
            need(4)
            ln, off = struct.unpack(">H", bytes(buf[2:4]))[0], 4
        elif ln == 127:
            need(10)
            ln, off = struct.unpack(">Q", bytes(buf[2:10]))[0], 10
        need(off + ln)
        payload = bytes(buf[off : off + ln])
        del buf[: off + ln]
        if op == 0x1:
            answers.append(json.loads(payload))
        elif op == 0x8:
            break
    sender.join(30)
    s.close()
    return status_line, answers


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--base", required=True)
    p.add_argument("--replica", required=True, help="a replica container (for the direct upload)")
    p.add_argument("--data", required=True, help="the fixture video's folder")
    p.add_argument("--work", required=True)
    args = p.parse_args()
    base = args.base
    lines = padded_frames(args.data)
    path = os.path.join(args.work, "stream.ndjson")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    size = os.path.getsize(path)
    mb = size / 1e6
    report: dict[str, Any] = {"upload_mb": round(mb, 1)}

    # 1. Straight to a replica: the server takes the whole upload.
    sid = new_session(base)
    t = time.time()
    with open(path, "rb") as body:
        out = subprocess.run(
            [
                "docker",
                "exec",
                "-i",
                args.replica,
                "curl",
                "-sN",
                "-T",
                "-",
                "-X",
                "POST",
                "-H",
                "Expect:",
                "-H",
                "Content-Type: application/x-ndjson",
                "--max-time",
                "300",
                f"http://127.0.0.1:8080/v1/sessions/{sid}/stream",
            ],
            stdin=body,
            capture_output=True,
            text=True,
            timeout=320,
        ).stdout
    ok, errors = answered(out)
    assert len(ok) == N and not errors, f"direct /stream: {len(ok)} answered, errors {errors[:1]}"
    assert places(base, sid) == N
    report["direct_stream"] = f"{N} of {N} frames answered and stored in {time.time() - t:.1f} s"
    log(TAG, f"ok: /stream of {mb:.0f} MB straight to a replica: {report['direct_stream']}")

    # 2. Through nginx: not refused (no 413); what arrives is reported.
    sid = new_session(base)
    t = time.time()
    with open(path, "rb") as body:
        r = subprocess.run(
            [
                "curl",
                "-sN",
                "-T",
                "-",
                "-X",
                "POST",
                "-H",
                "Expect:",
                "-H",
                "Content-Type: application/x-ndjson",
                "--max-time",
                "120",
                "-o",
                "-",
                "-w",
                "\n%{http_code}",
                f"{base}/v1/sessions/{sid}/stream",
            ],
            stdin=body,
            capture_output=True,
            text=True,
            timeout=140,
        )
    out, _, code = r.stdout.rpartition("\n")
    assert code == "200", f"/stream through nginx: status {code} {out[:300]}"
    ok, errors = answered(out)
    stored = places(base, sid)
    report["nginx_stream"] = {
        "status": code,
        "answered": len(ok),
        "stored": stored,
        "error": errors[0]["error"] if errors else None,
        "seconds": round(time.time() - t, 1),
    }
    if len(ok) == N:
        log(TAG, f"ok: /stream of {mb:.0f} MB through nginx: all {N} answered")
    else:
        log(
            TAG,
            f"KNOWN LIMIT: /stream of {mb:.0f} MB through nginx: status {code} (not 413), "
            f"{len(ok)} of {N} answered, {stored} stored, then "
            f"{errors[0]['error'] if errors else 'nothing'!r} after {time.time() - t:.0f} s: nginx "
            f"stops passing the upload on once the server's answer has begun (half-duplex HTTP proxy)",
        )

    # 3. WebSocket through nginx: full duplex.
    refused = 0
    for _ in range(12):
        sid = new_session(base)
        t = time.time()
        status, got = ws_stream(base, sid, lines)
        if " 101 " in status + " ":
            break
        assert "session_owned_elsewhere" in str(got), (status, got)
        refused += 1
    else:
        raise AssertionError("12 sessions in a row were not served over /ws through nginx")
    assert isinstance(got, list), got  # upgraded: the answers
    errors = [a for a in got if "error" in a]
    assert len(got) == N and not errors, f"/ws through nginx: {len(got)} answered, errors {errors[:1]}"
    assert places(base, sid) == N
    report["nginx_ws"] = {
        "answered": len(got),
        "seconds": round(time.time() - t, 1),
        "sessions_refused_first": refused,
    }
    log(
        TAG,
        f"ok: the same {mb:.0f} MB over /ws through nginx: {N} of {N} answered and stored in "
        f"{time.time() - t:.1f} s ({refused} session(s) first answered 503 session_owned_elsewhere: "
        "/ws is served by the owner only)",
    )

    # 4. A 70 MB request body elsewhere: nginx's 413 as JSON.
    r = subprocess.run(
        [
            "curl",
            "-s",
            "-D",
            "-",
            "-o",
            os.path.join(args.work, "413.json"),
            "-X",
            "POST",
            "-H",
            "Content-Type: application/json",
            "--data-binary",
            f"@{path}",
            f"{base}/v1/sessions/x/frames",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    head = r.stdout.replace("\r", "").lower()
    with open(os.path.join(args.work, "413.json")) as f:
        doc = json.load(f)
    assert head.startswith("http/1.1 413"), head[:200]
    assert "content-type: application/json" in head, head
    assert doc["error_type"] == "payload_too_large" and doc["error"], doc
    report["nginx_413"] = doc
    log(TAG, f"ok: a {mb:.0f} MB POST /frames through nginx: 413 {json.dumps(doc)}")
    print(json.dumps(report), flush=True)


if __name__ == "__main__":
    main()
