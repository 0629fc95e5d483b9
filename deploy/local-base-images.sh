#!/usr/bin/env bash
# Makes the base images the Dockerfile names, `debian:bookworm-slim` and `rust:1-bookworm`,
# on a machine that reaches Debian's package mirror but no container registry (an air-gapped
# site, or one behind an intercepting TLS proxy). Where a registry is reachable, skip this:
# `docker build` pulls the official images.
#
#   sudo deploy/local-base-images.sh          # makes whichever of the two is missing
#   sudo deploy/local-base-images.sh --force  # remakes both
#
# debian:bookworm-slim: `debootstrap --variant=minbase bookworm` (plus ca-certificates),
#   trimmed as the official slim image is (no docs, man pages or locales; apt keeps no
#   caches), `docker import`ed, then a two-line Dockerfile copies in this machine's own CA
#   certificates (*.crt of LOCAL_CA_DIR, default /usr/local/share/ca-certificates) and runs
#   update-ca-certificates, so TLS through the site's proxy verifies inside every image
#   built on it (apt, cargo, python's urllib in the Dockerfile; the runtime image).
# rust:1-bookworm: that image plus gcc/g++/make/pkg-config/git/curl/python3 and this
#   machine's Rust toolchain (the active one of `rustc --print sysroot`, without its
#   rust-docs), laid out as the official image lays it out: RUSTUP_HOME=/usr/local/rustup,
#   CARGO_HOME=/usr/local/cargo, /usr/local/cargo/bin on PATH (rustup's proxies).
#
# Needs root (debootstrap), docker, debootstrap, and a Rust toolchain installed with rustup.
#   DEBIAN_MIRROR   default http://deb.debian.org/debian (security: its -security twin)
#   LOCAL_CA_DIR    default /usr/local/share/ca-certificates
#   RUST_SYSROOT    the toolchain to copy (default: `rustc --print sysroot`)
set -euo pipefail

MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
SECURITY_MIRROR="${DEBIAN_SECURITY_MIRROR:-${MIRROR%/debian}/debian-security}"
CA_DIR="${LOCAL_CA_DIR:-/usr/local/share/ca-certificates}"
SUITE=bookworm
SLIM=debian:bookworm-slim
RUST=rust:1-bookworm
MINBASE=msg-local/debian-minbase:bookworm
FORCE=0
[ "${1:-}" = "--force" ] && FORCE=1

log() { echo "[local-base-images] $*" >&2; }
have() { [ "$FORCE" = 0 ] && docker image inspect "$1" >/dev/null 2>&1; }

if have "$SLIM" && have "$RUST"; then
    log "$SLIM and $RUST exist (--force remakes them)"
    exit 0
fi
[ "$(id -u)" = 0 ] || { echo "error: debootstrap needs root" >&2; exit 1; }
command -v debootstrap >/dev/null || { echo "error: needs debootstrap (apt-get install debootstrap)" >&2; exit 1; }

WORK="$(mktemp -d)"
cleanup() {
    # A debootstrap cut short can leave its chroot's /proc mounted.
    if [ -d "$WORK/rootfs/proc" ]; then umount "$WORK/rootfs/proc" 2>/dev/null || true; fi
    rm -rf "$WORK"
}
trap cleanup EXIT

ca_context() { # ca_context DIR: DIR/ca/ holds this machine's extra CA certificates
    mkdir -p "$1/ca"
    local n=0 crt
    shopt -s nullglob
    for crt in "$CA_DIR"/*.crt "$CA_DIR"/*/*.crt; do
        cp "$crt" "$1/ca/$(basename "$crt")"
        n=$((n + 1))
    done
    shopt -u nullglob
    log "$n CA certificate(s) from $CA_DIR"
}

