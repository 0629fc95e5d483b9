"""Fetches files out of a pinned PyPI wheel for build.rs (no pip needed): Intel MKL's static
archives (mkl-static) and oneDNN's shared library (onednn-cpu-gomp).

    python3 build/fetch_wheel.py PROJECT VERSION SHA256 DEST INDEX FILE [FILE...]

Reads the release's files from the PyPI JSON API (INDEX, e.g. https://pypi.org), downloads its
manylinux x86-64 wheel, checks the wheel's size and sha256 against the API's and its sha256
against the one build.rs pins, and extracts only the named FILEs (by base name) into DEST/lib.
DEST appears whole or not at all (a temporary directory renamed into place), so two builds
fetching at once cannot leave half a library behind. Exit status 0 on success; otherwise one
line on stderr saying why.
"""

# Annotations unevaluated: build.rs runs this with whatever python3 the machine has (3.8 on).
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import urllib.request
import zipfile
from urllib.parse import urljoin

TIMEOUT_S = 120


def wheel_entry(index: str, project: str, version: str) -> tuple[str, str, int, str]:
    api = f"{index.rstrip('/')}/pypi/{project}/json"
    with urllib.request.urlopen(api, timeout=TIMEOUT_S) as r:
        listing = json.load(r)
    files = listing.get("releases", {}).get(version) or []
    for f in files:
        name = f["filename"]
        if name.endswith("_x86_64.whl") and "manylinux" in name and not f.get("yanked"):
            # Mirrors answer with relative links; pypi.org with absolute ones.
            sha256: str = f["digests"]["sha256"]
            return urljoin(api, f["url"]), sha256, int(f["size"]), name
    raise RuntimeError(f"{project} {version} has no manylinux x86-64 wheel at {api}")


def download(url: str, path: str) -> tuple[str, int]:
    digest = hashlib.sha256()
    size = 0
    with urllib.request.urlopen(url, timeout=TIMEOUT_S) as r, open(path, "wb") as out:
        while chunk := r.read(1 << 20):
            digest.update(chunk)
            out.write(chunk)
            size += len(chunk)
    return digest.hexdigest(), size


def main() -> None:
    if len(sys.argv) < 7:
        raise RuntimeError("usage: fetch_wheel.py PROJECT VERSION SHA256 DEST INDEX FILE [FILE...]")
    project, version, pinned, dest, index = sys.argv[1:6]
    pinned = pinned.lower()
    wanted = sys.argv[6:]
    url, api_sha, api_size, name = wheel_entry(index, project, version)
    if api_sha.lower() != pinned:
        raise RuntimeError(f"{name}: the index lists sha256 {api_sha}, build.rs pins {pinned}")
    parent = os.path.dirname(os.path.abspath(dest))
    os.makedirs(parent, exist_ok=True)
    work = tempfile.mkdtemp(prefix=f".{project}-fetch-", dir=parent)
    try:
        wheel = os.path.join(work, name)
        sha, size = download(url, wheel)
        if size != api_size or sha != pinned:
            raise RuntimeError(
                f"{name}: got {size} bytes with sha256 {sha}, expected {api_size} bytes with {pinned}"
            )
        lib = os.path.join(work, "root", "lib")
        os.makedirs(lib)
        with zipfile.ZipFile(wheel) as z:
            members = {os.path.basename(m): m for m in z.namelist() if not m.endswith("/")}
            for file in wanted:
                if file not in members:
                    raise RuntimeError(f"{name} has no {file}")
                with z.open(members[file]) as src, open(os.path.join(lib, file), "wb") as out:
                    shutil.copyfileobj(src, out, 1 << 20)
        with open(os.path.join(work, "root", "SOURCE"), "w") as f:
            f.write(f"{name} sha256 {sha}\n")
        try:
            os.rename(os.path.join(work, "root"), dest)
        except OSError:
            # Another build finished the same fetch first: keep its copy.
            if not os.path.isfile(os.path.join(dest, "SOURCE")):
                raise
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    try:
        main()
    except Exception as e:  # any failure means the build goes on without the library
        print(f"{type(e).__name__}: {e}", file=sys.stderr)
        sys.exit(1)
