"""HTTP and process helpers shared by the Python test drivers (tests/crash, tests/load):
standard library only, so CI needs nothing from PyPI for them."""
import json
import socket
import time
import urllib.error
import urllib.request


def http(method, url, body=None, timeout=120):
    """(status, parsed JSON body or None) of one JSON request; HTTP errors are returned, not raised."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def free_port():
    """A loopback port that was free a moment ago."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def rss_mb(pid):
    """Resident set size of a process, in MiB (0 when unreadable)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def wait_ready(base, proc, seconds=180):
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