if ! have "$SLIM"; then
    log "debootstrap --variant=minbase $SUITE from $MIRROR (a few minutes)"
    root="$WORK/rootfs"
    debootstrap --variant=minbase --include=ca-certificates "$SUITE" "$root" "$MIRROR" >"$WORK/debootstrap.log" 2>&1 \
        || { tail -n 30 "$WORK/debootstrap.log" >&2; exit 1; }
    # As the official slim image: dpkg leaves out docs, man pages and locales from now on.
    cat >"$root/etc/dpkg/dpkg.cfg.d/docker-slim" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/lintian/*
path-exclude /usr/share/linda/*
path-exclude /usr/share/locale/*
EOF
    # apt keeps neither downloaded packages nor translations.
    cat >"$root/etc/apt/apt.conf.d/docker-clean" <<'EOF'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
EOF
    echo 'Acquire::Languages "none";' >"$root/etc/apt/apt.conf.d/docker-no-languages"
    echo 'Acquire::GzipIndexes "true";' >"$root/etc/apt/apt.conf.d/docker-gzip-indexes"
    echo 'Apt::AutoRemove::SuggestsImportant "false";' >"$root/etc/apt/apt.conf.d/docker-autoremove-suggests"
    rm -f "$root/etc/apt/sources.list"
    cat >"$root/etc/apt/sources.list.d/debian.sources" <<EOF
Types: deb
URIs: $MIRROR
Suites: $SUITE $SUITE-updates
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
URIs: $SECURITY_MIRROR
Suites: $SUITE-security
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
    # What debootstrap left that the slim image does not carry.
    find "$root/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete
    find "$root/usr/share/doc" -mindepth 1 -type d -empty -delete
    rm -rf "$root"/usr/share/man/* "$root"/usr/share/info/* "$root"/usr/share/locale/* \
        "$root"/usr/share/groff/* "$root"/usr/share/lintian/* \
        "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* \
        "$root"/var/log/*.log "$root"/var/log/apt/* "$root"/tmp/* "$root"/root/.bash_history
    : >"$root/etc/hostname"
    : >"$root/etc/resolv.conf"
    tar --numeric-owner --xattrs -C "$root" -c . \
        | docker import --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
            --change 'CMD ["bash"]' - "$MINBASE" >/dev/null
    umount "$root/proc" 2>/dev/null || true
    rm -rf "$root"

    ctx="$WORK/slim"
    mkdir -p "$ctx"
    ca_context "$ctx"
    cat >"$ctx/Dockerfile" <<EOF
FROM $MINBASE
COPY ca/ /usr/local/share/ca-certificates/
RUN update-ca-certificates
CMD ["bash"]
EOF
    docker build -q -t "$SLIM" "$ctx" >/dev/null
    log "made $SLIM ($(docker image inspect -f '{{.Size}}' "$SLIM" | awk '{ printf "%.0f MB", $1 / 1e6 }'))"
fi

if ! have "$RUST"; then
    sysroot="${RUST_SYSROOT:-$(rustc --print sysroot)}"
    [ -x "$sysroot/bin/cargo" ] && [ -x "$sysroot/bin/rustc" ] || { echo "error: no cargo/rustc in $sysroot" >&2; exit 1; }
    version="$("$sysroot/bin/rustc" --version | awk '{ print $2 }')"
    toolchain="$(basename "$sysroot")"
    case "$toolchain" in *-x86_64-unknown-linux-gnu) ;; *) toolchain="$version-x86_64-unknown-linux-gnu" ;; esac
    log "rust $version: copying $sysroot (without docs)"
    ctx="$WORK/rust"
    mkdir -p "$ctx/toolchain"
    # Hard links where the work dir shares the toolchain's filesystem (no copy), else a copy.
    cp -al "$sysroot/." "$ctx/toolchain/" 2>/dev/null || { rm -rf "$ctx/toolchain"; cp -a "$sysroot" "$ctx/toolchain"; }
    rm -rf "$ctx/toolchain/share/doc" "$ctx/toolchain/lib/rustlib/manifest-rust-docs-"*
    sed -i '/^rust-docs/d' "$ctx/toolchain/lib/rustlib/components"
    # rustup itself, for the proxies in /usr/local/cargo/bin (else plain links to the toolchain).
    mkdir -p "$ctx/extra"
    rustup_bin="$(command -v rustup || true)"
    if [ -n "$rustup_bin" ]; then
        cp "$(readlink -f "$rustup_bin")" "$ctx/extra/rustup"
    fi
    cat >"$ctx/Dockerfile" <<EOF
FROM $SLIM
RUN apt-get update \\
    && apt-get install -y --no-install-recommends gcc g++ libc6-dev make pkg-config git curl xz-utils python3 \\
    && rm -rf /var/lib/apt/lists/*
ENV RUSTUP_HOME=/usr/local/rustup CARGO_HOME=/usr/local/cargo PATH=/usr/local/cargo/bin:\$PATH RUST_VERSION=$version
COPY toolchain /usr/local/rustup/toolchains/$toolchain
COPY extra/ /tmp/ctx/
RUN mkdir -p /usr/local/cargo/bin \\
    && if [ -f /tmp/ctx/rustup ]; then \\
         install -m 755 /tmp/ctx/rustup /usr/local/cargo/bin/rustup \\
         && printf 'version = "12"\\ndefault_toolchain = "$toolchain"\\nprofile = "minimal"\\n' > /usr/local/rustup/settings.toml \\
         && for p in cargo cargo-clippy cargo-fmt clippy-driver rustc rustdoc rustfmt rust-gdb rust-gdbgui rust-lldb; do \\
              ln /usr/local/cargo/bin/rustup /usr/local/cargo/bin/\$p; done; \\
       else \\
         for p in /usr/local/rustup/toolchains/$toolchain/bin/*; do ln -s "\$p" /usr/local/cargo/bin/; done; \\
       fi \\
    && rm -rf /tmp/ctx && chmod -R a+w /usr/local/cargo \\
    && cargo --version && rustc --version
EOF
    docker build -q -t "$RUST" "$ctx" >/dev/null
    log "made $RUST ($(docker image inspect -f '{{.Size}}' "$RUST" | awk '{ printf "%.0f MB", $1 / 1e6 }'))"
fi
docker image rm "$MINBASE" >/dev/null 2>&1 || true
docker images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E "^($SLIM|$RUST) " >&2 || true
