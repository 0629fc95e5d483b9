"""HTTP and process helpers shared by the Python test drivers (tests/crash, tests/load, bench/soak.py):
standard library only, so CI needs nothing from PyPI for them."""

import base64
import contextlib
import hashlib
import json
import os
import socket
import struct
import subprocess
import threading
import time
import urllib.error
import urllib.request
from typing import Any, Optional


def http(method: str, url: str, body: Any = None, timeout: float = 120) -> tuple[int, Any]:
    """(status, parsed JSON body or None) of one JSON request; HTTP errors are returned, not raised."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def free_port() -> int:
    """A loopback port that was free a moment ago."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port: int = s.getsockname()[1]
    s.close()
    return port


def rss_mb(pid: int) -> float:
    """Resident set size of a process, in MiB (0 when unreadable)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def wait_ready(base: str, proc: subprocess.Popen[Any], seconds: float = 180) -> None:
    """Waits until GET base/ready answers 200; raises if the process exits or time runs out."""
    deadline = time.time() + seconds
    while True:
        if proc.poll() is not None:
            raise SystemExit(f"server exited with {proc.returncode}")
        try:
            if http("GET", base + "/ready", timeout=2)[0] == 200:
                return
        except OSError:
            pass
        if time.time() > deadline:
            raise SystemExit(f"server at {base} not ready after {seconds} s")
        time.sleep(0.2)


def open_fds(pid: int) -> int:
    """Number of open file descriptors of a process (entries of /proc/<pid>/fd; 0 when unreadable)."""
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0


def _ws_mask(data: bytes, key: bytes) -> bytes:
    """`data` XOR the repeated 4-byte `key` (RFC 6455 masking), at C speed via big integers."""
    n = len(data)
    if n == 0:
        return b""
    k = (key * (n // 4 + 1))[:n]
    return (int.from_bytes(data, "little") ^ int.from_bytes(k, "little")).to_bytes(n, "little")


class WebSocketError(Exception):
    """The upgrade was refused (`status`, `body`) or the peer broke the protocol."""

    def __init__(self, message: str, status: Optional[int] = None, body: bytes = b"") -> None:
        super().__init__(message)
        self.status = status
        self.body = body


class WebSocket:
    """A minimal RFC 6455 client (standard library only): the opening handshake (checks the
    101 and Sec-WebSocket-Accept), masked text / close / pong frames out, and frames in with
    fragmented messages reassembled and pings answered. `send_text` may be called from one
    thread while another calls `recv`.

        ws = WebSocket("127.0.0.1", port, f"/v1/sessions/{sid}/ws")
        ws.send_text(json.dumps(frame))
        opcode, payload = ws.recv()   # (1, b"...") a text message; (8, b"...") the peer closed
        ws.close()
    """

    GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"

    def __init__(
        self,
        host: str,
        port: int,
        path: str,
        timeout: float = 120,
        headers: Optional[dict[str, str]] = None,
    ) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self._buf = bytearray()
        self._send_lock = threading.Lock()
        self.closed = False
        key = base64.b64encode(os.urandom(16)).decode()
        extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())
        self.sock.sendall(
            (
                f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n{extra}\r\n"
            ).encode()
        )
        head = self._read_until(b"\r\n\r\n").decode("latin-1")
        status_line, *lines = head.split("\r\n")
        self.status = int(status_line.split()[1])
        self.headers = {
            k.strip().lower(): v.strip() for k, v in (line.split(":", 1) for line in lines if ":" in line)
        }
        if self.status != 101:
            body = bytes(self._buf)
            n = int(self.headers.get("content-length", "0") or 0)
            try:
                while len(body) < n:
                    chunk = self.sock.recv(65536)
                    if not chunk:
                        break
                    body += chunk
            except OSError:
                pass
            self.sock.close()
            raise WebSocketError(f"upgrade refused: {self.status}", self.status, body)
        expect = base64.b64encode(hashlib.sha1((key + self.GUID).encode()).digest()).decode()
        if self.headers.get("sec-websocket-accept") != expect:
            self.sock.close()
            raise WebSocketError("bad Sec-WebSocket-Accept", self.status)

    def _read_until(self, marker: bytes) -> bytes:
        while marker not in self._buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise EOFError("connection closed during the handshake")
            self._buf += chunk
        i = self._buf.index(marker) + len(marker)
        out = bytes(self._buf[:i])
        del self._buf[:i]
        return out

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(max(65536, n - len(self._buf)))
            if not chunk:
                raise EOFError("connection closed")
            self._buf += chunk
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def send_frame(self, opcode: int, payload: bytes = b"", fin: bool = True) -> None:
        """One masked frame (opcode 1 text, 2 binary, 8 close, 9 ping, 10 pong)."""
        n = len(payload)
        b0 = (0x80 if fin else 0) | opcode
        if n < 126:
            head = struct.pack("!BB", b0, 0x80 | n)
        elif n < 1 << 16:
            head = struct.pack("!BBH", b0, 0x80 | 126, n)
        else:
            head = struct.pack("!BBQ", b0, 0x80 | 127, n)
        key = os.urandom(4)
        with self._send_lock:
            self.sock.sendall(head + key + _ws_mask(payload, key))

    def send_text(self, text: str) -> None:
        self.send_frame(0x1, text.encode())

    def recv(self) -> tuple[int, bytes]:
        """The next message: (opcode, payload) with opcode 1 (text), 2 (binary) or 8 (close:
        payload is the status code and reason). Pings are answered with pongs; pongs skipped.
        Raises EOFError when the connection ends without a close frame."""
        op: Optional[int] = None
        parts: list[bytes] = []
        while True:
            b0, b1 = self._read(2)
            fin, opcode, n = b0 & 0x80, b0 & 0x0F, b1 & 0x7F
            if n == 126:
                n = struct.unpack("!H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack("!Q", self._read(8))[0]
            key = self._read(4) if b1 & 0x80 else None
            data = self._read(n)
            if key:
                data = _ws_mask(data, key)
            if opcode == 0x9:
                self.send_frame(0xA, data)
            elif opcode == 0xA:
                continue
            elif opcode == 0x8:
                return 0x8, data
            elif opcode in (0x1, 0x2):
                op, parts = opcode, [data]
            elif opcode == 0x0 and op is not None:
                parts.append(data)
            else:
                raise WebSocketError(f"unexpected frame opcode {opcode}")
            if fin and op is not None and opcode in (0x0, 0x1, 0x2):
                return op, b"".join(parts)

    def close(self, code: int = 1000, wait: bool = True) -> None:
        """Sends a close frame, waits (when `wait`) for the peer's, and closes the socket."""
        if self.closed:
            return
        self.closed = True
        try:
            self.send_frame(0x8, struct.pack("!H", code))
            while wait:
                if self.recv()[0] == 0x8:
                    break
        except (OSError, EOFError, WebSocketError):
            pass
        finally:
            self.abort()

    def abort(self) -> None:
        """Closes the socket at once (a thread blocked in `recv` wakes with an error)."""
        self.closed = True
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()
